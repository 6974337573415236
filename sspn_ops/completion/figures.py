"""Figures: the demo's comparison, the receptive fields, and colour-mapped depth previews.

matplotlib (Agg, no display needed) is imported inside the functions that draw, so importing
this module costs nothing; the preview uses OpenCV's colour map only.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional, Sequence, Union

import numpy as np

PathLike = Union[str, Path]


def _pyplot():
    try:
        import matplotlib
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError("figures need matplotlib: pip install matplotlib (or 'sspn_ops[complete]')") from exc
    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def depth_preview(depth: np.ndarray, *, vmin: Optional[float] = None, vmax: Optional[float] = None) -> np.ndarray:
    """(H,W) metres -> (H,W,3) uint8 BGR image (OpenCV's turbo map, near = blue); 0 stays black."""
    import cv2

    d = np.asarray(depth, np.float64)
    valid = np.isfinite(d) & (d > 0)
    lo = float(d[valid].min()) if vmin is None and valid.any() else (vmin or 0.0)
    hi = float(d[valid].max()) if vmax is None and valid.any() else (vmax or 1.0)
    scaled = np.clip((d - lo) / max(hi - lo, 1e-9), 0, 1)
    out = cv2.applyColorMap((scaled * 255).astype(np.uint8), cv2.COLORMAP_TURBO)
    out[~valid] = 0
    return out


def comparison_figure(
    path: PathLike,
    rgb: np.ndarray,
    points: np.ndarray,
    gt: np.ndarray,
    results: Sequence[tuple[str, np.ndarray, dict]],
    *,
    title: str = "",
    dpi: int = 80,
) -> Path:
    """Saves a 2-row figure: the ground truth and one depth per result on the top row (one
    colour scale, the ground truth's 2..98th percentile), the RGB image with the keypoints and
    each result's |error| against the ground truth on the bottom row (one error scale).

    ``results`` holds (label, (H,W) depth in metres, metrics dict with "rel", "d105", "rmse").
    """
    plt = _pyplot()
    valid = np.isfinite(gt) & (gt > 0)
    lo, hi = np.percentile(gt[valid], [2, 98])
    errors = [np.where(valid, np.abs(d - gt), np.nan) for _, d, _ in results]
    emax = float(np.nanpercentile(np.concatenate([e[valid] for e in errors]), 98)) or 1.0
    H, W = gt.shape
    cols = 1 + len(results)
    fig, axes = plt.subplots(
        2, cols, figsize=(3.3 * cols + 0.8, 2 * 3.3 * H / W + 1.0), squeeze=False, constrained_layout=True
    )
    for ax in axes.flat:
        ax.set_axis_off()
    depth_im = axes[0, 0].imshow(np.where(valid, gt, np.nan), cmap="turbo", vmin=lo, vmax=hi)
    axes[0, 0].set_title("ground truth", fontsize=9)
    axes[1, 0].imshow(rgb)
    axes[1, 0].scatter(points[:, 0], points[:, 1], s=2, c="lime", linewidths=0)
    axes[1, 0].set_title(f"RGB, {len(points)} keypoints", fontsize=9)
    for j, ((label, d, m), e) in enumerate(zip(results, errors), start=1):
        axes[0, j].imshow(d, cmap="turbo", vmin=lo, vmax=hi)
        axes[0, j].set_title(f"{label}\nREL {m['rel']:.3f}  δ1.05 {m['d105']:.1f}%  RMSE {m['rmse']:.2f} m", fontsize=8)
        err_im = axes[1, j].imshow(e, cmap="magma", vmin=0, vmax=emax)
        axes[1, j].set_title(f"|error|, {label.split(':')[0]}", fontsize=9)
    fig.colorbar(depth_im, ax=axes[0, :].tolist(), shrink=0.9, label="depth (m)")
    fig.colorbar(err_im, ax=axes[1, :].tolist(), shrink=0.9, label="|error| (m)")
    if title:
        fig.suptitle(title, fontsize=10)
    out = Path(path)
    fig.savefig(out, dpi=dpi)
    plt.close(fig)
    return out


def receptive_field_figure(path: PathLike, fields: Sequence, *, ratio: float, dpi: int = 80) -> Path:
    """Saves log10 of each impulse response (same axes, same colour scale) side by side."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(fields), figsize=(4.2 * len(fields), 4.4), squeeze=False, constrained_layout=True)
    logs = [np.log10(np.where(f.response.numpy() > 0, f.response.numpy(), np.nan)) for f in fields]
    lo = min(np.nanmin(l) for l in logs)
    hi = max(np.nanmax(l) for l in logs)
    for ax, f, l in zip(axes[0], fields, logs):
        im = ax.imshow(l, cmap="viridis", vmin=lo, vmax=hi)
        ax.set_title(f"{f.name}\nreached {f.area} px, widest {f.extent} px", fontsize=9)
        ax.set_axis_off()
    fig.colorbar(im, ax=axes[0].tolist(), shrink=0.8, label="log10 response")
    fig.suptitle(
        f"impulse response on a {fields[0].response.shape[1]}x{fields[0].response.shape[0]} image: "
        f"area ratio {ratio:.0f}x",
        fontsize=10,
    )
    out = Path(path)
    fig.savefig(out, dpi=dpi)
    plt.close(fig)
    return out
