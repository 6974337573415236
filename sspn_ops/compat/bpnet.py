"""BP-Net-style propagation kernels: k*k-1 weights per pixel normalised by their abs-sum plus
1e-6 at the target, centre derived, kernels 3/5/7."""

from __future__ import annotations

from typing import Optional

from torch import Tensor

from ..ops.affinity import normalize_affinity
from ..ops.dilated import dilated_propagate
from .shapes import check_shape, check_sparse_pair, kernel_size_from_channels

EPS = 1e-6


def bpnet_affinity(raw: Tensor) -> Tensor:
    """(B,k*k-1,H,W) raw weights -> raw / (sum|raw| + 1e-6)."""
    kernel_size_from_channels("raw", raw, False, "(B,k*k-1,H,W)", " (bpnet_affinity(raw))")
    return normalize_affinity(raw, "abs", eps=EPS)


def bpnet_propagate(
    x: Tensor,
    raw: Tensor,
    *,
    iterations: int,
    sparse: Optional[Tensor] = None,
    mask: Optional[Tensor] = None,
    dilation: int = 1,
    backend: Optional[str] = None,
) -> Tensor:
    """`iterations` steps with BP-Net's normalisation, centre on the current state, sparse
    blended after each step. x, sparse (B,C,H,W); raw (B,k*k-1,H,W); mask (B,1,H,W)."""
    where = " (bpnet_propagate(x, raw, sparse, mask))"
    check_shape("x", x, (None, None, None, None), "(B,C,H,W)", where)
    B, C, H, W = x.shape
    k = kernel_size_from_channels("raw", raw, False, "(B,k*k-1,H,W)", where)
    check_shape("raw", raw, (B, k * k - 1, H, W), "(B,k*k-1,H,W), x's batch and size", where)
    if (sparse is None) != (mask is None):
        check_sparse_pair(sparse, mask, (B, C, H, W), "", where)
    if sparse is not None:
        check_shape("sparse", sparse, (B, C, H, W), "(B,C,H,W), x's shape", where)
        check_shape("mask", mask, (B, 1, H, W), "(B,1,H,W)", where)
    return dilated_propagate(
        x,
        bpnet_affinity(raw),
        kernel_size=k,
        dilation=dilation,
        iterations=iterations,
        sparse=sparse,
        sparse_weight=mask,
        backend=backend,
    )
