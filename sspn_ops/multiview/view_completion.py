"""Completion of every view: its sparse depth (its own SfM points) to a dense depth map, by the
training-free completion with a chosen propagation schedule or by a trained model."""

from __future__ import annotations

from typing import Optional, Sequence

import numpy as np

from ..completion.baselines import triangulated
from ..completion.core import CSPN_SCHEDULE, SSPN_SCHEDULE, complete_depth_detailed
from ..training.runner import BatchRunner
from .depth_store import DepthStore
from .sparse_depth import sparse_depth
from .views import View

#: "ours" for reconstruction: the training-free completion with 10 steps a level and as many
#: levels as it takes for its reach (10 x 2^(levels-1) pixels) to span REACH_IN_SPACINGS times
#: the mean spacing of the view's SfM points, and no further: filling regions far from every
#: point (the single-image default's 5 levels x 20) scored lower F1 after fusion on the rendered
#: scene and on the HoloLens frames, because those depths are guesses and neighbouring views
#: guess alike, so the consistency test keeps them (docs/reconstruction.md, "Choosing the schedule").
RECONSTRUCTION_SCHEDULE = dict(levels="auto", iterations=10, dilations=1)
REACH_IN_SPACINGS = 3.5


def auto_levels(shape: tuple[int, int], samples: int, iterations: int = 10) -> int:
    """Levels whose coarsest reach is REACH_IN_SPACINGS mean sample spacings, 1..6."""
    spacing = np.sqrt(shape[0] * shape[1] / max(samples, 1))
    return int(np.clip(round(1 + np.log2(REACH_IN_SPACINGS * spacing / iterations)), 1, 6))


#: Propagation schedules of the training-free completion, by method name: ours (above), the
#: paper's SSPN schedule and CSPN's 24 full-resolution steps.
SCHEDULES = {"ours": RECONSTRUCTION_SCHEDULE, "sspn": dict(SSPN_SCHEDULE), "cspn": dict(CSPN_SCHEDULE)}
#: The yardstick without propagation: linear interpolation on the Delaunay triangles of the
#: view's points (scipy), empty outside their convex hull.
LINEAR = "linear"
METHODS = (*SCHEDULES, LINEAR)
LABELS = {
    "ours": "ours",
    "sspn": "SSPN schedule",
    "cspn": "CSPN schedule",
    LINEAR: "linear interpolation",
    "model": "trained model",
}


def check_method(method: str) -> str:
    if method not in METHODS:
        raise ValueError(f"method must be one of {sorted(METHODS)}, got {method!r}")
    return method


def complete_views(
    views: Sequence[View],
    store: DepthStore,
    *,
    method: str = "ours",
    runner: Optional[BatchRunner] = None,
    batch_size: int = 1,
    indices: Optional[Sequence[int]] = None,
    min_track_length: Optional[int] = None,
    max_error: Optional[float] = None,
    device: Optional[str] = None,
    backend: Optional[str] = None,
    progress: bool = False,
) -> int:
    """Completes ``views[i]`` for every i in ``indices`` (default all) into ``store[i]``.

    With ``runner`` (a trained model) views of one size go through it ``batch_size`` at a time;
    otherwise the training-free completion runs with ``SCHEDULES[method]``, and pixels that no
    sample reached stay 0 (no depth) instead of taking its median fill, so that fusion never
    sees invented surfaces. A view with no sparse point gets an all-zero map.

    Returns:
        the number of sparse points used, over all the views completed.
    """
    schedule = SCHEDULES.get(check_method(method))
    todo = list(range(len(views)) if indices is None else indices)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(todo), desc=f"completion ({LABELS['model' if runner else method]})", unit="view")
    used = 0
    pending: list = []

    def flush() -> None:
        if not pending:
            return
        rgb = np.stack([views[i].image for i, _, _ in pending])
        sp = np.stack([s for _, s, _ in pending])
        m = np.stack([k for _, _, k in pending]).astype(np.float32)
        for (i, _, _), dense in zip(pending, runner(rgb, sp, m)):
            store[i] = dense
        if bar is not None:
            bar.update(len(pending))
        pending.clear()

    for i in todo:
        sparse, mask = sparse_depth(views[i], min_track_length=min_track_length, max_error=max_error)
        used += int(mask.sum())
        if not mask.any():
            store[i] = np.zeros(views[i].size, np.float32)
            if bar is not None:
                bar.update(1)
            continue
        if runner is not None:
            if pending and views[pending[0][0]].size != views[i].size:
                flush()
            pending.append((i, sparse, mask))
            if len(pending) >= batch_size:
                flush()
            continue
        if schedule is None:
            depth, _ = triangulated(sparse, mask)
            store[i] = depth
            if bar is not None:
                bar.update(1)
            continue
        kwargs = dict(schedule)
        if kwargs.get("levels") == "auto":
            kwargs["levels"] = auto_levels(views[i].size, int(mask.sum()), kwargs["iterations"])
        result = complete_depth_detailed(views[i].image, sparse, mask, device=device, backend=backend, **kwargs)
        store[i] = np.where(result.reached, result.depth, 0).astype(np.float32)
        if bar is not None:
            bar.update(1)
    flush()
    if bar is not None:
        bar.close()
    return used
