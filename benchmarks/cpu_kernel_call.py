"""How much of a small CPU call is the C++ kernel itself: the extension's forward entry point
called directly (no argument checks, no dispatch, no allocation) on the host-overhead row's
8x8 input, 1 to 16 iterations with and without confidence and sparse input, against
``F.conv2d`` on the same input, then the two forward paths of the kernels (the row kernels and
the padded one of small images, docs/design.md, "Small images") on square images of 8 to 128
pixels, 1 and 8 iterations, interleaved; one thread, medians of rounds.

Run on any machine with the extension built: python benchmarks/cpu_kernel_call.py
"""

from __future__ import annotations

import platform
import statistics
import time

import torch
import torch.nn.functional as F

from sspn_ops.backends.cpu.extension import native, require_extension, set_forward_path

ROUNDS, CALLS = 9, 2000


def per_call_us(fn) -> float:
    for _ in range(CALLS // 2):
        fn()
    times = []
    for _ in range(ROUNDS):
        t0 = time.perf_counter()
        for _ in range(CALLS):
            fn()
        times.append((time.perf_counter() - t0) / CALLS * 1e6)
    return statistics.median(times)


def kernel_call(H: int, W: int, T: int, extras: bool):
    """The extension's forward on a (1,1,H,W) input, T iterations, k=3 d=1, as a no-argument
    callable (its tensors kept alive by the closure)."""
    g = torch.Generator().manual_seed(0)
    x = torch.rand(1, 1, H, W, generator=g)
    aff = torch.rand(1, 8, H, W, generator=g) / 8
    conf = torch.rand(1, 1, H, W, generator=g)
    sparse = torch.rand(1, 1, H, W, generator=g)
    sw = (torch.rand(1, 1, H, W, generator=g) < 0.2).float()
    out = torch.empty_like(x)
    ptrs = (conf.data_ptr(), sparse.data_ptr(), sw.data_ptr()) if extras else (0, 0, 0)
    args = (False, 1, 1, H, W, 8, x.data_ptr(), aff.data_ptr(), *ptrs, out.data_ptr(), 0, 3, 1, T)
    keep = (x, aff, conf, sparse, sw, out)

    def call():
        return native.forward_ptr(*args, "current", "zeros", "after", 1), keep

    return call


def main() -> None:
    require_extension()
    torch.set_num_threads(1)
    x = torch.rand(1, 1, 8, 8)
    w = torch.rand(1, 1, 3, 3)
    conv = per_call_us(lambda: F.conv2d(x, w, padding=1))
    print(f"{platform.processor() or platform.machine()}, torch {torch.__version__}, 1 thread, B=1 C=1 8x8")
    print(f"F.conv2d forward: {conv:.2f} us")
    print(f"{'iterations':>10s} {'kernel us':>10s} {'vs conv2d':>10s} {'+conf+sparse us':>16s} {'vs conv2d':>10s}")
    for T in (1, 2, 4, 8, 16):
        plain, extras = per_call_us(kernel_call(8, 8, T, False)), per_call_us(kernel_call(8, 8, T, True))
        print(f"{T:10d} {plain:10.2f} {plain / conv:9.1f}x {extras:16.2f} {extras / conv:9.1f}x")
    print("both forward paths forced, conf+sparse (us; 'auto' takes the padded one up to a 64x64 frame)")
    print(f"{'size':>9s} {'iterations':>10s} {'rows':>9s} {'padded':>9s} {'rows/padded':>12s}")
    try:
        for n in (8, 16, 24, 32, 48, 64, 96, 128):
            for T in (1, 8):
                call = kernel_call(n, n, T, True)
                times = {"rows": [], "padded": []}
                for _ in range(3):  # interleaved, so that a noisy machine shifts both alike
                    for path in times:
                        set_forward_path(path)
                        times[path].append(per_call_us(call))
                rows, padded = min(times["rows"]), min(times["padded"])
                print(f"{n:>4d}x{n:<4d} {T:10d} {rows:9.2f} {padded:9.2f} {rows / padded:11.2f}x")
    finally:
        set_forward_path("auto")


if __name__ == "__main__":
    main()
