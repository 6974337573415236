"""The ``complete``, ``demo`` and ``receptive-field`` subcommands of ``sspn-ops``.

Library errors (bad files, sizes, parameters, a missing optional package) become one line
``sspn-ops CMD: error: ...`` on stderr and exit status 2, as argparse's own errors do.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Callable, Optional

import numpy as np

from ..completion import core as comp
from ..metrics import TABLES

DEFAULT_DEMO_FIGURE = "sspn_demo.png"
DEFAULT_RF_FIGURE = "sspn_receptive_field.png"


def _int_list(value: str) -> list[int]:
    try:
        items = [int(v) for v in value.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer or comma-separated integers, got {value!r}") from None
    if not items or min(items) < 0:
        raise argparse.ArgumentTypeError(f"expected non-negative integers, got {value!r}")
    return items


def _schedule_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("multigrid schedule (defaults chosen on real NYUv2 frames, docs/completion.md)")
    g.add_argument(
        "--levels", type=int, default=comp.DEFAULT_LEVELS, help=f"pyramid levels (default {comp.DEFAULT_LEVELS})"
    )
    g.add_argument(
        "--iterations",
        type=_int_list,
        default=[comp.DEFAULT_ITERATIONS],
        help=f"iterations per level, one or one per level coarse to fine (default {comp.DEFAULT_ITERATIONS})",
    )
    g.add_argument(
        "--dilations",
        type=_int_list,
        default=[comp.DEFAULT_DILATIONS],
        help=f"dilation per level, one or one per level (default {comp.DEFAULT_DILATIONS})",
    )
    g.add_argument(
        "--sigma",
        type=float,
        default=comp.DEFAULT_SIGMA,
        help=f"affinity colour scale in L*a*b* units (default {comp.DEFAULT_SIGMA})",
    )
    g.add_argument("--device", default="cpu", help="torch device (default cpu)")
    g.add_argument("--backend", default=None, help="propagation backend (default: fastest for the device)")


def _schedule(args: argparse.Namespace) -> dict:
    one = lambda v: v[0] if len(v) == 1 else v  # noqa: E731
    return dict(
        levels=args.levels,
        iterations=one(args.iterations),
        dilations=one(args.dilations),
        sigma=args.sigma,
        backend=args.backend,
        device=args.device,
    )


def add_completion_commands(sub) -> None:
    c = sub.add_parser(
        "complete",
        help="dense depth from an image and sparse depth (no training)",
        description="Completes sparse depth guided by the image (edge-aware affinities, multigrid "
        "dilated propagation) and writes the dense depth and a colour-mapped preview.",
    )
    c.add_argument("--rgb", required=True, help="image file (PNG, JPEG, ...)")
    c.add_argument(
        "--sparse",
        required=True,
        help="sparse depth: depth image (0 = none), .npy depth map in metres, "
        "or an (N,3) x, y, depth array (.npy, .txt, .csv)",
    )
    c.add_argument(
        "--depth-scale",
        default="1000",
        help="units per metre of integer depth files: a number, mm (1000, default), kitti (256), tum (5000)",
    )
    c.add_argument(
        "--out",
        required=True,
        help="output: .png (16-bit, --out-scale units per metre), .npy (float metres), "
        "or a name without suffix for both; a _preview.png is written beside it",
    )
    c.add_argument("--out-scale", default="1000", help="units per metre of the 16-bit PNG output (default 1000: mm)")
    c.add_argument("--gt", help="ground-truth depth file (same formats and --depth-scale): print the metrics")
    c.add_argument(
        "--metrics", choices=tuple(TABLES), help="table for --gt (default: kitti if --depth-scale is kitti, else nyu)"
    )
    c.add_argument(
        "--checkpoint",
        help="a checkpoint of `sspn-ops train`: complete with that trained model instead "
        "of the training-free default (on --device; the other schedule options "
        "are then ignored)",
    )
    _schedule_options(c)

    d = sub.add_parser(
        "demo",
        help="the main job: keypoints -> dense depth, CSPN schedule vs multigrid, figure",
        description="Samples SIFT keypoints of a scene, completes their depth with CSPN's schedule (24 "
        "iterations, dilation 1, full resolution) and with the multigrid dilated schedule, "
        "prints metrics and times, and saves a figure. Without --rgb/--depth it uses a "
        "built-in synthetic room with exact depth.",
    )
    d.add_argument("--rgb", help="a real frame's image (needs --depth)")
    d.add_argument("--depth", help="its ground-truth depth (integer image with --depth-scale, or .npy metres)")
    d.add_argument("--depth-scale", default="1000", help="units per metre of --depth (default 1000: mm; kitti, tum)")
    d.add_argument("--points", type=int, default=800, help="at most this many keypoints (default 800, as the paper)")
    d.add_argument(
        "--sampler", choices=("sift", "fast", "uniform"), default="sift", help="where depth is known (default sift)"
    )
    d.add_argument(
        "--metrics", choices=tuple(TABLES), help="table (default: kitti if --depth-scale is kitti, else nyu)"
    )
    d.add_argument("--repeat", type=int, default=3, help="timed runs per method, median reported (default 3)")
    d.add_argument("--out", default=DEFAULT_DEMO_FIGURE, help=f"figure path (default ./{DEFAULT_DEMO_FIGURE})")
    d.add_argument("--quiet", action="store_true", help="no progress bar")
    _schedule_options(d)

    r = sub.add_parser(
        "receptive-field",
        help="how far depth travels: CSPN 24 iterations vs SSPN 4 scales x 8",
        description="Pushes an impulse through each schedule with the op and reports the reached area.",
    )
    r.add_argument("--size", type=int, default=1024, help="image side in pixels, a multiple of 8 (default 1024)")
    r.add_argument("--out", default=DEFAULT_RF_FIGURE, help=f"figure path (default ./{DEFAULT_RF_FIGURE})")
    r.add_argument("--backend", default=None, help="propagation backend (default: fastest)")


def run_completion_command(args: argparse.Namespace) -> int:
    handlers: dict[str, Callable[[argparse.Namespace], int]] = {
        "complete": _complete,
        "demo": _demo,
        "receptive-field": _receptive_field,
    }
    try:
        return handlers[args.command](args)
    except (ValueError, TypeError, FileNotFoundError, ImportError, RuntimeError) as exc:
        message = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        print(f"sspn-ops {args.command}: error: {message}", file=sys.stderr)
        return 2


def _check_out_dir(path: Path, option: str) -> None:
    if not path.parent.exists():
        raise FileNotFoundError(f"{option} folder does not exist: {str(path.parent)!r}")


def _complete(args: argparse.Namespace) -> int:
    from ..completion.depth_io import parse_depth_scale, read_depth, read_rgb, read_sparse, write_depth_png
    from ..completion.figures import depth_preview
    from ..metrics import depth_metrics, format_metrics_table, table_for_depth_scale

    scale = parse_depth_scale(args.depth_scale)
    out_scale = parse_depth_scale(args.out_scale)
    out = Path(args.out)
    if out.suffix.lower() not in ("", ".png", ".npy"):
        raise ValueError(f"--out must end in .png or .npy, or have no suffix (both), got {args.out!r}")
    _check_out_dir(out, "--out")
    rgb = read_rgb(args.rgb)
    sparse, mask = read_sparse(args.sparse, rgb.shape[:2], scale)
    gt = None
    if args.gt:
        gt = read_depth(args.gt, scale)
        if gt.shape != rgb.shape[:2]:
            raise ValueError(
                f"--gt is {gt.shape[1]}x{gt.shape[0]} (WxH) but --rgb is {rgb.shape[1]}x{rgb.shape[0]}; they must match"
            )
    start = time.perf_counter()
    if args.checkpoint:
        dense = _complete_with_model(args.checkpoint, args.device, args.backend, rgb, sparse, mask)
        method = "model"
    else:
        dense = comp.complete_depth(rgb, sparse, mask, **_schedule(args))
        method = "multigrid"
    seconds = time.perf_counter() - start
    written = []
    if out.suffix.lower() in ("", ".png"):
        written.append(write_depth_png(out.with_suffix(".png"), dense, out_scale))
    if out.suffix.lower() in ("", ".npy"):
        np.save(out.with_suffix(".npy"), dense.astype(np.float32))
        written.append(out.with_suffix(".npy"))
    import cv2

    preview = out.with_name(out.stem + "_preview.png")
    if not cv2.imwrite(str(preview), depth_preview(dense)):
        raise RuntimeError(f"could not write the preview {str(preview)!r}")
    written.append(preview)
    print(
        f"completed {rgb.shape[1]}x{rgb.shape[0]} from {int(mask.sum())} samples in {seconds * 1000:.0f} ms; "
        f"depth {float(dense.min()):.2f}..{float(dense.max()):.2f} m"
    )
    for p in written:
        print(f"wrote {p}")
    if gt is not None:
        table = table_for_depth_scale(scale, args.metrics)
        print(format_metrics_table({method: depth_metrics(dense, gt)}, table=table))
    return 0


def _complete_with_model(
    checkpoint: str, device: str, backend: Optional[str], rgb: np.ndarray, sparse: np.ndarray, mask: np.ndarray
) -> np.ndarray:
    """Dense depth (H,W) metres from a trained model: rgb (H,W,3) uint8, sparse and mask (H,W)."""
    import torch

    from ..training.checkpoint import model_from_checkpoint

    try:
        dev = torch.device(device)
    except RuntimeError as exc:
        raise ValueError(f"--device {device!r} is not a torch device: {exc}") from None
    model = model_from_checkpoint(checkpoint, backend=backend, map_location=dev).to(dev)
    img = torch.from_numpy(np.ascontiguousarray(rgb, dtype=np.float32).transpose(2, 0, 1) / 255.0)[None].to(dev)
    sp = torch.from_numpy(np.asarray(sparse, dtype=np.float32))[None, None].to(dev)
    m = torch.from_numpy(np.asarray(mask, dtype=np.float32))[None, None].to(dev)
    with torch.no_grad():
        return model(img, sp, m)["depth"][0, 0].float().cpu().numpy()


def _demo(args: argparse.Namespace) -> int:
    import torch
    from tqdm import tqdm

    from ..completion.depth_io import parse_depth_scale, read_depth, read_rgb
    from ..completion.figures import comparison_figure
    from ..completion.sampling import fast_keypoints, sift_keypoints, sparse_from_depth, uniform_points
    from ..metrics import depth_metrics, format_metrics_table, table_for_depth_scale

    if (args.rgb is None) != (args.depth is None):
        raise ValueError("--rgb and --depth go together (a real frame and its ground truth); give both or neither")
    if args.points < 1:
        raise ValueError(f"--points must be >= 1, got {args.points}")
    if args.repeat < 1:
        raise ValueError(f"--repeat must be >= 1, got {args.repeat}")
    out = Path(args.out)
    _check_out_dir(out, "--out")
    if args.rgb:
        rgb, gt = read_rgb(args.rgb), read_depth(args.depth, args.depth_scale)
        if gt.shape != rgb.shape[:2]:
            raise ValueError(
                f"--depth is {gt.shape[1]}x{gt.shape[0]} (WxH) but --rgb is {rgb.shape[1]}x{rgb.shape[0]}; "
                "they must match"
            )
        scene = f"{Path(args.rgb).name}"
    else:
        from ..completion.demo_scene import room_scene

        rgb, gt = room_scene()
        scene = "built-in synthetic room"
    H, W = gt.shape
    start = time.perf_counter()
    if args.sampler == "sift":
        points = sift_keypoints(rgb, args.points)
    elif args.sampler == "fast":
        points = fast_keypoints(rgb, args.points)
    else:
        points = uniform_points(gt.shape, args.points, mask=gt > 0)
    sample_ms = (time.perf_counter() - start) * 1000
    sparse, mask = sparse_from_depth(gt, points)
    if not mask.any():
        raise ValueError(f"none of the {len(points)} {args.sampler} points has valid depth in --depth")
    multigrid = _schedule(args)
    device = multigrid.pop("device")
    cspn = dict(comp.CSPN_SCHEDULE, sigma=args.sigma, backend=args.backend)
    its = multigrid["iterations"]
    label_mg = f"multigrid: {args.levels} levels x {its if isinstance(its, int) else its} it"
    methods = [("CSPN schedule: 24 it, d=1", cspn), (label_mg, multigrid)]
    print(
        f"{scene}, {W}x{H}: {int(mask.sum())} of {len(points)} {args.sampler} points with depth "
        f"({sample_ms:.0f} ms to detect); {torch.get_num_threads()} torch threads, device {device}"
    )
    results, times = [], {}
    bar = tqdm(
        total=len(methods) * (args.repeat + 1), desc="completing", disable=args.quiet, leave=False, file=sys.stderr
    )
    for label, cfg in methods:
        runs = []
        for i in range(args.repeat + 1):  # the first run warms up (allocations, backend choice)
            t0 = time.perf_counter()
            dense = comp.complete_depth(rgb, sparse, mask, device=device, **cfg)
            if i:
                runs.append(time.perf_counter() - t0)
            bar.update(1)
        results.append((label, dense, depth_metrics(dense, gt)))
        times[label] = {"ms": f"{np.median(runs) * 1000:.0f}"}
    bar.close()
    table = table_for_depth_scale(parse_depth_scale(args.depth_scale) if args.rgb else None, args.metrics)
    print(format_metrics_table({label: m for label, _, m in results}, extra=times, table=table))
    comparison_figure(
        out,
        rgb,
        points[mask[points[:, 1], points[:, 0]] > 0],
        gt,
        results,
        title=f"{scene}: {int(mask.sum())} {args.sampler.upper()} keypoints",
    )
    print(f"wrote {out}")
    return 0


def _receptive_field(args: argparse.Namespace) -> int:
    from ..completion.figures import receptive_field_figure
    from ..completion.receptive_field import compare

    if args.size < 64 or args.size % 8:
        raise ValueError(f"--size must be a multiple of 8 and >= 64, got {args.size}")
    out = Path(args.out)
    _check_out_dir(out, "--out")
    cspn, sspn, ratio = compare(args.size, backend=args.backend)
    for f in (cspn, sspn):
        print(f"{f.name}: reaches {f.area} px (widest row {f.extent} px); 95% of the response in {f.mass_area} px")
    print(
        f"area ratio SSPN / CSPN: {ratio:.0f}x reached, {sspn.mass_area / cspn.mass_area:.0f}x by 95% of the response "
        f"(the paper: about 93x)"
    )
    if sspn.extent >= args.size:
        print(f"note: the SSPN field reaches the image border at --size {args.size}; a larger size measures it whole")
    receptive_field_figure(out, [cspn, sspn], ratio=ratio)
    print(f"wrote {out}")
    return 0
