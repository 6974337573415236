"""The pure-PyTorch reference of ``dilated_propagate``: the ground truth of every backend.

Plain differentiable PyTorch on any device and float dtype, written for clarity rather than
speed: neighbours come from ``F.unfold`` (zero padding, exactly the way peer SPN codebases
gather them) or from the clamped coordinates (replicate padding).
"""

from __future__ import annotations

import math
from typing import Optional

import torch
import torch.nn.functional as F
from torch import Tensor

from .contract import check_deformable_args, check_propagate_args


def neighbours(t: Tensor, kernel_size: int, dilation: int, padding: str) -> Tensor:
    """(B,C,H,W) -> (B,C,k*k-1,H,W): the value each pixel sees at each neighbour offset.

    Offsets are ((u - k//2)·d, (v - k//2)·d) in row-major (u, v) order with the centre removed.
    Outside the image the value is 0 (``zeros``) or the nearest border pixel (``replicate``).
    """
    B, C, H, W = t.shape
    k, pad = kernel_size, dilation * (kernel_size // 2)
    if t.numel() == 0:  # unfold rejects empty channel or spatial dimensions
        return t.new_zeros(B, C, k * k - 1, H, W)
    c = k * k // 2
    if padding == "zeros":
        cols = F.unfold(t, k, dilation=dilation, padding=pad).view(B, C, k * k, H, W)
        return torch.cat([cols[:, :, :c], cols[:, :, c + 1 :]], dim=2)
    # Replicate: the clamped coordinates themselves, x_t(clamp(i + off_n)), rather than a
    # replicate pad by d·(k//2) and unfold, whose padded copy grows with the dilation (at the
    # largest dilation the contract allows it would not fit in memory).
    # One gather of all neighbours at once through a (k*k-1, H, W) table of flat indices.
    window = torch.tensor([p for p in range(k * k) if p != c], dtype=torch.long, device=t.device)
    dy = ((window // k - k // 2) * dilation).view(-1, 1, 1)
    dx = ((window % k - k // 2) * dilation).view(-1, 1, 1)
    rows = (torch.arange(H, device=t.device).view(1, H, 1) + dy).clamp(0, H - 1)
    cols = (torch.arange(W, device=t.device).view(1, 1, W) + dx).clamp(0, W - 1)
    index = (rows * W + cols).reshape(-1)
    return t.reshape(B, C, H * W)[:, :, index].view(B, C, k * k - 1, H, W)


def dilated_propagate(
    x: Tensor,
    affinity: Tensor,
    *,
    kernel_size: int = 3,
    dilation: int = 1,
    iterations: int = 1,
    confidence: Optional[Tensor] = None,
    sparse: Optional[Tensor] = None,
    sparse_weight: Optional[Tensor] = None,
    center: str = "current",
    padding: str = "zeros",
    inject: str = "after",
) -> Tensor:
    """Reference dilated propagation; same contract as :func:`sspn_ops.dilated_propagate`.

    Shapes: x (B,C,H,W); affinity (B,k*k-1,H,W) or (B,k*k,H,W); confidence, sparse_weight
    (B,1,H,W); sparse (B,C,H,W). Returns (B,C,H,W) in x's dtype.
    """
    check_propagate_args(
        x,
        affinity,
        kernel_size=kernel_size,
        dilation=dilation,
        iterations=iterations,
        confidence=confidence,
        sparse=sparse,
        sparse_weight=sparse_weight,
        center=center,
        padding=padding,
        inject=inject,
    )
    return propagate_unchecked(
        x,
        affinity,
        confidence,
        sparse,
        sparse_weight,
        kernel_size=kernel_size,
        dilation=dilation,
        iterations=iterations,
        center=center,
        padding=padding,
        inject=inject,
    )


def propagate_unchecked(
    x: Tensor,
    affinity: Tensor,
    confidence: Optional[Tensor],
    sparse: Optional[Tensor],
    sparse_weight: Optional[Tensor],
    *,
    kernel_size: int,
    dilation: int,
    iterations: int,
    center: str,
    padding: str,
    inject: str,
) -> Tensor:
    """dilated_propagate on arguments already checked (the backend entry: the public op checks once)."""
    kk = kernel_size * kernel_size
    c = kk // 2
    derived = affinity.shape[1] == kk - 1
    a = affinity if derived else torch.cat([affinity[:, :c], affinity[:, c + 1 :]], dim=1)
    if confidence is not None:
        a = a * neighbours(confidence, kernel_size, dilation, padding)[:, 0]
    w_c = 1 - a.sum(1, keepdim=True) if derived else affinity[:, c : c + 1]

    def blend(t: Tensor) -> Tensor:
        return sparse_weight * sparse + (1 - sparse_weight) * t

    state = x
    if sparse is not None and inject == "before" and iterations > 0:
        state = blend(x)
    for t in range(iterations):
        v = neighbours(state, kernel_size, dilation, padding)
        y = state if center == "current" else x
        state = w_c * y + (a.unsqueeze(1) * v).sum(2)
        if sparse is not None and (inject == "after" or t + 1 < iterations):
            state = blend(state)
    return state if iterations > 0 else x.clone()


def bilinear_zero(x: Tensor, py: Tensor, px: Tensor) -> Tensor:
    """Samples x (B,C,H,W) at fractional positions py, px, DCN's rule: each of the four corners
    outside the image contributes 0 (so a point at or beyond -1 or H/W reads 0). The positions
    are (B,*S), any shape after the batch (e.g. (B,H,W), or (B,N,H,W) for N samples a pixel);
    the result is (B,C,*S).

    A position that is NaN or ±Inf in either coordinate samples NaN (docs/design.md, "The op"):
    such a sample reads no pixel, so it passes no gradient to x or to the position; the NaN
    itself carries none. Positions must be floating point."""
    B, C, H, W = x.shape
    shape = (B, C, *py.shape[1:])
    samples = math.prod(py.shape[1:])
    bad = ~(torch.isfinite(py) & torch.isfinite(px))
    # Every index that reaches the gather comes from a finite, in-range position: .long() of a
    # NaN is undefined (in practice the most negative int64, an out-of-bounds index).
    # (-2, -2) has its four corners outside, so it reads nothing.
    py = torch.where(bad, -2.0, py)
    px = torch.where(bad, -2.0, px)
    y0, x0 = torch.floor(py), torch.floor(px)
    ly, lx = py - y0, px - x0
    flat = x.reshape(B, C, H * W)
    out = x.new_zeros(shape)
    for dy, wy in ((0, 1 - ly), (1, ly)):
        for dx, wx in ((0, 1 - lx), (1, lx)):
            yy, xx = y0 + dy, x0 + dx
            valid = (yy >= 0) & (yy <= H - 1) & (xx >= 0) & (xx <= W - 1)
            idx = (yy.clamp(0, H - 1) * W + xx.clamp(0, W - 1)).long().reshape(B, 1, samples).expand(B, C, samples)
            # where, not a product with the mask: a corner outside reads nothing, even where the
            # clamped index holds a NaN or an Inf (in the backward too: 0 * NaN is NaN).
            v = torch.where(valid.unsqueeze(1), flat.gather(2, idx).view(shape), 0.0)
            out = out + v * (wy * wx).unsqueeze(1)
    return torch.where(bad.unsqueeze(1), float("nan"), out)


def deformable_propagate(
    x: Tensor,
    affinity: Tensor,
    offset: Tensor,
    *,
    kernel_size: int = 3,
    dilation: int = 1,
    iterations: int = 1,
    sparse: Optional[Tensor] = None,
    sparse_weight: Optional[Tensor] = None,
    inject: str = "before",
) -> Tensor:
    """Reference NLSPN-style propagation at learned offsets; see sspn_ops.deformable_propagate.

    Per step: x'(p) = sum_n affinity_n(p) * bilinear(x_t, p + p_n + offset_n(p)) over the k*k
    window (centre included), p_n = ((u - k//2)·d, (v - k//2)·d) row-major; offset (B,2k²,H,W)
    holds (dy, dx) per window position (DCN layout). Sparse blending as dilated_propagate.
    """
    check_deformable_args(
        x,
        affinity,
        offset,
        kernel_size=kernel_size,
        dilation=dilation,
        iterations=iterations,
        sparse=sparse,
        sparse_weight=sparse_weight,
        inject=inject,
    )
    return deformable_unchecked(
        x,
        affinity,
        offset,
        sparse,
        sparse_weight,
        kernel_size=kernel_size,
        dilation=dilation,
        iterations=iterations,
        inject=inject,
    )


def deformable_unchecked(
    x: Tensor,
    affinity: Tensor,
    offset: Tensor,
    sparse: Optional[Tensor],
    sparse_weight: Optional[Tensor],
    *,
    kernel_size: int,
    dilation: int,
    iterations: int,
    inject: str,
) -> Tensor:
    """deformable_propagate on arguments already checked."""
    B, C, H, W = x.shape
    k, kk = kernel_size, kernel_size * kernel_size
    rows = torch.arange(H, device=x.device, dtype=x.dtype).view(1, H, 1).expand(B, H, W)
    cols = torch.arange(W, device=x.device, dtype=x.dtype).view(1, 1, W).expand(B, H, W)

    def blend(t: Tensor) -> Tensor:
        return sparse_weight * sparse + (1 - sparse_weight) * t

    # The kk sampling positions of every pixel, (B,kk,H,W), the same at every step; all kk
    # samples of a step are taken at once (one gather a corner, not kk).
    window = torch.arange(kk, device=x.device)
    wy = ((window // k - k // 2) * dilation).to(x.dtype).view(1, kk, 1, 1)
    wx = ((window % k - k // 2) * dilation).to(x.dtype).view(1, kk, 1, 1)
    py = rows.unsqueeze(1) + wy + offset[:, 0::2]
    px = cols.unsqueeze(1) + wx + offset[:, 1::2]
    state = x
    for t in range(iterations):
        if sparse is not None and (inject == "before"):
            state = blend(state)
        # (B,1,kk,H,W) x (B,C,kk,H,W), summed over the window in its row-major order
        state = (affinity.unsqueeze(1) * bilinear_zero(state, py, px)).sum(2)
        if sparse is not None and inject == "after":
            state = blend(state)
    return state if iterations > 0 else x.clone()
