"""Which staged-tile plan (backends/warp/tiles.py) is fastest at each scale of the SSPN schedule,
against the one-step kernels, and what the per-scale best does to the whole schedule.

For each scale (120x80 .. 960x640, dilation 2..5, confidence and sparse input, B=1 fp32), 8
steps are captured 10 times into one CUDA graph and replayed (benchmarks/step_levels.py's
method): a step's forward time, and its backward (forward+backward minus forward, over 8), for
the one-step kernels ("off") and every candidate plan (N steps a launch, tile rows x columns).
Then the SSPN workload of ``sspn-ops bench`` (eager and as one CUDA graph, forward and
forward+backward) under the one-step kernels, the automatic plans of SSPN_WARP_TILES=on and the
per-scale best.

Run on the GPU machine: python3 benchmarks/tile_plans.py [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from step_levels import LEVELS, REPS, STEPS, measure  # noqa: E402

# (steps a launch, tile rows, tile columns) per scale, keyed by (H, W).
CANDIDATES = {
    (80, 120): [(8, 16, 16), (8, 16, 32), (8, 8, 32), (4, 16, 16), (2, 32, 32), (1, 32, 32)],
    (160, 240): [(8, 8, 16), (4, 16, 16), (4, 32, 32), (2, 32, 32), (1, 32, 32), (1, 16, 64)],
    (320, 480): [(1, 32, 32), (1, 16, 64), (1, 8, 128), (2, 32, 32), (2, 16, 32)],
    (640, 960): [(1, 32, 32), (1, 16, 64), (1, 8, 128), (1, 64, 32), (2, 32, 32)],
}


def time_level(H: int, W: int, d: int, plan) -> dict:
    """step_levels.measure's row for one scale, every call under `plan`."""
    from sspn_ops import dilated_propagate
    from sspn_ops.backends.warp import tiles

    with tiles.use(plan):
        return measure(lambda *a, **k: dilated_propagate(*a, backend="warp", **k), True, [(H, W, d)])[0]


def sspn_rows(policy, name: str, repeat: int) -> list[str]:
    """The SSPN workload's rows under `policy` (a tiles.use argument; None with name "on": the
    automatic plans of SSPN_WARP_TILES=on)."""
    import os

    import torch

    from sspn_ops.backends.warp import tiles
    from sspn_ops.bench.harness import WORKLOADS, make_step, wall_times

    device = torch.device("cuda")
    wl = WORKLOADS["sspn"]
    rows = []
    before = os.environ.get("SSPN_WARP_TILES")
    os.environ["SSPN_WARP_TILES"] = "on" if name == "on" else "off"
    with tiles.use(policy):
        for mode in ("forward", "forward+backward"):
            inputs = wl.make_inputs(1, 640, 960, device=device, requires_grad=mode != "forward")
            for impl in ("warp", "warp+graph"):
                ms = statistics.median(wall_times(make_step(wl, impl, mode, inputs, device), device, repeat, 5))
                rows.append(f"{name:10s} {mode:18s} {impl:12s} {ms:8.3f} ms")
    if before is None:
        os.environ.pop("SSPN_WARP_TILES")
    else:
        os.environ["SSPN_WARP_TILES"] = before
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", help="also write the per-scale rows to this file")
    ap.add_argument("--repeat", type=int, default=50, help="runs of the SSPN workload per row (median)")
    args = ap.parse_args()
    import torch

    from sspn_ops.backends.warp.tiles import TilePlan

    print(f"{torch.cuda.get_device_name()}, torch {torch.__version__}; B=1 fp32, {STEPS} steps x {REPS} per graph")
    table, best = {}, {}
    for H, W, d in LEVELS:
        rows = {"off": time_level(H, W, d, "off")}
        for n, th, tw in CANDIDATES[(H, W)]:
            name = f"N{n} {th}x{tw}"
            try:
                rows[name] = time_level(H, W, d, TilePlan(n, th, tw))
            except Exception as exc:  # a plan this card refuses (shared memory): report, go on
                print(f"{W}x{H} {name}: failed: {type(exc).__name__}: {str(exc).splitlines()[:1]}")
        table[f"{W}x{H}"] = rows
        print(f"== {W}x{H} d{d}: forward us a step (GB/s of its 13 planes), backward us a step, sum fwd+bwd")
        for name, r in sorted(rows.items(), key=lambda kv: kv[1]["us_per_step"] + kv[1]["backward_us_per_step"]):
            total = r["us_per_step"] + r["backward_us_per_step"]
            fwd, bwd = r["us_per_step"], r["backward_us_per_step"]
            print(f"  {name:12s} {fwd:7.2f} us ({r['GBps']:5.0f} GB/s)  {bwd:7.2f} us  {total:7.2f}")
        name = min(rows, key=lambda k: rows[k]["us_per_step"] + rows[k]["backward_us_per_step"])
        best[(H, W)] = None if name == "off" else TilePlan(*(int(v) for v in name[1:].replace("x", " ").split()))
    print("per-scale best (forward+backward):", {f"{w}x{h}": p for (h, w), p in best.items()})
    if args.json:
        Path(args.json).write_text(json.dumps(table, indent=1))
    print("== SSPN workload, B=1 960x640 fp32, median of", args.repeat)
    lines = sspn_rows("off", "off", args.repeat) + sspn_rows(None, "on", args.repeat)
    lines += sspn_rows(lambda h, w: best.get((h, w)), "best", args.repeat)
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
