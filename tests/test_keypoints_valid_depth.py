"""Keypoints restricted to valid depth: with a mask every point has depth, and as many are
kept as asked whenever the detector finds that many there (the demo on KITTI kept 93 of 800)."""

import numpy as np
import pytest

from sspn_ops.cli.main import main
from sspn_ops.completion.sampling import fast_keypoints, sift_keypoints, sparse_from_depth

cv2 = pytest.importorskip("cv2")


def _lidar_like(depth):
    """Depth only on every third row of the lower 60% of the image, as a LiDAR's ground truth."""
    valid = np.zeros(depth.shape, bool)
    valid[int(depth.shape[0] * 0.4) :: 3] = True
    return np.where(valid, depth, 0.0), valid


@pytest.mark.parametrize("detect", [sift_keypoints, fast_keypoints])
def test_every_point_has_depth_and_the_count_is_the_asked_one(detect):
    from sspn_ops.completion.demo_scene import room_scene

    rgb, depth = room_scene(240, 320)
    gt, valid = _lidar_like(depth)
    unrestricted = detect(rgb, 100)
    assert valid[unrestricted[:, 1], unrestricted[:, 0]].mean() < 0.5  # most would miss the depth
    pts = detect(rgb, 100, mask=valid)
    assert len(pts) == 100 and valid[pts[:, 1], pts[:, 0]].all()
    _, mask = sparse_from_depth(gt, pts)
    assert int(mask.sum()) == 100
    # the strongest first, deterministic; a larger cap extends the list
    np.testing.assert_array_equal(detect(rgb, 40, mask=valid), pts[:40])


def test_a_lower_sift_contrast_threshold_adds_weaker_points_after_the_strong_ones():
    from sspn_ops.completion.demo_scene import room_scene

    rgb, depth = room_scene(240, 320)
    _, valid = _lidar_like(depth)
    strong = sift_keypoints(rgb, 10_000, mask=valid)
    more = sift_keypoints(rgb, 10_000, mask=valid, contrast_threshold=0.01)
    assert len(more) > len(strong) and valid[more[:, 1], more[:, 0]].all()
    assert len({tuple(p) for p in strong[:50]} & {tuple(p) for p in more[:100]}) >= 45
    with pytest.raises(ValueError, match="contrast_threshold must be a number >= 0"):
        sift_keypoints(rgb, 10, contrast_threshold=-1)


def test_demo_on_kitti_keeps_all_800_points(real_data, tmp_path, capsys):
    pytest.importorskip("matplotlib")
    kitti = real_data / "metric3d_demo" / "kitti_demo"
    rgb, depth = kitti / "rgb" / "0000000050.png", kitti / "depth" / "0000000050.png"
    if not depth.is_file():
        pytest.skip(f"{depth} missing")
    args = ["demo", "--rgb", str(rgb), "--depth", str(depth), "--depth-scale", "kitti", "--quiet", "--repeat", "1"]
    assert main(args + ["--out", str(tmp_path / "k.png"), "--levels", "3", "--iterations", "10"]) == 0
    out = capsys.readouterr().out
    assert "0000000050.png, 1242x375: 800 sift points (of 800 asked) where the depth is valid (21% of" in out
    assert (tmp_path / "k.png").stat().st_size > 10_000
