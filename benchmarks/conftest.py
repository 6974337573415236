"""Options of the benchmark suites (not part of the test command):

pytest benchmarks/ --benchmark-only [--bench-device cuda] [--bench-size 640x960] [--bench-batch 1]
"""

import pytest
import torch


def pytest_addoption(parser):
    group = parser.getgroup("sspn_ops benchmarks")
    group.addoption("--bench-device", default="cpu", help="torch device to benchmark on (default cpu)")
    group.addoption("--bench-size", default="640x960", help="HEIGHTxWIDTH (default 640x960)")
    group.addoption("--bench-batch", type=int, default=1, help="batch size (default 1)")


@pytest.fixture(scope="session")
def bench_config(request):
    device = torch.device(request.config.getoption("--bench-device"))
    if device.type == "cuda" and not torch.cuda.is_available():
        pytest.skip("--bench-device cuda, but torch sees no CUDA device")
    h, w = (int(v) for v in request.config.getoption("--bench-size").lower().split("x"))
    return {"device": device, "height": h, "width": w, "batch": request.config.getoption("--bench-batch")}
