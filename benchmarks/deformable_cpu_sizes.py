"""The CPU deformable kernel by image size: the C++ forward called directly (no Python layer),
one iteration (the per-call sample table, then one step) and the cost of each further step,
and ``deformable_propagate`` itself with 6 iterations, forward and forward+backward; 1 thread,
B=1 C=1, k=3, offsets ~N(0, 1) pixels, medians of 7 rounds.

To compare two builds, run it with each on PYTHONPATH in turn, interleaved:
    PYTHONPATH=/path/to/other/checkout python benchmarks/deformable_cpu_sizes.py
"""

from __future__ import annotations

import statistics
import time

import torch

import sspn_ops
from sspn_ops import deformable_propagate
from sspn_ops.backends.cpu.extension import cpu_capability, native, require_extension
from sspn_ops.backends.custom_op import addresses, empty_c

SIZES = [(8, 8), (64, 64), (240, 320)]  # (H, W)


def per_call_us(fn, calls: int, rounds: int = 7) -> float:
    for _ in range(3):
        fn()
    times = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        for _ in range(calls):
            fn()
        times.append((time.perf_counter() - t0) / calls * 1e6)
    return statistics.median(times)


def main() -> None:
    require_extension()
    torch.set_num_threads(1)
    print(f"sspn_ops from {sspn_ops.__file__}, cpu capability {cpu_capability()}, torch {torch.__version__}")
    print("size     kernel 1 it µs  kernel step µs  public fwd 6 it µs  public fwd+bwd 6 it µs")
    for H, W in SIZES:
        g = torch.Generator().manual_seed(0)
        x = torch.rand(1, 1, H, W, generator=g)
        aff = torch.rand(1, 9, H, W, generator=g) / 9
        off = torch.randn(1, 18, H, W, generator=g)
        out = empty_c(x)
        addr = addresses(x, aff, off, None, None, out) + (0,)
        calls = max(3, 16000 // (H * W) * 8)

        def kernel(iterations):
            return lambda: native.deformable_forward_ptr(False, 1, 1, H, W, addr, 3, 1, iterations, "before", 1)

        one, five = per_call_us(kernel(1), calls), per_call_us(kernel(5), calls)
        leaves = [t.clone().requires_grad_() for t in (x, aff, off)]

        def forward():
            with torch.no_grad():
                deformable_propagate(x, aff, off, iterations=6)

        def forward_backward():
            y = deformable_propagate(*leaves, iterations=6)
            torch.autograd.grad(y.sum(), leaves)

        fwd, fb = per_call_us(forward, calls), per_call_us(forward_backward, max(3, calls // 4))
        print(f"{W}x{H:<4} {one:>15.1f} {(five - one) / 4:>15.1f} {fwd:>19.1f} {fb:>23.1f}")


if __name__ == "__main__":
    main()
