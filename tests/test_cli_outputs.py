"""`sspn-ops complete` never loses data: the PNG keeps the input's scale, depth that does not
fit is an error (never clipped), the outputs appear together or not at all; the preview has
a colour bar; the first-call cost and the completion time are reported apart."""

import errno

import numpy as np
import pytest

from sspn_ops.cli.main import main
from sspn_ops.completion import atomic_outputs

cv2 = pytest.importorskip("cv2")


def _kitti_like(tmp_path, far=83.0):
    """A small scene whose depth reaches ``far`` metres, as KITTI-style 16-bit PNGs (256 per metre)."""
    from sspn_ops.completion.demo_scene import room_scene

    rgb, depth = room_scene(96, 128)
    depth = (depth - depth.min()) / (depth.max() - depth.min()) * (far - 5.0) + 5.0  # 5 .. far m
    cv2.imwrite(str(tmp_path / "rgb.png"), rgb[..., ::-1])
    sparse = np.zeros_like(depth)
    sparse[::6, ::6] = depth[::6, ::6]
    sparse[depth == depth.max()] = depth.max()  # the farthest pixel is a sample
    cv2.imwrite(str(tmp_path / "velodyne.png"), np.rint(sparse * 256).astype(np.uint16))
    np.save(tmp_path / "points.npy", np.column_stack(np.nonzero(sparse.T) + (sparse.T[np.nonzero(sparse.T)],)))
    return rgb, depth


def _complete(tmp_path, *extra, sparse="velodyne.png"):
    return main(["complete", "--rgb", str(tmp_path / "rgb.png"), "--sparse", str(tmp_path / sparse), *extra])


def _names(folder):
    return sorted(p.name for p in folder.iterdir())


INPUTS = ["points.npy", "rgb.png", "velodyne.png"]


def test_kitti_scale_in_kitti_scale_out_round_trips(tmp_path, capsys):
    _kitti_like(tmp_path)
    assert _complete(tmp_path, "--depth-scale", "kitti", "--out", str(tmp_path / "dense"), "--levels", "3") == 0
    out = capsys.readouterr().out
    assert "wrote " + str(tmp_path / "dense.png") + " (16-bit, 256 units per metre)" in out
    png = cv2.imread(str(tmp_path / "dense.png"), cv2.IMREAD_UNCHANGED)
    npy = np.load(tmp_path / "dense.npy")
    assert png.dtype == np.uint16 and npy.max() > 82.9
    assert png.max() < 65535 and png.max() == np.rint(npy.max() * 256)  # not clipped
    np.testing.assert_allclose(png / 256.0, npy, atol=1 / 256)  # round-trips within 1/256 m


def test_a_scale_that_does_not_fit_is_an_error_naming_the_depth(tmp_path, capsys):
    _kitti_like(tmp_path)
    args = ("--depth-scale", "kitti", "--out", str(tmp_path / "dense.png"), "--out-scale", "100000")
    assert _complete(tmp_path, *args) == 2
    err = capsys.readouterr().err
    assert err.startswith("sspn-ops complete: error: --sparse reaches 83.00 m, beyond the 0.65535 m")
    assert "--out-scale 789 or less (e.g. kitti, 256)" in err and "dense.npy (float metres, lossless)" in err
    assert len(err.strip().splitlines()) == 1
    assert _names(tmp_path) == INPUTS  # nothing written, no temporary


def test_points_in_metres_default_to_mm_and_say_when_that_does_not_fit(tmp_path, capsys):
    _kitti_like(tmp_path)
    assert _complete(tmp_path, "--out", str(tmp_path / "d.png"), sparse="points.npy") == 2
    err = capsys.readouterr().err
    assert "--sparse reaches 83.00 m, beyond the 65.535 m that a 16-bit PNG holds at --out-scale 1000" in err
    assert _names(tmp_path) == INPUTS
    assert _complete(tmp_path, "--out", str(tmp_path / "d.png"), "--out-scale", "kitti", sparse="points.npy") == 0
    assert cv2.imread(str(tmp_path / "d.png"), cv2.IMREAD_UNCHANGED).max() == 83 * 256


@pytest.mark.parametrize("existing", [False, True], ids=["fresh", "over-a-previous-run"])
def test_a_failure_between_the_files_leaves_none(tmp_path, capsys, monkeypatch, existing):
    _kitti_like(tmp_path)
    outs = ["dense.npy", "dense.png", "dense_preview.png"]
    if existing:
        for name in outs:
            (tmp_path / name).write_bytes(b"previous run")
    real, calls = atomic_outputs.write_file, []

    def second_write_fails(path, data):
        calls.append(path)
        if len(calls) == 2:
            raise OSError(errno.ENOSPC, "No space left on device")
        real(path, data)

    monkeypatch.setattr(atomic_outputs, "write_file", second_write_fails)
    assert _complete(tmp_path, "--depth-scale", "kitti", "--out", str(tmp_path / "dense"), "--levels", "2") == 2
    captured = capsys.readouterr()
    assert captured.err.startswith("sspn-ops complete: error: cannot write --out ") and "dense.npy" in captured.err
    assert "No space left on device (the disk is full" in captured.err and len(captured.err.splitlines()) == 1
    assert "wrote" not in captured.out
    assert _names(tmp_path) == sorted(INPUTS + (outs if existing else []))  # no temporaries
    if existing:
        assert all((tmp_path / n).read_bytes() == b"previous run" for n in outs)


def test_preview_has_a_colour_bar_and_the_depth_range(tmp_path, capsys):
    from sspn_ops.completion.figures import depth_preview

    _kitti_like(tmp_path)
    assert _complete(tmp_path, "--depth-scale", "kitti", "--out", str(tmp_path / "d"), "--levels", "3") == 0
    preview = cv2.imread(str(tmp_path / "d_preview.png"))
    dense = np.load(tmp_path / "d.npy")
    np.testing.assert_array_equal(preview[:, :128], depth_preview(dense))  # the depth, pixel for pixel
    strip = preview[:, 128:]
    assert strip.shape[1] > 30 and (strip == 255).mean() > 0.5  # a white strip ...
    colours = {tuple(c) for c in strip.reshape(-1, 3)}
    assert len(colours) > 50  # ... with a colour ramp and text in it
    tall = depth_preview(np.linspace(1.0, 83.0, 480 * 20).reshape(480, 20), colorbar=True)
    assert tall.shape[0] == 480 and tall.shape[1] > 20 + 60


def test_setup_and_completion_times_are_reported_apart(tmp_path, capsys):
    _kitti_like(tmp_path)
    assert _complete(tmp_path, "--depth-scale", "kitti", "--out", str(tmp_path / "d.npy"), "--levels", "3") == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("setup ") and "first call on a 64x64 crop; paid once per process" in lines[0]
    assert lines[1].startswith("completed 128x96 from ") and " ms (this call alone, after the setup)" in lines[1]
    assert lines[2] == f"wrote {tmp_path / 'd.npy'}"


def test_an_existing_folder_as_out_is_an_error(tmp_path, capsys):
    _kitti_like(tmp_path)
    (tmp_path / "results").mkdir()
    assert _complete(tmp_path, "--depth-scale", "kitti", "--out", str(tmp_path / "results")) == 2
    err = capsys.readouterr().err
    assert "--out '" in err and "results' is a folder; give a file name in it" in err
    assert _names(tmp_path / "results") == []
