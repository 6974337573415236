"""torch.library integration: opcheck, fake kernels, torch.compile without graph breaks."""

import pytest
import torch
from propagate_cases import Case, call, fast_backends, make_inputs, tensors

from sspn_ops import dilated_propagate, reference
from sspn_ops.backends import custom_op
from sspn_ops.backends.registry import BACKENDS as BACKENDS_BY_NAME

OPCHECK_CASES = [
    Case(height=6, width=5, iterations=2),
    Case(height=6, width=5, iterations=3, centre_given=True, center="initial", padding="replicate", inject="before"),
    Case(kernel_size=5, dilation=2, height=7, width=6, iterations=2, confidence=False, sparse=False),
    Case(height=5, width=5, iterations=0),
]


def _op_args(case, inputs, save_states):
    o = case.options()
    return (
        inputs["x"],
        inputs["affinity"],
        inputs["confidence"],
        inputs["sparse"],
        inputs["sparse_weight"],
        o["kernel_size"],
        o["dilation"],
        o["iterations"],
        o["center"],
        o["padding"],
        o["inject"],
        save_states,
    )


BACKENDS = fast_backends("cpu")


def _op(backend, suffix=""):
    return getattr(torch.ops.sspn_ops, f"dilated_propagate_{backend}{suffix}")


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("case", OPCHECK_CASES, ids=lambda c: c.id)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_opcheck_forward_op(backend, case, dtype):
    for save in (False, True):
        inputs = make_inputs(case, dtype=dtype, requires_grad=True)
        torch.library.opcheck(_op(backend).default, _op_args(case, inputs, save))


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("case", OPCHECK_CASES[:2], ids=lambda c: c.id)
@pytest.mark.parametrize("sparse_grads", [True, False])
def test_opcheck_backward_op(backend, case, sparse_grads):
    inputs = make_inputs(case)
    _, states = _op(backend)(*_op_args(case, inputs, True))
    grad = torch.randn_like(inputs["x"])
    o = case.options()
    args = (
        grad,
        inputs["x"],
        inputs["affinity"],
        inputs["confidence"],
        inputs["sparse"],
        inputs["sparse_weight"],
        states,
        o["kernel_size"],
        o["dilation"],
        o["iterations"],
        o["center"],
        o["padding"],
        o["inject"],
        sparse_grads,
    )
    torch.library.opcheck(_op(backend, "_backward").default, args, test_utils=("test_schema", "test_faketensor"))


@pytest.mark.parametrize("backend", BACKENDS)
def test_backward_recomputes_states_when_forward_did_not_save(backend):
    case = OPCHECK_CASES[1]
    inputs = make_inputs(case, requires_grad=True)
    out, states = _op(backend)(*_op_args(case, inputs, False))
    assert states.numel() == 0
    g = torch.randn_like(out)
    got = torch.autograd.grad(out, tensors(inputs), g)
    want = torch.autograd.grad(call(reference.dilated_propagate, inputs, case), tensors(inputs), g)
    for a, b in zip(got, want):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-10)


def test_no_grad_saves_no_states():
    case = OPCHECK_CASES[0]
    inputs = make_inputs(case, requires_grad=True)
    with torch.no_grad():
        out = call(dilated_propagate, inputs, case, backend="cpu")
    assert out.grad_fn is None and not out.requires_grad


@pytest.mark.parametrize("backend", BACKENDS)
def test_torch_compile_fullgraph_forward_and_backward(backend):
    case = Case(height=12, width=10, iterations=4, channels=2)
    inputs = make_inputs(case, dtype=torch.float32, requires_grad=True)

    def f(x, a, q, s, w):
        y = dilated_propagate(x * 2.0, a, confidence=q, sparse=s, sparse_weight=w, backend=backend, **case.options())
        return (y * y).sum()

    compiled = torch.compile(f, fullgraph=True, backend="aot_eager")
    args = tuple(tensors(inputs))
    got = torch.autograd.grad(compiled(*args), args)
    want = torch.autograd.grad(f(*args), args)
    for a, b in zip(got, want):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


def test_torch_compile_inductor_matches_eager():
    case = Case(height=16, width=12, iterations=3, kernel_size=5, dilation=2)
    inputs = make_inputs(case, dtype=torch.float32)

    def f(x, a, q, s, w):
        return torch.relu(dilated_propagate(x, a, confidence=q, sparse=s, sparse_weight=w, **case.options())) + 1

    args = tuple(tensors(inputs))
    torch.testing.assert_close(torch.compile(f, fullgraph=True)(*args), f(*args))


def _record_sparse_grads(monkeypatch, backend):
    """Records the sparse_grads argument of every backward kernel call of `backend` (both the
    eager path and the registered backward op run BackendOps.backward_impl)."""
    ops = BACKENDS_BY_NAME[backend].dilated.__self__  # the backend's BackendOps
    calls = []
    impl = ops.backward_impl

    def spy(*args):
        calls.append(args[-1])
        return impl(*args)

    monkeypatch.setattr(ops, "backward_impl", spy)
    return calls


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("iterations", [1, 3])
@pytest.mark.parametrize(
    "needs", [(False, False), (True, False), (False, True), (True, True)], ids=["neither", "sparse", "weight", "both"]
)
@pytest.mark.parametrize("traced", [False, True], ids=["eager", "custom-op"])
def test_backward_asks_for_sparse_gradients_only_when_needed(monkeypatch, backend, iterations, needs, traced):
    case = Case(batch=2, channels=2, height=9, width=8, iterations=iterations, sparse=True)
    inputs = make_inputs(case, requires_grad=True)
    for name, need in zip(("sparse", "sparse_weight"), needs):
        inputs[name] = inputs[name].detach().requires_grad_(need)
    calls = _record_sparse_grads(monkeypatch, backend)
    if traced:
        monkeypatch.setattr(custom_op, "tracing", lambda x: True)
    out = call(dilated_propagate, inputs, case, backend=backend)
    wrt = [t for t in tensors(inputs) if t.requires_grad]
    got = torch.autograd.grad(out.sum(), wrt)
    assert calls == [any(needs)]
    ref = call(reference.dilated_propagate, inputs, case)
    for g, r in zip(got, torch.autograd.grad(ref.sum(), wrt, allow_unused=True)):
        torch.testing.assert_close(g, torch.zeros_like(g) if r is None else r, rtol=0, atol=1e-9)


@pytest.mark.skipif("warp" not in BACKENDS, reason="warp-lang not installed")
def test_warp_calls_keep_no_buffer_alive():
    """Recorded launches are cached per shape; they must not hold the last call's tensors
    (outputs, saved states, gradient history) after it returns."""
    import gc
    import weakref

    from sspn_ops import deformable_propagate

    x = torch.rand(1, 2, 12, 10, requires_grad=True)
    aff = torch.softmax(torch.randn(1, 8, 12, 10), 1).requires_grad_()
    out = dilated_propagate(x, aff, kernel_size=3, iterations=4, backend="warp")
    grads = torch.autograd.grad(out.sum(), (x, aff))
    d_aff = torch.softmax(torch.randn(1, 9, 12, 10), 1).requires_grad_()
    off = torch.randn(1, 18, 12, 10, requires_grad=True)
    d_out = deformable_propagate(x, d_aff, off, iterations=3, backend="warp")
    d_grads = torch.autograd.grad(d_out.sum(), (x, d_aff, off))
    refs = [weakref.ref(t) for t in (out, *grads, d_out, *d_grads)]
    del out, grads, d_out, d_grads
    gc.collect()
    assert [r() is None for r in refs] == [True] * len(refs)
