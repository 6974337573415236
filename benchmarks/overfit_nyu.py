"""Overfitting check: SSPN trained on the real NYUv2 frames in ../shared/data/real must drive
its training loss down by at least 5x within 300 steps.

    python benchmarks/overfit_nyu.py [--steps 300] [--size 208,272] [--model sspn] [--out runs/overfit]

The four frames (nyu_rcnn_depth_demo 00001 and metric3d nyu_demo 00000/00050/00100, .h5) are
centre-cropped to 416x544 (the 425x560 frame cannot take the paper's 448x608) and resized to
--size so that the run fits the 2-core CPU in minutes; 800 SIFT keypoints, no augmentation,
batch 4, Adam 1e-3 with the 0.85 decay per epoch (an epoch is 30 passes over the frames here).
Prints the loss ratio (mean of the first 10 steps / mean of the last 10).
"""

from __future__ import annotations

import argparse
import csv
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("SSPN_SHARED", ROOT.parent / "shared")) / "data" / "real"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--size", default="208,272")
    p.add_argument("--model", default="sspn")
    p.add_argument("--device", default="auto")
    p.add_argument("--out", default="runs/overfit_nyu")
    args = p.parse_args()
    files = sorted(SHARED.rglob("derived_h5/*.h5"))
    if not files:
        print(f"no NYUv2 .h5 frames under {SHARED}", file=sys.stderr)
        return 2
    # The command a user runs, in a process of its own (the benchmarks never import the CLI).
    rc = subprocess.call(
        [
            sys.executable,
            "-m",
            "sspn_ops",
            "train",
            "--model",
            args.model,
            "--train",
            *map(str, files),
            "--crop",
            "416,544",
            "--size",
            args.size,
            "--sampling",
            "keypoint",
            "--no-augment",
            "--repeat",
            "30",
            "--batch-size",
            "4",
            "--epochs",
            str(-(-args.steps // 30)),
            "--max-steps",
            str(args.steps),
            "--device",
            args.device,
            "--out",
            str(Path(args.out).resolve()),
        ],
        cwd=ROOT,
    )
    if rc:
        return rc
    with open(Path(args.out) / "train_log.csv") as f:
        losses = [float(r["loss"]) for r in csv.DictReader(f)]
    first, last = sum(losses[:10]) / 10, sum(losses[-10:]) / 10
    print(
        f"{len(losses)} steps on {len(files)} frames at {args.size}: loss {first:.4f} (first 10) -> {last:.4f} "
        f"(last 10), ratio {first / last:.1f}x (target >= 5x)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
