"""Thin adapters that put sspn_ops under other SPN codebases' interfaces.

- ``sspn_ops.compat.penet``: PENet / CSPN++ (``CSPNAccelerate``, ``CSPNGenerateAccelerate``,
  ``kernel_trans`` and its one-hot encoder), device-agnostic.
- ``sspn_ops.compat.cspn``: the original CSPN's scatter-form guidance (``scatter_to_gather``,
  ``cspn_propagate``).
- ``sspn_ops.compat.bpnet``: BP-Net-style abs-sum normalisation with its 1e-6.
- ``sspn_ops.compat.nlspn``: NLSPN's propagation module (``NLSPNPropagation``, checkpoint
  compatible) and CompletionFormer's flavour, on ``deformable_propagate``.
"""

from . import bpnet, cspn, nlspn, penet

__all__ = ["bpnet", "cspn", "nlspn", "penet"]
