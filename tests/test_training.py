"""Training: one step per model, resume replays the loss curve, two-process DDP matches one process,
the train/eval commands."""

import csv
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

h5py = pytest.importorskip("h5py")
cv2 = pytest.importorskip("cv2")

from sspn_ops.cli.main import main  # noqa: E402
from sspn_ops.models import MODELS  # noqa: E402
from sspn_ops.training.data import NYUv2H5, SparseSampler  # noqa: E402
from sspn_ops.training.loop import TrainConfig, train  # noqa: E402

H, W = 64, 96  # the frames on disk; most tests train on a 32x48 crop of them
CROP = (32, 48)


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    root = tmp_path_factory.mktemp("nyu")
    rng = np.random.default_rng(0)
    for i in range(4):
        small = rng.integers(0, 256, (H // 4, W // 4, 3), dtype=np.uint8)
        rgb = cv2.resize(small, (W, H), interpolation=cv2.INTER_NEAREST)
        r, c = np.mgrid[0:H, 0:W]
        depth = (2 + r / H + 0.5 * np.sin(c / 5 + i)).astype(np.float32)
        with h5py.File(root / f"{i:05d}.h5", "w") as f:
            f["rgb"] = rgb.transpose(2, 0, 1)
            f["depth"] = depth
    return root


def dataset(root, **kw):
    return NYUv2H5(root, crop=CROP, sampler=SparseSampler("random", 40), **kw)


def config(out, **kw):
    base = dict(out=str(out), batch_size=2, epochs=2, device="cpu", plot=False, progress=False, lr_decay=0.85)
    base.update(kw)
    return TrainConfig(**base)


@pytest.mark.parametrize("name", list(MODELS))
def test_one_training_step(frames, tmp_path, name):
    hist = train(config(tmp_path, model=name, max_steps=1), dataset(frames))
    assert len(hist["steps"]) == 1 and np.isfinite(hist["steps"][0]["loss"])
    assert (tmp_path / "last.pt").is_file() and (tmp_path / "train_log.csv").is_file()


def losses(hist):
    return [r["loss"] for r in hist["steps"]]


@pytest.mark.slow
def test_resume_replays_the_loss_curve(frames, tmp_path):
    from sspn_ops.training.data import Augmentation

    aug = dict(augment=Augmentation())
    full = train(config(tmp_path / "full", eval_every=0), dataset(frames, **aug), dataset(frames))
    assert len(full["steps"]) == 4
    # Stop after the first epoch, then resume; and stop mid-epoch (step 3), then resume.
    train(config(tmp_path / "a", epochs=1), dataset(frames, **aug))
    resumed = train(config(tmp_path / "a", eval_every=0), dataset(frames, **aug), resume=True)
    train(config(tmp_path / "b", max_steps=3), dataset(frames, **aug))
    mid = train(config(tmp_path / "b", eval_every=0), dataset(frames, **aug), resume=True)
    assert losses(resumed) == losses(full)
    assert losses(mid) == losses(full)
    assert [r["lr"] for r in full["steps"]] == pytest.approx([1e-3, 1e-3, 8.5e-4, 8.5e-4])
    with open(tmp_path / "b" / "train_log.csv") as f:
        assert [float(r["loss"]) for r in csv.DictReader(f)] == pytest.approx(losses(full), rel=1e-6)


def test_resume_refuses_a_different_batch_layout(frames, tmp_path):
    train(config(tmp_path / "c", max_steps=1), dataset(frames))
    with pytest.raises(
        ValueError, match=r"trained with batch_size 2 and 2 steps per epoch; this run has batch_size 1 and 4"
    ):
        train(config(tmp_path / "c", batch_size=1), dataset(frames), resume=True)


def test_evaluation_each_epoch_and_plot(frames, tmp_path):
    hist = train(config(tmp_path, plot=True), dataset(frames), dataset(frames))
    assert [e["epoch"] for e in hist["evals"]] == [1, 2]
    assert {"rmse", "rel", "d102", "d105", "d110"} <= set(hist["evals"][0])
    assert (tmp_path / "curves.png").stat().st_size > 1000
    assert len((tmp_path / "eval_log.csv").read_text().splitlines()) == 3


def test_bad_config(frames, tmp_path):
    with pytest.raises(ValueError, match="amp 'bf16' needs a CUDA device"):
        train(config(tmp_path, amp="bf16"), dataset(frames))
    with pytest.raises(ValueError, match="lr_decay must be in"):
        train(config(tmp_path, lr_decay=1.5), dataset(frames))
    with pytest.raises(ValueError, match="fewer than one batch of 8"):
        train(config(tmp_path, batch_size=8), dataset(frames))
    for name in ("checkpoint_every", "workers", "eval_every"):
        with pytest.raises(ValueError, match=f"^{name} must be an integer >= 0, got -1$"):
            train(config(tmp_path, **{name: -1}), dataset(frames))


def _cli_env():
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    return env


def _log(path):
    with open(path) as f:
        return [float(r["loss"]) for r in csv.DictReader(f)]


@pytest.mark.slow
def test_ddp_two_processes_match_one(frames, tmp_path):
    # Four copies of one frame, keypoint sampling, no augmentation: every sample is the same, so
    # per-process batch norm (the CPU has no SyncBatchNorm) sees the statistics of the global batch.
    # At 64x96 (not smaller) the stride-32 batch norm has enough pixels that float32 rounding of
    # batch 1 vs batch 2 convolutions stays at 1e-7 instead of being amplified.
    common = [
        "train",
        "--model",
        "sspn",
        "--train",
        str(frames / "00000.h5"),
        "--repeat",
        "4",
        "--no-augment",
        "--sampling",
        "keypoint",
        "--crop",
        f"{H},{W}",
        "--batch-size",
        "2",
        "--epochs",
        "2",
        "--device",
        "cpu",
        "--no-plot",
        "--quiet",
    ]
    one = subprocess.run(
        [sys.executable, "-m", "sspn_ops", *common, "--out", str(tmp_path / "one")],
        env=_cli_env(),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert one.returncode == 0, one.stderr
    two = subprocess.run(
        [
            sys.executable,
            "-m",
            "torch.distributed.run",
            "--standalone",
            "--nproc_per_node",
            "2",
            "-m",
            "sspn_ops",
            *common,
            "--out",
            str(tmp_path / "two"),
        ],
        env=_cli_env(),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert two.returncode == 0, two.stderr[-3000:]
    a, b = _log(tmp_path / "one" / "train_log.csv"), _log(tmp_path / "two" / "train_log.csv")
    assert len(a) == len(b) == 4
    assert b == pytest.approx(a, rel=1e-4)
    wa = torch.load(tmp_path / "one" / "last.pt", weights_only=False)["model"]
    wb = torch.load(tmp_path / "two" / "last.pt", weights_only=False)["model"]
    # Parameters only: batch norm's running variance has the unbiased factor n/(n-1) of each
    # process's batch, which differs between one batch of 2 and two of 1.
    params = [k for k in wa if "running_" not in k and "num_batches" not in k]
    diff = torch.cat([(wa[k] - wb[k]).abs().flatten() for k in params])
    # Adam divides by sqrt(v): parameters whose gradients are ~0 turn float32 rounding of the
    # all-reduce into steps of up to lr, so bound the mean tightly. An Adam step moves a parameter
    # by at most ~lr (|m_hat| / sqrt(v_hat) <= ~1 in its first steps), so two runs whose rounding
    # sends such a parameter opposite ways differ by at most 2 lr a step: 8 lr over the 4 steps.
    # (4 lr was exceeded, 4.3 lr, by a kernel change that only moved the last bits of the sums.)
    assert diff.mean().item() < 5e-5
    assert diff.max().item() <= 8 * 1e-3 * 1.01


@pytest.mark.slow
def test_ddp_averages_the_gradients_of_different_frames(frames, tmp_path):
    """The control the identical-frames test cannot give: each process gets a different frame
    (batch 2 split 1 + 1). Without the gradient all-reduce, rank 0 would end exactly where a
    one-process run on its frame alone ends; Adam's first step moves every parameter by about
    lr in the sign of its gradient, so an averaged gradient leaves a difference of ~lr in a
    large share of the parameters, far above the rounding-level difference (< 5e-5 on average)
    of the test above."""
    common = [
        "train",
        "--model",
        "sspn",
        "--no-augment",
        "--sampling",
        "keypoint",
        "--crop",
        f"{H},{W}",
        "--epochs",
        "1",
        "--device",
        "cpu",
        "--no-plot",
        "--quiet",
    ]
    pair = [str(frames / "00000.h5"), str(frames / "00002.h5")]
    two = subprocess.run(
        [
            sys.executable,
            "-m",
            "torch.distributed.run",
            "--standalone",
            "--nproc_per_node",
            "2",
            "-m",
            "sspn_ops",
            *common,
            "--train",
            *pair,
            "--batch-size",
            "2",
            "--out",
            str(tmp_path / "two"),
        ],
        env=_cli_env(),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert two.returncode == 0, two.stderr[-3000:]
    wd = torch.load(tmp_path / "two" / "last.pt", weights_only=False)["model"]
    params = [k for k in wd if "running_" not in k and "num_batches" not in k]
    for i, frame in enumerate(pair):
        one = subprocess.run(
            [
                sys.executable,
                "-m",
                "sspn_ops",
                *common,
                "--train",
                frame,
                "--batch-size",
                "1",
                "--out",
                str(tmp_path / f"one{i}"),
            ],
            env=_cli_env(),
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert one.returncode == 0, one.stderr
        w1 = torch.load(tmp_path / f"one{i}" / "last.pt", weights_only=False)["model"]
        diff = torch.cat([(wd[k] - w1[k]).abs().flatten() for k in params])
        # measured: 4.9e-4 against either frame
        assert diff.mean().item() > 2e-4, f"DDP ended where a single process on {frame} alone ends: no gradient sync"


def test_train_and_eval_commands(frames, tmp_path, capsys):
    out = tmp_path / "run"
    rc = main(
        [
            "train",
            "--model",
            "cspn",
            "--train",
            str(frames),
            "--val",
            str(frames / "00001.h5"),
            "--sampling",
            "random",
            "--points",
            "30",
            "--crop",
            f"{CROP[0]},{CROP[1]}",
            "--epochs",
            "1",
            "--batch-size",
            "2",
            "--device",
            "cpu",
            "--out",
            str(out),
            "--quiet",
        ]
    )
    assert rc == 0
    assert "2 steps: loss" in capsys.readouterr().out
    rc = main(
        [
            "eval",
            "--checkpoint",
            str(out / "last.pt"),
            "--root",
            str(frames),
            "--sampling",
            "random",
            "--points",
            "30",
            "--crop",
            f"{CROP[0]},{CROP[1]}",
            "--device",
            "cpu",
            "--quiet",
        ]
    )
    printed = capsys.readouterr().out
    assert rc == 0
    assert "RMSE m" in printed and "δ1.10 %" in printed and "cspn (random, 30)" in printed


def test_command_errors_are_one_line(frames, tmp_path, capsys):
    assert main(["eval", "--checkpoint", str(tmp_path / "none.pt"), "--root", str(frames)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("sspn-ops eval: error: checkpoint not found") and "\n" not in err
    assert main(["train", "--train", str(frames), "--out", str(tmp_path), "--points", "0", "--device", "cpu"]) == 2
    assert capsys.readouterr().err.strip() == "sspn-ops train: error: --points must be >= 1, got 0"
    assert (
        main(
            [
                "train",
                "--train",
                str(frames),
                "--out",
                str(tmp_path),
                "--device",
                "cpu",
                "--sampling",
                "lidar",
                "--crop",
                "32,48",
                "--batch-size",
                "2",
                "--quiet",
            ]
        )
        == 2
    )
    assert "sampling 'lidar' needs" in capsys.readouterr().err


@pytest.mark.slow
def test_overfits_real_nyu_frames(real_data, tmp_path):
    """A short version of benchmarks/overfit_nyu.py (300 steps at 208x272 there): the loss must fall."""
    files = sorted(real_data.rglob("derived_h5/*.h5"))[:2]
    if len(files) < 2:
        pytest.skip("needs two NYUv2 .h5 frames")
    ds = NYUv2H5(files, crop=(416, 544), size=(32, 48), sampler=SparseSampler("keypoint", 100), repeat=3)
    hist = train(config(tmp_path, epochs=4, lr_decay=1.0), ds)
    loss = losses(hist)
    print("overfit losses", [round(v, 3) for v in loss])
    assert len(loss) == 12
    assert np.mean(loss[-3:]) < np.mean(loss[:3]) / 2, loss


def _settings_rows(text):
    """The rows of the printed data settings: first word -> (value text, source)."""
    lines = text.split("data settings", 1)[1].splitlines()[1:]
    rows = {}
    for line in lines:
        if not line.startswith("  ") or line.startswith("  note"):
            break
        cells = [c for c in line.strip().split("  ") if c]
        rows[cells[0].strip()] = (cells[1].strip(), cells[-1].strip())
    return rows


def test_eval_takes_the_data_settings_from_the_checkpoint(frames, tmp_path, capsys):
    out = tmp_path / "run"
    train_args = ["train", "--model", "cspn", "--train", str(frames), "--sampling", "random", "--points", "30"]
    train_args += ["--crop", "40,56", "--size", "24,32", "--epochs", "1", "--max-steps", "1", "--batch-size", "2"]
    assert main(train_args + ["--device", "cpu", "--out", str(out), "--quiet", "--no-plot"]) == 0
    rows = _settings_rows(capsys.readouterr().out)
    assert rows["crop"] == ("40x56 (HxW), centre", "option") and rows["data"] == ("nyu", "default")
    extra = torch.load(out / "last.pt", weights_only=False)["config"]["extra"]
    assert (extra["crop"], extra["size"], extra["sampling"], extra["points"]) == ((40, 56), (24, 32), "random", 30)

    # No data option repeated: the checkpoint's 40x56 crop (the default 448x608 would not fit
    # the 64x96 frames) resized to 24x32, 30 random points.
    pred = tmp_path / "pred"
    base = ["eval", "--checkpoint", str(out / "last.pt"), "--root", str(frames), "--device", "cpu", "--quiet"]
    assert main(base + ["--save-pred", str(pred)]) == 0
    printed = capsys.readouterr().out
    rows = _settings_rows(printed)
    for name, value in (("crop", "40x56 (HxW), centre"), ("resize", "24x32 (HxW)"), ("sampling", "random")):
        assert rows[name] == (value, "checkpoint"), name
    assert rows["points"] == ("at most 30", "checkpoint") and rows["max depth"][1] == "checkpoint"
    assert "cspn (random, 30)" in printed and "RMSE m" in printed and "δ1.25³ %" in printed
    assert "wrote 4 predictions (float32 .npy metres)" in printed
    assert sorted(p.name for p in pred.iterdir()) == ["00000.npy", "00001.npy", "00002.npy", "00003.npy"]
    # the saved prediction is the model's on the frame the checkpoint's settings make
    from sspn_ops.training.checkpoint import model_from_checkpoint

    item = NYUv2H5(frames, crop=(40, 56), size=(24, 32), sampler=SparseSampler("random", 30))[2]
    with torch.no_grad():
        want = model_from_checkpoint(out / "last.pt")(item["rgb"][None], item["sparse"][None], item["mask"][None])
    np.testing.assert_allclose(np.load(pred / "00002.npy"), want["depth"][0, 0].numpy(), rtol=1e-5, atol=1e-5)

    # An option overrides the checkpoint, the rest stays the checkpoint's.
    assert main(base + ["--crop", "48,64", "--size", "none", "--save-pred", str(tmp_path / "p2")]) == 0
    rows = _settings_rows(capsys.readouterr().out)
    assert rows["crop"] == ("48x64 (HxW), centre", "option") and rows["resize"] == ("none", "option")
    assert rows["sampling"] == ("random", "checkpoint")
    assert np.load(tmp_path / "p2" / "00000.npy").shape == (48, 64)

    # A preset overrides the checkpoint too: sparse-to-dense's 240x320 resize, 228x304 crop, 500 points.
    assert main(base + ["--protocol", "nlspn", "--save-pred", str(tmp_path / "p3")]) == 0
    printed = capsys.readouterr().out
    rows = _settings_rows(printed)
    assert rows["points"] == ("at most 500", "protocol nlspn") and rows["order"][0] == "resize, then crop"
    assert rows["evaluated depth"] == ("ground truth in (0, 10] m", "protocol nlspn")
    assert np.load(tmp_path / "p3" / "00000.npy").shape == (228, 304)
    assert "cspn (random, 500)" in printed

    # The Sparse SPN paper's 448x608 crop does not fit these frames: one line naming the frame.
    assert main(base + ["--protocol", "sspn"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("sspn-ops eval: error: crop 448x608 (HxW) is larger than the 64x96 frame of ")
    assert err.endswith("00000.h5") and "\n" not in err


def test_protocol_and_kitti_option_errors_are_one_line(frames, tmp_path, capsys):
    base = ["train", "--train", str(frames), "--out", str(tmp_path), "--device", "cpu", "--quiet"]
    assert main(base + ["--protocol", "nlspn", "--data", "kitti"]) == 2
    assert capsys.readouterr().err.strip() == (
        "sspn-ops train: error: --protocol nlspn is a nyu protocol, but the data is 'kitti'"
    )
    assert main(base + ["--rgb-root", str(tmp_path)]) == 2
    assert capsys.readouterr().err.strip() == "sspn-ops train: error: --rgb-root is for --data kitti, got data 'nyu'"


def test_resume_a_run_older_than_stored_model_options(frames, tmp_path):
    """A checkpoint of the 9-channel SSPN without model_options (saved before either existed)
    resumes: its options come from its weights."""
    from sspn_ops.training.checkpoint import load_checkpoint, save_checkpoint

    train(
        config(tmp_path / "old", model="sspn", model_options={"sparse_confidence": False}, max_steps=1), dataset(frames)
    )
    state = load_checkpoint(tmp_path / "old" / "last.pt")
    del state["config"]["model_options"]
    save_checkpoint(tmp_path / "old" / "last.pt", state)
    hist = train(config(tmp_path / "old", model="sspn", max_steps=2), dataset(frames), resume=True)
    assert len(hist["steps"]) == 2
    assert load_checkpoint(tmp_path / "old" / "last.pt")["config"]["model_options"]["sparse_confidence"] is False


def test_resume_refuses_conflicting_model_options(frames, tmp_path):
    train(config(tmp_path / "r", model="cspn", max_steps=1), dataset(frames))
    with pytest.raises(ValueError, match=r"other model options \(sparse_confidence: trained with False, this run True"):
        train(
            config(tmp_path / "r", model="cspn", model_options={"sparse_confidence": True}),
            dataset(frames),
            resume=True,
        )
