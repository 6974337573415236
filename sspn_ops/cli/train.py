"""The ``train`` and ``eval`` subcommands of ``sspn-ops``.

    sspn-ops train --model sspn --data nyu --train nyudepthv2/train --val nyudepthv2/val --out runs/sspn
    torchrun --nproc_per_node 4 -m sspn_ops train ...            # DDP, global batch --batch-size
    sspn-ops eval --checkpoint runs/sspn/last.pt --data nyu --root nyudepthv2/val --sampling keypoint

Library errors become one line ``sspn-ops CMD: error: ...`` on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Optional

#: Default max depth (metres) per dataset: the scale of the networks' depth input and output.
MAX_DEPTH = {"nyu": 10.0, "kitti": 90.0, "folder": 10.0}


def _size(value: str) -> Optional[tuple[int, int]]:
    try:
        h, w = (int(v) for v in value.lower().replace("x", ",").split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected HEIGHT,WIDTH in pixels (e.g. 448,608), got {value!r}") from None
    if h < 1 or w < 1:
        raise argparse.ArgumentTypeError(f"expected positive HEIGHT,WIDTH, got {value!r}")
    return h, w


def _data_options(p: argparse.ArgumentParser, *, training: bool) -> None:
    from ..training.data import DATASETS, SAMPLINGS

    g = p.add_argument_group("data")
    g.add_argument(
        "--data",
        choices=tuple(DATASETS),
        default="nyu",
        help="nyu: sparse-to-dense .h5 files; kitti: depth-completion folders; folder: root/rgb + root/depth",
    )
    g.add_argument(
        "--sampling",
        choices=SAMPLINGS,
        default=None,
        help="sparse depth: keypoint (SIFT; the default for nyu and folder), random, lidar (KITTI's "
        "velodyne_raw; the default for kitti)",
    )
    g.add_argument("--points", type=int, default=800, help="at most this many samples (default 800)")
    g.add_argument(
        "--crop",
        type=_size,
        default=None,
        help="H,W crop (default: NYU 448,608 centre; KITTI 240,1216 bottom; folder none)",
    )
    g.add_argument("--size", type=_size, default=None, help="H,W to resize to after cropping (default: keep)")
    g.add_argument(
        "--depth-scale", default="1000", help="folder data: units per metre of the depth images (default 1000)"
    )
    g.add_argument("--cache-dir", default=None, help="keep SIFT keypoints here across workers and runs")
    g.add_argument("--workers", type=int, default=0, help="DataLoader worker processes (default 0)")
    g.add_argument("--device", default="auto", help="auto (CUDA if available), cpu, cuda (default auto)")
    g.add_argument(
        "--backend", default=None, help="propagation backend (default: fastest; 'reference' for plain PyTorch)"
    )


def add_training_commands(sub) -> None:
    from ..models import MODELS
    from ..training.loop import AMP_MODES, LOGGERS

    t = sub.add_parser(
        "train",
        help="train SSPN, CSPN or NLSPN (DDP under torchrun)",
        description="Trains a depth-completion model with Adam and an exponential LR decay per epoch, "
        "evaluating every epoch; writes last.pt, train_log.csv, eval_log.csv and curves.png "
        "into --out. Run under torchrun for several GPUs or nodes.",
    )
    t.add_argument("--model", choices=tuple(MODELS), default="sspn", help="default sspn")
    t.add_argument(
        "--train", nargs="+", required=True, help="training data: NYU folder(s) or .h5 files; KITTI or folder root"
    )
    t.add_argument("--val", nargs="+", default=None, help="evaluation data (same forms), evaluated after every epoch")
    t.add_argument("--out", required=True, help="run folder (checkpoints, logs, plot)")
    t.add_argument("--epochs", type=int, default=30, help="default 30")
    t.add_argument("--batch-size", type=int, default=6, help="global batch, split over processes (default 6)")
    t.add_argument("--lr", type=float, default=1e-3, help="Adam learning rate (default 1e-3)")
    t.add_argument("--lr-decay", type=float, default=0.85, help="LR factor after every epoch (default 0.85)")
    t.add_argument("--amp", choices=AMP_MODES, default="off", help="autocast on CUDA: bf16 or fp16 (default off)")
    t.add_argument("--max-depth", type=float, default=None, help="metres (default: nyu 10, kitti 90)")
    t.add_argument("--max-steps", type=int, default=None, help="stop after this many steps")
    t.add_argument("--repeat", type=int, default=1, help="list the training frames this many times per epoch")
    t.add_argument("--no-augment", action="store_true", help="no flips or colour jitter")
    t.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")
    t.add_argument("--checkpoint-every", type=int, default=0, help="also save every N steps (default: per epoch)")
    t.add_argument("--log", choices=LOGGERS, default="csv", help="csv (default) or tensorboard")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--no-plot", action="store_true", help="skip curves.png")
    t.add_argument("--quiet", action="store_true", help="no progress bar")
    _data_options(t, training=True)

    e = sub.add_parser(
        "eval",
        help="the paper's table (RMSE, REL, δ1.02/1.05/1.10) for a checkpoint",
        description="Evaluates a trained checkpoint with keypoint or random sparse depth.",
    )
    e.add_argument("--checkpoint", required=True, help="a last.pt written by sspn-ops train")
    e.add_argument(
        "--root", nargs="+", required=True, help="evaluation data: NYU folder(s) or .h5 files; KITTI or folder root"
    )
    e.add_argument("--quiet", action="store_true", help="no progress bar")
    _data_options(e, training=False)


def _dataset(args: argparse.Namespace, roots: list[str], *, training: bool):
    from ..training.data import Augmentation, SparseSampler, build_dataset

    if args.points < 1:
        raise ValueError(f"--points must be >= 1, got {args.points}")
    sampler = SparseSampler(args.sampling, args.points, cache_dir=args.cache_dir)
    kwargs = dict(sampler=sampler, size=args.size)
    if args.crop is not None:
        kwargs["crop"] = args.crop
    if training:
        kwargs.update(augment=None if args.no_augment else Augmentation(), seed=args.seed, repeat=args.repeat)
    if args.data == "nyu":
        files: list[Path] = []
        for r in roots:
            p = Path(r)
            if not p.exists():
                raise FileNotFoundError(f"NYU data not found: {r!r}")
            files += sorted(p.rglob("*.h5")) if p.is_dir() else [p]
        return build_dataset("nyu", files, **kwargs)
    if len(roots) != 1:
        raise ValueError(f"--data {args.data} takes one root folder, got {len(roots)}")
    if args.data == "folder":
        kwargs["depth_scale"] = args.depth_scale
    return build_dataset(args.data, roots[0], **kwargs)


def run_training_command(args: argparse.Namespace) -> int:
    if args.sampling is None:  # KITTI's input is its LiDAR; elsewhere the paper's keypoints
        args.sampling = "lidar" if args.data == "kitti" else "keypoint"
    try:
        return _train(args) if args.command == "train" else _eval(args)
    except (ValueError, TypeError, FileNotFoundError, ImportError, RuntimeError, KeyError) as exc:
        message = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        print(f"sspn-ops {args.command}: error: {message}", file=sys.stderr)
        return 2


def _train(args: argparse.Namespace) -> int:
    from ..training.loop import TrainConfig, train

    cfg = TrainConfig(
        out=args.out,
        model=args.model,
        epochs=args.epochs,
        batch_size=args.batch_size,
        lr=args.lr,
        lr_decay=args.lr_decay,
        amp=args.amp,
        max_depth=args.max_depth or MAX_DEPTH[args.data],
        backend=args.backend,
        device=args.device,
        seed=args.seed,
        workers=args.workers,
        max_steps=args.max_steps,
        checkpoint_every=args.checkpoint_every,
        log=args.log,
        plot=not args.no_plot,
        progress=not args.quiet,
        extra={
            "data": args.data,
            "sampling": args.sampling,
            "points": args.points,
            "crop": args.crop,
            "size": args.size,
        },
    )
    cfg.check()
    train_set = _dataset(args, args.train, training=True)
    val_set = _dataset(args, args.val, training=False) if args.val else None
    history = train(cfg, train_set, val_set, resume=args.resume)
    import os

    if int(os.environ.get("RANK", "0")) == 0 and history["steps"]:
        first, last = history["steps"][0]["loss"], history["steps"][-1]["loss"]
        print(f"{len(history['steps'])} steps: loss {first:.4f} -> {last:.4f}; wrote {Path(args.out) / 'last.pt'}")
        if history["evals"]:
            from ..training.evaluation import paper_table

            print(paper_table({f"{args.model} epoch {e['epoch']}": e for e in history["evals"][-1:]}))
    return 0


def _eval(args: argparse.Namespace) -> int:
    import torch
    from torch.utils.data import DataLoader
    from tqdm import tqdm

    from ..training.checkpoint import load_checkpoint, model_from_state
    from ..training.evaluation import evaluate, paper_table

    device = torch.device(("cuda" if torch.cuda.is_available() else "cpu") if args.device == "auto" else args.device)
    state = load_checkpoint(args.checkpoint)
    model = model_from_state(state, args.checkpoint, backend=args.backend).to(device)
    data = _dataset(args, args.root, training=False)
    bar = tqdm(total=len(data), desc="eval", disable=args.quiet, leave=False, file=sys.stderr)
    metrics = evaluate(model, DataLoader(data, batch_size=1, num_workers=args.workers), device, progress=bar)
    bar.close()
    label = f"{state['config']['model']} ({args.sampling}, {args.points})"
    print(f"{len(data)} frames of {args.data}; checkpoint {args.checkpoint} (step {state['step']})")
    print(paper_table({label: metrics}))
    return 0
