"""Local planes from propagated moments: what makes the training-free completion exact on planes.

Propagating depth itself (a normalised convolution: depth·mass and mass) gives every pixel a
weighted *mean* of the samples that reach it, so a slanted surface comes out biased towards
its samples' average (on a KITTI road, REL 0.175 where a triangulation gets 0.037). Here each
sample carries the moments of a least-squares plane fit instead:

    [1, u, v, u², uv, v², z, uz, vz]        (u, v) its pixel position, z its inverse depth

and the propagation (the same edge-aware weights, shared by all channels) turns them, at every
pixel, into weighted sums over the samples that reach it. Solving the 3x3 normal equations
there gives the pixel its own weighted plane ``z = z̄ + g·(p - p̄)``, evaluated at its own
position: exact wherever the samples it sees lie on one plane. Inverse depth, because a plane
in space is affine in pixel coordinates in 1/depth (and not in depth).

The weights of far samples are small but never zero, and two or three collinear samples leave
the fit undetermined along one direction: a ridge ``λ = ridge²`` (pixels²) on the gradient keeps
it determined and pulls it towards 0 (the weighted mean) where the samples spread less than
``ridge`` pixels, e.g. at a sample itself, which therefore keeps its value exactly.

Coordinates are centred and divided by half the longer side, so that u, v lie in [-1, 1] and
the float32 cancellation in ``E[u²] - E[u]²`` stays below 1e-2 of the variance for samples
spread over 2 pixels or more on images up to 1300 pixels wide.
"""

from __future__ import annotations

import torch
from torch import Tensor

#: Channels of the moment state, in order.
CHANNELS = ("1", "u", "v", "uu", "uv", "vv", "z", "uz", "vz")


def pixel_coordinates(height: int, width: int, *, device=None) -> tuple[Tensor, Tensor, float]:
    """(H,W) float32 u, v: pixel column and row, centred and divided by half the longer side;
    and that scale, in pixels."""
    scale = max(height, width) / 2.0
    ys = (torch.arange(height, dtype=torch.float32, device=device) - (height - 1) / 2) / scale
    xs = (torch.arange(width, dtype=torch.float32, device=device) - (width - 1) / 2) / scale
    v, u = torch.meshgrid(ys, xs, indexing="ij")
    return u, v, scale


def plane_moments(z: Tensor, valid: Tensor, u: Tensor, v: Tensor) -> Tensor:
    """The moment state (1,9,H,W) of the samples: :data:`CHANNELS` where ``valid`` (H,W) bool, 0 elsewhere.

    ``z`` (H,W) is the value fitted (inverse depth, 1/m); u, v from :func:`pixel_coordinates`.
    """
    zv = torch.where(valid, z, torch.zeros_like(z))
    one = valid.to(z.dtype)
    uo, vo = u * one, v * one
    return torch.stack([one, uo, vo, u * uo, u * vo, v * vo, zv, u * zv, v * zv], 0)[None]


def solve_planes(state: Tensor, u: Tensor, v: Tensor, ridge: float) -> tuple[Tensor, Tensor]:
    """Each pixel's weighted plane from its propagated moments (1,9,H,W), evaluated at the pixel.

    Args:
        state: propagated :func:`plane_moments`.
        u, v: (H,W) pixel coordinates (:func:`pixel_coordinates`).
        ridge: the ridge on the gradient, in the units of u, v (pixels / scale).

    Returns:
        (H,W) fitted value and (H,W) bool, where some sample's mass arrived (elsewhere the value
        is 0 and meaningless).
    """
    s = state[0]
    mass = s[0]
    reached = mass > 1e-6
    inv = 1.0 / torch.where(reached, mass, torch.ones_like(mass))
    mu, mv, muu, muv, mvv, mz, muz, mvz = (s[i] * inv for i in range(1, 9))
    lam = ridge * ridge
    a = muu - mu * mu + lam
    b = muv - mu * mv
    d = mvv - mv * mv + lam
    cuz = muz - mu * mz
    cvz = mvz - mv * mz
    det = a * d - b * b
    # Collinear samples leave the 2x2 covariance singular, and rounding leaves its determinant a
    # hair above 0: one below a tenth of the ridge's own (λ²), or without a ridge below 1e-6 of
    # a·d, is no slope at all.
    flat = det <= 0.1 * lam * lam if lam > 0 else det <= 1e-6 * a * d
    det = torch.where(flat, torch.ones_like(det), det)
    gu = torch.where(flat, torch.zeros_like(det), (d * cuz - b * cvz) / det)
    gv = torch.where(flat, torch.zeros_like(det), (a * cvz - b * cuz) / det)
    fitted = mz + gu * (u - mu) + gv * (v - mv)
    return torch.where(reached, fitted, torch.zeros_like(fitted)), reached
