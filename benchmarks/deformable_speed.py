"""NLSPN-style propagation (18 steps, k=3, B=1 960x640, sparse blended before each step): the
fused CPU backend against the reference, forward and forward+backward, medians, one run.
Run: python benchmarks/deformable_speed.py"""

import statistics
import time

import torch

from sspn_ops import deformable_propagate


def timed(f, n):
    f()
    ts = []
    for _ in range(n):
        t = time.perf_counter()
        f()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts) * 1e3


def main():
    B, H, W = 1, 640, 960
    g = torch.Generator().manual_seed(0)
    x = torch.rand(B, 1, H, W, generator=g)
    aff = torch.softmax(torch.randn(B, 9, H, W, generator=g), 1)
    off = torch.randn(B, 18, H, W, generator=g)
    mask = (torch.rand(B, 1, H, W, generator=g) < 0.01).float()
    kw = dict(iterations=18, sparse=torch.rand(B, 1, H, W, generator=g) * mask, sparse_weight=mask)
    print(f"{torch.get_num_threads()} torch threads, torch {torch.__version__}")
    with torch.no_grad():
        r = timed(lambda: deformable_propagate(x, aff, off, backend="reference", **kw), 1)
        c = timed(lambda: deformable_propagate(x, aff, off, backend="cpu", **kw), 5)
    print(f"forward: reference {r:.0f} ms, cpu {c:.0f} ms, {r / c:.1f}x")
    ts = [t.requires_grad_() for t in (aff, off)]

    def fb(backend):
        y = deformable_propagate(x, aff, off, backend=backend, **kw)
        torch.autograd.grad(y.sum(), ts)

    r, c = timed(lambda: fb("reference"), 1), timed(lambda: fb("cpu"), 3)
    print(f"forward+backward: reference {r:.0f} ms, cpu {c:.0f} ms, {r / c:.1f}x")


if __name__ == "__main__":
    main()
