"""CSPN (Cheng, Wang, Yang, ECCV 2018) on the shared U-Net, with the Sparse SPN ablation's options.

By default the full-resolution decoder feature gives the initial depth and 8 scatter-form
guidance channels, and CSPN's 24 steps of a 3x3 kernel run at full resolution (weights
normalised at the target pixel, centre ``(1 - Σ)·h0``, sparse depth replacing the estimate
after every step): :func:`sspn_ops.compat.cspn.cspn_propagate`'s arithmetic.

Options add SSPN's parts one at a time, keeping CSPN's affinity normalisation:

- ``dilation``: the 3x3 kernel's neighbours at offsets ±d (scatter form at distance d);
- ``coarse_to_fine``: SSPN's structure: the initial depth at 1/8, one guidance head per scale
  1/8, 1/4, 1/2, 1 (shared code with :class:`~sspn_ops.models.SSPN`), 8 steps per scale, h0
  of each scale the state it starts from (the upsampled coarser result);
- ``sparse_confidence``: a learned confidence c^s of the sparse input (Eq. 3 of Sparse SPN),
  the sparse depth blended with weight c^s·m instead of replacing the estimate;
- ``normals``: surface normals as extra network input.
"""

from __future__ import annotations

from typing import Optional, Sequence

import torch
from torch import Tensor, nn

from ..compat.cspn import normalize_at_target, scatter_to_gather
from ..ops.dilated import dilated_propagate
from ..spec.contract import check_flag, check_int
from .coarse_to_fine import SSPN_STRIDES, coarse_to_fine_forward, scale_dilations, scale_heads
from .unet import UNet, head


def cspn_weights(guidance: Tensor, dilation: int = 1) -> Tensor:
    """CSPN's affinity normalisation: scatter form (B,8,H,W) -> gather weights (B,8,H,W) whose
    absolute values sum to 1 at each target pixel (dilation d: neighbours at ±d)."""
    return normalize_at_target(scatter_to_gather(guidance, dilation))


class CSPN(nn.Module):
    """CSPN; arguments and ``forward`` as :class:`~sspn_ops.models.SSPN`, plus the ablation's options.

    Args:
        normals, max_depth, backend: as :class:`~sspn_ops.models.SSPN`.
        iterations: propagation steps: at full resolution (default 24), or per scale with
            ``coarse_to_fine`` (default 8, SSPN's).
        dilation: the 3x3 kernel's dilation in pixels (1: CSPN); with ``coarse_to_fine`` the
            dilation of every scale unless ``dilations`` is given.
        coarse_to_fine: propagate over SSPN's 4 scales (1/8, 1/4, 1/2, 1) from an initial depth
            at 1/8, one guidance head per scale, bilinear upsampling between scales, the pooled
            sparse depth injected at every scale.
        dilations: with ``coarse_to_fine`` only: per scale, coarse to fine (SSPN's: 2, 3, 4, 5).
        sparse_confidence: a learned confidence c^s in (0, 1) of the sparse input (one more head
            channel per scale): the sparse depth is blended with weight c^s·m instead of
            replacing the estimate where m = 1. False (default): CSPN's replacement.

    Returns ``{"depth": (B,1,H,W) metres, "scales": [...] coarse to fine, "initial": ...}``:
    ``scales`` is ``[depth]`` and ``initial`` (B,1,H,W) at full resolution, or with
    ``coarse_to_fine`` 4 predictions (B,1,h_s,w_s) and ``initial`` (B,1,H/8,W/8). With
    ``sparse_confidence``, ``"sparse_confidence"``: c^s per scale, coarse to fine.
    """

    def __init__(
        self,
        *,
        normals: bool = False,
        max_depth: float = 10.0,
        iterations: Optional[int] = None,
        backend: Optional[str] = None,
        dilation: int = 1,
        coarse_to_fine: bool = False,
        dilations: Optional[Sequence[int]] = None,
        sparse_confidence: bool = False,
    ):
        super().__init__()
        self.coarse_to_fine = check_flag("coarse_to_fine", coarse_to_fine)
        self.sparse_confidence = check_flag("sparse_confidence", sparse_confidence)
        check_int("dilation", dilation, 1)
        if iterations is None:
            iterations = 8 if self.coarse_to_fine else 24
        check_int("iterations", iterations, 0)
        if self.coarse_to_fine:
            self.dilations, self.dilation = scale_dilations(dilations, [dilation] * len(SSPN_STRIDES)), None
        elif dilations is not None:
            raise ValueError(
                f"dilations is per scale and needs coarse_to_fine=True, got dilations={list(dilations)} "
                f"with coarse_to_fine=False (use dilation= for the single scale)"
            )
        else:
            self.dilations, self.dilation = None, dilation
        self.backbone = UNet(normals=normals, max_depth=max_depth)
        self.iterations = iterations
        self.backend = backend
        extra = 1 if self.sparse_confidence else 0
        if self.coarse_to_fine:
            # Per scale: 8 scatter-form guidance channels (+ 1 sparse confidence).
            self.init_head, self.heads = scale_heads(self.backbone, 8 + extra)
        else:
            # Initial depth + 8 guidance channels (+ 1 sparse confidence).
            self.head = head(self.backbone.channels(1), 1 + 8 + extra)

    def _split(self, scale: int, out: Tensor) -> tuple[Tensor, Optional[Tensor], Optional[Tensor]]:
        sparse_conf = torch.sigmoid(out[:, 8:9]) if self.sparse_confidence else None
        return cspn_weights(out[:, :8].float(), self.dilations[scale]), None, sparse_conf

    def forward(self, rgb: Tensor, sparse: Tensor, mask: Tensor, normals: Optional[Tensor] = None) -> dict:
        if self.coarse_to_fine:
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
                center="initial",
                backend=self.backend,
            )
        feats = self.backbone(rgb, sparse * mask, normals)
        out = self.head(feats[1])
        initial = out[:, :1] * self.backbone.max_depth
        sparse_conf = torch.sigmoid(out[:, 9:10]) if self.sparse_confidence else None
        with torch.autocast(rgb.device.type, enabled=False):
            weight = mask.float() if sparse_conf is None else sparse_conf.float() * mask.float()
            depth = dilated_propagate(
                initial.float(),
                cspn_weights(out[:, 1:9].float(), self.dilation),
                dilation=self.dilation,
                iterations=self.iterations,
                center="initial",
                sparse=(sparse * mask).float(),
                sparse_weight=weight,
                backend=self.backend,
            )
        result = {"depth": depth, "scales": [depth], "initial": initial}
        if sparse_conf is not None:
            result["sparse_confidence"] = [sparse_conf]
        return result
