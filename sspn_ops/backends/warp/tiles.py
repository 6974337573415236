"""Which dilated-propagation calls of the warp backend run on staged tiles, and how.

The one place that decides between the one-step kernels (dilated_kernels.py: a launch a step,
every gather from L1/L2) and the staged-tile kernels (dilated_tile_kernels.py: a block's tile
and its halo in shared memory, up to N steps a launch). A :class:`TilePlan` says how many steps a
launch runs and the tile of outputs a block owns. :func:`plan_for` returns the plan of a call,
or None for the one-step kernels; :func:`use` forces a plan (tests, benchmark sweeps); the
environment variable ``SSPN_WARP_TILES`` (``off``, the default, or ``on``) switches the staged
kernels on for a whole process.

Off by default because they measured slower than the one-step kernels at every scale of the
SSPN schedule on an H100, forward and backward, whatever the plan
(docs/benchmarks.md, "Staged tiles on the H100"): every per-thread write to a shared tile in
Warp ends in a block barrier, and the one-step kernels' gathers hit L1 and L2 often enough.
They stay as the tested starting point for a card or a Warp release where that changes; each
new configuration is a module to build (seconds on a GPU), where the one-step kernels need
one per kernel size and padding.
"""

from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass
from typing import Callable, Iterator, Optional, Union

#: Shared memory a block may take without opting in to more (bytes, every CUDA card).
SHARED_BYTES = 48 * 1024
#: Grids at most this many pixels (240x160, a quarter of 960x640 a side) run all their steps in
#: one launch each where the tile fits: too small to fill the card, they are bound by launches.
COARSE_PIXELS = 240 * 160
MODES = ("off", "on")


@dataclass(frozen=True)
class TilePlan:
    """``steps`` steps a launch (N), each block owning ``th`` x ``tw`` outputs (rows x columns)."""

    steps: int
    th: int
    tw: int

    def __post_init__(self):
        for name in ("steps", "th", "tw"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"TilePlan.{name} must be an int >= 1, got {v!r}")

    def shared_bytes(self, reach: int, itemsize: int, planes: int = 3) -> int:
        """Shared memory of a block: `planes` staged planes (two state slots and the confidence
        in the forward) of the tile plus its halo of steps*reach pixels, reach = (k//2)*dilation
        being how far one step reads."""
        halo = self.steps * reach
        return planes * (self.th + 2 * halo) * (self.tw + 2 * halo) * itemsize

    def blocks(self, batch: int, height: int, width: int) -> tuple[int, int, int]:
        """(blocks, tile rows, tile columns) of a (batch, height, width) grid."""
        ty, tx = -(-height // self.th), -(-width // self.tw)
        return batch * ty * tx, ty, tx


Forced = Union[TilePlan, str, Callable[[int, int], Optional[TilePlan]], None]
# Process-wide, not per thread: a CUDA backward runs on autograd's device thread.
_FORCED: list = [None]


def mode() -> str:
    """``SSPN_WARP_TILES``: ``off`` (the default) or ``on``."""
    value = os.environ.get("SSPN_WARP_TILES", "off")
    if value not in MODES:
        raise ValueError(f"SSPN_WARP_TILES must be one of {MODES}, got {value!r}")
    return value


def plan_for(height: int, width: int, reach: int, iterations: int, itemsize: int, is_cuda: bool) -> Optional[TilePlan]:
    """The plan of a call on a (height, width) grid whose steps read `reach` = (k//2)*dilation
    pixels away, or None for the one-step kernels.

    Forced plans (:func:`use`) win. Otherwise, on CUDA with ``SSPN_WARP_TILES=on``: coarse
    grids (:data:`COARSE_PIXELS`) run all their steps in one launch on 16 x 16 tiles, or as
    many steps as fit in :data:`SHARED_BYTES`; finer grids one step a launch on 32 x 32 tiles.
    Warp's CPU device keeps the one-step kernels unless a plan is forced (they are its faster
    path and the tests' reference there).
    """
    forced = _FORCED[0]
    if callable(forced):
        return forced(height, width)
    if forced is not None:
        return None if forced == "off" else forced
    if not is_cuda or mode() != "on":
        return None
    if height * width <= COARSE_PIXELS:
        steps = max(1, iterations)
        while steps > 1 and TilePlan(steps, 16, 16).shared_bytes(reach, itemsize) > SHARED_BYTES:
            steps -= 1
        plan = TilePlan(steps, 16, 16)
    else:
        plan = TilePlan(1, 32, 32)
    return plan if plan.shared_bytes(reach, itemsize) <= SHARED_BYTES else None


@contextlib.contextmanager
def use(plan: Forced) -> Iterator[None]:
    """Within the block, every call in this process takes `plan`: a TilePlan, ``"off"`` for the
    one-step kernels, a function of (height, width) returning either (a plan per grid), or None
    for the automatic choice. Not for concurrent threads that want different plans."""
    if plan is not None and plan != "off" and not isinstance(plan, TilePlan) and not callable(plan):
        raise TypeError(f"plan must be a TilePlan, 'off', a function of (height, width) or None, got {plan!r}")
    before = _FORCED[0]
    _FORCED[0] = plan
    try:
        yield
    finally:
        _FORCED[0] = before
