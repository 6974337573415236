"""The shared backbone of SSPN, CSPN and NLSPN: a ResNet34 U-Net.

Encoder: :class:`~sspn_ops.models.resnet.ResNet34Encoder` on RGB + sparse depth (+ surface
normals). Decoder: from stride 32 up to full resolution, at each scale a bilinear upsampling to
the skip's size, concatenation with the skip (the encoder feature of that stride; the network
input at full resolution) and two 3x3 convolutions with batch norm and ReLU.
"""

from __future__ import annotations

from typing import Optional, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..spec.contract import check_int
from .resnet import RESNET34_CHANNELS, ResNet34Encoder

#: Decoder channels at strides 16, 8, 4, 2, 1. Chosen so that the three models land on the
#: paper's parameter counts (27.04 M / 26.85 M / 26.88 M); tests/test_models.py checks them.
DECODER_CHANNELS = (384, 192, 96, 64, 32)
DECODER_STRIDES = (16, 8, 4, 2, 1)
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def conv_bn_relu(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, 1, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class DecoderStage(nn.Module):
    """Upsample to the skip's size, concatenate, two conv-BN-ReLU."""

    def __init__(self, cin: int, cskip: int, cout: int):
        super().__init__()
        self.conv1 = conv_bn_relu(cin + cskip, cout)
        self.conv2 = conv_bn_relu(cout, cout)

    def forward(self, x: Tensor, skip: Tensor) -> Tensor:
        x = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=False)
        return self.conv2(self.conv1(torch.cat([x, skip], 1)))


def head(cin: int, cout: int) -> nn.Conv2d:
    """A 3x3 output convolution, started small so that propagation begins near identity."""
    conv = nn.Conv2d(cin, cout, 3, 1, 1)
    nn.init.normal_(conv.weight, std=1e-3)
    nn.init.zeros_(conv.bias)
    return conv


class UNet(nn.Module):
    """ResNet34 encoder + two-convolution-per-scale decoder.

    Args:
        normals: the input also has surface normals (3 channels), so ``conv1`` takes 7 channels
            instead of 4.
        max_depth: metres; the sparse depth is divided by it before entering the network.
        decoder_channels: channels at strides 16, 8, 4, 2, 1.

    ``forward(rgb, sparse, normals=None)``: rgb (B,3,H,W) in [0, 1], sparse (B,1,H,W) metres
    (0 = no sample), normals (B,3,H,W) unit vectors. Returns a dict stride -> decoder feature
    (B,C_s,ceil(H/s),ceil(W/s)) for s in 16, 8, 4, 2, 1.
    """

    def __init__(
        self, *, normals: bool = False, max_depth: float = 10.0, decoder_channels: Sequence[int] = DECODER_CHANNELS
    ):
        super().__init__()
        if not (isinstance(max_depth, (int, float)) and max_depth > 0):
            raise ValueError(f"max_depth must be a positive number of metres, got {max_depth!r}")
        if len(decoder_channels) != len(DECODER_STRIDES):
            raise ValueError(
                f"decoder_channels must have {len(DECODER_STRIDES)} entries (strides 16..1), "
                f"got {list(decoder_channels)}"
            )
        for c in decoder_channels:
            check_int("decoder_channels", c, 1)
        self.use_normals = bool(normals)
        self.max_depth = float(max_depth)
        self.in_channels = 7 if normals else 4
        self.decoder_channels = tuple(decoder_channels)
        self.encoder = ResNet34Encoder(self.in_channels)
        skips = (RESNET34_CHANNELS[2], RESNET34_CHANNELS[1], RESNET34_CHANNELS[0], 64, self.in_channels)
        cin = RESNET34_CHANNELS[3]
        stages = []
        for cskip, cout in zip(skips, decoder_channels):
            stages.append(DecoderStage(cin, cskip, cout))
            cin = cout
        self.decoder = nn.ModuleList(stages)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def channels(self, stride: int) -> int:
        return self.decoder_channels[DECODER_STRIDES.index(stride)]

    def forward(self, rgb: Tensor, sparse: Tensor, normals: Optional[Tensor] = None) -> dict[int, Tensor]:
        if rgb.dim() != 4 or rgb.shape[1] != 3:
            raise ValueError(f"rgb must be (B,3,H,W), got shape {tuple(rgb.shape)}")
        if sparse.shape != (rgb.shape[0], 1, *rgb.shape[2:]):
            raise ValueError(
                f"sparse must be (B,1,H,W) = {(rgb.shape[0], 1, *rgb.shape[2:])}, got {tuple(sparse.shape)}"
            )
        if self.use_normals and (normals is None or normals.shape != rgb.shape):
            raise ValueError(
                f"this model was built with normals=True: normals must be (B,3,H,W) = {tuple(rgb.shape)}, "
                f"got {None if normals is None else tuple(normals.shape)}"
            )
        if not self.use_normals and normals is not None:
            raise ValueError("normals given, but the model was built with normals=False")
        parts = [(rgb - self.mean) / self.std, sparse / self.max_depth]
        if normals is not None:
            parts.append(normals)
        x = torch.cat(parts, 1)
        f2, f4, f8, f16, f32 = self.encoder(x)
        feats = {}
        y = f32
        for stride, stage, skip in zip(DECODER_STRIDES, self.decoder, (f16, f8, f4, f2, x)):
            y = stage(y, skip)
            feats[stride] = y
        return feats
