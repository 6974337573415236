"""The benchmark workloads (docs/design.md, "Performance targets"), shared by ``sspn-ops bench`` and
the pytest-benchmark suites, so that both time exactly the same thing.

- ``sspn``: the SSPN schedule, 4 scales (1/8 .. 1) x 8 iterations, dilations 2..5, with
  confidence and sparse input at every scale, bilinear upsampling between scales.
- ``cspn``: CSPN's 24 full-resolution 3x3 iterations, centre on h0, sparse replaced after
  every step.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch
import torch.nn.functional as F
from torch import Tensor

from ..ops.affinity import normalize_affinity
from ..ops.schedule import pool_sparse

PropagateFn = Callable[..., Tensor]  # dilated_propagate's signature


@dataclass(frozen=True)
class Workload:
    name: str
    description: str
    make_inputs: Callable[..., dict]
    run: Callable[[PropagateFn, dict], Tensor]


def _sparse_depth(B: int, H: int, W: int, gen: torch.Generator, density: float = 0.002) -> tuple[Tensor, Tensor]:
    depth = 1 + 9 * torch.rand(B, 1, H, W, generator=gen)
    mask = (torch.rand(B, 1, H, W, generator=gen) < density).float()
    return depth * mask, mask


def _sspn_inputs(
    batch: int, height: int, width: int, device="cpu", dtype=torch.float32, requires_grad=False, seed=0, scales: int = 4
) -> dict:
    gen = torch.Generator().manual_seed(seed)
    sizes = [(max(1, height >> (scales - 1 - s)), max(1, width >> (scales - 1 - s))) for s in range(scales)]
    sparse, mask = _sparse_depth(batch, height, width, gen)
    h0, w0 = sizes[0]
    inputs = {
        "initial": 1 + 9 * torch.rand(batch, 1, h0, w0, generator=gen),
        "affinities": [normalize_affinity(torch.randn(batch, 8, h, w, generator=gen), "tgass") for h, w in sizes],
        "confidences": [torch.rand(batch, 1, h, w, generator=gen) for h, w in sizes],
        "sparse": [],
        "sparse_weight": [],
    }
    for size in sizes:
        s, m = pool_sparse(sparse, mask, size)
        inputs["sparse"].append(s)
        inputs["sparse_weight"].append(m)
    return _to(inputs, device, dtype, requires_grad, ("initial", "affinities", "confidences"))


def _sspn_run(prop: PropagateFn, inputs: dict) -> Tensor:
    state = inputs["initial"]
    for s, aff in enumerate(inputs["affinities"]):
        if s > 0:
            state = F.interpolate(state, size=aff.shape[-2:], mode="bilinear", align_corners=False)
        state = prop(
            state,
            aff,
            kernel_size=3,
            dilation=2 + s,
            iterations=8,
            confidence=inputs["confidences"][s],
            sparse=inputs["sparse"][s],
            sparse_weight=inputs["sparse_weight"][s],
        )
    return state


def _cspn_inputs(
    batch: int, height: int, width: int, device="cpu", dtype=torch.float32, requires_grad=False, seed=0
) -> dict:
    gen = torch.Generator().manual_seed(seed)
    sparse, mask = _sparse_depth(batch, height, width, gen)
    inputs = {
        "initial": 1 + 9 * torch.rand(batch, 1, height, width, generator=gen),
        "affinity": normalize_affinity(torch.randn(batch, 8, height, width, generator=gen), "abs"),
        "sparse": sparse,
        "sparse_weight": mask,
    }
    return _to(inputs, device, dtype, requires_grad, ("initial", "affinity"))


def _cspn_run(prop: PropagateFn, inputs: dict) -> Tensor:
    return prop(
        inputs["initial"],
        inputs["affinity"],
        kernel_size=3,
        dilation=1,
        iterations=24,
        center="initial",
        sparse=inputs["sparse"],
        sparse_weight=inputs["sparse_weight"],
    )


def _to(inputs: dict, device, dtype, requires_grad: bool, trainable: tuple[str, ...]) -> dict:
    def conv(v, grad):
        if isinstance(v, list):
            return [conv(t, grad) for t in v]
        return v.to(device=device, dtype=dtype).requires_grad_(grad)

    return {k: conv(v, requires_grad and k in trainable) for k, v in inputs.items()}


WORKLOADS: dict[str, Workload] = {
    "sspn": Workload(
        "sspn", "SSPN schedule: 4 scales x 8 iterations, dilation 2-5, confidence + sparse", _sspn_inputs, _sspn_run
    ),
    "cspn": Workload(
        "cspn", "CSPN: 24 full-resolution 3x3 iterations, centre h0, sparse replaced", _cspn_inputs, _cspn_run
    ),
}


def trainable_tensors(inputs: dict) -> list[Tensor]:
    """The inputs that require grad, flattened (the gradients a fwd+bwd benchmark computes)."""
    out = []
    for v in inputs.values():
        for t in v if isinstance(v, list) else [v]:
            if t.requires_grad:
                out.append(t)
    return out
