"""pytest-benchmark suite: the fused backends against the eager and compiled reference.

Workloads from sspn_ops.bench.workloads (the SSPN schedule and CSPN's 24 iterations), forward and
forward+backward. Peak memory of one extra run is stored in each benchmark's extra_info
(``--benchmark-json`` keeps it). Compare rows of one run only: the machines are shared.
"""

import pytest
import torch

from sspn_ops.backends.registry import BACKENDS
from sspn_ops.bench.call_cost import call_table, first_call
from sspn_ops.bench.harness import MODES, make_step
from sspn_ops.bench.memory import peak_memory
from sspn_ops.bench.workloads import WORKLOADS


def _impls():
    fused = [n for n, b in BACKENDS.items() if n != "reference" and b.unavailable_reason is None]
    base = fused + ["reference", "compiled"]
    return base + [f"{i}+graph" for i in base]


@pytest.mark.parametrize("impl", _impls())
@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("workload", list(WORKLOADS))
def test_propagation(benchmark, bench_config, workload, mode, impl):
    device = bench_config["device"]
    base = impl.split("+")[0]
    if impl.endswith("+graph") and device.type != "cuda":
        pytest.skip("CUDA graphs need --bench-device cuda")
    if base not in ("reference", "compiled") and not BACKENDS[base].runs_on(device.type):
        pytest.skip(f"{impl} does not run on {device}")
    if base == "warp" and device.type == "cpu":
        pytest.skip("Warp's CPU device is serial: a test device, not one to benchmark")
    wl = WORKLOADS[workload]
    inputs = wl.make_inputs(
        bench_config["batch"],
        bench_config["height"],
        bench_config["width"],
        device=device,
        requires_grad=(mode != "forward"),
    )
    raw = make_step(wl, impl, mode, inputs, device)

    def once():
        raw()
        if device.type == "cuda":
            torch.cuda.synchronize(device)

    once()  # compile / warm up outside the timing
    with peak_memory(device) as mem:
        once()
    benchmark.extra_info.update(
        {
            "workload": workload,
            "mode": mode,
            "impl": impl,
            "extra_peak_mib": mem.mib,
            "shape": f"{bench_config['batch']}x{bench_config['height']}x{bench_config['width']}",
        }
    )
    rounds = 3 if impl == "reference" else 10
    benchmark.pedantic(once, rounds=rounds, warmup_rounds=1, iterations=1)


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("name", list(call_table(torch.device("cpu"), "forward")))
def test_call_cost(benchmark, bench_config, mode, name):
    """The fixed cost of a call: a tiny input (8x8 on the CPU, 64x64 on CUDA), F.conv2d in the
    same group as the yardstick (sspn_ops/bench/call_cost.py)."""
    device = bench_config["device"]
    fn = call_table(device, mode)[name]

    def once():
        with torch.set_grad_enabled(mode != "forward"):
            fn()
        if device.type == "cuda":
            torch.cuda.synchronize(device)

    benchmark.group = f"call cost, {mode}"
    benchmark.extra_info.update({"call": name, "mode": mode})
    benchmark.pedantic(once, rounds=200, warmup_rounds=20, iterations=1)


def test_first_call(benchmark, bench_config):
    """import sspn_ops and the first forward and backward in a fresh process (one process per round)."""
    device = bench_config["device"]
    timings = {}

    def once():
        timings.update(first_call(str(device)))

    benchmark.pedantic(once, rounds=3, iterations=1)
    benchmark.extra_info.update({k: v for k, v in timings.items()})
