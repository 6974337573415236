"""The completion benchmark: ``complete_depth`` against the training-free baselines on the real
frames of ../shared, for each input kind, never scoring input pixels (docs/completion.md).

    python benchmarks/completion_benchmark.py [--shared ../shared] [--threads 2] [--inputs sift,uniform,beams]
        [--methods NAME,...] [--out FILE]

Per input kind and dataset: RMSE, MAE, REL, δ1.05, δ1.25 and the median time a frame (KITTI also
in its own units: RMSE/MAE mm, iRMSE/iMAE 1/km); then per input kind the means over all frames,
how many frames each method has the lowest REL on, and the default's margin over the best
baseline. Times are one call a frame, after one warm-up call of every method.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

SHARED = os.environ.get("SSPN_SHARED", str(Path(__file__).resolve().parents[2] / "shared"))


def _threads_first(argv: list[str]) -> int:
    # OpenBLAS (scipy's triangulation) reads its thread count at import: set it before numpy loads.
    n = 2
    for i, a in enumerate(argv):
        if a == "--threads" and i + 1 < len(argv):
            n = int(argv[i + 1])
        elif a.startswith("--threads="):
            n = int(a.split("=", 1)[1])
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, str(n))
    return n


THREADS = _threads_first(sys.argv)

import numpy as np  # noqa: E402
import torch  # noqa: E402

from sspn_ops.completion.baselines import BASELINES  # noqa: E402
from sspn_ops.completion.core import CSPN_SCHEDULE, complete_depth  # noqa: E402
from sspn_ops.completion.protocols import INPUTS, applies, make_input, score  # noqa: E402
from sspn_ops.completion.real_frames import real_frames  # noqa: E402

DEFAULT = "ours (default)"
METHODS = {
    DEFAULT: lambda rgb, sp, m: complete_depth(rgb, sp, m),
    "ours, one pass": lambda rgb, sp, m: complete_depth(rgb, sp, m, passes=1),
    "weighted mean (earlier default)": lambda rgb, sp, m: complete_depth(
        rgb, sp, m, fit="mean", passes=1, iterations=20
    ),
    "CSPN schedule": lambda rgb, sp, m: complete_depth(rgb, sp, m, **CSPN_SCHEDULE),
    **BASELINES,
}
#: Methods that are ours: left out of "the best baseline".
OURS = {DEFAULT, "ours, one pass", "weighted mean (earlier default)"}


def cpu_name() -> str:
    try:
        return next(l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name"))
    except (OSError, StopIteration):
        return platform.processor() or platform.machine()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shared", default=SHARED)
    ap.add_argument("--threads", type=int, default=THREADS, help="torch and BLAS threads (default 2)")
    ap.add_argument("--inputs", default=",".join(INPUTS))
    ap.add_argument("--methods", default=None, help="comma-separated subset of: " + ", ".join(METHODS))
    ap.add_argument("--out", default=None, help="also write the tables to this file")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    try:
        import cv2

        cv2.setNumThreads(args.threads)
    except ImportError:
        pass
    kinds = [k for k in args.inputs.split(",") if k]
    for k in kinds:
        if k not in INPUTS:
            ap.error(f"--inputs: {k!r} is not one of {', '.join(INPUTS)}")
    names = list(METHODS) if args.methods is None else [n.strip() for n in args.methods.split(",")]
    for n in names:
        if n not in METHODS:
            ap.error(f"--methods: {n!r} is not one of {', '.join(METHODS)}")
    frames = real_frames(args.shared)
    if not frames:
        print(f"no frames under {args.shared}/data", file=sys.stderr)
        return 1
    lines = [
        f"{time.strftime('%Y-%m-%d')}, {cpu_name()}, {os.cpu_count()} cores, {args.threads} threads, "
        f"torch {torch.__version__}, {len(frames)} frames; metrics over valid ground truth outside the input"
    ]

    def say(line: str = "") -> None:
        print(line, flush=True)
        lines.append(line)

    print(lines[0], flush=True)
    w = frames[0]
    sp0, m0 = make_input("uniform", w.rgb, w.depth)
    for n in names:  # warm-up: backend loading, first-call allocations
        METHODS[n](w.rgb, sp0, m0)
    results = {}  # (kind, frame name) -> {method: (metrics, seconds)}
    for kind in kinds:
        for f in frames:
            if not applies(kind, f.dataset):
                continue
            sp, m = make_input(kind, f.rgb, f.depth)
            row = {}
            for n in names:
                t0 = time.perf_counter()
                pred = METHODS[n](f.rgb, sp, m)
                row[n] = (score(pred, f.depth, m), time.perf_counter() - t0)
            results[(kind, f.name)] = row
            best = min(row, key=lambda n: row[n][0]["rel"])
            say(f"{kind:8s} {f.name:16s} {int(m.sum()):6d} points  lowest REL: {best} ({row[best][0]['rel']:.4f})")
    dataset_of = {f.name: f.dataset for f in frames}
    for kind in kinds:
        keys = [k for k in results if k[0] == kind]
        if not keys:
            continue
        for ds in dict.fromkeys(dataset_of[k[1]] for k in keys):
            sub = [k for k in keys if dataset_of[k[1]] == ds]
            kitti = ds == "KITTI"
            cols = (
                ["rmse_mm", "mae_mm", "irmse", "imae", "rel", "d105", "d125"]
                if kitti
                else ["rmse", "mae", "rel", "d105", "d125"]
            )
            heads = {
                "rmse": "RMSE m",
                "mae": "MAE m",
                "rel": "REL",
                "d105": "δ<1.05 %",
                "d125": "δ<1.25 %",
                "rmse_mm": "RMSE mm",
                "mae_mm": "MAE mm",
                "irmse": "iRMSE 1/km",
                "imae": "iMAE 1/km",
            }
            say(f"\n{kind}, {ds} ({len(sub)} frames): means over frames")
            say(f"| method | {' | '.join(heads[c] for c in cols)} | s / frame |")
            say("|" + " --- |" * (len(cols) + 2))
            for n in names:
                vals = [np.mean([results[k][n][0][c] for k in sub]) for c in cols]
                cells = [
                    f"{v:.4f}"
                    if c == "rel"
                    else (f"{v:.1f}" if c in ("d105", "d125", "rmse_mm", "mae_mm") else f"{v:.3f}")
                    for c, v in zip(cols, vals)
                ]
                say(f"| {n} | {' | '.join(cells)} | {np.median([results[k][n][1] for k in sub]):.3f} |")
    say("\nSummary per input kind: means over all its frames")
    for kind in kinds:
        keys = [k for k in results if k[0] == kind]
        if not keys:
            continue
        say(f"\n{kind} ({len(keys)} frames)")
        say("| method | REL | RMSE m | lowest REL on | s / frame (median) |")
        say("| --- | --- | --- | --- | --- |")
        mean = {
            n: (np.mean([results[k][n][0]["rel"] for k in keys]), np.mean([results[k][n][0]["rmse"] for k in keys]))
            for n in names
        }
        wins = {n: sum(1 for k in keys if min(results[k], key=lambda x: results[k][x][0]["rel"]) == n) for n in names}
        for n in names:
            sec = np.median([results[k][n][1] for k in keys])
            say(f"| {n} | {mean[n][0]:.4f} | {mean[n][1]:.3f} | {wins[n]}/{len(keys)} | {sec:.3f} |")
        if DEFAULT in names:
            base = [n for n in names if n not in OURS]
            if base:
                b_rel = min(base, key=lambda n: mean[n][0])
                b_rmse = min(base, key=lambda n: mean[n][1])
                beats = sum(
                    1 for k in keys if all(results[k][DEFAULT][0]["rel"] < results[k][n][0]["rel"] for n in base)
                )
                say(
                    f"default vs the best baseline: REL {mean[DEFAULT][0]:.4f} vs {mean[b_rel][0]:.4f} ({b_rel}), "
                    f"{100 * (1 - mean[DEFAULT][0] / mean[b_rel][0]):.1f}% lower; RMSE {mean[DEFAULT][1]:.3f} vs "
                    f"{mean[b_rmse][1]:.3f} ({b_rmse}); lower REL than every baseline on {beats}/{len(keys)} frames"
                )
    if args.out:
        Path(args.out).write_text("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
