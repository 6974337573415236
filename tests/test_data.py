"""Data loaders on small files written here: NYUv2 h5, KITTI folders (both layouts), a generic folder."""

import numpy as np
import pytest
import torch

h5py = pytest.importorskip("h5py")
cv2 = pytest.importorskip("cv2")

from sspn_ops.training.data import Augmentation, KittiDepthCompletion, NYUv2H5, RGBDFolder, SparseSampler, build_dataset  # noqa: E402


def textured(H, W, seed=0):
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, (H // 4 + 1, W // 4 + 1, 3), dtype=np.uint8)
    return cv2.resize(small, (W, H), interpolation=cv2.INTER_NEAREST)


def ramp_depth(H, W):
    """Depth that encodes the position: row r, column c -> 1 + r / 100 + c / 10000 metres."""
    r, c = np.mgrid[0:H, 0:W]
    return (1 + r / 100 + c / 10000).astype(np.float32)


@pytest.fixture
def nyu_files(tmp_path):
    files = []
    for i in range(3):
        f = tmp_path / "nyu" / "scene" / f"{i:05d}.h5"
        f.parent.mkdir(parents=True, exist_ok=True)
        with h5py.File(f, "w") as h:
            h["rgb"] = textured(60, 80, i).transpose(2, 0, 1)
            d = ramp_depth(60, 80)
            d[:5] = 0  # invalid rows
            h["depth"] = d
        files.append(f)
    return tmp_path / "nyu"


def test_nyu_center_crop_and_shapes(nyu_files):
    ds = NYUv2H5(nyu_files, crop=(40, 48), sampler=SparseSampler("random", 50))
    assert len(ds) == 3
    item = ds[0]
    assert item["rgb"].shape == (3, 40, 48) and item["rgb"].dtype == torch.float32
    assert item["gt"].shape == item["sparse"].shape == item["mask"].shape == (1, 40, 48)
    # centre crop: rows 10..49, cols 16..63
    assert np.isclose(item["gt"][0, 0, 0].item(), 1 + 10 / 100 + 16 / 10000)
    assert 0 < item["mask"].sum() <= 50
    m = item["mask"] > 0
    assert torch.equal(item["sparse"][m], item["gt"][m])


def test_nyu_default_crop_is_the_papers(nyu_files):
    with pytest.raises(ValueError, match="crop 448x608"):
        NYUv2H5(nyu_files)[0]


def test_resize_after_crop(nyu_files):
    item = NYUv2H5(nyu_files, crop=(40, 48), size=(20, 24), sampler=SparseSampler("random", 10))[1]
    assert item["rgb"].shape == (3, 20, 24) and item["gt"].shape == (1, 20, 24)


def test_random_sampling_new_each_epoch_in_training_fixed_in_eval(nyu_files):
    train = NYUv2H5(nyu_files, crop=(40, 48), sampler=SparseSampler("random", 30), augment=Augmentation(flip=0.0))
    a = train[0]["mask"]
    assert torch.equal(a, train[0]["mask"])  # same epoch, same points
    train.set_epoch(1)
    assert not torch.equal(a, train[0]["mask"])
    ev = NYUv2H5(nyu_files, crop=(40, 48), sampler=SparseSampler("random", 30))
    b = ev[0]["mask"]
    ev.set_epoch(5)
    assert torch.equal(b, ev[0]["mask"])


def test_keypoints_are_cached_in_memory_and_on_disk(nyu_files, tmp_path):
    sampler = SparseSampler("keypoint", 40, cache_dir=tmp_path / "cache")
    ds = NYUv2H5(nyu_files, crop=(40, 48), sampler=sampler)
    first = ds[0]
    assert 0 < first["mask"].sum() <= 40
    assert torch.equal(first["mask"], ds[0]["mask"])
    assert sampler.detections == 1
    again = SparseSampler("keypoint", 40, cache_dir=tmp_path / "cache")
    ds2 = NYUv2H5(nyu_files, crop=(40, 48), sampler=again)
    assert torch.equal(ds2[0]["mask"], first["mask"]) and again.detections == 0
    assert len(list((tmp_path / "cache").glob("*.npy"))) == 1


def test_flip_moves_samples_with_the_frame(nyu_files):
    plain = NYUv2H5(nyu_files, crop=(40, 48), sampler=SparseSampler("keypoint", 40))
    flipped = NYUv2H5(
        nyu_files,
        crop=(40, 48),
        sampler=SparseSampler("keypoint", 40),
        augment=Augmentation(flip=1.0, brightness=0, contrast=0, saturation=0),
    )
    a, b = plain[2], flipped[2]
    for k in ("gt", "sparse", "mask", "rgb"):
        assert torch.allclose(b[k], a[k].flip(-1)), k


def test_color_jitter_changes_only_the_image(nyu_files):
    plain = NYUv2H5(nyu_files, crop=(40, 48), sampler=SparseSampler("keypoint", 40))
    jit = NYUv2H5(
        nyu_files, crop=(40, 48), sampler=SparseSampler("keypoint", 40), augment=Augmentation(flip=0.0), seed=3
    )
    a, b = plain[0], jit[0]
    assert not torch.allclose(a["rgb"], b["rgb"])
    assert 0 <= b["rgb"].min() and b["rgb"].max() <= 1
    for k in ("gt", "sparse", "mask"):
        assert torch.equal(a[k], b[k])
    assert torch.equal(jit[0]["rgb"], b["rgb"])  # deterministic for (seed, epoch, index)


def _png16(path, depth_m):
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.round(depth_m * 256).astype(np.uint16))


def _rgb(path, img):
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))


def test_kitti_selection_layout_bottom_crop_and_lidar(tmp_path):
    root = tmp_path / "val_selection_cropped"
    H, W = 40, 100
    drive = "2011_09_26_drive_0002_sync"
    gt = ramp_depth(H, W)
    lidar = np.zeros_like(gt)
    lidar[::7, ::5] = gt[::7, ::5]
    for frame in ("0000000005", "0000000006"):
        _rgb(root / "image" / f"{drive}_image_{frame}_image_02.png", textured(H, W))
        _png16(root / "velodyne_raw" / f"{drive}_velodyne_raw_{frame}_image_02.png", lidar)
        _png16(root / "groundtruth_depth" / f"{drive}_groundtruth_depth_{frame}_image_02.png", gt)
    ds = KittiDepthCompletion(root, crop=(24, 80))
    assert len(ds) == 2
    item = ds[0]
    assert item["gt"].shape == (1, 24, 80)
    # bottom crop: rows 16..39, centred columns 10..89; uint16/256 quantisation
    assert abs(item["gt"][0, 0, 0].item() - (1 + 16 / 100 + 10 / 10000)) < 1 / 256
    assert torch.equal(item["mask"], (item["sparse"] > 0).float())
    assert item["mask"].sum() == ((lidar[16:40, 10:90] > 0).sum())
    rnd = KittiDepthCompletion(root, crop=(24, 80), sampler=SparseSampler("random", 20))[0]
    assert rnd["mask"].sum() == 20


def test_kitti_training_tree(tmp_path):
    H, W = 40, 100
    drive = "2011_09_26_drive_0001_sync"
    gt = ramp_depth(H, W)
    _png16(tmp_path / "data_depth_annotated/train" / drive / "proj_depth/groundtruth/image_02/0000000005.png", gt)
    _png16(
        tmp_path / "data_depth_velodyne/train" / drive / "proj_depth/velodyne_raw/image_02/0000000005.png",
        gt * (gt > 1.3),
    )
    _rgb(tmp_path / "raw/2011_09_26" / drive / "image_02/data/0000000005.png", textured(H, W))
    ds = build_dataset("kitti", tmp_path, crop=(24, 80))
    assert len(ds) == 1 and ds[0]["rgb"].shape == (3, 24, 80)
    with pytest.raises(FileNotFoundError, match="no KITTI depth-completion frames"):
        KittiDepthCompletion(tmp_path, split="val")


def test_folder_pairs_by_number(tmp_path):
    for i in (0, 50, 100):
        _rgb(tmp_path / "rgb" / f"rgb_{i:05d}.jpg", textured(30, 40, i))
        d = ramp_depth(30, 40) + i / 10
        (tmp_path / "depth").mkdir(exist_ok=True)
        cv2.imwrite(str(tmp_path / "depth" / f"sync_depth_{i:05d}.png"), np.round(d * 1000).astype(np.uint16))
    ds = RGBDFolder(tmp_path, sampler=SparseSampler("random", 25))
    assert len(ds) == 3
    item = ds[1]
    assert item["rgb"].shape == (3, 30, 40)
    assert abs(item["gt"][0, 0, 0].item() - 6.0) < 1e-3
    assert item["mask"].sum() == 25


def test_bad_arguments(tmp_path, nyu_files):
    with pytest.raises(ValueError, match="sampling must be one of"):
        SparseSampler("grid")
    with pytest.raises(ValueError, match="points must be an integer >= 1, got 0"):
        SparseSampler("random", 0)
    with pytest.raises(FileNotFoundError, match="NYUv2 root not found"):
        NYUv2H5(tmp_path / "missing")
    with pytest.raises(ValueError, match="sampling 'lidar' needs"):
        NYUv2H5(nyu_files, crop=(40, 48), sampler=SparseSampler("lidar"))[0]
    with pytest.raises(ValueError, match="dataset must be one of"):
        build_dataset("scannet", tmp_path)
    with pytest.raises(ValueError, match="crop must be"):
        NYUv2H5(nyu_files, crop=(40,))


def test_real_nyu_frames_load(real_data):
    files = sorted(real_data.rglob("derived_h5/*.h5"))
    if not files:
        pytest.skip("no derived_h5 frames")
    ds = NYUv2H5(files, crop=(416, 544), sampler=SparseSampler("keypoint", 800))
    item = ds[0]
    assert item["gt"].shape == (1, 416, 544)
    assert 100 < item["mask"].sum() <= 800
