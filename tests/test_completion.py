"""complete_depth: better than linear interpolation on the shared real frames, exact on planes,
any image size, backends, bad input."""

import os
from pathlib import Path

import numpy as np
import pytest
import torch

from sspn_ops.completion.core import (
    CSPN_SCHEDULE,
    complete_depth,
    complete_depth_detailed,
    lab_affinity,
    level_sizes,
    rgb_to_lab,
)
from sspn_ops.completion.demo_scene import room_scene
from sspn_ops.completion.sampling import sift_keypoints, sparse_from_depth
from sspn_ops.metrics import depth_metrics

cv2 = pytest.importorskip("cv2")


def _nyu_frames(real):
    from sspn_ops.completion.depth_io import read_depth, read_rgb

    frames = []
    rcnn = real / "nyu_rcnn_depth_demo"
    if (rcnn / "depth.png").exists():
        frames.append(("nyu_rcnn_depth_demo", read_rgb(rcnn / "images.png"), read_depth(rcnn / "depth.png", 1000)))
    for rgb in sorted((real / "metric3d_demo" / "nyu_demo" / "rgb").glob("rgb_*.jpg")):
        i = rgb.stem.split("_")[1]
        frames.append((f"nyu_{i}", read_rgb(rgb), read_depth(rgb.parents[1] / "depth" / f"sync_depth_{i}.png", 1000)))
    o3d = real / "open3d_testdata_rgbd"
    if (o3d / "NYU_depth.pgm").exists():  # little-endian Kinect disparity (its SOURCE.txt)
        raw = cv2.imread(str(o3d / "NYU_depth.pgm"), cv2.IMREAD_UNCHANGED).byteswap().astype(np.float64)
        frames.append(
            (
                "open3d_NYU",
                read_rgb(o3d / "NYU_color.ppm"),
                np.where(raw < 2047, 351.3 / (1092.5 - raw), 0).astype(np.float32),
            )
        )
    if not frames:
        pytest.skip("no NYUv2 frames")
    return frames


def test_real_frames_multigrid_beats_cspn_and_meets_targets(real_data):
    seen = {}
    for name, rgb, gt in _nyu_frames(real_data):
        sparse, mask = sparse_from_depth(gt, sift_keypoints(rgb, 800))
        assert 0 < mask.sum() <= 800
        mg = depth_metrics(complete_depth(rgb, sparse, mask), gt)
        cspn = depth_metrics(complete_depth(rgb, sparse, mask, **CSPN_SCHEDULE), gt)
        seen[name] = mg
        assert mg["rel"] < cspn["rel"], (name, mg["rel"], cspn["rel"])
        assert mg["d105"] > cspn["d105"], (name, mg["d105"], cspn["d105"])
    if "nyu_rcnn_depth_demo" in seen:  # the hole-filled frame: 0.049 / 85.6% measured
        assert seen["nyu_rcnn_depth_demo"]["rel"] <= 0.05
        assert seen["nyu_rcnn_depth_demo"]["d110"] >= 80.0


@pytest.fixture(scope="module")
def small_scene():
    rgb, gt = room_scene(75, 101)  # odd sizes, not multiples of 2^levels
    sparse, mask = sparse_from_depth(gt, sift_keypoints(rgb, 300))
    return rgb, gt, sparse, mask


def test_any_size_numpy_and_tensor_and_backends(small_scene):
    rgb, gt, sparse, mask = small_scene
    out = complete_depth(rgb, sparse, mask)
    assert isinstance(out, np.ndarray) and out.shape == gt.shape and out.dtype == np.float32
    assert np.isfinite(out).all() and depth_metrics(out, gt)["rel"] < 0.2
    # samples are kept exactly (sparse_confidence 1 replaces the state)
    np.testing.assert_allclose(out[mask > 0], sparse[mask > 0], rtol=1e-5)
    t = complete_depth(torch.from_numpy(rgb), torch.from_numpy(sparse), backend="reference")
    assert isinstance(t, torch.Tensor)
    # The plane solve subtracts nearly equal moments (E[u²] - E[u]²), which turns the backends'
    # last-bit float32 differences into ~1e-4 relative ones; the weighted mean keeps 1e-5.
    np.testing.assert_allclose(t.numpy(), out, rtol=1e-3, atol=0)
    mean = dict(fit="mean", passes=1)
    np.testing.assert_allclose(
        complete_depth(torch.from_numpy(rgb), torch.from_numpy(sparse), backend="reference", **mean).numpy(),
        complete_depth(rgb, sparse, mask, **mean),
        rtol=1e-5,
        atol=1e-5,
    )
    detailed = complete_depth_detailed(rgb, sparse, mask, levels=1, iterations=2, dilations=1)
    assert not detailed.reached.all() and detailed.reached[mask > 0].all()
    assert np.allclose(detailed.depth[~detailed.reached], np.median(sparse[mask > 0]))


def test_warp_backend_on_the_cpu_device_matches_the_cpu_backend():
    from sspn_ops import available_backends

    if not available_backends()["warp"].available:
        pytest.skip("warp-lang is not installed")
    rgb, gt = room_scene(40, 56)
    sparse, mask = sparse_from_depth(gt, sift_keypoints(rgb, 60))
    np.testing.assert_allclose(
        complete_depth(rgb, sparse, mask, backend="warp"), complete_depth(rgb, sparse, mask), rtol=1e-3, atol=0
    )


def test_soft_sparse_confidence_blends(small_scene):
    rgb, _, sparse, mask = small_scene
    out = complete_depth(rgb, sparse, mask, sparse_confidence=0.5)
    assert not np.allclose(out[mask > 0], sparse[mask > 0], rtol=1e-3)


@pytest.mark.parametrize(
    "value,same_as",
    [(np.float32(0.5), 0.5), (np.float64(0.25), 0.25), (np.int64(1), 1.0), (1, 1.0), (np.float16(0.5), 0.5)],
    ids=["np.float32", "np.float64", "np.int64", "int", "np.float16"],
)
def test_sparse_confidence_takes_any_real_number(small_scene, value, same_as):
    rgb, _, sparse, mask = small_scene
    kw = dict(levels=2, iterations=3)
    np.testing.assert_array_equal(
        complete_depth(rgb, sparse, mask, sparse_confidence=value, **kw),
        complete_depth(rgb, sparse, mask, sparse_confidence=same_as, **kw),
    )


@pytest.mark.parametrize(
    "value,exc,message",
    [
        (True, TypeError, r"sparse_confidence must be a number in \(0, 1\] or an \(H,W\) map, got True"),
        (np.float32(1.5), ValueError, r"sparse_confidence must be in \(0, 1\], got np.float32\(1.5\)"),
        (float("nan"), ValueError, r"sparse_confidence must be in \(0, 1\], got nan"),
        (np.int64(0), ValueError, r"sparse_confidence must be in \(0, 1\], got np.int64\(0\)"),
    ],
)
def test_sparse_confidence_bad_numbers(small_scene, value, exc, message):
    rgb, _, sparse, mask = small_scene
    with pytest.raises(exc, match=message):
        complete_depth(rgb, sparse, mask, sparse_confidence=value)


def test_level_sizes_and_affinity():
    assert level_sizes(75, 101, 3) == [(19, 26), (38, 51), (75, 101)]
    lab = rgb_to_lab(np.full((4, 5, 3), 200, np.uint8))
    assert lab.shape == (1, 3, 4, 5) and 70 < float(lab[0, 0, 0, 0]) < 85  # L* of grey 200
    a = lab_affinity(lab, self_weight=1.0)
    torch.testing.assert_close(a, torch.full_like(a, 1 / 9))  # flat image: 8 equal neighbours + centre 1
    edge = torch.zeros(1, 3, 1, 3)
    edge[..., 2] = 50.0  # a strong edge on the right of pixel 1
    w = lab_affinity(edge, sigma=3.0, self_weight=0.0)
    # 1-row image, replicate padding: the 3 neighbours at dx=+1 sit across the edge and are cut,
    # the 5 others are equal
    assert w[0, 4, 0, 1] < 1e-6 and float(w[0, 3, 0, 1]) == pytest.approx(0.2)


@pytest.mark.parametrize(
    "kwargs,message",
    [
        (dict(sparse=np.zeros((75, 101))), "no valid sample"),
        (dict(sparse=np.ones((70, 101))), r"sparse has size \(70, 101\).*rgb has \(75, 101\)"),
        (dict(mask=np.ones((3, 3))), "mask has shape"),
        (dict(levels=0), "levels must be an integer >= 1, got 0"),
        (dict(iterations=[3, 3]), "iterations must be one int or 5 ints"),
        (dict(dilations=0), "dilations must be integers >= 1"),
        (dict(sigma=0.0), "sigma must be > 0"),
        (dict(fit="planes"), "fit must be one of 'plane', 'mean', got 'planes'"),
        (dict(space="log"), "space must be one of 'auto', 'inverse', 'depth', got 'log'"),
        (dict(passes=0), "passes must be an integer >= 1, got 0"),
        (dict(depth_tau=0.0), r"depth_tau must be a number > 0 \(a relative depth difference\), got 0.0"),
        (dict(ridge=-1.0), "ridge must be None .* got -1.0"),
        (dict(guide_iterations=[3]), "guide_iterations must be one int or 5 ints"),
        (dict(sparse_confidence=2.0), r"sparse_confidence must be in \(0, 1\]"),
        (dict(rgb=np.zeros((75, 101, 3), np.int32)), "uint8"),
        (dict(rgb="image.png"), "numpy array or torch tensor"),
    ],
)
def test_bad_input(small_scene, kwargs, message):
    rgb, _, sparse, mask = small_scene
    args = dict(rgb=rgb, sparse=sparse, mask=mask)
    for k in ("rgb", "sparse", "mask"):
        if k in kwargs:
            args[k] = kwargs.pop(k)
    if args["sparse"] is not sparse and "mask" not in kwargs:
        args["mask"] = None
    with pytest.raises((ValueError, TypeError), match=message):
        complete_depth(args["rgb"], args["sparse"], args["mask"], **kwargs)


@pytest.fixture(scope="module")
def shared_cases():
    """Every shared real frame with each input kind it is run with (docs/completion.md)."""
    from sspn_ops.completion.protocols import INPUTS, applies, make_input
    from sspn_ops.completion.real_frames import real_frames

    shared = Path(os.environ.get("SSPN_SHARED", Path(__file__).resolve().parents[1].parent / "shared"))
    frames = real_frames(shared)
    if not frames:
        pytest.skip(f"no real frames under {shared}/data")
    return [(f, k, *make_input(k, f.rgb, f.depth)) for k in INPUTS for f in frames if applies(k, f.dataset)]


@pytest.mark.slow
def test_default_beats_linear_interpolation_on_the_shared_frames(shared_cases):
    """The main job's promise: lower mean REL and RMSE than linear interpolation in depth and
    in inverse depth (the strongest baselines) for every input kind, and 10% lower REL with
    500 SIFT or uniform points (measured: 14% and 19%; with a 64-beam scan 6%)."""
    pytest.importorskip("scipy")
    from sspn_ops.completion.baselines import linear_depth, linear_inverse_depth
    from sspn_ops.completion.protocols import score

    per_kind = {}
    for f, kind, sparse, mask in shared_cases:
        row = per_kind.setdefault(kind, {"ours": [], "linear": [], "linear 1/d": []})
        for name, fn in (("ours", complete_depth), ("linear", linear_depth), ("linear 1/d", linear_inverse_depth)):
            m = score(fn(f.rgb, sparse, mask), f.depth, mask)
            row[name].append((m["rel"], m["rmse"]))
    for kind, row in per_kind.items():
        rel = {k: np.mean([r for r, _ in v]) for k, v in row.items()}
        rmse = {k: np.mean([e for _, e in v]) for k, v in row.items()}
        best = min(rel["linear"], rel["linear 1/d"])
        assert rel["ours"] < (0.9 if kind != "beams" else 1.0) * best, (kind, rel)
        assert rmse["ours"] < min(rmse["linear"], rmse["linear 1/d"]), (kind, rmse)


def _plane_scene(H=48, W=64):
    """A slanted plane (inverse depth affine in pixels, 1.5..4.5 m) seen on a textureless image,
    and 30 uniform samples of it (10 pixels apart on average: sparse, so fitted in inverse depth)."""
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float64)
    depth = (1.0 / (0.25 + 0.004 * xs + 0.006 * ys)).astype(np.float32)
    rgb = np.full((H, W, 3), 128, np.uint8)
    from sspn_ops.completion.sampling import uniform_points

    sparse, mask = sparse_from_depth(depth, uniform_points((H, W), 30, seed=3))
    return rgb, depth, sparse, mask


def test_plane_fit_is_exact_on_a_slanted_plane():
    rgb, depth, sparse, mask = _plane_scene()
    lo, hi = sparse[mask > 0].min(), sparse[mask > 0].max()
    inside = (depth >= lo) & (depth <= hi)  # the result is clamped to the samples' depth range
    planes = depth_metrics(complete_depth(rgb, sparse, mask, ridge=0.0), depth, mask=inside)
    mean = depth_metrics(complete_depth(rgb, sparse, mask, fit="mean", passes=1), depth, mask=inside)
    # A weighted mean is pulled towards its samples' average on a slant; the planes are exact
    # up to float32 rounding, and the default ridge costs little.
    assert planes["rel"] < 1e-5 and mean["rel"] > 0.02, (planes["rel"], mean["rel"])
    assert depth_metrics(complete_depth(rgb, sparse, mask), depth, mask=inside)["rel"] < 0.002
    # In depth, the same plane is not affine in pixels: the inverse fit is the exact one.
    in_depth = depth_metrics(complete_depth(rgb, sparse, mask, space="depth", ridge=0.0), depth, mask=inside)
    assert in_depth["rel"] > 100 * planes["rel"]


def test_second_pass_stops_at_a_depth_edge_the_colours_do_not_show():
    """Two fronto-parallel surfaces (2 m and 4 m) of one colour, side by side: the first pass
    mixes them near the boundary, the second pass's depth guide separates them."""
    H, W = 40, 80
    depth = np.where(np.arange(W)[None, :] < W // 2, 2.0, 4.0).repeat(H, 0).astype(np.float32)
    rgb = np.full((H, W, 3), 90, np.uint8)
    pts = np.array([(x, y) for y in range(2, H, 6) for x in (5, 15, 30, 50, 65, 75)])
    sparse, mask = sparse_from_depth(depth, pts)
    one = depth_metrics(complete_depth(rgb, sparse, mask, passes=1), depth)
    two = depth_metrics(complete_depth(rgb, sparse, mask, passes=2), depth)
    assert two["rel"] < 0.7 * one["rel"], (one["rel"], two["rel"])


def test_solve_planes_recovers_a_plane_from_summed_moments():
    from sspn_ops.completion.plane_fit import pixel_coordinates, plane_moments, solve_planes

    H, W = 9, 11
    u, v, _ = pixel_coordinates(H, W)
    z = 0.3 + 0.2 * u - 0.1 * v
    valid = torch.zeros(H, W, dtype=torch.bool)
    valid[1, 2] = valid[7, 3] = valid[4, 9] = valid[8, 8] = True
    # every pixel sees all four samples with equal weight: their summed moments
    state = plane_moments(z, valid, u, v).sum((2, 3), keepdim=True).expand(1, 9, H, W)
    fitted, reached = solve_planes(state, u, v, ridge=1e-4)
    assert reached.all()
    torch.testing.assert_close(fitted, z, atol=1e-5, rtol=0)
    # one sample: no slope to fit, its value everywhere (the ridge keeps the system solvable)
    one = torch.zeros_like(valid)
    one[4, 5] = True
    state = plane_moments(z, one, u, v).sum((2, 3), keepdim=True).expand(1, 9, H, W)
    fitted, _ = solve_planes(state, u, v, ridge=1e-4)
    torch.testing.assert_close(fitted, torch.full_like(z, float(z[4, 5])), atol=1e-6, rtol=0)
