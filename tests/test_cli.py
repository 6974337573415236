"""The sspn-ops command: bench on a small shape, backends, and bad arguments."""

import json
import re
import subprocess
import sys

import pytest

from sspn_ops.cli.main import main


def _table_rows(text: str) -> dict:
    """A metrics table's rows (columns two or more spaces apart): label -> the other cells."""
    rows = {}
    for line in text.splitlines():
        cells = re.split(r"\s{2,}", line.strip())
        if len(cells) > 3 and cells[1].replace(".", "", 1).isdigit():
            rows[cells[0]] = cells[1:]
    return rows


@pytest.mark.slow
def test_bench_prints_table_and_json(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert (
        main(
            [
                "bench",
                "--height",
                "24",
                "--width",
                "32",
                "--repeat",
                "2",
                "--warmup",
                "1",
                "--no-compile",
                "--quiet",
                "--json",
                str(out),
            ]
        )
        == 0
    )
    text = capsys.readouterr().out
    assert "B=1 32x24 fp32 on" in text and "torch threads" in text
    for word in ("sspn", "cspn", "forward+backward", "cpu", "reference", "vs eager"):
        assert word in text
    data = json.loads(out.read_text())
    rows = {(r["workload"], r["mode"], r["impl"]) for r in data["results"]}
    assert ("sspn", "forward", "cpu") in rows and ("cspn", "forward+backward", "reference") in rows
    assert all(r["median_ms"] > 0 for r in data["results"])


@pytest.mark.slow
def test_bench_with_compile_on_a_tiny_shape(capsys):
    assert (
        main(
            [
                "bench",
                "--height",
                "16",
                "--width",
                "16",
                "--workloads",
                "cspn",
                "--modes",
                "forward",
                "--repeat",
                "1",
                "--warmup",
                "1",
                "--quiet",
            ]
        )
        == 0
    )
    assert "compiled" in capsys.readouterr().out


def test_python_dash_m_and_backends():
    result = subprocess.run([sys.executable, "-m", "sspn_ops", "backends"], capture_output=True, text=True, check=True)
    assert "reference" in result.stdout and "cpu" in result.stdout


@pytest.mark.parametrize(
    "argv,message",
    [
        (["bench", "--height", "0"], "expected a positive integer, got 0"),
        (["bench", "--workloads", "nlspn"], "unknown workload"),
        (["bench", "--impls", "gpu"], "unknown implementation"),
        (["frobnicate"], "invalid choice"),
    ],
)
def test_bad_arguments(argv, message, capsys):
    with pytest.raises(SystemExit) as info:
        main(argv)
    assert info.value.code == 2
    assert message in capsys.readouterr().err


def test_bench_on_missing_cuda_device_says_so():
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    with pytest.raises(SystemExit, match="torch sees no CUDA device"):
        main(["bench", "--device", "cuda", "--height", "8", "--width", "8"])


# --- complete, demo, receptive-field -------------------------------------------------------


def _scene_files(tmp_path, n=150):
    cv2 = pytest.importorskip("cv2")
    import numpy as np

    from sspn_ops.completion.demo_scene import room_scene
    from sspn_ops.completion.sampling import sift_keypoints

    rgb, depth = room_scene(96, 128)
    cv2.imwrite(str(tmp_path / "rgb.png"), rgb[..., ::-1])
    cv2.imwrite(str(tmp_path / "gt.png"), np.rint(depth * 1000).astype(np.uint16))
    pts = sift_keypoints(rgb, n)
    np.save(tmp_path / "points.npy", np.column_stack([pts, depth[pts[:, 1], pts[:, 0]]]))
    return rgb, depth


def test_complete_writes_png_npy_preview_and_prints_metrics(tmp_path, capsys):
    import cv2
    import numpy as np

    _, depth = _scene_files(tmp_path)
    out = tmp_path / "dense"
    assert (
        main(
            [
                "complete",
                "--rgb",
                str(tmp_path / "rgb.png"),
                "--sparse",
                str(tmp_path / "points.npy"),
                "--out",
                str(out),
                "--gt",
                str(tmp_path / "gt.png"),
            ]
        )
        == 0
    )
    text = capsys.readouterr().out
    assert "wrote" in text and "REL" in text and "ours (training-free)" in text and "linear interpolation" in text
    png = cv2.imread(str(tmp_path / "dense.png"), cv2.IMREAD_UNCHANGED)
    npy = np.load(tmp_path / "dense.npy")
    assert png.dtype == np.uint16 and png.shape == depth.shape and npy.shape == depth.shape
    np.testing.assert_allclose(png / 1000.0, npy, atol=6e-4)
    preview = cv2.imread(str(tmp_path / "dense_preview.png"))
    assert preview.shape[0] == 96 and preview.shape[1] > 128  # the depth, then its colour bar
    rows = _table_rows(text)  # the NYU table: RMSE, MAE, REL, ...
    assert float(rows["ours (training-free)"][2]) < 0.15
    assert float(rows["CSPN schedule: 24 it, d=1"][2]) > float(rows["ours (training-free)"][2])
    # a sparse depth image with the KITTI scale, .npy output only
    sp = np.zeros_like(depth)
    sp[::9, ::9] = depth[::9, ::9]
    cv2.imwrite(str(tmp_path / "sp.png"), np.rint(sp * 256).astype(np.uint16))
    assert (
        main(
            [
                "complete",
                "--rgb",
                str(tmp_path / "rgb.png"),
                "--sparse",
                str(tmp_path / "sp.png"),
                "--depth-scale",
                "kitti",
                "--out",
                str(tmp_path / "k.npy"),
                "--levels",
                "3",
                "--iterations",
                "5,5,5",
            ]
        )
        == 0
    )
    assert np.abs(np.load(tmp_path / "k.npy") - depth).mean() < 0.3


@pytest.mark.parametrize(
    "argv,message",
    [
        (["--rgb", "{t}/nope.png", "--sparse", "{t}/points.npy", "--out", "{t}/o.png"], "rgb file not found"),
        (
            ["--rgb", "{t}/points.npy", "--sparse", "{t}/points.npy", "--out", "{t}/o.png"],
            "could not be read as an image",
        ),
        (["--rgb", "{t}/rgb.png", "--sparse", "{t}/empty.npy", "--out", "{t}/o.png"], "no valid sample"),
        (["--rgb", "{t}/rgb.png", "--sparse", "{t}/small.npy", "--out", "{t}/o.png"], "they must match"),
        (
            ["--rgb", "{t}/rgb.png", "--sparse", "{t}/points.npy", "--out", "{t}/o.jpg"],
            "--out must end in .png or .npy",
        ),
        (
            ["--rgb", "{t}/rgb.png", "--sparse", "{t}/points.npy", "--out", "{t}/no/such/o.png"],
            "/no/such' does not exist",
        ),
        (
            ["--rgb", "{t}/rgb.png", "--sparse", "{t}/points.npy", "--out", "{t}/o.png", "--depth-scale", "feet"],
            "depth scale must be",
        ),
        (
            ["--rgb", "{t}/rgb.png", "--sparse", "{t}/points.npy", "--out", "{t}/o.png", "--gt", "{t}/small.npy"],
            "--gt is 5x4",
        ),
        (
            ["--rgb", "{t}/rgb.png", "--sparse", "{t}/points.npy", "--out", "{t}/o.png", "--levels", "0"],
            "levels must be an integer >= 1",
        ),
    ],
)
def test_complete_bad_input_is_one_line_and_exit_2(tmp_path, capsys, argv, message):
    import numpy as np

    _scene_files(tmp_path, n=40)
    np.save(tmp_path / "empty.npy", np.zeros((96, 128), np.float32))
    np.save(tmp_path / "small.npy", np.ones((4, 5), np.float32))
    assert main(["complete"] + [a.format(t=tmp_path) for a in argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith("sspn-ops complete: error: ") and message in err and len(err.strip().splitlines()) == 1


@pytest.mark.slow
def test_demo_default_scene(tmp_path):
    pytest.importorskip("matplotlib")
    pytest.importorskip("cv2")
    # a subprocess: the main-job command as a user runs it, with its default figure path
    result = subprocess.run(
        [sys.executable, "-m", "sspn_ops", "demo", "--quiet", "--repeat", "1"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        check=True,
    )
    assert "built-in synthetic room, 640x480" in result.stdout
    rows = _table_rows(result.stdout)  # label -> RMSE, MAE, REL, ...
    rel = {k.split(":")[0]: float(v[2]) for k, v in rows.items()}
    # measured: 0.100, linear 0.104, CSPN 0.230 (the back wall has no keypoint: no method can know its depth)
    assert rel["ours"] < rel["linear interpolation (Delaunay)"] and rel["ours"] < 0.11 < rel["CSPN schedule"]
    assert (tmp_path / "sspn_demo.png").stat().st_size > 10_000
    assert "wrote sspn_demo.png" in result.stdout


def test_demo_on_a_real_frame(real_data, tmp_path, capsys):
    pytest.importorskip("matplotlib")
    frame = real_data / "nyu_rcnn_depth_demo"
    out = tmp_path / "f.png"
    assert (
        main(
            [
                "demo",
                "--rgb",
                str(frame / "images.png"),
                "--depth",
                str(frame / "depth.png"),
                "--out",
                str(out),
                "--quiet",
                "--repeat",
                "1",
                "--points",
                "300",
                "--sampler",
                "fast",
            ]
        )
        == 0
    )
    assert "images.png, 560x425" in capsys.readouterr().out and out.exists()


@pytest.mark.parametrize(
    "argv,message",
    [
        (["--rgb", "x.png"], "--rgb and --depth go together"),
        (["--points", "0"], "--points must be >= 1"),
        (["--rgb", "{t}/missing.png", "--depth", "{t}/missing.png"], "rgb file not found"),
        (["--out", "{t}/no/such/demo.png"], "/no/such' does not exist"),
    ],
)
def test_demo_bad_input(tmp_path, capsys, argv, message):
    assert main(["demo", "--quiet"] + [a.format(t=tmp_path) for a in argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith("sspn-ops demo: error: ") and message in err


def test_receptive_field_measures_both_schedules(tmp_path, capsys):
    pytest.importorskip("matplotlib")
    out = tmp_path / "rf.png"
    assert main(["receptive-field", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    # CSPN: 24 steps of dilation 1 reach a (2*24+1)^2 square exactly
    assert "reaches 2401 px (widest row 49 px)" in text
    rows = {line.split("x  ", 1)[1]: float(line.split("x  ")[0]) for line in text.splitlines() if "x  " in line}
    assert 150 < rows["area reached by the impulse"] < 250 and out.exists()  # 191x at 1024x1024
    assert 150 < rows["area holding 95% of the response"] < 200  # 164x
    assert rows["analytic window area"] == pytest.approx(657**2 / 49**2, abs=0.5)  # (2*8*(16+12+8+5)+1)^2 / 49^2
    assert rows["the paper's stated figure (definition not given)"] == 93
    assert main(["receptive-field", "--size", "100"]) == 2
    assert "--size must be a multiple of 8" in capsys.readouterr().err


def test_complete_with_a_checkpoint_uses_the_trained_model(tmp_path, capsys):
    import numpy as np
    import torch

    from sspn_ops.completion.depth_io import read_rgb, read_sparse
    from sspn_ops.models import build_model
    from sspn_ops.training.checkpoint import save_checkpoint

    _scene_files(tmp_path)
    torch.manual_seed(0)
    model = build_model("sspn", max_depth=10.0).eval()
    save_checkpoint(tmp_path / "m.pt", {"model": model.state_dict(), "config": {"model": "sspn", "max_depth": 10.0}})
    assert (
        main(
            [
                "complete",
                "--rgb",
                str(tmp_path / "rgb.png"),
                "--sparse",
                str(tmp_path / "points.npy"),
                "--out",
                str(tmp_path / "d.npy"),
                "--checkpoint",
                str(tmp_path / "m.pt"),
                "--gt",
                str(tmp_path / "gt.png"),
            ]
        )
        == 0
    )
    assert "model" in capsys.readouterr().out
    rgb = read_rgb(tmp_path / "rgb.png")
    sparse, mask = read_sparse(tmp_path / "points.npy", rgb.shape[:2])
    with torch.no_grad():
        want = model(
            torch.from_numpy(rgb.astype(np.float32).transpose(2, 0, 1) / 255)[None],
            torch.from_numpy(sparse.astype(np.float32))[None, None],
            torch.from_numpy(mask.astype(np.float32))[None, None],
        )["depth"][0, 0].numpy()
    np.testing.assert_allclose(np.load(tmp_path / "d.npy"), want, rtol=1e-5, atol=1e-5)


def test_complete_with_a_file_that_is_not_a_checkpoint_is_one_line(tmp_path, capsys):
    import torch

    _scene_files(tmp_path)
    torch.save({"weights": 1}, tmp_path / "bad.pt")
    assert (
        main(
            [
                "complete",
                "--rgb",
                str(tmp_path / "rgb.png"),
                "--sparse",
                str(tmp_path / "points.npy"),
                "--out",
                str(tmp_path / "d.npy"),
                "--checkpoint",
                str(tmp_path / "bad.pt"),
            ]
        )
        == 2
    )
    assert "not an sspn-ops training checkpoint" in capsys.readouterr().err


@pytest.mark.parametrize(
    "write",
    [
        lambda p: p.write_text("hello, not a checkpoint\n"),  # torch.load: UnpicklingError
        lambda p: p.write_bytes(bytes(range(256)) * 4),  # torch.load: UnpicklingError
        lambda p: __import__("torch").save({"model": {}, "config": {"model": "sspn"}}, p),  # config without max_depth
    ],
)
def test_complete_with_an_unreadable_checkpoint_is_one_line(tmp_path, capsys, write):
    _scene_files(tmp_path, n=40)
    write(tmp_path / "bad.pt")
    assert (
        main(
            [
                "complete",
                "--rgb",
                str(tmp_path / "rgb.png"),
                "--sparse",
                str(tmp_path / "points.npy"),
                "--out",
                str(tmp_path / "d.npy"),
                "--checkpoint",
                str(tmp_path / "bad.pt"),
            ]
        )
        == 2
    )
    err = capsys.readouterr().err
    assert (
        err.startswith("sspn-ops complete: error: ")
        and "bad.pt" in err
        and "not an sspn-ops training checkpoint" in err
    )
    assert len(err.strip().splitlines()) == 1
