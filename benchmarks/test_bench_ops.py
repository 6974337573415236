"""pytest-benchmark suite: the fused backends against the eager and compiled reference.

Workloads from sspn_ops.workloads (the SSPN schedule and CSPN's 24 iterations), forward and
forward+backward. Peak memory of one extra run is stored in each benchmark's extra_info
(``--benchmark-json`` keeps it). Compare rows of one run only: the machines are shared.
"""
import pytest
import torch

from sspn_ops.backends import BACKENDS
from sspn_ops.bench import MODES, make_runner
from sspn_ops.memory import peak_memory
from sspn_ops.workloads import WORKLOADS, trainable_tensors

_compiled = {}


def _impls():
    fused = [n for n, b in BACKENDS.items() if n != "reference" and b.unavailable_reason is None]
    return fused + ["reference", "compiled"]


@pytest.mark.parametrize("impl", _impls())
@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("workload", list(WORKLOADS))
def test_propagation(benchmark, bench_config, workload, mode, impl):
    device = bench_config["device"]
    if impl not in ("reference", "compiled") and not BACKENDS[impl].runs_on(device.type):
        pytest.skip(f"{impl} does not run on {device}")
    wl = WORKLOADS[workload]
    inputs = wl.make_inputs(bench_config["batch"], bench_config["height"], bench_config["width"], device=device,
                            requires_grad=(mode != "forward"))
    key = (workload, impl)
    run = _compiled.setdefault(key, make_runner(wl, impl)) if impl == "compiled" else make_runner(wl, impl)
    params = trainable_tensors(inputs)

    def once():
        if mode == "forward":
            with torch.no_grad():
                run(inputs)
        else:
            out = run(inputs)
            torch.autograd.grad(out, params, torch.ones_like(out))
        if device.type == "cuda":
            torch.cuda.synchronize(device)

    once()  # compile / warm up outside the timing
    with peak_memory(device) as mem:
        once()
    benchmark.extra_info.update({"workload": workload, "mode": mode, "impl": impl, "extra_peak_mib": mem.mib,
                                 "shape": f"{bench_config['batch']}x{bench_config['height']}x{bench_config['width']}"})
    rounds = 3 if impl == "reference" else 10
    benchmark.pedantic(once, rounds=rounds, warmup_rounds=1, iterations=1)
