"""Reading images, depth (16-bit PNG with a scale, NPY metres) and sparse points; clear errors."""

import numpy as np
import pytest

from sspn_ops.completion.depth_io import (
    check_png_range,
    density_warning,
    depth_is_scaled,
    depth_range_warning,
    largest_png_scale,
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
    write_depth_png(tmp_path / "o.png", np.array([[1.2344, 65.5, np.nan, -2.0]]))
    raw = cv2.imread(str(tmp_path / "o.png"), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw.tolist() == [[1234, 65500, 0, 0]]  # mm; NaN, negative -> 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.npy", "o.png"]  # no temporary left beside it


def test_png_never_clips_silently(tmp_path):
    # 70 m does not fit in millimetres (65.535 m at most): an error naming the depth and a scale
    with pytest.raises(ValueError, match=r"reaches 70\.00 m, beyond the 65\.535 m .* scale 936 or less \(e\.g\. kitti"):
        write_depth_png(tmp_path / "o.png", np.array([[1.0, 70.0]]))
    assert list(tmp_path.iterdir()) == []  # nothing written, no temporary
    write_depth_png(tmp_path / "o.png", np.array([[1.0, 70.0]]), clip=True)  # asked for: clipped
    assert cv2.imread(str(tmp_path / "o.png"), cv2.IMREAD_UNCHANGED).tolist() == [[1000, 65535]]
    write_depth_png(tmp_path / "k.png", np.array([[1.0, 83.2]]), "kitti")  # KITTI's scale holds 256 m
    np.testing.assert_allclose(read_depth(tmp_path / "k.png", "kitti"), [[1.0, 83.2]], atol=1 / 512)


@pytest.mark.parametrize(
    "depth,scale,fits",
    [(65.535, 1000, True), (65.536, 1000, False), (83.23, 256, True), (256.0, 256, False), (0.6, 100000, True)],
)
def test_check_png_range(depth, scale, fits):
    if fits:
        check_png_range(depth, scale)
    else:
        with pytest.raises(ValueError, match=f"reaches {depth:.2f} m"):
            check_png_range(depth, scale, scale_name="--out-scale", npy_hint="--out d.npy")
    assert largest_png_scale(83.23) == 787 and np.rint(83.23 * 787) <= 65535 < np.rint(83.23 * 788)


def test_eight_bit_depth_needs_its_scale(tmp_path):
    img = np.array([[0, 100, 255]], np.uint8)
    cv2.imwrite(str(tmp_path / "d8.png"), img)
    np.save(tmp_path / "d8.npy", img)
    for name in ("d8.png", "d8.npy"):
        with pytest.raises(ValueError, match="is 8-bit .* give its units per metre with --depth-scale"):
            read_depth(tmp_path / name, scale_name="--depth-scale")
        with pytest.raises(ValueError, match="8-bit .* with scale "):
            read_sparse(tmp_path / name, (1, 3))
        np.testing.assert_allclose(read_depth(tmp_path / name, 25), [[0, 4.0, 10.2]], rtol=1e-6)  # given: fine
    cv2.imwrite(str(tmp_path / "d16.png"), img.astype(np.uint16))  # 16-bit keeps the mm default
    np.testing.assert_allclose(read_depth(tmp_path / "d16.png"), [[0, 0.1, 0.255]], rtol=1e-6)


def test_depth_is_scaled(tmp_path):
    cv2.imwrite(str(tmp_path / "d.png"), np.ones((2, 2), np.uint16))
    np.save(tmp_path / "f.npy", np.ones((2, 2), np.float32))
    np.save(tmp_path / "i.npy", np.ones((2, 2), np.uint16))
    np.save(tmp_path / "p.npy", np.ones((5, 3), np.float32))
    (tmp_path / "p.txt").write_text("1 1 2.0\n")
    got = {n: depth_is_scaled(tmp_path / n) for n in ("d.png", "f.npy", "i.npy", "p.npy", "p.txt")}
    assert got == {"d.png": True, "f.npy": False, "i.npy": True, "p.npy": False, "p.txt": False}


def test_depth_range_and_density_warnings():
    d = np.zeros((10, 10), np.float32)
    d[0, :5] = [0.05, 0.1, 0.2, 0.25, 0.255]  # an 8-bit image read as millimetres
    w = depth_range_warning(d, name="--sparse", scale=None, scaled=True, scale_name="--depth-scale")
    assert "--sparse only reaches 0.255 m at --depth-scale 1000 units per metre, the default" in w and "kitti" in w
    w = depth_range_warning(d * 2000, name="--gt", scale=256.0, scaled=True, scale_name="--depth-scale")
    assert "--gt reaches 510 m at --depth-scale 256" in w
    assert "read as metres" in depth_range_warning(d, name="--sparse", scale=None, scaled=False)
    assert depth_range_warning(d * 100, name="x", scale=None, scaled=True) is None  # 25.5 m: plausible
    assert depth_range_warning(np.zeros((2, 2)), name="x", scale=None, scaled=True) is None
    assert density_warning(d > 0, name="--sparse") is None  # 5%
    dense = np.ones((10, 10))
    dense[:6] = 0  # 40%
    assert "--sparse has depth at 40% of the pixels" in density_warning(dense, name="--sparse")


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
