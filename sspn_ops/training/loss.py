"""The multi-scale L1 depth loss of Sparse SPN (docs/design.md, "Models").

    loss = sum_s w_s · mean_{valid i} |d_s(i) - gt_s(i)|,   w_s = 1, 2, 3, 4 coarse to fine

``gt_s`` is the ground truth pooled to scale s by averaging its valid pixels (as the sparse
input is pooled, :func:`sspn_ops.pool_sparse`), and a coarse pixel is valid when any of the
fine pixels it covers is. With a single prediction this is the plain masked L1.
"""

from __future__ import annotations

from typing import Optional, Sequence, Union

import torch
from torch import Tensor

from ..ops.schedule import pool_sparse


def multiscale_l1_loss(
    predictions: Union[Tensor, Sequence[Tensor]],
    gt: Tensor,
    valid: Optional[Tensor] = None,
    *,
    weights: Optional[Sequence[float]] = None,
) -> Tensor:
    """Weighted sum over scales of the L1 error on valid pixels.

    Args:
        predictions: (B,1,h_s,w_s) depth per scale, coarse to fine (or one (B,1,H,W) tensor).
        gt: (B,1,H,W) ground-truth depth in metres.
        valid: (B,1,H,W), nonzero where gt is valid; default ``gt > 0`` (and finite).
        weights: per scale, coarse to fine; default 1, 2, ..., n.

    Returns:
        A scalar tensor (metres, weighted). Scales with no valid pixel contribute 0.
    """
    preds = [predictions] if isinstance(predictions, Tensor) else list(predictions)
    if not preds:
        raise ValueError("predictions must be a tensor or a non-empty list of tensors, one per scale")
    if gt.dim() != 4 or gt.shape[1] != 1:
        raise ValueError(f"gt must be (B,1,H,W), got shape {tuple(gt.shape)}")
    w = list(range(1, len(preds) + 1)) if weights is None else list(weights)
    if len(w) != len(preds):
        raise ValueError(f"weights has {len(w)} entries, expected {len(preds)} (one per scale)")
    finite = torch.isfinite(gt)
    gt = torch.where(finite, gt, torch.zeros_like(gt)).float()
    ok = (gt > 0) & finite if valid is None else (valid > 0) & (gt > 0) & finite
    ok = ok.float()
    total = gt.new_zeros(())
    for weight, p in zip(w, preds):
        if p.dim() != 4 or p.shape[:2] != gt.shape[:2]:
            raise ValueError(f"each prediction must be (B,1,h,w) with B={gt.shape[0]}, got shape {tuple(p.shape)}")
        size = tuple(p.shape[-2:])
        g, m = (gt, ok) if size == tuple(gt.shape[-2:]) else pool_sparse(gt, ok, size)
        m = (m > 0).float()
        err = ((p.float() - g).abs() * m).sum() / m.sum().clamp(min=1.0)
        total = total + weight * err
    return total
