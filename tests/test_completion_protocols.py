"""The completion benchmark's frames and inputs: the shared frames decode to plausible metres,
each input kind samples only valid ground truth, and scores leave the input pixels out."""

import os
from pathlib import Path

import numpy as np
import pytest

from sspn_ops.completion.protocols import BEAM_ROWS, INPUTS, POINTS, applies, make_input, score
from sspn_ops.completion.real_frames import real_frames, sun_depth

cv2 = pytest.importorskip("cv2")
SHARED = Path(os.environ.get("SSPN_SHARED", Path(__file__).resolve().parents[1].parent / "shared"))


def _scene(H=60, W=80):
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
    depth = np.linspace(1.0, 5.0, H * W, dtype=np.float32).reshape(H, W)
    depth[:, :10] = 0  # no ground truth on the left
    return rgb, depth


@pytest.mark.parametrize("kind", INPUTS)
def test_inputs_sample_only_valid_ground_truth(kind):
    rgb, depth = _scene()
    sparse, mask = make_input(kind, rgb, depth)
    on = mask > 0
    assert on.any() and (depth[on] > 0).all() and np.array_equal(sparse[on], depth[on]) and (sparse[~on] == 0).all()
    if kind == "uniform":
        assert on.sum() == POINTS
    if kind == "sift":
        assert on.sum() <= POINTS
    if kind == "beams":
        rows = np.nonzero(on.any(1))[0]
        assert (rows % BEAM_ROWS == 0).all() and np.array_equal(
            on, (depth > 0) & (np.arange(60) % BEAM_ROWS == 0)[:, None]
        )


def test_uniform_input_is_seeded():
    rgb, depth = _scene()
    a, _ = make_input("uniform", rgb, depth, seed=1)
    b, _ = make_input("uniform", rgb, depth, seed=1)
    c, _ = make_input("uniform", rgb, depth, seed=2)
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def test_scores_leave_the_input_pixels_out():
    rgb, depth = _scene()
    sparse, mask = make_input("uniform", rgb, depth)
    pred = np.where(mask > 0, depth, depth * 1.1)  # exact at the inputs, 10% off elsewhere
    assert score(pred, depth, mask)["rel"] == pytest.approx(0.1, rel=1e-5)
    assert score(np.where(mask > 0, 99.0, depth), depth, mask)["rel"] == pytest.approx(0.0, abs=1e-7)


def test_beams_run_on_kitti_only_and_kinds_are_checked():
    assert applies("beams", "KITTI") and not applies("beams", "NYUv2") and applies("sift", "NYUv2")
    with pytest.raises(ValueError, match="kind must be one of .* got 'lidar'"):
        applies("lidar", "KITTI")
    rgb, depth = _scene()
    with pytest.raises(ValueError, match="kind must be one of .* got 'grid'"):
        make_input("grid", rgb, depth)


def test_sun_depth_undoes_the_16_bit_rotation(tmp_path):
    mm = np.array([[1234, 4321], [0, 9999]], np.uint16)
    stored = ((mm.astype(np.uint32) << 3) | (mm.astype(np.uint32) >> 13)).astype(np.uint16)  # rotate left by 3
    cv2.imwrite(str(tmp_path / "d.png"), stored)
    np.testing.assert_allclose(sun_depth(tmp_path / "d.png"), mm / 1000.0, rtol=1e-6)
    with pytest.raises(ValueError, match="not a 16-bit PNG"):
        cv2.imwrite(str(tmp_path / "e.png"), np.zeros((2, 2), np.uint8))
        sun_depth(tmp_path / "e.png")


def test_missing_folder_gives_no_frames(tmp_path):
    assert real_frames(tmp_path) == []


def test_shared_frames_decode_to_plausible_metres():
    frames = real_frames(SHARED)
    if not frames:
        pytest.skip(f"no real frames under {SHARED}/data")
    names = [f.name for f in frames]
    assert len(names) == len(set(names))
    # each dataset's valid depth in its sensor's range, and a sane share of valid pixels
    ranges = {
        "NYUv2": (0.3, 11.0),
        "SUN RGB-D": (0.3, 11.0),
        "TUM": (0.3, 11.0),
        "KITTI": (1.0, 90.0),
        "HoloLens": (0.2, 8.0),
    }
    for f in frames:
        valid = f.depth > 0
        lo, hi = ranges[f.dataset]
        assert f.rgb.shape[:2] == f.depth.shape and f.rgb.dtype == np.uint8, f.name
        assert 0.1 < valid.mean() <= 1.0, (f.name, valid.mean())
        assert lo < np.median(f.depth[valid]) < hi, (f.name, np.median(f.depth[valid]))
