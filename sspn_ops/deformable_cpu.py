"""The ``cpu`` backend of ``deformable_propagate``: csrc/deformable.cpp as torch.library custom
ops, registered by custom_op.register_deformable_ops like every backend's."""
from __future__ import annotations

from typing import Optional

import torch
from torch import Tensor

from .cpu_backend import _C, IMPORT_ERROR
from .custom_op import empty_like_or_none, or_empty, register_deformable_ops


def _np(t: Optional[Tensor]):
    return None if t is None else t.detach().contiguous().numpy()


def _forward(x, affinity, offset, sparse, sparse_weight, kernel_size, dilation, iterations, inject, save_states):
    if _C is None:
        raise RuntimeError(IMPORT_ERROR)
    x = x.contiguous()
    out = torch.empty_like(x)
    states = x.new_empty((2, iterations, *x.shape)) if save_states else x.new_empty(0)
    _C.deformable_forward(_np(x), _np(affinity), _np(offset), _np(sparse), _np(sparse_weight), out.numpy(),
                          states.numpy() if save_states else None, kernel_size, dilation, iterations, inject,
                          torch.get_num_threads())
    return out, states


def _backward(grad_out, x, affinity, offset, sparse, sparse_weight, states, kernel_size, dilation, iterations, inject):
    if _C is None:
        raise RuntimeError(IMPORT_ERROR)
    gx, ga, go = torch.empty_like(x), torch.empty_like(affinity), torch.empty_like(offset)
    gs, gsw = empty_like_or_none(sparse), empty_like_or_none(sparse_weight)
    _C.deformable_backward(_np(grad_out), _np(x), _np(affinity), _np(offset), _np(sparse), _np(sparse_weight),
                           _np(states), gx.numpy(), ga.numpy(), go.numpy(), None if gs is None else gs.numpy(),
                           None if gsw is None else gsw.numpy(), kernel_size, dilation, iterations, inject,
                           torch.get_num_threads())
    return gx, ga, go, or_empty(gs, x), or_empty(gsw, x)


OPS = register_deformable_ops("cpu", _forward, _backward, device_types="cpu")
run = OPS.run
