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
Each metric is computed per image and then averaged over images, as KITTI's devkit
(``evaluate_depth.cpp``) does; its depth errors are in metres and its inverse-depth errors in
1/m, which the benchmark reports ×1000 (mm, 1/km): 1/(depth in km) = 1000/(depth in metres).

Tables: each dataset's literature reports its own columns in its own order, :data:`TABLES`
holds them (one definition for ``sspn-ops eval``, ``train``, ``complete --gt`` and ``demo``):

    nyu     RMSE m, MAE m, REL, δ1.02, δ1.05, δ1.10, δ1.25, δ1.25², δ1.25³ (%)
    kitti   RMSE mm, MAE mm, iRMSE 1/km, iMAE 1/km, REL
"""

from __future__ import annotations

import numbers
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

#: Columns of each dataset's table, in the order its papers print them.
TABLES: dict[str, tuple[str, ...]] = {
    "nyu": ("rmse", "mae", "rel", "d102", "d105", "d110", "d125", "d125_2", "d125_3"),
    "kitti": ("rmse_mm", "mae_mm", "irmse", "imae", "rel"),
}
#: Decimals printed per metric (δ and anything not listed: 1).
DECIMALS = {"rmse": 3, "mae": 3, "rel": 3, "rmse_mm": 1, "mae_mm": 1, "irmse": 2, "imae": 2}
#: Units per metre of KITTI's uint16 depth PNGs: a depth file at this scale is KITTI data.
KITTI_DEPTH_SCALE = 256.0

ArrayLike = Union[Tensor, np.ndarray]


def check_table(table: str) -> str:
    """``table`` if it names one of :data:`TABLES`, else a ValueError naming the choices."""
    if table not in TABLES:
        raise ValueError(f"metrics table must be one of {', '.join(TABLES)}, got {table!r}")
    return table


def table_for_depth_scale(depth_scale: Optional[float], explicit: Optional[str] = None) -> str:
    """The table for depth files of ``depth_scale`` units per metre: ``explicit`` if given, else
    kitti for KITTI's 256, nyu otherwise."""
    if explicit is not None:
        return check_table(explicit)
    return "kitti" if depth_scale == KITTI_DEPTH_SCALE else "nyu"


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
    pred: ArrayLike,
    gt: ArrayLike,
    mask: Optional[ArrayLike] = None,
    *,
    reduce: bool = True,
    max_depth: Optional[float] = None,
) -> dict[str, Union[float, Tensor]]:
    """Computes every metric of the module docstring.

    Args:
        pred, gt: (H,W), (B,H,W) or (B,1,H,W) depth in metres (tensors or arrays, same shape).
        mask: optional, same shape; pixels where it is 0 are left out.
        max_depth: metres; ground truth beyond it is left out too (a protocol's cap), None: no cap.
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
    if max_depth is not None:
        # Any real number but a bool, as the op's contract takes scalars (NumPy's np.float32 too).
        if not (isinstance(max_depth, numbers.Real) and not isinstance(max_depth, bool) and max_depth > 0):
            raise ValueError(f"max_depth must be a positive number of metres or None, got {max_depth!r}")
        valid &= g <= max_depth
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


def format_value(name: str, value: float) -> str:
    """One metric as the tables print it (:data:`DECIMALS`)."""
    return f"{value:.{DECIMALS.get(name, 1)}f}"


def format_metrics_table(
    rows: dict[str, dict[str, float]],
    names: Optional[tuple[str, ...]] = None,
    extra: Optional[dict[str, dict[str, str]]] = None,
    *,
    table: Optional[str] = None,
) -> str:
    """Formats ``{row label: metrics}`` (and optional extra string columns) as a plain-text table.

    The columns are ``names`` if given, else those of ``table`` (:data:`TABLES`, default nyu).
    """
    if names is None:
        names = TABLES[check_table(table or "nyu")]
    extra = extra or {}
    extra_cols = list(dict.fromkeys(c for e in extra.values() for c in e))
    header = ["method"] + [LABELS[n] for n in names] + extra_cols
    body = []
    for label, m in rows.items():
        cells = [label] + [format_value(n, m[n]) for n in names]
        cells += [extra.get(label, {}).get(c, "") for c in extra_cols]
        body.append(cells)
    widths = [max(len(r[i]) for r in [header] + body) for i in range(len(header))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in [header] + body]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def format_metrics_line(metrics: dict[str, float], table: str = "nyu") -> str:
    """``table``'s columns on one line: ``RMSE m 0.123, MAE m 0.045, ...`` (training logs)."""
    return ", ".join(f"{LABELS[n]} {format_value(n, metrics[n])}" for n in TABLES[check_table(table)])
