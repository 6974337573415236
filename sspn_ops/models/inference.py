"""Inference-only rewrites of a trained model: batch norm folded into the convolution before it.

In eval mode a BatchNorm2d is an affine map per channel, so it can be merged into the weights
and bias of the convolution that feeds it; the model then skips one full read and write of
every normalised feature map (46 of them in the U-Net, the largest at full resolution).
"""

from __future__ import annotations

import copy

from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

from .resnet import BasicBlock, ResNet34Encoder

# Modules whose forward applies bnN right after convN (checked by reading them, not assumed of
# any module that happens to have both names: a pre-activation block would break the rule).
_CONV_THEN_BN = (BasicBlock, ResNet34Encoder)


def _fold_pair(parent: nn.Module, conv_name: str, bn_name: str) -> None:
    conv, bn = getattr(parent, conv_name), getattr(parent, bn_name)
    if (
        isinstance(conv, nn.Conv2d)
        and isinstance(bn, nn.BatchNorm2d)
        and bn.track_running_stats
        and conv.out_channels == bn.num_features
    ):
        setattr(parent, conv_name, fuse_conv_bn_eval(conv, bn))
        setattr(parent, bn_name, nn.Identity())


def fold_batchnorm(model: nn.Module) -> nn.Module:
    """A copy of ``model`` in eval mode with every BatchNorm2d folded into its convolution.

    Folded pairs: consecutive ``Conv2d, BatchNorm2d`` in an ``nn.Sequential``, and ``convN`` /
    ``bnN`` of this package's ResNet blocks and stem, whose forward applies ``bnN`` right after
    ``convN``. Other batch norms are left as they are. The copy computes the eval-mode model's outputs up to float
    rounding (tests/test_models.py); it is for inference only: training it would no longer
    normalise. ``model`` itself is not changed.

    Returns:
        the folded copy, in eval mode, on the model's device.
    """
    if not isinstance(model, nn.Module):
        raise TypeError(f"model must be a torch.nn.Module, got {type(model).__name__}")
    folded = copy.deepcopy(model).eval()
    for module in list(folded.modules()):
        if isinstance(module, nn.Sequential):
            names = list(module._modules)
            for a, b in zip(names, names[1:]):
                _fold_pair(module, a, b)
        for name in list(module._modules) if isinstance(module, _CONV_THEN_BN) else ():
            if name.startswith("conv") and name[4:].isdigit() and f"bn{name[4:]}" in module._modules:
                _fold_pair(module, name, f"bn{name[4:]}")
    return folded
