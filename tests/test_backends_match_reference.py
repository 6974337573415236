"""Every backend against the reference, forward and every gradient, on one table of cases."""

import pytest
import torch
from propagate_cases import (
    EDGE_CASES,
    FUSED_CASES,
    OPTION_CASES,
    call,
    fast_backends,
    forward_path,
    make_inputs,
    path_variants,
    tensors,
)

from sspn_ops import dilated_propagate, reference

BACKENDS = fast_backends("cpu")
VARIANTS = path_variants("cpu")  # the CPU backend once per forward path
ALL_CASES = OPTION_CASES + FUSED_CASES + EDGE_CASES


def _grads(out, inputs, seed=1):
    g = torch.randn(out.shape, generator=torch.Generator().manual_seed(seed), dtype=out.dtype)
    ts = tensors(inputs)
    if out.numel() == 0:
        return [torch.zeros_like(t) for t in ts]
    return torch.autograd.grad(out, ts, g, allow_unused=True)


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("case", ALL_CASES, ids=lambda c: c.id)
def test_forward_and_gradients_float64(variant, case):
    inputs = make_inputs(case, requires_grad=True)
    ref = call(reference.dilated_propagate, inputs, case)
    with forward_path(variant) as backend:
        out = call(dilated_propagate, inputs, case, backend=backend)
    assert out.shape == ref.shape and out.dtype == ref.dtype
    torch.testing.assert_close(out, ref, rtol=0, atol=1e-12)
    for name, g_ref, g_out in zip(
        [k for k, v in inputs.items() if v is not None], _grads(ref, inputs), _grads(out, inputs)
    ):
        g_ref = torch.zeros_like(inputs[name]) if g_ref is None else g_ref
        assert g_out is not None, f"no gradient for {name}"
        torch.testing.assert_close(g_out, g_ref, rtol=0, atol=1e-9, msg=lambda m: f"gradient of {name}: {m}")


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("case", OPTION_CASES[::7] + FUSED_CASES, ids=lambda c: c.id)
def test_float32_forward_within_1e5_of_float64(variant, case):
    inputs64 = make_inputs(case)
    inputs32 = {k: None if v is None else v.float() for k, v in inputs64.items()}
    exact = call(reference.dilated_propagate, inputs64, case)
    with forward_path(variant) as backend:
        out = call(dilated_propagate, inputs32, case, backend=backend)
    assert out.dtype == torch.float32
    scale = exact.abs().max().clamp(min=1e-30)
    assert ((out.double() - exact).abs().max() / scale).item() <= 1e-5


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_half_precision_computed_in_float32(backend, dtype):
    case = FUSED_CASES[0]
    inputs = make_inputs(case, dtype=dtype)
    out = call(dilated_propagate, inputs, case, backend=backend)
    assert out.dtype == dtype
    exact = call(reference.dilated_propagate, {k: None if v is None else v.double() for k, v in inputs.items()}, case)
    same_dtype_ref = call(reference.dilated_propagate, inputs, case)
    err = (out.double() - exact).abs().max().item()
    err_ref = (same_dtype_ref.double() - exact).abs().max().item()
    # Computing in float32 is at least as close as the reference running in the half dtype.
    assert err <= max(err_ref, torch.finfo(dtype).eps * exact.abs().max().item())


@pytest.mark.parametrize("backend", BACKENDS)
def test_half_precision_gradients_flow(backend):
    case = FUSED_CASES[1]
    inputs = make_inputs(case, dtype=torch.bfloat16, requires_grad=True)
    out = call(dilated_propagate, inputs, case, backend=backend)
    grads = torch.autograd.grad(out.float().sum(), tensors(inputs))
    for g, t in zip(grads, tensors(inputs)):
        assert g.dtype == torch.bfloat16 and g.shape == t.shape and torch.isfinite(g).all()


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("case", [c for c in OPTION_CASES + FUSED_CASES if c.sparse][::3], ids=lambda c: c.id)
def test_gradients_when_sparse_inputs_need_none(backend, case):
    """Sparse depth is data in training: the backward then skips the sparse gradients (two planes
    fewer in the warp backend); the other gradients must not change."""
    inputs = make_inputs(case, requires_grad=True)
    for name in ("sparse", "sparse_weight"):
        inputs[name] = inputs[name].detach()
    names = [k for k, v in inputs.items() if v is not None and v.requires_grad]
    ref = call(reference.dilated_propagate, inputs, case)
    out = call(dilated_propagate, inputs, case, backend=backend)
    g = torch.randn(out.shape, generator=torch.Generator().manual_seed(1), dtype=out.dtype)
    wrt = [inputs[k] for k in names]
    for name, g_ref, g_out in zip(
        names, torch.autograd.grad(ref, wrt, g, allow_unused=True), torch.autograd.grad(out, wrt, g)
    ):
        g_ref = torch.zeros_like(inputs[name]) if g_ref is None else g_ref
        torch.testing.assert_close(g_out, g_ref, rtol=0, atol=1e-9, msg=lambda m: f"gradient of {name}: {m}")
