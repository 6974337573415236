"""Datasets for training and evaluating depth completion.

- :class:`NYUv2H5`: NYUv2 in the sparse-to-dense h5 layout, centre crop 448x608;
- :class:`KittiDepthCompletion`: KITTI depth completion (uint16/256), bottom crop 1216x240;
- :class:`RGBDFolder`: a folder of RGB images and depth maps.

Sparse depth is drawn on the fly by a :class:`SparseSampler` (SIFT keypoints, cached; uniform
random; or KITTI's LiDAR), and training sets flip and colour-jitter with :class:`Augmentation`.
OpenCV and h5py are imported only when a frame is read.
"""

from __future__ import annotations

from typing import Any

from .augment import Augmentation
from .folder import RGBDFolder
from .frames import DepthFrames
from .kitti import KittiDepthCompletion
from .nyu import NYUv2H5
from .sampler import SAMPLINGS, SparseSampler

DATASETS = {"nyu": NYUv2H5, "kitti": KittiDepthCompletion, "folder": RGBDFolder}


def build_dataset(kind: str, root: Any, **kwargs: Any) -> DepthFrames:
    """``kind`` one of nyu, kitti, folder; ``root`` and keyword arguments as the class takes."""
    if kind not in DATASETS:
        raise ValueError(f"dataset must be one of {', '.join(DATASETS)}, got {kind!r}")
    return DATASETS[kind](root, **kwargs)


__all__ = [
    "Augmentation",
    "DATASETS",
    "DepthFrames",
    "KittiDepthCompletion",
    "NYUv2H5",
    "RGBDFolder",
    "SAMPLINGS",
    "SparseSampler",
    "build_dataset",
]
