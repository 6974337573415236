"""KITTI through the commands: train on the annotated tree with images from a separate raw tree
(--rgb-root), validate on the val split, evaluate the 1000-frame selection's layout with
--save-pred (the benchmark server's uint16 x256 PNGs, named as the LiDAR inputs)."""

import numpy as np
import pytest
import torch

cv2 = pytest.importorskip("cv2")

from sspn_ops.cli.main import main  # noqa: E402

H, W = 40, 100
DRIVES = {"train": "2011_09_26_drive_0001_sync", "val": "2011_09_26_drive_0002_sync"}


def _png16(path, depth_m):
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.round(depth_m * 256).astype(np.uint16))


def _rgb(path, seed):
    path.parent.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    img = cv2.resize(rng.integers(0, 256, (H // 4, W // 4, 3), dtype=np.uint8), (W, H), interpolation=cv2.INTER_NEAREST)
    cv2.imwrite(str(path), img)


def _depth(offset):
    r, c = np.mgrid[0:H, 0:W]
    return (5 + offset + r / 10 + c / 100).astype(np.float32)


@pytest.fixture(scope="module")
def kitti(tmp_path_factory):
    """kitti_depth/{data_depth_annotated,data_depth_velodyne}/{train,val}, depth_selection/
    val_selection_cropped, and the images in a separate kitti_raw tree."""
    base = tmp_path_factory.mktemp("kitti")
    root, raw = base / "kitti_depth", base / "kitti_raw"
    for k, (split, drive) in enumerate(DRIVES.items()):
        for i, frame in enumerate(("0000000005", "0000000006")):
            gt = _depth(10 * k + i)
            lidar = np.where((np.arange(H)[:, None] % 3 == 0) & (np.arange(W)[None] % 4 == 0), gt, 0)
            _png16(
                root / "data_depth_annotated" / split / drive / "proj_depth/groundtruth/image_02" / f"{frame}.png", gt
            )
            _png16(
                root / "data_depth_velodyne" / split / drive / "proj_depth/velodyne_raw/image_02" / f"{frame}.png",
                lidar,
            )
            _rgb(raw / drive[:10] / drive / "image_02/data" / f"{frame}.png", 10 * k + i)
            if split == "val":
                sel = root / "depth_selection" / "val_selection_cropped"
                _rgb(sel / "image" / f"{drive}_image_{frame}_image_02.png", 10 * k + i)
                _png16(sel / "velodyne_raw" / f"{drive}_velodyne_raw_{frame}_image_02.png", lidar)
                _png16(sel / "groundtruth_depth" / f"{drive}_groundtruth_depth_{frame}_image_02.png", gt)
    return root, raw


def test_train_on_the_tree_and_evaluate_the_selection(kitti, tmp_path, capsys):
    root, raw = kitti
    out = tmp_path / "run"
    argv = ["train", "--data", "kitti", "--model", "cspn", "--train", str(root), "--val", str(root)]
    argv += ["--val-split", "val", "--rgb-root", str(raw), "--crop", "32,96", "--epochs", "1", "--batch-size", "2"]
    assert main(argv + ["--device", "cpu", "--out", str(out), "--quiet", "--no-plot"]) == 0
    printed = capsys.readouterr().out
    assert "train: 2 samples of kitti, split train; val: 2 frames, split val" in printed
    assert "sampling         lidar" in printed and "240x1216" not in printed
    # the per-epoch validation prints KITTI's table: mm and 1/km
    head = next(line for line in printed.splitlines() if line.startswith("method"))
    assert head.split("  ")[0] == "method" and "RMSE mm" in head and "iMAE 1/km" in head and "δ" not in head

    pred = tmp_path / "pred"
    base = ["eval", "--checkpoint", str(out / "last.pt"), "--root", str(root), "--device", "cpu", "--quiet"]
    assert main(base + ["--crop", "none", "--save-pred", str(pred)]) == 0
    printed = capsys.readouterr().out
    assert "2 frames of kitti, split val_selection_cropped" in printed  # the default split where there is one
    assert "data             kitti" in printed and "checkpoint" in printed.split("data             kitti")[1][:40]
    assert "cspn (lidar)" in printed and "wrote 2 predictions (uint16 PNG x256)" in printed
    assert "note:" not in printed  # whole frames: what the benchmark takes
    names = sorted(p.name for p in pred.iterdir())
    assert names == [f"{DRIVES['val']}_velodyne_raw_{f}_image_02.png" for f in ("0000000005", "0000000006")]
    png = cv2.imread(str(pred / names[0]), cv2.IMREAD_UNCHANGED)
    assert png.dtype == np.uint16 and png.shape == (H, W)

    # the saved PNG is the model's prediction within KITTI's 1/256 m
    from sspn_ops.training.checkpoint import model_from_checkpoint
    from sspn_ops.training.data import KittiDepthCompletion

    item = KittiDepthCompletion(root, split="val_selection_cropped", crop=None)[0]
    with torch.no_grad():
        want = model_from_checkpoint(out / "last.pt")(item["rgb"][None], item["sparse"][None], item["mask"][None])
    assert np.abs(png / 256.0 - want["depth"][0, 0].numpy()).max() <= 0.5 / 256 + 1e-6

    # the metrics printed are those of the saved predictions against the ground truth
    from sspn_ops.metrics import depth_metrics

    saved = np.stack([cv2.imread(str(pred / n), cv2.IMREAD_UNCHANGED) / 256.0 for n in names])
    gts = np.stack([_depth(10 + i) for i in range(2)])
    row = next(line for line in printed.splitlines() if line.startswith("cspn (lidar)")).split()[2:]
    assert float(row[0]) == pytest.approx(depth_metrics(saved, gts)["rmse_mm"], abs=1.0)

    # the checkpoint's 32x96 bottom crop: the note says the benchmark wants whole frames
    assert main(base + ["--save-pred", str(tmp_path / "cropped")]) == 0
    printed = capsys.readouterr().out
    assert "crop             32x96 (HxW), bottom" in printed and "note: these predictions are of cropped" in printed


def test_kitti_test_split_writes_predictions_without_metrics(kitti, tmp_path, capsys):
    root, raw = kitti
    sel = tmp_path / "depth_selection" / "test_depth_completion_anonymous"
    for i in range(2):
        _rgb(sel / "image" / f"{i:010d}.png", i)
        _png16(sel / "velodyne_raw" / f"{i:010d}.png", np.where(np.arange(H)[:, None] % 3 == 0, _depth(i), 0))
    out = tmp_path / "run"
    argv = ["train", "--data", "kitti", "--model", "cspn", "--train", str(root), "--rgb-root", str(raw)]
    argv += ["--crop", "32,96", "--max-steps", "1", "--batch-size", "2", "--device", "cpu", "--no-plot"]
    assert main(argv + ["--out", str(out), "--quiet"]) == 0
    capsys.readouterr()
    ev = ["eval", "--checkpoint", str(out / "last.pt"), "--root", str(tmp_path), "--split", "test", "--crop", "none"]
    assert main(ev + ["--device", "cpu", "--quiet", "--save-pred", str(tmp_path / "submit")]) == 0
    printed = capsys.readouterr().out
    assert "no valid ground truth in these frames: no metrics" in printed
    assert sorted(p.name for p in (tmp_path / "submit").iterdir()) == ["0000000000.png", "0000000001.png"]
