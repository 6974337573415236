"""``sspn-ops reconstruct``: photos or a COLMAP model to a dense point cloud (docs/reconstruction.md)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Optional

from ..bench.arguments import csv_choices, int_at_least, positive_float

METHODS = ("ours", "sspn", "cspn", "linear")


def add_reconstruct_command(sub: argparse._SubParsersAction) -> None:
    r = sub.add_parser(
        "reconstruct",
        help="photos (or a COLMAP model) to a dense point cloud: SfM points, per-view completion, fusion",
        description="Projects each view's SfM points into it, completes every view's depth, fuses the depth maps "
        "with a multi-view consistency check and writes a PLY; with --gt or --reference, evaluates it "
        "(accuracy, completeness, F1 at 2 and 5 cm) next to the sparse cloud and the CSPN schedule.",
    )
    src = r.add_argument_group("input (one of)")
    src.add_argument("--images", help="folder of photos; SfM (pycolmap) runs on them unless --colmap is given")
    src.add_argument("--colmap", help="COLMAP sparse model folder (text or binary) of --images")
    src.add_argument(
        "--demo", action="store_true", help="a rendered room with known poses and exact ground truth (no input needed)"
    )
    r.add_argument("--out", default="cloud.ply", help="PLY of the cloud (default ./cloud.ply)")
    r.add_argument("--gt", help="ground-truth cloud or mesh vertices (PLY) to evaluate against")
    r.add_argument(
        "--reference",
        help="posed RGB-D folder of the same images (K.txt, poses, depth/): the scene is aligned to its poses by "
        "a similarity and evaluated against its fused depth maps",
    )
    r.add_argument(
        "--methods",
        type=csv_choices(METHODS, "method"),
        default=None,
        help="completion methods, comma-separated from ours, sspn, cspn, linear (default: ours; with ground "
        "truth ours,linear,cspn)",
    )
    r.add_argument("--checkpoint", help="a trained sspn-ops model instead of the training-free completion")
    r.add_argument("--device", default=None, help="torch device (default: cuda when available, else cpu)")
    r.add_argument("--backend", default=None, help="propagation backend (default: fastest)")
    r.add_argument(
        "--long-side",
        type=int_at_least(8),
        default=960,
        help="working resolution: larger views are shrunk to this long side, pixels (default 960)",
    )
    thr = r.add_mutually_exclusive_group()
    thr.add_argument(
        "--threshold", type=positive_float, help="fusion: depth agreement in scene units (default 0.1 when metric)"
    )
    thr.add_argument(
        "--relative-threshold", type=positive_float, help="fusion: depth agreement as a fraction of the depth"
    )
    r.add_argument(
        "--min-views", type=int_at_least(1), default=2, help="fusion: agreeing views a point needs (default 2)"
    )
    r.add_argument("--neighbours", type=int_at_least(1), default=10, help="fusion: views tested per view (default 10)")
    r.add_argument("--min-track-length", type=int_at_least(1), default=None, help="use SfM points seen by >= N views")
    r.add_argument("--max-error", type=positive_float, default=None, help="use SfM points of <= E px error")
    r.add_argument("--preview", default=None, help="PNG rendering of the clouds (default: OUT with .png)")
    r.add_argument("--work-dir", default=None, help="SfM database and model (default: a temporary folder)")
    r.add_argument("--quiet", action="store_true", help="no progress bars")


def run_reconstruct_command(args: argparse.Namespace) -> int:
    try:
        return _reconstruct(args)
    except (ValueError, TypeError, ImportError, RuntimeError) as exc:  # OS errors: cli/main.py
        message = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        print(f"sspn-ops reconstruct: error: {message}", file=sys.stderr)
        return 2


def _check_existing(flag: str, value: Optional[str], *, folder: bool) -> None:
    """A given path option names an existing folder (or file); ValueError quoting it."""
    if value and not (Path(value).is_dir() if folder else Path(value).is_file()):
        raise ValueError(f"{flag} {value!r} is not a {'folder' if folder else 'file'}")


def _reconstruct(args: argparse.Namespace) -> int:

    if args.demo and (args.images or args.colmap):
        raise ValueError("--demo renders its own scene: give it without --images/--colmap")
    if not args.demo and not args.images:
        raise ValueError("give --images DIR (with --colmap DIR for an existing model), or --demo")
    _check_existing("--colmap", args.colmap, folder=True)
    _check_existing("--images", args.images, folder=True)
    if args.gt and args.reference:
        raise ValueError("give --gt or --reference, not both")
    _check_existing("--gt", args.gt, folder=False)
    _check_existing("--reference", args.reference, folder=True)
    _check_existing("--checkpoint", args.checkpoint, folder=False)
    if args.checkpoint and args.methods:
        raise ValueError("--methods chooses training-free schedules; with --checkpoint the model completes the views")
    if Path(args.out).suffix.lower() != ".ply":
        raise ValueError(f"--out must name a .ply file, got {args.out!r}")
    for flag, path in (("--out", args.out), ("--preview", args.preview)):
        if path and not Path(path).resolve().parent.is_dir():
            raise ValueError(f"{flag} {path!r}: its folder does not exist")
    scene = gt = poses = None
    if args.demo:
        from ..multiview.rendered_scene import rendered_scene

        scene = rendered_scene()  # 320x240: --long-side does not apply
    if args.reference:
        from ..multiview.posed_rgbd import load_posed_rgbd, reference_cloud

        ref = load_posed_rgbd(args.reference)
        poses = {v.name: v.cam_to_world for v in ref.views}
        print(f"reference: {len(ref.views)} posed views; fusing their depth maps into the reference cloud")
        gt = reference_cloud(ref, device=args.device)
    elif args.gt:
        gt = args.gt
    evaluated = gt is not None or args.demo
    methods = args.methods or (["ours", "linear", "cspn"] if evaluated else ["ours"])
    out = Path(args.out)
    preview = Path(args.preview) if args.preview else out.with_suffix(".png")
    import os

    ctx = None
    if int(os.environ.get("WORLD_SIZE", "1")) > 1:  # torchrun: join its group, one GPU per process
        from ..training.distributed import setup

        ctx = setup(args.device or "auto")
    try:
        rec = _run(args, scene, out, gt, poses, methods, preview, None if ctx is None else str(ctx.device))
    finally:
        if ctx is not None:
            from ..training.distributed import teardown

            teardown(ctx)
    if rec is None:  # a torchrun process other than the first
        return 0
    for w in rec.warnings:
        print(f"sspn-ops reconstruct: warning: {w}", file=sys.stderr)
    _report(rec)
    return 0


def _run(args: argparse.Namespace, scene, out: Path, gt, poses, methods, preview: Path, device: Optional[str]):
    from ..multiview.fusion import FusionSettings
    from ..multiview.pipeline import reconstruct

    return reconstruct(
        args.images,
        colmap=args.colmap,
        scene=scene,
        out=out,
        gt=gt,
        reference_poses=poses,
        methods=methods,
        checkpoint=args.checkpoint,
        device=device or args.device,
        backend=args.backend,
        long_side=args.long_side,
        fusion=FusionSettings(args.threshold, args.relative_threshold, args.min_views, args.neighbours),
        min_track_length=args.min_track_length,
        max_error=args.max_error,
        work_dir=args.work_dir,
        preview=preview,
        progress=not args.quiet,
    )


def _report(rec) -> None:
    """The command's report: scene, per-method cloud and speed, the evaluation table, files."""
    sc = rec.scene
    print(
        f"{len(sc.views)} views, {len(sc.points)} sparse points"
        + (f", {len(sc.unregistered)} images not registered by SfM" if sc.unregistered else "")
    )
    if rec.alignment is not None:
        print(f"aligned to the reference poses: scale {rec.alignment[0]:.4g}")
    for r in rec.results.values():
        mem = f", extra peak {r.peak_mib:.0f} MiB" if r.peak_mib is not None else ""
        print(f"{r.method}: {len(r.cloud)} points, {r.seconds:.1f} s ({r.views_per_second:.2f} views/s){mem}")
    table = rec.table()
    if table:
        print(table)
    for p in rec.files:
        print(f"wrote {p}")
