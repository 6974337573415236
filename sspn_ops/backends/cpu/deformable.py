"""The ``cpu`` backend of ``deformable_propagate``: csrc/deformable/deformable.cpp, registered by
custom_op.register like every backend's."""

from __future__ import annotations

import torch

from ...spec.contract import check_deformable_call
from ..custom_op import DEFORMABLE, addresses, empty_c, empty_like_or_none, register
from .extension import native, require_extension


def _forward(x, affinity, offset, sparse, sparse_weight, kernel_size, dilation, iterations, inject, save_states):
    require_extension()
    out = empty_c(x)
    states = x.new_empty((2, iterations, *x.shape)) if save_states else None
    B, C, H, W = x.shape
    native.deformable_forward_ptr(
        x.dtype == torch.float64,
        B,
        C,
        H,
        W,
        addresses(x, affinity, offset, sparse, sparse_weight, out)
        + (states.data_ptr() if save_states and iterations > 0 else 0,),
        kernel_size,
        dilation,
        iterations,
        inject,
        torch.get_num_threads(),
    )
    return out, states


def _backward(
    grad_out,
    x,
    affinity,
    offset,
    sparse,
    sparse_weight,
    states,
    kernel_size,
    dilation,
    iterations,
    inject,
    sparse_grads,
):
    require_extension()
    gx, ga, go = empty_c(x), empty_c(affinity), empty_c(offset)
    gs, gsw = empty_like_or_none(sparse), empty_like_or_none(sparse_weight)
    B, C, H, W = x.shape
    native.deformable_backward_ptr(
        x.dtype == torch.float64,
        B,
        C,
        H,
        W,
        addresses(grad_out, x, affinity, offset, sparse, sparse_weight, states, gx, ga, go, gs, gsw),
        kernel_size,
        dilation,
        iterations,
        inject,
        torch.get_num_threads(),
    )
    return gx, ga, go, gs, gsw


OPS = register(DEFORMABLE, "cpu", _forward, _backward, check_deformable_call, device_types="cpu")
