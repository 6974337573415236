"""complete_depth: the issue's targets on the real NYUv2 frames, any image size, backends, bad input."""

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
    np.testing.assert_allclose(t.numpy(), out, rtol=1e-4, atol=1e-4)
    detailed = complete_depth_detailed(rgb, sparse, mask, levels=1, iterations=2, dilations=1)
    assert not detailed.reached.all() and detailed.reached[mask > 0].all()
    assert np.allclose(detailed.depth[~detailed.reached], np.median(sparse[mask > 0]))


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
