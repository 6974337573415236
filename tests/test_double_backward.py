"""Double backward: gradgradcheck in float64 for both ops on every backend, eager and through
the custom ops (a backward differentiated with create_graph=True runs autograd through the
reference's steps; sspn_ops/backends/custom_op.py, differentiable_grads)."""

import pytest
import torch
from propagate_cases import Case, fast_backends, make_inputs, positional

import sspn_ops.backends.custom_op as custom_op
from sspn_ops import deformable_propagate

BACKENDS = ["reference", *fast_backends("cpu")]
CASES = [
    Case(height=4, width=5, iterations=2),
    Case(height=4, width=4, iterations=2, centre_given=True, center="initial", padding="replicate", inject="before"),
    Case(kernel_size=1, height=3, width=4, iterations=2),
    Case(kernel_size=5, dilation=2, height=5, width=4, iterations=2, channels=2, confidence=False, sparse=False),
]


def _dilated(case, backend):
    return positional(case, make_inputs(case, requires_grad=True), backend)


# Every backend and case on the eager path, and the custom-op path (what torch.compile and
# torch.export trace) on two cases of each fast backend.
DILATED_RUNS = [(b, c, False) for b in BACKENDS for c in CASES] + [
    (b, c, True) for b in BACKENDS if b != "reference" for c in CASES[:3:2]
]


@pytest.mark.parametrize("backend,case,traced", DILATED_RUNS, ids=lambda v: v.id if isinstance(v, Case) else str(v))
def test_dilated_gradgradcheck(monkeypatch, backend, case, traced):
    # Every second derivative of the reference against finite differences (full mode, the
    # whole Jacobian of its gradient, ~3 s a case); the fast backends' double backward runs
    # through the reference's autograd, so for them the fast mode (random projections of the
    # same Jacobians, ~0.1 s) checks what can differ: the wiring of their eager and custom-op
    # paths into it.
    monkeypatch.setattr(custom_op, "tracing", lambda x: traced)
    fn, inputs = _dilated(case, backend)
    fast = backend != "reference"
    assert torch.autograd.gradgradcheck(fn, inputs, eps=1e-6, atol=1e-7, rtol=1e-5, fast_mode=fast)


def _deformable(backend, sparse):
    g = torch.Generator().manual_seed(0)
    B, C, H, W, K = 1, 1, 2, 3, 9  # NLSPN: k*k affinities (centre given), an offset pair each
    x = torch.randn(B, C, H, W, generator=g, dtype=torch.float64)
    a = torch.rand(B, K, H, W, generator=g, dtype=torch.float64) / K
    # offsets off the integer grid: bilinear sampling is smooth there, so gradgradcheck's
    # finite differences do not straddle a kink
    off = (torch.rand(B, 2 * K, H, W, generator=g, dtype=torch.float64) - 0.5) * 0.8 + 0.1
    ins = [x, a, off]
    if sparse:
        ins += [
            torch.randn(B, C, H, W, generator=g, dtype=torch.float64),
            torch.rand(B, 1, H, W, generator=g, dtype=torch.float64),
        ]
    ins = [t.requires_grad_() for t in ins]

    def fn(*ts):
        sp, sw = (ts[3], ts[4]) if sparse else (None, None)
        return deformable_propagate(ts[0], ts[1], ts[2], iterations=2, sparse=sp, sparse_weight=sw, backend=backend)

    return fn, tuple(ins)


def test_deformable_gradgradcheck():
    # The deformable reference's double backward is slow (bilinear sampling step by step, ~10 s
    # here): one full check, and the other backends and paths compared with it below.
    fn, ins = _deformable("cpu", True)
    assert torch.autograd.gradgradcheck(fn, ins, eps=1e-6, atol=1e-7, rtol=1e-5)


@pytest.mark.parametrize("traced", [False, True], ids=["eager", "custom-op"])
@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("sparse", [False, True])
def test_deformable_second_order_equals_the_reference(monkeypatch, backend, sparse, traced):
    """A Hessian-vector product of every input through each backend and path equals plain
    autograd through the reference (which gradgradcheck holds, above)."""

    def hvp(name):
        fn, ins = _deformable(name, sparse)
        out = fn(*ins)
        v = torch.linspace(-1, 1, out.numel(), dtype=torch.float64).reshape(out.shape)
        grads = torch.autograd.grad((out * v).sum(), ins, create_graph=True)
        return torch.autograd.grad(sum((g * g).sum() for g in grads), ins)

    expected = hvp("reference")
    monkeypatch.setattr(custom_op, "tracing", lambda x: traced)
    for got, want in zip(hvp(backend), expected):
        torch.testing.assert_close(got, want, rtol=1e-9, atol=1e-12)


def test_first_order_gradients_still_come_from_the_kernels(monkeypatch):
    """Only a differentiated backward takes the reference: a plain backward runs the backend's kernel."""
    case = CASES[0]
    fn, inputs = _dilated(case, "cpu")
    calls = []
    original = custom_op.differentiable_grads
    monkeypatch.setattr(custom_op, "differentiable_grads", lambda *a: calls.append(1) or original(*a))
    fn(*inputs).sum().backward()
    assert not calls
    (g,) = torch.autograd.grad(fn(*inputs).sum(), inputs[0], create_graph=True)
    assert calls and g.requires_grad
