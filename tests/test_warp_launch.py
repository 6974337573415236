"""backends/warp/launcher.py: recorded launches with parameters set by name, and the kernels'
tiled pixel orders, on Warp's CPU device (the CUDA runs are in test_cuda.py)."""

import pytest
import torch
from propagate_cases import EDGE_CASES, FUSED_CASES, OPTION_CASES, call, make_inputs, tensors

from sspn_ops import dilated_propagate, reference
from sspn_ops.backends.warp import dilated as warp_backend

pytestmark = pytest.mark.skipif(warp_backend.IMPORT_ERROR is not None, reason="warp-lang not installed")


@pytest.fixture
def fresh_kernels():
    """Forgets built kernels, contexts and recorded launches before and after the test, so that
    a changed compile-time constant takes effect."""
    from sspn_ops.backends.warp import dilated_kernels as warp_kernels
    from sspn_ops.backends.warp import launcher as warp_launch

    def forget():
        for built in (warp_kernels.kernels, warp_kernels.forward_kernels, warp_kernels.backward_kernels):
            built.cache_clear()
        warp_launch._CONTEXTS.clear()
        warp_launch.clear_recorded()

    forget()
    yield warp_kernels
    forget()


@pytest.mark.parametrize(
    "tile_w, rows, block",
    [(4, 1, 16), (4, 3, 16), (32, 2, 256)],
    ids=["4x4-tiles", "4x12-tiles", "32x16-tiles"],
)
def test_tiled_pixel_orders_match_the_reference(monkeypatch, fresh_kernels, tile_w, rows, block):
    """Tiles smaller than the cases' images (several tiles a side, partial tiles at the
    right and bottom edges) and larger ones (a single partial tile)."""
    monkeypatch.setattr(fresh_kernels, "TILE_W", tile_w)
    monkeypatch.setattr(fresh_kernels, "TILE_ROWS", rows)
    monkeypatch.setattr(fresh_kernels, "BLOCK", block)
    for case in OPTION_CASES[::37] + FUSED_CASES[:2] + EDGE_CASES[:4]:
        inputs = make_inputs(case, requires_grad=True)
        got = call(dilated_propagate, inputs, case, backend="warp")
        want = call(reference.dilated_propagate, inputs, case)
        torch.testing.assert_close(got, want, rtol=0, atol=1e-12)
        g = torch.randn_like(got)
        for a, b in zip(
            torch.autograd.grad(got, tensors(inputs), g),
            torch.autograd.grad(want, tensors(inputs), g, allow_unused=True),
        ):
            torch.testing.assert_close(a, torch.zeros_like(a) if b is None else b, rtol=0, atol=1e-9)


def test_parameters_are_set_by_name_and_checked():
    from sspn_ops.backends.warp.launcher import context

    x = torch.zeros(1, 1, 4, 4)
    ctx = context(x, "dilated_kernels", (3, 1))
    rec = ctx.recorded("blend", 16)
    with pytest.raises(KeyError, match="no parameter 'nope'"):
        rec.set(nope=1)
    with pytest.raises(TypeError, match=r"missing \['W'\]"):
        ctx.launch("blend", 16, None, x=x, sparse=x, sw=x, out=x, C=1, H=4)
    out = torch.full_like(x, 7.0)
    ctx.launch("blend", 16, None, x=x, sparse=torch.ones_like(x), sw=torch.full_like(x, 0.5), out=out, C=1, H=4, W=4)
    torch.testing.assert_close(out, torch.full_like(x, 0.5))


def test_buffers_past_32_bit_offsets_are_refused_with_the_sizes():
    from sspn_ops.backends.warp.launcher import check_int32

    x = torch.empty(2, 1, 3, 4)
    check_int32(2**31 - 1, x, 8)
    with pytest.raises(
        ValueError, match=r"needs a buffer of 2147483648 elements \(x \(2, 1, 3, 4\), kernel_size 3, 8 "
    ):
        check_int32(2**31, x, 8, ", kernel_size 3")


def test_a_tile_width_that_does_not_divide_the_block_is_refused(monkeypatch, fresh_kernels):
    monkeypatch.setattr(fresh_kernels, "TILE_W", 48)
    with pytest.raises(ValueError, match=r"TILE_W = 48 must be 0 or divide BLOCK = 256"):
        dilated_propagate(torch.rand(1, 1, 5, 5), torch.rand(1, 8, 5, 5) / 8, backend="warp")


def test_launches_are_sized_for_the_order_their_kernels_were_built_for(monkeypatch, fresh_kernels):
    """Changing the module's constants after a build (without clearing the caches) must not
    size the built kernels' launches for another order."""
    x, a = torch.rand(2, 1, 7, 10), torch.rand(2, 8, 7, 10) / 8
    want = reference.dilated_propagate(x, a, iterations=3)
    torch.testing.assert_close(dilated_propagate(x, a, iterations=3, backend="warp"), want, rtol=0, atol=1e-6)
    monkeypatch.setattr(fresh_kernels, "TILE_W", 4)
    monkeypatch.setattr(fresh_kernels, "TILE_ROWS", 3)
    monkeypatch.setattr(fresh_kernels, "BLOCK", 16)
    torch.testing.assert_close(dilated_propagate(x, a, iterations=3, backend="warp"), want, rtol=0, atol=1e-6)
