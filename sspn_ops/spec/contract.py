"""The argument contract of ``dilated_propagate``, checked once for every backend.

Every error names the argument, the value received and what was expected, so a caller never
has to read a kernel to learn what went wrong.
"""

from __future__ import annotations

import numbers
from typing import Optional

import torch
from torch import Tensor

CENTERS = ("current", "initial")
PADDINGS = ("zeros", "replicate")
INJECTS = ("after", "before")

# The C++ kernels take the options as C ints (python/bindings.cpp) and the Warp kernels compute
# every index in 32-bit ints: an option or an index past this reaches pybind11 as an
# "incompatible function arguments" error or wraps around in a kernel.
INT32_MAX = 2**31 - 1
MAX_ITERATIONS = INT32_MAX


def is_int(value: object) -> bool:
    """Whether ``value`` is an integer: a Python int or any numbers.Integral (NumPy's np.int64,
    ...), but not a bool (NumPy's np.bool_ is no numbers.Integral either)."""
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def is_real(value: object) -> bool:
    """Whether ``value`` is a real number: int, float, NumPy's np.float32, ... (numbers.Real),
    but not a bool."""
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def check_int(name: str, value: object, minimum: int, maximum: Optional[int] = None) -> None:
    """Raises TypeError unless ``value`` is an integer (:func:`is_int`: int, np.int64, ...; not
    a bool), ValueError outside [minimum, maximum]."""
    if not is_int(value):
        raise TypeError(f"{name} must be an int, got {value!r} of type {type(value).__name__}")
    if value < minimum:  # type: ignore[operator]
        raise ValueError(f"{name} must be >= {minimum}, got {value}")
    if maximum is not None and value > maximum:  # type: ignore[operator]
        raise ValueError(f"{name} must be in [{minimum}, {maximum}], got {value}")


def check_flag(name: str, value: object) -> bool:
    """Raises TypeError unless ``value`` is True or False; returns it."""
    if not isinstance(value, bool):
        raise TypeError(f"{name} must be True or False, got {value!r} of type {type(value).__name__}")
    return bool(value)


def check_choice(name: str, value: object, choices: tuple[str, ...]) -> None:
    if not isinstance(value, str):
        raise TypeError(f"{name} must be one of {choices}, got {value!r} of type {type(value).__name__}")
    if value not in choices:
        raise ValueError(f"{name} must be one of {choices}, got {value!r}")


MAX_KERNEL_SIZE = 15  # csrc/propagate/propagate.h kMaxKernel


def check_kernel_size(kernel_size: object) -> None:
    check_int("kernel_size", kernel_size, 1)
    if kernel_size % 2 == 0 or kernel_size > MAX_KERNEL_SIZE:  # type: ignore[operator]
        raise ValueError(f"kernel_size must be odd and at most {MAX_KERNEL_SIZE} (3, 5, 7, ...), got {kernel_size}")


def check_options(
    *, kernel_size: object, dilation: object, iterations: object, center: object, padding: object, inject: object
) -> None:
    """Validates the non-tensor options of the op (shared by the op and the nn modules)."""
    check_kernel_size(kernel_size)
    check_int("dilation", dilation, 1, INT32_MAX)
    check_int("iterations", iterations, 0, MAX_ITERATIONS)
    check_choice("center", center, CENTERS)
    check_choice("padding", padding, PADDINGS)
    check_choice("inject", inject, INJECTS)


def max_dilation(kernel_size: int, height: int, width: int) -> int:
    """The largest dilation whose neighbour coordinates every backend can index.

    The kernels compute a neighbour's row and column as r + (u - k//2)·d and c + (v - k//2)·d
    (and a source's as r - offset in the backwards) in 32-bit ints: the Warp kernels (int is
    int32 there, dilated_kernels.py and deformable_kernels.py) and the C++ window offsets
    (csrc/propagate/geometry.h ``dy``/``dx``, csrc/deformable/deformable.cpp). With r < H and
    c < W that stays in range exactly when d·(k//2) + max(H, W) <= 2^31 - 1. Past it a
    coordinate wraps around and, with replicate padding, clamps to the wrong border.
    """
    reach = kernel_size // 2
    if reach == 0:
        return INT32_MAX
    return min(INT32_MAX, (INT32_MAX - max(height, width)) // reach)


def check_dilation_reach(kernel_size: int, dilation: int, height: int, width: int) -> None:
    """Raises ValueError when the dilated window reaches beyond 32-bit index arithmetic
    (:func:`max_dilation`); kernel_size and dilation already checked as ints."""
    limit = max_dilation(kernel_size, height, width)
    if dilation > limit:
        raise ValueError(
            f"dilation must be in [1, {limit}] for kernel_size={kernel_size} and a {height}x{width} image "
            f"(the kernels index neighbours in 32-bit ints: dilation*(kernel_size//2) + max(H, W) must be "
            f"<= 2^31-1), got {dilation}"
        )


def check_like(name: str, t: object, ref: Tensor, shape: tuple[int, ...]) -> None:
    """Raises unless ``t`` is a tensor of ref's dtype and device with exactly ``shape``."""
    if not isinstance(t, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if t.dtype != ref.dtype:
        raise TypeError(f"{name} has dtype {t.dtype}, but x has dtype {ref.dtype}: use one dtype for all inputs")
    if t.device != ref.device:
        raise ValueError(f"{name} is on {t.device}, but x is on {ref.device}: put all inputs on one device")
    if t.dim() != len(shape):
        raise ValueError(f"{name} must be {len(shape)}-D {_shape_doc(name)}, got shape {tuple(t.shape)}")
    if tuple(t.shape) != tuple(shape):
        raise ValueError(f"{name} has shape {tuple(t.shape)}, expected {tuple(shape)} {_shape_doc(name)}")


def _shape_doc(name: str) -> str:
    return {"confidence": "(B,1,H,W)", "sparse_weight": "(B,1,H,W)", "sparse": "(B,C,H,W)"}.get(name, "")


def _check_x(x: object) -> None:
    if not isinstance(x, Tensor):
        raise TypeError(f"x must be a torch.Tensor, got {type(x).__name__}")
    if not x.is_floating_point():
        raise TypeError(f"x must have a floating-point dtype, got {x.dtype}")
    if x.dim() != 4:
        raise ValueError(f"x must be 4-D (B,C,H,W), got shape {tuple(x.shape)}")


def _check_sparse_pair(x: Tensor, sparse: Optional[Tensor], sparse_weight: Optional[Tensor]) -> None:
    if (sparse is None) != (sparse_weight is None):
        given, missing = ("sparse", "sparse_weight") if sparse is not None else ("sparse_weight", "sparse")
        raise ValueError(f"{given} was given without {missing}: pass both or neither")
    if sparse is not None:
        B, C, H, W = x.shape
        check_like("sparse", sparse, x, (B, C, H, W))
        check_like("sparse_weight", sparse_weight, x, (B, 1, H, W))


def check_propagate_args(
    x: Tensor,
    affinity: Tensor,
    *,
    kernel_size: int,
    dilation: int,
    iterations: int,
    confidence: Optional[Tensor],
    sparse: Optional[Tensor],
    sparse_weight: Optional[Tensor],
    center: str,
    padding: str,
    inject: str,
) -> None:
    """Validates a ``dilated_propagate`` call; raises TypeError or ValueError naming the culprit."""
    _check_x(x)
    check_options(
        kernel_size=kernel_size, dilation=dilation, iterations=iterations, center=center, padding=padding, inject=inject
    )
    if not isinstance(affinity, Tensor):
        raise TypeError(f"affinity must be a torch.Tensor, got {type(affinity).__name__}")
    if affinity.dim() != 4:
        raise ValueError(f"affinity must be 4-D (B,K,H,W), got shape {tuple(affinity.shape)}")
    B, C, H, W = x.shape
    kk = kernel_size * kernel_size
    K = affinity.shape[1]
    if K not in (kk - 1, kk):
        raise ValueError(
            f"affinity has {K} channels, expected {kk - 1} (centre derived) or {kk} "
            f"(centre given) for kernel_size={kernel_size}"
        )
    check_like("affinity", affinity, x, (B, K, H, W))
    check_dilation_reach(kernel_size, dilation, H, W)
    if confidence is not None:
        check_like("confidence", confidence, x, (B, 1, H, W))
    _check_sparse_pair(x, sparse, sparse_weight)


SUPPORTED_DTYPES = (torch.float16, torch.bfloat16, torch.float32, torch.float64)
_ODD_KERNELS = frozenset(range(1, MAX_KERNEL_SIZE + 1, 2))


def _like(t: object, dtype: torch.dtype, device: torch.device, shape: tuple) -> bool:
    return isinstance(t, Tensor) and t.dtype is dtype and t.shape == shape and t.device == device


def _sparse_ok(sparse, sparse_weight, dtype, device, B, C, H, W) -> bool:
    if sparse is None:
        return sparse_weight is None
    return _like(sparse, dtype, device, (B, C, H, W)) and _like(sparse_weight, dtype, device, (B, 1, H, W))


def _options_ok(kernel_size, dilation, iterations) -> bool:
    return (
        type(kernel_size) is int
        and kernel_size in _ODD_KERNELS
        and type(dilation) is int
        and 1 <= dilation <= INT32_MAX
        and type(iterations) is int
        and 0 <= iterations <= MAX_ITERATIONS
    )


def _reach_ok(kernel_size: int, dilation: int, H: int, W: int) -> bool:
    """max_dilation's bound as one expression (the fast path's share of it)."""
    return (kernel_size >> 1) * dilation + (H if H > W else W) <= INT32_MAX


def _plain_options(options: tuple) -> tuple:
    """The checked options with NumPy integers and string subclasses as Python ints and strs:
    the registered custom ops' schemas and the C++ bindings take exactly those."""
    return tuple(int(v) if is_int(v) else str(v) if isinstance(v, str) else v for v in options)


def _dilated_ok(
    x, affinity, confidence, sparse, sparse_weight, kernel_size, dilation, iterations, center, padding, inject
) -> bool:
    """The whole contract as one expression, true for a valid call: the common case costs
    ~2 µs instead of the ~6 µs of the checks below, which run only to find what is wrong."""
    if not (
        isinstance(x, Tensor)
        and x.dim() == 4
        and _options_ok(kernel_size, dilation, iterations)
        and center in CENTERS
        and padding in PADDINGS
        and inject in INJECTS
        and isinstance(affinity, Tensor)
    ):
        return False
    dtype, device = x.dtype, x.device
    if dtype not in SUPPORTED_DTYPES or affinity.dim() != 4:
        return False
    B, C, H, W = x.shape
    K = affinity.shape[1]
    kk = kernel_size * kernel_size
    return (
        (K == kk - 1 or K == kk)
        and _reach_ok(kernel_size, dilation, H, W)
        and _like(affinity, dtype, device, (B, K, H, W))
        and (confidence is None or _like(confidence, dtype, device, (B, 1, H, W)))
        and _sparse_ok(sparse, sparse_weight, dtype, device, B, C, H, W)
    )


def check_dilated_call(tensors: tuple, options: tuple) -> tuple:
    """The one check of a dilated_propagate call (the public function and the registered ops),
    in the registered op's argument order: (x, affinity, confidence, sparse, sparse_weight),
    (kernel_size, dilation, iterations, center, padding, inject). Also refuses dtypes that no
    fused backend computes in. Returns the options as Python ints and strs (NumPy integers are
    accepted where ints are), the same tuple when they already are."""
    if _dilated_ok(*tensors, *options):
        return options
    x, affinity, confidence, sparse, sparse_weight = tensors
    kernel_size, dilation, iterations, center, padding, inject = options
    check_propagate_args(
        x,
        affinity,
        kernel_size=kernel_size,
        dilation=dilation,
        iterations=iterations,
        confidence=confidence,
        sparse=sparse,
        sparse_weight=sparse_weight,
        center=center,
        padding=padding,
        inject=inject,
    )
    check_dtype_supported(x)
    return _plain_options(options)


def check_deformable_call(tensors: tuple, options: tuple) -> tuple:
    """check_deformable_args and check_dtype_supported in the registered op's argument order;
    returns the options as check_dilated_call does."""
    x, affinity, offset, sparse, sparse_weight = tensors
    kernel_size, dilation, iterations, inject = options
    if (
        isinstance(x, Tensor)
        and x.dim() == 4
        and _options_ok(kernel_size, dilation, iterations)
        and inject in INJECTS
        and x.dtype in SUPPORTED_DTYPES
    ):
        B, C, H, W = x.shape
        kk = kernel_size * kernel_size
        dtype, device = x.dtype, x.device
        if (
            _reach_ok(kernel_size, dilation, H, W)
            and _like(affinity, dtype, device, (B, kk, H, W))
            and _like(offset, dtype, device, (B, 2 * kk, H, W))
            and _sparse_ok(sparse, sparse_weight, dtype, device, B, C, H, W)
        ):
            return options
    check_deformable_args(
        x,
        affinity,
        offset,
        kernel_size=kernel_size,
        dilation=dilation,
        iterations=iterations,
        sparse=sparse,
        sparse_weight=sparse_weight,
        inject=inject,
    )
    check_dtype_supported(x)
    return _plain_options(options)


def check_dtype_supported(x: Tensor) -> None:
    if x.dtype not in SUPPORTED_DTYPES:
        raise TypeError(f"x has dtype {x.dtype}, expected float16, bfloat16, float32 or float64")


def check_deformable_args(
    x: Tensor,
    affinity: Tensor,
    offset: Tensor,
    *,
    kernel_size: int,
    dilation: int,
    iterations: int,
    sparse: Optional[Tensor],
    sparse_weight: Optional[Tensor],
    inject: str,
) -> None:
    """Validates a ``deformable_propagate`` call with the same messages as dilated_propagate's."""
    _check_x(x)
    check_kernel_size(kernel_size)
    check_int("dilation", dilation, 1, INT32_MAX)
    check_int("iterations", iterations, 0, MAX_ITERATIONS)
    check_choice("inject", inject, INJECTS)
    B, C, H, W = x.shape
    check_dilation_reach(kernel_size, dilation, H, W)
    kk = kernel_size * kernel_size
    for name, t, channels, doc in (
        ("affinity", affinity, kk, "(B,k*k,H,W)"),
        ("offset", offset, 2 * kk, "(B,2*k*k,H,W)"),
    ):
        if not isinstance(t, Tensor):
            raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
        if t.dim() != 4:
            raise ValueError(f"{name} must be 4-D {doc}, got shape {tuple(t.shape)}")
        check_like(name, t, x, (B, channels, H, W))
    _check_sparse_pair(x, sparse, sparse_weight)
