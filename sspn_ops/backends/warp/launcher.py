"""Warp kernel launches that cost microseconds of host time.

A propagation is a chain of short kernels (a 1/8-scale step runs for ~3 µs on an H100), so
the host work per launch decides whether an eager call keeps the GPU busy. A full
``wp.launch`` packs every argument (~20 µs); ``wp.from_torch`` builds a descriptor per tensor;
``wp.stream_from_torch`` builds a ``wp.Stream`` per call. Here, instead:

- :func:`context` caches, per (dtype, device, kernel module, compile-time configuration), the
  built kernels, the Warp device and a 1-element stand-in for absent inputs;
- :func:`stream` caches one ``wp.Stream`` per torch stream (torch's *current* stream, read
  through its raw handle, so every launch is ordered with the torch ops around it and a CUDA
  graph capture of the caller records it);
- :class:`Recorded` is one recorded launch (``record_cmd=True``) per (kernel, launch size),
  whose parameters are set *by name* and *in place*: an array parameter is a descriptor that
  stays where the launch's parameter block points, and setting it writes its data pointer and
  length; a scalar writes its value. No descriptor, argument list or Python object is made per
  launch. Buffers come from torch's allocator and stay owned by torch: a descriptor holds a
  raw address only, and torch's stream-ordered reuse makes freeing a tensor after its last
  launch safe, as for any torch op.

Warp is imported and initialised on first use, never by ``import sspn_ops``.
"""

from __future__ import annotations

import collections
import importlib
import importlib.util
import threading
import time
import warnings
from typing import Any, Optional

import torch
from torch import Tensor

IMPORT_ERROR: Optional[str] = (
    None
    if importlib.util.find_spec("warp")
    else ("warp-lang is not installed (pip install 'sspn_ops[warp]', which pins the tested warp-lang release)")
)
_FIRST_CALL: dict = {}
_CONTEXTS: dict = {}
_STREAMS: dict = {}
_LOCAL = threading.local()  # recorded launches are per thread: their parameter blocks are mutable


def get_warp():
    """The warp module, initialised once with warnings-only logging (Warp's banner and
    per-module load lines are info-level)."""
    import warp as wp

    if not getattr(get_warp, "ready", False):
        wp.config.log_level = wp.LOG_WARNING
        wp.init()
        get_warp.ready = True
    return wp


class Context:
    """The kernels of one kernel module for one dtype, device and compile-time configuration."""

    def __init__(self, like: Tensor, module: str, config: tuple):
        wp = get_warp()
        self.wp = wp
        self.dtype = {torch.float32: wp.float32, torch.float64: wp.float64}[like.dtype]
        self.device = wp.device_from_torch(like.device)
        mod = importlib.import_module(f".{module}", __package__)
        self.module = mod
        self.kernels = mod.kernels(self.dtype, *config)
        self.block = mod.BLOCK
        self.dummy = torch.zeros(1, device=like.device, dtype=like.dtype)
        self.int_dummy = torch.zeros(1, device=like.device, dtype=torch.int32)
        self.key = (str(like.dtype), str(like.device), module, config)
        self.is_cuda = like.is_cuda

    def recorded(self, name: str, dims: int, tiled: bool = False) -> "Recorded":
        """The cached recorded launch of kernel `name` over `dims` threads, or with `tiled` over
        `dims` blocks of the module's BLOCK threads (this thread's)."""
        cache = getattr(_LOCAL, "launches", None)
        if cache is None:
            cache = _LOCAL.launches = {}
        kernel = self.kernels[name]
        key = (kernel, self.device.alias, dims, tiled)
        rec = cache.get(key)
        if rec is None:
            rec = cache[key] = Recorded(self, kernel, dims, tiled)
        return rec

    def launch(self, name: str, dims: int, stream, **params: Any) -> None:
        """One launch of kernel `name` over `dims` threads with `params` set by name."""
        if dims == 0:
            return
        rec = self.recorded(name, dims)
        if len(params) != len(rec.arrays) + len(rec.scalars):  # a stale value would be used silently
            missing = (set(rec.arrays) | set(rec.scalars)) - set(params)
            raise TypeError(f"kernel {name} needs every parameter on a one-off launch; missing {sorted(missing)}")
        rec.set(**params)
        rec.launch(stream)


def check_int32(largest: int, x: Tensor, iterations: int, what: str = "") -> None:
    """The kernels index flat arrays with 32-bit offsets: `largest`, the element count of the
    largest buffer a call touches, must be below 2**31 (`what` adds the call's other sizes)."""
    if largest >= 2**31:
        raise ValueError(
            f"the warp backend indexes with 32-bit offsets; this call needs a buffer of {largest} elements "
            f"(x {tuple(x.shape)}{what}, {iterations} iterations): split the batch"
        )


def context(like: Tensor, module: str, config: tuple) -> Context:
    """The cached Context for `like`'s dtype and device (one dict read after the first call)."""
    key = (like.dtype, like.device, module, config)
    ctx = _CONTEXTS.get(key)
    if ctx is None:
        ctx = _CONTEXTS[key] = Context(like, module, config)
    return ctx


def stream(like: Tensor):
    """The wp.Stream of torch's current stream on `like`'s device (None on the CPU)."""
    if not like.is_cuda:
        return None
    index = like.get_device()
    handle = torch._C._cuda_getCurrentRawStream(index)
    s = _STREAMS.get((index, handle))
    if s is None:
        s = _STREAMS[(index, handle)] = get_warp().stream_from_torch(torch.cuda.current_stream(index))
    return s


class Recorded:
    """A recorded launch whose parameters are set by name, in place."""

    def __init__(self, ctx: Context, kernel, dims: int, tiled: bool = False):
        wp = ctx.wp
        args = kernel.adj.args
        inputs = []
        self.arrays: dict[str, int] = {}  # name -> parameter index, array parameters
        self.scalars: dict[str, int] = {}
        for i, a in enumerate(args):
            if wp.types.is_array(a.type):
                # A descriptor of its own per parameter (from_torch of a stand-in gives one of
                # the right element type), later pointed at each call's buffers.
                ints = a.type.dtype == wp.int32
                stand_in = ctx.int_dummy if ints else ctx.dummy
                inputs.append(wp.from_torch(stand_in, dtype=a.type.dtype, requires_grad=False, return_ctype=True))
                self.arrays[a.label] = i + 1  # params[0] is the launch bounds
            else:
                inputs.append(0)
                self.scalars[a.label] = i + 1
        # A tiled launch adds the block's lanes as a trailing dimension (one lane a block on
        # Warp's CPU device).
        launch = wp.launch_tiled if tiled else wp.launch
        self.launcher = launch(
            kernel,
            dim=[dims] if tiled else dims,
            inputs=inputs,
            device=ctx.device,
            block_dim=ctx.block,
            record_cmd=True,
        )
        self.params = self.launcher.params
        self.dummy = ctx.dummy
        self.name = kernel.key
        self._setters: dict = {}

    def set(self, **values: Any) -> None:
        """Sets parameters by name: tensors (contiguous; None for an absent input, which reads
        the 1-element stand-in) for array parameters, ints for the others."""
        self.setter(*values)(*values.values())

    def setter(self, *names: str):
        """A function setting these parameters from positional values, names resolved once per
        name tuple (the step loops call it directly: no keyword dict per step)."""
        fn = self._setters.get(names)
        if fn is None:
            for name in names:
                if name not in self.arrays and name not in self.scalars:
                    raise KeyError(f"kernel {self.name} has no parameter {name!r}")
            slots = tuple((name in self.arrays, self.arrays.get(name) or self.scalars[name]) for name in names)
            params, dummy = self.params, self.dummy

            def fn(*values):
                for (is_array, i), v in zip(slots, values):
                    if is_array:
                        t = dummy if v is None else v
                        desc = params[i]
                        desc.data = t.data_ptr()
                        desc.shape[0] = t.numel()
                    else:
                        params[i].value = v

            self._setters[names] = fn
        return fn

    def launch(self, stream) -> None:
        self.launcher.launch(stream)


# A call's chain of launches (a forward's T steps, a backward's T steps and accumulation) is
# captured once into a CUDA graph per (configuration, buffer addresses) and replayed: one graph
# launch instead of T kernel launches and their parameter updates, which on a GPU host cost
# ~5-10 µs each, more than a coarse step's kernel. The addresses are part of the key, so a
# replay does exactly what the launches would (torch's caching allocator hands a loop the same
# addresses call after call, so the replays hit). A shape whose addresses keep changing stops
# being captured after MAX_MISSES captures without a hit. Never used while the caller's stream
# is capturing (the launches then go into the caller's graph) nor on Warp's CPU device.
GRAPH_CALLS = True
MAX_GRAPHS = 8  # per shape: a few rotating buffer sets (double buffering, ping-pong)
MAX_MISSES = 16


# (shape key's first item, "replay" | "capture" | "direct") -> calls, over all threads (a
# backward runs on autograd's device thread): how often the per-call graphs hit.
_OUTCOMES: collections.Counter = collections.Counter()
_OUTCOMES_LOCK = threading.Lock()


def _count(kind: str, how: str) -> None:
    with _OUTCOMES_LOCK:
        _OUTCOMES[kind, how] += 1


class _Graphs:
    def __init__(self):
        self.by_shape: dict = {}  # shape key -> {address key: torch.cuda.CUDAGraph}
        self.misses: dict = {}  # shape key -> captures since the last hit
        self.side: dict = {}  # device index -> the capture stream


def run_chain(like: Tensor, shape_key: tuple, addresses: tuple, launches) -> None:
    """Runs `launches(stream)` (the call's chain of launches on the given wp.Stream), as a
    replay of its CUDA graph when one is cached for (shape_key, addresses), else captured."""
    if not (GRAPH_CALLS and like.is_cuda) or torch.cuda.is_current_stream_capturing():
        launches(stream(like))
        return
    graphs = getattr(_LOCAL, "graphs", None)
    if graphs is None:
        graphs = _LOCAL.graphs = _Graphs()
    cached = graphs.by_shape.get(shape_key)
    if cached is None:
        # A shape's first call launches directly: it builds or loads the kernels, the recorded
        # launches and the stand-ins, none of which may happen inside a capture.
        graphs.by_shape[shape_key] = {}
        _count(shape_key[0], "direct")
        launches(stream(like))
        return
    g = cached.get(addresses)
    if g is not None:
        graphs.misses[shape_key] = 0
        _count(shape_key[0], "replay")
        g.replay()  # on torch's current stream
        return
    misses = graphs.misses.get(shape_key, 0)
    if misses >= MAX_MISSES:
        _count(shape_key[0], "direct")
        launches(stream(like))
        return
    graphs.misses[shape_key] = misses + 1
    _count(shape_key[0], "capture")
    index = like.get_device()
    side = graphs.side.get(index)
    if side is None:
        side = graphs.side[index] = torch.cuda.Stream(index)
    g = torch.cuda.CUDAGraph()
    with torch.cuda.stream(side):
        st = stream(like)  # registered with Warp before the capture, which must only record launches
        # thread_local: other threads' CUDA calls during the capture are not errors; nothing
        # here allocates, so the graph's memory pool stays empty.
        try:
            g.capture_begin(capture_error_mode="thread_local")
            try:
                launches(st)
            finally:
                g.capture_end()
        except RuntimeError as exc:  # a capture this CUDA setup refuses: launch directly from now on
            graphs.misses[shape_key] = MAX_MISSES
            warnings.warn(
                f"sspn_ops: capturing a call's launches as a CUDA graph failed ({exc}); launching them "
                "one by one for this shape",
                RuntimeWarning,
                stacklevel=3,
            )
            launches(stream(like))
            return
    if len(cached) >= MAX_GRAPHS:
        cached.pop(next(iter(cached)))
    cached[addresses] = g
    g.replay()


def clear_graphs() -> None:
    """Drops this thread's cached call graphs."""
    _LOCAL.graphs = _Graphs()


def graph_outcomes(reset: bool = False) -> dict:
    """How CUDA calls ran, over all threads: {(kind, e.g. "forward" or "backward", "replay" |
    "capture" | "direct"): calls}; `reset` starts the count again."""
    with _OUTCOMES_LOCK:
        out = dict(_OUTCOMES)
        if reset:
            _OUTCOMES.clear()
    return out


class FirstCall:
    """Times a configuration's very first call (kernel build or cache load included). Made by
    :meth:`start`, which every later call answers with one shared instance that does nothing."""

    def __init__(self, ctx: Optional[Context]):
        self.first = ctx is not None
        if ctx is not None:
            self.key, self.is_cuda = ctx.key, ctx.is_cuda
            self.t0 = time.perf_counter()

    @staticmethod
    def start(ctx: Context) -> "FirstCall":
        return _LATER_CALL if ctx.key in _FIRST_CALL else FirstCall(ctx)

    def done(self) -> None:
        if self.first:
            # Only on the very first call, and never while a CUDA graph is being captured: wait
            # for the kernels so that the time includes their build.
            if self.is_cuda and not torch.cuda.is_current_stream_capturing():
                torch.cuda.current_stream().synchronize()
            _FIRST_CALL[self.key] = time.perf_counter() - self.t0


_LATER_CALL = FirstCall(None)


def first_call_seconds() -> dict:
    """Seconds the first call took per (dtype, device, kernel module, configuration)."""
    return dict(_FIRST_CALL)


def clear_recorded() -> int:
    """Drops this thread's recorded launches (they hold no tensors); returns how many."""
    cache = getattr(_LOCAL, "launches", None)
    n = 0 if cache is None else len(cache)
    _LOCAL.launches = {}
    return n
