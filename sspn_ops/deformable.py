"""``deformable_propagate``: NLSPN-style propagation at learned offsets.

Backends: ``cpu`` (csrc/deformable.cpp), ``warp`` (deformable_warp.py: CUDA, and Warp's CPU
device for tests) and ``reference``.
"""
from __future__ import annotations

from typing import Optional

from torch import Tensor

from . import cpu_backend, deformable_cpu, reference, warp_backend
from .backends import BACKENDS
from .contract import check_deformable_args

IMPLEMENTED = ("cpu", "warp", "reference")


def deformable_propagate(
    x: Tensor,
    affinity: Tensor,
    offset: Tensor,
    *,
    kernel_size: int = 3,
    dilation: int = 1,
    iterations: int = 1,
    sparse: Optional[Tensor] = None,
    sparse_weight: Optional[Tensor] = None,
    inject: str = "before",
    backend: Optional[str] = None,
) -> Tensor:
    """Propagation at learned offsets, as NLSPN's deformable-convolution step.

    Args:
        x: (B,C,H,W) initial state.
        affinity: (B,k*k,H,W) weight of each window position, centre included.
        offset: (B,2*k*k,H,W) learned (dy, dx) per window position, row-major (DCN layout);
            samples are bilinear and a corner outside the image contributes 0 (DCN's rule).
        kernel_size, dilation, iterations: as dilated_propagate.
        sparse, sparse_weight: (B,C,H,W), (B,1,H,W) or both None; blended "before" each step
            (NLSPN's preserve_input, not after the last) or "after" each step.
        backend: None (``cpu`` for CPU tensors when the extension is built, ``warp`` for CUDA
            tensors when warp-lang is installed, else the reference), "cpu", "warp" or
            "reference".

    Returns:
        (B,C,H,W), differentiable in x, affinity, offset, sparse and sparse_weight. The
        ``warp`` backward adds the state gradient with float atomics, as DCN's does, so reruns
        may differ in the last bits; under ``torch.use_deterministic_algorithms(True)`` it runs
        a deterministic (slower) gather instead. The ``cpu`` backward is always deterministic.
    """
    if backend is not None and not isinstance(backend, str):
        raise TypeError(f"backend must be a string or None, got {backend!r} of type {type(backend).__name__}")
    if backend is not None and backend not in IMPLEMENTED:
        if backend in BACKENDS:
            raise ValueError(f"backend {backend!r} does not implement deformable_propagate yet; use one of {IMPLEMENTED}")
        raise ValueError(f"backend must be one of {tuple(BACKENDS)} or None, got {backend!r}")
    check_deformable_args(x, affinity, offset, kernel_size=kernel_size, dilation=dilation, iterations=iterations,
                          sparse=sparse, sparse_weight=sparse_weight, inject=inject)
    cpu_ok = cpu_backend.IMPORT_ERROR is None and x.device.type == "cpu"
    warp_ok = warp_backend.IMPORT_ERROR is None and x.device.type in ("cpu", "cuda")
    if backend == "cpu" and not cpu_ok:
        reason = cpu_backend.IMPORT_ERROR or f"it runs on cpu tensors, but the inputs are on {x.device}"
        raise ValueError(f"backend 'cpu' cannot run: {reason}")
    if backend == "warp" and not warp_ok:
        reason = warp_backend.IMPORT_ERROR or f"it runs on cuda and cpu tensors, but the inputs are on {x.device}"
        raise ValueError(f"backend 'warp' cannot run: {reason}")
    options = dict(kernel_size=kernel_size, dilation=dilation, iterations=iterations, inject=inject)
    if backend is None:
        backend = "cpu" if cpu_ok else "warp" if warp_ok and x.device.type == "cuda" else "reference"
    if backend == "cpu":
        return deformable_cpu.run(x, affinity, offset, sparse, sparse_weight, **options)
    if backend == "warp":
        from . import deformable_warp  # imports nothing of Warp until a kernel runs

        return deformable_warp.run(x, affinity, offset, sparse, sparse_weight, **options)
    return reference.deformable_unchecked(x, affinity, offset, sparse, sparse_weight, **options)
