"""Depth-completion error metrics over valid pixels, vectorised and batch-aware.

For prediction p and ground truth g (metres), over the N valid pixels of each image
(g > 0 and finite, and within ``mask`` if given):

    RMSE   = sqrt( mean (p - g)^2 )                      metres
    MAE    = mean |p - g|                                metres
    REL    = mean |p - g| / g                            unitless (a.k.a. AbsRel)
    δτ     = 100 · mean[ max(p/g, g/p) < τ ]             percent, τ in 1.02, 1.05, 1.10, 1.25, 1.25², 1.25³
    iRMSE  = sqrt( mean (1000/p - 1000/g)^2 )            1/km   (KITTI)
    iMAE   = mean |1000/p - 1000/g|                      1/km   (KITTI)
    RMSE_mm, MAE_mm = 1000 · RMSE, 1000 · MAE            millimetres (KITTI's unit)

A prediction <= 0 counts as a ratio of infinity for δτ (it is never within any τ), and its
inverse depth is taken as 0 for iRMSE/iMAE (KITTI's devkit clamps the same way).
"""

from __future__ import annotations

from typing import Optional, Union

import numpy as np
import torch
from torch import Tensor

THRESHOLDS = {"d102": 1.02, "d105": 1.05, "d110": 1.10, "d125": 1.25, "d125_2": 1.25**2, "d125_3": 1.25**3}
NAMES = ("rmse", "mae", "rel", *THRESHOLDS, "rmse_mm", "mae_mm", "irmse", "imae")
LABELS = {
    "rmse": "RMSE m",
    "mae": "MAE m",
    "rel": "REL",
    "d102": "δ1.02 %",
    "d105": "δ1.05 %",
    "d110": "δ1.10 %",
    "d125": "δ1.25 %",
    "d125_2": "δ1.25² %",
    "d125_3": "δ1.25³ %",
    "rmse_mm": "RMSE mm",
    "mae_mm": "MAE mm",
    "irmse": "iRMSE 1/km",
    "imae": "iMAE 1/km",
}

ArrayLike = Union[Tensor, np.ndarray]


def _as_batch(name: str, value: ArrayLike) -> Tensor:
    if isinstance(value, np.ndarray):
        value = torch.from_numpy(np.ascontiguousarray(value))
    if not isinstance(value, Tensor):
        raise TypeError(f"{name} must be a torch tensor or numpy array, got {type(value).__name__}")
    t = value.detach().to(torch.float64)
    if t.dim() == 2:
        return t[None]
    if t.dim() == 4 and t.shape[1] == 1:
        return t[:, 0]
    if t.dim() == 3:
        return t
    raise ValueError(f"{name} must be (H,W), (B,H,W) or (B,1,H,W), got shape {tuple(value.shape)}")


def depth_metrics(
    pred: ArrayLike, gt: ArrayLike, mask: Optional[ArrayLike] = None, *, reduce: bool = True
) -> dict[str, Union[float, Tensor]]:
    """Computes every metric of the module docstring.

    Args:
        pred, gt: (H,W), (B,H,W) or (B,1,H,W) depth in metres (tensors or arrays, same shape).
        mask: optional, same shape; pixels where it is 0 are left out.
        reduce: True averages the per-image values over the batch and returns floats;
            False returns a (B,) float64 tensor per metric.

    Returns:
        dict name -> value, names in :data:`NAMES` (δ in percent). An image with no valid
        pixel gives NaN.
    """
    p, g = _as_batch("pred", pred), _as_batch("gt", gt)
    if p.shape != g.shape:
        raise ValueError(f"pred and gt must have the same shape, got {tuple(pred.shape)} and {tuple(gt.shape)}")
    valid = torch.isfinite(g) & (g > 0)
    if mask is not None:
        m = _as_batch("mask", mask)
        if m.shape != g.shape:
            raise ValueError(f"mask must have gt's shape {tuple(gt.shape)}, got {tuple(mask.shape)}")
        valid &= m != 0
    v = valid.to(torch.float64)
    n = v.flatten(1).sum(1)
    safe_g = torch.where(valid, g, torch.ones_like(g))
    safe_p = torch.where(torch.isfinite(p), p, torch.zeros_like(p))

    def mean(t: Tensor) -> Tensor:
        return (torch.where(valid, t, torch.zeros_like(t))).flatten(1).sum(1) / n

    err = safe_p - safe_g
    out: dict[str, Tensor] = {"rmse": mean(err**2).sqrt(), "mae": mean(err.abs()), "rel": mean(err.abs() / safe_g)}
    pos = safe_p > 0
    ratio = torch.where(
        pos,
        torch.maximum(safe_p / safe_g, safe_g / torch.where(pos, safe_p, torch.ones_like(safe_p))),
        torch.full_like(safe_p, float("inf")),
    )
    for name, tau in THRESHOLDS.items():
        out[name] = 100.0 * mean((ratio < tau).to(torch.float64))
    out["rmse_mm"] = 1000.0 * out["rmse"]
    out["mae_mm"] = 1000.0 * out["mae"]
    inv_err = (
        torch.where(pos, 1000.0 / torch.where(pos, safe_p, torch.ones_like(safe_p)), torch.zeros_like(safe_p))
        - 1000.0 / safe_g
    )
    out["irmse"] = mean(inv_err**2).sqrt()
    out["imae"] = mean(inv_err.abs())
    if not reduce:
        return out
    return {k: float(val.mean()) for k, val in out.items()}


def format_metrics_table(
    rows: dict[str, dict[str, float]],
    names: tuple[str, ...] = ("rel", "rmse", "mae", "d102", "d105", "d110", "d125"),
    extra: Optional[dict[str, dict[str, str]]] = None,
) -> str:
    """Formats ``{row label: metrics}`` (and optional extra string columns) as a plain-text table."""
    extra = extra or {}
    extra_cols = list(dict.fromkeys(c for e in extra.values() for c in e))
    header = ["method"] + [LABELS[n] for n in names] + extra_cols
    body = []
    for label, m in rows.items():
        cells = [label]
        for n in names:
            val = m[n]
            cells.append(f"{val:.3f}" if n in ("rel", "rmse", "mae") else f"{val:.1f}")
        cells += [extra.get(label, {}).get(c, "") for c in extra_cols]
        body.append(cells)
    widths = [max(len(r[i]) for r in [header] + body) for i in range(len(header))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in [header] + body]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)
