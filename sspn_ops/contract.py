"""The argument contract of ``dilated_propagate``, checked once for every backend.

Every error names the argument, the value received and what was expected, so a caller never
has to read a kernel to learn what went wrong.
"""
from __future__ import annotations

from typing import Optional

import torch
from torch import Tensor

CENTERS = ("current", "initial")
PADDINGS = ("zeros", "replicate")
INJECTS = ("after", "before")


def check_int(name: str, value: object, minimum: int) -> None:
    """Raises TypeError unless ``value`` is an int (not a bool), ValueError if below minimum."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise TypeError(f"{name} must be an int, got {value!r} of type {type(value).__name__}")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")


def check_choice(name: str, value: object, choices: tuple[str, ...]) -> None:
    if not isinstance(value, str):
        raise TypeError(f"{name} must be one of {choices}, got {value!r} of type {type(value).__name__}")
    if value not in choices:
        raise ValueError(f"{name} must be one of {choices}, got {value!r}")


MAX_KERNEL_SIZE = 15  # csrc/propagate.h kMaxKernel


def check_kernel_size(kernel_size: object) -> None:
    check_int("kernel_size", kernel_size, 1)
    if kernel_size % 2 == 0 or kernel_size > MAX_KERNEL_SIZE:  # type: ignore[operator]
        raise ValueError(f"kernel_size must be odd and at most {MAX_KERNEL_SIZE} (3, 5, 7, ...), got {kernel_size}")


def check_options(*, kernel_size: object, dilation: object, iterations: object, center: object, padding: object, inject: object) -> None:
    """Validates the non-tensor options of the op (shared by the op and the nn modules)."""
    check_kernel_size(kernel_size)
    check_int("dilation", dilation, 1)
    check_int("iterations", iterations, 0)
    check_choice("center", center, CENTERS)
    check_choice("padding", padding, PADDINGS)
    check_choice("inject", inject, INJECTS)


def _check_tensor(name: str, t: object, ref: Tensor, shape: tuple[int, ...]) -> None:
    if not isinstance(t, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if t.dtype != ref.dtype:
        raise TypeError(f"{name} has dtype {t.dtype}, but x has dtype {ref.dtype}: use one dtype for all inputs")
    if t.device != ref.device:
        raise ValueError(f"{name} is on {t.device}, but x is on {ref.device}: put all inputs on one device")
    if t.dim() != 4:
        raise ValueError(f"{name} must be 4-D {_shape_doc(name)}, got shape {tuple(t.shape)}")
    if tuple(t.shape) != shape:
        raise ValueError(f"{name} has shape {tuple(t.shape)}, expected {shape} {_shape_doc(name)}")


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
        _check_tensor("sparse", sparse, x, (B, C, H, W))
        _check_tensor("sparse_weight", sparse_weight, x, (B, 1, H, W))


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
    check_options(kernel_size=kernel_size, dilation=dilation, iterations=iterations, center=center, padding=padding, inject=inject)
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
    _check_tensor("affinity", affinity, x, (B, K, H, W))
    if confidence is not None:
        _check_tensor("confidence", confidence, x, (B, 1, H, W))
    _check_sparse_pair(x, sparse, sparse_weight)


def check_dtype_supported(x: Tensor) -> None:
    if x.dtype not in (torch.float16, torch.bfloat16, torch.float32, torch.float64):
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
    check_int("dilation", dilation, 1)
    check_int("iterations", iterations, 0)
    check_choice("inject", inject, INJECTS)
    B, C, H, W = x.shape
    kk = kernel_size * kernel_size
    for name, t, channels, doc in (("affinity", affinity, kk, "(B,k*k,H,W)"), ("offset", offset, 2 * kk, "(B,2*k*k,H,W)")):
        if not isinstance(t, Tensor):
            raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
        if t.dim() != 4:
            raise ValueError(f"{name} must be 4-D {doc}, got shape {tuple(t.shape)}")
        _check_tensor(name, t, x, (B, channels, H, W))
    _check_sparse_pair(x, sparse, sparse_weight)
