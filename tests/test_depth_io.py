"""Reading images, depth (16-bit PNG with a scale, NPY metres) and sparse points; clear errors."""

import numpy as np
import pytest

from sspn_ops.completion.depth_io import (
    parse_depth_scale,
    points_to_sparse,
    read_depth,
    read_rgb,
    read_sparse,
    write_depth_png,
)

cv2 = pytest.importorskip("cv2")


def test_rgb_png_and_jpeg_are_rgb_order(tmp_path):
    img = np.zeros((6, 8, 3), np.uint8)
    img[..., 0] = 255  # red in RGB
    cv2.imwrite(str(tmp_path / "a.png"), img[..., ::-1])
    cv2.imwrite(str(tmp_path / "a.jpg"), img[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 100])
    np.testing.assert_array_equal(read_rgb(tmp_path / "a.png"), img)
    assert read_rgb(tmp_path / "a.jpg")[..., 0].min() > 240
    cv2.imwrite(str(tmp_path / "g.png"), np.full((6, 8), 7, np.uint8))
    assert read_rgb(tmp_path / "g.png").shape == (6, 8, 3)


@pytest.mark.parametrize("scale,expected", [(None, 2.56), ("mm", 2.56), ("kitti", 10.0), ("tum", 0.512), (2560, 1.0)])
def test_uint16_png_with_scales(tmp_path, scale, expected):
    cv2.imwrite(str(tmp_path / "d.png"), np.array([[2560, 0]], np.uint16))
    d = read_depth(tmp_path / "d.png", scale)
    assert d.dtype == np.float32 and d[0, 0] == pytest.approx(expected) and d[0, 1] == 0


def test_npy_metres_and_roundtrip_png(tmp_path):
    np.save(tmp_path / "d.npy", np.array([[1.5, np.nan], [-1.0, 2.0]], np.float32))
    np.testing.assert_array_equal(read_depth(tmp_path / "d.npy"), [[1.5, 0], [0, 2.0]])
    write_depth_png(tmp_path / "o.png", np.array([[1.2344, 70.0, np.nan]]))
    raw = cv2.imread(str(tmp_path / "o.png"), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw.tolist() == [[1234, 65535, 0]]  # mm, clipped, NaN -> 0


def test_sparse_as_image_and_as_points(tmp_path):
    img = np.zeros((4, 5), np.uint16)
    img[1, 2] = 3000
    cv2.imwrite(str(tmp_path / "s.png"), img)
    sparse, mask = read_sparse(tmp_path / "s.png", (4, 5))
    assert mask.sum() == 1 and sparse[1, 2] == pytest.approx(3.0)
    pts = np.array([[2, 1, 3.0], [4.2, 3.4, 1.5], [0, 0, -1.0]])  # x, y, depth; the last is invalid
    np.save(tmp_path / "p.npy", pts)
    np.savetxt(tmp_path / "p.txt", pts)
    np.savetxt(tmp_path / "p.csv", pts, delimiter=",")
    for name in ("p.npy", "p.txt", "p.csv"):
        sparse, mask = read_sparse(tmp_path / name, (4, 5))
        assert mask.sum() == 2 and sparse[1, 2] == 3.0 and sparse[3, 4] == 1.5


@pytest.mark.parametrize(
    "make,call,error,message",
    [
        (None, lambda p: read_rgb(p / "missing.png"), FileNotFoundError, "rgb file not found"),
        (
            lambda p: (p / "bad.png").write_text("not an image"),
            lambda p: read_rgb(p / "bad.png"),
            ValueError,
            "could not be read as an image",
        ),
        (
            lambda p: (p / "bad.png").write_text("x"),
            lambda p: read_depth(p / "bad.png"),
            ValueError,
            "could not be read",
        ),
        (
            lambda p: (p / "bad.npy").write_text("x"),
            lambda p: read_depth(p / "bad.npy"),
            ValueError,
            "not a readable .npy",
        ),
        (
            lambda p: np.save(p / "d3.npy", np.zeros((2, 3, 4))),
            lambda p: read_depth(p / "d3.npy"),
            ValueError,
            r"expected \(H,W\)",
        ),
        (
            lambda p: np.save(p / "s.npy", np.zeros((3, 4))),
            lambda p: read_sparse(p / "s.npy", (3, 4)),
            ValueError,
            "no valid sample",
        ),
        (
            lambda p: np.save(p / "s.npy", np.ones((3, 4))),
            lambda p: read_sparse(p / "s.npy", (5, 4)),
            ValueError,
            "is 4x3 .* image is 4x5",
        ),
        (
            lambda p: np.save(p / "q.npy", np.array([[9.0, 0, 1]])),
            lambda p: read_sparse(p / "q.npy", (4, 5)),
            ValueError,
            "outside the 5x4 image",
        ),
        (
            lambda p: (p / "q.txt").write_text("1 2\n3 4\n"),
            lambda p: read_sparse(p / "q.txt", (4, 5)),
            ValueError,
            r"shape \(N,3\)",
        ),
        (
            lambda p: cv2.imwrite(str(p / "c.png"), np.full((4, 5, 3), 200, np.uint8)),
            lambda p: read_depth(p / "c.png"),
            ValueError,
            "has 3 channels, expected a single-channel depth image",
        ),
        (
            lambda p: cv2.imwrite(str(p / "c16.png"), np.full((4, 5, 3), 2000, np.uint16)),
            lambda p: read_sparse(p / "c16.png", (4, 5)),
            ValueError,
            "has 3 channels",
        ),
        (None, lambda p: parse_depth_scale("feet"), ValueError, "depth scale must be"),
        (None, lambda p: parse_depth_scale(-1), ValueError, "depth scale must be"),
    ],
)
def test_errors(tmp_path, make, call, error, message):
    if make:
        make(tmp_path)
    with pytest.raises(error, match=message):
        call(tmp_path)


def test_points_to_sparse_last_wins():
    sparse, mask = points_to_sparse(np.array([[1, 1, 2.0], [1.2, 0.9, 5.0]]), (3, 3))
    assert sparse[1, 1] == 5.0 and mask.sum() == 1
