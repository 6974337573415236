"""The eager fast path (a plain autograd.Function, no torch.library dispatch) and the registered
custom ops run the same kernels: bit-identical outputs and gradients on every backend; the
custom ops are taken whenever something traces; an eager call never imports torch._dynamo."""

import subprocess
import sys

import pytest
import torch
from propagate_cases import EDGE_CASES, FUSED_CASES, Case, call, fast_backends, make_inputs, tensors

from sspn_ops import deformable_propagate, dilated_propagate
from sspn_ops.backends import custom_op
from sspn_ops.backends.registry import BACKENDS

DILATED_CASES = [
    Case(),
    Case(iterations=5, centre_given=True, center="initial", padding="replicate", inject="before"),
    Case(kernel_size=5, dilation=2, channels=2, confidence=False, sparse=False),
    FUSED_CASES[0],
    EDGE_CASES[0],  # no iterations
    EDGE_CASES[-2],  # empty batch
]
DTYPES = [torch.float32, torch.float64, torch.float16]


def _both_paths(monkeypatch, fn):
    """fn() on the eager path, then on the custom-op path (tracing forced), each with a spy
    that records which path ran."""
    results = []
    for traced in (False, True):
        monkeypatch.setattr(custom_op, "tracing", lambda x, traced=traced: traced)
        results.append(fn())
    monkeypatch.undo()
    return results


def _ops(backend, op="dilated_propagate"):
    return BACKENDS[backend].runner(op).__self__


def _outputs_and_grads(run, inputs):
    ts = tensors(inputs)
    out = run()
    if not out.requires_grad or out.numel() == 0:
        return [out]
    g = torch.linspace(-1, 1, out.numel(), dtype=out.dtype).view_as(out)
    return [out, *torch.autograd.grad(out, ts, g, allow_unused=True)]


def _assert_identical(a, b):
    assert len(a) == len(b)
    for u, v in zip(a, b):
        if u is None or v is None:
            assert u is None and v is None
        else:
            assert u.dtype == v.dtype and u.shape == v.shape
            assert torch.equal(u, v), f"largest difference {(u - v).abs().max().item()}"


@pytest.mark.parametrize("backend", fast_backends("cpu"))
@pytest.mark.parametrize("case", DILATED_CASES, ids=lambda c: c.id)
@pytest.mark.parametrize("dtype", DTYPES, ids=str)
def test_dilated_paths_are_bit_identical(monkeypatch, backend, case, dtype):
    inputs = make_inputs(case, dtype=dtype, requires_grad=True)
    eager, traced = _both_paths(
        monkeypatch, lambda: _outputs_and_grads(lambda: call(dilated_propagate, inputs, case, backend=backend), inputs)
    )
    _assert_identical(eager, traced)


@pytest.mark.parametrize("backend", fast_backends("cpu"))
@pytest.mark.parametrize("inject,sparse", [("before", True), ("after", True), ("before", False)])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=str)
def test_deformable_paths_are_bit_identical(monkeypatch, backend, inject, sparse, dtype):
    if backend == "warp":  # its default backward adds with float atomics: order-dependent bits
        torch.use_deterministic_algorithms(True)
    try:
        g = torch.Generator().manual_seed(1)
        x = torch.randn(2, 1, 7, 6, generator=g, dtype=dtype).requires_grad_()
        aff = (torch.rand(2, 9, 7, 6, generator=g, dtype=dtype) / 9).requires_grad_()
        off = (1.5 * torch.randn(2, 18, 7, 6, generator=g, dtype=dtype)).requires_grad_()
        s = torch.randn(2, 1, 7, 6, generator=g, dtype=dtype).requires_grad_() if sparse else None
        sw = (torch.rand(2, 1, 7, 6, generator=g, dtype=dtype) < 0.3).to(dtype).requires_grad_() if sparse else None
        inputs = {"x": x, "affinity": aff, "offset": off, "sparse": s, "sparse_weight": sw}

        def run():
            return deformable_propagate(
                x, aff, off, iterations=3, sparse=s, sparse_weight=sw, inject=inject, backend=backend
            )

        eager, traced = _both_paths(monkeypatch, lambda: _outputs_and_grads(run, inputs))
    finally:
        torch.use_deterministic_algorithms(False)
    _assert_identical(eager, traced)


@pytest.mark.parametrize("backend", fast_backends("cpu"))
def test_eager_calls_do_not_dispatch_to_the_custom_ops(monkeypatch, backend):
    ops = _ops(backend)

    def refuse(*args):
        raise AssertionError("the eager path went through the registered custom op")

    monkeypatch.setattr(ops, "forward", refuse)
    monkeypatch.setattr(ops, "backward", refuse)
    case = Case()
    inputs = make_inputs(case, requires_grad=True)
    out = call(dilated_propagate, inputs, case, backend=backend)
    torch.autograd.grad(out.sum(), tensors(inputs))
    with torch.no_grad():
        call(dilated_propagate, inputs, case, backend=backend)


@pytest.mark.parametrize("backend", fast_backends("cpu"))
def test_fake_tensors_take_the_custom_op_and_its_fake_kernel(monkeypatch, backend):
    from torch._subclasses.fake_tensor import FakeTensorMode

    ops = _ops(backend)
    monkeypatch.setattr(ops, "forward_impl", lambda *a: pytest.fail("a kernel ran on fake tensors"))
    case = Case(channels=2)
    with FakeTensorMode():
        inputs = make_inputs(case, dtype=torch.float32, requires_grad=True)
        out = call(dilated_propagate, inputs, case, backend=backend)
        assert out.shape == inputs["x"].shape and out.dtype == torch.float32
        out.sum().backward()
        assert inputs["affinity"].grad.shape == inputs["affinity"].shape


@pytest.mark.parametrize("backend", fast_backends("cpu"))
def test_make_fx_traces_the_custom_op(backend):
    from torch.fx.experimental.proxy_tensor import make_fx

    case = Case(iterations=2)
    inputs = make_inputs(case, dtype=torch.float32)

    def f(x, a, q, s, w):
        return dilated_propagate(x, a, confidence=q, sparse=s, sparse_weight=w, backend=backend, **case.options())

    gm = make_fx(f)(*tensors(inputs))
    assert f"sspn_ops.dilated_propagate_{backend}" in gm.code
    torch.testing.assert_close(gm(*tensors(inputs)), f(*tensors(inputs)), rtol=0, atol=0)


def test_an_eager_call_never_imports_dynamo():
    code = (
        "import sys, torch, sspn_ops\n"
        "x = torch.rand(1, 1, 8, 8, requires_grad=True); a = torch.rand(1, 8, 8, 8) / 8\n"
        "sspn_ops.dilated_propagate(x, a, iterations=2).sum().backward()\n"
        "sspn_ops.deformable_propagate(x, torch.rand(1, 9, 8, 8), torch.randn(1, 18, 8, 8)).sum().backward()\n"
        "print('torch._dynamo' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False", out.stderr


@pytest.mark.parametrize("backend", fast_backends("cpu"))
def test_torch_export_traces_the_custom_op(backend):
    case = Case(iterations=2)
    inputs = make_inputs(case, dtype=torch.float32)

    class Propagate(torch.nn.Module):
        def forward(self, x, a, q, s, w):
            return dilated_propagate(x, a, confidence=q, sparse=s, sparse_weight=w, backend=backend, **case.options())

    ep = torch.export.export(Propagate(), tuple(tensors(inputs)))
    assert f"sspn_ops.dilated_propagate_{backend}" in str(ep.graph)
    torch.testing.assert_close(ep.module()(*tensors(inputs)), Propagate()(*tensors(inputs)), rtol=0, atol=0)
