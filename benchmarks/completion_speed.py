"""Times a 640x480 depth completion, SIFT included: medians of separate stages and the whole.

    python benchmarks/completion_speed.py [--device cpu|cuda] [--repeat 20] [--threads 2]

The frame is the built-in demo room at 640x480 (no data needed). Stages: SIFT keypoints
(OpenCV, CPU), ``complete_depth`` with the default multigrid schedule and with CSPN's, and
the whole (SIFT + sampling + completion). On CUDA, GPU time is also measured with CUDA events
around the completion (colour conversion on the CPU excluded), after synchronising.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys
import time

import torch

from sspn_ops.completion.core import CSPN_SCHEDULE, complete_depth
from sspn_ops.completion.demo_scene import room_scene
from sspn_ops.completion.sampling import sift_keypoints, sparse_from_depth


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
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    dev = torch.device(args.device)
    sync = (lambda: torch.cuda.synchronize(dev)) if dev.type == "cuda" else (lambda: None)
    rgb, gt = room_scene(480, 640)
    points = sift_keypoints(rgb, 800)
    sparse, mask = sparse_from_depth(gt, points)
    sparse_t, mask_t = torch.from_numpy(sparse).to(dev), torch.from_numpy(mask).to(dev)

    def whole():
        sp, m = sparse_from_depth(gt, sift_keypoints(rgb, 800))
        return complete_depth(rgb, torch.from_numpy(sp).to(dev), torch.from_numpy(m).to(dev), device=dev)

    cpu = platform.processor() or platform.machine()
    try:
        cpu = next(l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name"))
    except (OSError, StopIteration):
        pass
    where = torch.cuda.get_device_name(dev) if dev.type == "cuda" else cpu
    print(
        f"640x480, {int(mask.sum())} SIFT keypoints, device {dev} ({where}), {torch.get_num_threads()} torch threads, "
        f"torch {torch.__version__}, median of {args.repeat}"
    )
    rows = [
        ("SIFT keypoints (CPU)", _median_ms(lambda: sift_keypoints(rgb, 800), args.repeat, sync)),
        (
            "complete_depth, multigrid default",
            _median_ms(lambda: complete_depth(rgb, sparse_t, mask_t, device=dev), args.repeat, sync),
        ),
        (
            "complete_depth, CSPN schedule",
            _median_ms(lambda: complete_depth(rgb, sparse_t, mask_t, device=dev, **CSPN_SCHEDULE), args.repeat, sync),
        ),
        ("whole: SIFT + sampling + multigrid", _median_ms(whole, args.repeat, sync)),
    ]
    for label, ms in rows:
        print(f"{label:38s} {ms:8.1f} ms")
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
        print(f"{'GPU time of complete_depth (events)':38s} {statistics.median(gpu):8.1f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
