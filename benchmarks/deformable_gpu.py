"""NLSPN-style propagation on the GPU (issue 4's target): 18 deformable steps, k=3, B=1 960x640,
sparse blended before each step, forward and forward+backward, in one run:

- ``torchvision``: the loop NLSPN runs, one ``torchvision.ops.deform_conv2d`` per step (ones
  weight, affinity as the modulation mask, groups=C);
- ``reference`` and ``compiled``: sspn_ops' pure-PyTorch reference, eager and torch.compile'd;
- ``warp`` and ``warp+graph``: our backend, called eagerly and replayed as a CUDA graph.

Prints medians (CUDA events around each run), the ratios against torchvision, the reference and
compiled, the extra peak memory, and the largest per-step difference from torchvision.
Run on the GPU machine: python3 benchmarks/deformable_gpu.py [--repeat 50]
"""
from __future__ import annotations

import argparse
import statistics

import torch

from sspn_ops import deformable_propagate, reference
from sspn_ops.bench import captured


def torchvision_loop(x, aff, off, *, iterations, sparse, sparse_weight, kernel_size=3, dilation=1):
    from torchvision.ops import deform_conv2d

    C = x.shape[1]
    weight = torch.ones(C, 1, kernel_size, kernel_size, device=x.device, dtype=x.dtype)
    pad = dilation * (kernel_size // 2)
    for _ in range(iterations):
        x = sparse_weight * sparse + (1 - sparse_weight) * x
        x = deform_conv2d(x, off, weight, padding=pad, dilation=dilation, mask=aff)
    return x


def inputs(B=1, H=640, W=960, device="cuda", grad=False, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(B, 1, H, W, generator=g)
    aff = torch.softmax(torch.randn(B, 9, H, W, generator=g), 1)
    off = torch.randn(B, 18, H, W, generator=g)
    mask = (torch.rand(B, 1, H, W, generator=g) < 0.01).float()
    sparse = torch.rand(B, 1, H, W, generator=g) * mask
    ts = [t.to(device) for t in (x, aff, off, sparse, mask)]
    for t in ts[1:3]:
        t.requires_grad_(grad)
    return ts


def implementations():
    ours = lambda backend: (lambda x, a, o, **kw: deformable_propagate(x, a, o, backend=backend, inject="before", **kw))
    ref = lambda x, a, o, **kw: reference.deformable_propagate(x, a, o, inject="before", **kw)
    return {"torchvision": torchvision_loop, "reference": ref, "compiled": torch.compile(ref, fullgraph=True),
            "warp": ours("warp")}


def timed(fn, repeat, warmup=3):
    for _ in range(warmup):
        fn()
    torch.cuda.synchronize()
    times = []
    for _ in range(repeat):
        a, b = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        a.record()
        fn()
        b.record()
        b.synchronize()
        times.append(a.elapsed_time(b))
    torch.cuda.reset_peak_memory_stats()
    base = torch.cuda.memory_allocated()
    fn()
    torch.cuda.synchronize()
    return statistics.median(times), (torch.cuda.max_memory_allocated() - base) / 2**20


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=30)
    ap.add_argument("--steps", type=int, default=18)
    args = ap.parse_args()
    impls = implementations()
    print(f"{torch.cuda.get_device_name()}, torch {torch.__version__}; NLSPN-style {args.steps} steps, k=3, "
          f"B=1 960x640 fp32, median of {args.repeat}")
    # Exactness: our step against torchvision's, one step at a time.
    x, aff, off, sparse, mask = inputs()
    worst = 0.0
    with torch.no_grad():
        s = x
        for _ in range(3):
            want = torchvision_loop(s, aff, off, iterations=1, sparse=sparse, sparse_weight=mask)
            got = deformable_propagate(s, aff, off, iterations=1, sparse=sparse, sparse_weight=mask, backend="warp")
            worst = max(worst, (got - want).abs().max().item())
            s = want
    print(f"largest per-step difference from torchvision: {worst:.2e}")
    rows = []
    for mode in ("forward", "forward+backward"):
        x, aff, off, sparse, mask = inputs(grad=mode != "forward")
        kw = dict(iterations=args.steps, sparse=sparse, sparse_weight=mask)
        for name, f in list(impls.items()) + [("warp+graph", impls["warp"])]:
            def once(f=f):
                if mode == "forward":
                    with torch.no_grad():
                        f(x, aff, off, **kw)
                else:
                    y = f(x, aff, off, **kw)
                    torch.autograd.grad(y.sum(), (aff, off))

            run = captured(once, torch.device("cuda")) if name.endswith("+graph") else once
            ms, mib = timed(run, args.repeat)
            rows.append((mode, name, ms, mib))
    base = {(m, n): ms for m, n, ms, _ in rows}
    print(f"{'mode':17s} {'impl':12s} {'median ms':>9s} {'vs tv':>6s} {'vs eager':>8s} {'vs compiled':>11s} {'peak MiB':>8s}")
    for mode, name, ms, mib in rows:
        r = [base[(mode, b)] / ms for b in ("torchvision", "reference", "compiled")]
        print(f"{mode:17s} {name:12s} {ms:9.3f} {r[0]:5.1f}x {r[1]:7.1f}x {r[2]:10.1f}x {mib:8.0f}")


if __name__ == "__main__":
    main()
