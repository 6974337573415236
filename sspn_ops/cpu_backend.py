"""The ``cpu`` backend: the fused C++ kernels of csrc/ registered as torch.library custom ops.

Two ops, ``sspn_ops::dilated_propagate_cpu`` and its backward, each with a fake (meta) kernel,
so torch.compile traces them without graph breaks, and the pair wired together with
``register_autograd``. The kernels see NumPy views of the tensors (no copies) and release the
GIL; they run on ``torch.get_num_threads()`` threads of their own pool (csrc/parallel_for.h).
"""
from __future__ import annotations

from typing import Optional

import torch
from torch import Tensor

try:
    from . import _C
except ImportError as exc:  # the package was used from a tree without a built extension
    _C = None
    IMPORT_ERROR: Optional[str] = f"the compiled extension sspn_ops._C could not be imported ({exc}); reinstall with `pip install .`"
else:
    IMPORT_ERROR = None

NATIVE_DTYPES = (torch.float32, torch.float64)


def _np(t: Optional[Tensor]):
    return None if t is None else t.detach().numpy()


def _empty() -> Tensor:
    return torch.empty(0)


def _new(shape, like: Tensor) -> Tensor:
    """Uninitialised CPU tensor backed by the kernels' workspace cache (no fresh pages)."""
    return torch.from_numpy(_C.empty(list(shape), like.detach().numpy().dtype))


@torch.library.custom_op("sspn_ops::dilated_propagate_cpu", mutates_args=(), device_types="cpu")
def propagate_cpu(
    x: Tensor,
    affinity: Tensor,
    confidence: Optional[Tensor],
    sparse: Optional[Tensor],
    sparse_weight: Optional[Tensor],
    kernel_size: int,
    dilation: int,
    iterations: int,
    center: str,
    padding: str,
    inject: str,
    save_states: bool,
) -> tuple[Tensor, Tensor]:
    """Returns (out (B,C,H,W), states (iterations,B,C,H,W) if save_states else (0,))."""
    if _C is None:
        raise RuntimeError(IMPORT_ERROR)
    x, affinity = x.contiguous(), affinity.contiguous()
    confidence, sparse, sparse_weight = (t.contiguous() if t is not None else None for t in (confidence, sparse, sparse_weight))
    out = torch.empty_like(x, memory_format=torch.contiguous_format)
    # The saved states never reach the user: they can live in the workspace cache.
    states = _new((iterations, *x.shape), x) if save_states else x.new_empty(0)
    _C.forward(
        _np(x), _np(affinity), _np(confidence), _np(sparse), _np(sparse_weight), _np(out),
        _np(states) if save_states else None, kernel_size, dilation, iterations, center, padding,
        inject, torch.get_num_threads(),
    )
    return out, states


@propagate_cpu.register_fake
def _(x, affinity, confidence, sparse, sparse_weight, kernel_size, dilation, iterations, center, padding, inject, save_states):
    out = x.new_empty(x.shape)
    states = x.new_empty((iterations, *x.shape)) if save_states else x.new_empty(0)
    return out, states


@torch.library.custom_op("sspn_ops::dilated_propagate_cpu_backward", mutates_args=(), device_types="cpu")
def propagate_cpu_backward(
    grad_out: Tensor,
    x: Tensor,
    affinity: Tensor,
    confidence: Optional[Tensor],
    sparse: Optional[Tensor],
    sparse_weight: Optional[Tensor],
    states: Tensor,
    kernel_size: int,
    dilation: int,
    iterations: int,
    center: str,
    padding: str,
    inject: str,
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Gradients (x, affinity, confidence, sparse, sparse_weight); absent inputs get (0,)."""
    if _C is None:
        raise RuntimeError(IMPORT_ERROR)
    grad_out, x, affinity = grad_out.contiguous(), x.contiguous(), affinity.contiguous()
    confidence, sparse, sparse_weight = (t.contiguous() if t is not None else None for t in (confidence, sparse, sparse_weight))
    if states.numel() == 0 and iterations > 0 and x.numel() > 0:
        # The forward ran without saving (e.g. under no_grad, or the op called directly): recompute.
        _, states = propagate_cpu(x, affinity, confidence, sparse, sparse_weight, kernel_size, dilation, iterations, center, padding, inject, True)
    if states.numel() == 0:
        states = x.new_empty((iterations, *x.shape))
    states = states.contiguous()
    gx = torch.empty_like(x)
    ga = torch.empty_like(affinity)
    gq = torch.empty_like(confidence) if confidence is not None else None
    gs = torch.empty_like(sparse) if sparse is not None else None
    gsw = torch.empty_like(sparse_weight) if sparse_weight is not None else None
    _C.backward(
        _np(grad_out), _np(x), _np(affinity), _np(confidence), _np(sparse), _np(sparse_weight),
        _np(states), _np(gx), _np(ga), _np(gq), _np(gs), _np(gsw), kernel_size, dilation,
        iterations, center, padding, inject, torch.get_num_threads(),
    )
    return gx, ga, gq if gq is not None else _empty().to(x), gs if gs is not None else _empty().to(x), gsw if gsw is not None else _empty().to(x)


@propagate_cpu_backward.register_fake
def _(grad_out, x, affinity, confidence, sparse, sparse_weight, states, kernel_size, dilation, iterations, center, padding, inject):
    def like(t):
        return t.new_empty(t.shape) if t is not None else x.new_empty(0)

    return like(x), like(affinity), like(confidence), like(sparse), like(sparse_weight)


def _setup_context(ctx, inputs, output):
    x, affinity, confidence, sparse, sparse_weight, kernel_size, dilation, iterations, center, padding, inject, _ = inputs
    _, states = output
    ctx.save_for_backward(x, affinity, confidence, sparse, sparse_weight, states)
    ctx.options = (kernel_size, dilation, iterations, center, padding, inject)
    ctx.mark_non_differentiable(states)


def _backward(ctx, grad_out, _grad_states):
    x, affinity, confidence, sparse, sparse_weight, states = ctx.saved_tensors
    gx, ga, gq, gs, gsw = propagate_cpu_backward(grad_out, x, affinity, confidence, sparse, sparse_weight, states, *ctx.options)
    return (
        gx,
        ga,
        gq if confidence is not None else None,
        gs if sparse is not None else None,
        gsw if sparse_weight is not None else None,
        None, None, None, None, None, None, None,
    )


torch.library.register_autograd("sspn_ops::dilated_propagate_cpu", _backward, setup_context=_setup_context)


def run(x: Tensor, affinity: Tensor, confidence: Optional[Tensor], sparse: Optional[Tensor], sparse_weight: Optional[Tensor], *, kernel_size: int, dilation: int, iterations: int, center: str, padding: str, inject: str) -> Tensor:
    """Backend entry point: half precision is computed in float32 and cast back."""
    dtype = x.dtype
    work = dtype if dtype in NATIVE_DTYPES else torch.float32
    tensors = [t if t is None else t.to(work) for t in (x, affinity, confidence, sparse, sparse_weight)]
    needs_grad = torch.is_grad_enabled() and any(t is not None and t.requires_grad for t in tensors)
    out, _ = propagate_cpu(*tensors, kernel_size, dilation, iterations, center, padding, inject, needs_grad)
    return out if work == dtype else out.to(dtype)


def release_workspace() -> None:
    """Frees the scratch memory the C++ kernels cache between calls (no-op without the extension)."""
    if _C is not None:
        _C.release_workspace()


def workspace_cached_bytes() -> int:
    return 0 if _C is None else int(_C.workspace_cached_bytes())
