"""backends/warp/launcher.py: recorded launches with parameters set by name and checked, and the
32-bit offset bound, on Warp's CPU device (the CUDA runs are in test_cuda.py)."""

import pytest
import torch

from sspn_ops.backends.warp import dilated as warp_backend

pytestmark = pytest.mark.skipif(warp_backend.IMPORT_ERROR is not None, reason="warp-lang not installed")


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
