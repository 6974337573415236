"""Sparse SPN (Wu, Lee, Hoiem, CVPR 2023) on the shared U-Net.

The decoder predicts the initial depth at 1/8 resolution and, at each of the 4 scales 1/8, 1/4,
1/2 and 1, eight affinities (TGASS-normalised), a confidence (sigmoid) and, with
``sparse_confidence=True``, a confidence of the sparse input c^s (sigmoid, the paper's Eq. 3).
The sparse depth, pooled to each scale by averaging its valid samples, is injected at every
scale as ``x = c^s·m·sparse + (1 - c^s·m)·x`` (m the pooled validity mask; without c^s, the mask
alone), and :func:`sspn_ops.coarse_to_fine_propagate` runs 8 iterations per scale with
dilations 2, 3, 4, 5.

The coarse-to-fine machinery (per-scale heads, per-scale sparse weights, the propagation call)
is in coarse_to_fine.py, shared with :class:`~sspn_ops.models.CSPN` built with
``coarse_to_fine=True``.
"""

from __future__ import annotations

from typing import Optional, Sequence

import torch
from torch import Tensor, nn

from ..ops.affinity import normalize_affinity
from ..ops.schedule import default_dilations
from ..spec.contract import check_flag, check_int
from .coarse_to_fine import SSPN_STRIDES, coarse_to_fine_forward, scale_dilations, scale_heads
from .unet import UNet


class SSPN(nn.Module):
    """Sparse SPN.

    Args:
        normals: take surface normals as extra input (``conv1`` gets 7 channels).
        max_depth: metres, the scale of the network's depth input and output.
        iterations: propagation steps per scale (8). dilations: per scale, coarse to fine
            (default 2, 3, 4, 5).
        backend: propagation backend (None: fastest for the device; "reference": plain PyTorch).
        sparse_confidence: each scale's head predicts one more channel, the confidence c^s in
            (0, 1) of the sparse input, and the sparse depth is injected with weight c^s·m
            (Eq. 3) instead of the mask m alone. False: 9-channel heads, the mask alone (models
            and checkpoints from before this option; see
            :func:`~sspn_ops.models.configurations.legacy_options`).

    ``forward(rgb, sparse, mask, normals=None)``: rgb (B,3,H,W) in [0, 1]; sparse (B,1,H,W)
    metres and mask (B,1,H,W) 1 where sparse is valid. Returns ``{"depth": (B,1,H,W) metres,
    "scales": [(B,1,h_s,w_s), ...] coarse to fine, "initial": (B,1,H/8,W/8)}`` and, with
    ``sparse_confidence``, ``"sparse_confidence": [(B,1,h_s,w_s), ...]`` coarse to fine.
    """

    def __init__(
        self,
        *,
        normals: bool = False,
        max_depth: float = 10.0,
        iterations: int = 8,
        dilations: Optional[Sequence[int]] = None,
        backend: Optional[str] = None,
        sparse_confidence: bool = True,
    ):
        super().__init__()
        check_int("iterations", iterations, 0)
        self.sparse_confidence = check_flag("sparse_confidence", sparse_confidence)
        self.dilations = scale_dilations(dilations, default_dilations(len(SSPN_STRIDES)))
        self.backbone = UNet(normals=normals, max_depth=max_depth)
        self.iterations = iterations
        self.backend = backend
        # Per scale: 8 affinities + 1 confidence (+ 1 sparse confidence).
        self.init_head, self.heads = scale_heads(self.backbone, 10 if self.sparse_confidence else 9)

    def _split(self, scale: int, out: Tensor) -> tuple[Tensor, Optional[Tensor], Optional[Tensor]]:
        sparse_conf = torch.sigmoid(out[:, 9:10]) if self.sparse_confidence else None
        return normalize_affinity(out[:, :8], "tgass"), torch.sigmoid(out[:, 8:9]), sparse_conf

    def forward(self, rgb: Tensor, sparse: Tensor, mask: Tensor, normals: Optional[Tensor] = None) -> dict:
        return coarse_to_fine_forward(
            self.backbone,
            self.init_head,
            self.heads,
            self._split,
            rgb,
            sparse,
            mask,
            normals,
            iterations=self.iterations,
            dilations=self.dilations,
            center="current",
            backend=self.backend,
        )
