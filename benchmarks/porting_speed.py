"""Speed of the compat adapters against the loops they replace (CPU, B=1 960x640): the
figures of docs/porting.md. Run: python benchmarks/porting_speed.py"""

import statistics
import time

import torch
import torch.nn.functional as F

from sspn_ops import reference
from sspn_ops.compat import cspn, penet

torch.manual_seed(0)
B, H, W = 1, 640, 960


def bench(f, n):
    f()
    ts = []
    for _ in range(n):
        t = time.perf_counter()
        f()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts) * 1e3


def penet_loop(kernel, h0, sparse, mask, k, steps):
    h = h0
    for _ in range(steps):
        cols = F.unfold(h, k, padding=(k - 1) // 2).clone()
        cols[:, (k * k - 1) // 2] = h0.reshape(B, H * W)
        h = (cols * kernel.reshape(B, k * k, H * W)).sum(1).view(B, 1, H, W)
        h = (1 - mask) * h + mask * sparse
    return h


for k in (3,):
    kernel = torch.softmax(torch.randn(B, k * k, H, W), 1).requires_grad_()
    h0 = torch.rand(B, 1, H, W)
    mask = (torch.rand(B, 1, H, W) < 0.01).float()
    sparse = torch.rand(B, 1, H, W) * mask
    with torch.no_grad():
        a = bench(lambda: penet_loop(kernel, h0, sparse, mask, k, 12), 3)
        b = bench(lambda: penet.penet_propagate(kernel, h0, sparse, mask, iterations=12), 7)
    print(f"PENet k={k} 12 steps fwd: loop {a:.1f} ms, sspn_ops {b:.1f} ms, {a / b:.1f}x")

    def fb(f):
        out = f()
        torch.autograd.grad(out.sum(), kernel)

    a = bench(lambda: fb(lambda: penet_loop(kernel, h0, sparse, mask, k, 12)), 3)
    b = bench(lambda: fb(lambda: penet.penet_propagate(kernel, h0, sparse, mask, iterations=12)), 7)
    print(f"PENet k={k} 12 steps fwd+bwd: loop {a:.1f} ms, sspn_ops {b:.1f} ms, {a / b:.1f}x")
g = torch.randn(B, 8, H, W, requires_grad=True)
h0 = torch.rand(B, 1, H, W)
mask = (torch.rand(B, 1, H, W) < 0.01).float()
sparse = torch.rand(B, 1, H, W) * mask


def cspn_ref():
    w = cspn.normalize_at_target(cspn.scatter_to_gather(g))
    return reference.dilated_propagate(h0, w, iterations=24, center="initial", sparse=sparse, sparse_weight=mask)


with torch.no_grad():
    a = bench(cspn_ref, 3)
    b = bench(lambda: cspn.cspn_propagate(g, h0, sparse, mask), 7)
print(f"CSPN 24 steps fwd: unfold loop {a:.1f} ms, sspn_ops {b:.1f} ms, {a / b:.1f}x")
