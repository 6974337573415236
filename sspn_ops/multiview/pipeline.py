"""``sspn_ops.reconstruct``: photos (or a COLMAP model) to a dense, evaluated point cloud.

Steps (docs/reconstruction.md): the scene (a COLMAP model, or SfM by pycolmap on the images, or a
:class:`Scene` given directly); optionally its similarity alignment to reference poses, so
that the fusion threshold is in metres; per method, every view completed from its own SfM
points and the depth maps fused; then the clouds written, evaluated against a ground truth
and previewed. Under ``torchrun`` the views are completed by all processes and fused by the
first (rank 0), which alone returns the result.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Optional, Sequence, Union

import numpy as np
import torch

from ..bench.memory import peak_memory
from .cloud import Cloud, write_ply
from .depth_store import DepthStore
from .fusion import FusionSettings, fuse_depths
from .view_completion import LABELS, check_method, complete_views
from .views import Scene, scaled_K

PathLike = Union[str, Path]
SPARSE_LABEL = "sparse (SfM)"


@dataclass
class MethodResult:
    """One method's cloud, its evaluation (None without ground truth), and its timing:
    ``seconds`` for completion + fusion of its ``views`` views, ``peak_mib`` the extra peak memory."""

    method: str
    cloud: Cloud
    seconds: float
    views: int
    peak_mib: Optional[float]
    evaluation: Optional[dict] = None
    path: Optional[Path] = None

    @property
    def views_per_second(self) -> float:
        return self.views / self.seconds


@dataclass
class Reconstruction:
    """What :func:`reconstruct` produced: the (aligned) scene, one result per method, the sparse
    cloud's evaluation, the alignment applied (scale, R, t) or None, the files written, and
    warnings (sentences) about how far to trust them."""

    scene: Scene
    results: dict
    sparse_evaluation: Optional[dict] = None
    alignment: Optional[tuple] = None
    files: list = field(default_factory=list)
    warnings: list = field(default_factory=list)

    def table(self) -> str:
        """The evaluation table, sparse cloud first (empty string without ground truth)."""
        from .evaluation import format_evaluation_table

        if self.sparse_evaluation is None:
            return ""
        rows = {SPARSE_LABEL: self.sparse_evaluation}
        rows.update({label_of(r.method): r.evaluation for r in self.results.values()})
        thresholds = sorted(k for k in self.sparse_evaluation if isinstance(k, float))
        return format_evaluation_table(rows, thresholds)


def label_of(method: str) -> str:
    return LABELS.get(method, method)


def _scene_from_inputs(images, colmap, scene, long_side, work_dir, progress) -> Scene:
    if scene is not None:
        if images is not None or colmap is not None:
            raise ValueError("give scene= or images= (and colmap=), not both")
        return scene
    if colmap is not None:
        if images is None:
            raise ValueError("a COLMAP model needs its images: pass images= (the folder its image names refer to)")
        from .colmap import load_colmap

        return load_colmap(colmap, images, long_side=long_side, progress=progress)
    if images is None:
        raise ValueError("nothing to reconstruct: pass images= (a folder), colmap= with images=, or scene=")
    from .colmap import load_colmap
    from .sfm import run_sfm

    rank, world = _context()
    model, ok = None, True
    if rank == 0:  # one SfM: it deletes and rewrites its folder, so processes cannot share the work
        try:
            model = run_sfm(images, Path(work_dir) / "sfm", progress=progress)
        except BaseException:
            ok = False
            _all_ok(False, world, "SfM")
            raise
    _all_ok(ok, world, "SfM")
    if world > 1:
        import torch.distributed as dist

        box = [str(model) if model is not None else None]
        dist.broadcast_object_list(box, src=0)
        model = Path(box[0])
    return load_colmap(model, images, long_side=long_side, progress=progress)


def _align(scene: Scene, reference_poses: Mapping[str, np.ndarray], gt: Optional[np.ndarray], refine: bool):
    from .alignment import align_by_centres, refine_icp

    # COLMAP names images by file ("00192.jpg"); pose lists often by frame ("00192"): match
    # the exact name first, else the stem.
    stems = {Path(str(k)).stem: k for k in reference_poses}

    def key(name: str):
        return name if name in reference_poses else stems.get(Path(name).stem)

    common = [v for v in scene.views if key(v.name) is not None]
    if len(common) < 3:
        raise ValueError(
            f"aligning to reference poses needs >= 3 views named in both, got {len(common)} "
            f"(scene: {[v.name for v in scene.views[:3]]}..., poses: {list(reference_poses)[:3]}...)"
        )
    src = np.stack([v.centre for v in common])
    dst = np.stack([np.asarray(reference_poses[key(v.name)], np.float64)[:3, 3] for v in common])
    s, R, t = align_by_centres(src, dst)
    if refine and gt is not None and len(scene.points) >= 3:
        s, R, t = refine_icp(scene.points, gt, s, R, t)
    return scene.transformed(s, R, t, metric=True), (s, R, t)


def _context():
    """(rank, world size) under torchrun (its process group joined), (0, 1) otherwise."""
    import os

    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    if int(os.environ.get("WORLD_SIZE", "1")) > 1:
        # Each process would otherwise run the whole job and write the same files.
        raise RuntimeError(
            f"WORLD_SIZE={os.environ['WORLD_SIZE']} (torchrun) but no process group is joined: call "
            "torch.distributed.init_process_group() first (the sspn-ops command does)"
        )
    return 0, 1


def _all_ok(ok: bool, world: int, what: str) -> None:
    """Every process reports whether its part worked; all raise if any failed, so that none is
    left waiting at a barrier for one that died."""
    if world == 1:
        return
    import torch.distributed as dist

    flag = torch.tensor([1 if ok else 0], dtype=torch.int32)
    if dist.get_backend() == "nccl":
        flag = flag.cuda()
    dist.all_reduce(flag, op=dist.ReduceOp.MIN)
    if not ok:
        return  # this process re-raises its own error
    if int(flag.item()) == 0:
        raise RuntimeError(f"{what} failed in another process (its own error is in its output)")


def _check_device(device: Optional[str]) -> str:
    dev = device or ("cuda" if torch.cuda.is_available() else "cpu")
    try:
        d = torch.device(dev)
    except RuntimeError as exc:
        raise ValueError(f"device {dev!r} is not a torch device: {exc}") from None
    if d.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"device {dev!r}: torch sees no CUDA device here (use device='cpu')")
        if d.index is not None and d.index >= torch.cuda.device_count():
            raise ValueError(f"device {dev!r}: only {torch.cuda.device_count()} CUDA device(s) here")
        if d.index is None and _context()[1] > 1:
            import os

            dev = f"cuda:{int(os.environ.get('LOCAL_RANK', '0')) % torch.cuda.device_count()}"
    return dev


def reconstruct(
    images: Optional[PathLike] = None,
    *,
    colmap: Optional[PathLike] = None,
    scene: Optional[Scene] = None,
    out: Optional[PathLike] = None,
    gt: Union[PathLike, np.ndarray, Cloud, None] = None,
    reference_poses: Optional[Mapping[str, np.ndarray]] = None,
    refine_alignment: bool = True,
    methods: Sequence[str] = ("ours",),
    checkpoint: Optional[PathLike] = None,
    device: Optional[str] = None,
    backend: Optional[str] = None,
    long_side: Optional[int] = 960,
    fusion: FusionSettings = FusionSettings(),
    min_track_length: Optional[int] = None,
    max_error: Optional[float] = None,
    thresholds: Sequence[float] = (0.02, 0.05),
    work_dir: Optional[PathLike] = None,
    preview: Optional[PathLike] = None,
    batch_size: Optional[int] = None,
    progress: bool = True,
) -> Optional[Reconstruction]:
    """Dense point clouds from posed images and their sparse points (module docstring).

    Args:
        images: folder of the photos (SfM runs on them unless ``colmap`` is given).
        colmap: a COLMAP sparse model folder (text or binary) for ``images``.
        scene: a ready :class:`Scene` instead of images and model.
        out: PLY of the first method's cloud; the others go beside it as ``STEM_METHOD.ply``.
        gt: ground-truth cloud (PLY path, (G,3) array or Cloud) to evaluate against; with
            ``scene.gt_points`` set, that is used when ``gt`` is None.
        reference_poses: view name -> (4,4) camera-to-world in the ground truth's frame: the
            scene is first moved there by a similarity fitted to the camera centres (refined by
            ICP of the sparse points on ``gt`` when ``refine_alignment``), making it metric.
        methods: completion methods to run and compare ("ours", "sspn", "cspn", and "linear":
            linear interpolation of each view's points, the yardstick); with
            ``checkpoint`` the trained model runs instead, once.
        device: "cpu", "cuda", ... (default: CUDA when available).
        long_side: views larger than this long side are shrunk to it (COLMAP and SfM input).
        fusion: thresholds and view counts (:class:`FusionSettings`).
        min_track_length, max_error: filters of the SfM points used as sparse depth.
        thresholds: evaluation distances τ in metres (ETH3D: 2 and 5 cm).
        work_dir: SfM's database and model, and the depth maps under torchrun (default: a
            temporary folder; under torchrun required, on a file system all processes share).
        preview: PNG rendering of the clouds side by side (and of the ground truth).
        batch_size: views per model call (default 4 on CUDA, 1 on CPU).
        progress: tqdm bars.

    Returns:
        a :class:`Reconstruction` (None on ranks other than 0 under torchrun).
    """
    import tempfile

    rank, world = _context()
    if world > 1 and work_dir is None:
        raise ValueError("under torchrun, work_dir must be given: a folder all processes share")
    names = [methods] if isinstance(methods, str) else list(methods)
    methods = ["model"] if checkpoint is not None else [check_method(m) for m in names]
    if not methods:
        raise ValueError("methods must name at least one of 'ours', 'sspn', 'cspn', 'linear'")
    for name, path in (("out", out), ("preview", preview)):
        if path is not None and not Path(path).resolve().parent.is_dir():
            raise FileNotFoundError(f"{name}: the folder of {str(path)!r} does not exist")
    if checkpoint is not None and not Path(checkpoint).is_file():
        raise FileNotFoundError(f"checkpoint not found: {str(checkpoint)!r}")
    given_gt = _gt_points(gt)  # before any work: a bad file fails now, not after SfM
    dev = _check_device(device)
    tmp = tempfile.TemporaryDirectory(prefix="sspn_reconstruct_") if work_dir is None else None
    work = Path(work_dir) if work_dir is not None else Path(tmp.name)
    try:
        sc = _scene_from_inputs(images, colmap, scene, long_side, work, progress and rank == 0)
        gt_points = given_gt if given_gt is not None else sc.gt_points
        alignment = None
        if reference_poses is not None:
            sc, alignment = _align(sc, reference_poses, gt_points, refine_alignment)
        warnings = []
        if not sc.metric and gt_points is not None:
            warnings.append(
                "the scene is in SfM's frame and scale, not the ground truth's: give reference poses "
                "(--reference) to align it, or the scores mean little"
            )
        if not sc.metric and checkpoint is not None:
            warnings.append("a trained model expects metric depth; this SfM scene has an arbitrary scale")
        runner = None
        if checkpoint is not None:
            from ..training.runner import model_runner

            runner = model_runner(str(checkpoint), dev, backend)
            if getattr(runner, "takes_normals", False):
                raise ValueError(
                    f"checkpoint {str(checkpoint)!r} takes surface normals (trained with --normals); reconstruction "
                    "has none to give it: use a model trained without --normals"
                )
        bs = batch_size or (4 if torch.device(dev).type == "cuda" else 1)
        results = {}
        for method in methods:
            store = DepthStore(len(sc.views), folder=(work / f"depth_{method}") if world > 1 else None)
            start = time.perf_counter()
            mine = range(rank, len(sc.views), world)
            with peak_memory(torch.device(dev)) as peak:
                try:
                    complete_views(
                        sc.views,
                        store,
                        method="ours" if method == "model" else method,
                        runner=runner,
                        batch_size=bs,
                        indices=mine,
                        min_track_length=min_track_length,
                        max_error=max_error,
                        device=dev,
                        backend=backend,
                        progress=progress and rank == 0,
                    )
                    if rank != 0:  # process 0 keeps its own maps; the others hand theirs over on disk
                        for i in mine:
                            store.save(i, store[i])
                except BaseException:
                    _all_ok(False, world, "completion")
                    raise
                _all_ok(True, world, "completion")
                if rank != 0:
                    continue
                for i in range(len(sc.views)):
                    if i % world != 0:
                        store.load(i)
                cloud = fuse_depths(sc.views, store, fusion, metric=sc.metric, device=dev, progress=progress)
            seconds = time.perf_counter() - start
            store.close()
            results[method] = MethodResult(method, cloud, seconds, len(sc.views), peak.mib)
        if rank != 0:
            return None
        rec = Reconstruction(sc, results, alignment=alignment, warnings=warnings)
        if out is not None:  # written before the evaluation, so that a failure there loses no cloud
            first = Path(out)
            for k, r in enumerate(results.values()):
                r.path = first if k == 0 else first.with_name(f"{first.stem}_{r.method}{first.suffix or '.ply'}")
                rec.files.append(write_ply(r.path, r.cloud))
        if gt_points is not None:
            from .evaluation import evaluate_cloud

            rec.sparse_evaluation = evaluate_cloud(sc.points, gt_points, thresholds)
            for r in results.values():
                r.evaluation = evaluate_cloud(r.cloud.points, gt_points, thresholds)
        if preview is not None:
            from .preview import cloud_preview

            clouds = {SPARSE_LABEL: Cloud(sc.points, sc.colors)}
            clouds.update({label_of(r.method): r.cloud for r in results.values()})
            if gt_points is not None:
                clouds["ground truth"] = Cloud(gt_points, np.full((len(gt_points), 3), 150, np.uint8))
            empty = [name for name, c in clouds.items() if len(c) == 0]
            clouds = {name: c for name, c in clouds.items() if len(c)}
            if empty:
                warnings.append(f"empty, so not in the preview: {', '.join(empty)}")
            if clouds:
                K, c2w, size = _preview_camera(sc)
                rec.files.append(cloud_preview(preview, clouds, K=K, cam_to_world=c2w, size=size))
        return rec
    finally:
        if tmp is not None:
            tmp.cleanup()


def _preview_camera(scene: Scene, width: int = 480):
    """The middle view's camera, stepped back along its axis by a third of its median point depth
    (so the panels show the surroundings of what it saw), at ``width`` pixels."""
    from .sparse_depth import project

    view = scene.views[len(scene.views) // 2]
    H, W = view.size
    s = width / W
    size = (max(1, round(H * s)), width)
    K = scaled_K(view.K, s, s)
    c2w = view.cam_to_world.copy()
    z = project(view, view.points)[2] if len(view.points) else np.zeros(0)
    z = z[z > 0]
    back = float(np.median(z)) / 3 if len(z) else 0.0
    c2w[:3, 3] -= c2w[:3, 2] * back
    return K, c2w, size


def _gt_points(gt) -> Optional[np.ndarray]:
    """The ground truth as (G,3) float64, or None; refuses an empty or non-finite one."""
    if gt is None:
        return None
    if isinstance(gt, Cloud):
        pts = gt.points.astype(np.float64)
    elif isinstance(gt, (str, Path)):
        from .cloud import read_ply

        try:
            pts = read_ply(gt).points.astype(np.float64)
        except FileNotFoundError:
            raise FileNotFoundError(f"gt: no such PLY file {str(gt)!r}") from None
    else:
        pts = np.asarray(gt, np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"gt must be a PLY path, a Cloud or an (N,3) array, got shape {pts.shape}")
    if len(pts) == 0 or not np.isfinite(pts).all():
        raise ValueError(f"gt must hold at least one point, all finite; got {len(pts)} points")
    return pts
