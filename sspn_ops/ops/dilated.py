"""The public ``dilated_propagate``: check the arguments, choose a backend, run it."""

from __future__ import annotations

from typing import Optional

from torch import Tensor

from ..backends.registry import select_backend
from ..spec.contract import check_dilated_call


def dilated_propagate(
    x: Tensor,
    affinity: Tensor,
    *,
    kernel_size: int = 3,
    dilation: int = 1,
    iterations: int = 1,
    confidence: Optional[Tensor] = None,
    sparse: Optional[Tensor] = None,
    sparse_weight: Optional[Tensor] = None,
    center: str = "current",
    padding: str = "zeros",
    inject: str = "after",
    backend: Optional[str] = None,
) -> Tensor:
    """Confidence-weighted dilated spatial propagation (docs/design.md, "The op").

    Args:
        x: (B,C,H,W) the initial state x_0, e.g. depth in metres.
        affinity: (B,k*k-1,H,W) neighbour weights in gather form (pixel i takes
            ``affinity[:, n, i]`` from neighbour n; the centre weight is 1 - sum), or
            (B,k*k,H,W) with the centre weight given at channel k*k//2. Neighbours are the
            window positions at offsets ((u-k//2)·d, (v-k//2)·d), row-major.
        kernel_size: k, odd, at most 15. dilation: d >= 1, with d·(k//2) + max(H, W) < 2^31
            (the kernels index in 32-bit ints). iterations: steps, 0 to 2^31 - 1. Python or
            NumPy integers (any numbers.Integral but bool).
        confidence: (B,1,H,W) or None; multiplies each neighbour's weight by the
            confidence at that neighbour.
        sparse, sparse_weight: (B,C,H,W) and (B,1,H,W), or both None; each step blends
            ``sparse_weight * sparse + (1 - sparse_weight) * state``.
        center: "current" (centre term uses the current state: SSPN, NLSPN) or "initial"
            (uses x_0: CSPN, PENet).
        padding: "zeros" (outside neighbours give 0 and keep their weight, as unfold/DCN)
            or "replicate".
        inject: "after" each step, or "before" each step and not after the last (NLSPN).
        backend: None (fastest available for the device), "reference", "cpu", ...;
            see :func:`sspn_ops.available_backends`.

    Returns:
        (B,C,H,W) tensor in x's dtype, differentiable in every tensor argument.
    """
    tensors = (x, affinity, confidence, sparse, sparse_weight)
    options = (kernel_size, dilation, iterations, center, padding, inject)
    options = check_dilated_call(tensors, options)
    return select_backend(backend, x.device).dilated(tensors, options)
