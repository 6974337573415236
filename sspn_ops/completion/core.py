"""Depth completion without training: edge-aware affinities from the image, local planes fitted
through them by :func:`sspn_ops.dilated_propagate` on a multigrid schedule, and a second pass
whose affinities also stop at the first pass's depth edges.

The method (docs/completion.md has the measurements behind every default):

1. Colour to CIE L*a*b* (OpenCV; L in 0..100), where Euclidean differences roughly follow
   perceived differences, pooled to every level of the pyramid by area averaging.
2. Affinity of pixel i to its neighbour n at dilation d, from a guide image g (L*a*b* / sigma):
   ``w_n(i) = exp(-|g(i) - g(i + d·off_n)|² / 2)``, normalised as
   ``a_n = w_n / (Σ_m w_m + self_weight)``: the centre keeps ``self_weight / (Σ w + self_weight)``
   (damping, which stops the odd/even oscillation of a pure neighbour average) and weights
   never sum above 1, so propagation is stable.
3. ``fit="plane"`` (the default): every sample carries the moments of a least-squares plane
   fit of its value (:mod:`.plane_fit`), all propagated with the same weights; each pixel then
   solves for its own weighted plane and evaluates it where it is, so slanted surfaces come out
   unbiased. The value is inverse depth for sparse input (a plane is affine in pixels in 1/z)
   and depth for dense input (``space="auto"``: mean sample spacing below
   :data:`DENSE_SPACING` pixels, e.g. a LiDAR scan, where each fit is local and depth is
   kinder to far, noisy returns). ``fit="mean"`` is the normalised convolution of earlier
   versions (depth·mass and mass: the weighted mean of the samples).
4. ``passes=2``: the second pass's guide adds ``log(depth) / depth_tau`` of the first pass's
   result to the colour, so that depth stops at the depth edges the first pass found even where
   the colours on both sides agree (a pixel takes little from a neighbour whose estimated depth
   differs by more than ``depth_tau``, relatively).
5. Multigrid schedule, coarse to fine: ``levels`` scales (each half the previous, rounded up,
   so any image size works), ``iterations`` per level, ``dilations`` per level; sparse input is
   pooled to each level by averaging the valid samples (:func:`sspn_ops.pool_sparse`) and
   re-injected after every step with weight ``mask · sparse_confidence``; the state is
   upsampled bilinearly between levels. ``levels=1, iterations=24, dilations=1, fit="mean",
   passes=1`` is CSPN's full-resolution schedule (:data:`CSPN_SCHEDULE`).

Pixels that no sample reaches (possible with few levels) get the median sparse depth.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional, Sequence, Union

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from ..ops.schedule import coarse_to_fine_propagate, pool_to_sizes
from ..spec.contract import is_real
from .plane_fit import pixel_coordinates, plane_moments, solve_planes

ArrayLike = Union[np.ndarray, Tensor]
IntOrList = Union[int, Sequence[int]]

# Chosen by benchmarks/completion_sweep.py on the shared real frames (docs/completion.md).
DEFAULT_LEVELS = 5
#: Iterations of every level but the finest, and of the finest: the coarse levels carry depth
#: far, and the finest only settles the last pixels (more steps there widen each pixel's fit).
DEFAULT_ITERATIONS = 20
DEFAULT_FINE_ITERATIONS = 5
#: The passes before the last only find depth edges for the next one's affinity: half the
#: iterations of each coarse level and 2 at the finest (:func:`guide_iterations_for`) found them
#: as well as the full schedule, and add about half a pass instead of a whole one.
DEFAULT_GUIDE_FINE_ITERATIONS = 2
DEFAULT_DILATIONS = 1
DEFAULT_SIGMA = 3.0
DEFAULT_SELF_WEIGHT = 0.5
DEFAULT_FIT = "plane"
DEFAULT_PASSES = 2
#: Relative depth difference at which the second pass's affinity falls to exp(-1/2).
DEFAULT_DEPTH_TAU = 0.025
#: The plane fit's ridge, as a fraction of the mean sample spacing.
RIDGE_IN_SPACINGS = 0.1
#: Below this mean sample spacing (pixels), ``space="auto"`` fits depth, above it inverse depth.
DENSE_SPACING = 8.0
#: A fitted plane is clamped to its samples' depth range widened by this factor (in 1/z a plane
#: extrapolated past its horizon would go negative). Measured on the shared frames: 1.25, 1.5, 2
#: and 4 each raised the SIFT input's mean REL and RMSE (a floor nearer than every point is rarer
#: than a plane extrapolated wrongly), so the range is the samples' own.
RANGE_FACTOR = 1.0
FITS = ("plane", "mean")
SPACES = ("auto", "inverse", "depth")

#: CSPN's schedule: 24 iterations at full resolution, dilation 1, one pass of the weighted mean.
CSPN_SCHEDULE = dict(levels=1, iterations=24, dilations=1, fit="mean", passes=1)
#: The paper's SSPN schedule: 4 scales x 8 iterations, dilations 2..5, one pass of the weighted mean.
SSPN_SCHEDULE = dict(levels=4, iterations=8, dilations=[2, 3, 4, 5], fit="mean", passes=1)

# 3x3 window offsets (dy, dx), row-major, centre skipped: the op's neighbour order.
_OFFSETS = [(u - 1, v - 1) for u in range(3) for v in range(3) if (u, v) != (1, 1)]


def _to_numpy(name: str, value: object) -> np.ndarray:
    if isinstance(value, Tensor):
        return value.detach().cpu().numpy()
    if isinstance(value, np.ndarray):
        return value
    raise TypeError(f"{name} must be a numpy array or torch tensor, got {type(value).__name__}")


def rgb_to_lab(rgb: ArrayLike) -> Tensor:
    """(H,W,3) RGB, uint8 (0..255) or float (0..1) -> (1,3,H,W) float32 CIE L*a*b* (D65; L 0..100).

    OpenCV does the conversion (imported here, lazily). A (H,W) grey image is taken as R=G=B.
    """
    import cv2

    img = _to_numpy("rgb", rgb)
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, 2)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"rgb must have shape (H,W,3) (or (H,W) grey), got {img.shape}")
    if img.dtype == np.uint8:
        f = img.astype(np.float32) / 255.0
    elif np.issubdtype(img.dtype, np.floating):
        f = np.clip(img.astype(np.float32), 0.0, 1.0)
    else:
        raise TypeError(f"rgb must be uint8 (0..255) or float (0..1), got dtype {img.dtype}")
    lab = cv2.cvtColor(np.ascontiguousarray(f), cv2.COLOR_RGB2Lab)
    return torch.from_numpy(lab).permute(2, 0, 1)[None].contiguous()


def lab_affinity(
    lab: Tensor, *, dilation: int = 1, sigma: float = DEFAULT_SIGMA, self_weight: float = DEFAULT_SELF_WEIGHT
) -> Tensor:
    """Edge-aware gather-form affinities (B,8,H,W) from an L*a*b* image (B,3,H,W).

    ``a_n(i) = w_n(i) / (Σ_m w_m(i) + self_weight)`` with
    ``w_n(i) = exp(-|lab(i) - lab(i + dilation·off_n)|² / (2 sigma²))``; a neighbour outside
    the image is its nearest border pixel (replicate), matching ``padding="replicate"``.
    ``sigma`` is in L*a*b* units (ΔE); ``self_weight >= 0`` is the damping weight of the centre.
    """
    if not sigma > 0:
        raise ValueError(f"sigma must be > 0 (L*a*b* units), got {sigma!r}")
    if not self_weight >= 0:
        raise ValueError(f"self_weight must be >= 0, got {self_weight!r}")
    _, _, H, W = lab.shape
    d = int(dilation)
    padded = F.pad(lab, (d, d, d, d), mode="replicate")
    weights = []
    for dy, dx in _OFFSETS:
        nb = padded[:, :, d + dy * d : d + dy * d + H, d + dx * d : d + dx * d + W]
        weights.append(torch.exp(((lab - nb) ** 2).sum(1) * (-0.5 / sigma**2)))
    w = torch.stack(weights, 1)
    return w / (w.sum(1, keepdim=True) + self_weight)


def guide_affinity(guide: Tensor, *, dilation: int = 1, self_weight: float = DEFAULT_SELF_WEIGHT) -> Tensor:
    """:func:`lab_affinity` of an already scaled guide (B,G,H,W): ``w_n = exp(-|Δguide|² / 2)``."""
    return lab_affinity(guide, dilation=dilation, sigma=1.0, self_weight=self_weight)


def level_sizes(height: int, width: int, levels: int) -> list[tuple[int, int]]:
    """Sizes of the pyramid, coarse to fine: level s of ``levels`` is ceil(H / 2^(levels-1-s))."""
    return [(-(-height // 2**k), -(-width // 2**k)) for k in range(levels - 1, -1, -1)]


def _per_level(name: str, value: IntOrList, levels: int, minimum: int) -> list[int]:
    items = [value] * levels if isinstance(value, (int, np.integer)) and not isinstance(value, bool) else list(value)
    if len(items) != levels:
        raise ValueError(f"{name} must be one int or {levels} ints (one per level), got {value!r}")
    for v in items:
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < minimum:
            raise ValueError(f"{name} must be integers >= {minimum}, got {value!r}")
    return [int(v) for v in items]


def _prepare(rgb: ArrayLike, sparse: ArrayLike, mask: Optional[ArrayLike]) -> tuple[np.ndarray, Tensor, Tensor]:
    img = _to_numpy("rgb", rgb)
    sp = torch.as_tensor(_to_numpy("sparse", sparse)).to(torch.float32)
    if sp.dim() == 3 and sp.shape[0] == 1:
        sp = sp[0]
    if sp.dim() != 2:
        raise ValueError(f"sparse must be an (H,W) depth map, got shape {tuple(sp.shape)}")
    if img.shape[:2] != tuple(sp.shape):
        raise ValueError(f"sparse has size {tuple(sp.shape)} (H,W) but rgb has {img.shape[:2]}; they must match")
    if mask is None:
        m = (torch.isfinite(sp) & (sp > 0)).to(torch.float32)
    else:
        m = torch.as_tensor(_to_numpy("mask", mask)).to(torch.float32)
        if m.dim() == 3 and m.shape[0] == 1:
            m = m[0]
        if tuple(m.shape) != tuple(sp.shape):
            raise ValueError(f"mask has shape {tuple(m.shape)} but sparse has {tuple(sp.shape)}; they must match")
        m = torch.where(torch.isfinite(sp) & (sp > 0), m.clamp(0, 1), torch.zeros_like(m))
    if not bool((m > 0).any()):
        raise ValueError(
            "sparse has no valid sample (no pixel with depth > 0 inside mask); need at least one point to complete from"
        )
    return img, torch.where(m > 0, sp, torch.zeros_like(sp)), m


@dataclass
class Completion:
    """Result of :func:`complete_depth_detailed`: ``depth`` (H,W) metres (a numpy array for numpy
    ``sparse``, else a tensor on ``device``), ``reached`` (H,W) bool, where some sample arrived
    in the last pass (the rest holds the median fill)."""

    depth: ArrayLike
    reached: ArrayLike
    sizes: list = field(default_factory=list)


def default_iterations(levels: int) -> list[int]:
    """The default iterations per level, coarse to fine: DEFAULT_ITERATIONS a level and, where
    there are several, DEFAULT_FINE_ITERATIONS at the finest."""
    return [DEFAULT_ITERATIONS] if levels == 1 else [DEFAULT_ITERATIONS] * (levels - 1) + [DEFAULT_FINE_ITERATIONS]


def guide_iterations_for(iterations: Sequence[int]) -> list[int]:
    """The passes before the last, from the last pass's iterations per level: half of each
    coarse level's (rounded up), and at most DEFAULT_GUIDE_FINE_ITERATIONS at the finest; the
    defaults' [20, 20, 20, 20, 5] give [10, 10, 10, 10, 2]."""
    its = list(iterations)
    if len(its) == 1:
        return [-(-its[0] // 2)]
    return [-(-i // 2) for i in its[:-1]] + [min(its[-1], DEFAULT_GUIDE_FINE_ITERATIONS)]


def _choice(name: str, value: object, allowed: tuple) -> str:
    if value not in allowed:
        raise ValueError(f"{name} must be one of {', '.join(map(repr, allowed))}, got {value!r}")
    return str(value)


def _sparse_weight(sparse_confidence: Union[float, ArrayLike], m: Tensor) -> Tensor:
    if isinstance(sparse_confidence, bool):
        raise TypeError(f"sparse_confidence must be a number in (0, 1] or an (H,W) map, got {sparse_confidence!r}")
    if is_real(sparse_confidence):  # any real number: float, np.float32, np.int64, ...
        if not 0 < sparse_confidence <= 1:
            raise ValueError(f"sparse_confidence must be in (0, 1], got {sparse_confidence!r}")
        return m * float(sparse_confidence)
    c = torch.as_tensor(_to_numpy("sparse_confidence", sparse_confidence)).to(torch.float32)
    if tuple(c.shape) != tuple(m.shape):
        raise ValueError(
            f"sparse_confidence must be a number or an (H,W) map of shape {tuple(m.shape)}, got shape {tuple(c.shape)}"
        )
    return m * c.clamp(0, 1)


def complete_depth_detailed(
    rgb: ArrayLike,
    sparse: ArrayLike,
    mask: Optional[ArrayLike] = None,
    *,
    levels: int = DEFAULT_LEVELS,
    iterations: Optional[IntOrList] = None,
    dilations: IntOrList = DEFAULT_DILATIONS,
    sigma: float = DEFAULT_SIGMA,
    self_weight: float = DEFAULT_SELF_WEIGHT,
    fit: str = DEFAULT_FIT,
    space: str = "auto",
    passes: int = DEFAULT_PASSES,
    depth_tau: float = DEFAULT_DEPTH_TAU,
    guide_iterations: Optional[IntOrList] = None,
    ridge: Optional[float] = None,
    sparse_confidence: Union[float, ArrayLike] = 1.0,
    backend: Optional[str] = None,
    device: Union[str, torch.device, None] = None,
) -> Completion:
    """:func:`complete_depth`, also returning where samples arrived."""
    img, sp, m = _prepare(rgb, sparse, mask)
    if isinstance(levels, bool) or not isinstance(levels, (int, np.integer)) or levels < 1:
        raise ValueError(f"levels must be an integer >= 1, got {levels!r}")
    its = default_iterations(int(levels)) if iterations is None else _per_level("iterations", iterations, levels, 0)
    guide_its = (
        guide_iterations_for(its)
        if guide_iterations is None
        else _per_level("guide_iterations", guide_iterations, levels, 0)
    )
    dil = _per_level("dilations", dilations, levels, 1)
    fit = _choice("fit", fit, FITS)
    space = _choice("space", space, SPACES)
    if isinstance(passes, bool) or not isinstance(passes, (int, np.integer)) or passes < 1:
        raise ValueError(f"passes must be an integer >= 1, got {passes!r}")
    if not (is_real(depth_tau) and depth_tau > 0):
        raise ValueError(f"depth_tau must be a number > 0 (a relative depth difference), got {depth_tau!r}")
    if ridge is not None and not (is_real(ridge) and ridge >= 0):
        raise ValueError(f"ridge must be None (automatic) or a number of pixels >= 0, got {ridge!r}")
    if not sigma > 0:
        raise ValueError(f"sigma must be > 0 (L*a*b* units), got {sigma!r}")
    if not self_weight >= 0:
        raise ValueError(f"self_weight must be >= 0, got {self_weight!r}")
    H, W = sp.shape
    dev = (
        torch.device(device)
        if device is not None
        else (sparse.device if isinstance(sparse, Tensor) else torch.device("cpu"))
    )
    conf = _sparse_weight(sparse_confidence, m)

    valid = m > 0
    spacing = float(np.sqrt(H * W / int(valid.sum())))
    # The weighted mean is not exact on planes in either variable; it keeps depth, as it always has.
    inverse = space == "inverse" or (space == "auto" and fit == "plane" and spacing >= DENSE_SPACING)
    samples = sp[valid]
    fill = samples.quantile(0.5).to(dev)  # the median (torch.median would take the lower middle value)
    value = (
        torch.where(valid, 1.0 / torch.where(valid, sp, torch.ones_like(sp)), torch.zeros_like(sp)) if inverse else sp
    )
    lo, hi = value[valid].min().item(), value[valid].max().item()
    value, valid, conf = value.to(dev), valid.to(dev), conf.to(dev)
    if fit == "plane":
        u, v, scale = pixel_coordinates(H, W, device=dev)
        state_sparse = plane_moments(value, valid, u, v)
        ridge_u = (RIDGE_IN_SPACINGS * spacing if ridge is None else float(ridge)) / scale
    else:
        state_sparse = torch.stack([value, valid.to(value.dtype)], 0)[None] * valid  # value·mass, mass
    sizes = level_sizes(H, W, levels)
    # The samples' pooled states are the same in every pass: pooled once.
    sps, sws = pool_to_sizes(state_sparse, conf[None, None], sizes)

    lab = rgb_to_lab(img).to(dev)
    guide = lab / sigma
    for p in range(passes):
        # Area pooling is the mean colour of each coarse cell, so a thin edge still shows up.
        guides = [guide if s == (H, W) else F.interpolate(guide, size=s, mode="area") for s in sizes]
        affinities = [guide_affinity(g, dilation=d, self_weight=self_weight) for g, d in zip(guides, dil)]
        out = coarse_to_fine_propagate(
            sps[0],
            affinities,
            sparse=sps,
            sparse_weight=sws,
            iterations=its if p + 1 == passes else guide_its,
            dilations=dil,
            padding="replicate",
            backend=backend,
        )
        if fit == "plane":
            fitted, reached = solve_planes(out, u, v, ridge_u)
        else:
            mass = out[0, 1]
            reached = mass > 1e-6
            fitted = out[0, 0] / torch.where(reached, mass, torch.ones_like(mass))
        # A plane extrapolated past its samples can leave their range (in 1/z: past infinity).
        fitted = fitted.clamp(lo / RANGE_FACTOR, hi * RANGE_FACTOR)
        # Known limit: with few levels, the guide's log depth jumps where the earlier pass's reach
        # ends (the median fill), and the next pass can stop short of that reach. Keeping the
        # earlier pass's depth there measured worse on the shared frames with SIFT points (mean
        # REL 0.0602 -> 0.0608), so unreached pixels take the median, as with one pass.
        depth = torch.where(reached, 1.0 / fitted if inverse else fitted, fill)
        if p + 1 < passes:
            guide = torch.cat([lab / sigma, (torch.log(depth) / depth_tau)[None, None]], 1)
    if not isinstance(sparse, Tensor):
        return Completion(depth.cpu().numpy(), reached.cpu().numpy(), sizes)
    return Completion(depth, reached, sizes)


def complete_depth(
    rgb: ArrayLike,
    sparse: ArrayLike,
    mask: Optional[ArrayLike] = None,
    *,
    levels: int = DEFAULT_LEVELS,
    iterations: Optional[IntOrList] = None,
    dilations: IntOrList = DEFAULT_DILATIONS,
    sigma: float = DEFAULT_SIGMA,
    self_weight: float = DEFAULT_SELF_WEIGHT,
    fit: str = DEFAULT_FIT,
    space: str = "auto",
    passes: int = DEFAULT_PASSES,
    depth_tau: float = DEFAULT_DEPTH_TAU,
    guide_iterations: Optional[IntOrList] = None,
    ridge: Optional[float] = None,
    sparse_confidence: Union[float, ArrayLike] = 1.0,
    backend: Optional[str] = None,
    device: Union[str, torch.device, None] = None,
) -> ArrayLike:
    """Dense depth from an image and sparse depth, with no trained network (module docstring).

    Args:
        rgb: (H,W,3) RGB image, uint8 (0..255) or float (0..1), numpy or tensor.
        sparse: (H,W) sparse depth in metres, 0 (or NaN) where unknown.
        mask: optional (H,W) validity/weight of the samples (default: sparse > 0).
        levels: pyramid levels (1 = full resolution only). iterations: per level, coarse to
            fine (one int for all; default 20 a level, 5 at the finest). dilations: per level,
            coarse to fine (one int for all).
        sigma: colour scale of the affinity, in L*a*b* units (ΔE): larger crosses more edges.
        self_weight: centre (damping) weight of the affinity normalisation, >= 0.
        fit: "plane" (a weighted local plane per pixel, exact on planes) or "mean" (the
            weighted mean of the samples that reach it).
        space: what the plane is fitted to: "inverse" depth, "depth", or "auto" (inverse for
            sparse input, depth where samples lie closer than DENSE_SPACING pixels on average;
            with ``fit="mean"`` always depth).
        passes: 1, or 2+ to re-run with the previous pass's depth edges in the affinity.
        depth_tau: the relative depth difference those edges are measured in.
        guide_iterations: per level, of the passes before the last (default: half of
            ``iterations`` a coarse level, at most 2 at the finest: they only find the edges).
        ridge: pixels; the plane fit's ridge (default: RIDGE_IN_SPACINGS mean sample spacings).
        sparse_confidence: in (0, 1], or an (H,W) map; 1 replaces the state by the sample at
            every step, less blends it (for noisy depth).
        backend: propagation backend (None: fastest for the device). device: where to run
            (default: sparse's device, CPU for numpy input).

    Returns:
        (H,W) float32 depth in metres: a numpy array for numpy ``sparse``, else a tensor on
        ``device``.

    Raises:
        ValueError: mismatched sizes, no valid sample, bad schedule parameters.
    """
    return complete_depth_detailed(
        rgb,
        sparse,
        mask,
        levels=levels,
        iterations=iterations,
        dilations=dilations,
        sigma=sigma,
        self_weight=self_weight,
        fit=fit,
        space=space,
        passes=passes,
        depth_tau=depth_tau,
        guide_iterations=guide_iterations,
        ridge=ridge,
        sparse_confidence=sparse_confidence,
        backend=backend,
        device=device,
    ).depth
