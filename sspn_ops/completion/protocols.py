"""The inputs the completion benchmark gives a method, and how it scores the result.

Three inputs, as a user meets them (docs/completion.md, "The benchmark"):

- ``sift``: 500 SIFT keypoints where the ground truth is valid (SfM/SLAM-like points, which
  cluster on texture; weaker keypoints fill up where the strong ones are too few);
- ``uniform``: 500 pixels drawn uniformly from the valid ground truth (the NYUv2 protocol of
  Ma & Karaman's sparse-to-dense and most papers after it);
- ``beams``: the valid ground truth on every 4th row (about 5% of a KITTI frame), a simulated
  64-beam LiDAR scan; run on KITTI only.

Scores are taken on the valid ground-truth pixels that were not given as input, so that a
method gains nothing by copying its input through.
"""

from __future__ import annotations

from typing import Optional

import numpy as np

from ..metrics import depth_metrics
from .sampling import sift_keypoints_filled, sparse_from_depth, uniform_points

#: Input kinds, in the benchmark's column order.
INPUTS = ("sift", "uniform", "beams")
#: The number of points of the ``sift`` and ``uniform`` inputs.
POINTS = 500
#: The ``beams`` input keeps every BEAM_ROWS-th row.
BEAM_ROWS = 4


def applies(kind: str, dataset: str) -> bool:
    """Whether an input kind is run on a dataset: beams only on KITTI (a LiDAR scan)."""
    if kind not in INPUTS:
        raise ValueError(f"kind must be one of {INPUTS}, got {kind!r}")
    return kind != "beams" or dataset == "KITTI"


def make_input(
    kind: str, rgb: np.ndarray, depth: np.ndarray, *, points: int = POINTS, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Sparse input of one kind from a frame: ``(sparse, mask)``, (H,W) float32 metres and 0/1.

    Args:
        kind: one of :data:`INPUTS`.
        rgb: (H,W,3) uint8 image (SIFT runs on it).
        depth: (H,W) ground truth in metres, 0 = invalid; samples are taken only where valid.
        points: the number of points of ``sift`` and ``uniform``.
        seed: the uniform draw's seed.
    """
    if kind not in INPUTS:
        raise ValueError(f"kind must be one of {INPUTS}, got {kind!r}")
    valid = depth > 0
    if kind == "sift":
        xy, _ = sift_keypoints_filled(rgb, points, valid)
    elif kind == "uniform":
        xy = uniform_points(depth.shape, points, mask=valid, seed=seed)
    else:
        rows = np.zeros(depth.shape, bool)
        rows[::BEAM_ROWS] = True
        ys, xs = np.nonzero(valid & rows)
        xy = np.stack([xs, ys], 1)
    return sparse_from_depth(depth, xy)


def score(pred: np.ndarray, depth: np.ndarray, mask: np.ndarray, *, max_depth: Optional[float] = None) -> dict:
    """Metrics (:func:`sspn_ops.depth_metrics`) of ``pred`` over valid ``depth`` outside the input ``mask``."""
    return depth_metrics(pred, depth, mask=(mask == 0), max_depth=max_depth)
