"""The C++ kernels' per-instruction-set clones (default, AVX2, AVX-512, chosen at run time) give
bit-identical results, forward and backward, on the reference case table; choosing one works
from Python and from SSPN_CPU_CAPABILITY, and a bad choice is refused with the value."""

import contextlib
import os
import subprocess
import sys

import pytest
import torch
from propagate_cases import EDGE_CASES, FUSED_CASES, OPTION_CASES, call, forward_path, make_inputs, tensors

from sspn_ops import deformable_propagate, dilated_propagate
from sspn_ops.backends.cpu.extension import (
    CPU_CAPABILITIES,
    IMPORT_ERROR,
    cpu_capability,
    set_cpu_capability,
    supported_cpu_capabilities,
)

pytestmark = pytest.mark.skipif(IMPORT_ERROR is not None, reason="the C++ extension is not built")

CASES = FUSED_CASES + EDGE_CASES + OPTION_CASES[::7]


@contextlib.contextmanager
def capability(name):
    previous = set_cpu_capability(name)
    try:
        yield
    finally:
        set_cpu_capability(previous)


def _results(case, dtype):
    inputs = make_inputs(case, dtype=dtype, requires_grad=True, seed=5)
    out = call(dilated_propagate, inputs, case, backend="cpu")
    if out.numel() == 0:
        return [out.detach()]
    g = torch.randn(out.shape, generator=torch.Generator().manual_seed(6), dtype=dtype)
    return [out.detach()] + list(torch.autograd.grad(out, tensors(inputs), g, allow_unused=True))


@pytest.mark.parametrize("path", ["cpu@rows", "cpu@padded"])
@pytest.mark.parametrize("case", CASES, ids=lambda c: c.id)
def test_every_capability_gives_the_default_ones_bits(case, path):
    """One lane of every clone runs the same operations in the same order as the baseline, and
    the build never fuses a multiply-add: any difference is a bug, however small."""
    wider = supported_cpu_capabilities()[1:]
    if not wider:
        pytest.skip("this CPU has only the baseline instruction set")
    with forward_path(path):
        for dtype in (torch.float32, torch.float64):
            with capability("default"):
                base = _results(case, dtype)
            for name in wider:
                with capability(name):
                    other = _results(case, dtype)
                for i, (a, b) in enumerate(zip(base, other)):
                    assert (a is None) == (b is None)
                    if a is not None:
                        assert torch.equal(a, b), f"{name} differs from default ({dtype}, result {i})"


def test_the_widest_capability_is_the_default_choice():
    code = "from sspn_ops.backends.cpu.extension import *; print(cpu_capability(), supported_cpu_capabilities()[-1])"
    env = {k: v for k, v in os.environ.items() if k != "SSPN_CPU_CAPABILITY"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True).stdout
    current, widest = out.split()
    assert current == widest


def test_environment_variable_narrows_the_choice_and_reports_what_it_cannot():
    code = "from sspn_ops.backends.cpu.extension import cpu_capability; print(cpu_capability())"
    env = dict(os.environ, SSPN_CPU_CAPABILITY="default")
    run = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert run.stdout.split() == ["default"]
    env["SSPN_CPU_CAPABILITY"] = "sse9"
    run = subprocess.run([sys.executable, "-W", "always", "-c", code], env=env, capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    assert run.stdout.split() == [supported_cpu_capabilities()[-1]]
    assert "SSPN_CPU_CAPABILITY='sse9' ignored" in run.stderr and "'sse9'" in run.stderr


def test_bad_names_are_refused_with_the_value():
    before = cpu_capability()
    with pytest.raises(ValueError, match=r"one of \('default', 'avx2', 'avx512'\), got 'AVX2'"):
        set_cpu_capability("AVX2")
    missing = [c for c in CPU_CAPABILITIES if c not in supported_cpu_capabilities()]
    for name in missing:
        with pytest.raises(ValueError, match=f"'{name}' is not available"):
            set_cpu_capability(name)
    assert cpu_capability() == before


def _deformable_results(H, W, dtype):
    """deformable_propagate on the cpu backend, 2 steps with sparse input, its output and every
    gradient; offsets reach well outside the image, and a few are NaN or infinite."""
    g = torch.Generator().manual_seed(H * 100 + W)
    x = torch.rand(1, 2, H, W, generator=g, dtype=dtype)
    aff = torch.rand(1, 9, H, W, generator=g, dtype=dtype) / 9
    offset = 3 * torch.randn(1, 18, H, W, generator=g, dtype=dtype)
    flat = offset.view(-1)
    bad = torch.randperm(flat.numel(), generator=g)[:3]
    flat[bad] = torch.tensor([float("nan"), float("inf"), -float("inf")], dtype=dtype)
    sparse = torch.rand(1, 2, H, W, generator=g, dtype=dtype)
    sw = (torch.rand(1, 1, H, W, generator=g) < 0.2).to(dtype)
    leaves = [t.requires_grad_() for t in (x, aff, offset, sparse, sw)]
    out = deformable_propagate(x, aff, offset, iterations=2, sparse=sparse, sparse_weight=sw, backend="cpu")
    grad = torch.randn(out.shape, generator=g, dtype=dtype)
    return [out.detach(), *torch.autograd.grad(out, leaves, grad)]


# Widths below, at and above each build's lanes (2 to 16), so that the sample table's vector
# blocks, its narrower blocks and its scalar loop all run.
@pytest.mark.parametrize("W", [1, 2, 3, 5, 8, 12, 16, 17, 33])
def test_deformable_every_capability_gives_the_default_ones_bits(W):
    wider = supported_cpu_capabilities()[1:]
    if not wider:
        pytest.skip("this CPU has only the baseline instruction set")
    for dtype in (torch.float32, torch.float64):
        with capability("default"):
            base = _deformable_results(6, W, dtype)
        for name in wider:
            with capability(name):
                other = _deformable_results(6, W, dtype)
            for i, (a, b) in enumerate(zip(base, other)):
                assert torch.equal(a.nan_to_num(7.0), b.nan_to_num(7.0)), f"{name}, {dtype}, W={W}, result {i}"
                assert torch.equal(a.isnan(), b.isnan())
