"""Evaluating a depth-completion model: the paper's table (RMSE, REL, δ1.02/1.05/1.10)."""

from __future__ import annotations

from typing import Iterable, Optional

import torch
from torch import nn

from ..metrics import depth_metrics, format_metrics_table

#: The columns of the paper's NYUv2 table.
PAPER_METRICS = ("rmse", "rel", "d102", "d105", "d110")


@torch.no_grad()
def evaluate(
    model: nn.Module, batches: Iterable[dict], device: torch.device, *, progress: Optional[object] = None
) -> dict[str, float]:
    """Mean over images of every :func:`sspn_ops.depth_metrics` metric (ground truth > 0 only;
    an image with no valid ground-truth pixel is left out, NaN when every image is).

    ``batches`` yields dicts with rgb, sparse, mask, gt as the datasets of :mod:`sspn_ops.data`
    give them. The model is put in eval mode and back.
    """
    was_training = model.training
    model.eval()
    sums: dict[str, float] = {}
    counts: dict[str, int] = {}
    frames = 0
    try:
        for batch in batches:
            rgb, sparse, mask, gt = (batch[k].to(device) for k in ("rgb", "sparse", "mask", "gt"))
            pred = model(rgb, sparse, mask)["depth"]
            per_image = depth_metrics(pred, gt, reduce=False)
            n = int(rgb.shape[0])
            for k, v in per_image.items():
                # An image without valid ground truth gives NaN: it is left out of the mean
                # (counting it as 0 would pull every error towards 0).
                ok = ~torch.isnan(v)
                sums[k] = sums.get(k, 0.0) + float(v[ok].sum())
                counts[k] = counts.get(k, 0) + int(ok.sum())
            frames += n
            if progress is not None:
                progress.update(n)
    finally:
        model.train(was_training)
    if frames == 0:
        raise ValueError("the evaluation set is empty")
    return {k: (v / counts[k] if counts[k] else float("nan")) for k, v in sums.items()}


def paper_table(results: dict[str, dict[str, float]]) -> str:
    """A table of RMSE (m), REL and δ1.02/1.05/1.10 (%) with one row per entry of ``results``."""
    return format_metrics_table(results, names=PAPER_METRICS)
