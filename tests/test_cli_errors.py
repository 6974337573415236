"""A user's mistakes end in one line ``sspn-ops CMD: error: ...`` and exit status 2, never a
traceback: OS errors through the real console script, 8-bit depth without a scale; doubtful
input gets one warning line; --version; a missing matplotlib is said before the work."""

import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import sspn_ops
from sspn_ops.cli.main import main

SCRIPT = Path(sys.executable).parent / "sspn-ops"  # the console script of the venv running the tests


def _run(*args, cwd=None, timeout=300):
    if not SCRIPT.is_file():
        pytest.skip(f"no console script at {SCRIPT} (install the package: pip install -e .)")
    return subprocess.run([str(SCRIPT), *map(str, args)], capture_output=True, text=True, cwd=cwd, timeout=timeout)


def _one_error_line(result, command, *words):
    assert result.returncode == 2, (result.returncode, result.stderr)
    assert "Traceback" not in result.stderr, result.stderr
    lines = [line for line in result.stderr.splitlines() if "warning:" not in line]
    assert len(lines) == 1 and lines[0].startswith(f"sspn-ops {command}: error: "), result.stderr
    for w in words:
        assert w in lines[0], (w, lines[0])


@pytest.fixture
def frame(tmp_path):
    cv2 = pytest.importorskip("cv2")
    from sspn_ops.completion.demo_scene import room_scene

    rgb, depth = room_scene(48, 64)
    cv2.imwrite(str(tmp_path / "rgb.png"), rgb[..., ::-1])
    sparse = np.zeros_like(depth)
    sparse[::5, ::5] = depth[::5, ::5]
    cv2.imwrite(str(tmp_path / "sparse.png"), np.rint(sparse * 1000).astype(np.uint16))
    return ["complete", "--rgb", tmp_path / "rgb.png", "--sparse", tmp_path / "sparse.png"]


def test_read_only_output_folder(tmp_path, frame):
    if os.geteuid() == 0:
        pytest.skip("running as root: permissions are not enforced (an output under a file is tested instead)")
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        result = _run(*frame, "--out", ro / "dense.png")
    finally:
        ro.chmod(0o700)
    _one_error_line(result, "complete", "cannot write --out", "dense.png", "Permission denied")
    assert list(ro.iterdir()) == []


def test_output_under_a_regular_file(tmp_path, frame):
    (tmp_path / "notes.txt").write_text("a file, not a folder")
    result = _run(*frame, "--out", tmp_path / "notes.txt" / "dense.png")
    _one_error_line(result, "complete", "cannot write --out", "notes.txt' is a file, not a folder")
    result = _run("bench", "--json", tmp_path / "notes.txt" / "b.json", "--height", "8", "--width", "8")
    _one_error_line(result, "bench", "cannot write --json", "is a file, not a folder")
    assert "median" not in result.stdout  # said before measuring


def test_output_path_that_is_a_folder(tmp_path, frame):
    (tmp_path / "dense.png").mkdir()
    _one_error_line(_run(*frame, "--out", tmp_path / "dense.png"), "complete", "it is a folder; give a file name")
    result = _run("demo", "--quiet", "--out", tmp_path / "dense.png")
    _one_error_line(result, "demo", "cannot write --out", "it is a folder")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dense.png", "rgb.png", "sparse.png"]


def test_train_out_is_an_existing_file(tmp_path):
    h5py = pytest.importorskip("h5py")
    rng = np.random.default_rng(0)
    with h5py.File(tmp_path / "frame.h5", "w") as f:  # one NYUv2 frame, sparse-to-dense layout
        f["rgb"] = rng.integers(0, 256, (3, 480, 640), dtype=np.uint8)
        f["depth"] = rng.uniform(1, 5, (480, 640)).astype(np.float32)
    (tmp_path / "run").write_text("not a folder")
    args = ("--out", tmp_path / "run", "--epochs", "1", "--max-steps", "1", "--quiet", "--sampling", "random")
    result = _run("train", "--train", tmp_path / "frame.h5", *args)
    _one_error_line(result, "train", "run' is a file, where a folder is needed")
    assert (tmp_path / "run").read_text() == "not a folder"


def test_missing_input_file(tmp_path, frame):
    result = _run(*frame[:2], tmp_path / "missing.png", *frame[3:], "--out", tmp_path / "d.png")
    _one_error_line(result, "complete", "rgb file not found", "missing.png")
    result = _run("eval", "--checkpoint", tmp_path / "missing.pt", "--root", tmp_path)
    assert result.returncode == 2 and "Traceback" not in result.stderr and "missing.pt" in result.stderr


def test_disk_full(tmp_path):
    if not os.path.exists("/dev/full"):
        pytest.skip("no /dev/full here")
    pytest.importorskip("matplotlib")
    result = _run("receptive-field", "--size", "64", "--out", "/dev/full")
    _one_error_line(result, "receptive-field", "cannot write --out '/dev/full': No space left on device")


def test_version():
    result = _run("--version")
    assert result.returncode == 0 and result.stdout.strip() == f"sspn-ops {sspn_ops.__version__}"


def test_receptive_field_says_matplotlib_is_missing_before_computing(tmp_path):
    code = (
        "import sys; sys.modules['matplotlib'] = None\n"
        "from sspn_ops.cli.main import main\n"
        f"sys.exit(main(['receptive-field', '--out', {str(tmp_path / 'rf.png')!r}]))"
    )
    start = time.perf_counter()
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert result.returncode == 2, result.stderr
    assert result.stderr.startswith("sspn-ops receptive-field: error: figures need matplotlib: pip install")
    assert result.stdout == "" and list(tmp_path.iterdir()) == []  # nothing computed, nothing written
    assert time.perf_counter() - start < 60  # the 1024x1024 fields would take longer on a small CPU


def test_backends_names_the_extra_when_warp_is_missing():
    code = "import sys; sys.modules['warp'] = None\nfrom sspn_ops.cli.main import main\nsys.exit(main(['backends']))"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    warp = next(line for line in result.stdout.splitlines() if line.startswith("warp"))
    assert "unavailable" in warp and "pip install 'sspn_ops[warp]'" in warp and "pip install warp-lang" not in warp


# --- input sanity (in-process) ---------------------------------------------------------------


def test_eight_bit_depth_needs_an_explicit_scale(tmp_path, frame, capsys):
    import cv2

    sparse8 = np.zeros((48, 64), np.uint8)
    sparse8[::5, ::5] = 120
    cv2.imwrite(str(tmp_path / "s8.png"), sparse8)
    argv = [str(a) for a in frame[:4]] + [str(tmp_path / "s8.png"), "--out", str(tmp_path / "d.npy")]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("sspn-ops complete: error: depth file ") and "is 8-bit" in err
    assert "give its units per metre with --depth-scale" in err and len(err.splitlines()) == 1
    assert main(argv + ["--depth-scale", "40", "--levels", "2"]) == 0  # 120 / 40 = 3 m
    assert np.load(tmp_path / "d.npy") == pytest.approx(3.0)
    cv2.imwrite(str(tmp_path / "gt8.png"), np.full((48, 64), 50, np.uint8))
    assert main(["demo", "--rgb", str(tmp_path / "rgb.png"), "--depth", str(tmp_path / "gt8.png"), "--quiet"]) == 2
    assert "give its units per metre with --depth-scale" in capsys.readouterr().err


def test_warnings_for_implausible_range_and_dense_sparse_input(tmp_path, frame, capsys):
    import cv2

    from sspn_ops.completion.demo_scene import room_scene

    _, depth = room_scene(48, 64)
    tiny = np.zeros_like(depth)
    tiny[::5, ::5] = depth[::5, ::5] / 100  # centimetres written where millimetres are expected
    cv2.imwrite(str(tmp_path / "tiny.png"), np.rint(tiny * 1000).astype(np.uint16))
    argv = [str(a) for a in frame[:4]] + [str(tmp_path / "tiny.png"), "--out", str(tmp_path / "d.npy"), "--levels", "2"]
    assert main(argv) == 0
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith("sspn-ops complete: warning: --sparse only reaches 0.")
    assert "m at --depth-scale 1000 units per metre, the default; is that the scale of the file?" in err[0]
    millimetres_as_metres = argv[:4] + [str(frame[4])] + argv[5:] + ["--depth-scale", "1"]
    assert main(millimetres_as_metres) == 0
    assert "warning: --sparse reaches " in capsys.readouterr().err
    cv2.imwrite(str(tmp_path / "full.png"), np.rint(depth * 1000).astype(np.uint16))  # ground truth, not sparse
    argv[4] = str(tmp_path / "full.png")
    assert main(argv) == 0
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and "warning: --sparse has depth at 100% of the pixels: that is dense, not sparse" in err[0]
    argv[4] = str(frame[4])  # the ordinary sparse input: no warning
    assert main(argv) == 0 and capsys.readouterr().err == ""
