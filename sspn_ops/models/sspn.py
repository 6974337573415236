"""Sparse SPN (Wu, Lee, Hoiem, CVPR 2023) on the shared U-Net.

The decoder predicts the initial depth at 1/8 resolution and, at each of the 4 scales 1/8, 1/4,
1/2 and 1, eight affinities (TGASS-normalised) and a confidence (sigmoid). The sparse depth,
pooled to each scale by averaging its valid samples, is injected at every scale, and
:func:`sspn_ops.coarse_to_fine_propagate` runs 8 iterations per scale with dilations 2, 3, 4, 5.
"""

from __future__ import annotations

from typing import Optional, Sequence

import torch
from torch import Tensor, nn

from ..ops.affinity import normalize_affinity
from ..ops.schedule import coarse_to_fine_propagate, default_dilations
from ..spec.contract import check_int
from .unet import UNet, head

SSPN_STRIDES = (8, 4, 2, 1)


class SSPN(nn.Module):
    """Sparse SPN.

    Args:
        normals: take surface normals as extra input (``conv1`` gets 7 channels).
        max_depth: metres, the scale of the network's depth input and output.
        iterations: propagation steps per scale (8). dilations: per scale, coarse to fine
            (default 2, 3, 4, 5).
        backend: propagation backend (None: fastest for the device; "reference": plain PyTorch).

    ``forward(rgb, sparse, mask, normals=None)``: rgb (B,3,H,W) in [0, 1]; sparse (B,1,H,W)
    metres and mask (B,1,H,W) 1 where sparse is valid. Returns ``{"depth": (B,1,H,W) metres,
    "scales": [(B,1,h_s,w_s), ...] coarse to fine, "initial": (B,1,H/8,W/8)}``.
    """

    def __init__(
        self,
        *,
        normals: bool = False,
        max_depth: float = 10.0,
        iterations: int = 8,
        dilations: Optional[Sequence[int]] = None,
        backend: Optional[str] = None,
    ):
        super().__init__()
        check_int("iterations", iterations, 0)
        self.backbone = UNet(normals=normals, max_depth=max_depth)
        self.iterations = iterations
        self.dilations = list(default_dilations(len(SSPN_STRIDES)) if dilations is None else dilations)
        if len(self.dilations) != len(SSPN_STRIDES):
            raise ValueError(f"dilations must have {len(SSPN_STRIDES)} entries (one per scale), got {self.dilations}")
        self.backend = backend
        self.init_head = head(self.backbone.channels(8), 1)
        # Per scale: 8 affinities + 1 confidence.
        self.heads = nn.ModuleList(head(self.backbone.channels(s), 9) for s in SSPN_STRIDES)

    def forward(self, rgb: Tensor, sparse: Tensor, mask: Tensor, normals: Optional[Tensor] = None) -> dict:
        feats = self.backbone(rgb, sparse * mask, normals)
        initial = self.init_head(feats[8]) * self.backbone.max_depth
        affinities, confidences = [], []
        for s, h in zip(SSPN_STRIDES, self.heads):
            out = h(feats[s])
            affinities.append(normalize_affinity(out[:, :8], "tgass"))
            confidences.append(torch.sigmoid(out[:, 8:9]))
        # Propagation in float32 under autocast: 32 chained steps amplify half-precision error.
        with torch.autocast(rgb.device.type, enabled=False):
            scales = coarse_to_fine_propagate(
                initial.float(),
                [a.float() for a in affinities],
                confidences=[c.float() for c in confidences],
                sparse=(sparse * mask).float(),
                sparse_weight=mask.float(),
                iterations=self.iterations,
                dilations=self.dilations,
                backend=self.backend,
                return_all=True,
            )
        return {"depth": scales[-1], "scales": scales, "initial": initial}
