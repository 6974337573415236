"""Times a 640x480 depth completion, SIFT included: medians of separate stages and the whole.

    python benchmarks/completion_speed.py [--device cpu|cuda] [--repeat 20] [--threads 2] [--no-compiled]

The frame is the built-in demo room at 640x480 (no data needed), 500 SIFT keypoints. Rows:
SIFT keypoints (OpenCV, CPU); ``complete_depth`` with its defaults (local planes, two passes),
with one pass, and with CSPN's schedule; the same defaults with the propagation run by the
eager PyTorch reference and by ``torch.compile`` of that reference (what a user without our
kernels would run); linear interpolation on the Delaunay triangles (scipy, CPU: the yardstick);
and the whole (SIFT + sampling + completion). On CUDA the GPU time of the default is also
measured with CUDA events around the call, after synchronising.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys
import time

import torch

import sspn_ops.spec.reference as reference
from sspn_ops.completion.baselines import linear_depth
from sspn_ops.completion.core import CSPN_SCHEDULE, complete_depth
from sspn_ops.completion.demo_scene import room_scene
from sspn_ops.completion.sampling import sift_keypoints, sparse_from_depth

POINTS = 500


def _median_ms(fn, repeat: int, sync) -> float:
    fn()
    runs = []
    for _ in range(repeat):
        sync()
        t0 = time.perf_counter()
        fn()
        sync()
        runs.append(time.perf_counter() - t0)
    return statistics.median(runs) * 1000


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--repeat", type=int, default=20)
    ap.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's choice)")
    ap.add_argument("--no-compiled", action="store_true", help="skip the torch.compile row (minutes to compile)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    dev = torch.device(args.device)
    sync = (lambda: torch.cuda.synchronize(dev)) if dev.type == "cuda" else (lambda: None)
    rgb, gt = room_scene(480, 640)
    points = sift_keypoints(rgb, POINTS)
    sparse, mask = sparse_from_depth(gt, points)
    sparse_t, mask_t = torch.from_numpy(sparse).to(dev), torch.from_numpy(mask).to(dev)

    def whole():
        sp, m = sparse_from_depth(gt, sift_keypoints(rgb, POINTS))
        return complete_depth(rgb, torch.from_numpy(sp).to(dev), torch.from_numpy(m).to(dev), device=dev)

    cpu = platform.processor() or platform.machine()
    try:
        cpu = next(l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name"))
    except (OSError, StopIteration):
        pass
    where = torch.cuda.get_device_name(dev) if dev.type == "cuda" else cpu
    print(
        f"640x480, {int(mask.sum())} SIFT keypoints, device {dev} ({where}), CPU {cpu}, {torch.get_num_threads()} "
        f"torch threads, torch {torch.__version__}, median of {args.repeat}",
        flush=True,
    )
    rows = [
        ("SIFT keypoints (CPU)", lambda: sift_keypoints(rgb, POINTS)),
        ("complete_depth, defaults", lambda: complete_depth(rgb, sparse_t, mask_t, device=dev)),
        ("complete_depth, one pass", lambda: complete_depth(rgb, sparse_t, mask_t, device=dev, passes=1)),
        (
            "complete_depth, CSPN schedule",
            lambda: complete_depth(rgb, sparse_t, mask_t, device=dev, **CSPN_SCHEDULE),
        ),
        (
            "defaults, eager reference propagation",
            lambda: complete_depth(rgb, sparse_t, mask_t, device=dev, backend="reference"),
        ),
        ("linear interpolation (scipy, CPU)", lambda: linear_depth(rgb, sparse, mask)),
        ("whole: SIFT + sampling + defaults", whole),
    ]
    for label, fn in rows:
        print(f"{label:42s} {_median_ms(fn, args.repeat, sync):8.1f} ms", flush=True)
    if dev.type == "cuda":
        start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        gpu = []
        for _ in range(args.repeat):
            torch.cuda.synchronize(dev)
            start.record()
            complete_depth(rgb, sparse_t, mask_t, device=dev)
            end.record()
            torch.cuda.synchronize(dev)
            gpu.append(start.elapsed_time(end))
        print(f"{'GPU time of complete_depth, defaults (events)':42s} {statistics.median(gpu):8.1f} ms", flush=True)
    if not args.no_compiled:
        # The reference backend looks its propagation up at call time: compiling it there is
        # what a user would do to speed up an unfold loop (one graph per level's shape and steps).
        eager = reference.propagate_unchecked
        reference.propagate_unchecked = torch.compile(eager, dynamic=False)
        try:
            t0 = time.perf_counter()
            complete_depth(rgb, sparse_t, mask_t, device=dev, backend="reference")
            sync()
            print(f"{'(compiling the reference: first call)':42s} {(time.perf_counter() - t0) * 1000:8.0f} ms")
            ms = _median_ms(
                lambda: complete_depth(rgb, sparse_t, mask_t, device=dev, backend="reference"), args.repeat, sync
            )
            print(f"{'defaults, torch.compile reference':42s} {ms:8.1f} ms", flush=True)
        finally:
            reference.propagate_unchecked = eager
    return 0


if __name__ == "__main__":
    sys.exit(main())
