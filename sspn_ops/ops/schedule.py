"""The SSPN coarse-to-fine schedule built on ``dilated_propagate``.

Paper defaults: 4 scales (1/8, 1/4, 1/2, 1), 8 iterations per scale, dilation 2 at the coarsest
scale and +1 per finer scale, bilinear upsampling between scales, sparse depth re-injected at
every scale.
"""

from __future__ import annotations

from typing import Optional, Sequence, Union

import torch
import torch.nn.functional as F
from torch import Tensor

from ..spec.contract import check_int, is_int
from .dilated import dilated_propagate

TensorOrList = Union[Tensor, Sequence[Tensor], None]


def pool_sparse(sparse: Tensor, weight: Tensor, size: tuple[int, int]) -> tuple[Tensor, Tensor]:
    """Pools sparse input (B,C,H,W) and its weight (B,1,H,W) to ``size`` = (h, w).

    Each coarse cell takes the mean of the valid (weight > 0) samples it covers, and the weight
    the mean of their weights, so that no keypoint is lost and no empty cell is invented. Fine
    pixel (r, c) belongs to cell (r*h // H, c*w // W): the cells tile the image without
    overlap for any size, not only exact divisors (adaptive pooling would count a sample on a
    cell boundary twice).
    """
    if sparse.dim() != 4:
        raise ValueError(f"sparse must be 4-D (B,C,H,W), got shape {tuple(sparse.shape)}")
    B, C, H, W = sparse.shape
    if tuple(weight.shape) != (B, 1, H, W):
        raise ValueError(f"weight must have shape {(B, 1, H, W)} (sparse's, one channel), got {tuple(weight.shape)}")
    if len(size) != 2:
        raise ValueError(f"size must be (h, w), got {size!r}")
    h, w = size
    check_int("size[0]", h, 1)
    check_int("size[1]", w, 1)
    valid = (weight > 0).to(sparse.dtype)
    # One stack, one reduction: the valid count, the valid values, the valid weights.
    stack = torch.cat([valid, sparse * valid, weight * valid], dim=1)
    if H % h == 0 and W % w == 0:
        # Cells of equal size (the usual power-of-two scales): a reshape and a sum, with no
        # atomics, so the result is deterministic on the GPU and a few kernels cheaper.
        kh, kw = H // h, W // w
        if 0 < kh * kw <= 64:  # (an empty image has no cell to pool: the reshape handles it)
            # Sum pooling (a divisor of 1) walks the rows once: 2-3x faster than the strided
            # reduction of the reshape for small cells, also without atomics.
            sums = F.avg_pool2d(stack, (kh, kw), divisor_override=1)
        else:
            sums = stack.reshape(B, C + 2, h, kh, w, kw).sum(dim=(3, 5))
    else:
        dev = sparse.device
        rows = torch.arange(H, device=dev) * h // H
        cols = torch.arange(W, device=dev) * w // W
        cell = (rows[:, None] * w + cols[None, :]).reshape(1, 1, H * W)
        flat = stack.reshape(B, C + 2, H * W)
        sums = flat.new_zeros(B, C + 2, h * w).scatter_add(2, cell.expand_as(flat), flat).reshape(B, C + 2, h, w)
    count = sums[:, :1]
    safe = torch.where(count > 0, count, torch.ones_like(count))
    return (sums[:, 1 : 1 + C] / safe).to(sparse.dtype), (sums[:, 1 + C :] / safe).to(weight.dtype)


def pool_to_sizes(
    sparse: Tensor, weight: Tensor, sizes: Sequence[tuple[int, int]]
) -> tuple[list[Tensor], list[Tensor]]:
    """Sparse input (B,C,H,W) and its weight (B,1,H,W) at each size (h, w), by :func:`pool_sparse`
    (the tensors themselves where the size is H x W): the per-scale lists
    :func:`coarse_to_fine_propagate` builds from full-resolution tensors."""
    pooled = [
        pool_sparse(sparse, weight, s) if tuple(sparse.shape[-2:]) != tuple(s) else (sparse, weight) for s in sizes
    ]
    return [p[0] for p in pooled], [p[1] for p in pooled]


def default_dilations(scales: int, coarsest: int = 2) -> list[int]:
    """Dilation per scale, coarse to fine: ``coarsest`` at the coarsest scale, +1 per finer one."""
    return [coarsest + s for s in range(scales)]


def _per_scale(name: str, value: TensorOrList, sizes: list[tuple[int, int]]) -> list[Optional[Tensor]]:
    if value is None:
        return [None] * len(sizes)
    if isinstance(value, Tensor):
        return [
            value
            if tuple(value.shape[-2:]) == s
            else F.interpolate(value, size=s, mode="bilinear", align_corners=False)
            for s in sizes
        ]
    items = list(value)
    if len(items) != len(sizes):
        raise ValueError(f"{name} has {len(items)} entries, expected one per scale ({len(sizes)})")
    return items


def coarse_to_fine_propagate(
    initial: Tensor,
    affinities: Sequence[Tensor],
    *,
    confidences: TensorOrList = None,
    sparse: TensorOrList = None,
    sparse_weight: TensorOrList = None,
    iterations: Union[int, Sequence[int]] = 8,
    dilations: Optional[Sequence[int]] = None,
    kernel_size: int = 3,
    center: str = "current",
    padding: str = "zeros",
    inject: str = "after",
    backend: Optional[str] = None,
    return_all: bool = False,
) -> Union[Tensor, list[Tensor]]:
    """Runs the SSPN schedule from the coarsest scale to the finest.

    Args:
        initial: (B,C,h0,w0) initial state at the coarsest scale (the first affinity's size).
        affinities: one (B,K,h_s,w_s) per scale, coarse to fine.
        confidences: one (B,1,h_s,w_s) per scale, a single map (resized bilinearly), or None.
        sparse, sparse_weight: full-resolution (B,C,H,W) and (B,1,H,W) tensors, pooled to each
            scale with :func:`pool_sparse`, or lists with one tensor per scale, or None.
        iterations: per scale (one int for all). dilations: per scale, coarse to fine
            (default 2, 3, 4, ...).
        return_all: also return the result of every scale (for a multi-scale loss).

    Returns:
        The finest result (B,C,H,W), or the list of per-scale results, coarse to fine.
    """
    if isinstance(affinities, Tensor) or len(affinities) == 0:
        raise TypeError("affinities must be a non-empty list of (B,K,h,w) tensors, one per scale")
    n = len(affinities)
    sizes = [tuple(a.shape[-2:]) for a in affinities]
    its = [iterations] * n if is_int(iterations) else list(iterations)
    dil = default_dilations(n) if dilations is None else list(dilations)
    if len(its) != n:
        raise ValueError(f"iterations has {len(its)} entries, expected {n} (one per scale)")
    if len(dil) != n:
        raise ValueError(f"dilations has {len(dil)} entries, expected {n} (one per scale)")
    for i, d in zip(its, dil):
        check_int("iterations", i, 0)
        check_int("dilations", d, 1)
    if tuple(initial.shape[-2:]) != sizes[0]:
        raise ValueError(f"initial has size {tuple(initial.shape[-2:])}, but the coarsest affinity has {sizes[0]}")

    def kind(v: object) -> str:
        return "None" if v is None else ("a tensor" if isinstance(v, Tensor) else "a list")

    if (sparse is None) != (sparse_weight is None):
        raise ValueError(
            f"sparse and sparse_weight must be given together, got sparse {kind(sparse)} and "
            f"sparse_weight {kind(sparse_weight)}"
        )
    if sparse is not None and isinstance(sparse, Tensor) != isinstance(sparse_weight, Tensor):
        # A full-resolution tensor would be resized bilinearly instead of pooled by its weight.
        raise ValueError(
            f"sparse and sparse_weight must both be full-resolution tensors (pooled here) or both lists "
            f"(one per scale), got sparse {kind(sparse)} and sparse_weight {kind(sparse_weight)}"
        )
    confs = _per_scale("confidences", confidences, sizes)
    if isinstance(sparse, Tensor) and isinstance(sparse_weight, Tensor):
        sps, sws = pool_to_sizes(sparse, sparse_weight, sizes)
    else:
        sps = _per_scale("sparse", sparse, sizes)
        sws = _per_scale("sparse_weight", sparse_weight, sizes)
    results = []
    state = initial
    for s in range(n):
        if s > 0:
            state = F.interpolate(state, size=sizes[s], mode="bilinear", align_corners=False)
        state = dilated_propagate(
            state,
            affinities[s],
            kernel_size=kernel_size,
            dilation=dil[s],
            iterations=its[s],
            confidence=confs[s],
            sparse=sps[s],
            sparse_weight=sws[s],
            center=center,
            padding=padding,
            inject=inject,
            backend=backend,
        )
        results.append(state)
    return results if return_all else results[-1]
