"""pytest-benchmark suite: CSPN vs NLSPN vs SSPN on one backbone, inference with our fused ops
and with the reference ops (fps = batch / mean), and one training step (forward, multi-scale L1,
backward, Adam). Peak memory of one extra call goes into extra_info. benchmarks/model_speed.py
prints the same comparison as one table.

    pytest benchmarks/test_bench_models.py --benchmark-only --bench-device cuda
"""

import pytest
import torch
from model_speed import inputs

from sspn_ops.bench.harness import sync
from sspn_ops.bench.memory import peak_memory
from sspn_ops.models import MODELS, build_model
from sspn_ops.training.loop import train_step

OPS = {"fused": None, "reference": "reference"}


@pytest.mark.parametrize("ops", list(OPS))
@pytest.mark.parametrize("name", list(MODELS))
def test_inference(benchmark, bench_config, name, ops):
    device = bench_config["device"]
    model = build_model(name, backend=OPS[ops]).to(device).eval()
    rgb, sparse, mask, _ = inputs(bench_config["batch"], bench_config["height"], bench_config["width"], device)

    def once():
        with torch.no_grad():
            model(rgb, sparse, mask)
        sync(device)

    once()
    with peak_memory(device) as mem:
        once()
    benchmark.extra_info.update({"model": name, "ops": ops, "extra_peak_mib": mem.mib})
    benchmark.pedantic(once, rounds=3 if device.type == "cpu" else 20, warmup_rounds=1, iterations=1)


@pytest.mark.parametrize("name", list(MODELS))
def test_training_step(benchmark, bench_config, name):
    device = bench_config["device"]
    if device.type == "cpu":
        pytest.skip("training throughput is a GPU benchmark (B=6 448x608)")
    model = build_model(name).to(device).train()
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    rgb, sparse, mask, gt = inputs(6, 448, 608, device)

    scaler = torch.amp.GradScaler(device.type, enabled=False)

    def step():
        train_step(model, opt, scaler, rgb, sparse, mask, gt)
        sync(device)

    step()
    benchmark.extra_info.update({"model": name, "batch": 6})
    benchmark.pedantic(step, rounds=10, warmup_rounds=1, iterations=1)
