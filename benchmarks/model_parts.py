"""Where SSPN's and CSPN's inference time goes (issue 6): backbone, heads, propagation.

Each part is captured as a CUDA graph and replayed (no launch overhead), fp32 with and without
TF32, at 960x640 B=1: the backbone (U-Net), the heads on its features (SSPN: initial-depth head,
four 3x3 heads of 9 channels, TGASS and sigmoid; CSPN: one 3x3 head of 9 channels), each SSPN
head alone, and the whole model (the propagation is the rest). ``--layouts`` adds the whole
model in channels_last memory format, which cuDNN may serve with faster kernels, and the whole
model with batch norm folded into the convolutions (``sspn_ops.models.fold_batchnorm``).
``--experiments`` instead times what might shrink SSPN's extra heads: each head's convolution
alone as 3x3 and 1x1 (and 3x3 with 10 and 16 outputs), the whole models eager and as graphs
with their heads swapped for 1x1 convolutions, and eager inference with batch norm folded.

Run on the GPU machine: python3 benchmarks/model_parts.py [--repeat 50]
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from model_speed import inputs, set_tf32  # noqa: E402

from sspn_ops.bench.harness import captured, cuda_event_times, machine_description, wall_times  # noqa: E402
from sspn_ops.models import build_model, fold_batchnorm  # noqa: E402
from sspn_ops.ops.affinity import normalize_affinity  # noqa: E402


def graph_ms(fn, device, repeat):
    with torch.no_grad():
        fn()  # cudnn.benchmark's autotuning outside the capture
        torch.cuda.synchronize()
        g = captured(fn, device)
        return statistics.median(cuda_event_times(g, repeat))


def sspn_heads(model, feats):
    model.init_head(feats[8])
    for s, h in zip((8, 4, 2, 1), model.heads):
        out = h(feats[s])
        normalize_affinity(out[:, :8], "tgass")
        torch.sigmoid(out[:, 8:9])


def one_by_one(conv: nn.Conv2d) -> nn.Conv2d:
    """A 1x1 head in place of a 3x3 one (same channels, started small as the heads are)."""
    c = nn.Conv2d(conv.in_channels, conv.out_channels, 1).to(conv.weight.device)
    nn.init.normal_(c.weight, std=1e-3)
    nn.init.zeros_(c.bias)
    return c


def experiments(device, repeat, rgb, sparse, mask) -> None:
    for tf32 in (False, True):
        set_tf32(tf32)
        tag = "TF32" if tf32 else "fp32"
        for cin, s in ((192, 8), (96, 4), (64, 2), (32, 1)):
            x = torch.randn(1, cin, 640 // s, 960 // s, device=device)
            for k, cout in ((3, 9), (1, 9), (3, 10), (3, 16)):
                conv = nn.Conv2d(cin, cout, k, 1, k // 2).to(device).eval()
                print(
                    f"{tag} conv 1/{s} {cin}->{cout} {k}x{k}: "
                    f"{graph_ms(lambda: conv(x), device, repeat) * 1000:.0f} us",
                    flush=True,
                )
        for name in ("sspn", "cspn"):
            for k in (3, 1):
                model = build_model(name).to(device).eval()
                if k == 1 and name == "sspn":
                    model.init_head = one_by_one(model.init_head)
                    model.heads = nn.ModuleList(one_by_one(h) for h in model.heads)
                elif k == 1:
                    model.head = one_by_one(model.head)

                def run():
                    with torch.no_grad():
                        model(rgb, sparse, mask)

                eager = statistics.median(wall_times(run, device, repeat, 3))
                print(
                    f"{tag} {name} heads {k}x{k}: eager {eager:.2f} ms, graph {graph_ms(run, device, repeat):.2f} ms",
                    flush=True,
                )
            base = build_model(name).to(device).eval()
            for label, m in (("plain", base), ("BN folded", fold_batchnorm(base))):

                def run():
                    with torch.no_grad():
                        m(rgb, sparse, mask)

                ms = statistics.median(wall_times(run, device, repeat, 5))
                print(f"{tag} {name} eager {label}: {ms:.2f} ms, {1000 / ms:.1f} fps", flush=True)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeat", type=int, default=50)
    p.add_argument("--layouts", action="store_true", help="also time the models in channels_last (plain and BN folded)")
    p.add_argument(
        "--experiments",
        action="store_true",
        help="time 1x1 against 3x3 heads and eager BN folding instead of the parts",
    )
    args = p.parse_args()
    device = torch.device("cuda")
    torch.backends.cudnn.benchmark = True
    print(f"960x640 B=1 inference, CUDA graph replays, median of {args.repeat}, on {machine_description(device)}")
    rgb, sparse, mask, _ = inputs(1, 640, 960, device)
    if args.experiments:
        experiments(device, args.repeat, rgb, sparse, mask)
        return
    for tf32 in (False, True):
        set_tf32(tf32)
        tag = "TF32" if tf32 else "fp32"
        for name in ("sspn", "cspn"):
            model = build_model(name).to(device).eval()
            with torch.no_grad():
                feats = model.backbone(rgb, sparse * mask)
            rows = {
                "whole model": lambda: model(rgb, sparse, mask),
                "backbone": lambda: model.backbone(rgb, sparse * mask),
            }
            if name == "sspn":
                rows["heads (all, + TGASS, sigmoid)"] = lambda: sspn_heads(model, feats)
                rows["init head 1/8"] = lambda: model.init_head(feats[8])
                for s, h in zip((8, 4, 2, 1), model.heads):
                    rows[f"head 1/{s}"] = lambda h=h, s=s: h(feats[s])
            else:
                rows["head 1/1"] = lambda: model.head(feats[1])
            times = {k: graph_ms(f, device, args.repeat) for k, f in rows.items()}
            if args.layouts:
                cl = build_model(name).to(device).eval().to(memory_format=torch.channels_last)
                r, s_, m = (t.contiguous(memory_format=torch.channels_last) for t in (rgb, sparse, mask))
                times["whole model, channels_last"] = graph_ms(lambda: cl(r, s_, m), device, args.repeat)
                times["backbone, channels_last"] = graph_ms(lambda: cl.backbone(r, s_ * m), device, args.repeat)
                fcl = fold_batchnorm(cl)
                times["whole model, channels_last, BN folded"] = graph_ms(lambda: fcl(r, s_, m), device, args.repeat)
                cl = fcl = None
            folded = fold_batchnorm(model)
            times["whole model, BN folded"] = graph_ms(lambda: folded(rgb, sparse, mask), device, args.repeat)
            folded = None
            heads = times.get("heads (all, + TGASS, sigmoid)", times.get("head 1/1"))
            times["propagation (whole - backbone - heads)"] = times["whole model"] - times["backbone"] - heads
            for k, v in times.items():
                print(f"{tag:5s} {name:5s} {k:42s} {v:8.3f} ms", flush=True)
            model = feats = None  # frees them before the next model (the closures hold the names)


if __name__ == "__main__":
    main()
