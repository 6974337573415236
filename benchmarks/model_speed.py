"""Model-level speed and memory: CSPN vs NLSPN vs SSPN on one backbone, with our fused ops and
with the plain-PyTorch reference ops; and training throughput.

    python benchmarks/model_speed.py --device cuda                    # 960x640 B=1 inference + training B=6 448x608
    python benchmarks/model_speed.py --device cuda --configs eager-fp32,eager-tf32,graph-fp32,graph-tf32
    python benchmarks/model_speed.py --device cpu --threads 2 --no-train --height 320 --width 480

Inference: eval mode, ``torch.no_grad``, 800 random sparse samples; fps = batch / median time of
--repeat runs after --warmup. One table per configuration of --configs (default eager-fp32):
``eager`` calls the model, ``graph`` captures the call once as a CUDA graph
(``sspn_ops.bench.harness.captured``) and times its replay; ``fp32`` is strict fp32, ``tf32`` allows TF32
in cuDNN convolutions and matmuls. Both graph and TF32 need CUDA: on the CPU such configurations
are skipped with a note. A model whose capture fails gets a row with the reason. Peak memory: on
CUDA the allocator's peak over the whole call (model weights included: what a process needs to
run the model), for a graph over its warm-up runs and capture; on the CPU the growth of the peak
resident set over the call (weights excluded). Training (eager, once per precision among
--configs): images/s of forward, multi-scale L1 loss, backward and Adam step at batch --train-batch.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sspn_ops.bench.arguments import csv_choices  # noqa: E402
from sspn_ops.bench.harness import captured, machine_description, one_line, sync, wall_times  # noqa: E402
from sspn_ops.bench.memory import peak_memory  # noqa: E402
from sspn_ops.models import MODELS, build_model  # noqa: E402
from sspn_ops.training.loop import train_step  # noqa: E402

BACKENDS = {"fused": None, "reference": "reference"}
CONFIGS = ("eager-fp32", "eager-tf32", "graph-fp32", "graph-tf32")


def inputs(B, H, W, device, points=800, seed=0):
    g = torch.Generator().manual_seed(seed)
    rgb = torch.rand(B, 3, H, W, generator=g)
    gt = 1 + 4 * torch.rand(B, 1, H, W, generator=g)
    mask = torch.zeros(B, 1, H, W)
    flat = torch.randperm(H * W, generator=g)[:points]
    mask.view(B, -1)[:, flat] = 1
    return [t.to(device) for t in (rgb, gt * mask, mask, gt)]


def time_call(fn, device, warmup, repeat):
    """Median seconds of one call (wall time, device synchronised)."""
    return statistics.median(wall_times(fn, device, repeat, warmup)) / 1000


def inference(name, backend, args, device, graph=False):
    model = build_model(name, backend=BACKENDS[backend]).to(device).eval()
    rgb, sparse, mask, _ = inputs(args.batch, args.height, args.width, device)
    row = {"model": name, "ops": backend}

    def run():
        with torch.no_grad():
            model(rgb, sparse, mask)

    if graph:
        # One eager call first, so that cudnn.benchmark's autotuning (and its trial workspaces)
        # happens outside the capture and its memory peak.
        run()
        sync(device)
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(device)
        try:
            fn = captured(run, device)
            sync(device)
        except Exception as exc:  # noqa: BLE001 -- one model that cannot be captured must not end the run
            try:
                sync(device)
            except Exception:  # noqa: BLE001 -- the reason already recorded is the one worth reporting
                pass
            return {**row, "error": one_line(exc)}
        mib = torch.cuda.max_memory_allocated(device) / 2**20
    else:
        fn = run
    seconds = time_call(fn, device, args.warmup, args.repeat)
    if graph:
        pass  # measured over the capture above: a replay allocates nothing
    elif device.type == "cuda":
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(device)
        run()
        sync(device)
        mib = torch.cuda.max_memory_allocated(device) / 2**20
    else:
        with peak_memory(device) as peak:
            run()
        mib = peak.mib
    model = fn = None  # frees the weights and graph before the next row (the closures hold the names)
    return {**row, "ms": seconds * 1000, "fps": args.batch / seconds, "peak_mib": mib}


def training(name, args, device):
    torch.manual_seed(0)
    model = build_model(name).to(device).train()
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    rgb, sparse, mask, gt = inputs(args.train_batch, args.train_height, args.train_width, device)
    amp = {"bf16": torch.bfloat16, "fp16": torch.float16}.get(args.amp)
    scaler = torch.amp.GradScaler("cuda", enabled=args.amp == "fp16")

    def step():
        train_step(model, opt, scaler, rgb, sparse, mask, gt, amp)

    seconds = time_call(step, device, max(1, args.warmup), max(3, args.repeat // 3))
    return {"model": name, "amp": args.amp, "images_per_s": args.train_batch / seconds, "ms_per_step": seconds * 1000}


def parse_configs(text):
    return list(dict.fromkeys(csv_choices(CONFIGS, "configuration")(text)))


def set_tf32(on):
    torch.backends.cudnn.allow_tf32 = torch.backends.cuda.matmul.allow_tf32 = on


def precision_name(tf32):
    return "TF32" if tf32 else "fp32"


def profile_model(name, args, device, tf32, machine):
    """Prints where one model's eager inference spends its time (ops grouped by name)."""
    from torch.profiler import ProfilerActivity, profile

    model = build_model(name).to(device).eval()
    rgb, sparse, mask, _ = inputs(args.batch, args.height, args.width, device)
    with torch.no_grad():
        for _ in range(3):
            model(rgb, sparse, mask)
        sync(device)
        acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if device.type == "cuda" else [])
        with profile(activities=acts) as prof:
            for _ in range(5):
                model(rgb, sparse, mask)
            sync(device)
    key = "self_cuda_time_total" if device.type == "cuda" else "self_cpu_time_total"
    print(f"{name}, {args.width}x{args.height} B={args.batch} eager {precision_name(tf32)}, 5 calls, on {machine}")
    print(prof.key_averages().table(sort_by=key, row_limit=20, max_name_column_width=60), flush=True)
    del model


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--height", type=int, default=640)
    p.add_argument("--width", type=int, default=960)
    p.add_argument("--batch", type=int, default=1)
    p.add_argument("--models", default=",".join(MODELS))
    p.add_argument("--ops", default="fused,reference", help="fused (backend=None), reference")
    p.add_argument(
        "--configs",
        type=parse_configs,
        default=None,
        help=f"comma list of inference configurations, one table each, from {','.join(CONFIGS)} "
        "(default eager-fp32, or what --graph/--tf32 name)",
    )
    p.add_argument(
        "--graph",
        action="store_true",
        help="shorthand for --configs graph-fp32 (graph-tf32 with --tf32): "
        "time the replay of a CUDA graph of the inference call",
    )
    p.add_argument(
        "--tf32",
        action="store_true",
        help="shorthand for --configs eager-tf32 (graph-tf32 with --graph): "
        "allow TF32 convolutions and matmuls on CUDA",
    )
    p.add_argument("--repeat", type=int, default=20)
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--no-train", action="store_true", help="skip the training throughput")
    p.add_argument("--train-batch", type=int, default=6)
    p.add_argument("--train-height", type=int, default=448)
    p.add_argument("--train-width", type=int, default=608)
    p.add_argument("--amp", choices=("off", "bf16", "fp16"), default="off", help="autocast for the training throughput")
    p.add_argument("--json", help="also write the results here")
    p.add_argument(
        "--profile",
        action="store_true",
        help="instead of timing: torch.profiler of 5 eager inference calls per model with our ops, "
        "the 20 ops that take the most device time (where SSPN and CSPN differ)",
    )
    args = p.parse_args()
    if args.configs is None:
        args.configs = [f"{'graph' if args.graph else 'eager'}-{'tf32' if args.tf32 else 'fp32'}"]
    elif args.graph or args.tf32:
        p.error(
            f"--configs {','.join(args.configs)} with --graph/--tf32: name the mode and precision of each "
            "configuration in --configs instead (e.g. graph-tf32)"
        )
    device = torch.device(args.device)
    if args.threads:
        torch.set_num_threads(args.threads)
    if device.type == "cuda":
        torch.backends.cudnn.benchmark = True
    models = [m for m in args.models.split(",") if m]
    ops = [o for o in args.ops.split(",") if o]
    machine = machine_description(device)
    if args.profile:
        tf32 = args.configs[0].endswith("-tf32") and device.type == "cuda"
        if device.type == "cuda":
            set_tf32(tf32)
        for name in models:
            profile_model(name, args, device, tf32, machine)
        return 0
    tables = []
    for config in args.configs:
        mode, precision = config.split("-")
        graph, tf32 = mode == "graph", precision == "tf32"
        if device.type != "cuda" and (graph or tf32):
            why = "CUDA graphs need" if graph else "TF32 needs"
            print(f"{config}: skipped, {why} a CUDA device (--device {args.device})", flush=True)
            tables.append({"config": config, "skipped": f"{why} a CUDA device"})
            continue
        if device.type == "cuda":
            set_tf32(tf32)
        title = (
            f"{args.width}x{args.height} B={args.batch} inference, {'CUDA graph' if graph else 'eager'}, "
            f"{precision_name(tf32)}, on {machine}"
        )
        print(title)
        print(f"{'model':6} {'ops':9} {'ms':>9} {'fps':>8} {'peak MiB':>9}", flush=True)
        rows = []
        for name in models:
            for o in ops:
                r = inference(name, o, args, device, graph=graph)
                rows.append({"config": config, **r})
                if "error" in r:
                    print(f"{r['model']:6} {r['ops']:9} capture failed: {r['error']}", flush=True)
                    continue
                mib = r["peak_mib"] if r["peak_mib"] is None else round(r["peak_mib"])
                print(f"{r['model']:6} {r['ops']:9} {r['ms']:9.1f} {r['fps']:8.2f} {mib:>9}", flush=True)
        for name in models:
            fused = next((r for r in rows if r["model"] == name and r["ops"] == "fused" and "fps" in r), None)
            ref = next((r for r in rows if r["model"] == name and r["ops"] == "reference" and "fps" in r), None)
            if fused and ref:
                print(f"{name}: fused ops {fused['fps'] / ref['fps']:.2f}x the fps of reference ops", flush=True)
        tables.append({"config": config, "title": title, "inference": rows})
    train_rows = []
    if not args.no_train:
        # Training is always eager; TF32 changes its convolutions, so it runs once per precision.
        precisions = dict.fromkeys(c.endswith("-tf32") for c in args.configs)
        if device.type != "cuda":
            precisions = {False: None}
        for tf32 in precisions:
            if device.type == "cuda":
                set_tf32(tf32)
            print(
                f"training throughput, B={args.train_batch} {args.train_width}x{args.train_height}, amp {args.amp}, "
                f"{precision_name(tf32)}:",
                flush=True,
            )
            for name in models:
                r = training(name, args, device)
                train_rows.append({**r, "precision": precision_name(tf32)})
                print(f"{name:6} {r['images_per_s']:8.2f} images/s ({r['ms_per_step']:.0f} ms/step)", flush=True)
    if args.json:
        Path(args.json).write_text(
            json.dumps({"machine": machine, "configs": tables, "training": train_rows}, indent=2)
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
