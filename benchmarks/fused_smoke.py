"""Smoke check of the fused warp launches on the GPU before a long run: the SSPN schedule at
960x640, forward and gradients, fused (one launch per call, grid barrier) against per-step
launches. Exits 1 on a mismatch or a barrier timeout. Run: python3 benchmarks/fused_smoke.py"""
import os
import sys

import torch

from sspn_ops import dilated_propagate, warp_backend
from sspn_ops.workloads import WORKLOADS, trainable_tensors


def run(fused: str):
    os.environ["SSPN_OPS_WARP_FUSED"] = fused
    wl = WORKLOADS["sspn"]
    inputs = wl.make_inputs(1, 640, 960, device="cuda", requires_grad=True)
    out = wl.run(lambda *a, **k: dilated_propagate(*a, backend="warp", **k), inputs)
    grads = torch.autograd.grad(out, trainable_tensors(inputs), torch.ones_like(out))
    torch.cuda.synchronize()
    return [out, *grads]


def main() -> int:
    a, b = run("1"), run("0")
    worst = max((x - y).abs().max().item() for x, y in zip(a, b))
    fails = warp_backend.barrier_failures()
    print(f"fused vs per-step: largest difference {worst:.3e}, barrier timeouts {fails}")
    return 0 if worst < 1e-4 and fails == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
