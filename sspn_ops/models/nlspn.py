"""NLSPN (Park et al., ECCV 2020) on the shared U-Net.

The full-resolution decoder feature gives the initial depth, 8 guidance channels and a
confidence (sigmoid); :class:`sspn_ops.compat.NLSPNPropagation` turns the guidance into 8
learned offsets and TGASS affinities and runs NLSPN's 18 deformable steps, the sparse depth
replacing the estimate before each step.
"""

from __future__ import annotations

from typing import Optional

import torch
from torch import Tensor, nn

from ..compat.nlspn import NLSPNPropagation
from ..spec.contract import check_int
from .unet import UNet, head


class NLSPN(nn.Module):
    """NLSPN; arguments and ``forward`` as :class:`~sspn_ops.models.SSPN` (``iterations`` 18).

    Returns ``{"depth": (B,1,H,W), "scales": [depth], "initial": (B,1,H,W)}``.
    """

    def __init__(
        self, *, normals: bool = False, max_depth: float = 10.0, iterations: int = 18, backend: Optional[str] = None
    ):
        super().__init__()
        check_int("iterations", iterations, 0)
        self.backbone = UNet(normals=normals, max_depth=max_depth)
        self.head = head(self.backbone.channels(1), 1 + 8 + 1)
        self.propagation = NLSPNPropagation(
            8, 1, 3, 3, prop_time=iterations, affinity="TGASS", conf_prop=True, preserve_input=True, backend=backend
        )

    @property
    def backend(self) -> Optional[str]:
        return self.propagation.backend

    @backend.setter
    def backend(self, value: Optional[str]) -> None:
        self.propagation.backend = value

    def forward(self, rgb: Tensor, sparse: Tensor, mask: Tensor, normals: Optional[Tensor] = None) -> dict:
        feats = self.backbone(rgb, sparse * mask, normals)
        out = self.head(feats[1])
        initial = out[:, :1] * self.backbone.max_depth
        with torch.autocast(rgb.device.type, enabled=False):
            depth, _, _, _, _ = self.propagation(
                initial.float(), out[:, 1:9].float(), torch.sigmoid(out[:, 9:10].float()), (sparse * mask).float()
            )
        return {"depth": depth, "scales": [depth], "initial": initial}
