"""What a call costs beyond its kernels: host time per call on a tiny input against
``F.conv2d`` in the same process, and the first call in a fresh process.

On an input so small that the kernels' work is negligible (8x8 on the CPU, 64x64 on a GPU),
the wall time of a call is its fixed cost: argument checks, dispatch, allocations, launches.
``F.conv2d`` on the same input is the yardstick of what a torch op costs there. The
measurements are interleaved (every implementation once per round, medians over rounds), so a
noisy shared machine shifts all of them alike and the ratios hold.
"""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass
from typing import Callable, Optional

import torch
import torch.nn.functional as F

from ..backends.cpu import dilated as cpu_backend
from ..backends.registry import select_backend
from ..backends.warp import dilated as warp_backend
from ..ops.deformable import deformable_propagate
from ..ops.dilated import dilated_propagate


@dataclass
class CallCost:
    name: str  # what was called
    mode: str  # "forward" or "forward+backward"
    us: float  # median microseconds per call
    ratio: float  # against F.conv2d in the same mode


def _inputs(size: int, device: torch.device, grad: bool) -> dict:
    g = torch.Generator().manual_seed(0)
    t = {
        "x": torch.rand(1, 1, size, size, generator=g),
        "affinity": torch.rand(1, 8, size, size, generator=g) / 8,
        "confidence": torch.rand(1, 1, size, size, generator=g),
        "sparse": torch.rand(1, 1, size, size, generator=g),
        "sparse_weight": (torch.rand(1, 1, size, size, generator=g) < 0.1).float(),
        "weight": torch.rand(1, 1, 3, 3, generator=g),
        "aff9": torch.rand(1, 9, size, size, generator=g) / 9,
        "offset": torch.randn(1, 18, size, size, generator=g),
    }
    trainable = ("x", "affinity", "weight", "aff9", "offset")
    return {k: v.to(device).requires_grad_(grad and k in trainable) for k, v in t.items()}


def _calls(t: dict, backend: str) -> dict[str, Callable]:
    """Each measured call on the inputs `t`, by name."""
    x, a, q, s, sw = t["x"], t["affinity"], t["confidence"], t["sparse"], t["sparse_weight"]
    calls = {
        "F.conv2d": lambda: F.conv2d(x, t["weight"], padding=1),
        "dilated_propagate": lambda: dilated_propagate(x, a),
        "dilated_propagate, conf+sparse, 8 it": lambda: dilated_propagate(
            x, a, confidence=q, sparse=s, sparse_weight=sw, iterations=8
        ),
        "deformable_propagate": lambda: deformable_propagate(x, t["aff9"], t["offset"]),
    }
    ops = {"cpu": cpu_backend.OPS, "warp": warp_backend.OPS}.get(backend)
    if ops is not None:
        # The registered custom op with its autograd, called as the traced path calls it: what
        # every eager call cost before the fast path.
        calls["dilated_propagate via torch.library"] = lambda: ops.run(
            (x, a, None, None, None), (3, 1, 1, "current", "zeros", "after"), path="custom-op"
        )
    return calls


def _backward_of(fn: Callable, t: dict) -> Callable:
    params = [v for v in t.values() if v.requires_grad]

    def step():
        torch.autograd.grad(fn().sum(), params, allow_unused=True)

    return step


def call_table(device: torch.device, mode: str, size: Optional[int] = None) -> dict[str, Callable[[], None]]:
    """The measured calls by name, F.conv2d first, on a (1,1,size,size) input (default 8 on the
    CPU, 64 on CUDA); with mode "forward+backward" each also computes its input gradients (run
    them with grad enabled, "forward" ones under no_grad)."""
    size = size or (8 if device.type == "cpu" else 64)
    t = _inputs(size, device, grad=mode != "forward")
    calls = _calls(t, select_backend(None, device).name)
    if mode != "forward":
        calls = {k: _backward_of(f, t) for k, f in calls.items()}
    return calls


def host_overhead(
    device: str = "cpu", size: Optional[int] = None, number: int = 200, rounds: int = 15, threads: Optional[int] = 1
) -> list[CallCost]:
    """Median microseconds per call of each call of `call_table`, forward (no grad) and
    forward+backward."""
    dev = torch.device(device)
    if threads is not None and dev.type == "cpu":
        torch.set_num_threads(threads)
    results = []
    for mode in ("forward", "forward+backward"):
        calls = call_table(dev, mode, size)
        per = {k: [] for k in calls}
        sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
        with torch.set_grad_enabled(mode != "forward"):
            for f in calls.values():  # warm up: first-call work stays out of the numbers
                for _ in range(5):
                    f()
            sync()
            for _ in range(rounds):
                for name, f in calls.items():
                    t0 = time.perf_counter()
                    for _ in range(number):
                        f()
                    sync()
                    per[name].append((time.perf_counter() - t0) / number * 1e6)
        med = {k: statistics.median(v) for k, v in per.items()}
        results += [CallCost(k, mode, v, v / med["F.conv2d"]) for k, v in med.items()]
    return results


_FIRST_CALL_SCRIPT = """
import json, sys, time
t0 = time.perf_counter()
import torch
t1 = time.perf_counter()
import sspn_ops
t2 = time.perf_counter()
dev = torch.device(sys.argv[1])
x = torch.rand(1, 1, 16, 16, device=dev, requires_grad=True)
a = (torch.rand(1, 8, 16, 16, device=dev) / 8).requires_grad_()
if dev.type == "cuda":
    torch.cuda.synchronize()  # the CUDA context is not the op's to pay for
t3 = time.perf_counter()
out = sspn_ops.dilated_propagate(x, a, iterations=2)
if dev.type == "cuda":
    torch.cuda.synchronize()
t4 = time.perf_counter()
out.sum().backward()
if dev.type == "cuda":
    torch.cuda.synchronize()
t5 = time.perf_counter()
print(json.dumps({"import torch": t1 - t0, "import sspn_ops": t2 - t1, "first forward": t4 - t3,
                  "first backward": t5 - t4, "dynamo imported": "torch._dynamo" in sys.modules}))
"""


def first_call(device: str = "cpu") -> dict:
    """Seconds of a fresh process: ``import torch``, ``import sspn_ops`` after it, the first
    forward and the first backward of a small call (on CUDA after the CUDA context exists;
    Warp's kernel cache as it is: run twice to see it warm)."""
    out = subprocess.run([sys.executable, "-c", _FIRST_CALL_SCRIPT, device], capture_output=True, text=True)
    if out.returncode != 0:
        raise RuntimeError(f"the first-call process failed: {out.stderr.strip().splitlines()[-1:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def format_call_costs(results: list[CallCost], title: str) -> str:
    width = max(len(r.name) for r in results)
    lines = [
        title,
        f"{'call':<{width}}  {'mode':<16}  {'µs/call':>9}  {'vs F.conv2d':>11}",
        f"{'-' * width}  {'-' * 16}  {'-' * 9}  {'-' * 11}",
    ]
    lines += [f"{r.name:<{width}}  {r.mode:<16}  {r.us:9.1f}  {r.ratio:10.1f}x" for r in results]
    return "\n".join(lines)


def format_first_call(timings: dict, label: str) -> str:
    parts = ", ".join(f"{k} {v:.3f} s" for k, v in timings.items() if isinstance(v, float))
    return f"first call in a fresh process ({label}): {parts}; torch._dynamo imported: {timings['dynamo imported']}"
