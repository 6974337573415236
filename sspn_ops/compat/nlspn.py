"""NLSPN (Park et al., ECCV 2020) and CompletionFormer propagation on sspn_ops.

``NLSPNPropagation`` reproduces NLSPN's ``NLSPN`` module (src/model/nlspnmodel.py): its
constructor ``NLSPN(args, ch_g, ch_f, k_g, k_f)`` (and the same options as keywords),
``forward(feat_init, guidance, confidence, feat_fix, rgb)`` returning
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
CPU, Warp on CUDA). How to port: docs/porting.md, "NLSPN, CompletionFormer".
"""

from __future__ import annotations

from typing import Any, Optional

import torch
from torch import Tensor, nn

from ..ops.deformable import deformable_propagate
from ..spec.contract import check_choice, check_int, check_kernel_size, is_int, is_real
from ..spec.reference import bilinear_zero
from .shapes import check_shape

AFFINITIES = ("AS", "ASS", "TC", "TGASS")


# What upstream's NLSPN reads from its argparse Namespace (NLSPN_ECCV20, src/config.py), and
# when: affinity_gamma only for TGASS, legacy only with conf_prop.
UPSTREAM_FIELDS = ("prop_time", "affinity", "affinity_gamma", "conf_prop", "preserve_input", "legacy")
# The keyword form's defaults (NLSPN's published configuration).
DEFAULTS = dict(prop_time=18, affinity="TGASS", affinity_gamma=0.5, conf_prop=True, preserve_input=True, legacy=False)
SIZES = ("ch_g", "ch_f", "k_g", "k_f")


def _upstream_form(positional: tuple) -> bool:
    """Whether a call is NLSPN's own NLSPN(args, ch_g, ch_f, k_g, k_f): its first argument is
    the options Namespace, not a channel count."""
    return bool(positional) and not is_int(positional[0])


def _resolve(positional: tuple, sizes: dict, options: dict) -> tuple[object, dict, dict]:
    """(args or None, the four sizes, the six options) of either constructor form; explicit
    keywords win over args' fields."""
    args = None
    if _upstream_form(positional):
        args, positional = positional[0], positional[1:]
    form = "NLSPN(args, ch_g, ch_f, k_g, k_f)" if args is not None else "NLSPNPropagation(ch_g, ch_f, k_g, k_f)"
    if len(positional) > 4:
        raise TypeError(
            f"{form} takes at most 4 sizes after {'args' if args is not None else 'self'}, got {positional}"
        )
    sizes = dict(sizes)
    for name, value in zip(SIZES, positional):
        if sizes[name] is not None:
            raise TypeError(f"{form} got two values for {name}: {value!r} by position and {sizes[name]!r} by keyword")
        sizes[name] = value
    if args is not None:
        missing = [n for n in SIZES if sizes[n] is None]
        if missing:
            raise TypeError(f"{form} needs all four sizes, as upstream's does; missing {', '.join(missing)}")
    else:
        if sizes["ch_g"] is None:
            raise TypeError(f"{form} needs ch_g, the guidance channels")
        sizes = {n: (d if sizes[n] is None else sizes[n]) for n, d in zip(SIZES, (None, 1, 3, 3))}
    for name in SIZES:
        check_int(name, sizes[name], 1)
    opts = {n: v for n, v in options.items() if v is not None}
    for name in UPSTREAM_FIELDS:
        if name in opts:
            continue
        if args is None:
            opts[name] = DEFAULTS[name]
            continue
        needed = (name != "affinity_gamma" or opts.get("affinity", getattr(args, "affinity", None)) == "TGASS") and (
            name != "legacy" or bool(opts.get("conf_prop", getattr(args, "conf_prop", False)))
        )
        if hasattr(args, name):
            opts[name] = getattr(args, name)
        elif needed:
            raise TypeError(
                f"args ({type(args).__name__}) has no field {name!r}, which NLSPN reads (args.prop_time, "
                f"args.affinity, args.affinity_gamma for TGASS, args.conf_prop, args.preserve_input, args.legacy "
                f"with conf_prop): add it to args, or pass {name}=... as a keyword"
            )
        else:
            opts[name] = DEFAULTS[name]  # not read by upstream in this configuration
    return args, sizes, opts


class NLSPNPropagation(nn.Module):
    """Drop-in for NLSPN's propagation module, constructed either way:

    - ``NLSPNPropagation(args, ch_g, ch_f, k_g, k_f)``: upstream's own constructor
      (``NLSPN(args, ch_g, ch_f, k_g, k_f)``), ``args`` NLSPN's argparse Namespace (or any
      object with its fields ``prop_time``, ``affinity``, ``affinity_gamma``, ``conf_prop``,
      ``preserve_input``, ``legacy``), so ``from sspn_ops.compat.nlspn import
      NLSPNPropagation as NLSPN`` is the whole port; a keyword given besides overrides the
      field of ``args``;
    - ``NLSPNPropagation(ch_g, ch_f=1, k_g=3, k_f=3, *, prop_time=18, affinity="TGASS",
      affinity_gamma=0.5, conf_prop=True, preserve_input=True, legacy=False)``.

    ch_g guidance channels, ch_f feature channels (1), k_g guidance conv kernel, k_f
    propagation kernel; prop_time steps; affinity mode and gamma; conf_prop; preserve_input;
    legacy. conf_mode: "upstream" (NLSPN's behaviour) or "corrected". tanh_divisor: 100 for
    CompletionFormer. backend: as :func:`sspn_ops.deformable_propagate`'s.
    """

    def __init__(
        self,
        *positional: Any,
        ch_g: Optional[int] = None,
        ch_f: Optional[int] = None,
        k_g: Optional[int] = None,
        k_f: Optional[int] = None,
        prop_time: Optional[int] = None,
        affinity: Optional[str] = None,
        affinity_gamma: Optional[float] = None,
        conf_prop: Optional[bool] = None,
        preserve_input: Optional[bool] = None,
        legacy: Optional[bool] = None,
        conf_mode: str = "upstream",
        tanh_divisor: float = 1.0,
        backend: Optional[str] = None,
    ):
        super().__init__()
        args, sizes, opts = _resolve(
            positional,
            dict(ch_g=ch_g, ch_f=ch_f, k_g=k_g, k_f=k_f),
            dict(
                prop_time=prop_time,
                affinity=affinity,
                affinity_gamma=affinity_gamma,
                conf_prop=conf_prop,
                preserve_input=preserve_input,
                legacy=legacy,
            ),
        )
        ch_g, ch_f, k_g, k_f = (int(sizes[n]) for n in SIZES)
        check_kernel_size(k_g)
        check_kernel_size(k_f)
        check_int("prop_time", opts["prop_time"], 0)
        check_choice("affinity", opts["affinity"], AFFINITIES)
        check_choice("conf_mode", conf_mode, ("upstream", "corrected"))
        affinity, affinity_gamma = opts["affinity"], opts["affinity_gamma"]
        if affinity == "TGASS" and not is_real(affinity_gamma):
            raise TypeError(f"affinity_gamma must be a real number, got {affinity_gamma!r}")
        self.args = args  # upstream keeps its Namespace as self.args
        self.ch_g, self.ch_f, self.k_g, self.k_f = ch_g, ch_f, k_g, k_f
        self.prop_time, self.affinity, self.affinity_gamma = int(opts["prop_time"]), affinity, affinity_gamma
        self.conf_prop, self.preserve_input = bool(opts["conf_prop"]), bool(opts["preserve_input"])
        self.legacy, self.conf_mode = bool(opts["legacy"]), conf_mode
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
        """Returns (y, list_feat, offset, aff, aff_const) as NLSPN does.

        feat_init (B,ch_f,H,W); guidance (B,ch_g,H,W); confidence (B,1,H,W), needed with
        conf_prop; feat_fix (B,ch_f,H,W), needed with preserve_input; rgb unused (as upstream)."""
        where = " (NLSPN's forward(feat_init, guidance, confidence, feat_fix))"
        check_shape("guidance", guidance, (None, self.ch_g, None, None), f"(B,ch_g,H,W) with ch_g = {self.ch_g}", where)
        B, _, H, W = guidance.shape
        check_shape(
            "feat_init",
            feat_init,
            (B, self.ch_f, H, W),
            f"(B,ch_f,H,W) with ch_f = {self.ch_f}, guidance's B, H, W",
            where,
        )
        if self.conf_prop:
            if confidence is None:
                raise ValueError("confidence is required when conf_prop=True")
            check_shape("confidence", confidence, (B, 1, H, W), "(B,1,H,W), guidance's B, H, W", where)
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


def completionformer(*positional: Any, **kwargs: Any) -> NLSPNPropagation:
    """CompletionFormer's flavour of NLSPN propagation: ``tanh(a / 100)``; in the keyword form
    6 steps and no preserve_input by default. Takes both forms of :class:`NLSPNPropagation`
    (CompletionFormer's own ``NLSPN(args, ch_g, ch_f, k_g, k_f)``, whose args say the rest)."""
    if not _upstream_form(positional):
        kwargs.setdefault("prop_time", 6)
        kwargs.setdefault("preserve_input", False)
    return NLSPNPropagation(*positional, tanh_divisor=100.0, **kwargs)
