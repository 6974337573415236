"""The host time of the warp backend's Python layer, measurable without a GPU: the public
``dilated_propagate(..., backend="warp")`` on Warp's CPU device with the launches left out
(``run_chain`` replaced by a no-op, so no kernel runs and the outputs are left unwritten),
forward under ``no_grad`` and forward+backward, against a no-op ``torch.autograd.Function``
with the same inputs (autograd's own floor: its graph, the sum, the gradient accumulation) and
``F.conv2d``. On a GPU host this layer is what an eager call costs on top of one graph replay
per call (docs/design.md, "Warp kernels"). One thread, minimum of rounds.

Run on any machine with warp-lang: python benchmarks/warp_host_path.py [--size 16x24]
"""

from __future__ import annotations

import argparse
import platform
import timeit

import torch
import torch.nn.functional as F


class _NoOp(torch.autograd.Function):
    """Autograd's floor: saves what the op saves, returns uninitialised gradients."""

    @staticmethod
    def forward(ctx, x, affinity, confidence, sparse, sparse_weight):
        ctx.save_for_backward(x, affinity, confidence, sparse, sparse_weight)
        return torch.empty_like(x)

    @staticmethod
    def backward(ctx, grad):
        x, affinity, confidence, _, _ = ctx.saved_tensors
        return torch.empty_like(x), torch.empty_like(affinity), torch.empty_like(confidence), None, None


def best_us(fn, number: int, rounds: int = 7) -> float:
    fn()
    return min(timeit.repeat(fn, number=number, repeat=rounds)) / number * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="16x24", help="HxW of the (1,1,H,W) input (default 16x24)")
    args = ap.parse_args()
    H, W = (int(v) for v in args.size.split("x"))
    torch.set_num_threads(1)
    from sspn_ops import dilated_propagate
    from sspn_ops.backends.warp import dilated as warp_dilated

    g = torch.Generator().manual_seed(0)
    x = torch.rand(1, 1, H, W, generator=g).requires_grad_()
    aff = (torch.rand(1, 8, H, W, generator=g) / 8).requires_grad_()
    conf = torch.rand(1, 1, H, W, generator=g).requires_grad_()
    sparse = torch.rand(1, 1, H, W, generator=g)
    sw = (torch.rand(1, 1, H, W, generator=g) < 0.2).float()
    w = torch.rand(1, 1, 3, 3, generator=g)

    def call():
        return dilated_propagate(
            x, aff, dilation=2, iterations=8, confidence=conf, sparse=sparse, sparse_weight=sw, backend="warp"
        )

    call().sum().backward()  # builds (or loads) the kernels and records the launches
    warp_dilated.run_chain = lambda like, key, addresses, launches: None

    def forward():
        with torch.no_grad():
            call()

    rows = [
        ("F.conv2d forward", best_us(lambda: F.conv2d(x.detach(), w, padding=1), 20000)),
        ("warp layer forward (no_grad)", best_us(forward, 5000)),
        (
            "no-op autograd.Function fwd+bwd",
            best_us(lambda: _NoOp.apply(x, aff, conf, sparse, sw).sum().backward(), 2000),
        ),
        ("warp layer forward+backward", best_us(lambda: call().sum().backward(), 2000)),
    ]
    print(
        f"{platform.processor() or platform.machine()}, torch {torch.__version__}, 1 thread, B=1 C=1 {H}x{W}, "
        "conf+sparse, 8 iterations, launches left out"
    )
    for name, us in rows:
        print(f"{name:34s} {us:8.1f} us")


if __name__ == "__main__":
    main()
