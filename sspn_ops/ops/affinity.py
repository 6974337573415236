"""Turning raw network outputs into affinities (kept out of the op on purpose)."""

from __future__ import annotations

from typing import Optional, Union

import torch
from torch import Tensor

from ..spec.contract import check_choice

METHODS = ("tgass", "abs", "softmax")


def normalize_affinity(
    raw: Tensor,
    method: str = "tgass",
    *,
    gamma: Optional[Union[float, Tensor]] = None,
    eps: Optional[float] = None,
) -> Tensor:
    """Normalises raw guidance (B,K,H,W) into affinities along the channel dimension.

    - ``"tgass"`` (NLSPN): ``a = tanh(raw) / gamma``, then divided by
      ``max(sum|a| + eps, 1)``, so that ``sum|a| <= 1`` and propagation cannot blow up.
      ``gamma`` defaults to NLSPN's ``0.5 * K``; ``eps`` to NLSPN's 1e-4.
    - ``"abs"`` (CSPN, PENet, BP-Net): ``raw / (sum|raw| + eps)``; ``eps`` defaults to 0
      (CSPN, PENet; BP-Net uses 1e-6).
    - ``"softmax"``: softmax over the K channels (``eps`` and ``gamma`` unused).

    Returns a tensor of raw's shape and dtype.
    """
    check_choice("method", method, METHODS)
    if not isinstance(raw, Tensor):
        raise TypeError(f"raw must be a torch.Tensor, got {type(raw).__name__}")
    if raw.dim() != 4:
        raise ValueError(f"raw must be 4-D (B,K,H,W), got shape {tuple(raw.shape)}")
    if method == "softmax":
        return torch.softmax(raw, dim=1)
    if method == "abs":
        return raw / (raw.abs().sum(1, keepdim=True) + (0.0 if eps is None else eps))
    g = 0.5 * raw.shape[1] if gamma is None else gamma
    if not isinstance(g, Tensor) and g <= 0:
        raise ValueError(f"gamma must be > 0, got {g}")
    a = torch.tanh(raw) / g
    total = a.abs().sum(1, keepdim=True) + (1e-4 if eps is None else eps)
    return a / torch.clamp(total, min=1.0)
