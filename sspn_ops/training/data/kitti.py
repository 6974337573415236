"""KITTI depth completion: uint16 PNGs with depth·256 (0 = none), bottom-cropped to 1216x240.

Two layouts are read:

- the selection folders (``depth_selection/val_selection_cropped``): ``image/``,
  ``velodyne_raw/``, ``groundtruth_depth/`` with names ``<drive>_image_<frame>_image_02.png``,
  ``<drive>_velodyne_raw_<frame>_image_02.png``, ``<drive>_groundtruth_depth_<frame>_image_02.png``;
- the training tree: ``data_depth_annotated/<split>/<drive>/proj_depth/groundtruth/image_0X/<frame>.png``,
  ``data_depth_velodyne/<split>/<drive>/proj_depth/velodyne_raw/image_0X/<frame>.png`` and the
  images from KITTI raw, ``<rgb_root>/<date>/<drive>/image_0X/data/<frame>.png`` (or without the date).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Optional, Union

from ...completion.depth_io import read_depth, read_rgb
from .frames import DepthFrames
from .sampler import SparseSampler

KITTI_CROP = (240, 1216)


class KittiDepthCompletion(DepthFrames):
    """Args: ``root`` (a selection folder, or the folder holding data_depth_annotated and
    data_depth_velodyne), ``split`` ("train" or "val", the training tree only), ``rgb_root``
    (KITTI raw; default ``root/raw``); sampling defaults to the LiDAR scan."""

    def __init__(
        self,
        root: Union[str, os.PathLike],
        *,
        split: str = "train",
        rgb_root: Optional[Union[str, os.PathLike]] = None,
        crop: Optional[tuple[int, int]] = KITTI_CROP,
        sampler: Optional[SparseSampler] = None,
        **kwargs,
    ):
        super().__init__(crop=crop, crop_at="bottom", sampler=sampler or SparseSampler("lidar"), **kwargs)
        root = Path(root)
        if not root.is_dir():
            raise FileNotFoundError(f"KITTI root not found: {str(root)!r}")
        self.triples: list[tuple[Path, Path, Path]] = []
        if (root / "groundtruth_depth").is_dir():
            for gt in sorted((root / "groundtruth_depth").glob("*.png")):
                self.triples.append(
                    (
                        root / "image" / gt.name.replace("_groundtruth_depth_", "_image_", 1),
                        root / "velodyne_raw" / gt.name.replace("_groundtruth_depth_", "_velodyne_raw_", 1),
                        gt,
                    )
                )
        else:
            rgb_root = Path(rgb_root) if rgb_root is not None else root / "raw"
            annotated = root / "data_depth_annotated" / split
            for gt in sorted(annotated.glob("*/proj_depth/groundtruth/image_0[23]/*.png")):
                drive, cam = gt.parts[-5], gt.parts[-2]
                lidar = root / "data_depth_velodyne" / split / drive / "proj_depth" / "velodyne_raw" / cam / gt.name
                candidates = [
                    rgb_root / drive[:10] / drive / cam / "data" / gt.name,
                    rgb_root / drive / cam / "data" / gt.name,
                ]
                rgb = next((c for c in candidates if c.is_file()), candidates[0])
                self.triples.append((rgb, lidar, gt))
        if not self.triples:
            raise FileNotFoundError(
                f"no KITTI depth-completion frames under {str(root)!r}: expected groundtruth_depth/ "
                f"(selection layout) or data_depth_annotated/{split}/*/proj_depth/groundtruth/"
            )
        self.names = [str(t[2]) for t in self.triples]

    def load(self, index: int):
        rgb_path, lidar_path, gt_path = self.triples[index]
        rgb = read_rgb(rgb_path)
        gt = read_depth(gt_path, 256.0)
        lidar = read_depth(lidar_path, 256.0) if lidar_path.is_file() else None
        for name, m in (("groundtruth", gt), ("velodyne_raw", lidar)):
            if m is not None and m.shape != rgb.shape[:2]:
                raise ValueError(
                    f"{gt_path.name}: {name} is {m.shape[1]}x{m.shape[0]} but the image {rgb.shape[1]}x{rgb.shape[0]}"
                )
        return rgb, gt, lidar
