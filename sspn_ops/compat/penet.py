"""PENet (CSPN++) conventions on sspn_ops.

PENet's ``CSPNAccelerate.forward(kernel, input, input0)`` is one step in gather form over the
k*k window, centre included, with the centre tap reading ``input0`` (h0) instead of ``input``:
``out(p) = sum_{n != c} kernel_n(p) input(p + off_n) + kernel_c(p) input0(p)``, zero padding.
``CSPNGenerateAccelerate`` makes k*k weights whose k*k-1 outer ones are abs-sum normalised (no
epsilon) and whose centre is 1 minus their sum, channels ordered first half, centre, second
half. ``kernel_trans(kernel, weight)`` with the one-hot ``encoder(kernel_size)`` moves weights
a *source* pixel gives to its neighbours into the gather form the step reads.

A PENet loop ``for i in range(n): h = cspn(kernel, h, h0); h = (1-m)*h + m*s`` started from
``h = h0`` is one call of :func:`penet_propagate` (centre on h0, blend after each step).
"""

from __future__ import annotations

from typing import Optional

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..ops.dilated import dilated_propagate
from ..spec.contract import check_int, check_kernel_size
from .shapes import check_shape, check_sparse_pair, kernel_size_from_channels


def _check_same_size(kernel_size: int, dilation: int, padding: int, stride: int) -> None:
    if stride != 1:
        raise ValueError(f"stride must be 1 (PENet's CSPN keeps the image size), got {stride}")
    want = dilation * (kernel_size - 1) // 2
    if padding != want:
        raise ValueError(
            f"padding must be dilation*(kernel_size-1)//2 = {want} for kernel_size={kernel_size}, "
            f"dilation={dilation} (the output keeps the input size), got {padding}"
        )


class CSPNAccelerate(nn.Module):
    """Drop-in for PENet's ``CSPNAccelerate``: same constructor and ``forward(kernel, input, input0)``.

    kernel (B,k*k,H,W) in gather form; input, input0 (B,1,H,W). Returns (B,1,H,W).
    """

    def __init__(
        self, kernel_size: int, dilation: int = 1, padding: int = 1, stride: int = 1, backend: Optional[str] = None
    ):
        super().__init__()
        check_kernel_size(kernel_size)
        check_int("dilation", dilation, 1)
        _check_same_size(kernel_size, dilation, padding, stride)
        self.kernel_size, self.dilation, self.padding, self.stride = kernel_size, dilation, padding, stride
        self.backend = backend

    def forward(self, kernel: Tensor, input: Tensor, input0: Tensor) -> Tensor:
        # PENet's step unfolds a one-channel input and views input0 as (B,1,H*W): other shapes
        # fail there or, here, would broadcast.
        where = " (PENet's CSPNAccelerate.forward(kernel, input, input0))"
        check_shape("input", input, (None, 1, None, None), "(B,1,H,W)", where)
        B, _, H, W = input.shape
        kk = self.kernel_size * self.kernel_size
        check_shape("kernel", kernel, (B, kk, H, W), f"(B,k*k,H,W) with k = kernel_size = {self.kernel_size}", where)
        check_shape("input0", input0, (B, 1, H, W), "(B,1,H,W), input's shape", where)
        c = kk // 2
        # The centre tap reads input0, not input: propagate with the centre weight zeroed, then
        # add kernel_c * input0 (the step is linear in it).
        outer = torch.cat([kernel[:, :c], torch.zeros_like(kernel[:, c : c + 1]), kernel[:, c + 1 :]], dim=1)
        out = dilated_propagate(
            input, outer, kernel_size=self.kernel_size, dilation=self.dilation, iterations=1, backend=self.backend
        )
        return out + kernel[:, c : c + 1] * input0


def penet_propagate(
    kernel: Tensor,
    h0: Tensor,
    sparse: Optional[Tensor] = None,
    mask: Optional[Tensor] = None,
    *,
    iterations: int,
    dilation: int = 1,
    backend: Optional[str] = None,
) -> Tensor:
    """PENet's whole loop in one fused call: `iterations` steps of :class:`CSPNAccelerate` from
    h0 with input0 = h0, each followed by ``h = (1 - mask) h + mask sparse`` when given.

    kernel (B,k*k,H,W) gather form; h0, sparse, mask (B,1,H,W).
    """
    where = " (penet_propagate(kernel, h0, sparse, mask): PENet's loop)"
    k = kernel_size_from_channels("kernel", kernel, True, "(B,k*k,H,W)", where)
    B, _, H, W = kernel.shape
    check_shape("h0", h0, (B, 1, H, W), "(B,1,H,W), kernel's batch and size", where)
    check_sparse_pair(sparse, mask, (B, 1, H, W), "(B,1,H,W), h0's shape", where)
    return dilated_propagate(
        h0,
        kernel,
        kernel_size=k,
        dilation=dilation,
        iterations=iterations,
        center="initial",
        sparse=sparse,
        sparse_weight=mask,
        backend=backend,
    )


def convbn(
    in_channels: int, out_channels: int, kernel_size: int = 3, stride: int = 1, padding: int = 1
) -> nn.Sequential:
    """PENet's convbn: a bias-free convolution and a BatchNorm (parameter names ``0.*``, ``1.*``)."""
    return nn.Sequential(
        nn.Conv2d(in_channels, out_channels, kernel_size=kernel_size, stride=stride, padding=padding, bias=False),
        nn.BatchNorm2d(out_channels),
    )


class CSPNGenerateAccelerate(nn.Module):
    """Drop-in for PENet's ``CSPNGenerateAccelerate(in_channels, kernel_size)``: same parameter
    names (``generate.0.weight``, ``generate.1.*``), so PENet checkpoints load.

    forward(feature (B,in_channels,H,W)) -> (B,k*k,H,W): abs-sum normalised outer weights (no
    epsilon, as PENet), centre = 1 - their sum, ordered first half, centre, second half.
    """

    def __init__(self, in_channels: int, kernel_size: int):
        super().__init__()
        check_kernel_size(kernel_size)
        check_int("in_channels", in_channels, 1)
        self.in_channels, self.kernel_size = int(in_channels), int(kernel_size)
        self.generate = convbn(in_channels, kernel_size * kernel_size - 1, kernel_size=3, stride=1, padding=1)

    def forward(self, feature: Tensor) -> Tensor:
        check_shape(
            "feature",
            feature,
            (None, self.in_channels, None, None),
            f"(B,in_channels,H,W) with in_channels = {self.in_channels}",
            " (PENet's CSPNGenerateAccelerate.forward(feature))",
        )
        guide = self.generate(feature)
        guide = guide / guide.abs().sum(1, keepdim=True)
        mid = 1 - guide.sum(1, keepdim=True)
        half1, half2 = torch.chunk(guide, 2, dim=1)
        return torch.cat((half1, mid, half2), dim=1)


def encoder(kernel_size: int, device=None, dtype=torch.float32) -> Tensor:
    """PENet's one-hot (k*k, k*k, k, k) weight for :func:`kernel_trans`, on any device.

    Output channel k*k-1-j takes input channel j from spatial tap (k-1-j//k, k-1-j%k): the
    weight a source pixel gives its neighbour at offset off_j arrives at that neighbour as the
    weight for offset -off_j.
    """
    check_kernel_size(kernel_size)
    kk = kernel_size * kernel_size
    w = torch.zeros(kk, kk, kernel_size, kernel_size, device=device, dtype=dtype)
    j = torch.arange(kk)
    w[kk - 1 - j, j, kernel_size - 1 - j // kernel_size, kernel_size - 1 - j % kernel_size] = 1
    return w


def kernel_trans(kernel: Tensor, weight: Tensor) -> Tensor:
    """PENet's ``kernel_trans``: source-pixel weights (B,k*k,H,W) to gather form, zero outside.

    weight: the one-hot (k*k, k*k, k, k) of :func:`encoder`."""
    where = " (PENet's kernel_trans(kernel, weight))"
    k = kernel_size_from_channels("kernel", kernel, True, "(B,k*k,H,W)", where)
    check_shape("weight", weight, (k * k, k * k, k, k), f"(k*k,k*k,k,k), encoder({k})'s", where)
    return F.conv2d(kernel, weight.to(kernel), stride=1, padding=(k - 1) // 2)
