"""The warp backend's staged-tile kernels (backends/warp/dilated_tile_kernels.py), on Warp's CPU
device: forced plans give results bit-identical to the one-step kernels (which test_backends_
match_reference.py checks against the reference), forward and every gradient, with tiles that
cut the image unevenly, launches whose step count does not divide the iterations, and every
option; and the plan chooser's rules and errors (backends/warp/tiles.py). The CUDA runs are in
test_cuda.py."""

import pytest
import torch
from propagate_cases import EDGE_CASES, FUSED_CASES, OPTION_CASES, Case, call, make_inputs, tensors

from sspn_ops import dilated_propagate, reference
from sspn_ops.backends.warp import dilated as warp_backend
from sspn_ops.backends.warp import tiles
from sspn_ops.backends.warp.tiles import TilePlan

pytestmark = pytest.mark.skipif(warp_backend.IMPORT_ERROR is not None, reason="warp-lang not installed")

# Steps a launch that divide 3 iterations or not, tiles smaller than and uneven with the images.
# Each (float type, kernel size, padding, dilation, plan) is a module to build (~10 s on the CPU
# device), so every option combination runs on one geometry (k=3, dilation 2, 2 channels) and
# the other geometries on one case each.
PLANS = [TilePlan(2, 4, 5), TilePlan(3, 3, 8)]
_K3D2 = [c for c in OPTION_CASES if (c.kernel_size, c.dilation) == (3, 2)]
CASE_PLANS = (
    [(c, PLANS[0]) for c in _K3D2[::2]]
    + [(c, PLANS[1]) for c in _K3D2[1::4]]
    + [(FUSED_CASES[1], PLANS[1])]  # several tiles a side, replicate padding, 7 steps
    + [(next(c for c in OPTION_CASES if c.dilation == 5), PLANS[0])]  # reach beyond the image
    + [(Case(kernel_size=5, iterations=4, batch=1, height=13, width=11, padding="replicate"), PLANS[1])]
    + [(c, PLANS[0]) for c in EDGE_CASES if c.kernel_size == 1]
)


def _run(case: Case, inputs: dict, plan) -> list:
    with tiles.use(plan):
        out = call(dilated_propagate, inputs, case, backend="warp")
        grad = torch.randn(out.shape, generator=torch.Generator().manual_seed(1), dtype=out.dtype)
        return [out, *torch.autograd.grad(out, tensors(inputs), grad)]


@pytest.mark.parametrize("case,plan", CASE_PLANS, ids=[f"{c.id}-N{p.steps}_{p.th}x{p.tw}" for c, p in CASE_PLANS])
def test_tiles_bit_identical_to_one_step_kernels(case, plan):
    inputs = make_inputs(case, requires_grad=True)
    want = _run(case, inputs, "off")
    got = _run(case, inputs, plan)
    for i, (w, g) in enumerate(zip(want, got)):
        assert torch.equal(w, g), f"output {i}: max difference {(w - g).abs().max().item():.3g}"


def test_tiles_match_the_reference():
    case = Case(dilation=2, iterations=8, batch=1, height=37, width=29, padding="replicate")
    inputs = make_inputs(case)
    with tiles.use(PLANS[1]):
        got = call(dilated_propagate, inputs, case, backend="warp")
    torch.testing.assert_close(got, call(reference.dilated_propagate, inputs, case), rtol=1e-12, atol=1e-12)


def test_automatic_plans(monkeypatch):
    monkeypatch.delenv("SSPN_WARP_TILES", raising=False)
    assert tiles.plan_for(80, 120, 2, 8, 4, is_cuda=True) is None  # off unless asked for
    monkeypatch.setenv("SSPN_WARP_TILES", "on")
    coarse = tiles.plan_for(80, 120, 2, 8, 4, is_cuda=True)
    assert coarse == TilePlan(8, 16, 16)
    assert coarse.shared_bytes(2, 4) <= tiles.SHARED_BYTES
    # A wide reach fits fewer steps in shared memory.
    wide = tiles.plan_for(160, 240, 6, 8, 4, is_cuda=True)
    assert 1 <= wide.steps < 8 and wide.shared_bytes(6, 4) <= tiles.SHARED_BYTES
    assert tiles.plan_for(640, 960, 5, 8, 4, is_cuda=True) == TilePlan(1, 32, 32)
    assert tiles.plan_for(80, 120, 2, 8, 4, is_cuda=False) is None  # Warp's CPU device: one-step kernels
    with tiles.use("off"):
        assert tiles.plan_for(80, 120, 2, 8, 4, is_cuda=True) is None
    with tiles.use(TilePlan(2, 3, 4)):
        assert tiles.plan_for(80, 120, 2, 8, 4, is_cuda=False) == TilePlan(2, 3, 4)
    with tiles.use(lambda h, w: TilePlan(1, h, w) if h > 100 else None):
        assert tiles.plan_for(80, 120, 2, 8, 4, is_cuda=True) is None
        assert tiles.plan_for(160, 240, 2, 8, 4, is_cuda=True) == TilePlan(1, 160, 240)
    assert TilePlan(2, 3, 4).blocks(2, 7, 9) == (2 * 3 * 3, 3, 3)


def test_mode_switch(monkeypatch):
    monkeypatch.setenv("SSPN_WARP_TILES", "off")
    assert tiles.plan_for(80, 120, 2, 8, 4, is_cuda=True) is None
    monkeypatch.setenv("SSPN_WARP_TILES", "sometimes")
    with pytest.raises(ValueError, match=r"SSPN_WARP_TILES must be one of \('off', 'on'\), got 'sometimes'"):
        tiles.plan_for(80, 120, 2, 8, 4, is_cuda=True)


@pytest.mark.parametrize("field,value", [("steps", 0), ("th", -1), ("tw", 2.0), ("steps", True)])
def test_bad_plans_are_refused_with_the_value(field, value):
    kwargs = dict(steps=1, th=4, tw=4)
    kwargs[field] = value
    with pytest.raises(ValueError, match=rf"TilePlan.{field} must be an int >= 1, got {value!r}"):
        TilePlan(**kwargs)
    with pytest.raises(TypeError, match="plan must be a TilePlan, 'off', a function of .height, width. or None, got 3"):
        with tiles.use(3):
            pass
