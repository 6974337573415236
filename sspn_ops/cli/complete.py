"""The ``complete``, ``demo`` and ``receptive-field`` subcommands of ``sspn-ops``.

Library errors (bad files, sizes, parameters, a missing optional package) become one line
``sspn-ops CMD: error: ...`` on stderr and exit status 2, as argparse's own errors do; OS
errors (a folder that cannot be written, a full disk) get the same treatment in
:func:`sspn_ops.cli.main.main`. Doubtful input (depth far outside 0.3..300 m at the given
scale, "sparse" depth on more than 30% of the pixels) gets one line
``sspn-ops CMD: warning: ...`` on stderr and the command goes on.

Every file a command writes goes through
:class:`sspn_ops.completion.atomic_outputs.AtomicOutputs`: reserved (checked) before the
work, written to temporaries, renamed into place together; a failure leaves none of them.
"""

from __future__ import annotations

import argparse
import errno
import io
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
    g = p.add_argument_group("training-free completion (defaults chosen on the shared real frames, docs/completion.md)")
    g.add_argument(
        "--levels", type=int, default=comp.DEFAULT_LEVELS, help=f"pyramid levels (default {comp.DEFAULT_LEVELS})"
    )
    g.add_argument(
        "--iterations",
        type=_int_list,
        default=None,
        help=f"iterations per level, one or one per level coarse to fine (default {comp.DEFAULT_ITERATIONS} a "
        f"level, {comp.DEFAULT_FINE_ITERATIONS} at the finest)",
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
    g.add_argument(
        "--fit",
        choices=comp.FITS,
        default=comp.DEFAULT_FIT,
        help=f"plane: a weighted local plane per pixel, exact on planes; mean: the weighted mean of the "
        f"samples (default {comp.DEFAULT_FIT})",
    )
    g.add_argument(
        "--passes",
        type=int,
        default=comp.DEFAULT_PASSES,
        help=f"passes; each after the first also stops at the previous one's depth edges "
        f"(default {comp.DEFAULT_PASSES})",
    )
    g.add_argument("--device", default="cpu", help="torch device (default cpu)")
    g.add_argument("--backend", default=None, help="propagation backend (default: fastest for the device)")


def _schedule(args: argparse.Namespace) -> dict:
    one = lambda v: v[0] if len(v) == 1 else v  # noqa: E731
    return dict(
        levels=args.levels,
        iterations=None if args.iterations is None else one(args.iterations),
        dilations=one(args.dilations),
        sigma=args.sigma,
        fit=args.fit,
        passes=args.passes,
        backend=args.backend,
        device=args.device,
    )


def _linear(rgb: np.ndarray, sparse: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """The yardstick a user would try first: linear interpolation on the samples' Delaunay triangles."""
    from ..completion.baselines import linear_depth

    return linear_depth(rgb, sparse, mask)


def _require_scipy(what: str) -> None:
    """Checked before the work: the linear-interpolation row needs scipy's Delaunay."""
    import importlib.util

    if importlib.util.find_spec("scipy") is None:
        raise ValueError(
            f"{what} prints linear interpolation beside ours, which needs scipy: pip install 'sspn_ops[complete]'"
        )


#: Label of the linear-interpolation row of ``demo`` and ``complete --gt``.
LINEAR_LABEL = "linear interpolation (Delaunay)"


def add_completion_commands(sub) -> None:
    c = sub.add_parser(
        "complete",
        help="dense depth from an image and sparse depth (no training)",
        description="Completes sparse depth guided by the image (edge-aware affinities, local planes "
        "fitted through multigrid dilated propagation) and writes the dense depth and a colour-mapped "
        "preview; with --gt it also prints linear interpolation's and the CSPN schedule's metrics.",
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
        default=None,
        help="units per metre of integer depth files: a number, mm (1000), kitti (256), tum (5000); "
        "default mm for 16-bit files; 8-bit files need it given",
    )
    c.add_argument(
        "--out",
        required=True,
        help="output: .png (16-bit, --out-scale units per metre), .npy (float metres, lossless), "
        "or a name without suffix for both; a _preview.png (colour bar, depth range) is written beside it",
    )
    c.add_argument(
        "--out-scale",
        default=None,
        help="units per metre of the 16-bit PNG output (default: --depth-scale's, else 1000 = mm); depth "
        "beyond 65535 / scale metres is an error, never clipped",
    )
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
    c.add_argument(
        "--normals",
        metavar="FILE",
        help="with a --checkpoint trained with --normals: the frame's surface normal map, its size: .npy float "
        "(H,W,3) in [-1,1], or an 8/16-bit RGB PNG with R,G,B = x,y,z mapped from [-1,1]; unit vectors in the "
        "camera frame, x right, y down, z forward (no estimator is bundled)",
    )
    _schedule_options(c)

    d = sub.add_parser(
        "demo",
        help="the main job: keypoints -> dense depth, ours vs linear interpolation and CSPN, figure",
        description="Samples SIFT keypoints of a scene, completes their depth with CSPN's schedule (24 "
        "iterations, dilation 1, full resolution), with linear interpolation on their Delaunay "
        "triangles and with ours (local planes on a multigrid dilated schedule, two passes), "
        "prints metrics and times, and saves a figure. Without --rgb/--depth it uses a "
        "built-in synthetic room with exact depth.",
    )
    d.add_argument("--rgb", help="a real frame's image (needs --depth)")
    d.add_argument("--depth", help="its ground-truth depth (integer image with --depth-scale, or .npy metres)")
    d.add_argument(
        "--depth-scale",
        default=None,
        help="units per metre of --depth: a number, mm (1000), kitti (256), tum (5000); default mm for 16-bit "
        "files; 8-bit files need it given",
    )
    d.add_argument(
        "--points",
        type=int,
        default=800,
        help="at most this many keypoints, detected where --depth is valid (default 800, as the paper)",
    )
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
    except (ValueError, TypeError, ImportError, RuntimeError) as exc:  # OS errors: cli/main.py
        message = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        print(f"sspn-ops {args.command}: error: {message}", file=sys.stderr)
        return 2


def _warn(args: argparse.Namespace, message: Optional[str]) -> None:
    """The CLI's one way to warn: one line on stderr (nothing for None)."""
    if message:
        print(f"sspn-ops {args.command}: warning: {message}", file=sys.stderr)


def _figure_bytes(draw: Callable[[io.BytesIO], object]) -> bytes:
    buf = io.BytesIO()
    draw(buf)
    return buf.getvalue()


def _warm_up_crop(rgb: np.ndarray, sparse: np.ndarray, size: int = 64):
    """The top-left ``size`` x ``size`` of the inputs with one sample (the median depth) at its
    centre: a cheap first call that loads the backend and its kernels for the real one."""
    h, w = min(size, rgb.shape[0]), min(size, rgb.shape[1])
    sp = np.zeros((h, w), np.float32)
    sp[h // 2, w // 2] = float(np.median(sparse[sparse > 0]))
    return np.ascontiguousarray(rgb[:h, :w]), sp, (sp > 0).astype(np.float32)


def _complete(args: argparse.Namespace) -> int:
    from ..completion.atomic_outputs import AtomicOutputs
    from ..completion.depth_io import (
        check_png_range,
        density_warning,
        depth_is_scaled,
        depth_range_warning,
        encode_depth_png,
        parse_depth_scale,
        read_depth,
        read_rgb,
        read_sparse,
    )
    from ..completion.figures import depth_preview, png_bytes
    from ..metrics import depth_metrics, format_metrics_table, table_for_depth_scale

    scale = parse_depth_scale(args.depth_scale)  # None: not given (mm for 16-bit files)
    # The PNG keeps the input's units unless told otherwise: KITTI in, KITTI out (to 256 m).
    out_scale = parse_depth_scale(args.out_scale) if args.out_scale is not None else (scale or 1000.0)
    out = Path(args.out)
    suffix = out.suffix.lower()
    if suffix not in ("", ".png", ".npy"):
        raise ValueError(f"--out must end in .png or .npy, or have no suffix (both), got {args.out!r}")
    if suffix == "" and out.is_dir():
        raise IsADirectoryError(
            errno.EISDIR, f"--out {args.out!r} is a folder; give a file name in it, e.g. {str(out / 'dense')!r}"
        )
    png = out.with_suffix(".png") if suffix in ("", ".png") else None
    npy = out.with_suffix(".npy") if suffix in ("", ".npy") else None
    preview = out.with_name(out.stem + "_preview.png")
    npy_hint = f"--out {out.with_suffix('.npy')}"
    rgb = read_rgb(args.rgb)
    sparse, mask = read_sparse(args.sparse, rgb.shape[:2], scale, scale_name="--depth-scale")
    _warn(
        args,
        depth_range_warning(
            sparse, name="--sparse", scale=scale, scaled=depth_is_scaled(args.sparse), scale_name="--depth-scale"
        ),
    )
    _warn(args, density_warning(mask, name="--sparse"))
    normals = None
    if args.normals:
        if not args.checkpoint:
            raise ValueError(
                "--normals needs --checkpoint (a model trained with --normals); the training-free completion "
                "takes no normals"
            )
        from ..training.data.normals import read_normals

        normals = read_normals(args.normals, rgb.shape[:2], name="--normals")
    gt = None
    if args.gt:
        gt = read_depth(args.gt, scale, scale_name="--depth-scale")
        if gt.shape != rgb.shape[:2]:
            raise ValueError(
                f"--gt is {gt.shape[1]}x{gt.shape[0]} (WxH) but --rgb is {rgb.shape[1]}x{rgb.shape[0]}; they must match"
            )
        _warn(
            args,
            depth_range_warning(
                gt, name="--gt", scale=scale, scaled=depth_is_scaled(args.gt), scale_name="--depth-scale"
            ),
        )
    if png is not None:  # the training-free result stays within the samples' range: fail before the work
        check_png_range(
            float(sparse[mask > 0].max()), out_scale, what="--sparse", scale_name="--out-scale", npy_hint=npy_hint
        )
    if gt is not None:
        _require_scipy("--gt")
    paths = [p for p in (png, npy, preview) if p is not None]
    with AtomicOutputs({p: "--out" for p in paths}) as outputs:  # the folder is checked here, before the work
        start = time.perf_counter()
        if args.checkpoint:
            run = _model_runner(args.checkpoint, args.device, args.backend, normals)
            method, setup = "model", "load the checkpoint, then a first call"
        else:
            schedule = _schedule(args)
            run = lambda r, s, m: comp.complete_depth(r, s, m, **schedule)  # noqa: E731
            method, setup = "ours (training-free)", "load the propagation backend and its kernels: a first call"
        crop = _warm_up_crop(rgb, sparse)
        run(*crop)
        setup_seconds = time.perf_counter() - start
        start = time.perf_counter()
        dense = run(rgb, sparse, mask)
        seconds = time.perf_counter() - start
        if png is not None:
            check_png_range(
                float(np.nanmax(dense)),
                out_scale,
                what="the completed depth",
                scale_name="--out-scale",
                npy_hint=npy_hint,
            )
            outputs.write(png, encode_depth_png(dense, out_scale))
        if npy is not None:
            buf = io.BytesIO()
            np.save(buf, dense.astype(np.float32))
            outputs.write(npy, buf.getvalue())
        outputs.write(preview, png_bytes(depth_preview(dense, colorbar=True)))
        written = outputs.commit()
    print(
        f"setup {setup_seconds:.2f} s ({setup} on a {crop[0].shape[1]}x{crop[0].shape[0]} crop; paid once per process)"
    )
    print(
        f"completed {rgb.shape[1]}x{rgb.shape[0]} from {int(mask.sum())} samples in {seconds * 1000:.0f} ms "
        f"(this call alone, after the setup); depth {float(dense.min()):.2f}..{float(dense.max()):.2f} m"
    )
    for p in written:
        print(f"wrote {p}" + (f" (16-bit, {out_scale:g} units per metre)" if p == png else ""))
    if gt is not None:
        # What a user would compare against, on the same samples: the default's yardsticks.
        rows, extra = {method: depth_metrics(dense, gt)}, {method: {"ms": f"{seconds * 1000:.0f}"}}
        cspn = dict(comp.CSPN_SCHEDULE, sigma=args.sigma, backend=args.backend, device=args.device)
        for label, fn in (
            (LINEAR_LABEL, _linear),
            ("CSPN schedule: 24 it, d=1", lambda r, s, m: comp.complete_depth(r, s, m, **cspn)),
        ):
            t0 = time.perf_counter()
            other = fn(rgb, sparse, mask)
            extra[label] = {"ms": f"{(time.perf_counter() - t0) * 1000:.0f}"}
            rows[label] = depth_metrics(other, gt)
        table = table_for_depth_scale(scale, args.metrics)
        print(format_metrics_table(rows, extra=extra, table=table))
    return 0


def _model_runner(
    checkpoint: str, device: str, backend: Optional[str], normals: Optional[np.ndarray] = None
) -> Callable:
    """A function (rgb (h,w,3) uint8, sparse (h,w), mask (h,w)) -> dense (h,w) metres with the
    trained model of ``checkpoint`` on ``device``. ``normals`` (H,W,3), the frame's normal map
    (--normals), is given to a model trained with normals, cropped to the top-left (h,w) of each
    call (the warm-up call runs on the frame's top-left corner); ValueError when the model takes
    normals and none are given, or takes none and they are."""
    from ..training.runner import check_normals_given, model_runner

    try:
        batched = model_runner(checkpoint, device, backend)
    except ValueError as exc:
        raise ValueError(f"--{exc}") if str(exc).startswith("device ") else exc from None
    check_normals_given(
        batched.takes_normals,
        normals is not None,
        checkpoint,
        normals_name="--normals",
        checkpoint_name="--checkpoint",
        how_to_give="give the frame's normal map with --normals FILE",
    )

    def run(rgb: np.ndarray, sparse: np.ndarray, mask: np.ndarray) -> np.ndarray:
        n = None if normals is None else normals[None, : rgb.shape[0], : rgb.shape[1]]
        return batched(np.asarray(rgb)[None], np.asarray(sparse)[None], np.asarray(mask)[None], n)[0]

    return run


def _demo(args: argparse.Namespace) -> int:
    from ..completion.atomic_outputs import AtomicOutputs
    from ..completion.depth_io import depth_is_scaled, depth_range_warning, parse_depth_scale, read_depth, read_rgb
    from ..completion.figures import require_matplotlib

    if (args.rgb is None) != (args.depth is None):
        raise ValueError("--rgb and --depth go together (a real frame and its ground truth); give both or neither")
    if args.points < 1:
        raise ValueError(f"--points must be >= 1, got {args.points}")
    if args.repeat < 1:
        raise ValueError(f"--repeat must be >= 1, got {args.repeat}")
    require_matplotlib()  # before the work, not after it
    scale = parse_depth_scale(args.depth_scale)
    if args.rgb:
        rgb, gt = read_rgb(args.rgb), read_depth(args.depth, scale, scale_name="--depth-scale")
        if gt.shape != rgb.shape[:2]:
            raise ValueError(
                f"--depth is {gt.shape[1]}x{gt.shape[0]} (WxH) but --rgb is {rgb.shape[1]}x{rgb.shape[0]}; "
                "they must match"
            )
        _warn(
            args,
            depth_range_warning(
                gt, name="--depth", scale=scale, scaled=depth_is_scaled(args.depth), scale_name="--depth-scale"
            ),
        )
        scene = f"{Path(args.rgb).name}"
    else:
        from ..completion.demo_scene import room_scene

        rgb, gt = room_scene()
        scene = "built-in synthetic room"
    valid = np.isfinite(gt) & (gt > 0)
    if not valid.any():
        raise ValueError("--depth has no valid pixel (every depth is 0, negative or not finite)")
    with AtomicOutputs({args.out: "--out"}) as outputs:  # the folder is checked now, before the work
        return _demo_run(args, outputs, rgb, gt, valid, scene, scale)


def _demo_run(args, outputs, rgb, gt, valid, scene, scale) -> int:
    _require_scipy("demo")
    import torch
    from tqdm import tqdm

    from ..completion.figures import comparison_figure
    from ..completion.sampling import (
        SIFT_CONTRAST_THRESHOLD,
        fast_keypoints,
        sift_keypoints_filled,
        sparse_from_depth,
        uniform_points,
    )
    from ..metrics import depth_metrics, format_metrics_table, table_for_depth_scale

    H, W = gt.shape
    start = time.perf_counter()
    # Keypoints only where the depth is valid: a keypoint without depth is a wasted sample
    # (KITTI's ground truth covers ~20% of the frame; unrestricted SIFT kept 93 of 800). Where
    # the strong SIFT keypoints there are too few, weaker ones fill up (strongest still first).
    lowered = ""
    if args.sampler == "sift":
        points, contrast = sift_keypoints_filled(rgb, args.points, valid)
        if contrast != SIFT_CONTRAST_THRESHOLD:
            lowered = f", SIFT contrast threshold lowered to {contrast:g} to find them"
    elif args.sampler == "fast":
        points = fast_keypoints(rgb, args.points, mask=valid)
    else:
        points = uniform_points(gt.shape, args.points, mask=valid)
    sample_ms = (time.perf_counter() - start) * 1000
    sparse, mask = sparse_from_depth(gt, points)
    if not mask.any():
        raise ValueError(f"the {args.sampler} detector found no point where --depth is valid")
    ours = _schedule(args)
    device = ours.pop("device")
    cspn = dict(comp.CSPN_SCHEDULE, sigma=args.sigma, backend=args.backend)
    fit = "local planes" if args.fit == "plane" else "weighted mean"
    label_ours = f"ours: {fit}, {args.levels} levels, {args.passes} pass{'es' * (args.passes > 1)}"
    methods = [
        ("CSPN schedule: 24 it, d=1", lambda r, s, m: comp.complete_depth(r, s, m, device=device, **cspn)),
        (LINEAR_LABEL, _linear),
        (label_ours, lambda r, s, m: comp.complete_depth(r, s, m, device=device, **ours)),
    ]
    print(
        f"{scene}, {W}x{H}: {int(mask.sum())} {args.sampler} points (of {args.points} asked) where the depth is "
        f"valid ({valid.mean():.0%} of the pixels{lowered}; {sample_ms:.0f} ms to detect); "
        f"{torch.get_num_threads()} torch threads, device {device}"
    )
    results, times = [], {}
    bar = tqdm(
        total=len(methods) * (args.repeat + 1), desc="completing", disable=args.quiet, leave=False, file=sys.stderr
    )
    for label, run in methods:
        runs = []
        for i in range(args.repeat + 1):  # the first run warms up (allocations, backend choice)
            t0 = time.perf_counter()
            dense = run(rgb, sparse, mask)
            if i:
                runs.append(time.perf_counter() - t0)
            bar.update(1)
        results.append((label, dense, depth_metrics(dense, gt)))
        times[label] = {"ms": f"{np.median(runs) * 1000:.0f}"}
    bar.close()
    table = table_for_depth_scale(scale if args.rgb else None, args.metrics)
    print(format_metrics_table({label: m for label, _, m in results}, extra=times, table=table))
    figure = _figure_bytes(
        lambda f: comparison_figure(
            f,
            rgb,
            points[mask[points[:, 1], points[:, 0]] > 0],
            gt,
            results,
            title=f"{scene}: {int(mask.sum())} {args.sampler.upper()} keypoints",
        )
    )
    outputs.write(args.out, figure)
    outputs.commit()
    print(f"wrote {args.out}")
    return 0


def _receptive_field(args: argparse.Namespace) -> int:
    from ..completion.atomic_outputs import AtomicOutputs
    from ..completion.figures import receptive_field_figure, require_matplotlib
    from ..completion.receptive_field import compare

    if args.size < 64 or args.size % 8:
        raise ValueError(f"--size must be a multiple of 8 and >= 64, got {args.size}")
    require_matplotlib()  # before the 17 s of work, not after it
    with AtomicOutputs({args.out: "--out"}) as outputs:  # the folder too
        return _receptive_field_run(args, outputs, compare, receptive_field_figure)


def _receptive_field_run(args, outputs, compare, receptive_field_figure) -> int:
    from ..completion.receptive_field import ratios

    cspn, sspn, ratio = compare(args.size, backend=args.backend)
    for f in (cspn, sspn):
        print(
            f"{f.name}: reaches {f.area} px (widest row {f.extent} px); 95% of the response in {f.mass_area} px; "
            f"analytic window {f.window}x{f.window} px"
        )
    print('SSPN / CSPN (docs/completion.md, "Receptive field", defines each):')
    by_measure = ratios(cspn, sspn)
    for name, value in by_measure.items():
        print(f"  {value:6.0f}x  {name}")
    if sspn.extent >= args.size:
        print(f"note: the SSPN field reaches the image border at --size {args.size}; a larger size measures it whole")
    outputs.write(
        args.out, _figure_bytes(lambda f: receptive_field_figure(f, [cspn, sspn], ratio=ratio, ratios=by_measure))
    )
    outputs.commit()
    print(f"wrote {args.out}")
    return 0
