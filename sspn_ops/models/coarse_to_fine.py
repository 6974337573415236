"""The coarse-to-fine machinery SSPN and CSPN (``coarse_to_fine=True``) share: per-scale heads
on the U-Net at strides 8, 4, 2 and 1, per-scale sparse weights, and the propagation call.
"""

from __future__ import annotations

from typing import Callable, Optional, Sequence

import torch
from torch import Tensor, nn

from ..ops.schedule import coarse_to_fine_propagate, pool_to_sizes
from ..spec.contract import check_int
from .unet import UNet, head

SSPN_STRIDES = (8, 4, 2, 1)

#: What a per-scale head's output splits into: (affinity (B,8,h,w), confidence (B,1,h,w) or
#: None, sparse confidence (B,1,h,w) or None), given the scale's index and the head's output.
SplitHead = Callable[[int, Tensor], tuple[Tensor, Optional[Tensor], Optional[Tensor]]]


def scale_dilations(dilations: Optional[Sequence[int]], default: Sequence[int]) -> list[int]:
    """The per-scale dilations (coarse to fine, one per stride of :data:`SSPN_STRIDES`), checked."""
    out = list(default if dilations is None else dilations)
    if len(out) != len(SSPN_STRIDES):
        raise ValueError(f"dilations must have {len(SSPN_STRIDES)} entries (one per scale), got {out}")
    for d in out:
        check_int("dilations", d, 1)
    return out


def scale_heads(backbone: UNet, channels: int) -> tuple[nn.Conv2d, nn.ModuleList]:
    """The initial-depth head at stride 8 (1 channel) and one ``channels``-channel head per stride
    of :data:`SSPN_STRIDES`, coarse to fine."""
    return head(backbone.channels(8), 1), nn.ModuleList(head(backbone.channels(s), channels) for s in SSPN_STRIDES)


def coarse_to_fine_forward(
    backbone: UNet,
    init_head: nn.Module,
    heads: Sequence[nn.Module],
    split: SplitHead,
    rgb: Tensor,
    sparse: Tensor,
    mask: Tensor,
    normals: Optional[Tensor],
    *,
    iterations: int,
    dilations: Sequence[int],
    center: str,
    backend: Optional[str],
) -> dict:
    """The forward pass of a coarse-to-fine model (SSPN, CSPN with ``coarse_to_fine=True``).

    Runs the backbone, the initial-depth head at stride 8 and the per-scale heads; ``split``
    turns each head's output into the scale's affinity, confidence and sparse confidence. The
    sparse weight of scale s is the pooled mask m_s, times c^s where a sparse confidence is
    predicted. Returns ``{"depth", "scales", "initial"}`` and, with sparse confidences,
    ``"sparse_confidence"`` (one (B,1,h_s,w_s) per scale, coarse to fine, in [0, 1]).
    """
    feats = backbone(rgb, sparse * mask, normals)
    initial = init_head(feats[8]) * backbone.max_depth
    parts = [split(i, h(feats[s])) for i, (s, h) in enumerate(zip(SSPN_STRIDES, heads))]
    affinities = [p[0] for p in parts]
    confidences = None if parts[0][1] is None else [p[1].float() for p in parts]
    sparse_confidences = None if parts[0][2] is None else [p[2] for p in parts]
    # Propagation in float32 under autocast: 32 chained steps amplify half-precision error.
    with torch.autocast(rgb.device.type, enabled=False):
        if sparse_confidences is None:
            # The schedule pools the full-resolution pair itself (today's mask blending).
            sparse_in, weight_in = (sparse * mask).float(), mask.float()
        else:
            sizes = [tuple(a.shape[-2:]) for a in affinities]
            sparse_in, masks = pool_to_sizes((sparse * mask).float(), mask.float(), sizes)
            weight_in = [c.float() * m for c, m in zip(sparse_confidences, masks)]
        scales = coarse_to_fine_propagate(
            initial.float(),
            [a.float() for a in affinities],
            confidences=confidences,
            sparse=sparse_in,
            sparse_weight=weight_in,
            iterations=iterations,
            dilations=dilations,
            center=center,
            backend=backend,
            return_all=True,
        )
    out = {"depth": scales[-1], "scales": scales, "initial": initial}
    if sparse_confidences is not None:
        out["sparse_confidence"] = sparse_confidences
    return out
