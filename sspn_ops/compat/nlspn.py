"""NLSPN (Park et al., ECCV 2020) and CompletionFormer propagation on sspn_ops.

``NLSPNPropagation`` reproduces NLSPN's ``NLSPN`` module (src/model/nlspnmodel.py): the same
constructor options, ``forward(feat_init, guidance, confidence, feat_fix, rgb)`` returning
``(y, list_feat, offset, aff, aff_const)``, and the same parameter and buffer names
(``conv_offset_aff.*``, ``aff_scale_const``, ``w``, ``b``, ``w_conf``) so an NLSPN checkpoint
loads with ``strict=True``. Upstream behaviour, quirks included:

- without ``legacy`` the confidence of neighbour n is sampled at p + Δp_n (the window position
  is not added); with ``legacy`` the position is added in place on a detached view of the
  offsets, which also shifts the offsets the propagation then uses;
- ``preserve_input`` replaces the pixels where ``feat_fix > 0`` before every step;
- affinities: AS/ASS/TC/TGASS, TGASS as ``tanh(a) / (aff_scale_const + 1e-8)``, the abs-sum
  plus 1e-4 clamped to at least 1 (ASS, TGASS), the reference (centre) weight 1 - sum.

``conf_mode="corrected"`` samples the confidence at p + p_n + Δp_n and leaves the offsets
alone. ``completionformer()`` gives CompletionFormer's flavour: ``tanh(a / 100)``, 6 steps, no
preserve_input. Propagation runs through :func:`sspn_ops.deformable_propagate` (fused on the
CPU, the reference elsewhere for now).
"""

from __future__ import annotations

from typing import Optional

import torch
from torch import Tensor, nn

from ..ops.deformable import deformable_propagate
from ..spec.contract import check_choice, check_int, check_kernel_size
from ..spec.reference import bilinear_zero

AFFINITIES = ("AS", "ASS", "TC", "TGASS")


class NLSPNPropagation(nn.Module):
    """Drop-in for NLSPN's propagation module.

    Args mirror NLSPN's: ch_g guidance channels, ch_f feature channels (1), k_g guidance conv
    kernel, k_f propagation kernel; prop_time steps; affinity mode and gamma; conf_prop;
    preserve_input; legacy. conf_mode: "upstream" (NLSPN's behaviour) or "corrected".
    """

    def __init__(
        self,
        ch_g: int,
        ch_f: int = 1,
        k_g: int = 3,
        k_f: int = 3,
        *,
        prop_time: int = 18,
        affinity: str = "TGASS",
        affinity_gamma: float = 0.5,
        conf_prop: bool = True,
        preserve_input: bool = True,
        legacy: bool = False,
        conf_mode: str = "upstream",
        tanh_divisor: float = 1.0,
        backend: Optional[str] = None,
    ):
        super().__init__()
        check_kernel_size(k_g)
        check_kernel_size(k_f)
        check_int("prop_time", prop_time, 0)
        check_choice("affinity", affinity, AFFINITIES)
        check_choice("conf_mode", conf_mode, ("upstream", "corrected"))
        self.ch_g, self.ch_f, self.k_g, self.k_f = ch_g, ch_f, k_g, k_f
        self.prop_time, self.affinity, self.affinity_gamma = prop_time, affinity, affinity_gamma
        self.conf_prop, self.preserve_input, self.legacy, self.conf_mode = conf_prop, preserve_input, legacy, conf_mode
        self.backend, self.tanh_divisor = backend, tanh_divisor
        self.num = k_f * k_f - 1
        self.idx_ref = self.num // 2
        self.conv_offset_aff = nn.Conv2d(
            ch_g, 3 * self.num, kernel_size=k_g, stride=1, padding=(k_g - 1) // 2, bias=True
        )
        self.conv_offset_aff.weight.data.zero_()
        self.conv_offset_aff.bias.data.zero_()
        if affinity == "TC":
            self.aff_scale_const = nn.Parameter(self.num * torch.ones(1), requires_grad=False)
        elif affinity == "TGASS":
            self.aff_scale_const = nn.Parameter(affinity_gamma * self.num * torch.ones(1))
        else:
            self.aff_scale_const = nn.Parameter(torch.ones(1), requires_grad=False)
        # NLSPN's dummy deformable-convolution parameters, kept for checkpoint compatibility.
        self.w = nn.Parameter(torch.ones((ch_f, 1, k_f, k_f)), requires_grad=False)
        self.b = nn.Parameter(torch.zeros(ch_f), requires_grad=False)
        self.w_conf = nn.Parameter(torch.ones((1, 1, 1, 1)), requires_grad=False)

    def _offset_affinity(self, guidance: Tensor, confidence: Optional[Tensor]) -> tuple[Tensor, Tensor]:
        B, _, H, W = guidance.shape
        k = self.k_f
        o1, o2, aff = torch.chunk(self.conv_offset_aff(guidance), 3, dim=1)
        offset = torch.cat((o1, o2), dim=1).view(B, self.num, 2, H, W)
        parts = list(torch.chunk(offset, self.num, dim=1))
        parts.insert(self.idx_ref, torch.zeros((B, 1, 2, H, W), dtype=offset.dtype, device=offset.device))
        offset = torch.cat(parts, dim=1).view(B, -1, H, W)
        if self.affinity == "TC":
            aff = torch.tanh(aff / self.tanh_divisor) / self.aff_scale_const
        elif self.affinity == "TGASS":
            aff = torch.tanh(aff / self.tanh_divisor) / (self.aff_scale_const + 1e-8)
        if self.conf_prop and confidence is not None:
            rows = torch.arange(H, device=guidance.device, dtype=guidance.dtype).view(1, H, 1).expand(B, H, W)
            cols = torch.arange(W, device=guidance.device, dtype=guidance.dtype).view(1, 1, W).expand(B, H, W)
            each = torch.chunk(offset, self.num + 1, dim=1)
            confs = []
            for idx in range(self.num + 1):
                hh, ww = idx // k, idx % k
                if hh == (k - 1) // 2 and ww == (k - 1) // 2:
                    continue
                off = each[idx].detach()
                if self.conf_mode == "corrected":
                    dy, dx = off[:, 0] + hh - (k - 1) / 2, off[:, 1] + ww - (k - 1) / 2
                else:
                    if self.legacy:
                        # Upstream's in-place update of a detached view: it also moves `offset`.
                        off[:, 0] += hh - (k - 1) / 2
                        off[:, 1] += ww - (k - 1) / 2
                    dy, dx = off[:, 0], off[:, 1]
                confs.append(bilinear_zero(confidence, rows + dy, cols + dx))
            aff = aff * torch.cat(confs, dim=1)
        total = aff.abs().sum(1, keepdim=True) + 1e-4
        if self.affinity in ("ASS", "TGASS"):
            total = torch.where(total < 1.0, torch.ones_like(total), total)
        if self.affinity in ("AS", "ASS", "TGASS"):
            aff = aff / total
        ref = 1.0 - aff.sum(1, keepdim=True)
        parts = list(torch.chunk(aff, self.num, dim=1))
        parts.insert(self.idx_ref, ref)
        return offset, torch.cat(parts, dim=1)

    def forward(
        self,
        feat_init: Tensor,
        guidance: Tensor,
        confidence: Optional[Tensor] = None,
        feat_fix: Optional[Tensor] = None,
        rgb: Optional[Tensor] = None,
    ):
        """Returns (y, list_feat, offset, aff, aff_const) as NLSPN does."""
        if self.conf_prop and confidence is None:
            raise ValueError("confidence is required when conf_prop=True")
        offset, aff = self._offset_affinity(guidance, confidence if self.conf_prop else None)
        mask = None
        if self.preserve_input:
            if feat_fix is None or feat_fix.shape != feat_init.shape:
                raise ValueError(
                    f"feat_fix must have feat_init's shape {tuple(feat_init.shape)} when preserve_input=True, "
                    f"got {None if feat_fix is None else tuple(feat_fix.shape)}"
                )
            mask = ((feat_fix > 0.0).sum(1, keepdim=True) > 0).to(feat_fix.dtype).detach()
        feat = feat_init
        steps = []
        for _ in range(self.prop_time):
            feat = deformable_propagate(
                feat,
                aff,
                offset,
                kernel_size=self.k_f,
                iterations=1,
                sparse=feat_fix if mask is not None else None,
                sparse_weight=mask,
                inject="before",
                backend=self.backend,
            )
            steps.append(feat)
        return feat, steps, offset, aff, self.aff_scale_const.data


def completionformer(
    ch_g: int, ch_f: int = 1, k_g: int = 3, k_f: int = 3, *, prop_time: int = 6, preserve_input: bool = False, **kwargs
) -> NLSPNPropagation:
    """CompletionFormer's flavour of NLSPN propagation: ``tanh(a / 100)``, 6 steps, no preserve_input."""
    return NLSPNPropagation(
        ch_g, ch_f, k_g, k_f, prop_time=prop_time, preserve_input=preserve_input, tanh_divisor=100.0, **kwargs
    )
