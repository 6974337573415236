"""sspn_ops: fast, exact, differentiable dilated spatial propagation for depth completion.

    from sspn_ops import dilated_propagate
    out = dilated_propagate(depth, affinity, dilation=2, iterations=8, confidence=conf)

Importing this package loads the compiled CPU extension if it is built and compiles nothing.
"""
from . import nn, reference
from .affinity import normalize_affinity
from .backends import available_backends
from .deformable import deformable_propagate
from .propagate import dilated_propagate
from .schedule import coarse_to_fine_propagate, pool_sparse

__version__ = "0.1.0"

__all__ = [
    "available_backends",
    "coarse_to_fine_propagate",
    "deformable_propagate",
    "dilated_propagate",
    "nn",
    "normalize_affinity",
    "pool_sparse",
    "reference",
]
