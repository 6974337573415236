"""Surface normals as data: read from NYUv2 .h5 files and folder datasets, through crops, resizes and
flips (x negated), into the model in training and evaluation; ``--normals`` for train, eval and
complete; the checkpoint's ``model_options``."""

import numpy as np
import pytest
import torch

h5py = pytest.importorskip("h5py")
cv2 = pytest.importorskip("cv2")

from sspn_ops.cli.main import main  # noqa: E402
from sspn_ops.training import loop  # noqa: E402
from sspn_ops.training.checkpoint import model_from_checkpoint, save_checkpoint  # noqa: E402
from sspn_ops.training.data import Augmentation, NYUv2H5, RGBDFolder, SparseSampler  # noqa: E402
from sspn_ops.training.data.normals import encode_normals_png, read_normals  # noqa: E402
from sspn_ops.training.loop import TrainConfig, train  # noqa: E402
from sspn_ops.training.options import model_takes_normals  # noqa: E402

H, W = 40, 56
CROP = (32, 48)


def textured(h, w, seed):
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, (h // 4 + 1, w // 4 + 1, 3), dtype=np.uint8)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_NEAREST)


def depth_of(i, h=H, w=W):
    r, c = np.mgrid[0:h, 0:w]
    return (2 + r / h + 0.5 * np.sin(c / 5 + i)).astype(np.float32)


def normals_of(i, h=H, w=W):
    """Unit normals (camera frame) that differ per pixel and per frame: x varies along columns,
    y along rows, z negative (facing the camera)."""
    r, c = np.mgrid[0:h, 0:w]
    n = np.stack([np.sin(c / 9 + i), 0.5 * np.cos(r / 7 - i), -np.ones((h, w))], -1)
    return (n / np.linalg.norm(n, axis=-1, keepdims=True)).astype(np.float32)


def write_h5(root, n=4, *, layout="chw", with_normals=True):
    root.mkdir(parents=True, exist_ok=True)
    for i in range(n):
        with h5py.File(root / f"{i:05d}.h5", "w") as f:
            f["rgb"] = textured(H, W, i).transpose(2, 0, 1)
            f["depth"] = depth_of(i)
            if with_normals:
                f["normals"] = normals_of(i).transpose(2, 0, 1) if layout == "chw" else normals_of(i)
    return root


def write_folder(root, n=4, *, fmt="npy", skip=()):
    for sub in ("rgb", "depth", "normals"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    for i in range(n):
        cv2.imwrite(str(root / "rgb" / f"rgb_{i:05d}.png"), textured(H, W, i)[..., ::-1])
        cv2.imwrite(str(root / "depth" / f"depth_{i:05d}.png"), np.round(depth_of(i) * 1000).astype(np.uint16))
        if i in skip:
            continue
        if fmt == "npy":
            np.save(root / "normals" / f"rgb_{i:05d}.npy", normals_of(i))
        else:
            cv2.imwrite(str(root / "normals" / f"rgb_{i:05d}.png"), encode_normals_png(normals_of(i), 16))
    return root


def centre(a, crop=CROP):
    top, left = (a.shape[0] - crop[0]) // 2, (a.shape[1] - crop[1]) // 2
    return a[top : top + crop[0], left : left + crop[1]]


@pytest.mark.parametrize("layout", ["chw", "hwc"])
def test_h5_normals_are_read_and_cropped(tmp_path, layout):
    root = write_h5(tmp_path / "nyu", layout=layout)
    ds = NYUv2H5(root, crop=CROP, sampler=SparseSampler("random", 20), normals=True)
    item = ds[1]
    assert item["normals"].shape == (3, *CROP) and item["normals"].dtype == torch.float32
    np.testing.assert_allclose(item["normals"].numpy().transpose(1, 2, 0), centre(normals_of(1)), atol=1e-6)
    # asked only: a dataset without normals=True yields none
    assert "normals" not in NYUv2H5(root, crop=CROP, sampler=SparseSampler("random", 20))[1]


@pytest.mark.parametrize("fmt", ["npy", "png"])
def test_folder_normals_npy_and_16_bit_png(tmp_path, fmt):
    root = write_folder(tmp_path / "f", fmt=fmt)
    ds = RGBDFolder(root, sampler=SparseSampler("random", 20), normals=True)
    got = ds[2]["normals"].numpy().transpose(1, 2, 0)
    np.testing.assert_allclose(got, normals_of(2), atol=1e-6 if fmt == "npy" else 2 / 65535)


def test_8_bit_png_normals_and_bad_files(tmp_path):
    n = normals_of(0)
    cv2.imwrite(str(tmp_path / "n8.png"), encode_normals_png(n, 8))
    np.testing.assert_allclose(read_normals(tmp_path / "n8.png", (H, W)), n, atol=1 / 255 + 1e-6)
    np.save(tmp_path / "raw.npy", np.round((n + 1) * 127.5).astype(np.float32))  # 0..255 saved as float
    with pytest.raises(ValueError, match=r"raw\.npy.*magnitude \d+.*components in \[-1, 1\]"):
        read_normals(tmp_path / "raw.npy")
    with pytest.raises(ValueError, match=r"n8\.png.* but the frame is 30x56"):
        read_normals(tmp_path / "n8.png", (30, 56))
    cv2.imwrite(str(tmp_path / "grey.png"), np.zeros((4, 4), np.uint8))
    with pytest.raises(ValueError, match=r"1-channel uint8 image, expected a 3-channel"):
        read_normals(tmp_path / "grey.png")


def test_flip_negates_x_and_mirrors_with_the_image(tmp_path):
    root = write_h5(tmp_path / "nyu")
    kw = dict(crop=CROP, sampler=SparseSampler("keypoint", 30), normals=True)
    plain = NYUv2H5(root, **kw)
    flipped = NYUv2H5(root, augment=Augmentation(flip=1.0, brightness=0, contrast=0, saturation=0), **kw)
    a, b = plain[0], flipped[0]
    for k in ("rgb", "gt", "sparse", "mask"):
        assert torch.allclose(b[k], a[k].flip(-1)), k
    want = a["normals"].flip(-1)
    want[0] = -want[0]
    assert torch.equal(b["normals"], want)
    assert (b["normals"][0] != a["normals"][0].flip(-1)).any()  # x really changed sign
    # the random draws are those of a dataset without normals: the same flips and jitter
    jit = dict(crop=CROP, sampler=SparseSampler("keypoint", 30), augment=Augmentation(), seed=5)
    for i in range(4):
        assert torch.equal(NYUv2H5(root, normals=True, **jit)[i]["rgb"], NYUv2H5(root, **jit)[i]["rgb"])


def test_resize_keeps_unit_vectors_and_follows_the_crop_order(tmp_path):
    root = write_h5(tmp_path / "nyu")
    for first, size, shape in ((False, (16, 20), (16, 20)), (True, (36, 52), CROP)):
        ds = NYUv2H5(root, crop=CROP, size=size, resize_first=first, sampler=SparseSampler("random", 5), normals=True)
        n = ds[0]["normals"]
        assert n.shape == (3, *shape) and ds[0]["rgb"].shape == (3, *shape)
        np.testing.assert_allclose(n.norm(dim=0).numpy(), 1.0, atol=1e-5)
    # crop then resize: the area average of the cropped map, renormalised
    want = cv2.resize(centre(normals_of(0)), (20, 16), interpolation=cv2.INTER_AREA)
    want /= np.linalg.norm(want, axis=-1, keepdims=True)
    got = NYUv2H5(root, crop=CROP, size=(16, 20), sampler=SparseSampler("random", 5), normals=True)[0]["normals"]
    np.testing.assert_allclose(got.numpy().transpose(1, 2, 0), want, atol=1e-5)


def test_missing_normals_are_errors_naming_the_file(tmp_path):
    from sspn_ops.training.data import KittiDepthCompletion

    bare = write_h5(tmp_path / "bare", n=2, with_normals=False)
    with pytest.raises(ValueError, match=r"00000\.h5' has no 'normals' dataset \(found \['depth', 'rgb'\]\)"):
        NYUv2H5(bare, crop=CROP, normals=True)
    mixed = write_h5(tmp_path / "mixed", n=2)
    with h5py.File(mixed / "00001.h5", "a") as f:
        del f["normals"]
    ds = NYUv2H5(mixed, crop=CROP, sampler=SparseSampler("random", 5), normals=True)  # the first file has them
    with pytest.raises(ValueError, match=r"00001\.h5' has no 'normals'"):
        ds[1]
    folder = write_folder(tmp_path / "f", n=3, skip=(1,))
    with pytest.raises(
        FileNotFoundError, match=r"normal map of frame 'rgb_00001\.png' not found: expected .*rgb_00001\.npy"
    ):
        RGBDFolder(folder, normals=True)
    RGBDFolder(folder)  # without normals=True the folder is not looked at
    no_folder = write_folder(tmp_path / "g", n=1)
    (no_folder / "normals" / "rgb_00000.npy").unlink()
    (no_folder / "normals").rmdir()
    with pytest.raises(FileNotFoundError, match=r"normals' is not a folder \(expected root/normals/"):
        RGBDFolder(no_folder, normals=True)
    np.save(folder / "normals" / "rgb_00001.npy", normals_of(1))
    cv2.imwrite(str(folder / "normals" / "rgb_00001.png"), encode_normals_png(normals_of(1)))
    with pytest.raises(ValueError, match=r"'rgb_00001\.png' has two normal maps"):
        RGBDFolder(folder, normals=True)
    with pytest.raises(ValueError, match=r"KittiDepthCompletion reads no normal maps"):
        KittiDepthCompletion(tmp_path, normals=True)


def config(out, **kw):
    base = dict(out=str(out), model="cspn", batch_size=2, epochs=1, device="cpu", plot=False, progress=False)
    base.update(kw)
    return TrainConfig(**base)


def test_training_gives_the_files_normals_to_the_model(tmp_path, monkeypatch):
    root = write_h5(tmp_path / "nyu")
    seen = []
    real = loop.build

    def build(*args, **kwargs):  # wrap the model's forward to capture what training feeds it
        model = real(*args, **kwargs)
        forward = model.forward

        def capture(rgb, sparse, mask, normals=None):
            seen.append(None if normals is None else normals.detach().clone())
            return forward(rgb, sparse, mask, normals=normals)

        model.forward = capture
        return model

    monkeypatch.setattr(loop, "build", build)
    ds = NYUv2H5(root, crop=CROP, sampler=SparseSampler("random", 20), normals=True)
    hist = train(config(tmp_path / "run", model_options={"normals": True}), ds, ds)
    assert len(hist["steps"]) == 2 and np.isfinite(hist["steps"][-1]["loss"])
    files = [torch.from_numpy(centre(normals_of(i)).transpose(2, 0, 1).copy()) for i in range(4)]
    assert len(seen) == 2 + 4  # two training batches of 2, then 4 evaluation frames
    for batch in seen:
        assert batch is not None and batch.shape[1:] == (3, *CROP)
        for n in batch:  # each sample's normals are one file's, cropped as the image
            assert any(torch.allclose(n, f, atol=1e-6) for f in files)
    state = torch.load(tmp_path / "run" / "last.pt", weights_only=False)
    assert state["config"]["model_options"] == {"normals": True}
    assert state["model"]["backbone.encoder.conv1.weight"].shape[1] == 7
    assert model_takes_normals(model_from_checkpoint(tmp_path / "run" / "last.pt"))


def test_model_and_data_must_agree_on_normals(tmp_path):
    root = write_h5(tmp_path / "nyu")
    with_n = NYUv2H5(root, crop=CROP, sampler=SparseSampler("random", 20), normals=True)
    without = NYUv2H5(root, crop=CROP, sampler=SparseSampler("random", 20))
    with pytest.raises(ValueError, match=r"takes surface normals, but the training set has none"):
        train(config(tmp_path / "a", model_options={"normals": True}), without)
    with pytest.raises(
        ValueError, match=r"the evaluation set reads surface normals \(normals=True\), but model 'cspn'"
    ):
        train(config(tmp_path / "b"), without, with_n)
    with pytest.raises(ValueError, match=r"model_options may not set 'max_depth'"):
        train(config(tmp_path / "c", model_options={"max_depth": 5.0}), without)
    with pytest.raises(ValueError, match=r"model_options\['normals'\] must be True or False, got 'yes'"):
        train(config(tmp_path / "c", model_options={"normals": "yes"}), without)
    with pytest.raises(ValueError, match=r"cannot be built with model_options \{'colour': 1\}"):
        train(config(tmp_path / "c", model_options={"colour": 1}), without)
    # resume needs the same options
    train(config(tmp_path / "d", max_steps=1), without)
    with pytest.raises(ValueError, match=r"other model options \(normals: trained with False, this run True\)"):
        train(config(tmp_path / "d", model_options={"normals": True}), with_n, resume=True)


def test_checkpoints_without_model_options_load_from_their_weights(tmp_path):
    from sspn_ops.models import build_model

    torch.manual_seed(0)
    model = build_model("cspn", normals=True, max_depth=10.0).eval()
    # as written before model options were stored: name and max depth only
    save_checkpoint(tmp_path / "old.pt", {"model": model.state_dict(), "config": {"model": "cspn", "max_depth": 10.0}})
    loaded = model_from_checkpoint(tmp_path / "old.pt")
    assert model_takes_normals(loaded)
    x = torch.rand(1, 3, 16, 16), torch.rand(1, 1, 16, 16), torch.ones(1, 1, 16, 16), torch.rand(1, 3, 16, 16)
    with torch.no_grad():
        assert torch.equal(loaded(*x[:3], normals=x[3])["depth"], model(*x[:3], normals=x[3])["depth"])
    # stored options that contradict the weights: one line naming the file and the options
    save_checkpoint(
        tmp_path / "bad.pt",
        {
            "model": model.state_dict(),
            "config": {"model": "cspn", "max_depth": 10.0, "model_options": {"normals": False}},
        },
    )
    with pytest.raises(ValueError, match=r"bad\.pt'.*do not fit a 'cspn' model with options .*'normals': False"):
        model_from_checkpoint(tmp_path / "bad.pt")


@pytest.mark.slow
def test_train_eval_complete_with_normals_from_files(tmp_path, capsys):
    """The issue's "done when": a model with normals trains and evaluates from files; eval and
    complete restore the option from the checkpoint."""
    root = write_folder(tmp_path / "data", n=2)
    out = tmp_path / "run"
    base = ["--data", "folder", "--sampling", "random", "--points", "30", "--device", "cpu", "--quiet"]
    argv = ["train", "--model", "cspn", "--normals", "--train", str(root), "--val", str(root), "--crop", "32,48"]
    assert main(argv + ["--epochs", "1", "--batch-size", "2", "--out", str(out), "--no-plot"] + base) == 0
    printed = capsys.readouterr().out
    assert "normals: read with every frame (--normals)" in printed and "1 steps: loss" in printed
    assert "RMSE m" in printed  # the per-epoch evaluation ran, with normals
    assert torch.load(out / "last.pt", weights_only=False)["config"]["model_options"] == {"normals": True}

    # eval: no --normals needed, the checkpoint says so; the predictions are the model's with the file's normals
    pred = tmp_path / "pred"
    ev = ["eval", "--checkpoint", str(out / "last.pt"), "--root", str(root), "--save-pred", str(pred)] + base[:2]
    assert main(ev + base[2:]) == 0
    printed = capsys.readouterr().out
    assert "normals: read with every frame (checkpoint" in printed and "cspn (random, 30, normals)" in printed
    model = model_from_checkpoint(out / "last.pt")
    item = RGBDFolder(root, crop=CROP, sampler=SparseSampler("random", 30), normals=True)[1]
    with torch.no_grad():
        want = model(item["rgb"][None], item["sparse"][None], item["mask"][None], normals=item["normals"][None])
    got = cv2.imread(str(pred / "depth_00001.png"), cv2.IMREAD_UNCHANGED) / 1000.0
    assert np.abs(got - want["depth"][0, 0].numpy()).max() <= 0.5e-3 + 1e-6

    # eval on data without normal maps: one line naming the missing file
    bare = tmp_path / "bare"
    write_folder(bare, n=2, skip=(0, 1))
    assert main(["eval", "--checkpoint", str(out / "last.pt"), "--root", str(bare)] + base) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "normal map of frame 'rgb_00000.png' not found" in err

    # complete --checkpoint: --normals FILE is the frame's map; the output is the model's
    frame = ["complete", "--rgb", str(root / "rgb" / "rgb_00001.png"), "--checkpoint", str(out / "last.pt")]
    dense = tmp_path / "d.npy"
    depth = depth_of(1)
    pts = np.array([[c, r, depth[r, c]] for r in range(2, H, 6) for c in range(3, W, 7)], np.float32)
    np.save(tmp_path / "pts.npy", pts)
    frame += ["--sparse", str(tmp_path / "pts.npy"), "--out", str(dense)]
    assert main(frame + ["--normals", str(root / "normals" / "rgb_00001.npy")]) == 0
    capsys.readouterr()
    from sspn_ops.completion.depth_io import read_rgb, read_sparse

    rgb = read_rgb(root / "rgb" / "rgb_00001.png")
    sparse, mask = read_sparse(tmp_path / "pts.npy", rgb.shape[:2])
    with torch.no_grad():
        want = model(
            torch.from_numpy(rgb.astype(np.float32).transpose(2, 0, 1) / 255)[None],
            torch.from_numpy(sparse)[None, None],
            torch.from_numpy(mask.astype(np.float32))[None, None],
            normals=torch.from_numpy(normals_of(1).transpose(2, 0, 1).copy())[None],
        )["depth"][0, 0].numpy()
    np.testing.assert_allclose(np.load(dense), want, rtol=1e-5, atol=1e-5)
    # without --normals: one line saying what to give
    assert main(frame) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "its model takes surface normals" in err and "--normals FILE" in err


def test_normals_given_to_a_model_that_takes_none_are_errors(tmp_path, capsys):
    root = write_folder(tmp_path / "data", n=2)
    out = tmp_path / "run"
    base = ["--data", "folder", "--sampling", "random", "--points", "30", "--device", "cpu", "--quiet"]
    argv = ["train", "--model", "cspn", "--train", str(root), "--crop", "32,48", "--max-steps", "1"]
    assert main(argv + ["--batch-size", "2", "--out", str(out), "--no-plot"] + base) == 0
    capsys.readouterr()
    assert main(["eval", "--checkpoint", str(out / "last.pt"), "--root", str(root), "--normals"] + base) == 2
    assert capsys.readouterr().err.strip().endswith("takes no normals (it was trained without --normals)")
    frame = [
        "complete",
        "--rgb",
        str(root / "rgb" / "rgb_00000.png"),
        "--sparse",
        str(root / "depth" / "depth_00000.png"),
    ]
    frame += ["--out", str(tmp_path / "d.npy"), "--normals", str(root / "normals" / "rgb_00000.npy")]
    assert main(frame + ["--checkpoint", str(out / "last.pt")]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]  # after the warning on dense "sparse" input
    assert err.startswith("sspn-ops complete: error: --normals given") and err.endswith(
        "takes none (trained without --normals)"
    )
    assert main(frame) == 2
    assert "--normals needs --checkpoint" in capsys.readouterr().err
    # train --normals on frames without normal maps
    bare = write_folder(tmp_path / "bare", n=2, skip=(0, 1))
    argv = ["train", "--normals", "--model", "cspn", "--train", str(bare), "--out", str(tmp_path / "r2")] + base
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "rgb_00000" in err and "not found" in err
    # KITTI has none
    assert main(["train", "--normals", "--data", "kitti", "--train", str(tmp_path), "--out", str(tmp_path / "k")]) == 2
    assert "KITTI data has no normal maps" in capsys.readouterr().err


def test_a_named_configuration_with_normals_reads_them_without_the_flag(tmp_path, capsys):
    from sspn_ops import models

    if "cspn-normals" not in getattr(models, "CONFIGURATIONS", {}):
        pytest.skip("no named configuration cspn-normals in this tree")
    root = write_folder(tmp_path / "data", n=2)
    base = ["--data", "folder", "--sampling", "random", "--points", "30", "--device", "cpu", "--quiet"]
    argv = ["train", "--model", "cspn-normals", "--train", str(root), "--crop", "32,48", "--max-steps", "1"]
    assert main(argv + ["--batch-size", "2", "--out", str(tmp_path / "run"), "--no-plot"] + base) == 0
    assert "normals: read with every frame (model 'cspn-normals' takes surface normals)" in capsys.readouterr().out
    state = torch.load(tmp_path / "run" / "last.pt", weights_only=False)
    assert state["config"]["model_options"] == {} and model_takes_normals(
        model_from_checkpoint(tmp_path / "run" / "last.pt")
    )


def test_unknown_normals_survive_png_and_resizing(tmp_path):
    import cv2

    from sspn_ops.training.data.normals import resize_normals

    n = np.zeros((4, 4, 3), np.float32)
    n[:2] = [0, 0, -1]  # the top half known, the bottom half unknown
    for bits in (8, 16):
        cv2.imwrite(str(tmp_path / f"n{bits}.png"), encode_normals_png(n, bits))
        back = read_normals(tmp_path / f"n{bits}.png")
        np.testing.assert_array_equal(back[2:], 0)
        np.testing.assert_allclose(back[:2], n[:2], atol=1e-2)
    small = resize_normals(back, (2, 2))
    np.testing.assert_array_equal(small[1], 0)  # cells of unknown normals stay unknown
    np.testing.assert_allclose(np.linalg.norm(small[0], axis=-1), 1, atol=1e-5)


@pytest.mark.parametrize(
    "takes, given, names, message",
    [
        (
            True,
            False,
            {},
            r"^checkpoint 'm\.pt': its model takes surface normals \(trained with --normals\); none given$",
        ),
        (
            False,
            True,
            {},
            r"^normals given, but the model of checkpoint 'm\.pt' takes none \(trained without --normals\)$",
        ),
        (
            False,
            True,
            dict(normals_name="--normals", checkpoint_name="--checkpoint"),
            r"^--normals given, .* --checkpoint ",
        ),
    ],
)
def test_one_rule_for_normals_at_inference_named_as_the_caller_calls_them(takes, given, names, message):
    from sspn_ops.training.runner import check_normals_given

    check_normals_given(takes, takes, "m.pt")  # given exactly when taken: no error
    with pytest.raises(ValueError, match=message):
        check_normals_given(takes, given, "m.pt", **names)
