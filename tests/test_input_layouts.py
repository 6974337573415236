"""Both ops on every backend take any layout the reference takes: channels_last, transposed and
sliced (non-contiguous) inputs and output gradients give the forward and the gradients of the
same call on contiguous copies (bit-identical on the fused backends, which compute on C-ordered
copies and allocate C-ordered outputs and gradients)."""

import pytest
import torch
from propagate_cases import Case, fast_backends, make_inputs

from sspn_ops import deformable_propagate, dilated_propagate

BACKENDS = ["reference"] + fast_backends("cpu")


def _channels_last(t):
    return t.contiguous(memory_format=torch.channels_last)


def _transposed(t):
    # The same values, stored with H and W swapped: strided, not contiguous.
    return t.transpose(2, 3).contiguous().transpose(2, 3)


def _sliced(t):
    big = torch.zeros(*t.shape[:-1], 2 * t.shape[-1], dtype=t.dtype)
    big[..., ::2] = t
    return big[..., ::2]


LAYOUTS = {"channels_last": _channels_last, "transposed": _transposed, "sliced": _sliced}


def _check(op, backend, tensors, kwargs, layout):
    """op(*tensors) against op on the tensors in `layout`, forward and every gradient."""
    plain = [t.detach().clone().requires_grad_() for t in tensors]
    odd = [LAYOUTS[layout](t.detach()).requires_grad_() for t in tensors]
    if layout != "channels_last" or tensors[0].shape[1] > 1:
        assert not odd[0].is_contiguous()
    want = op(*plain, backend=backend, **kwargs)
    got = op(*odd, backend=backend, **kwargs)
    g = torch.randn(want.shape, generator=torch.Generator().manual_seed(1), dtype=want.dtype)
    want_grads = torch.autograd.grad(want, plain, g)
    got_grads = torch.autograd.grad(got, odd, LAYOUTS[layout](g))  # a strided output gradient too
    same = torch.testing.assert_close if backend == "reference" else _equal
    same(got, want)
    for a, b in zip(got_grads, want_grads):
        assert a.shape == b.shape
        same(a, b)


def _equal(a, b):
    assert torch.equal(a, b)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("layout", list(LAYOUTS))
@pytest.mark.parametrize("channels", [1, 3])
def test_dilated_any_layout(backend, layout, channels):
    case = Case(height=7, width=6, channels=channels, iterations=3, dilation=2)
    inputs = make_inputs(case, dtype=torch.float64)
    names = ("x", "affinity", "confidence", "sparse", "sparse_weight")

    def op(x, affinity, confidence, sparse, sparse_weight, backend):
        return dilated_propagate(
            x,
            affinity,
            confidence=confidence,
            sparse=sparse,
            sparse_weight=sparse_weight,
            backend=backend,
            **case.options(),
        )

    _check(op, backend, [inputs[n] for n in names], {}, layout)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("layout", list(LAYOUTS))
@pytest.mark.parametrize("inject", ["before", "after"])
def test_deformable_any_layout(backend, layout, inject):
    g = torch.Generator().manual_seed(0)
    B, C, H, W = 2, 2, 5, 6
    x = torch.randn(B, C, H, W, generator=g, dtype=torch.float64)
    aff = torch.rand(B, 9, H, W, generator=g, dtype=torch.float64) / 9
    off = 1.5 * torch.randn(B, 18, H, W, generator=g, dtype=torch.float64)
    sparse = torch.randn(B, C, H, W, generator=g, dtype=torch.float64)
    sw = torch.rand(B, 1, H, W, generator=g, dtype=torch.float64)

    def op(x, affinity, offset, sparse, sparse_weight, backend):
        return deformable_propagate(
            x,
            affinity,
            offset,
            iterations=2,
            sparse=sparse,
            sparse_weight=sparse_weight,
            inject=inject,
            backend=backend,
        )

    _check(op, backend, [x, aff, off, sparse, sw], {}, layout)


@pytest.mark.parametrize("backend", BACKENDS)
def test_half_precision_channels_last(backend):
    """Half precision is computed in float32 on a converted copy: that copy's layout too."""
    case = Case(height=6, width=5, channels=2, iterations=2)
    inputs = make_inputs(case, dtype=torch.float32)
    x, a = (inputs[n].to(torch.bfloat16) for n in ("x", "affinity"))
    xs = [t.clone().requires_grad_() for t in (x, a)]
    cl = [_channels_last(t).requires_grad_() for t in (x, a)]
    want = dilated_propagate(*xs, backend=backend)
    got = dilated_propagate(*cl, backend=backend)
    torch.testing.assert_close(got, want)
    for p, q in zip(torch.autograd.grad(got.float().sum(), cl), torch.autograd.grad(want.float().sum(), xs)):
        torch.testing.assert_close(p, q)
