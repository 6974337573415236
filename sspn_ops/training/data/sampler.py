"""Where the sparse depth of a training frame comes from, drawn on the fly.

- ``keypoint``: up to ``points`` SIFT keypoints (OpenCV, grayscale) on pixels with valid ground
  truth, the paper's setting. SIFT costs tens of milliseconds a frame and the crop it runs on is
  the same every epoch, so the points are cached: in memory, and on disk under ``cache_dir``
  (shared by DataLoader workers, processes and runs).
- ``random``: ``points`` pixels drawn uniformly from the valid ground truth; new points every
  epoch in training, fixed ones (the sample's index as the seed) in evaluation. Cheap, not cached.
- ``lidar``: the frame's own sparse map (KITTI's velodyne_raw).
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import Optional, Union

import numpy as np

from ...completion.sampling import sift_keypoints, sparse_from_depth, uniform_points

SAMPLINGS = ("keypoint", "random", "lidar")


class SparseSampler:
    """Draws sparse depth from a frame. ``points`` caps the number of samples (800 as the paper)."""

    def __init__(
        self, sampling: str = "keypoint", points: int = 800, *, cache_dir: Optional[Union[str, os.PathLike]] = None
    ):
        if sampling not in SAMPLINGS:
            raise ValueError(f"sampling must be one of {', '.join(SAMPLINGS)}, got {sampling!r}")
        if isinstance(points, bool) or not isinstance(points, int) or points < 1:
            raise ValueError(f"points must be an integer >= 1, got {points!r}")
        self.sampling, self.points = sampling, points
        self.cache_dir = None if cache_dir is None else Path(cache_dir)
        self._memory: dict[str, np.ndarray] = {}
        self.detections = 0  # SIFT runs (cache misses), for tests and logs

    def __call__(
        self, rgb: np.ndarray, gt: np.ndarray, *, key: str, seed: tuple[int, ...], lidar: Optional[np.ndarray] = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """rgb (H,W,3) uint8, gt (H,W) metres -> (sparse, mask), both (H,W) float32.

        ``key`` names the frame and its crop (for the cache); ``seed`` seeds random sampling.
        """
        if self.sampling == "lidar":
            if lidar is None:
                raise ValueError(
                    "sampling 'lidar' needs a dataset with its own sparse depth (KITTI velodyne_raw); "
                    "use 'keypoint' or 'random'"
                )
            mask = (lidar > 0).astype(np.float32)
            return (lidar * mask).astype(np.float32), mask
        valid = gt > 0
        if self.sampling == "random":
            points = uniform_points(
                gt.shape, self.points, seed=int(np.random.SeedSequence(seed).generate_state(1)[0]), mask=valid
            )
        else:
            points = self._keypoints(rgb, valid, key)
        return sparse_from_depth(gt, points)

    def _keypoints(self, rgb: np.ndarray, valid: np.ndarray, key: str) -> np.ndarray:
        name = hashlib.sha1(f"sift{self.points}:{key}".encode()).hexdigest()[:20]
        if name in self._memory:
            return self._memory[name]
        path = None if self.cache_dir is None else self.cache_dir / f"{name}.npy"
        if path is not None and path.is_file():
            points = np.load(path)
        else:
            points = sift_keypoints(rgb, self.points, mask=valid)
            self.detections += 1
            if path is not None:
                path.parent.mkdir(parents=True, exist_ok=True)
                tmp = path.with_suffix(f".{os.getpid()}.tmp.npy")
                np.save(tmp, points)
                os.replace(tmp, path)  # atomic: workers racing on one frame write the same points
        self._memory[name] = points
        return points
