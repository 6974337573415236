"""How far depth can travel: an impulse pushed through a propagation schedule with the op itself.

A single unit sample sits at the centre of an otherwise empty (size x size) image; every
neighbour gets the same affinity 1/9 (the centre keeps 1/9), the CSPN schedule propagates it
24 times at full resolution with dilation 1, the SSPN schedule runs 4 scales (1/8 .. 1) with
8 iterations each and dilations 2, 3, 4, 5, upsampling bilinearly in between. The receptive
field is the set of pixels the impulse reaches (response > 0, in float64 so that nothing
underflows); we report its area in pixels, its extent (the widest row), and the area of the
smallest set of pixels that holds 95% of the response (the effective field, which does not
count the far, faint tail).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch

from ..ops.dilated import dilated_propagate
from ..ops.schedule import coarse_to_fine_propagate, pool_sparse


@dataclass
class ReceptiveField:
    """``response`` (size, size) float64 tensor; ``area`` pixels reached; ``extent`` widest row,
    pixels; ``mass_area`` pixels holding 95% of the response."""

    name: str
    response: torch.Tensor
    area: int
    extent: int
    mass_area: int


def _measure(name: str, response: torch.Tensor) -> ReceptiveField:
    reached = response > 0
    values = response.flatten().sort(descending=True).values
    cumulative = values.cumsum(0) / values.sum()
    mass_area = int((cumulative < 0.95).sum()) + 1
    return ReceptiveField(name, response, int(reached.sum()), int(reached.sum(1).max()), mass_area)


def impulse(size: int) -> torch.Tensor:
    """(1,1,size,size) float64 zeros with a 1 at the centre pixel (size//2, size//2)."""
    x = torch.zeros(1, 1, size, size, dtype=torch.float64)
    x[..., size // 2, size // 2] = 1.0
    return x


def cspn_field(size: int = 1024, iterations: int = 24, backend: Optional[str] = None) -> ReceptiveField:
    """The impulse after ``iterations`` full-resolution steps at dilation 1 (CSPN)."""
    x = impulse(size)
    aff = torch.full((1, 8, size, size), 1.0 / 9.0, dtype=torch.float64)
    out = dilated_propagate(x, aff, iterations=iterations, dilation=1, backend=backend)
    return _measure(f"CSPN {iterations} iterations, dilation 1", out[0, 0])


def sspn_field(
    size: int = 1024, scales: int = 4, iterations: int = 8, coarsest_dilation: int = 2, backend: Optional[str] = None
) -> ReceptiveField:
    """The impulse through the SSPN schedule: pooled to the coarsest scale, then coarse to fine."""
    if size % 2 ** (scales - 1):
        raise ValueError(f"size must be a multiple of 2^(scales-1) = {2 ** (scales - 1)}, got {size}")
    x = impulse(size)
    sizes = [(size >> k, size >> k) for k in range(scales - 1, -1, -1)]
    affs = [torch.full((1, 8, h, w), 1.0 / 9.0, dtype=torch.float64) for h, w in sizes]
    start, _ = pool_sparse(x, (x > 0).to(x.dtype), sizes[0])
    dil = [coarsest_dilation + s for s in range(scales)]
    out = coarse_to_fine_propagate(start, affs, iterations=iterations, dilations=dil, backend=backend)
    label = f"SSPN {scales} scales x {iterations} iterations, dilations {dil[0]}-{dil[-1]}"
    return _measure(label, out[0, 0])


def compare(size: int = 1024, backend: Optional[str] = None) -> tuple[ReceptiveField, ReceptiveField, float]:
    """Both fields and the area ratio SSPN / CSPN (the paper: about 93x)."""
    c, s = cspn_field(size, backend=backend), sspn_field(size, backend=backend)
    return c, s, s.area / c.area
