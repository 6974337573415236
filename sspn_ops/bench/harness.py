"""The comparison behind ``sspn-ops bench``: every implementation of a workload, timed side by
side in one process, forward and forward+backward, with peak memory.

Implementations: ``cpu`` (or any backend name), ``reference`` (eager PyTorch) and ``compiled``
(``torch.compile(fullgraph=True)`` of the reference). Ratios are against the eager reference and
the compiled reference of the same run; medians of `repeat` runs after `warmup` runs.
"""

from __future__ import annotations

import platform
import statistics
import time
from dataclasses import asdict, dataclass
from functools import partial
from typing import Callable, Optional, Sequence

import torch

from ..ops.dilated import dilated_propagate
from ..spec import reference
from .memory import peak_memory
from .workloads import WORKLOADS, Workload, trainable_tensors

MODES = ("forward", "forward+backward")
BASELINES = ("reference", "compiled")


@dataclass
class Measurement:
    workload: str
    mode: str
    impl: str
    median_ms: float
    min_ms: float
    runs: int
    peak_mib: Optional[float]


def machine_description(device: torch.device) -> str:
    """The machine a table was measured on: CPU model and threads, or the GPU's name."""
    if device.type == "cuda":
        return f"{torch.cuda.get_device_name(device)}, torch {torch.__version__}, warp {_warp_version()}"
    model = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return f"{model}, {torch.get_num_threads()} torch threads, torch {torch.__version__}"


def _warp_version() -> str:
    try:
        import warp

        return warp.__version__
    except ImportError:
        return "not installed"


def _propagate_fn(impl: str) -> Callable:
    if impl == "reference" or impl == "compiled":
        return reference.dilated_propagate
    return partial(dilated_propagate, backend=impl)


def make_runner(workload: Workload, impl: str) -> Callable[[dict], torch.Tensor]:
    prop = _propagate_fn(impl)

    def run(inputs: dict) -> torch.Tensor:
        return workload.run(prop, inputs)

    return torch.compile(run, fullgraph=True) if impl == "compiled" else run


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def wall_times(fn: Callable[[], None], device: torch.device, repeat: int, warmup: int) -> list[float]:
    """Milliseconds of wall time of each of `repeat` calls of `fn` after `warmup`, the device
    synchronised after each (host time included: what an eager caller waits)."""
    for _ in range(warmup):
        fn()
    sync(device)
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        sync(device)
        times.append((time.perf_counter() - t0) * 1e3)
    return times


def one_line(exc: BaseException) -> str:
    """An exception as one table cell: its type and the first line of its message."""
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0]}" if text else type(exc).__name__


def cuda_event_times(fn: Callable[[], None], repeat: int, warmup: int = 3) -> list[float]:
    """Milliseconds of GPU time of each of `repeat` calls of `fn` after `warmup`, from CUDA
    events around each call on torch's current stream (no host time between calls counted)."""
    for _ in range(warmup):
        fn()
    torch.cuda.synchronize()
    times = []
    for _ in range(repeat):
        a, b = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        a.record()
        fn()
        b.record()
        b.synchronize()
        times.append(a.elapsed_time(b))
    return times


def captured(once: Callable[[], None], device: torch.device) -> Callable[[], None]:
    """`once` captured into a CUDA graph (after two warm-up runs on a side stream); replays it."""
    stream = torch.cuda.Stream(device)
    stream.wait_stream(torch.cuda.current_stream(device))
    with torch.cuda.stream(stream):
        once()
        once()
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph, stream=stream):
            once()
    torch.cuda.current_stream(device).wait_stream(stream)
    return graph.replay


def make_step(workload: Workload, impl: str, mode: str, inputs: dict, device: torch.device) -> Callable[[], None]:
    """One run of `workload` by `impl` in `mode` ("forward" under no_grad, or forward and the
    gradients of every trainable input), as a callable. ``impl`` may end in "+graph" (CUDA
    only): the whole run is captured once into a CUDA graph and the callable replays it, which
    removes the per-launch host cost."""
    graphed = impl.endswith("+graph")
    run = make_runner(workload, impl[: -len("+graph")] if graphed else impl)
    params = trainable_tensors(inputs)

    def once() -> None:
        if mode == "forward":
            with torch.no_grad():
                run(inputs)
        else:
            out = run(inputs)
            torch.autograd.grad(out, params, torch.ones_like(out))

    if not graphed:
        return once
    if device.type != "cuda":
        raise ValueError(f"{impl!r} needs a CUDA device, got {device}")
    return captured(once, device)


def measure(
    workload: Workload, impl: str, mode: str, inputs: dict, *, repeat: int, warmup: int, device: torch.device
) -> Measurement:
    """Times one implementation of one workload in one mode (medians of `repeat` runs after
    `warmup`); peak memory from one extra run."""
    once = make_step(workload, impl, mode, inputs, device)
    times = wall_times(once, device, repeat, warmup)
    with peak_memory(device) as mem:
        once()
    return Measurement(workload.name, mode, impl, statistics.median(times), min(times), repeat, mem.mib)


def run_comparison(
    *,
    workloads: Sequence[str] = ("sspn", "cspn"),
    impls: Sequence[str] = ("cpu", "reference", "compiled"),
    modes: Sequence[str] = MODES,
    batch: int = 1,
    height: int = 640,
    width: int = 960,
    device: str = "cpu",
    repeat: int = 10,
    warmup: int = 2,
    progress: bool = True,
) -> list[Measurement]:
    """Measures every (workload, mode, impl); returns the measurements in that order."""
    from tqdm.auto import tqdm

    dev = torch.device(device)
    tasks = [(w, m, i) for w in workloads for m in modes for i in impls]
    results = []
    bar = tqdm(tasks, disable=not progress, unit="run", dynamic_ncols=True)
    for w, m, i in bar:
        bar.set_description(f"{w} {m} {i}" + (" (compiling)" if i == "compiled" else ""))
        wl = WORKLOADS[w]
        inputs = wl.make_inputs(batch, height, width, device=dev, requires_grad=(m != "forward"))
        # The eager reference is slow and its ratio is stable: fewer repeats keep the run short.
        reps = max(1, repeat // 3) if i == "reference" and dev.type == "cpu" else repeat
        results.append(measure(wl, i, m, inputs, repeat=reps, warmup=warmup, device=dev))
    return results


def format_table(results: Sequence[Measurement], title: str) -> str:
    """A plain-text table with speed-ups against the eager and compiled reference of the same run."""
    base = {(r.workload, r.mode, r.impl): r.median_ms for r in results}
    header = ["workload", "mode", "impl", "median ms", "min ms", "vs eager", "vs compiled", "extra peak MiB"]
    rows = []
    for r in results:
        ratios = []
        for b in BASELINES:
            ref = base.get((r.workload, r.mode, b))
            ratios.append(f"{ref / r.median_ms:.1f}x" if ref else "-")
        mem = "-" if r.peak_mib is None else f"{r.peak_mib:.0f}"
        rows.append([r.workload, r.mode, r.impl, f"{r.median_ms:.2f}", f"{r.min_ms:.2f}", *ratios, mem])
    widths = [max(len(h), *(len(row[k]) for row in rows)) if rows else len(h) for k, h in enumerate(header)]
    lines = [title, "  ".join(h.ljust(w) for h, w in zip(header, widths)), "  ".join("-" * w for w in widths)]
    lines += ["  ".join(c.ljust(w) for c, w in zip(row, widths)) for row in rows]
    return "\n".join(lines)


def to_dicts(results: Sequence[Measurement]) -> list[dict]:
    return [asdict(r) for r in results]
