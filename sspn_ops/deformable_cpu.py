"""The ``cpu`` backend of ``deformable_propagate``: csrc/deformable.cpp as torch.library custom
ops (fake kernels, register_autograd), the same way cpu_backend.py registers dilated_propagate."""
from __future__ import annotations

from typing import Optional

import torch
from torch import Tensor

from .cpu_backend import _C, IMPORT_ERROR
from .custom_op import empty_like_or_none, or_empty, prepare_inputs


def _np(t: Optional[Tensor]):
    return None if t is None else t.detach().contiguous().numpy()


@torch.library.custom_op("sspn_ops::deformable_propagate_cpu", mutates_args=(), device_types="cpu")
def forward(x: Tensor, affinity: Tensor, offset: Tensor, sparse: Optional[Tensor], sparse_weight: Optional[Tensor],
            kernel_size: int, dilation: int, iterations: int, inject: str, save_states: bool) -> tuple[Tensor, Tensor]:
    """Returns (out (B,C,H,W), states (2,iterations,B,C,H,W) if save_states else (0,))."""
    if _C is None:
        raise RuntimeError(IMPORT_ERROR)
    x = x.contiguous()
    out = torch.empty_like(x)
    states = x.new_empty((2, iterations, *x.shape)) if save_states else x.new_empty(0)
    _C.deformable_forward(_np(x), _np(affinity), _np(offset), _np(sparse), _np(sparse_weight), out.numpy(),
                          states.numpy() if save_states else None, kernel_size, dilation, iterations, inject,
                          torch.get_num_threads())
    return out, states


@forward.register_fake
def _(x, affinity, offset, sparse, sparse_weight, kernel_size, dilation, iterations, inject, save_states):
    return x.new_empty(x.shape), x.new_empty((2, iterations, *x.shape)) if save_states else x.new_empty(0)


@torch.library.custom_op("sspn_ops::deformable_propagate_cpu_backward", mutates_args=(), device_types="cpu")
def backward(grad_out: Tensor, x: Tensor, affinity: Tensor, offset: Tensor, sparse: Optional[Tensor],
             sparse_weight: Optional[Tensor], states: Tensor, kernel_size: int, dilation: int, iterations: int,
             inject: str) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Gradients (x, affinity, offset, sparse, sparse_weight); absent inputs get (0,)."""
    if _C is None:
        raise RuntimeError(IMPORT_ERROR)
    if states.numel() == 0 and iterations > 0 and x.numel() > 0:
        _, states = forward(x, affinity, offset, sparse, sparse_weight, kernel_size, dilation, iterations, inject, True)
    if states.numel() == 0:
        states = x.new_empty((2, iterations, *x.shape))
    gx, ga, go = torch.empty_like(x), torch.empty_like(affinity), torch.empty_like(offset)
    gs, gsw = empty_like_or_none(sparse), empty_like_or_none(sparse_weight)
    _C.deformable_backward(_np(grad_out), _np(x), _np(affinity), _np(offset), _np(sparse), _np(sparse_weight),
                           _np(states), gx.numpy(), ga.numpy(), go.numpy(), None if gs is None else gs.numpy(),
                           None if gsw is None else gsw.numpy(), kernel_size, dilation, iterations, inject,
                           torch.get_num_threads())
    return gx, ga, go, or_empty(gs, x), or_empty(gsw, x)


@backward.register_fake
def _(grad_out, x, affinity, offset, sparse, sparse_weight, states, kernel_size, dilation, iterations, inject):
    def like(t):
        return t.new_empty(t.shape) if t is not None else x.new_empty(0)

    return like(x), like(affinity), like(offset), like(sparse), like(sparse_weight)


def _setup_context(ctx, inputs, output):
    x, affinity, offset, sparse, sparse_weight, kernel_size, dilation, iterations, inject, _ = inputs
    ctx.save_for_backward(x, affinity, offset, sparse, sparse_weight, output[1])
    ctx.options = (kernel_size, dilation, iterations, inject)
    ctx.mark_non_differentiable(output[1])


def _backward(ctx, grad_out, _grad_states):
    x, affinity, offset, sparse, sparse_weight, states = ctx.saved_tensors
    gx, ga, go, gs, gsw = backward(grad_out, x, affinity, offset, sparse, sparse_weight, states, *ctx.options)
    return (gx, ga, go, gs if sparse is not None else None, gsw if sparse_weight is not None else None,
            None, None, None, None, None)


torch.library.register_autograd("sspn_ops::deformable_propagate_cpu", _backward, setup_context=_setup_context)


def run(x: Tensor, affinity: Tensor, offset: Tensor, sparse: Optional[Tensor], sparse_weight: Optional[Tensor], *,
        kernel_size: int, dilation: int, iterations: int, inject: str) -> Tensor:
    """Half precision computed in float32; states saved only when a gradient will be asked for."""
    ts, needs_grad = prepare_inputs(x, affinity, offset, sparse, sparse_weight)
    out, _ = forward(*ts, kernel_size, dilation, iterations, inject, needs_grad)
    return out.to(x.dtype)
