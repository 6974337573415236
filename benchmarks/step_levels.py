"""Where the SSPN forward's GPU time goes, one scale at a time, and how the warp step kernel's
launch configuration changes it. For each scale of the SSPN schedule at 960x640 (120x80 ..
960x640, dilation 2..5, confidence and sparse input), 8 steps are captured 10 times into one
CUDA graph and replayed; the step time is the replay time over 80. The bytes a step must move
(8 affinity planes, confidence, sparse, its weight, state in and out: 13 planes) over that time
give an effective bandwidth, set against a device-to-device copy measured in the same run.

With --backward, the same 8 steps forward and backward (gradients of the state, affinity,
confidence, sparse input and its weight) are timed too; (that - forward) / 8 is the backward's
cost a step, its accumulation and confidence passes included.

Launch variants (threads per block, minimum resident blocks per multiprocessor, which caps the
registers at 65536 / (threads x blocks)) each run in a fresh process with its own Warp kernel
cache, so that no compiled module is shared between variants.

Run on the GPU machine: python3 benchmarks/step_levels.py [--variants 256x4,128x8,...]
        [--backward] [--compiled]  (also torch.compile of the reference at each scale: four compiles)
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LEVELS = [(80, 120, 2), (160, 240, 3), (320, 480, 4), (640, 960, 5)]  # (H, W, dilation)
PLANES = 13
REPS, STEPS = 10, 8
VARIANT = re.compile(r"(\d+)x(\d+)$")


def level_inputs(H, W, device):
    import torch

    from sspn_ops.ops.affinity import normalize_affinity

    g = torch.Generator().manual_seed(0)
    mask = (torch.rand(1, 1, H, W, generator=g) < 0.01).float()
    ts = (
        1 + 9 * torch.rand(1, 1, H, W, generator=g),
        normalize_affinity(torch.randn(1, 8, H, W, generator=g), "tgass"),
        torch.rand(1, 1, H, W, generator=g),
        (1 + 9 * torch.rand(1, 1, H, W, generator=g)) * mask,
        mask,
    )
    return [t.to(device) for t in ts]


def graph_ms(fn, device) -> float:
    """Median ms of one replay of a graph holding REPS calls of `fn`."""
    import statistics

    from sspn_ops.bench.harness import captured, cuda_event_times

    def many():
        for _ in range(REPS):
            fn()

    return statistics.median(cuda_event_times(captured(many, device), repeat=20))


def measure(prop, backward: bool = False, levels=LEVELS) -> list[dict]:
    """One row per (H, W, dilation) of `levels`: forward µs a step, its bandwidth, and with
    `backward` the backward's µs a step."""
    import torch

    device = torch.device("cuda")
    rows = []
    for H, W, d in levels:
        inputs = level_inputs(H, W, device)

        def run(x, aff, conf, sparse, sw):
            return prop(
                x, aff, kernel_size=3, dilation=d, iterations=STEPS, confidence=conf, sparse=sparse, sparse_weight=sw
            )

        def forward():
            with torch.no_grad():
                run(*inputs)

        us = graph_ms(forward, device) * 1000 / (REPS * STEPS)
        row = {"H": H, "W": W, "dilation": d, "us_per_step": us, "GBps": PLANES * H * W * 4 / (us * 1e3)}
        if backward:
            leaves = [t.detach().requires_grad_() for t in inputs]

            def both():
                out = run(*leaves)
                torch.autograd.grad(out, leaves, torch.ones_like(out))

            row["backward_us_per_step"] = graph_ms(both, device) * 1000 / (REPS * STEPS) - us
        rows.append(row)
    return rows


def copy_GBps() -> float:
    import torch

    src = torch.empty(64 * 2**20, device="cuda")  # 256 MB: far beyond L2
    dst = torch.empty_like(src)
    ms = graph_ms(lambda: dst.copy_(src), torch.device("cuda")) / REPS
    return 2 * src.numel() * 4 / (ms * 1e6)


def child(variant: str, backward: bool) -> None:
    """One launch variant, in this process: patch the block size and launch bounds before any
    kernel is built, print the rows as JSON."""
    import warp as wp

    block, blocks = (int(v) for v in VARIANT.match(variant).groups())
    wp.config.kernel_cache_dir = f"/tmp/sspn_warp_cache_{variant}"
    wp.config.quiet = True
    from sspn_ops import dilated_propagate
    from sspn_ops.backends.warp import dilated_kernels as wk

    wk.BLOCK = block
    wk.KERNEL = wp.kernel(launch_bounds=(block, blocks), **wk.OPTIONS)
    wk.HEAVY_KERNEL = wp.kernel(launch_bounds=(block, max(1, blocks // 2)), **wk.OPTIONS)
    rows = measure(lambda *a, **k: dilated_propagate(*a, backend="warp", **k), backward)
    print("ROWS" + json.dumps(rows))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--variants",
        default="256x4,128x8,512x2,256x8,256x2",
        help="threads x minimum blocks per multiprocessor; 256x4 is the shipped launch shape",
    )
    ap.add_argument("--backward", action="store_true", help="also time forward+backward (8 steps)")
    ap.add_argument("--compiled", action="store_true", help="also torch.compile(reference) at each scale")
    ap.add_argument("--json", help="also write the rows of every variant to this file")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(args.child, args.backward)
        return 0
    variants = [s for s in args.variants.split(",") if s]
    for v in variants:
        m = VARIANT.match(v)
        if m is None or any(int(g) <= 0 for g in m.groups()):
            ap.error(f"--variants: {v!r} is not THREADSxBLOCKS (e.g. 256x4)")
    import torch

    print(
        f"{torch.cuda.get_device_name()}, torch {torch.__version__}; SSPN scales, B=1 fp32, {STEPS} steps x {REPS} "
        f"per graph; device-to-device copy {copy_GBps():.0f} GB/s"
    )
    table = {}
    for v in variants:
        env = dict(os.environ, PYTHONPATH=f"{ROOT}:{os.environ.get('PYTHONPATH', '')}")
        cmd = [sys.executable, __file__, "--child", v] + (["--backward"] if args.backward else [])
        res = subprocess.run(cmd, capture_output=True, text=True, env=env)
        line = next((ln for ln in res.stdout.splitlines() if ln.startswith("ROWS")), None)
        if line is None:
            print(f"warp {v}: failed ({res.returncode}): {res.stderr.strip().splitlines()[-1:]}")
            continue
        table[f"warp {v}"] = json.loads(line[4:])
    if args.compiled:
        from sspn_ops import reference

        fn = torch.compile(reference.dilated_propagate, fullgraph=True, dynamic=False)
        try:
            table["compiled"] = measure(fn, args.backward)
        except Exception as exc:  # report it and keep the warp rows
            print(f"compiled: failed: {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}")
    print(f"{'impl':14s}" + "".join(f"{f'{W}x{H} d{d}':>22s}" for H, W, d in LEVELS) + f"{'sum of 32 steps':>18s}")
    for name, rows in table.items():
        cells = "".join(f"{r['us_per_step']:8.2f} us {r['GBps']:6.0f} GB/s" for r in rows)
        print(f"{name:14s}{cells}{sum(r['us_per_step'] for r in rows) * STEPS:15.1f} us")
    if args.json:
        Path(args.json).write_text(json.dumps(table, indent=1))
    if args.backward:
        print("backward, us a step (forward+backward minus forward, over 8 steps)")
        for name, rows in table.items():
            cells = "".join(f"{r['backward_us_per_step']:22.2f}" for r in rows)
            print(f"{name:14s}{cells}{sum(r['backward_us_per_step'] for r in rows) * STEPS:15.1f} us")
    return 0


if __name__ == "__main__":
    sys.exit(main())
