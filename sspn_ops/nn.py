"""The public path of the nn.Module wrappers of the ops (they live in ops/nn.py), so that
``from sspn_ops.nn import DilatedPropagation`` keeps working."""

from .ops.nn import CoarseToFinePropagation, DilatedPropagation

__all__ = ["CoarseToFinePropagation", "DilatedPropagation"]
