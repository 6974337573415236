"""The training-free yardsticks of sspn_ops.completion.baselines: exactness where the method
promises it, the common contract of every baseline, edge behaviour, IP-Basic on a KITTI-like
scan and bad input. Small synthetic frames only."""

import numpy as np
import pytest

from sspn_ops.completion.baselines import (
    BASELINES,
    colorization,
    ip_basic_fast,
    ip_basic_multiscale,
    linear_depth,
    linear_inverse_depth,
    nearest,
)

pytest.importorskip("scipy")
pytest.importorskip("cv2")

H, W = 60, 80
# IP-Basic works on float32 100 m - depth, whose rounding is ~1e-5 m.
_OFFSET_ROUNDING = 1e-4


def _random_mask(rng, n, shape=(H, W), corners=False):
    mask = np.zeros(shape, bool)
    mask.ravel()[rng.choice(mask.size, n, replace=False)] = True
    if corners:  # the convex hull is then the whole frame
        mask[0, 0] = mask[0, -1] = mask[-1, 0] = mask[-1, -1] = True
    return mask


def _noise_rgb(rng, shape=(H, W)):
    return rng.integers(0, 256, (*shape, 3), dtype=np.uint8)


def _pixels(shape=(H, W)):
    yy, xx = np.indices(shape)
    return xx.astype(np.float64), yy.astype(np.float64)


def _indoor(seed=0, n=80):
    """A slanted plane 1.4..5 m (1/z affine in pixels) with n scattered samples."""
    rng = np.random.default_rng(seed)
    x, y = _pixels()
    gt = 1.0 / (0.2 + 0.006 * x + 0.004 * y)
    mask = _random_mask(rng, n)
    return _noise_rgb(rng), np.where(mask, gt, 0).astype(np.float32), mask, gt


def _kitti_like():
    """96x160 street: road 5..50 m below a horizon, a car at 12 m, a 50 m backdrop; LiDAR on
    every 4th row from row 20 down (nothing above, as in KITTI)."""
    x, y = _pixels((96, 160))
    gt = np.where(y > 30, np.clip(300.0 / np.maximum(y - 30, 1e-3), 5.0, 50.0), 50.0)
    gt[(y > 45) & (y < 70) & (x > 50) & (x < 90)] = 12.0
    mask = np.zeros(gt.shape, bool)
    mask[20::4, :] = True
    rgb = _noise_rgb(np.random.default_rng(3), gt.shape)
    return rgb, np.where(mask, gt, 0).astype(np.float32), mask, gt


def _inside_hull(mask):
    from scipy.spatial import Delaunay

    rows, cols = np.nonzero(mask)
    x, y = _pixels(mask.shape)
    inside = Delaunay(np.column_stack([cols, rows])).find_simplex(np.column_stack([x.ravel(), y.ravel()])) >= 0
    return inside.reshape(mask.shape)


# --- exactness ---------------------------------------------------------------------------


def test_linear_depth_exact_where_depth_is_affine():
    rng = np.random.default_rng(0)
    x, y = _pixels()
    gt = 2.0 + 0.03 * x + 0.02 * y
    mask = _random_mask(rng, 40, corners=True)
    out = linear_depth(_noise_rgb(rng), np.where(mask, gt, 0).astype(np.float32), mask)
    np.testing.assert_allclose(out, gt, rtol=2e-6)  # float32 rounding only
    # The other variant is not exact on it, so the check above can tell them apart.
    assert np.abs(linear_inverse_depth(_noise_rgb(rng), np.where(mask, gt, 0), mask) - gt).max() > 1e-3


def test_linear_inverse_depth_exact_on_a_plane():
    # A plane seen by a pinhole camera: 1/z = a + b x + c y in pixel coordinates.
    rng = np.random.default_rng(1)
    x, y = _pixels()
    gt = 1.0 / (0.2 + 0.006 * x + 0.004 * y)
    mask = _random_mask(rng, 40)
    inside = _inside_hull(mask)
    assert 0.5 < inside.mean() < 1  # a real test of both the hull and the outside fill
    sparse = np.where(mask, gt, 0).astype(np.float32)
    out = linear_inverse_depth(_noise_rgb(rng), sparse, mask)
    # The samples are float32, so the plane they define is off by float32 rounding.
    np.testing.assert_allclose(out[inside], gt[inside], rtol=2e-6)
    err_depth_linear = np.abs(linear_depth(_noise_rgb(rng), sparse, mask) - gt)[inside].max()
    assert err_depth_linear > 1e-2  # interpolating depth itself bends the plane
    # Outside the hull: the nearest sample.
    np.testing.assert_array_equal(out[~inside], nearest(_noise_rgb(rng), sparse, mask)[~inside])


@pytest.mark.parametrize("fn", [linear_depth, linear_inverse_depth, nearest], ids=lambda f: f.__name__)
def test_interpolants_keep_samples(fn):
    rgb, sparse, mask, _ = _indoor(seed=2)
    out = fn(rgb, sparse, mask)
    np.testing.assert_allclose(out[mask], sparse[mask], rtol=1e-6)


def test_nearest_is_the_nearest_sample():
    rgb, sparse, mask, _ = _indoor(seed=4, n=15)
    out = nearest(rgb, sparse, mask)
    rows, cols = np.nonzero(mask)
    x, y = _pixels()
    dist = (x[..., None] - cols) ** 2 + (y[..., None] - rows) ** 2
    best = dist.min(-1)
    # Wherever the nearest sample is unique its depth must be the answer (ties may go either way).
    unique = (dist == best[..., None]).sum(-1) == 1
    expected = sparse[rows, cols][dist.argmin(-1)]
    np.testing.assert_array_equal(out[unique], expected[unique])


def test_colorization_solves_the_toolbox_system():
    # On a uniform image every weight is equal, so the toolbox's equations are known in closed
    # form: an unknown pixel equals the mean of its (border-clipped) 3x3 neighbours, a sample
    # satisfies 2 x_i - mean(neighbours) = d_i (the soft data term, alpha = 1).
    rgb, sparse, mask, _ = _indoor(seed=5, n=30)
    rgb[:] = 128
    out = colorization(rgb, sparse, mask).astype(np.float64)
    padded = np.pad(out, 1)
    ones = np.pad(np.ones_like(out), 1)
    total = sum(padded[1 + dy : 1 + dy + H, 1 + dx : 1 + dx + W] for dy in (-1, 0, 1) for dx in (-1, 0, 1))
    count = sum(ones[1 + dy : 1 + dy + H, 1 + dx : 1 + dx + W] for dy in (-1, 0, 1) for dx in (-1, 0, 1))
    mean_nb = (total - out) / (count - 1)
    residual = np.where(mask, 2 * out - mean_nb - sparse, out - mean_nb)
    assert np.abs(residual).max() < 1e-5  # float32 output of a float64 solve
    # The data term is soft: a sample moves towards its neighbours, but stays near.
    moved = np.abs(out - sparse)[mask]
    assert moved.max() > 1e-3 and moved.max() < 0.5


def test_colorization_keeps_samples_where_the_neighbourhood_agrees():
    rgb, sparse, mask, _ = _indoor(seed=6, n=40)
    sparse = np.where(mask, 3.0, 0).astype(np.float32)
    out = colorization(rgb, sparse, mask)
    np.testing.assert_allclose(out, 3.0, rtol=1e-6)  # a constant is a solution, and the only one


def _toolbox_reference(grey, known, depth):
    """fill_depth_colorization.m's loops, transcribed pixel by pixel on a tiny image, with a
    dense solve: (output, how often the min-difference floor and the 2e-6 floor were used)."""
    h, w = grey.shape
    n = h * w
    system = np.zeros((n, n))
    floors = [0, 0]
    for i in range(h):
        for j in range(w):
            me = i * w + j
            nb = [(ii, jj) for ii in range(max(0, i - 1), min(h, i + 2)) for jj in range(max(0, j - 1), min(w, j + 2))]
            nb = [p for p in nb if p != (i, j)]
            g = np.array([grey[p] for p in nb])
            window = np.append(g, grey[i, j])
            csig = 0.6 * np.mean((window - window.mean()) ** 2)
            mgv = np.min((g - grey[i, j]) ** 2)
            if csig < -mgv / np.log(0.01):
                csig = -mgv / np.log(0.01)
                floors[0] += 1
            if csig < 2e-6:
                csig = 2e-6
                floors[1] += 1
            wts = np.exp(-((g - grey[i, j]) ** 2) / csig)
            wts /= wts.sum()
            for (ii, jj), wt in zip(nb, wts):
                system[me, ii * w + jj] = -wt
            system[me, me] = 1.0 + known[i, j]
    scale = depth[known].max()
    x = np.linalg.solve(system, (known * depth / scale).ravel())
    return x.reshape(h, w) * scale, floors


def test_colorization_matches_the_toolbox_loops():
    rng = np.random.default_rng(12)
    h, w = 10, 12
    rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    rgb[4:, 5:] = (90, 120, 30)  # a flat patch, where only the 2e-6 floor keeps weights finite
    rgb[8, 10] = 250  # a lone bright pixel, where the min-difference floor beats 0.6 * variance
    mask = _random_mask(rng, 12, shape=(h, w))
    sparse = np.where(mask, rng.uniform(1.0, 6.0, (h, w)), 0).astype(np.float32)
    grey = rgb.astype(np.float64) @ np.array([0.2989, 0.5870, 0.1140]) / 255.0  # MATLAB's rgb2gray
    expected, floors = _toolbox_reference(grey, mask, sparse.astype(np.float64))
    assert floors[0] > 0 and floors[1] > 0  # both floors take part, so both are checked
    np.testing.assert_allclose(colorization(rgb, sparse, mask), expected, rtol=1e-6)


def test_ip_basic_multiscale_nearer_band_wins():
    # The car (12 m, near band, 7x7 cross) starts on scan row 48 under the road's last row 44
    # (21 m, medium band, 5x5 cross): both dilations cover rows 46..47, and the nearer bin is
    # merged last, so the car's surface takes them (the paper's "nearer overwrites farther").
    rgb, sparse, mask, _ = _kitti_like()
    out = ip_basic_multiscale(rgb, sparse, mask)
    np.testing.assert_allclose(out[46:48, 56:85], 12.0, atol=0.05)


def test_ip_basic_fast_extends_each_column_upwards():
    # A 10 m pole in columns 70..72 above a 50 m backdrop, its top on the scan's first row: the
    # paper copies each column's topmost depth up to row 0, so the pole goes up and its
    # neighbours keep the backdrop (a 31x31 fill alone would smear the pole 15 columns wide).
    rgb, sparse, mask, gt = _kitti_like()
    gt[:61, 70:73] = 10.0
    out = ip_basic_fast(rgb, np.where(mask, gt, 0).astype(np.float32), mask)
    np.testing.assert_allclose(out[:18, 71], 10.0, atol=0.05)
    np.testing.assert_allclose(out[6:18, 50:60], 50.0, atol=0.05)


# --- every baseline ----------------------------------------------------------------------


@pytest.mark.parametrize("name", list(BASELINES))
@pytest.mark.parametrize("scene", ["indoor", "kitti"])
def test_contract(name, scene):
    rgb, sparse, mask, gt = _indoor(seed=7) if scene == "indoor" else _kitti_like()
    out = BASELINES[name](rgb, sparse, mask)
    assert out.shape == gt.shape and out.dtype == np.float32
    assert np.isfinite(out).all() and (out > 0).all()
    # Every baseline averages, ranks or copies sample depths, so it stays within their range
    # (IP-Basic up to the float32 rounding of its 100 m offset).
    lo, hi = sparse[mask].min(), sparse[mask].max()
    assert out.min() >= lo - _OFFSET_ROUNDING and out.max() <= hi + _OFFSET_ROUNDING
    assert np.abs(out - gt).mean() < 0.2 * gt.mean()  # and is a completion, not noise


@pytest.mark.parametrize("name", list(BASELINES))
def test_float_mask_and_float64_sparse(name):
    rgb, sparse, mask, _ = _indoor(seed=8)
    ref = BASELINES[name](rgb, sparse, mask)
    np.testing.assert_array_equal(BASELINES[name](rgb, sparse.astype(np.float64), mask.astype(np.float32)), ref)


def test_one_and_two_samples():
    rng = np.random.default_rng(9)
    rgb = _noise_rgb(rng)
    sparse = np.zeros((H, W), np.float32)
    sparse[10, 10] = 2.0
    for fn in BASELINES.values():
        np.testing.assert_allclose(fn(rgb, sparse, sparse > 0), 2.0, atol=_OFFSET_ROUNDING)
    sparse[50, 70] = 4.0  # two samples: no triangle, so the linear ones fall back to nearest
    for fn in (linear_depth, linear_inverse_depth):
        np.testing.assert_array_equal(fn(rgb, sparse, sparse > 0), nearest(rgb, sparse, sparse > 0))


# --- behaviour ---------------------------------------------------------------------------


def test_colorization_stops_at_an_intensity_edge():
    # Two flat regions 2 m and 5 m, split at column 40 by a grey step, sampled on a grid whose
    # columns (35, 43) straddle the edge: linear ramps across the gap, colorization does not.
    rgb = np.full((H, W, 3), 50, np.uint8)
    rgb[:, 40:] = 200
    gt = np.where(np.arange(W) < 40, 2.0, 5.0) * np.ones((H, 1))
    mask = np.zeros((H, W), bool)
    mask[3::8, 3::8] = True
    sparse = np.where(mask, gt, 0).astype(np.float32)
    err_color = np.abs(colorization(rgb, sparse, mask) - gt).mean()
    err_linear = np.abs(linear_depth(rgb, sparse, mask) - gt).mean()
    # Measured: 0.0023 m against 0.071 m.
    assert err_linear > 0.05
    assert err_color < 0.1 * err_linear
    # Without the edge the same samples blur across it too: the image is what stops it.
    flat = np.full_like(rgb, 128)
    assert np.abs(colorization(flat, sparse, mask) - gt).mean() > 0.05


@pytest.mark.parametrize(
    "fn, mae_bound, rmse_bound",
    # Measured MAE / RMSE (m): fast 0.22 / 0.50, multiscale 0.62 / 1.55 (nearest: 0.59 / 1.72).
    [(ip_basic_fast, 0.3, 0.65), (ip_basic_multiscale, 0.8, 2.0)],
    ids=["fast", "multiscale"],
)
def test_ip_basic_on_a_kitti_like_scan(fn, mae_bound, rmse_bound):
    rgb, sparse, mask, gt = _kitti_like()
    out = fn(rgb, sparse, mask)
    err = np.abs(out - gt)[20:]  # KITTI's ground truth stops where the LiDAR does
    assert err.mean() < mae_bound
    assert np.sqrt((err**2).mean()) < rmse_bound
    # The car's depth edge survives (the near 12 m wins over the road behind it).
    np.testing.assert_allclose(out[50:65, 60:80], 12.0, atol=0.05)


@pytest.mark.parametrize("fn", [ip_basic_fast, ip_basic_multiscale], ids=["fast", "multiscale"])
def test_ip_basic_indoor_far_from_samples(fn):
    # 12 samples on 120x160: holes wider than every fill kernel. Nothing may come back from
    # inverted "empty" zeros as depths near the 100 m offset.
    rng = np.random.default_rng(10)
    x, y = _pixels((120, 160))
    gt = 1.0 / (0.2 + 0.003 * x + 0.002 * y)
    mask = _random_mask(rng, 12, shape=gt.shape)
    sparse = np.where(mask, gt, 0).astype(np.float32)
    out = fn(_noise_rgb(rng, gt.shape), sparse, mask)
    assert out.max() <= sparse.max() + _OFFSET_ROUNDING
    assert out.min() >= sparse[mask].min() - _OFFSET_ROUNDING


def test_ip_basic_keeps_depths_past_100_m():
    rgb, sparse, mask, gt = _kitti_like()
    out = ip_basic_fast(rgb, sparse * 3, mask)  # 15..150 m
    assert out.max() > 140 and np.abs(out - 3 * gt)[20:].mean() < 3 * 0.3


# --- bad input ---------------------------------------------------------------------------


@pytest.mark.parametrize("fn", list(BASELINES.values()), ids=list(BASELINES))
@pytest.mark.parametrize(
    "case, word",
    [
        ("rgb_shape", "rgb"),
        ("rgb_dtype", "rgb"),
        ("sparse_ndim", "sparse"),
        ("mask_shape", "mask"),
        ("no_sample", "mask"),
        ("zero_depth_only", "mask"),
    ],
)
def test_bad_input(fn, case, word):
    rgb, sparse, mask, _ = _indoor(seed=11, n=10)
    if case == "rgb_shape":
        rgb = rgb[:-1]
    elif case == "rgb_dtype":
        rgb = rgb.astype(np.float32)
    elif case == "sparse_ndim":
        sparse = sparse[None]
    elif case == "mask_shape":
        mask = mask[:, :-1]
    elif case == "no_sample":
        mask = np.zeros_like(mask)
    elif case == "zero_depth_only":
        sparse = np.zeros_like(sparse)
    with pytest.raises(ValueError, match=word) as info:
        fn(rgb, sparse, mask)
    if case.endswith("shape"):
        assert "got" in str(info.value) and "(" in str(info.value)  # names what it received
