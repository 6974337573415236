"""The ``warp`` backend: the kernels of warp_kernels.py as custom ops (custom_op.py).

Launched on torch's current CUDA stream, every buffer allocated by torch, no host
synchronisation inside the op, so it is safe inside a CUDA graph capture. Runs on CUDA and on
Warp's CPU device (serial: for testing and machines without a compiler, not for speed).

Warp is imported, initialised and its kernels compiled only on first use, never by
``import sspn_ops``; Warp's kernel cache (~/.cache/warp) keeps compiled modules across
processes. ``first_call_seconds()`` reports how long the first call of each (dtype, device,
kernel configuration) took, kernel build or cache load included.
"""
from __future__ import annotations

import importlib
import importlib.util
import threading
import time
from typing import Optional

import torch
from torch import Tensor

from .custom_op import empty_like_or_none, or_empty, register_propagate_ops

IMPORT_ERROR: Optional[str] = None if importlib.util.find_spec("warp") else (
    "warp-lang is not installed (pip install warp-lang; see README)"
)

_FIRST_CALL: dict = {}
# Recorded launches per thread, keyed by (kernel, device, launch size): replaying one with new
# parameters costs a few microseconds of Python instead of the ~20 of a full wp.launch, which
# matters because a propagation is a chain of short kernels (README, "GPU").
_RECORDED = threading.local()


def _warp():
    import warp as wp

    if not getattr(_warp, "ready", False):
        # Warp's start-up banner and per-module load lines are info-level: keep warnings only.
        wp.config.log_level = wp.LOG_WARNING
        wp.init()
        _warp.ready = True
    return wp


class _Launcher:
    """Launches kernels of one dtype on one device, on torch's current stream."""

    def __init__(self, like: Tensor, config: tuple, kernel_module: str = "warp_kernels"):
        """`kernel_module` (warp_kernels, deformable_warp_kernels) has BLOCK and kernels(dtype,
        *config); it is imported here, on first use, because importing it imports Warp."""
        wp = _warp()
        self.wp = wp
        self.dtype = {torch.float32: wp.float32, torch.float64: wp.float64}[like.dtype]
        self.device = wp.device_from_torch(like.device)
        self.stream = wp.stream_from_torch(torch.cuda.current_stream(like.device)) if like.is_cuda else None
        key = (str(like.dtype), str(like.device), config)
        t0 = time.perf_counter()
        module = importlib.import_module(f".{kernel_module}", __package__)
        self.block = module.BLOCK
        self.k = module.kernels(self.dtype, *config)
        self.first = key not in _FIRST_CALL
        self.key, self.t0 = key, t0
        self.dummy = _dummy(like)
        self.alive: list[Tensor] = []

    def arr(self, t: Optional[Tensor]):
        """A flat Warp view of a contiguous tensor (the kernels index with 32-bit offsets);
        int32 tensors become int32 arrays, the others the launcher's float type."""
        flat = (self.dummy if t is None else t).view(-1)
        dtype = self.wp.int32 if flat.dtype == torch.int32 else self.dtype
        desc = self.wp.from_torch(flat, dtype=dtype, requires_grad=False, return_ctype=True)
        # The descriptor would hold the tensor (its _ref) for as long as the cached recorded
        # launch keeps it as a parameter, i.e. until the next call at that shape: every
        # buffer of a call would outlive it. The launcher (one per call) holds it instead;
        # freeing it afterwards is safe as for any torch op (reuse is stream-ordered).
        self.alive.append(flat)
        desc._ref = None
        return desc

    def launch(self, name: str, dims, *args) -> None:
        if dims == 0:
            return
        self.recorded(name, dims, args).launch(self.stream)

    def recorded(self, name: str, dims, args):
        """The recorded launch of kernel `name` over `dims`, its parameters set to `args`."""
        cache = getattr(_RECORDED, "launches", None)
        if cache is None:
            cache = _RECORDED.launches = {}
        key = (self.k[name], self.device.alias, dims)
        rec = cache.get(key)
        if rec is None:
            rec = cache[key] = self.wp.launch(self.k[name], dim=dims, inputs=list(args), device=self.device, block_dim=self.block,
                                              record_cmd=True)
        else:
            for i, v in enumerate(args):
                rec.set_param_at_index_from_ctype(i, v)
        return rec

    def done(self) -> None:
        if self.first:
            # Only on a configuration's very first call, and never while a CUDA graph is being
            # captured: wait for the kernels so that the reported time includes their build.
            if self.device.is_cuda and not torch.cuda.is_current_stream_capturing():
                torch.cuda.current_stream().synchronize()
            _FIRST_CALL[self.key] = time.perf_counter() - self.t0


_DUMMIES: dict = {}


def _dummy(like: Tensor) -> Tensor:
    """A 1-element stand-in for absent optional inputs, made once per device and dtype (making
    it per call would be one more kernel launch per call)."""
    key = (like.device, like.dtype)
    t = _DUMMIES.get(key)
    if t is None:
        t = _DUMMIES[key] = torch.zeros(1, device=like.device, dtype=like.dtype)
    return t


def first_call_seconds() -> dict:
    """Seconds the first call took per (dtype, device): kernel build or cache load included."""
    return dict(_FIRST_CALL)


def _flags(affinity: Tensor, kernel_size: int, center: str, confidence) -> tuple:
    """The runtime flags every kernel takes last: derived centre, current centre, confidence."""
    return int(affinity.shape[1] == kernel_size * kernel_size - 1), int(center == "current"), int(confidence is not None)


def _check_int32(x: Tensor, affinity: Tensor, iterations: int) -> None:
    """The kernels index with 32-bit offsets: every buffer must hold fewer than 2**31 elements."""
    largest = max(x.numel() * max(iterations, 1), affinity.numel())
    if largest >= 2**31:
        raise ValueError(f"the warp backend indexes with 32-bit offsets; this call needs a buffer of {largest} "
                         f"elements (x {tuple(x.shape)}, {iterations} iterations): split the batch")


def _contiguous(*ts):
    return [None if t is None else t.contiguous() for t in ts]


def _forward(x, affinity, confidence, sparse, sparse_weight, kernel_size, dilation, iterations, center, padding, inject, save_states):
    if IMPORT_ERROR:
        raise RuntimeError(IMPORT_ERROR)
    x, affinity, confidence, sparse, sparse_weight = _contiguous(x, affinity, confidence, sparse, sparse_weight)
    B, C, H, W = x.shape
    T = iterations
    out = torch.empty_like(x)
    states = x.new_empty((T, *x.shape)) if save_states else x.new_empty(0)
    if T == 0 or x.numel() == 0:
        out.copy_(x)
        return out, states
    _check_int32(x, affinity, T)
    L = _Launcher(x, (kernel_size, int(padding == "zeros")))
    flags = _flags(affinity, kernel_size, center, confidence)
    has_sparse = sparse is not None
    dims = B * H * W
    K = affinity.shape[1]
    a_x, a_aff, a_q, a_s, a_sw = (L.arr(t) for t in (x, affinity, confidence, sparse, sparse_weight))
    # Buffers as (array, slot): the saved states are one (T*B,C,H,W) array indexed by step.
    a_out = L.arr(out)
    states4 = L.arr(states) if save_states else None
    if save_states:
        S = (states4, 0)
    elif has_sparse and inject == "before":
        S = (L.arr(torch.empty_like(x)), 0)
    else:
        S = (a_x, 0)
    if has_sparse and inject == "before":
        L.launch("blend", dims, a_x, a_s, a_sw, S[0], C, H, W)  # into slot 0 of S
    elif save_states:
        states[0].copy_(x)
    spare = (L.arr(torch.empty_like(x)), 0) if not save_states and T > 1 else None
    step = None
    for t in range(T):
        if t == T - 1:
            dst = (a_out, 0)
        elif save_states:
            dst = (states4, t + 1)
        else:  # alternate so that the last step writes `out` and no step writes what it reads
            dst = (a_out, 0) if (T - 1 - t) % 2 == 0 else spare
        do_blend = int(has_sparse and (inject == "after" or t + 1 < T))
        if step is None:
            step = L.recorded("forward_step", dims, (S[0], S[1], a_x, a_aff, a_q, a_s, a_sw, dst[0], dst[1], B, C, H, W,
                                                     K, dilation, do_blend, *flags))
        else:  # only the state, the destination and the blend flag change from step to step
            for i, v in ((0, S[0]), (1, S[1]), (7, dst[0]), (8, dst[1]), (15, do_blend)):
                step.set_param_at_index_from_ctype(i, v)
        step.launch(L.stream)
        S = dst
    L.done()
    return out, states


def _backward(grad_out, x, affinity, confidence, sparse, sparse_weight, states, kernel_size, dilation, iterations, center, padding, inject,
              sparse_grads):
    if IMPORT_ERROR:
        raise RuntimeError(IMPORT_ERROR)
    grad_out, x, affinity, confidence, sparse, sparse_weight = _contiguous(grad_out, x, affinity, confidence, sparse, sparse_weight)
    B, C, H, W = x.shape
    T = iterations
    gx, ga = torch.empty_like(x), torch.empty_like(affinity)
    gq = empty_like_or_none(confidence)
    # Without sparse_grads, two planes fewer at the backward's peak (1-element dummies instead).
    gs, gsw = (empty_like_or_none(t) if sparse_grads else None for t in (sparse, sparse_weight))
    if T == 0 or x.numel() == 0:
        gx.copy_(grad_out)
        for g in (ga, gq, gs, gsw):
            if g is not None:
                g.zero_()
        return gx, ga, or_empty(gq, x), or_empty(gs, x), or_empty(gsw, x)
    _check_int32(x, affinity, T)
    L = _Launcher(x, (kernel_size, int(padding == "zeros")))
    derived, current, _ = flags = _flags(affinity, kernel_size, center, confidence)
    has_conf, has_sparse = int(confidence is not None), int(sparse is not None)
    dims = B * H * W
    K = affinity.shape[1]
    # hist[t] = dL/dS_{t+1} for t < T-1; dL/dS_T is grad_out itself, read in place (one
    # (B,C,H,W) plane per call less at the peak than a copy, unless grad_out was not contiguous
    # and _contiguous copied it). The sweep fills hist from the last step down, and step 0
    # writes dL/dS_0 into grad_x.
    hist4 = L.arr(x.new_empty((T - 1, B, C, H, W)) if T > 1 else None)
    a_go = L.arr(grad_out)
    wcp = x.new_empty((B, 1, H, W))
    a_aff, a_q, a_sw = L.arr(affinity), L.arr(confidence), L.arr(sparse_weight)
    L.launch("centre_weight", dims, a_aff, a_q, L.arr(wcp), H, W, K, dilation, derived, has_conf)
    a_wcp, a_gx = L.arr(wcp), L.arr(gx)
    step = None
    for t in range(T - 1, -1, -1):
        do_blend = int(has_sparse and (inject == "after" or t + 1 < T))
        gin, gin_slot = (a_go, 0) if t == T - 1 else (hist4, t)
        gout, slot = (a_gx, 0) if t == 0 else (hist4, t - 1)
        if step is None:
            step = L.recorded("backward_step", dims, (gin, gin_slot, a_wcp, a_aff, a_q, a_sw, gout, slot, B, C, H, W,
                                                      K, dilation, do_blend, *flags))
        else:
            for i, v in ((0, gin), (1, gin_slot), (6, gout), (7, slot), (14, do_blend)):
                step.set_param_at_index_from_ctype(i, v)
        step.launch(L.stream)
    states4 = L.arr(states.contiguous())
    a_ga = L.arr(ga)
    L.launch("accumulate", dims, states4, hist4, a_go, L.arr(x), a_aff, a_q, L.arr(sparse), a_sw, a_wcp, a_gx, a_ga,
             L.arr(gs), L.arr(gsw), T, B, C, H, W, K, dilation, has_sparse, int(gs is not None), int(inject == "after"),
             *flags)
    if has_conf:
        L.launch("confidence_grad", dims, a_aff, a_ga, L.arr(gq), H, W, K, dilation, derived)
        L.launch("apply_confidence", dims, a_ga, a_q, H, W, K, dilation, derived)
    L.done()
    return gx, ga, or_empty(gq, x), or_empty(gs, x), or_empty(gsw, x)


OPS = register_propagate_ops("warp", _forward, _backward)
run = OPS.run
