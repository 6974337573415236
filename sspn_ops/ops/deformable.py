"""``deformable_propagate``: NLSPN-style propagation at learned offsets.

Backends: ``cpu`` (csrc/deformable/deformable.cpp), ``warp`` (backends/warp/deformable.py: CUDA, and
Warp's CPU device for tests) and ``reference``.
"""

from __future__ import annotations

from typing import Optional

from torch import Tensor

from ..backends.registry import select_backend
from ..spec.contract import check_deformable_call


def deformable_propagate(
    x: Tensor,
    affinity: Tensor,
    offset: Tensor,
    *,
    kernel_size: int = 3,
    dilation: int = 1,
    iterations: int = 1,
    sparse: Optional[Tensor] = None,
    sparse_weight: Optional[Tensor] = None,
    inject: str = "before",
    backend: Optional[str] = None,
) -> Tensor:
    """Propagation at learned offsets, as NLSPN's deformable-convolution step.

    Args:
        x: (B,C,H,W) initial state.
        affinity: (B,k*k,H,W) weight of each window position, centre included.
        offset: (B,2*k*k,H,W) learned (dy, dx) per window position, row-major (DCN layout),
            in pixels; samples are bilinear and a corner outside the image contributes 0
            (DCN's rule), so a finite offset however large reads 0 beyond the image. A sample
            whose offset is NaN or ±Inf (either component) is NaN, so is its pixel's output
            after that step (NaN propagates, as a NaN in x does). It reads no pixel: it passes
            no gradient to x or to its offset (that offset's gradient is 0), and the affinity's
            gradient there is NaN; after more steps the NaN state spreads to the gradients of
            whatever reads it (docs/design.md, "The op").
        kernel_size, dilation, iterations: as dilated_propagate (Python or NumPy integers;
            dilation·(k//2) + max(H, W) < 2^31).
        sparse, sparse_weight: (B,C,H,W), (B,1,H,W) or both None; blended "before" each step
            (NLSPN's preserve_input, not after the last) or "after" each step.
        backend: None (``cpu`` for CPU tensors when the extension is built, ``warp`` for CUDA
            tensors when warp-lang is installed, else the reference), "cpu", "warp" or
            "reference".

    Returns:
        (B,C,H,W), differentiable in x, affinity, offset, sparse and sparse_weight. The
        ``warp`` backward adds the state gradient with float atomics, as DCN's does, so reruns
        may differ in the last bits; under ``torch.use_deterministic_algorithms(True)`` it runs
        a deterministic (slower) gather instead. The ``cpu`` backward is always deterministic.
    """
    tensors = (x, affinity, offset, sparse, sparse_weight)
    options = (kernel_size, dilation, iterations, inject)
    options = check_deformable_call(tensors, options)
    return select_backend(backend, x.device, "deformable_propagate").deformable(tensors, options)
