"""Bad input raises ValueError or TypeError naming the argument and the value; never a crash."""

import dataclasses
import math

import pytest
import torch
from propagate_cases import Case, make_inputs

from sspn_ops import dilated_propagate, reference
from sspn_ops.backends.registry import BACKENDS, select_backend


def _good():
    inputs = make_inputs(Case(height=6, width=5), dtype=torch.float32)
    return dict(
        x=inputs["x"],
        affinity=inputs["affinity"],
        confidence=inputs["confidence"],
        sparse=inputs["sparse"],
        sparse_weight=inputs["sparse_weight"],
    )


def _call(fn=dilated_propagate, **changes):
    kw = _good()
    kw.update(changes)
    x, a = kw.pop("x"), kw.pop("affinity")
    return fn(x, a, **kw)


BAD = [
    (dict(x=[[1.0]]), TypeError, r"x must be a torch.Tensor, got list"),
    (
        dict(x=torch.zeros(2, 1, 6, 5, dtype=torch.int64)),
        TypeError,
        r"x must have a floating-point dtype, got torch.int64",
    ),
    (dict(x=torch.zeros(1, 6, 5)), ValueError, r"x must be 4-D \(B,C,H,W\), got shape \(1, 6, 5\)"),
    (dict(affinity=torch.zeros(2, 8, 6)), ValueError, r"affinity must be 4-D \(B,K,H,W\), got shape \(2, 8, 6\)"),
    (
        dict(affinity=torch.zeros(2, 7, 6, 5)),
        ValueError,
        r"affinity has 7 channels, expected 8 .* or 9 .* kernel_size=3",
    ),
    (dict(affinity=torch.zeros(2, 8, 6, 4)), ValueError, r"affinity has shape \(2, 8, 6, 4\), expected \(2, 8, 6, 5\)"),
    (dict(affinity=torch.zeros(3, 8, 6, 5)), ValueError, r"affinity has shape \(3, 8, 6, 5\), expected \(2, 8, 6, 5\)"),
    (
        dict(affinity=torch.zeros(2, 8, 6, 5, dtype=torch.float64)),
        TypeError,
        r"affinity has dtype torch.float64, but x has dtype torch.float32",
    ),
    (dict(affinity=torch.zeros(2, 8, 6, 5, device="meta")), ValueError, r"affinity is on meta, but x is on cpu"),
    (dict(affinity="abc"), TypeError, r"affinity must be a torch.Tensor, got str"),
    (
        dict(confidence=torch.zeros(2, 2, 6, 5)),
        ValueError,
        r"confidence has shape \(2, 2, 6, 5\), expected \(2, 1, 6, 5\)",
    ),
    (dict(confidence=torch.zeros(2, 1, 6, 5, dtype=torch.float16)), TypeError, r"confidence has dtype torch.float16"),
    (dict(sparse=None), ValueError, r"sparse_weight was given without sparse"),
    (dict(sparse_weight=None), ValueError, r"sparse was given without sparse_weight"),
    (dict(sparse=torch.zeros(2, 3, 6, 5)), ValueError, r"sparse has shape \(2, 3, 6, 5\), expected \(2, 1, 6, 5\)"),
    (
        dict(sparse_weight=torch.zeros(2, 1, 5, 5)),
        ValueError,
        r"sparse_weight has shape \(2, 1, 5, 5\), expected \(2, 1, 6, 5\)",
    ),
    (dict(kernel_size=4), ValueError, r"kernel_size must be odd .* got 4"),
    (dict(kernel_size=0), ValueError, r"kernel_size must be >= 1, got 0"),
    (dict(kernel_size=-3), ValueError, r"kernel_size must be >= 1, got -3"),
    (dict(kernel_size=17), ValueError, r"kernel_size must be odd and at most 15 .* got 17"),
    (dict(kernel_size=3.0), TypeError, r"kernel_size must be an int, got 3.0 of type float"),
    (dict(kernel_size=True), TypeError, r"kernel_size must be an int, got True of type bool"),
    (dict(dilation=0), ValueError, r"dilation must be >= 1, got 0"),
    (dict(dilation="2"), TypeError, r"dilation must be an int, got '2' of type str"),
    (dict(iterations=-1), ValueError, r"iterations must be >= 0, got -1"),
    (dict(center="middle"), ValueError, r"center must be one of \('current', 'initial'\), got 'middle'"),
    (dict(padding="reflect"), ValueError, r"padding must be one of \('zeros', 'replicate'\), got 'reflect'"),
    (dict(inject="during"), ValueError, r"inject must be one of \('after', 'before'\), got 'during'"),
    (dict(inject=None), TypeError, r"inject must be one of .* got None of type NoneType"),
    (dict(backend="cuda-magic"), ValueError, r"backend must be one of .* or None, got 'cuda-magic'"),
    (dict(backend=3), TypeError, r"backend must be a string or None, got 3 of type int"),
]


CALLS = [("public", dilated_propagate, b) for b in BAD] + [
    ("reference", reference.dilated_propagate, b)
    for b in BAD
    if "backend" not in b[0]  # it takes no backend
]


@pytest.mark.parametrize("name,fn,bad", CALLS, ids=[f"{n}-{b[2][:40]}" for n, _, b in CALLS])
def test_bad_input_raises(name, fn, bad):
    changes, exc, match = bad
    with pytest.raises(exc, match=match):
        _call(fn, **changes)


def test_complex_dtype_rejected():
    x = torch.zeros(1, 1, 4, 4, dtype=torch.complex64)
    with pytest.raises(TypeError, match="x must have a floating-point dtype, got torch.complex64"):
        dilated_propagate(x, torch.zeros(1, 8, 4, 4))


def test_backend_that_cannot_run_says_why(monkeypatch):
    monkeypatch.setitem(
        BACKENDS, "cpu", dataclasses.replace(BACKENDS["cpu"], unavailable_reason="the compiled extension is missing")
    )
    with pytest.raises(ValueError, match="backend 'cpu' cannot run: the compiled extension is missing"):
        _call(backend="cpu")
    # backend=None falls back to the reference.
    assert select_backend(None, torch.device("cpu")).name == "reference"


def test_backend_on_wrong_device():
    with pytest.raises(ValueError, match=r"backend 'cpu' runs on cpu tensors, but the inputs are on meta"):
        select_backend("cpu", torch.device("meta"))


def test_extension_rejects_bad_buffers_without_crashing():
    import numpy as np

    from sspn_ops.backends.cpu import _C

    x = np.zeros((1, 1, 4, 4), np.float32)
    a = np.zeros((1, 8, 4, 4), np.float32)
    out = np.zeros((1, 1, 4, 4), np.float32)
    args = dict(
        confidence=None,
        sparse=None,
        sparse_weight=None,
        states=None,
        kernel_size=3,
        dilation=1,
        iterations=1,
        center="current",
        padding="zeros",
        inject="after",
        num_threads=1,
    )
    with pytest.raises(ValueError, match=r"out has shape \(1, 1, 4, 3\), expected \(1, 1, 4, 4\)"):
        _C.forward(x, a, out=np.zeros((1, 1, 4, 3), np.float32), **args)
    with pytest.raises(TypeError, match="affinity has dtype float64, expected float32"):
        _C.forward(x, a.astype(np.float64), out=out, **args)
    with pytest.raises(ValueError, match="must be C-contiguous"):
        _C.forward(x, np.zeros((1, 8, 4, 8), np.float32)[..., ::2], out=out, **args)
    with pytest.raises(ValueError, match="center must be 'current' or 'initial', got 'x'"):
        _C.forward(x, a, out=out, **{**args, "center": "x"})
    with pytest.raises(ValueError, match="kernel_size must be odd"):
        _C.forward(x, a, out=out, **{**args, "kernel_size": 2})
    with pytest.raises(ValueError, match="sparse and sparse_weight must be given together"):
        _C.forward(x, a, out=out, **{**args, "sparse": x})


def test_nan_propagates_without_crash():
    case = Case(height=8, width=8, iterations=3)
    inputs = make_inputs(case, dtype=torch.float32)
    inputs["x"][0, 0, 4, 4] = math.nan
    out = dilated_propagate(inputs["x"], inputs["affinity"], confidence=inputs["confidence"], **case.options())
    ref = reference.dilated_propagate(
        inputs["x"], inputs["affinity"], confidence=inputs["confidence"], **case.options()
    )
    assert torch.equal(torch.isnan(out), torch.isnan(ref)) and torch.isnan(out).any()
    torch.testing.assert_close(out, ref, equal_nan=True)


def test_pointer_entry_points_refuse_null_buffers_and_bad_configurations():
    from sspn_ops.backends.cpu import _C

    x, a, out = torch.zeros(1, 1, 4, 4), torch.zeros(1, 8, 4, 4), torch.zeros(1, 1, 4, 4)
    args = [
        False,
        1,
        1,
        4,
        4,
        8,
        x.data_ptr(),
        a.data_ptr(),
        0,
        0,
        0,
        out.data_ptr(),
        0,
        3,
        1,
        2,
        "current",
        "zeros",
        "after",
        1,
    ]
    _C.forward_ptr(*args)
    for i, name in ((6, "x"), (7, "affinity"), (11, "out")):
        bad = list(args)
        bad[i] = 0
        with pytest.raises(ValueError, match=f"{name} is required"):
            _C.forward_ptr(*bad)
    bad = list(args)
    bad[9] = x.data_ptr()  # sparse without sparse_weight
    with pytest.raises(ValueError, match="sparse and sparse_weight must be given together"):
        _C.forward_ptr(*bad)
    bad = list(args)
    bad[13] = 4  # even kernel size
    with pytest.raises(ValueError, match="kernel_size"):
        _C.forward_ptr(*bad)
    with pytest.raises(ValueError, match="12 addresses"):
        _C.backward_ptr(False, 1, 1, 4, 4, 8, [0] * 3, 3, 1, 2, "current", "zeros", "after", 1)


def test_numpy_entry_points_compute_what_the_op_computes():
    """The checked NumPy entry points of _C and the op's pointer path run the same kernels."""
    from sspn_ops import deformable_propagate
    from sspn_ops.backends.cpu import _C

    g = torch.Generator().manual_seed(0)
    x, a = torch.rand(2, 1, 6, 5, generator=g), torch.rand(2, 8, 6, 5, generator=g) / 8
    q, s, w = (
        torch.rand(2, 1, 6, 5, generator=g),
        torch.rand(2, 1, 6, 5, generator=g),
        torch.rand(2, 1, 6, 5, generator=g),
    )
    out = torch.empty_like(x)
    _C.forward(
        x.numpy(),
        a.numpy(),
        q.numpy(),
        s.numpy(),
        w.numpy(),
        out.numpy(),
        None,
        3,
        2,
        3,
        "current",
        "zeros",
        "after",
        1,
    )
    want = dilated_propagate(x, a, dilation=2, iterations=3, confidence=q, sparse=s, sparse_weight=w, backend="cpu")
    assert torch.equal(out, want)
    aff, off = torch.rand(2, 9, 6, 5, generator=g) / 9, torch.randn(2, 18, 6, 5, generator=g)
    out = torch.empty_like(x)
    _C.deformable_forward(
        x.numpy(), aff.numpy(), off.numpy(), s.numpy(), w.numpy(), out.numpy(), None, 3, 1, 3, "before", 1
    )
    assert torch.equal(out, deformable_propagate(x, aff, off, iterations=3, sparse=s, sparse_weight=w, backend="cpu"))
