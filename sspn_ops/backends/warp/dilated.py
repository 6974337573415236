"""The ``warp`` backend of ``dilated_propagate``: the kernels of dilated_kernels.py.

Launched on torch's current CUDA stream (launcher.py: cached recorded launches, parameters
set by name in place), every buffer allocated by torch, no host synchronisation inside the op,
so it is safe inside a CUDA graph capture. Runs on CUDA and on Warp's CPU device (serial: for
testing and machines without a compiler, not for speed).

Warp is imported, initialised and its kernels compiled only on first use, never by
``import sspn_ops``; Warp's kernel cache (~/.cache/warp) keeps compiled modules across
processes. ``first_call_seconds()`` reports how long the first call of each (dtype, device,
kernel configuration) took, kernel build or cache load included.
"""

from __future__ import annotations

from torch import Tensor

from ...spec.contract import check_dilated_call
from ..custom_op import DILATED, addresses, empty_c, empty_like_or_none, register
from . import tiles
from .launcher import IMPORT_ERROR, FirstCall, check_int32, context, first_call_seconds, run_chain

KERNELS = "dilated_kernels"
TILE_KERNELS = "dilated_tile_kernels"


__all__ = ["IMPORT_ERROR", "OPS", "first_call_seconds"]


def _flags(affinity: Tensor, kernel_size: int, center: str, confidence) -> tuple:
    """The runtime flags every kernel takes last: derived centre, current centre, confidence."""
    return (
        int(affinity.shape[1] == kernel_size * kernel_size - 1),
        int(center == "current"),
        int(confidence is not None),
    )


def _step_params(x: Tensor, affinity: Tensor, confidence, sparse_weight, flags: tuple) -> dict:
    """The parameters every step kernel of a call takes alike, one-step or staged, forward or
    backward: the weights' inputs, the sizes and the flags."""
    B, C, H, W = x.shape
    derived, current, has_conf = flags
    return dict(
        aff=affinity,
        conf=confidence,
        sw=sparse_weight,
        B=B,
        C=C,
        H=H,
        W=W,
        K=affinity.shape[1],
        derived=derived,
        current=current,
        has_conf=has_conf,
    )


def _tile_launch(x: Tensor, name: str, plan, kernel_size: int, padding: str, dilation: int, **params):
    """The recorded launch of staged-tile kernel `name` (dilated_tile_kernels.py) for `plan`
    with `params` and the tile grid set."""
    B, _, H, W = x.shape
    config = (kernel_size, int(padding == "zeros"), plan.steps, dilation, plan.th, plan.tw, int(x.is_cuda))
    blocks, tiles_y, tiles_x = plan.blocks(B, H, W)
    rec = context(x, TILE_KERNELS, config).recorded(name, blocks, tiled=True)
    rec.set(tiles_y=tiles_y, tiles_x=tiles_x, **params)
    return rec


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
    if IMPORT_ERROR:
        raise RuntimeError(IMPORT_ERROR)
    B, C, H, W = x.shape
    T = iterations
    check_int32(max(x.numel() * max(T, 1), affinity.numel()), x, T)  # before allocating
    out = empty_c(x)
    states = x.new_empty((T, *x.shape)) if save_states else None
    ctx = context(x, KERNELS, (kernel_size, int(padding == "zeros")))
    first = FirstCall.start(ctx)
    flags = _flags(affinity, kernel_size, center, confidence)
    derived, current, has_conf = flags
    has_sparse = sparse is not None
    before = has_sparse and inject == "before"
    dims = B * H * W
    plan = tiles.plan_for(H, W, kernel_size // 2 * dilation, T, x.element_size(), x.is_cuda)
    # Launches of the call: one a step, or plan.steps steps each (the list only when staged:
    # it costs a one-step call 8 tuples).
    n_launches = T if plan is None else -(-T // plan.steps)
    # The state buffer: saved states are one (T*B,C,H,W) buffer indexed by step.
    if save_states:
        S = states
    elif before:
        S = empty_c(x)
    else:
        S = x
    spare = empty_c(x) if not save_states and n_launches > 1 else None
    K = affinity.shape[1]

    def dst_of(li: int, t_last: int) -> tuple:
        """Where launch `li`, whose last step is t_last, writes: the output, a saved state, or
        (alternating so that the last launch writes `out` and none writes what it reads) spare."""
        if t_last == T - 1:
            return out, 0
        if save_states:
            return states, t_last + 1
        return (out, 0) if (n_launches - 1 - li) % 2 == 0 else (spare, 0)

    def tile_launches(st, shared: dict) -> None:
        rec = _tile_launch(
            x,
            "forward_steps",
            plan,
            kernel_size,
            padding,
            dilation,
            x0=x,
            sparse=sparse,
            states=states,
            T=T,
            save=int(save_states),
            has_sparse=int(has_sparse),
            inject_after=int(inject == "after"),
            **shared,
        )
        set_launch = rec.setter("S", "s_slot", "dst", "dst_slot", "t0", "steps")
        s_buf, s_slot = S, 0
        for li, (t0, n) in enumerate(_launch_steps(plan, T)):
            dst, slot = dst_of(li, t0 + n - 1)
            set_launch(s_buf, s_slot, dst, slot, t0, n)
            rec.launch(st)
            s_buf, s_slot = dst, slot

    def launches(st) -> None:
        if before:
            ctx.launch("blend", dims, st, x=x, sparse=sparse, sw=sparse_weight, out=S, C=C, H=H, W=W)  # into slot 0
        elif save_states:
            # Slot 0 is x itself. A torch copy on torch's current stream, which is `st` here (and
            # the capture stream while capturing): inside the call's graph, not one more
            # host-side operation per eager call.
            states[0].copy_(x)
        # Built here, not per call: a call whose launches replay as a graph never needs them.
        shared = _step_params(x, affinity, confidence, sparse_weight, flags)
        if plan is not None:
            tile_launches(st, shared)
            return
        step = ctx.recorded("forward_step", dims)
        step.set(x0=x, sparse=sparse, d=dilation, **shared)
        set_step = step.setter("S", "s_slot", "out", "o_slot", "do_blend")
        s_buf, s_slot = S, 0
        for t in range(T):
            dst, slot = dst_of(t, t)
            set_step(s_buf, s_slot, dst, slot, int(has_sparse and (inject == "after" or t + 1 < T)))
            step.launch(st)
            s_buf, s_slot = dst, slot

    run_chain(
        x,
        (
            "forward",
            ctx.key,
            plan,
            B,
            C,
            H,
            W,
            K,
            T,
            dilation,
            derived,
            current,
            has_conf,
            has_sparse,
            inject,
            save_states,
        ),
        addresses(x, affinity, confidence, sparse, sparse_weight, out, S, spare),
        launches,
    )
    first.done()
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
    if IMPORT_ERROR:
        raise RuntimeError(IMPORT_ERROR)
    B, C, H, W = x.shape
    T = iterations
    check_int32(max(x.numel() * max(T, 1), affinity.numel()), x, T)  # before allocating
    gx, ga = empty_c(x), empty_c(affinity)
    gq = empty_like_or_none(confidence)
    # Without sparse_grads, two planes fewer at the backward's peak (1-element stand-ins instead).
    gs, gsw = (empty_like_or_none(t) if sparse_grads else None for t in (sparse, sparse_weight))
    ctx = context(x, KERNELS, (kernel_size, int(padding == "zeros")))
    first = FirstCall.start(ctx)
    flags = _flags(affinity, kernel_size, center, confidence)
    derived, current, has_conf = flags
    has_sparse = int(sparse is not None)
    dims = B * H * W
    K = affinity.shape[1]
    plan = tiles.plan_for(H, W, kernel_size // 2 * dilation, T, x.element_size(), x.is_cuda)
    # hist[t] = dL/dS_{t+1} for t < T-1; dL/dS_T is grad_out itself, read in place (one
    # (B,C,H,W) plane per call less at the peak than a copy, unless grad_out was not contiguous
    # and BackendOps made a contiguous copy). The sweep fills hist from the last step down, and step 0 writes
    # dL/dS_0 into grad_x.
    hist = x.new_empty((T - 1, B, C, H, W)) if T > 1 else None
    wcp = x.new_empty((B, 1, H, W))
    geometry = dict(H=H, W=W, K=K, d=dilation, derived=derived)

    def tile_steps(st, shared: dict) -> None:
        rec = _tile_launch(
            x,
            "backward_steps",
            plan,
            kernel_size,
            padding,
            dilation,
            wcp=wcp,
            hist=hist,
            gx=gx,
            T=T,
            has_sparse=has_sparse,
            inject_after=int(inject == "after"),
            **shared,
        )
        set_launch = rec.setter("gin", "gin_slot", "t_hi", "steps")
        for t0, n in reversed(_launch_steps(plan, T)):
            t_hi = t0 + n - 1
            gin, gin_slot = (grad_out, 0) if t_hi == T - 1 else (hist, t_hi)
            set_launch(gin, gin_slot, t_hi, n)
            rec.launch(st)

    def launches(st) -> None:
        ctx.launch("centre_weight", dims, st, aff=affinity, conf=confidence, wc_out=wcp, has_conf=has_conf, **geometry)
        shared = _step_params(x, affinity, confidence, sparse_weight, flags)
        if plan is not None:
            tile_steps(st, shared)
        else:
            step_launches(st, shared)
        accumulate(st)

    def step_launches(st, shared: dict) -> None:
        step = ctx.recorded("backward_step", dims)
        step.set(wcp=wcp, d=dilation, **shared)
        set_step = step.setter("gin", "gin_slot", "gout", "gout_slot", "do_blend")
        for t in range(T - 1, -1, -1):
            gin, gin_slot = (grad_out, 0) if t == T - 1 else (hist, t)
            gout, slot = (gx, 0) if t == 0 else (hist, t - 1)
            set_step(gin, gin_slot, gout, slot, int(has_sparse and (inject == "after" or t + 1 < T)))
            step.launch(st)

    def accumulate(st) -> None:
        ctx.launch(
            "accumulate",
            dims,
            st,
            states=states,
            hist=hist,
            grad_out=grad_out,
            x=x,
            aff=affinity,
            conf=confidence,
            sparse=sparse,
            sw=sparse_weight,
            wcp=wcp,
            grad_x=gx,
            grad_aff=ga,
            grad_sparse=gs,
            grad_sw=gsw,
            T=T,
            B=B,
            C=C,
            has_sparse=has_sparse,
            sparse_grads=int(gs is not None),
            inject_after=int(inject == "after"),
            current=current,
            has_conf=has_conf,
            **geometry,
        )
        if has_conf:
            ctx.launch("confidence_grad", dims, st, aff=affinity, E=ga, grad_conf=gq, **geometry)
            ctx.launch("apply_confidence", dims, st, grad_aff=ga, conf=confidence, **geometry)

    run_chain(
        x,
        (
            "backward",
            ctx.key,
            plan,
            B,
            C,
            H,
            W,
            K,
            T,
            dilation,
            derived,
            current,
            has_conf,
            has_sparse,
            inject,
            gs is not None,
        ),
        addresses(grad_out, x, affinity, confidence, sparse, sparse_weight, states, gx, ga, gq, gs, gsw, hist, wcp),
        launches,
    )
    first.done()
    return gx, ga, gq, gs, gsw


def _launch_steps(plan, iterations: int) -> list:
    """(first step, steps) of each launch: one step each without a plan, else plan.steps each."""
    n = 1 if plan is None else plan.steps
    return [(t0, min(n, iterations - t0)) for t0 in range(0, iterations, n)]


OPS = register(DILATED, "warp", _forward, _backward, check_dilated_call)
