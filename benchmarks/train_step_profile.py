"""Where an SSPN training step spends its GPU time, and the share of the propagation in it.

One eager training step (forward, multi-scale L1 loss, backward, Adam) of the SSPN model at
batch 6, 448x608 (the paper's NYUv2 crop), profiled with torch.profiler over --steps steps
after warm-up. Every CUDA kernel's time is attributed to "propagation" when it is one of the
op's kernels (the Warp forward/backward step, accumulation, centre-weight and confidence
kernels, or the fused CPU op's, never on CUDA) and to "rest" otherwise; the step's wall time
is timed separately, without the profiler.

    python benchmarks/train_step_profile.py [--batch 6 --height 448 --width 608 --steps 5]
"""

from __future__ import annotations

import argparse
import collections
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sspn_ops.models import build_model  # noqa: E402
from sspn_ops.training.loop import train_step  # noqa: E402

# Kernel names of the op (Warp names kernels after their Python function, plus a hash).
PROPAGATION_KERNELS = (
    "forward_step",
    "backward_step",
    "accumulate",
    "centre_weight",
    "confidence_grad",
    "apply_confidence",
    "blend_",
)


def _inputs(B, H, W, device, points=800, seed=0):
    g = torch.Generator().manual_seed(seed)
    rgb = torch.rand(B, 3, H, W, generator=g)
    gt = 1 + 4 * torch.rand(B, 1, H, W, generator=g)
    mask = torch.zeros(B, 1, H, W)
    mask.view(B, -1)[:, torch.randperm(H * W, generator=g)[:points]] = 1
    return [t.to(device) for t in (rgb, gt * mask, mask, gt)]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="sspn")
    ap.add_argument("--batch", type=int, default=6)
    ap.add_argument("--height", type=int, default=448)
    ap.add_argument("--width", type=int, default=608)
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--tf32", action="store_true", help="allow TF32 in cuDNN and matmuls (PyTorch's cuDNN default)")
    args = ap.parse_args()
    if not torch.cuda.is_available():
        ap.error("needs a CUDA device")
    torch.backends.cudnn.allow_tf32 = torch.backends.cuda.matmul.allow_tf32 = args.tf32
    device = torch.device("cuda")
    torch.manual_seed(0)
    model = build_model(args.model).to(device).train()
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    scaler = torch.amp.GradScaler("cuda", enabled=False)
    rgb, sparse, mask, gt = _inputs(args.batch, args.height, args.width, device)

    def step():
        train_step(model, opt, scaler, rgb, sparse, mask, gt, None)

    for _ in range(3):
        step()
    torch.cuda.synchronize()
    walls = []
    for _ in range(args.steps * 2):
        t0 = time.perf_counter()
        step()
        torch.cuda.synchronize()
        walls.append((time.perf_counter() - t0) * 1e3)
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CUDA]) as prof:
        for _ in range(args.steps):
            step()
        torch.cuda.synchronize()
    totals: dict = collections.defaultdict(float)
    for ev in prof.events():
        if ev.device_type == torch.autograd.DeviceType.CUDA:
            totals[ev.name] += ev.device_time_total if hasattr(ev, "device_time_total") else ev.cuda_time_total
    prop = sum(us for name, us in totals.items() if any(k in name for k in PROPAGATION_KERNELS))
    total = sum(totals.values())
    precision = "TF32" if args.tf32 else "strict fp32"
    print(
        f"{args.model} training step, B={args.batch} {args.width}x{args.height}, {precision}, on "
        f"{torch.cuda.get_device_name()}, torch {torch.__version__}"
    )
    print(f"wall time per step: median {statistics.median(walls):.2f} ms ({len(walls)} steps, no profiler)")
    print(
        f"GPU kernel time per step: {total / args.steps / 1e3:.2f} ms, of which propagation "
        f"{prop / args.steps / 1e3:.3f} ms ({100 * prop / total:.2f}%)"
    )
    print(f"{'kernel':70s} {'ms/step':>8s}")
    for name, us in sorted(totals.items(), key=lambda kv: -kv[1])[:15]:
        short = name if len(name) < 70 else name[:67] + "..."
        print(f"{short:70s} {us / args.steps / 1e3:8.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
