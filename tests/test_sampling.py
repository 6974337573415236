"""Keypoint and uniform samplers, and sparse depth taken from a depth map."""

import numpy as np
import pytest

from sspn_ops.completion.demo_scene import room_scene
from sspn_ops.completion.sampling import fast_keypoints, sift_keypoints, sparse_from_depth, uniform_points

pytest.importorskip("cv2")


@pytest.fixture(scope="module")
def scene():
    return room_scene(120, 160)


def test_sift_is_capped_unique_inside_and_deterministic(scene):
    rgb, _ = scene
    pts = sift_keypoints(rgb, 50)
    assert pts.shape == (50, 2) and pts.dtype == np.int64
    assert (pts[:, 0] < 160).all() and (pts[:, 1] < 120).all() and (pts >= 0).all()
    assert len({tuple(p) for p in pts}) == 50
    np.testing.assert_array_equal(pts, sift_keypoints(rgb, 50))
    # strongest first: a smaller cap is a prefix of a larger one
    np.testing.assert_array_equal(sift_keypoints(rgb, 20), pts[:20])
    # float input in [0, 1] gives the same points as uint8
    np.testing.assert_array_equal(sift_keypoints(rgb.astype(np.float32) / 255, 50), pts)


def test_keypoints_avoid_textureless_regions(scene):
    rgb, _ = scene
    blank = np.full_like(rgb, 128)
    assert sift_keypoints(blank, 100).shape == (0, 2)
    assert fast_keypoints(blank, 100).shape == (0, 2)


def test_fast_and_masks(scene):
    rgb, _ = scene
    pts = fast_keypoints(rgb, 40)
    assert 0 < len(pts) <= 40
    mask = np.zeros(rgb.shape[:2], bool)
    mask[:, :80] = True
    assert (fast_keypoints(rgb, 40, mask=mask)[:, 0] < 80).all()
    assert (sift_keypoints(rgb, 40, mask=mask)[:, 0] < 80).all()


def test_uniform_points():
    pts = uniform_points((10, 20), 30, seed=3)
    assert pts.shape == (30, 2) and len({tuple(p) for p in pts}) == 30
    np.testing.assert_array_equal(pts, uniform_points((10, 20), 30, seed=3))
    assert not np.array_equal(pts, uniform_points((10, 20), 30, seed=4))
    mask = np.zeros((10, 20))
    mask[2, 5] = mask[7, 1] = 1
    assert sorted(map(tuple, uniform_points((10, 20), 30, mask=mask))) == [(1, 7), (5, 2)]


def test_sparse_from_depth_skips_invalid_depth():
    depth = np.array([[1.0, 0.0, 2.0], [np.nan, -1.0, 3.0]])
    pts = np.array([[0, 0], [1, 0], [0, 1], [1, 1], [2, 1]])  # (x, y)
    sparse, mask = sparse_from_depth(depth, pts)
    np.testing.assert_array_equal(mask, [[1, 0, 0], [0, 0, 1]])
    np.testing.assert_array_equal(sparse, [[1, 0, 0], [0, 0, 3]])
    assert sparse.dtype == np.float32 and mask.dtype == np.float32


@pytest.mark.parametrize(
    "call,message",
    [
        (lambda: sift_keypoints(np.zeros((8, 8, 4), np.uint8)), r"shape \(H,W,3\)"),
        (lambda: sift_keypoints(np.zeros((8, 8, 3), np.uint8), 0), "max_points must be an integer >= 1, got 0"),
        (lambda: sift_keypoints(np.zeros((8, 8, 3), np.int32)), "uint8"),
        (lambda: sift_keypoints([[0]]), "numpy array or torch tensor"),
        (lambda: fast_keypoints(np.zeros((8, 8), np.uint8), threshold=300), "threshold"),
        (lambda: uniform_points((0, 5), 3), "shape must be"),
        (lambda: uniform_points((4, 5), 0), "count must be an integer >= 1, got 0"),
        (lambda: sparse_from_depth(np.ones((4, 4)), np.array([[4, 0]])), "inside the 4x4 image"),
        (lambda: sparse_from_depth(np.ones((4, 4)), np.array([1, 2])), r"\(N,2\)"),
        (
            lambda: sift_keypoints(np.zeros((8, 8, 3), np.uint8), mask=np.ones((4, 4))),
            "mask must have the image's shape",
        ),
    ],
)
def test_bad_input(call, message):
    with pytest.raises((ValueError, TypeError), match=message):
        call()
