"""Bad input raises ValueError or TypeError naming the argument and the value; never a crash."""

import dataclasses
import math

import numpy as np
import pytest
import torch
from propagate_cases import Case, call, fast_backends, make_inputs, tensors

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


# The bounds of the integer options (spec/contract.py, max_dilation): every backend's index
# arithmetic is 32-bit, and the C++ bindings take C ints. The good call is a 6x5 image, k = 3.
BOUNDS = [
    (dict(dilation=2**31), r"dilation must be in \[1, 2147483647\], got 2147483648"),
    (dict(dilation=2**63), r"dilation must be in \[1, 2147483647\], got 9223372036854775808"),
    (dict(iterations=2**31), r"iterations must be in \[0, 2147483647\], got 2147483648"),
    (
        dict(dilation=2**31 - 6),
        r"dilation must be in \[1, 2147483641\] for kernel_size=3 and a 6x5 image \(the kernels index neighbours in "
        r"32-bit ints: dilation\*\(kernel_size//2\) \+ max\(H, W\) must be <= 2\^31-1\), got 2147483642",
    ),
    (
        dict(kernel_size=5, dilation=2**30, affinity=torch.zeros(2, 24, 6, 5)),
        r"dilation must be in \[1, 1073741820\] for kernel_size=5 and a 6x5 image .* got 1073741824",
    ),
    (
        dict(kernel_size=15, dilation=2**29, affinity=torch.zeros(2, 224, 6, 5)),
        r"dilation must be in \[1, 306783377\] for kernel_size=15 and a 6x5 image .* got 536870912",
    ),
    (dict(dilation=np.float64(2.0)), r"dilation must be an int, got .*2\.0.* of type float64"),
    (dict(iterations=np.bool_(True)), r"iterations must be an int, got .*True.* of type bool"),
]
BOUND_CALLS = [
    (n, fn, b) for n, fn in (("public", dilated_propagate), ("reference", reference.dilated_propagate)) for b in BOUNDS
]


@pytest.mark.parametrize("name,fn,bad", BOUND_CALLS, ids=[f"{n}-{b[1][:50]}" for n, _, b in BOUND_CALLS])
def test_option_bounds_name_the_argument_the_value_and_the_range(name, fn, bad):
    changes, match = bad
    exc = TypeError if "must be an int" in match else ValueError
    with pytest.raises(exc, match=match):
        _call(fn, **changes)


DEFORMABLE_BOUNDS = [
    (dict(dilation=2**31), r"dilation must be in \[1, 2147483647\], got 2147483648"),
    (dict(iterations=2**31), r"iterations must be in \[0, 2147483647\], got 2147483648"),
    (
        dict(dilation=2**31 - 4),
        r"dilation must be in \[1, 2147483643\] for kernel_size=3 and a 4x4 image .* got 2147483644",
    ),
    (
        dict(kernel_size=5, dilation=2**30, affinity=torch.zeros(1, 25, 4, 4), offset=torch.zeros(1, 50, 4, 4)),
        r"dilation must be in \[1, 1073741821\] for kernel_size=5 and a 4x4 image .* got 1073741824",
    ),
]


@pytest.mark.parametrize("fn", ["public", "reference"])
@pytest.mark.parametrize("bad", DEFORMABLE_BOUNDS, ids=[b[1][:50] for b in DEFORMABLE_BOUNDS])
def test_deformable_option_bounds(fn, bad):
    from sspn_ops import deformable_propagate

    args = dict(x=torch.zeros(1, 1, 4, 4), affinity=torch.zeros(1, 9, 4, 4), offset=torch.zeros(1, 18, 4, 4))
    args.update(bad[0])
    op = deformable_propagate if fn == "public" else reference.deformable_propagate
    with pytest.raises(ValueError, match=bad[1]):
        op(args.pop("x"), args.pop("affinity"), args.pop("offset"), **args)


@pytest.mark.parametrize("backend", fast_backends("cpu"))
def test_registered_ops_check_the_bounds_too(backend):
    """The custom ops can be called directly, bypassing the public function: they run the same check."""
    if backend == "warp":
        from sspn_ops.backends.warp import deformable as _  # noqa: F401  (registers the op)
    x, a = torch.zeros(1, 1, 6, 5), torch.zeros(1, 8, 6, 5)
    op = getattr(torch.ops.sspn_ops, f"dilated_propagate_{backend}").default
    with pytest.raises(ValueError, match=r"dilation must be in \[1, 2147483641\] for kernel_size=3 and a 6x5 image"):
        op(x, a, None, None, None, 3, 2**31 - 6, 1, "current", "zeros", "after", False)
    with pytest.raises(ValueError, match=r"iterations must be in \[0, 2147483647\], got 4294967296"):
        op(x, a, None, None, None, 3, 1, 2**32, "current", "zeros", "after", False)
    op = getattr(torch.ops.sspn_ops, f"deformable_propagate_{backend}").default
    with pytest.raises(ValueError, match=r"dilation must be in \[1, 2147483647\], got 2147483648"):
        op(x, torch.zeros(1, 9, 6, 5), torch.zeros(1, 18, 6, 5), None, None, 3, 2**31, 1, "before", False)


@pytest.mark.parametrize("backend", ["reference"] + fast_backends("cpu"))
@pytest.mark.parametrize("padding", ["zeros", "replicate"])
@pytest.mark.parametrize("k", [3, 5, 15])
def test_the_largest_allowed_dilation_computes_the_right_result(backend, padding, k):
    """At contract.max_dilation every neighbour but the centre lies beyond the image, as it does
    at dilation max(H, W): outside (zeros) or clamped to the border (replicate). A wrapped-around
    int32 index would land inside the image instead."""
    from sspn_ops.spec.contract import max_dilation

    case = Case(kernel_size=k, height=6, width=5, channels=2, iterations=2, padding=padding)
    inputs = make_inputs(case, dtype=torch.float64, requires_grad=True)
    largest = max_dilation(k, 6, 5)
    assert largest > 2**31 // (k // 2 + 1)  # the bound costs nothing in practice
    got = call(dilated_propagate, inputs, dataclasses.replace(case, dilation=largest), backend=backend)
    want = call(reference.dilated_propagate, inputs, dataclasses.replace(case, dilation=6))
    torch.testing.assert_close(got, want, rtol=0, atol=1e-12)
    g = torch.randn_like(got)
    for a, b in zip(torch.autograd.grad(got, tensors(inputs), g), torch.autograd.grad(want, tensors(inputs), g)):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-10)


@pytest.mark.parametrize("backend", ["reference"] + fast_backends("cpu"))
def test_the_largest_allowed_dilation_deformable(backend):
    from sspn_ops import deformable_propagate
    from sspn_ops.spec.contract import max_dilation

    g = torch.Generator().manual_seed(0)
    x = torch.randn(1, 2, 5, 6, generator=g, dtype=torch.float64)
    aff = torch.rand(1, 25, 5, 6, generator=g, dtype=torch.float64) / 25
    off = torch.randn(1, 50, 5, 6, generator=g, dtype=torch.float64)
    d = max_dilation(5, 5, 6)
    got = deformable_propagate(x, aff, off, kernel_size=5, dilation=d, iterations=2, backend=backend)
    # Only the centre sample can land inside: the others read 0.
    centre = aff[:, 12:13] * reference.bilinear_zero(x, *_positions(off[:, 24], off[:, 25]))
    want = aff[:, 12:13] * reference.bilinear_zero(centre, *_positions(off[:, 24], off[:, 25]))
    torch.testing.assert_close(got, want, rtol=0, atol=1e-12)


def _positions(dy, dx):
    B, H, W = dy.shape
    rows = torch.arange(H, dtype=dy.dtype).view(1, H, 1)
    cols = torch.arange(W, dtype=dy.dtype).view(1, 1, W)
    return rows + dy, cols + dx


@pytest.mark.parametrize("backend", ["reference"] + fast_backends("cpu"))
def test_numpy_integers_are_accepted_where_ints_are(backend):
    from sspn_ops import deformable_propagate

    case = Case(height=6, width=5, iterations=2, dilation=2)
    inputs = make_inputs(case, dtype=torch.float64)
    want = call(dilated_propagate, inputs, case, backend=backend)
    numpy_opts = dict(kernel_size=np.int64(3), dilation=np.int32(2), iterations=np.uint8(2))
    x, a = inputs["x"], inputs["affinity"]
    rest = dict(confidence=inputs["confidence"], sparse=inputs["sparse"], sparse_weight=inputs["sparse_weight"])
    assert torch.equal(dilated_propagate(x, a, **rest, **numpy_opts, backend=backend), want)
    aff, off = torch.rand(2, 9, 6, 5, dtype=torch.float64) / 9, torch.randn(2, 18, 6, 5, dtype=torch.float64)
    want = deformable_propagate(x, aff, off, kernel_size=3, dilation=2, iterations=2, backend=backend)
    assert torch.equal(deformable_propagate(x, aff, off, backend=backend, **numpy_opts), want)


def test_numpy_integers_in_the_modules_and_the_schedule():
    from sspn_ops.nn import CoarseToFinePropagation, DilatedPropagation

    case = Case(height=8, width=8, iterations=2)
    inputs = make_inputs(case, dtype=torch.float64)
    m = DilatedPropagation(np.int64(3), np.int64(2), np.int64(2))
    assert "kernel_size=3, dilation=2, iterations=2," in repr(m)
    want = dilated_propagate(inputs["x"], inputs["affinity"], dilation=2, iterations=2)
    assert torch.equal(m(inputs["x"], inputs["affinity"]), want)
    small = torch.nn.functional.avg_pool2d(inputs["affinity"], 2)
    sched = CoarseToFinePropagation(np.int64(2), [np.int64(2), np.int32(3)])
    want = CoarseToFinePropagation(2, [2, 3])(inputs["x"][..., ::2, ::2], [small, inputs["affinity"]])
    assert torch.equal(sched(inputs["x"][..., ::2, ::2], [small, inputs["affinity"]]), want)


def test_kernels_entry_points_check_the_reach_themselves():
    """The C++ configuration check refuses what contract.max_dilation refuses, for direct
    callers of _C (the op's own calls never get there)."""
    from sspn_ops.backends.cpu import _C

    x, a, out = torch.zeros(1, 1, 6, 5), torch.zeros(1, 8, 6, 5), torch.zeros(1, 1, 6, 5)
    ptrs = [x.data_ptr(), a.data_ptr(), 0, 0, 0, out.data_ptr(), 0]
    message = (
        r"dilation\*\(kernel_size/2\) \+ max\(H, W\) must be <= 2147483647, got dilation 2147483642 with kernel_size 3"
    )
    with pytest.raises(ValueError, match=message + r" and a 6x5 image"):
        _C.forward_ptr(False, 1, 1, 6, 5, 8, *ptrs, 3, 2**31 - 6, 1, "current", "replicate", "after", 1)
    _C.forward_ptr(False, 1, 1, 6, 5, 8, *ptrs, 3, 2**31 - 7, 1, "current", "replicate", "after", 1)
    aff, off = torch.zeros(1, 9, 6, 5), torch.zeros(1, 18, 6, 5)
    dptrs = [x.data_ptr(), aff.data_ptr(), off.data_ptr(), 0, 0, out.data_ptr(), 0]
    with pytest.raises(ValueError, match=message):
        _C.deformable_forward_ptr(False, 1, 1, 6, 5, dptrs, 3, 2**31 - 6, 1, "before", 1)


@pytest.mark.skipif("cpu" not in fast_backends("cpu"), reason="the C++ extension is not built")
def test_an_unknown_forward_path_is_refused_and_the_choice_kept():
    from sspn_ops.backends.cpu.extension import set_forward_path

    with pytest.raises(ValueError, match=r"path must be 'auto', 'rows' or 'padded', got 'fast'"):
        set_forward_path("fast")
    assert set_forward_path("rows") == "auto"  # the refused call changed nothing
    assert set_forward_path("auto") == "rows"
