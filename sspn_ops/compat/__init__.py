"""Thin adapters that put sspn_ops under other SPN codebases' interfaces.

- ``sspn_ops.compat.penet``: PENet / CSPN++ (``CSPNAccelerate``, ``CSPNGenerateAccelerate``,
  ``kernel_trans`` and its one-hot encoder), device-agnostic.
- ``sspn_ops.compat.cspn``: the original CSPN's scatter-form guidance (``scatter_to_gather``,
  ``cspn_propagate``).
- ``sspn_ops.compat.bpnet``: BP-Net-style abs-sum normalisation with its 1e-6.

NLSPN and CompletionFormer adapters need ``deformable_propagate`` (issue 4) and are not here yet.
"""
from . import bpnet, cspn, penet

__all__ = ["bpnet", "cspn", "penet"]
