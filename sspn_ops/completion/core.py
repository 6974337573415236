"""Depth completion without training: edge-aware affinities from the image and a multigrid
dilated propagation schedule on :func:`sspn_ops.dilated_propagate`.

The method (docs/completion.md has the measurements behind every default):

1. Colour to CIE L*a*b* (OpenCV; L in 0..100), where Euclidean differences roughly follow
   perceived differences, pooled to every level of the pyramid by area averaging.
2. Affinity of pixel i to its neighbour n at dilation d:
   ``w_n(i) = exp(-|Lab(i) - Lab(i + d·off_n)|² / (2·sigma²))``, normalised as
   ``a_n = w_n / (Σ_m w_m + self_weight)``: the centre keeps ``self_weight / (Σ w + self_weight)``
   (damping, which stops the odd/even oscillation of a pure neighbour average) and weights
   never sum above 1, so propagation is stable.
3. The state has two channels, depth·mass and mass, both propagated with the same weights,
   and the result is their ratio (normalised convolution): a pixel that nothing has reached
   yet has mass 0 and does not pull its neighbours towards 0 depth.
4. Multigrid schedule, coarse to fine: ``levels`` scales (each half the previous, rounded up,
   so any image size works), ``iterations`` per level, ``dilations`` per level; sparse depth is
   pooled to each level by averaging the valid samples (:func:`sspn_ops.pool_sparse`) and
   re-injected after every step with weight ``mask · sparse_confidence``; the state is
   upsampled bilinearly between levels. ``levels=1, iterations=24, dilations=1`` is CSPN's
   full-resolution schedule (:data:`CSPN_SCHEDULE`).

Pixels that no sample reaches (possible with few levels) get the median sparse depth.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional, Sequence, Union

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from ..ops.schedule import coarse_to_fine_propagate, pool_sparse
from ..spec.contract import is_real

ArrayLike = Union[np.ndarray, Tensor]
IntOrList = Union[int, Sequence[int]]

# Chosen by benchmarks/completion_sweep.py on the real NYUv2 frames (docs/completion.md).
DEFAULT_LEVELS = 5
DEFAULT_ITERATIONS = 20
DEFAULT_DILATIONS = 1
DEFAULT_SIGMA = 3.0
DEFAULT_SELF_WEIGHT = 0.5

#: CSPN's schedule: 24 iterations at full resolution, dilation 1.
CSPN_SCHEDULE = dict(levels=1, iterations=24, dilations=1)
#: The paper's SSPN schedule: 4 scales x 8 iterations, dilations 2..5.
SSPN_SCHEDULE = dict(levels=4, iterations=8, dilations=[2, 3, 4, 5])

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
    """Result of :func:`complete_depth_detailed`: ``depth`` (H,W) metres (sparse's type and
    device), ``reached`` (H,W) bool, where some sample arrived (the rest holds the median fill)."""

    depth: ArrayLike
    reached: ArrayLike
    sizes: list = field(default_factory=list)


def complete_depth_detailed(
    rgb: ArrayLike,
    sparse: ArrayLike,
    mask: Optional[ArrayLike] = None,
    *,
    levels: int = DEFAULT_LEVELS,
    iterations: IntOrList = DEFAULT_ITERATIONS,
    dilations: IntOrList = DEFAULT_DILATIONS,
    sigma: float = DEFAULT_SIGMA,
    self_weight: float = DEFAULT_SELF_WEIGHT,
    sparse_confidence: Union[float, ArrayLike] = 1.0,
    backend: Optional[str] = None,
    device: Union[str, torch.device, None] = None,
) -> Completion:
    """:func:`complete_depth`, also returning where samples arrived."""
    img, sp, m = _prepare(rgb, sparse, mask)
    if isinstance(levels, bool) or not isinstance(levels, (int, np.integer)) or levels < 1:
        raise ValueError(f"levels must be an integer >= 1, got {levels!r}")
    its = _per_level("iterations", iterations, levels, 0)
    dil = _per_level("dilations", dilations, levels, 1)
    H, W = sp.shape
    dev = (
        torch.device(device)
        if device is not None
        else (sparse.device if isinstance(sparse, Tensor) else torch.device("cpu"))
    )
    if isinstance(sparse_confidence, bool):
        raise TypeError(f"sparse_confidence must be a number in (0, 1] or an (H,W) map, got {sparse_confidence!r}")
    if is_real(sparse_confidence):  # any real number: float, np.float32, np.int64, ...
        if not 0 < sparse_confidence <= 1:
            raise ValueError(f"sparse_confidence must be in (0, 1], got {sparse_confidence!r}")
        conf = m * float(sparse_confidence)
    else:
        c = torch.as_tensor(_to_numpy("sparse_confidence", sparse_confidence)).to(torch.float32)
        if tuple(c.shape) != (H, W):
            raise ValueError(
                f"sparse_confidence must be a number or an (H,W) map of shape {(H, W)}, got shape {tuple(c.shape)}"
            )
        conf = m * c.clamp(0, 1)

    lab = rgb_to_lab(img).to(dev)
    sizes = level_sizes(H, W, levels)
    # Area pooling is the mean colour of each coarse cell, so a thin edge still shows up.
    labs = [lab if s == (H, W) else F.interpolate(lab, size=s, mode="area") for s in sizes]
    affinities = [lab_affinity(l, dilation=d, sigma=sigma, self_weight=self_weight) for l, d in zip(labs, dil)]

    sp, m, conf = sp.to(dev)[None, None], m.to(dev)[None, None], conf.to(dev)[None, None]
    state_sparse = torch.cat([sp, torch.ones_like(sp)], 1) * (m > 0)  # (1,2,H,W): depth·mass, mass
    initial, _ = pool_sparse(state_sparse, m, sizes[0])
    out = coarse_to_fine_propagate(
        initial,
        affinities,
        sparse=state_sparse,
        sparse_weight=conf,
        iterations=its,
        dilations=dil,
        padding="replicate",
        backend=backend,
    )
    mass = out[0, 1]
    reached = mass > 1e-6
    depth = out[0, 0] / torch.where(reached, mass, torch.ones_like(mass))
    fill = sp[m > 0].quantile(0.5)  # the median (torch.median would take the lower middle value)
    depth = torch.where(reached, depth, fill)
    if not isinstance(sparse, Tensor):
        return Completion(depth.cpu().numpy(), reached.cpu().numpy(), sizes)
    return Completion(depth, reached, sizes)


def complete_depth(
    rgb: ArrayLike,
    sparse: ArrayLike,
    mask: Optional[ArrayLike] = None,
    *,
    levels: int = DEFAULT_LEVELS,
    iterations: IntOrList = DEFAULT_ITERATIONS,
    dilations: IntOrList = DEFAULT_DILATIONS,
    sigma: float = DEFAULT_SIGMA,
    self_weight: float = DEFAULT_SELF_WEIGHT,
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
            fine (one int for all). dilations: per level, coarse to fine (one int for all).
        sigma: colour scale of the affinity, in L*a*b* units (ΔE): larger crosses more edges.
        self_weight: centre (damping) weight of the affinity normalisation, >= 0.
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
        sparse_confidence=sparse_confidence,
        backend=backend,
        device=device,
    ).depth
