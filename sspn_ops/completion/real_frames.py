"""The real RGB-D frames the completion benchmark scores on, decoded from their datasets' formats.

Each dataset stores depth its own way (docs/completion.md, "The benchmark"): NYUv2 and SUN RGB-D
PNGs in millimetres (SUN with its 16-bit rotation), TUM in 1/5000 m, KITTI in 1/256 m, Open3D's
NYU sample as little-endian Kinect disparity, the HoloLens sequence in millimetres. This module
turns a folder laid out like the project's shared data into ``Frame`` records, and skips any
part that is missing, so that a partial copy still gives a benchmark.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Union

import numpy as np

from .depth_io import read_depth, read_rgb

PathLike = Union[str, Path]

#: HoloLens views scored by default: two of the 40 registered frames, 10 frames apart (the
#: benchmark's; its tables in docs/completion.md were measured on these).
HOLOLENS_VIEWS = ("00192", "00222")


@dataclass
class Frame:
    """One scored frame: ``rgb`` (H,W,3) uint8, ``depth`` (H,W) float32 metres, 0 = no ground truth."""

    name: str
    dataset: str
    rgb: np.ndarray
    depth: np.ndarray


def open3d_nyu_depth(path: PathLike) -> np.ndarray:
    """Open3D's ``NYU_depth.pgm``: little-endian Kinect disparity; metres = 351.3 / (1092.5 - raw),
    raw >= 2047 invalid."""
    import cv2

    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise ValueError(f"path {str(path)!r} is not a readable PGM image")
    raw = raw.byteswap().astype(np.float64)
    # Raw values past 1092.5 (but below 2047) would decode to negative depth: invalid too.
    d = np.where(raw < 2047, 351.3 / (1092.5 - raw), 0)
    return np.where(d > 0, d, 0).astype(np.float32)


def sun_depth(path: PathLike) -> np.ndarray:
    """SUN RGB-D depth PNG: 16 bits rotated right by 3 (``(v >> 3) | (v << 13)``), then millimetres."""
    import cv2

    v = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if v is None or v.dtype != np.uint16:
        raise ValueError(f"path {str(path)!r} is not a 16-bit PNG")
    d = ((v >> 3) | (v << 13)).astype(np.float32) / 1000.0
    return d


def real_frames(shared: PathLike, *, hololens_views: tuple[str, ...] = HOLOLENS_VIEWS) -> list[Frame]:
    """Every frame under ``shared/data`` (the project's shared folder), in a fixed order.

    Returns an empty list when nothing is there. NYUv2 ``nyu_rcnn_depth_demo`` appears twice:
    scored on its raw Kinect depth and on the toolbox's hole-filled depth.
    """
    data = Path(shared) / "data"
    real, frames = data / "real", []
    rcnn = real / "nyu_rcnn_depth_demo"
    if (rcnn / "images.png").exists():
        rgb = read_rgb(rcnn / "images.png")
        frames.append(Frame("nyu_rcnn filled", "NYUv2", rgb, read_depth(rcnn / "depth.png", 1000)))
        frames.append(Frame("nyu_rcnn raw", "NYUv2", rgb, read_depth(rcnn / "rawdepth.png", 1000)))
    for p in sorted((real / "metric3d_demo" / "nyu_demo" / "rgb").glob("rgb_*.jpg")):
        i = p.stem.split("_")[1]
        depth = read_depth(p.parents[1] / "depth" / f"sync_depth_{i}.png", 1000)
        frames.append(Frame(f"nyu_{i}", "NYUv2", read_rgb(p), depth))
    o3d = real / "open3d_testdata_rgbd"
    if (o3d / "NYU_depth.pgm").exists():
        frames.append(
            Frame("open3d NYU", "NYUv2", read_rgb(o3d / "NYU_color.ppm"), open3d_nyu_depth(o3d / "NYU_depth.pgm"))
        )
    if (o3d / "SUN_depth.png").exists():
        frames.append(
            Frame("open3d SUN", "SUN RGB-D", read_rgb(o3d / "SUN_color.jpg"), sun_depth(o3d / "SUN_depth.png"))
        )
    if (o3d / "TUM_depth.png").exists():
        frames.append(
            Frame("open3d TUM", "TUM", read_rgb(o3d / "TUM_color.png"), read_depth(o3d / "TUM_depth.png", 5000))
        )
    for p in sorted((real / "metric3d_demo" / "kitti_demo" / "rgb").glob("*.png")):
        depth = read_depth(p.parents[1] / "depth" / p.name, 256)
        frames.append(Frame(f"kitti_{int(p.stem)}", "KITTI", read_rgb(p), depth))
    holo = data / "multiview" / "hololens_deepvideomvs_000"
    for view in hololens_views:
        if (holo / "images" / f"{view}.jpg").exists():
            depth = read_depth(holo / "depth" / f"{view}.png", 1000)
            frames.append(Frame(f"hololens_{view}", "HoloLens", read_rgb(holo / "images" / f"{view}.jpg"), depth))
    return frames
