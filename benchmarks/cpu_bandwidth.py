"""The SSPN schedule's CPU forward against the machine's copy bandwidth, under each instruction
set the machine supports (docs/design.md, "CPU kernels": the kernels are compiled per set and
chosen at run time).

For each set: the whole schedule (B=1 960x640 fp32, 4 scales x 8 iterations, confidence and
sparse input), forward and forward+backward, and each scale's 8 iterations alone. The bytes a
forward must move are its planes: per iteration and pixel 8 affinities, confidence, sparse
input, its weight, the state read and the state written (13 fp32 values), summed over the
iterations and scales (340 MB at 960x640). They are set against a copy of 256 MB
(``dst.copy_(src)``, read and write counted) in the same run, on the same threads: a share
above 100% means that planes stayed in cache between iterations (the coarse scales fit in L2,
and the forward fuses iterations over bands of rows). The eager PyTorch reference's forward
and forward+backward, once, give the speed-ups.

Run on any machine with the extension built (nothing else running):
    python benchmarks/cpu_bandwidth.py [--threads 2] [--repeat 15]
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time

import torch
import torch.nn.functional as F

from sspn_ops import dilated_propagate
from sspn_ops.backends.cpu.extension import cpu_capability, set_cpu_capability, supported_cpu_capabilities
from sspn_ops.bench.harness import machine_description, make_runner
from sspn_ops.bench.workloads import WORKLOADS, trainable_tensors

PLANES = 13  # fp32 values a forward iteration reads or writes per pixel (see the docstring)
ITERATIONS = 8


def median_ms(fn, repeat: int, warmup: int = 2) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def copy_gb_s(repeat: int) -> float:
    src = torch.rand(64 * 2**20)  # 256 MiB of fp32
    dst = torch.empty_like(src)
    ms = median_ms(lambda: dst.copy_(src), repeat)
    return 2 * src.numel() * 4 / (ms * 1e-3) / 1e9


def schedule_steps(inputs: dict, backend: str):
    """The schedule forward, and forward+backward, as no-argument callables."""
    run = make_runner(WORKLOADS["sspn"], backend)
    params = trainable_tensors(inputs)

    def forward():
        with torch.no_grad():
            run(inputs)

    def forward_backward():
        out = run(inputs)
        torch.autograd.grad(out.sum(), params)

    return forward, forward_backward


def scale_forward(inputs: dict, s: int):
    aff = inputs["affinities"][s]
    H, W = aff.shape[-2:]
    x = F.interpolate(inputs["initial"].detach(), size=(H, W), mode="bilinear", align_corners=False)
    args = dict(
        kernel_size=3,
        dilation=2 + s,
        iterations=ITERATIONS,
        confidence=inputs["confidences"][s].detach(),
        sparse=inputs["sparse"][s],
        sparse_weight=inputs["sparse_weight"][s],
    )
    aff = aff.detach()
    return (H, W), lambda: dilated_propagate(x, aff, backend="cpu", **args)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeat", type=int, default=15)
    parser.add_argument("--height", type=int, default=640)
    parser.add_argument("--width", type=int, default=960)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    inputs = WORKLOADS["sspn"].make_inputs(1, args.height, args.width, requires_grad=True)
    sizes = [tuple(a.shape[-2:]) for a in inputs["affinities"]]
    plane_bytes = sum(PLANES * ITERATIONS * h * w * 4 for h, w in sizes)
    print(f"{machine_description(torch.device('cpu'))} ({platform.machine()})")
    print(f"SSPN schedule B=1 {args.width}x{args.height} fp32: {plane_bytes / 1e6:.0f} MB of planes a forward")

    copy = copy_gb_s(args.repeat)
    ref_fwd, ref_fb = schedule_steps(inputs, "reference")
    eager_fwd = median_ms(ref_fwd, max(3, args.repeat // 3), warmup=1)
    eager_fb = median_ms(ref_fb, max(3, args.repeat // 3), warmup=1)
    print(f"copy: {copy:.1f} GB/s; eager reference: forward {eager_fwd:.1f} ms, forward+backward {eager_fb:.1f} ms")

    chosen = cpu_capability()
    rows = []
    try:
        for isa in supported_cpu_capabilities():
            set_cpu_capability(isa)
            fwd, fb = schedule_steps(inputs, "cpu")
            f_ms, fb_ms = median_ms(fwd, args.repeat), median_ms(fb, args.repeat)
            scales = []
            for s in range(len(sizes)):
                _, call = scale_forward(inputs, s)
                scales.append(median_ms(call, args.repeat))
            rows.append((isa, f_ms, fb_ms, scales))
    finally:
        set_cpu_capability(chosen)

    header = "set      forward ms  GB/s  of copy  vs eager  fwd+bwd ms  vs eager  " + "  ".join(
        f"{w}x{h} ms" for h, w in sizes
    )
    print(header)
    print("-" * len(header))
    for isa, f_ms, fb_ms, scales in rows:
        gbs = plane_bytes / (f_ms * 1e-3) / 1e9
        per_scale = "  ".join(f"{ms:>{len(f'{w}x{h} ms')}.2f}" for ms, (h, w) in zip(scales, sizes))
        print(
            f"{isa:<7}  {f_ms:>10.2f}  {gbs:>4.1f}  {gbs / copy:>6.0%}  {eager_fwd / f_ms:>7.1f}x  "
            f"{fb_ms:>10.2f}  {eager_fb / fb_ms:>7.1f}x  {per_scale}"
        )
    print(f"chosen at import: {chosen}")


if __name__ == "__main__":
    main()
