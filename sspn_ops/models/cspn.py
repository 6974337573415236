"""CSPN (Cheng, Wang, Yang, ECCV 2018) on the shared U-Net.

The full-resolution decoder feature gives the initial depth and 8 scatter-form guidance
channels; :func:`sspn_ops.compat.cspn.cspn_propagate` runs CSPN's 24 steps of a 3x3 kernel at
full resolution (weights normalised at the target pixel, centre ``(1 - Σ)·h0``, sparse depth
replacing the estimate after every step).
"""

from __future__ import annotations

from typing import Optional

import torch
from torch import Tensor, nn

from ..compat.cspn import cspn_propagate
from ..spec.contract import check_int
from .unet import UNet, head


class CSPN(nn.Module):
    """CSPN; arguments and ``forward`` as :class:`~sspn_ops.models.SSPN` (``iterations`` 24).

    Returns ``{"depth": (B,1,H,W), "scales": [depth], "initial": (B,1,H,W)}``.
    """

    def __init__(
        self, *, normals: bool = False, max_depth: float = 10.0, iterations: int = 24, backend: Optional[str] = None
    ):
        super().__init__()
        check_int("iterations", iterations, 0)
        self.backbone = UNet(normals=normals, max_depth=max_depth)
        self.iterations = iterations
        self.backend = backend
        self.head = head(self.backbone.channels(1), 1 + 8)

    def forward(self, rgb: Tensor, sparse: Tensor, mask: Tensor, normals: Optional[Tensor] = None) -> dict:
        feats = self.backbone(rgb, sparse * mask, normals)
        out = self.head(feats[1])
        initial = out[:, :1] * self.backbone.max_depth
        with torch.autocast(rgb.device.type, enabled=False):
            depth = cspn_propagate(
                out[:, 1:].float(),
                initial.float(),
                (sparse * mask).float(),
                mask.float(),
                iterations=self.iterations,
                backend=self.backend,
            )
        return {"depth": depth, "scales": [depth], "initial": initial}
