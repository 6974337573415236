"""The ``warp`` backend of ``deformable_propagate``: deformable_warp_kernels.py as custom ops.

Launched on torch's current stream, buffers allocated by torch, no host synchronisation, on
CUDA and on Warp's CPU device (serial; for tests). The blends between forward steps are
written by the step kernels themselves (one ``lerp`` before the first). The backward scatters
the state gradient to the bilinear corners with float atomics, in the pass that computes the
affinity and offset gradients; under
``torch.use_deterministic_algorithms(True)`` it is instead a gather over a per-call CSR list of
the samples that read each pixel, sorted by sample, with each entry's weight computed once per
call. Either way the blends' gradients are fused into the step kernels (see
deformable_warp_kernels.py).
"""
from __future__ import annotations

import torch
from torch import Tensor

from .custom_op import or_empty, register_deformable_ops
from .warp_backend import IMPORT_ERROR, _Launcher


def _check_int32(x: Tensor, k: int, iterations: int) -> None:
    B, C, H, W = x.shape
    largest = max(4 * B * H * W * k * k, 2 * max(iterations, 1) * x.numel())
    if largest >= 2**31:
        raise ValueError(f"the warp backend indexes with 32-bit offsets; this call needs {largest} entries "
                         f"(x {tuple(x.shape)}, kernel_size {k}, {iterations} iterations): split the batch")


def _forward(x, affinity, offset, sparse, sparse_weight, kernel_size, dilation, iterations, inject, save_states):
    if IMPORT_ERROR:
        raise RuntimeError(IMPORT_ERROR)
    x, affinity, offset = x.contiguous(), affinity.contiguous(), offset.contiguous()
    B, C, H, W = x.shape
    T = iterations
    states = x.new_empty((2, T, *x.shape)) if save_states else x.new_empty(0)
    if T == 0 or x.numel() == 0:
        return x.clone(), states
    _check_int32(x, kernel_size, T)
    L = _Launcher(x, (kernel_size,), "deformable_warp_kernels")
    mode = "before" if sparse is not None and inject == "before" else "after" if sparse is not None else None
    a_aff, a_off, a_s, a_sw = L.arr(affinity), L.arr(offset), L.arr(sparse), L.arr(sparse_weight)
    n = x.numel()
    out = torch.empty_like(x)
    a_out = L.arr(out)
    # S_0: the blend of x (before) or x itself. Each step then writes the next step's input
    # (blended unless there is no sparse input) and, when states are saved, its own output y_t;
    # the last step writes `out` (blended with "after").
    if save_states:
        a_states = L.arr(states)
        S = states[0, 0]
        torch.lerp(x, sparse, sparse_weight.expand_as(x), out=S) if mode == "before" else S.copy_(x)
        a_S, s_base = a_states, 0
    else:
        work = x.new_empty((2, *x.shape)) if T > 1 else None
        slots = [L.arr(work[0]), L.arr(work[1])] if work is not None else None
        a_S, s_base = (L.arr(torch.lerp(x, sparse, sparse_weight.expand_as(x))) if mode == "before" else L.arr(x)), 0
    for t in range(T):
        last = t == T - 1
        blend = int(mode == "after" if last else mode is not None)
        if last:
            a_n, n_base = a_out, 0
        elif save_states:
            a_n, n_base = a_states, (t + 1) * n
        else:
            a_n, n_base = slots[t % 2], 0
        a_y, y_base = (a_states, (T + t) * n) if save_states else (a_out, 0)
        L.launch("step", B * H * W, a_S, s_base, a_aff, a_off, a_y, y_base, int(save_states), a_n, n_base, blend, a_s,
                 a_sw, B, C, H, W, dilation)
        a_S, s_base = a_n, n_base
    return out, states


def _csr(L: _Launcher, offset: Tensor, B: int, H: int, W: int, dilation: int):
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
    a_off, a_counts, a_rowptr, a_cursor, a_ent = (L.arr(t) for t in (offset, counts, rowptr, cursor, ent))
    L.launch("list_targets", P, a_off, a_counts, a_rowptr, a_cursor, a_ent, B, H, W, dilation, 0)
    torch.cumsum(counts, 0, dtype=torch.int32, out=rowptr[1:])
    L.launch("list_targets", P, a_off, a_counts, a_rowptr, a_cursor, a_ent, B, H, W, dilation, 1)
    L.launch("sort_rows", P, a_rowptr, a_ent)
    return rowptr, ent


def _backward(grad_out, x, affinity, offset, sparse, sparse_weight, states, kernel_size, dilation, iterations, inject):
    if IMPORT_ERROR:
        raise RuntimeError(IMPORT_ERROR)
    grad_out, x, affinity, offset, states = (t.contiguous() for t in (grad_out, x, affinity, offset, states))
    B, C, H, W = x.shape
    T = iterations
    ga, go = torch.zeros_like(affinity), torch.zeros_like(offset)
    gs = None if sparse is None else torch.zeros_like(sparse)
    gsw = None if sparse_weight is None else torch.zeros_like(sparse_weight)
    if T == 0 or x.numel() == 0:
        return grad_out.clone(), ga, go, or_empty(gs, x), or_empty(gsw, x)
    _check_int32(x, kernel_size, T)
    L = _Launcher(x, (kernel_size,), "deformable_warp_kernels")
    mode = "before" if sparse is not None and inject == "before" else "after" if sparse is not None else None
    a = dict(aff=L.arr(affinity), off=L.arr(offset), ga=L.arr(ga), go=L.arr(go), states=L.arr(states), x=L.arr(x),
             s=L.arr(sparse), sw=L.arr(sparse_weight), gs=L.arr(gs), gsw=L.arr(gsw))
    steps = _steps_gather if torch.are_deterministic_algorithms_enabled() else _steps_scatter
    gx = steps(L, a, grad_out, x, offset, mode, B, C, H, W, T, dilation)
    return gx, ga, go, or_empty(gs, x), or_empty(gsw, x)


def _steps_scatter(L, a, grad_out, x, offset, mode, B, C, H, W, T, d):
    """The steps' state gradients by atomic scatter (param_grad with scatter on): returns dL/dx."""
    n, P = x.numel(), B * H * W
    # Two work planes: the one holding the gradient with respect to y_t, and the scatter target,
    # which must start at zero (blend_grad with clear re-zeroes it; otherwise a memset).
    planes = x.new_zeros((2, *x.shape))
    flat = [L.arr(planes[0]), L.arr(planes[1])]
    zeroed = [True, True]
    gx = torch.empty_like(x) if mode == "before" else torch.zeros_like(x)
    a_gx = L.arr(gx)
    g, gi = L.arr(grad_out), None  # the gradient with respect to y_t and its plane (None: grad_out)
    for t in range(T - 1, -1, -1):
        if mode == "after":  # through the blend after step t
            oi = 0 if gi != 0 else 1
            L.launch("blend_grad", P, g, a["states"], (T + t) * n, a["s"], a["sw"], flat[oi], a["gs"], a["gsw"], 0, C, H, W)
            g, gi, zeroed[oi] = flat[oi], oi, False
        ti = 0 if gi != 0 else 1
        if t == 0 and mode != "before":
            target = a_gx
        else:
            if not zeroed[ti]:
                planes[ti].zero_()
            target = flat[ti]
        L.launch("param_grad", P, a["states"], t * n, g, a["aff"], a["off"], a["ga"], a["go"], target, 1, B, C, H, W, d)
        if mode == "before":  # through the blend S_t = blend(x_t) before step t; x_t = y_{t-1} (x at t = 0)
            a_xt, xt_base = (a["x"], 0) if t == 0 else (a["states"], (T + t - 1) * n)
            di = 1 - ti
            dst = a_gx if t == 0 else flat[di]
            L.launch("blend_grad", P, target, a_xt, xt_base, a["s"], a["sw"], dst, a["gs"], a["gsw"], 1, C, H, W)
            g, gi, zeroed[ti], zeroed[di] = dst, di, True, False
        else:
            g, gi, zeroed[ti] = target, ti, False
    return gx


def _steps_gather(L, a, grad_out, x, offset, mode, B, C, H, W, T, d):
    """The steps' state gradients as gathers over the per-call CSR transpose (deterministic)."""
    n, P = x.numel(), B * H * W
    rowptr, ent = _csr(L, offset, B, H, W, d)
    a_rowptr, a_ent = L.arr(rowptr), L.arr(ent)
    weights = torch.empty(ent.shape, dtype=x.dtype, device=x.device)
    a_w = L.arr(weights)
    L.launch("entry_weights", P, a_rowptr, a_ent, a["aff"], a["off"], a_w, H, W, d)
    # The gradient flows through two work planes in turn (a step's gather reads one and writes
    # the other); the last step writes grad_x. The blends' gradients are fused into
    # gather_grad (before) or one blend_grad pass (after): no torch ops per step.
    work = x.new_empty((2, *x.shape)) if T > 1 or mode == "after" else None
    slots = [L.arr(work[0]), L.arr(work[1])] if work is not None else None
    gx = torch.empty_like(x)
    a_gx = L.arr(gx)
    g, g_slot = L.arr(grad_out), None  # the gradient with respect to y_t, and which work plane holds it
    for t in range(T - 1, -1, -1):
        if mode == "after":  # through the blend after step t
            out_slot = 0 if g_slot != 0 else 1
            L.launch("blend_grad", P, g, a["states"], (T + t) * n, a["s"], a["sw"], slots[out_slot], a["gs"], a["gsw"], 0,
                     C, H, W)
            g, g_slot = slots[out_slot], out_slot
        L.launch("param_grad", P, a["states"], t * n, g, a["aff"], a["off"], a["ga"], a["go"], g, 0, B, C, H, W, d)
        out_slot = 0 if g_slot != 0 else 1
        dst = a_gx if t == 0 else slots[out_slot]
        # S_t = blend(x_t) before the step, x_t = y_{t-1} (or x at t = 0)
        a_xt, xt_base = (a["x"], 0) if t == 0 else (a["states"], (T + t - 1) * n)
        L.launch("gather_grad", P, g, a_rowptr, a_ent, a_w, dst, int(mode == "before"), a_xt, xt_base, a["s"], a["sw"],
                 a["gs"], a["gsw"], B, C, H, W)
        g, g_slot = dst, out_slot
    return gx


OPS = register_deformable_ops("warp", _forward, _backward)
run = OPS.run
