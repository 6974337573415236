"""Saving predictions in the dataset's own convention (``sspn-ops eval --save-pred DIR``).

- KITTI: uint16 PNGs of round(depth · 256), the benchmark server's and the devkit's format, named
  as the LiDAR inputs (:meth:`KittiDepthCompletion.prediction_name`).
- NYUv2 (.h5): float32 .npy in metres, the .h5 files' own depth type, lossless.
- A folder of RGB-D images: uint16 PNGs with the folder's ``depth_scale``, as its depth maps.

Each file is written to a temporary name beside it and renamed into place, so an interrupted
run leaves whole files only (os.replace is atomic on one file system).
"""

from __future__ import annotations

import io
import os
from pathlib import Path
from typing import Optional, Union

import numpy as np
from torch import Tensor

from ..completion.atomic_outputs import AtomicOutputs

PathLike = Union[str, os.PathLike]


def encode_depth(depth: np.ndarray, scale: Optional[float]) -> bytes:
    """(H,W) metres -> the bytes of a uint16 PNG of round(depth · scale), clipped to 0..65535
    (non-finite and negative depth -> 0, "no depth"), or of a float32 .npy when ``scale`` is None."""
    d = np.asarray(depth, dtype=np.float64)
    if d.ndim != 2:
        raise ValueError(f"a depth map must be (H,W), got shape {d.shape}")
    if scale is None:
        buf = io.BytesIO()
        np.save(buf, d.astype(np.float32))
        return buf.getvalue()
    import cv2

    d = np.nan_to_num(d, nan=0.0, posinf=0.0, neginf=0.0)
    ok, png = cv2.imencode(".png", np.clip(np.rint(d * scale), 0, 65535).astype(np.uint16))
    if not ok:
        raise RuntimeError("OpenCV could not encode a 16-bit PNG")
    return png.tobytes()


def write_atomic(path: PathLike, data: bytes) -> Path:
    """Writes ``data`` to ``path`` through a temporary file in the same folder and a rename
    (:class:`~sspn_ops.completion.atomic_outputs.AtomicOutputs` with one file): a failed or
    interrupted write leaves the previous file, never a truncated one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with AtomicOutputs([path]) as out:
        out.write(path, data)
        out.commit()
    return path


class PredictionWriter:
    """Writes each prediction of ``dataset`` under ``out_dir`` as ``dataset.prediction_name(i)``
    with ``dataset.prediction_scale`` (a :class:`~sspn_ops.training.data.DepthFrames`). Call it
    with a batch's indices (B,) and predictions (B,1,H,W) metres; ``written`` lists the paths."""

    def __init__(self, out_dir: PathLike, dataset) -> None:
        self.out_dir, self.dataset = Path(out_dir), dataset
        if self.out_dir.exists() and not self.out_dir.is_dir():
            raise ValueError(f"--save-pred must be a folder, got the file {str(self.out_dir)!r}")
        self.written: list[Path] = []

    def __call__(self, indices: Tensor, pred: Tensor) -> None:
        depth = pred.detach().float().cpu().numpy()
        for i, d in zip(indices.tolist(), depth):
            name = self.dataset.prediction_name(int(i))
            data = encode_depth(d[0], self.dataset.prediction_scale)
            self.written.append(write_atomic(self.out_dir / name, data))


def read_prediction(path: PathLike, scale: Optional[float] = None) -> np.ndarray:
    """A saved prediction back in metres, (H,W) float32: a .npy as is, a PNG divided by ``scale``."""
    path = Path(path)
    if path.suffix == ".npy":
        return np.load(path).astype(np.float32)
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None or img.dtype != np.uint16:
        raise ValueError(f"{str(path)!r} is not a 16-bit PNG")
    return (img.astype(np.float64) / (scale or 1.0)).astype(np.float32)
