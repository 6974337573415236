"""Sweeps complete_depth's parameters around its defaults on the shared real frames and prints the
table docs/completion.md records ("How the defaults were chosen").

    python benchmarks/completion_sweep.py [--shared ../shared] [--threads 2] [--quick]

Each row changes one thing from the defaults (or names the earlier method); cells are the mean
REL / mean RMSE (m) over the frames of one input kind (benchmarks/completion_benchmark.py's
inputs: 500 SIFT keypoints, 500 uniform samples, a 64-beam scan on KITTI), scored outside the
input; the last column is the median time a frame. The rule that chose the defaults: the
lowest mean REL summed over the three input kinds, among rows within 0.3 s a 640x480 frame on
the 2-core machine.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

import sspn_ops.completion.core as core
from sspn_ops.completion.protocols import INPUTS, applies, make_input, score
from sspn_ops.completion.real_frames import real_frames

SHARED = os.environ.get("SSPN_SHARED", str(Path(__file__).resolve().parents[2] / "shared"))

#: row label -> (keyword arguments of complete_depth, module constants of core to set)
ROWS = {
    "defaults": ({}, {}),
    "one pass": (dict(passes=1), {}),
    "three passes": (dict(passes=3), {}),
    "weighted mean, one pass (earlier default, 5 x 20 it)": (dict(fit="mean", passes=1, iterations=20), {}),
    "weighted mean, two passes": (dict(fit="mean"), {}),
    "space inverse everywhere": (dict(space="inverse"), {}),
    "space depth everywhere": (dict(space="depth"), {}),
    "depth_tau 0.01": (dict(depth_tau=0.01), {}),
    "depth_tau 0.015": (dict(depth_tau=0.015), {}),
    "depth_tau 0.04": (dict(depth_tau=0.04), {}),
    "ridge 0.04 spacings": ({}, dict(RIDGE_IN_SPACINGS=0.04)),
    "ridge 0.2 spacings": ({}, dict(RIDGE_IN_SPACINGS=0.2)),
    "sigma 2": (dict(sigma=2.0), {}),
    "sigma 5": (dict(sigma=5.0), {}),
    "4 levels": (dict(levels=4), {}),
    "6 levels": (dict(levels=6), {}),
    "finest level 2 it": (dict(iterations=[20, 20, 20, 20, 2]), {}),
    "finest level 20 it": (dict(iterations=20), {}),
    "coarse levels 10 it": (dict(iterations=[10, 10, 10, 10, 5]), {}),
    "guide pass on the full schedule": (dict(guide_iterations=[20, 20, 20, 20, 5]), {}),
    "range widened x1.5": ({}, dict(RANGE_FACTOR=1.5)),
}
QUICK = ("defaults", "one pass", "weighted mean, one pass (earlier default, 5 x 20 it)", "space inverse everywhere")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shared", default=SHARED)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--quick", action="store_true", help="four rows only")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    frames = real_frames(args.shared)
    if not frames:
        print(f"no frames under {args.shared}/data", file=sys.stderr)
        return 1
    cases = [(f, k, *make_input(k, f.rgb, f.depth)) for k in INPUTS for f in frames if applies(k, f.dataset)]
    print(f"{len(frames)} frames, {len(cases)} cases, {args.threads} torch threads, torch {torch.__version__}")
    core.complete_depth(frames[0].rgb, cases[0][2], cases[0][3])  # warm-up
    rows = ROWS if not args.quick else {k: ROWS[k] for k in QUICK}
    print("| row | " + " | ".join(f"{k} REL / RMSE" for k in INPUTS) + " | s / frame |")
    print("|" + " --- |" * (len(INPUTS) + 2))
    for label, (kwargs, constants) in rows.items():
        saved = {name: getattr(core, name) for name in constants}
        for name, value in constants.items():
            setattr(core, name, value)
        try:
            got, seconds = {k: [] for k in INPUTS}, []
            for f, kind, sparse, mask in cases:
                t0 = time.perf_counter()
                pred = core.complete_depth(f.rgb, sparse, mask, **kwargs)
                seconds.append(time.perf_counter() - t0)
                m = score(pred, f.depth, mask)
                got[kind].append((m["rel"], m["rmse"]))
        finally:
            for name, value in saved.items():
                setattr(core, name, value)
        cells = [
            f"{np.mean([r for r, _ in got[k]]):.4f} / {np.mean([e for _, e in got[k]]):.3f}" for k in INPUTS if got[k]
        ]
        print(f"| {label} | " + " | ".join(cells) + f" | {np.median(seconds):.3f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
