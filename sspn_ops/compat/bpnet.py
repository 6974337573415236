"""BP-Net-style propagation kernels: k*k-1 weights per pixel normalised by their abs-sum plus
1e-6 at the target, centre derived, kernels 3/5/7."""

from __future__ import annotations

from typing import Optional

from torch import Tensor

from ..ops.affinity import normalize_affinity
from ..ops.dilated import dilated_propagate

EPS = 1e-6


def bpnet_affinity(raw: Tensor) -> Tensor:
    """(B,k*k-1,H,W) raw weights -> raw / (sum|raw| + 1e-6)."""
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
    blended after each step."""
    k = int(round((raw.shape[1] + 1) ** 0.5))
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
