"""The ``cpu`` backend of ``dilated_propagate``: the fused C++ kernels of csrc/.

The kernels get the tensors' addresses (their shapes and dtypes checked by contract.py, made
contiguous by custom_op.BackendOps), release the GIL, and run on
``torch.get_num_threads()`` threads of torch's own OpenMP runtime (csrc/common/parallel_for.h).
"""

from __future__ import annotations

import torch

from ...spec.contract import check_dilated_call
from ..custom_op import DILATED, addresses, empty_c, empty_like_or_none, register
from .extension import native, require_extension, workspace_states


def _forward(
    x,
    affinity,
    confidence,
    sparse,
    sparse_weight,
    kernel_size,
    dilation,
    iterations,
    center,
    padding,
    inject,
    save_states,
):
    require_extension()
    out = empty_c(x)
    states = workspace_states((iterations, *x.shape), x) if save_states else None
    B, C, H, W = x.shape
    native.forward_ptr(
        x.dtype == torch.float64,
        B,
        C,
        H,
        W,
        affinity.shape[1],
        x.data_ptr(),
        affinity.data_ptr(),
        0 if confidence is None else confidence.data_ptr(),  # (inline: a call each costs 5% of a small call)
        0 if sparse is None else sparse.data_ptr(),
        0 if sparse_weight is None else sparse_weight.data_ptr(),
        out.data_ptr(),
        states.data_ptr() if save_states and iterations > 0 else 0,
        kernel_size,
        dilation,
        iterations,
        center,
        padding,
        inject,
        torch.get_num_threads(),
    )
    return out, states


def _backward(
    grad_out,
    x,
    affinity,
    confidence,
    sparse,
    sparse_weight,
    states,
    kernel_size,
    dilation,
    iterations,
    center,
    padding,
    inject,
    sparse_grads,
):
    # sparse_grads is not used: the C++ kernels compute every gradient (custom_op.py drops them).
    require_extension()
    gx, ga = empty_c(x), empty_c(affinity)
    gq, gs, gsw = (empty_like_or_none(t) for t in (confidence, sparse, sparse_weight))
    B, C, H, W = x.shape
    native.backward_ptr(
        x.dtype == torch.float64,
        B,
        C,
        H,
        W,
        affinity.shape[1],
        addresses(grad_out, x, affinity, confidence, sparse, sparse_weight, states, gx, ga, gq, gs, gsw),
        kernel_size,
        dilation,
        iterations,
        center,
        padding,
        inject,
        torch.get_num_threads(),
    )
    return gx, ga, gq, gs, gsw


OPS = register(DILATED, "cpu", _forward, _backward, check_dilated_call, device_types="cpu")
