"""Sweeps complete_depth's main parameters on the real NYUv2 frames and prints the table.

    python benchmarks/completion_sweep.py [--shared ../shared] [--quick]

Each frame: <= 800 SIFT keypoints of the image, depth taken from the ground truth there
(invalid raw depth skipped), metrics over the valid ground truth. Rows are ranked by mean REL
over the frames. The choice: among the schedules whose coarsest level lets one sample cross a
640x480 image (iterations x dilation x 2^(levels-1) >= 320 px; fewer levels can score well on
these frames while leaving larger empty regions unreached), the fastest whose mean REL is
within 1% of the best. docs/completion.md records the result.
"""

from __future__ import annotations

import argparse
import itertools
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

from sspn_ops.completion.core import CSPN_SCHEDULE, SSPN_SCHEDULE, complete_depth
from sspn_ops.completion.depth_io import read_depth, read_rgb
from sspn_ops.completion.sampling import sift_keypoints, sparse_from_depth
from sspn_ops.metrics import depth_metrics


def open3d_nyu_depth(path: Path) -> np.ndarray:
    """Open3D's NYU_depth.pgm: little-endian Kinect disparity, metres = 351.3 / (1092.5 - raw), raw >= 2047 invalid."""
    import cv2

    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED).byteswap().astype(np.float64)
    return np.where(raw < 2047, 351.3 / (1092.5 - raw), 0).astype(np.float32)


def nyu_frames(real: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Every NYUv2 frame under ``real`` (../shared/data/real): name -> (rgb uint8, depth metres)."""
    frames = {}
    rcnn = real / "nyu_rcnn_depth_demo"
    if rcnn.is_dir():
        frames["nyu_rcnn_depth_demo"] = (read_rgb(rcnn / "images.png"), read_depth(rcnn / "depth.png", 1000))
    for rgb in sorted((real / "metric3d_demo" / "nyu_demo" / "rgb").glob("rgb_*.jpg")):
        i = rgb.stem.split("_")[1]
        frames[f"metric3d nyu_{i}"] = (
            read_rgb(rgb),
            read_depth(rgb.parents[1] / "depth" / f"sync_depth_{i}.png", 1000),
        )
    o3d = real / "open3d_testdata_rgbd"
    if (o3d / "NYU_depth.pgm").exists():
        frames["open3d NYU"] = (read_rgb(o3d / "NYU_color.ppm"), open3d_nyu_depth(o3d / "NYU_depth.pgm"))
    return frames


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--shared", default=os.environ.get("SSPN_SHARED", str(Path(__file__).resolve().parents[2] / "shared"))
    )
    ap.add_argument("--quick", action="store_true", help="a smaller grid")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    frames = nyu_frames(Path(args.shared) / "data" / "real")
    if not frames:
        print(f"no NYUv2 frames under {args.shared}/data/real", file=sys.stderr)
        return 1
    data = {}
    for name, (rgb, gt) in frames.items():
        sparse, mask = sparse_from_depth(gt, sift_keypoints(rgb, 800))
        data[name] = (rgb, gt, sparse, mask)
        print(
            f"{name}: {rgb.shape[1]}x{rgb.shape[0]}, {int(mask.sum())} keypoints with depth, "
            f"{100 * (gt > 0).mean():.0f}% valid ground truth"
        )
    grid = dict(levels=(4, 5, 6, 7), iterations=(10, 20, 30), dilations=(1, 2), sigma=(3.0, 4.0, 6.0, 10.0, 20.0))
    if args.quick:
        grid = dict(levels=(4, 5, 6), iterations=(20, 30), dilations=(1,), sigma=(6.0,))
    configs = [("CSPN 24 it d1", dict(CSPN_SCHEDULE)), ("SSPN 4x8 d2-5", dict(SSPN_SCHEDULE))]
    for L, it, d, s in itertools.product(*grid.values()):
        configs.append((f"L{L} it{it} d{d} s{s:g}", dict(levels=L, iterations=it, dilations=d, sigma=s)))
    rows = []
    for label, cfg in configs:
        per_frame, seconds = [], []
        for rgb, gt, sparse, mask in data.values():
            t0 = time.perf_counter()
            dense = complete_depth(rgb, sparse, mask, **cfg)
            seconds.append(time.perf_counter() - t0)
            per_frame.append(depth_metrics(dense, gt))
        L = cfg["levels"]
        dil = cfg["dilations"] if isinstance(cfg["dilations"], int) else cfg["dilations"][0]
        its = cfg["iterations"] if isinstance(cfg["iterations"], int) else cfg["iterations"][0]
        reach = its * dil * 2 ** (L - 1)
        rows.append((label, per_frame, float(np.median(seconds)), reach))
    names = list(data)
    print("\ncells: REL / δ1.05 % / δ1.10 % / RMSE m per frame: " + ", ".join(names))
    print(f"{'schedule':22s} {'mean REL':>8s} {'reach':>6s} {'ms':>5s}  per frame")
    ranked = sorted(rows[2:], key=lambda r: np.mean([m["rel"] for m in r[1]]))
    for label, per_frame, sec, reach in rows[:2] + ranked:
        cells = "  ".join(f"{m['rel']:.3f}/{m['d105']:.1f}/{m['d110']:.1f}/{m['rmse']:.3f}" for m in per_frame)
        print(f"{label:22s} {np.mean([m['rel'] for m in per_frame]):8.4f} {reach:6d} {sec * 1000:5.0f}  {cells}")
    eligible = [r for r in ranked if r[3] >= 320]
    if not eligible:
        print("\nno schedule reaches 320 px")
        return 0
    best = np.mean([m["rel"] for m in eligible[0][1]])
    close = [r for r in eligible if np.mean([m["rel"] for m in r[1]]) <= 1.01 * best]
    print(
        f"\nbest mean REL with reach >= 320 px: {eligible[0][0]} ({best:.4f}); "
        f"fastest within 1% of it: {min(close, key=lambda r: r[2])[0]}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
