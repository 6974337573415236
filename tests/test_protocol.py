"""Data settings: presets, the order command line > --protocol > checkpoint > dataset default,
and what old and new checkpoints store."""

import pytest

from sspn_ops.training.protocol import FIELDS, PRESETS, checkpoint_settings, resolve

NLSPN = dict(
    data="nyu",
    sampling="random",
    points=500,
    size=(240, 320),
    resize_first=True,
    crop=(228, 304),
    max_depth=10.0,
    eval_max_depth=10.0,
)
SSPN = dict(data="nyu", sampling="keypoint", points=800, size=None, crop=(448, 608), max_depth=10.0)
CKPT = dict(data="nyu", sampling="random", points=100, crop=(416, 544), size=(208, 272), max_depth=10.0)


@pytest.mark.parametrize(
    "explicit,protocol,checkpoint,want,sources",
    [
        # the presets alone
        ({}, "nlspn", None, NLSPN, {f: "protocol nlspn" for f in NLSPN}),
        ({}, "sspn", None, SSPN, {f: "protocol sspn" for f in SSPN}),
        # dataset defaults
        ({}, None, None, dict(data="nyu", sampling="keypoint", points=800, crop=(448, 608), max_depth=10.0), {}),
        (
            {"data": "kitti"},
            None,
            None,
            dict(sampling="lidar", crop=(240, 1216), max_depth=90.0, eval_max_depth=None),
            {"data": "option", "crop": "default"},
        ),
        ({"data": "folder"}, None, None, dict(crop=None, depth_scale=None), {}),
        # an explicit option beats the preset, the rest stays the preset's
        ({"points": 200}, "nlspn", None, dict(NLSPN, points=200), {"points": "option", "crop": "protocol nlspn"}),
        ({"crop": None}, "sspn", None, dict(SSPN, crop=None), {"crop": "option"}),
        # the checkpoint fills what neither sets
        ({}, None, CKPT, CKPT, {f: "checkpoint" for f in CKPT}),
        ({"points": 50}, None, CKPT, dict(CKPT, points=50), {"points": "option", "crop": "checkpoint"}),
        # a preset named on the eval command line beats the checkpoint
        ({}, "nlspn", CKPT, NLSPN, {"crop": "protocol nlspn", "max_depth": "checkpoint"}),
    ],
)
def test_resolution_order(explicit, protocol, checkpoint, want, sources):
    fixed = ("max_depth",) if checkpoint else ()
    s = resolve(explicit, protocol=protocol, checkpoint=checkpoint, fixed=fixed)
    assert set(s.values) == set(FIELDS)
    assert {k: s.values[k] for k in want} == want
    for k, src in sources.items():
        assert s.sources[k] == src, k
    if not explicit and not protocol and not checkpoint:
        assert set(s.sources.values()) == {"default"}


def test_presets_are_the_papers_protocols():
    assert PRESETS["nlspn"].values == dict(NLSPN)
    assert PRESETS["sspn"].values == dict(SSPN, resize_first=False, eval_max_depth=None)


def test_the_networks_range_is_the_checkpoints():
    s = resolve({}, protocol="nlspn", checkpoint=dict(CKPT, max_depth=20.0), fixed=("max_depth",))
    assert s["max_depth"] == 20.0 and s.sources["max_depth"] == "checkpoint"
    with pytest.raises(ValueError, match=r"^max_depth is the checkpoint's \(10.0\) and cannot be changed here$"):
        resolve({"max_depth": 5.0}, checkpoint=CKPT, fixed=("max_depth",))


def test_another_datasets_checkpoint_settings_are_not_used():
    kitti = dict(data="kitti", sampling="lidar", crop=(240, 1216), max_depth=90.0)
    s = resolve({"data": "nyu"}, checkpoint=kitti, fixed=("max_depth",))
    assert s["sampling"] == "keypoint" and s["crop"] == (448, 608) and s["max_depth"] == 90.0
    assert "trained on kitti" in s.describe()


@pytest.mark.parametrize(
    "explicit,protocol,message",
    [
        ({"data": "kitti"}, "nlspn", r"--protocol nlspn is a nyu protocol, but the data is 'kitti'"),
        ({}, "penet", r"protocol must be one of nlspn, sspn, got 'penet'"),
        ({"points": 0}, None, r"points must be an integer >= 1, got 0"),
        ({"crop": (10,)}, None, r"crop must be \(height, width\) in pixels or None, got \(10,\)"),
        ({"eval_max_depth": -1.0}, None, r"eval_max_depth must be a positive number of metres, got -1.0"),
        ({"sampling": "grid"}, None, r"sampling must be one of keypoint, random, lidar, got 'grid'"),
        ({"colour": 1}, None, r"unknown data settings \['colour'\]"),
    ],
)
def test_bad_settings(explicit, protocol, message):
    with pytest.raises(ValueError, match=message):
        resolve(explicit, protocol=protocol)


def test_checkpoint_settings_old_and_new():
    # Before the settings were versioned, train stored crop=None for "the dataset's default".
    old = {
        "model": "sspn",
        "max_depth": 10.0,
        "extra": {"data": "nyu", "sampling": "random", "points": 30, "crop": None},
    }
    assert checkpoint_settings(old) == {"data": "nyu", "sampling": "random", "points": 30, "max_depth": 10.0}
    new = {"max_depth": 90.0, "extra": resolve({"data": "kitti", "crop": None}).to_config()}
    got = checkpoint_settings(new)
    assert got["crop"] is None and got["max_depth"] == 90.0 and got["sampling"] == "lidar"
    listed = {"max_depth": 10.0, "extra": dict(resolve({}).to_config(), crop=[32, 48])}
    assert checkpoint_settings(listed)["crop"] == (32, 48)


def test_describe_names_every_value_and_its_source():
    text = resolve({"points": 300}, protocol="nlspn", checkpoint=CKPT, fixed=("max_depth",)).describe()
    lines = text.splitlines()
    assert lines[0].startswith("data settings (--protocol nlspn: sparse-to-dense NYUv2")
    row = {line.split()[0]: line for line in lines[1:]}
    assert row["points"].split()[-1] == "option" and "at most 300" in row["points"]
    assert "240x320 (HxW)" in row["resize"] and row["resize"].endswith("protocol nlspn")
    assert "resize, then crop" in row["order"]
    assert "228x304 (HxW), centre" in row["crop"]
    assert "10 m (the network's range)" in text and text.splitlines()[-1].split()[-1] == "dataset"
    assert "ground truth in (0, 10] m" in row["evaluated"]
    assert "depth scale" not in text  # folder data only
