"""The ``cpu`` backend: the fused C++ kernels of csrc/, registered through custom_op.py.

The kernels see NumPy views of the tensors (no copies), release the GIL, and run on
``torch.get_num_threads()`` threads of torch's own OpenMP runtime (csrc/parallel_for.h).
"""
from __future__ import annotations

from typing import Optional

import torch
from torch import Tensor

from .custom_op import empty_like_or_none, or_empty, register_propagate_ops

try:
    from . import _C
except ImportError as exc:  # the package was used from a tree without a built extension
    _C = None
    IMPORT_ERROR: Optional[str] = f"the compiled extension sspn_ops._C could not be imported ({exc}); reinstall with `pip install .`"
else:
    IMPORT_ERROR = None


def _np(t: Optional[Tensor]):
    return None if t is None else t.detach().numpy()


def _contiguous(*ts: Optional[Tensor]) -> list:
    return [None if t is None else t.contiguous() for t in ts]


def _require_extension() -> None:
    if _C is None:
        raise RuntimeError(IMPORT_ERROR)


def _forward(x, affinity, confidence, sparse, sparse_weight, kernel_size, dilation, iterations, center, padding, inject, save_states):
    _require_extension()
    x, affinity, confidence, sparse, sparse_weight = _contiguous(x, affinity, confidence, sparse, sparse_weight)
    out = torch.empty_like(x, memory_format=torch.contiguous_format)
    # The saved states never reach the user, so they can live in the workspace cache (no fresh
    # pages to fault in on every call).
    if save_states:
        states = torch.from_numpy(_C.empty([iterations, *x.shape], _np(x).dtype))
    else:
        states = x.new_empty(0)
    _C.forward(_np(x), _np(affinity), _np(confidence), _np(sparse), _np(sparse_weight), _np(out),
               _np(states) if save_states else None, kernel_size, dilation, iterations, center, padding, inject,
               torch.get_num_threads())
    return out, states


def _backward(grad_out, x, affinity, confidence, sparse, sparse_weight, states, kernel_size, dilation, iterations, center, padding, inject,
              sparse_grads):
    # sparse_grads is not used: the C++ kernels compute every gradient (custom_op.py drops them).
    _require_extension()
    grad_out, x, affinity, confidence, sparse, sparse_weight = _contiguous(grad_out, x, affinity, confidence, sparse, sparse_weight)
    if states.numel() == 0:  # nothing propagates (no iterations or an empty input)
        states = x.new_empty((iterations, *x.shape))
    states = states.contiguous()
    gx, ga = torch.empty_like(x), torch.empty_like(affinity)
    gq, gs, gsw = (empty_like_or_none(t) for t in (confidence, sparse, sparse_weight))
    _C.backward(_np(grad_out), _np(x), _np(affinity), _np(confidence), _np(sparse), _np(sparse_weight),
                _np(states), _np(gx), _np(ga), _np(gq), _np(gs), _np(gsw), kernel_size, dilation, iterations,
                center, padding, inject, torch.get_num_threads())
    return gx, ga, or_empty(gq, x), or_empty(gs, x), or_empty(gsw, x)


OPS = register_propagate_ops("cpu", _forward, _backward, device_types="cpu")
run = OPS.run


def release_workspace() -> None:
    """Frees the scratch memory the C++ kernels cache between calls (no-op without the extension)."""
    if _C is not None:
        _C.release_workspace()


def workspace_cached_bytes() -> int:
    return 0 if _C is None else int(_C.workspace_cached_bytes())
