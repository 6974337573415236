"""The ``warp`` backend of ``deformable_propagate``: deformable_kernels.py, launched through
launcher.py and registered by custom_op.register.

Launched on torch's current stream, buffers allocated by torch, no host synchronisation, on
CUDA and on Warp's CPU device (serial; for tests). The blends between forward steps are
written by the step kernels themselves (one ``lerp`` before the first). The backward scatters
the state gradient to the bilinear corners with float atomics, in the pass that computes the
affinity and offset gradients; under
``torch.use_deterministic_algorithms(True)`` it is instead a gather over a per-call CSR list of
the samples that read each pixel, sorted by sample, with each entry's weight computed once per
call. Either way the blends' gradients are fused into the step kernels (see
deformable_kernels.py).
"""

from __future__ import annotations

import torch
from torch import Tensor

from ...spec.contract import check_deformable_call
from ..custom_op import DEFORMABLE, empty_c, register, zeros_c
from .launcher import IMPORT_ERROR, Context, FirstCall, check_int32, context, stream

KERNELS = "deformable_kernels"


def _largest(x: Tensor, k: int, iterations: int) -> int:
    """Elements of the largest buffer: the sampling list (4 corners of k*k samples per pixel) or
    the saved states (inputs and outputs of every step)."""
    B, C, H, W = x.shape
    return max(4 * B * H * W * k * k, 2 * max(iterations, 1) * x.numel())


def _mode(sparse, inject: str):
    return "before" if sparse is not None and inject == "before" else "after" if sparse is not None else None


def _forward(x, affinity, offset, sparse, sparse_weight, kernel_size, dilation, iterations, inject, save_states):
    if IMPORT_ERROR:
        raise RuntimeError(IMPORT_ERROR)
    B, C, H, W = x.shape
    T = iterations
    check_int32(_largest(x, kernel_size, T), x, T, f", kernel_size {kernel_size}")  # before allocating
    states = x.new_empty((2, T, *x.shape)) if save_states else None
    ctx = context(x, KERNELS, (kernel_size,))
    first = FirstCall.start(ctx)
    st = stream(x)
    mode = _mode(sparse, inject)
    n = x.numel()
    out = empty_c(x)
    # S_0: the blend of x (before) or x itself. Each step then writes the next step's input
    # (blended unless there is no sparse input) and, when states are saved, its own output y_t;
    # the last step writes `out` (blended with "after").
    if save_states:
        S = states[0, 0]
        torch.lerp(x, sparse, sparse_weight.expand_as(x), out=S) if mode == "before" else S.copy_(x)
        s_buf = states
    else:
        work = x.new_empty((2, *x.shape)) if T > 1 else None
        s_buf = torch.lerp(x, sparse, sparse_weight.expand_as(x)) if mode == "before" else x
    step = ctx.recorded("step", B * H * W)
    step.set(
        aff=affinity,
        off=offset,
        write_y=int(save_states),
        sparse=sparse,
        sw=sparse_weight,
        B=B,
        C=C,
        H=H,
        W=W,
        d=dilation,
    )
    s_base = 0
    for t in range(T):
        last = t == T - 1
        if last:
            nxt, n_base = out, 0
        elif save_states:
            nxt, n_base = states, (t + 1) * n
        else:
            nxt, n_base = work[t % 2], 0
        y, y_base = (states, (T + t) * n) if save_states else (out, 0)
        step.set(
            S=s_buf,
            s_base=s_base,
            y=y,
            y_base=y_base,
            nxt=nxt,
            nxt_base=n_base,
            blend=int(mode == "after" if last else mode is not None),
        )
        step.launch(st)
        s_buf, s_base = nxt, n_base
    first.done()
    return out, states


def _csr(ctx: Context, st, offset: Tensor, B: int, H: int, W: int, dilation: int):
    """The samples that read each pixel: rowptr (B*P+1,), entry codes sorted within each row."""
    P = B * H * W
    kk = offset.shape[1] // 2
    dev = offset.device
    counts = torch.zeros(P, dtype=torch.int32, device=dev)
    rowptr = torch.zeros(P + 1, dtype=torch.int32, device=dev)
    # Sized for every corner inside the image: the real count is on the device, and reading it
    # would synchronise.
    ent = torch.empty(P * kk * 4, dtype=torch.int32, device=dev)
    cursor = torch.zeros(P, dtype=torch.int32, device=dev)
    lists = dict(off=offset, counts=counts, rowptr=rowptr, cursor=cursor, ent=ent, B=B, H=H, W=W, d=dilation)
    ctx.launch("list_targets", P, st, fill=0, **lists)
    torch.cumsum(counts, 0, dtype=torch.int32, out=rowptr[1:])
    ctx.launch("list_targets", P, st, fill=1, **lists)
    ctx.launch("sort_rows", P, st, rowptr=rowptr, ent=ent)
    return rowptr, ent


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
    if IMPORT_ERROR:
        raise RuntimeError(IMPORT_ERROR)
    B, C, H, W = x.shape
    T = iterations
    check_int32(_largest(x, kernel_size, T), x, T, f", kernel_size {kernel_size}")  # before allocating
    ga, go = zeros_c(affinity), zeros_c(offset)
    gs = None if sparse is None else zeros_c(sparse)
    gsw = None if sparse_weight is None else zeros_c(sparse_weight)
    ctx = context(x, KERNELS, (kernel_size,))
    first = FirstCall.start(ctx)
    g = dict(
        aff=affinity, off=offset, ga=ga, go=go, states=states, x=x, sparse=sparse, sw=sparse_weight, gs=gs, gsw=gsw
    )
    steps = _steps_gather if torch.are_deterministic_algorithms_enabled() else _steps_scatter
    gx = steps(ctx, stream(x), g, grad_out, x, offset, _mode(sparse, inject), B, C, H, W, T, dilation)
    first.done()
    return gx, ga, go, gs, gsw


def _steps_scatter(ctx, st, a, grad_out, x, offset, mode, B, C, H, W, T, d):
    """The steps' state gradients by atomic scatter (param_grad with scatter on): returns dL/dx."""
    n, P = x.numel(), B * H * W
    # Two work planes: the one holding the gradient with respect to y_t, and the scatter target,
    # which must start at zero (blend_grad with clear re-zeroes it; otherwise a memset).
    planes = x.new_zeros((2, *x.shape))
    zeroed = [True, True]
    gx = empty_c(x) if mode == "before" else zeros_c(x)
    blend = ctx.recorded("blend_grad", P)
    blend.set(sparse=a["sparse"], sw=a["sw"], grad_sparse=a["gs"], grad_sw=a["gsw"], C=C, H=H, W=W)
    grad = ctx.recorded("param_grad", P)
    grad.set(S=a["states"], aff=a["aff"], off=a["off"], ga=a["ga"], go=a["go"], scatter=1, B=B, C=C, H=H, W=W, d=d)
    g, gi = grad_out, None  # the gradient with respect to y_t and its plane (None: grad_out)
    for t in range(T - 1, -1, -1):
        if mode == "after":  # through the blend after step t
            oi = 0 if gi != 0 else 1
            blend.set(g=g, y=a["states"], y_base=(T + t) * n, g_out=planes[oi], clear=0)
            blend.launch(st)
            g, gi, zeroed[oi] = planes[oi], oi, False
        ti = 0 if gi != 0 else 1
        if t == 0 and mode != "before":
            target = gx
        else:
            if not zeroed[ti]:
                planes[ti].zero_()
            target = planes[ti]
        grad.set(s_base=t * n, h=g, acc=target)
        grad.launch(st)
        if mode == "before":  # through the blend S_t = blend(x_t) before step t; x_t = y_{t-1} (x at t = 0)
            xt, xt_base = (a["x"], 0) if t == 0 else (a["states"], (T + t - 1) * n)
            di = 1 - ti
            dst = gx if t == 0 else planes[di]
            blend.set(g=target, y=xt, y_base=xt_base, g_out=dst, clear=1)
            blend.launch(st)
            g, gi, zeroed[ti], zeroed[di] = dst, di, True, False
        else:
            g, gi, zeroed[ti] = target, ti, False
    return gx


def _steps_gather(ctx, st, a, grad_out, x, offset, mode, B, C, H, W, T, d):
    """The steps' state gradients as gathers over the per-call CSR transpose (deterministic)."""
    n, P = x.numel(), B * H * W
    rowptr, ent = _csr(ctx, st, offset, B, H, W, d)
    weights = torch.empty(ent.shape, dtype=x.dtype, device=x.device)
    ctx.launch("entry_weights", P, st, rowptr=rowptr, ent=ent, aff=a["aff"], off=a["off"], w=weights, H=H, W=W, d=d)
    # The gradient flows through two work planes in turn (a step's gather reads one and writes
    # the other); the last step writes grad_x. The blends' gradients are fused into
    # gather_grad (before) or one blend_grad pass (after): no torch ops per step.
    work = x.new_empty((2, *x.shape)) if T > 1 or mode == "after" else None
    gx = empty_c(x)
    blend = ctx.recorded("blend_grad", P)
    blend.set(
        y=a["states"], sparse=a["sparse"], sw=a["sw"], grad_sparse=a["gs"], grad_sw=a["gsw"], clear=0, C=C, H=H, W=W
    )
    grad = ctx.recorded("param_grad", P)
    grad.set(S=a["states"], aff=a["aff"], off=a["off"], ga=a["ga"], go=a["go"], scatter=0, B=B, C=C, H=H, W=W, d=d)
    gather = ctx.recorded("gather_grad", P)
    gather.set(
        rowptr=rowptr,
        src=ent,
        w=weights,
        before=int(mode == "before"),
        sparse=a["sparse"],
        sw=a["sw"],
        grad_sparse=a["gs"],
        grad_sw=a["gsw"],
        B=B,
        C=C,
        H=H,
        W=W,
    )
    g, g_slot = grad_out, None  # the gradient with respect to y_t, and which work plane holds it
    for t in range(T - 1, -1, -1):
        if mode == "after":  # through the blend after step t
            out_slot = 0 if g_slot != 0 else 1
            blend.set(g=g, y_base=(T + t) * n, g_out=work[out_slot])
            blend.launch(st)
            g, g_slot = work[out_slot], out_slot
        grad.set(s_base=t * n, h=g, acc=g)
        grad.launch(st)
        out_slot = 0 if g_slot != 0 else 1
        dst = gx if t == 0 else work[out_slot]
        # S_t = blend(x_t) before the step, x_t = y_{t-1} (or x at t = 0)
        xt, xt_base = (a["x"], 0) if t == 0 else (a["states"], (T + t - 1) * n)
        gather.set(h=g, g_out=dst, xt=xt, xt_base=xt_base)
        gather.launch(st)
        g, g_slot = dst, out_slot
    return gx


OPS = register(DEFORMABLE, "warp", _forward, _backward, check_deformable_call)
