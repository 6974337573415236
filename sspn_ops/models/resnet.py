"""A ResNet34 encoder whose parameter names match torchvision's ``resnet34``.

Written here (no torchvision dependency), with the same module tree: ``conv1``, ``bn1``,
``layer1`` .. ``layer4`` of ``BasicBlock`` (``conv1``, ``bn1``, ``conv2``, ``bn2``, and
``downsample.0`` / ``downsample.1`` where the shape changes). The classifier (``fc``) is left
out. :func:`load_torchvision_resnet34` loads an ImageNet state dict into it; the first
convolution takes RGB + sparse depth (+ normals), so its RGB slice gets the ImageNet weights
and the extra input channels start at zero.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import Tensor, nn

from ..spec.contract import check_int

#: Blocks per stage of ResNet34 and their output channels.
RESNET34_LAYERS = (3, 4, 6, 3)
RESNET34_CHANNELS = (64, 128, 256, 512)


class BasicBlock(nn.Module):
    """Two 3x3 convolutions with a residual connection (torchvision's BasicBlock)."""

    expansion = 1

    def __init__(self, inplanes: int, planes: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(inplanes, planes, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(planes, planes, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.downsample = None
        if stride != 1 or inplanes != planes:
            self.downsample = nn.Sequential(nn.Conv2d(inplanes, planes, 1, stride, bias=False), nn.BatchNorm2d(planes))

    def forward(self, x: Tensor) -> Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class ResNet34Encoder(nn.Module):
    """ResNet34 without the classifier; ``forward`` returns the features of every stride.

    Args:
        in_channels: input channels of ``conv1`` (4: RGB + sparse depth; 7 with normals).

    ``forward(x)`` with x (B,in_channels,H,W) returns ``[f2, f4, f8, f16, f32]``: f2 (B,64,H/2,W/2)
    after conv1/bn1/relu, f4 (B,64,H/4,W/4) after maxpool and layer1, f8 (B,128), f16 (B,256),
    f32 (B,512) after layer2..4 (sizes rounded up, as strided convolutions do).
    """

    def __init__(self, in_channels: int = 4):
        super().__init__()
        check_int("in_channels", in_channels, 1)
        self.in_channels = in_channels
        self.conv1 = nn.Conv2d(in_channels, 64, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        inplanes = 64
        for i, (blocks, planes) in enumerate(zip(RESNET34_LAYERS, RESNET34_CHANNELS)):
            stride = 1 if i == 0 else 2
            layer = [BasicBlock(inplanes, planes, stride)] + [BasicBlock(planes, planes) for _ in range(blocks - 1)]
            setattr(self, f"layer{i + 1}", nn.Sequential(*layer))
            inplanes = planes
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def forward(self, x: Tensor) -> list[Tensor]:
        f2 = self.relu(self.bn1(self.conv1(x)))
        f4 = self.layer1(self.maxpool(f2))
        f8 = self.layer2(f4)
        f16 = self.layer3(f8)
        f32 = self.layer4(f16)
        return [f2, f4, f8, f16, f32]


def load_torchvision_resnet34(encoder: ResNet34Encoder, state_dict: Mapping[str, Tensor]) -> list[str]:
    """Loads torchvision ``resnet34`` weights (e.g. ImageNet) into ``encoder``.

    ``fc.*`` is ignored. ``conv1.weight`` (64,3,7,7) fills the first three input channels of
    the encoder's (64,in_channels,7,7) weight; the extra channels (sparse depth, normals) are
    zeroed, so that at the start the network sees the image as the pretrained one did.

    Returns the names of the encoder's parameters and buffers that were *not* in ``state_dict``.
    """
    own = encoder.state_dict()
    loaded = {}
    for name, value in state_dict.items():
        if name.startswith("fc."):
            continue
        if name not in own:
            raise KeyError(f"state_dict has {name!r}, which is not a torchvision resnet34 encoder parameter")
        if name == "conv1.weight" and value.shape[1] != own[name].shape[1]:
            if value.shape[1] > own[name].shape[1]:
                raise ValueError(
                    f"conv1.weight has {value.shape[1]} input channels, the encoder only {own[name].shape[1]}"
                )
            w = torch.zeros_like(own[name])
            w[:, : value.shape[1]] = value
            value = w
        if value.shape != own[name].shape:
            raise ValueError(f"{name}: state_dict has shape {tuple(value.shape)}, expected {tuple(own[name].shape)}")
        loaded[name] = value
    encoder.load_state_dict(loaded, strict=False)
    return [n for n in own if n not in loaded]
