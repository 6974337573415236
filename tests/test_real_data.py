"""On a real NYUv2 frame: the fused backend equals the reference at full size, and the SSPN
schedule carries sparse depth into regions far from any sample, where CSPN's 24 steps cannot."""

import numpy as np
import pytest
import torch

from sspn_ops import coarse_to_fine_propagate, dilated_propagate, reference

cv2 = pytest.importorskip("cv2")


def _frame(real_data):
    path = real_data / "nyu_rcnn_depth_demo" / "depth.png"
    if not path.exists():
        pytest.skip(f"{path} missing")
    depth = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert depth is not None and depth.dtype == np.uint16
    return torch.from_numpy(depth.astype(np.float32) / 1000.0)[None, None]  # mm -> m


def _uniform_affinity(B, H, W):
    return torch.full((B, 8, H, W), 1.0 / 8.0)


def test_cpu_equals_reference_on_real_depth(real_data):
    depth = _frame(real_data)
    _, _, H, W = depth.shape
    g = torch.Generator().manual_seed(0)
    mask = (torch.rand(1, 1, H, W, generator=g) < 0.003).float()
    aff = torch.softmax(torch.randn(1, 8, H, W, generator=g), 1) * 0.95
    kw = dict(
        dilation=3,
        iterations=8,
        confidence=torch.rand(1, 1, H, W, generator=g),
        sparse=depth * mask,
        sparse_weight=mask,
    )
    torch.testing.assert_close(
        dilated_propagate(depth * mask, aff, backend="cpu", **kw),
        reference.dilated_propagate(depth * mask, aff, **kw),
        rtol=1e-5,
        atol=1e-5,
    )


def test_schedule_reaches_far_regions_that_cspn_does_not(real_data):
    depth = _frame(real_data)
    _, _, H, W = depth.shape
    # Keypoints only in the left third: the right two thirds are far from any sample.
    g = torch.Generator().manual_seed(1)
    mask = ((torch.rand(1, 1, H, W, generator=g) < 0.01) & (torch.arange(W) < W // 3)).float()
    sparse = depth * mask
    cspn = dilated_propagate(
        sparse,
        _uniform_affinity(1, H, W),
        iterations=24,
        sparse=sparse,
        sparse_weight=mask,
        confidence=mask.clone().fill_(1),
    )
    sizes = [((H + 7) // 8, (W + 7) // 8), ((H + 3) // 4, (W + 3) // 4), ((H + 1) // 2, (W + 1) // 2), (H, W)]
    from sspn_ops import pool_sparse

    s0, w0 = pool_sparse(sparse, mask, sizes[0])
    sspn = coarse_to_fine_propagate(
        s0, [_uniform_affinity(1, h, w) for h, w in sizes], sparse=sparse, sparse_weight=mask
    )
    far = (slice(None), slice(None), slice(None), slice(2 * W // 3, None))
    # Reach, not accuracy (affinities here are uniform, not learned): CSPN's 24 one-pixel steps
    # carry nothing past 24 pixels; the dilated coarse-to-fine schedule covers the far region.
    assert (cspn[far] != 0).float().mean() == 0
    assert (sspn[far] != 0).float().mean() > 0.75  # 82% measured; the last pixels lie ~370 px away
