"""Registers one backend's kernels as a pair of ``torch.library`` custom ops.

Every backend has the same two ops, ``sspn_ops::dilated_propagate_<name>`` and its
``_backward``, with the same schemas, fake kernels and autograd wiring; a backend supplies only
the two implementations:

    forward(x, affinity, confidence, sparse, sparse_weight, kernel_size, dilation, iterations,
            center, padding, inject, save_states) -> (out (B,C,H,W), states (iterations,B,C,H,W) or (0,))
    backward(grad_out, x, affinity, confidence, sparse, sparse_weight, states, kernel_size, ...,
             inject, sparse_grads) -> (grad_x, grad_affinity, grad_confidence, grad_sparse,
             grad_sparse_weight), absent inputs' gradients as empty (0,) tensors, and the two
             sparse gradients empty too when sparse_grads is False (autograd passes whether
             sparse or sparse_weight requires grad).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional

import torch
from torch import Tensor

NATIVE_DTYPES = (torch.float32, torch.float64)


def prepare_inputs(*tensors: Optional[Tensor]) -> tuple[list, bool]:
    """The inputs in the dtype the kernels compute in (float16/bfloat16 -> float32), and whether
    a gradient will be asked for (then the forward saves its states)."""
    dtype = tensors[0].dtype
    work = dtype if dtype in NATIVE_DTYPES else torch.float32
    cast = [t if t is None else t.to(work) for t in tensors]
    needs_grad = torch.is_grad_enabled() and any(t is not None and t.requires_grad for t in cast)
    return cast, needs_grad


@dataclass(frozen=True)
class PropagateOps:
    forward: object  # the registered custom ops
    backward: object

    def run(self, x: Tensor, affinity: Tensor, confidence: Optional[Tensor], sparse: Optional[Tensor],
            sparse_weight: Optional[Tensor], *, kernel_size: int, dilation: int, iterations: int, center: str,
            padding: str, inject: str) -> Tensor:
        """Backend entry point: half precision is computed in float32 and cast back; states are
        saved only when a gradient will be asked for."""
        tensors, needs_grad = prepare_inputs(x, affinity, confidence, sparse, sparse_weight)
        out, _ = self.forward(*tensors, kernel_size, dilation, iterations, center, padding, inject, needs_grad)
        return out.to(x.dtype)


def register_propagate_ops(name: str, forward_impl: Callable, backward_impl: Callable, device_types=None) -> PropagateOps:
    """Registers the forward/backward pair for backend `name` and returns them."""

    @torch.library.custom_op(f"sspn_ops::dilated_propagate_{name}", mutates_args=(), device_types=device_types)
    def forward(x: Tensor, affinity: Tensor, confidence: Optional[Tensor], sparse: Optional[Tensor],
                sparse_weight: Optional[Tensor], kernel_size: int, dilation: int, iterations: int, center: str,
                padding: str, inject: str, save_states: bool) -> tuple[Tensor, Tensor]:
        return forward_impl(x, affinity, confidence, sparse, sparse_weight, kernel_size, dilation, iterations,
                            center, padding, inject, save_states)

    @forward.register_fake
    def _(x, affinity, confidence, sparse, sparse_weight, kernel_size, dilation, iterations, center, padding, inject, save_states):
        out = x.new_empty(x.shape)
        states = x.new_empty((iterations, *x.shape)) if save_states else x.new_empty(0)
        return out, states

    @torch.library.custom_op(f"sspn_ops::dilated_propagate_{name}_backward", mutates_args=(), device_types=device_types)
    def backward(grad_out: Tensor, x: Tensor, affinity: Tensor, confidence: Optional[Tensor], sparse: Optional[Tensor],
                 sparse_weight: Optional[Tensor], states: Tensor, kernel_size: int, dilation: int, iterations: int,
                 center: str, padding: str, inject: str, sparse_grads: bool) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        # sparse_grads False: the gradients of sparse and sparse_weight come back empty (the
        # usual case, sparse depth is data; a backend may then skip two planes of work/memory).
        if states.numel() == 0 and iterations > 0 and x.numel() > 0:
            # The forward ran without saving (under no_grad, or the op called directly): recompute.
            _, states = forward(x, affinity, confidence, sparse, sparse_weight, kernel_size, dilation, iterations,
                                center, padding, inject, True)
        gx, ga, gq, gs, gsw = backward_impl(grad_out, x, affinity, confidence, sparse, sparse_weight, states,
                                            kernel_size, dilation, iterations, center, padding, inject, sparse_grads)
        if not sparse_grads:
            gs, gsw = x.new_empty(0), x.new_empty(0)
        return gx, ga, gq, gs, gsw

    @backward.register_fake
    def _(grad_out, x, affinity, confidence, sparse, sparse_weight, states, kernel_size, dilation, iterations, center, padding, inject,
          sparse_grads):
        def like(t):
            return t.new_empty(t.shape) if t is not None else x.new_empty(0)

        gs, gsw = (like(sparse), like(sparse_weight)) if sparse_grads else (x.new_empty(0), x.new_empty(0))
        return like(x), like(affinity), like(confidence), gs, gsw

    def setup_context(ctx, inputs, output):
        x, affinity, confidence, sparse, sparse_weight, kernel_size, dilation, iterations, center, padding, inject, _ = inputs
        _, states = output
        ctx.save_for_backward(x, affinity, confidence, sparse, sparse_weight, states)
        ctx.options = (kernel_size, dilation, iterations, center, padding, inject)
        ctx.mark_non_differentiable(states)

    def autograd_backward(ctx, grad_out, _grad_states):
        x, affinity, confidence, sparse, sparse_weight, states = ctx.saved_tensors
        sparse_grads = bool(ctx.needs_input_grad[3] or ctx.needs_input_grad[4])
        gx, ga, gq, gs, gsw = backward(grad_out, x, affinity, confidence, sparse, sparse_weight, states, *ctx.options,
                                       sparse_grads)
        return (gx, ga, gq if confidence is not None else None, gs if sparse is not None and sparse_grads else None,
                gsw if sparse_weight is not None and sparse_grads else None, None, None, None, None, None, None, None)

    torch.library.register_autograd(f"sspn_ops::dilated_propagate_{name}", autograd_backward, setup_context=setup_context)
    return PropagateOps(forward, backward)


@dataclass(frozen=True)
class DeformableOps:
    forward: object
    backward: object

    def run(self, x: Tensor, affinity: Tensor, offset: Tensor, sparse: Optional[Tensor], sparse_weight: Optional[Tensor],
            *, kernel_size: int, dilation: int, iterations: int, inject: str) -> Tensor:
        """Half precision computed in float32; states saved only when a gradient will be asked for."""
        ts, needs_grad = prepare_inputs(x, affinity, offset, sparse, sparse_weight)
        out, _ = self.forward(*ts, kernel_size, dilation, iterations, inject, needs_grad)
        return out.to(x.dtype)


def register_deformable_ops(name: str, forward_impl: Callable, backward_impl: Callable, device_types=None) -> DeformableOps:
    """Registers ``sspn_ops::deformable_propagate_<name>`` and its ``_backward``:

        forward(x, affinity, offset, sparse, sparse_weight, kernel_size, dilation, iterations, inject,
                save_states) -> (out (B,C,H,W), states (2,iterations,B,C,H,W) or (0,)),
        states[0][t] the input of step t (after a before-blend), states[1][t] its output;
        backward(grad_out, x, affinity, offset, sparse, sparse_weight, states, kernel_size, dilation,
                 iterations, inject) -> gradients of (x, affinity, offset, sparse, sparse_weight),
        absent inputs' as (0,) tensors.
    """

    @torch.library.custom_op(f"sspn_ops::deformable_propagate_{name}", mutates_args=(), device_types=device_types)
    def forward(x: Tensor, affinity: Tensor, offset: Tensor, sparse: Optional[Tensor], sparse_weight: Optional[Tensor],
                kernel_size: int, dilation: int, iterations: int, inject: str, save_states: bool) -> tuple[Tensor, Tensor]:
        return forward_impl(x, affinity, offset, sparse, sparse_weight, kernel_size, dilation, iterations, inject,
                            save_states)

    @forward.register_fake
    def _(x, affinity, offset, sparse, sparse_weight, kernel_size, dilation, iterations, inject, save_states):
        return x.new_empty(x.shape), x.new_empty((2, iterations, *x.shape)) if save_states else x.new_empty(0)

    @torch.library.custom_op(f"sspn_ops::deformable_propagate_{name}_backward", mutates_args=(), device_types=device_types)
    def backward(grad_out: Tensor, x: Tensor, affinity: Tensor, offset: Tensor, sparse: Optional[Tensor],
                 sparse_weight: Optional[Tensor], states: Tensor, kernel_size: int, dilation: int, iterations: int,
                 inject: str) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        if states.numel() == 0 and iterations > 0 and x.numel() > 0:
            _, states = forward(x, affinity, offset, sparse, sparse_weight, kernel_size, dilation, iterations, inject, True)
        if states.numel() == 0:
            states = x.new_empty((2, iterations, *x.shape))
        return backward_impl(grad_out, x, affinity, offset, sparse, sparse_weight, states, kernel_size, dilation,
                             iterations, inject)

    @backward.register_fake
    def _(grad_out, x, affinity, offset, sparse, sparse_weight, states, kernel_size, dilation, iterations, inject):
        def like(t):
            return t.new_empty(t.shape) if t is not None else x.new_empty(0)

        return like(x), like(affinity), like(offset), like(sparse), like(sparse_weight)

    def setup_context(ctx, inputs, output):
        x, affinity, offset, sparse, sparse_weight, kernel_size, dilation, iterations, inject, _ = inputs
        ctx.save_for_backward(x, affinity, offset, sparse, sparse_weight, output[1])
        ctx.options = (kernel_size, dilation, iterations, inject)
        ctx.mark_non_differentiable(output[1])

    def autograd_backward(ctx, grad_out, _grad_states):
        x, affinity, offset, sparse, sparse_weight, states = ctx.saved_tensors
        gx, ga, go, gs, gsw = backward(grad_out, x, affinity, offset, sparse, sparse_weight, states, *ctx.options)
        return (gx, ga, go, gs if sparse is not None else None, gsw if sparse_weight is not None else None,
                None, None, None, None, None)

    torch.library.register_autograd(f"sspn_ops::deformable_propagate_{name}", autograd_backward, setup_context=setup_context)
    return DeformableOps(forward, backward)


def empty_like_or_none(t: Optional[Tensor]) -> Optional[Tensor]:
    return None if t is None else torch.empty_like(t, memory_format=torch.contiguous_format)


def or_empty(t: Optional[Tensor], like: Tensor) -> Tensor:
    """The tensor, or an empty (0,) tensor of like's dtype and device for an absent gradient."""
    return t if t is not None else like.new_empty(0)
