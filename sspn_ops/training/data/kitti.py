"""KITTI depth completion: uint16 PNGs with depth·256 (0 = none), bottom-cropped to 1216x240.

Splits (``split``) and where their files are, under ``root`` (the folder the KITTI depth
downloads unpack into):

- ``train``, ``val``: the annotated tree,
  ``data_depth_annotated/<split>/<drive>/proj_depth/groundtruth/image_0{2,3}/<frame>.png`` and
  ``data_depth_velodyne/<split>/<drive>/proj_depth/velodyne_raw/image_0{2,3}/<frame>.png``, or
  both in one tree, ``<split>/<drive>/proj_depth/{groundtruth,velodyne_raw}/...`` (the layout
  NLSPN's and PENet's scripts make). The images are KITTI raw's,
  ``<rgb_root>/<date>/<drive>/image_0{2,3}/data/<frame>.png`` (or without the date), a separate
  download: ``rgb_root`` says where (default ``root/raw``).
- ``val_selection_cropped``: the 1000 frames papers report,
  ``depth_selection/val_selection_cropped/{image,velodyne_raw,groundtruth_depth}/`` with names
  ``<drive>_image_<frame>_image_02.png``, ``<drive>_velodyne_raw_<frame>_image_02.png``,
  ``<drive>_groundtruth_depth_<frame>_image_02.png``; ``root`` may also be that folder or
  ``depth_selection``.
- ``test``: the benchmark's ``depth_selection/test_depth_completion_anonymous/{image,velodyne_raw}``
  (no ground truth: gt is all 0, only predictions are of use).

Predictions (``prediction_name``) are uint16 PNGs ×256, the benchmark server's format, named as
the LiDAR input: the selection folders' file name, ``<drive>/image_0X/<frame>.png`` in the tree.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Optional, Union

import numpy as np

from ...completion.depth_io import read_depth, read_rgb
from .frames import DepthFrames
from .sampler import SparseSampler

KITTI_CROP = (240, 1216)
SPLITS = ("train", "val", "val_selection_cropped", "test")
#: The selection splits' folder names under depth_selection/.
SELECTION_FOLDERS = {"val_selection_cropped": "val_selection_cropped", "test": "test_depth_completion_anonymous"}
PathLike = Union[str, os.PathLike]


def _selection_folder(root: Path, split: str) -> Optional[Path]:
    name = SELECTION_FOLDERS[split]
    for c in (root, root / name, root / "depth_selection" / name):
        if (c / "image").is_dir() and (c / "velodyne_raw").is_dir():
            if split == "test" or (c / "groundtruth_depth").is_dir():
                return c
    return None


def default_split(root: PathLike, *, training: bool) -> str:
    """The split a root holds when none is named: a selection folder's own, else ``train`` for
    training and, for evaluation, ``val_selection_cropped`` where there is one, else ``val``."""
    root = Path(root)
    if (root / "image").is_dir() and (root / "velodyne_raw").is_dir():
        return "val_selection_cropped" if (root / "groundtruth_depth").is_dir() else "test"
    if training:
        return "train"
    return "val_selection_cropped" if _selection_folder(root, "val_selection_cropped") else "val"


class KittiDepthCompletion(DepthFrames):
    """Args: ``root`` (see the module docstring), ``split`` (one of :data:`SPLITS`; None: the
    root's, by :func:`default_split` for training), ``rgb_root`` (KITTI raw, for train and val;
    default ``root/raw``); sampling defaults to the LiDAR scan, the crop to the bottom 240x1216."""

    prediction_scale = 256.0

    def __init__(
        self,
        root: PathLike,
        *,
        split: Optional[str] = None,
        rgb_root: Optional[PathLike] = None,
        crop: Optional[tuple[int, int]] = KITTI_CROP,
        sampler: Optional[SparseSampler] = None,
        **kwargs,
    ):
        super().__init__(crop=crop, crop_at="bottom", sampler=sampler or SparseSampler("lidar"), **kwargs)
        root = Path(root)
        if not root.is_dir():
            raise FileNotFoundError(f"KITTI root not found: {str(root)!r}")
        split = default_split(root, training=True) if split is None else split
        if split not in SPLITS:
            raise ValueError(f"KITTI split must be one of {', '.join(SPLITS)}, got {split!r}")
        self.split = split
        # (rgb, lidar, gt or None, prediction name)
        self.frames: list[tuple[Path, Path, Optional[Path], str]] = []
        if split in SELECTION_FOLDERS:
            self._list_selection(root, split)
        else:
            self._list_tree(root, split, Path(rgb_root) if rgb_root is not None else root / "raw")
        self.names = [str(gt if gt is not None else lidar) for _, lidar, gt, _ in self.frames]
        # Check the first frame's files now: a wrong root or rgb_root fails here, not mid-epoch.
        rgb, lidar, _, _ = self.frames[0]
        if not rgb.is_file():
            hint = (
                " (set rgb_root / --rgb-root to KITTI raw: <date>/<drive>/image_02/data/)"
                if split in ("train", "val")
                else ""
            )
            raise FileNotFoundError(f"KITTI image not found: {str(rgb)!r}{hint}")
        if self.sampler.sampling == "lidar" and not lidar.is_file():
            raise FileNotFoundError(f"KITTI velodyne_raw input not found: {str(lidar)!r}")

    def _list_selection(self, root: Path, split: str) -> None:
        folder = _selection_folder(root, split)
        if folder is None:
            need = "image/, velodyne_raw/" + (", groundtruth_depth/" if split != "test" else "")
            raise FileNotFoundError(
                f"no KITTI {split} frames under {str(root)!r}: expected {need} in it, in "
                f"{SELECTION_FOLDERS[split]}/ or in depth_selection/{SELECTION_FOLDERS[split]}/"
            )
        for lidar in sorted((folder / "velodyne_raw").glob("*.png")):
            if split == "test":
                self.frames.append((folder / "image" / lidar.name, lidar, None, lidar.name))
                continue
            gt = folder / "groundtruth_depth" / lidar.name.replace("_velodyne_raw_", "_groundtruth_depth_", 1)
            rgb = folder / "image" / lidar.name.replace("_velodyne_raw_", "_image_", 1)
            self.frames.append((rgb, lidar, gt, lidar.name))
        if not self.frames:
            raise FileNotFoundError(f"no .png files in {str(folder / 'velodyne_raw')!r}")

    def _list_tree(self, root: Path, split: str, rgb_root: Path) -> None:
        pattern = "*/proj_depth/groundtruth/image_0[23]/*.png"
        annotated, velodyne = root / "data_depth_annotated" / split, root / "data_depth_velodyne" / split
        if not annotated.is_dir() and (root / split).is_dir():
            annotated = velodyne = root / split  # one merged tree
        for gt in sorted(annotated.glob(pattern)):
            drive, cam = gt.parts[-5], gt.parts[-2]
            lidar = velodyne / drive / "proj_depth" / "velodyne_raw" / cam / gt.name
            candidates = [
                rgb_root / drive[:10] / drive / cam / "data" / gt.name,
                rgb_root / drive / cam / "data" / gt.name,
            ]
            rgb = next((c for c in candidates if c.is_file()), candidates[0])
            self.frames.append((rgb, lidar, gt, f"{drive}/{cam}/{gt.name}"))
        if not self.frames:
            raise FileNotFoundError(
                f"no KITTI {split} frames under {str(root)!r}: expected data_depth_annotated/{split}/"
                f"{pattern} (or {split}/{pattern})"
            )

    def prediction_name(self, index: int) -> str:
        return self.frames[index][3]

    def load(self, index: int):
        rgb_path, lidar_path, gt_path, _ = self.frames[index]
        rgb = read_rgb(rgb_path)
        gt = read_depth(gt_path, 256.0) if gt_path is not None else np.zeros(rgb.shape[:2], np.float32)
        lidar = read_depth(lidar_path, 256.0) if lidar_path.is_file() else None
        for name, m in (("groundtruth", gt), ("velodyne_raw", lidar)):
            if m is not None and m.shape != rgb.shape[:2]:
                shapes = f"{m.shape[1]}x{m.shape[0]} but the image {rgb.shape[1]}x{rgb.shape[0]}"
                raise ValueError(f"{lidar_path.name}: {name} is {shapes}")
        return rgb, gt, lidar
