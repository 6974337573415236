"""Metrics against values computed by hand (formulas in sspn_ops/metrics.py)."""

import math

import numpy as np
import pytest
import torch

from sspn_ops.metrics import (
    LABELS,
    NAMES,
    TABLES,
    depth_metrics,
    format_metrics_line,
    format_metrics_table,
    table_for_depth_scale,
)

# Valid pixels: (p, g) = (1, 1), (2, 2.5), (3, 2); the fourth has g = 0 and is left out.
PRED = np.array([[1.0, 2.0], [3.0, 0.5]])
GT = np.array([[1.0, 2.5], [2.0, 0.0]])


def test_hand_computed_values():
    m = depth_metrics(PRED, GT)
    assert set(m) == set(NAMES)
    assert m["rmse"] == pytest.approx(math.sqrt((0 + 0.25 + 1) / 3))
    assert m["mae"] == pytest.approx(0.5)
    assert m["rel"] == pytest.approx((0 + 0.2 + 0.5) / 3)
    # ratios max(p/g, g/p) = 1, 1.25, 1.5; "< 1.25" is strict
    for name in ("d102", "d105", "d110", "d125"):
        assert m[name] == pytest.approx(100 / 3)
    assert m["d125_2"] == pytest.approx(100.0) and m["d125_3"] == pytest.approx(100.0)
    assert m["rmse_mm"] == pytest.approx(1000 * m["rmse"]) and m["mae_mm"] == pytest.approx(500.0)
    # inverse depth in 1/km: 1000/p - 1000/g = 0, 500 - 400, 333.3 - 500
    assert m["irmse"] == pytest.approx(math.sqrt((100**2 + (1000 / 3 - 500) ** 2) / 3))
    assert m["imae"] == pytest.approx((100 + 500 - 1000 / 3) / 3)


def test_batch_reduce_and_per_image_mask():
    pred = torch.tensor(np.stack([PRED, GT]))[:, None]  # (2,1,2,2); the second image is perfect
    gt = torch.tensor(np.stack([GT, GT]))[:, None]
    per = depth_metrics(pred, gt, reduce=False)
    assert per["rel"].shape == (2,)
    assert per["rel"][1] == 0 and per["d102"][1] == 100
    assert depth_metrics(pred, gt)["rel"] == pytest.approx(per["rel"].mean().item())
    mask = np.array([[1, 0], [0, 1]])  # only pixel (0,0) remains valid (g(1,1) = 0)
    assert depth_metrics(PRED, GT, mask)["rmse"] == 0


def test_nonpositive_prediction_is_never_within_threshold():
    m = depth_metrics(np.array([[0.0, 2.0]]), np.array([[1.0, 2.0]]))
    assert m["d125_3"] == pytest.approx(50.0)
    assert m["imae"] == pytest.approx(1000 / 2)  # 1/p taken as 0 for p <= 0: |0 - 1000| over 2 pixels


def test_no_valid_pixel_is_nan():
    assert math.isnan(depth_metrics(np.ones((2, 2)), np.zeros((2, 2)))["rmse"])


@pytest.mark.parametrize(
    "pred,gt,message",
    [
        (np.ones((2, 2)), np.ones((2, 3)), "same shape"),
        (np.ones((2, 2, 2, 2)), np.ones((2, 2, 2, 2)), r"\(B,1,H,W\)"),
        ([1.0], np.ones(1), "must be a torch tensor or numpy array"),
    ],
)
def test_bad_input(pred, gt, message):
    with pytest.raises((ValueError, TypeError), match=message):
        depth_metrics(pred, gt)


def test_table():
    text = format_metrics_table({"a": depth_metrics(PRED, GT)}, extra={"a": {"ms": "12"}})
    assert "REL" in text and "δ1.05 %" in text and "0.233" in text and "12" in text


def test_each_threshold_counts_its_own_pixels():
    # gt 2 m everywhere; ratios max(p/g, g/p) = 1.01, 1.04 (an underestimate), 1.08, 1.2, 1.5, 1.9, 2.5
    ratios = np.array([1.01, 1.04, 1.08, 1.2, 1.5, 1.9, 2.5])
    pred = 2.0 * ratios
    pred[1] = 2.0 / 1.04
    m = depth_metrics(pred[None], np.full((1, 7), 2.0))
    for name, below in (("d102", 1), ("d105", 2), ("d110", 3), ("d125", 4), ("d125_2", 5), ("d125_3", 6)):
        assert m[name] == pytest.approx(100 * below / 7), name


def test_max_depth_leaves_out_far_ground_truth():
    pred, gt = np.array([[1.0, 5.0, 20.0]]), np.array([[1.5, 5.0, 12.0]])
    assert depth_metrics(pred, gt)["mae"] == pytest.approx((0.5 + 0 + 8) / 3)
    assert depth_metrics(pred, gt, max_depth=10.0)["mae"] == pytest.approx(0.25)
    assert depth_metrics(pred, gt, max_depth=12.0)["mae"] == pytest.approx((0.5 + 0 + 8) / 3)  # "<=" keeps 12 m
    with pytest.raises(ValueError, match="max_depth must be a positive number of metres or None, got 0"):
        depth_metrics(pred, gt, max_depth=0)


# The table of PRED/GT, computed by hand (see test_hand_computed_values): RMSE sqrt(1.25/3) m,
# MAE 0.5 m, REL 0.7/3; iRMSE sqrt((100² + 166.67²)/3) = 112.22 1/km, iMAE 266.67/3 = 88.89 1/km.
@pytest.mark.parametrize(
    "table,header,row",
    [
        (
            "nyu",
            ["RMSE m", "MAE m", "REL", "δ1.02 %", "δ1.05 %", "δ1.10 %", "δ1.25 %", "δ1.25² %", "δ1.25³ %"],
            ["0.645", "0.500", "0.233", "33.3", "33.3", "33.3", "33.3", "100.0", "100.0"],
        ),
        (
            "kitti",
            ["RMSE mm", "MAE mm", "iRMSE 1/km", "iMAE 1/km", "REL"],
            ["645.5", "500.0", "112.22", "88.89", "0.233"],
        ),
    ],
)
def test_dataset_tables(table, header, row):
    text = format_metrics_table({"hand": depth_metrics(PRED, GT)}, table=table)
    head, rule, body = text.splitlines()
    assert [LABELS[n] for n in TABLES[table]] == header
    assert [c.strip() for c in head.split("  ") if c.strip()] == ["method", *header]
    assert body.split() == ["hand", *row]
    line = format_metrics_line(depth_metrics(PRED, GT), table)
    assert line == ", ".join(f"{h} {v}" for h, v in zip(header, row))


@pytest.mark.parametrize(
    "scale,explicit,want",
    [(256.0, None, "kitti"), (1000.0, None, "nyu"), (5000.0, None, "nyu"), (None, None, "nyu"), (256.0, "nyu", "nyu")]
    + [(1000.0, "kitti", "kitti")],
)
def test_table_for_depth_scale(scale, explicit, want):
    assert table_for_depth_scale(scale, explicit) == want


def test_unknown_table():
    with pytest.raises(ValueError, match="metrics table must be one of nyu, kitti, got 'eth3d'"):
        format_metrics_table({"a": depth_metrics(PRED, GT)}, table="eth3d")


def _kitti_frame(real_data, frame="0000000050"):
    from sspn_ops.completion.depth_io import read_depth, read_rgb

    root = real_data / "metric3d_demo" / "kitti_demo"
    if not (root / "depth" / f"{frame}.png").is_file():
        pytest.skip(f"{root} has no KITTI frame {frame}")
    return read_rgb(root / "rgb" / f"{frame}.png"), read_depth(root / "depth" / f"{frame}.png", "kitti"), root


def _scan_lines(gt):
    """A LiDAR-like input from KITTI's annotated depth: every 4th row, every 2nd column (~2.6%)."""
    r, c = np.mgrid[0 : gt.shape[0], 0 : gt.shape[1]]
    return ((gt > 0) & (r % 4 == 0) & (c % 2 == 0)).astype(np.float32)


def test_kitti_table_on_a_real_frame(real_data):
    from sspn_ops.completion.core import complete_depth

    rgb, gt, _ = _kitti_frame(real_data)
    mask = _scan_lines(gt)
    dense = complete_depth(rgb, gt * mask, mask)
    held_out = gt * (mask == 0)  # score only pixels the input did not give
    m = depth_metrics(dense, held_out)
    print(format_metrics_table({"multigrid": m}, table="kitti"))
    # the devkit's definitions, again in numpy: errors in mm, inverse depth in 1/km = 1000 / metres
    v = held_out > 0
    p, g = dense[v].astype(np.float64), held_out[v].astype(np.float64)
    assert m["rmse_mm"] == pytest.approx(1000 * np.sqrt(np.mean((p - g) ** 2)), rel=1e-6)
    assert m["mae_mm"] == pytest.approx(1000 * np.mean(np.abs(p - g)), rel=1e-6)
    assert m["irmse"] == pytest.approx(np.sqrt(np.mean((1000 / p - 1000 / g) ** 2)), rel=1e-6)
    assert m["imae"] == pytest.approx(np.mean(np.abs(1000 / p - 1000 / g)), rel=1e-6)
    # KITTI's magnitudes (leaderboard: RMSE 0.7-1.5 m, iRMSE 1.5-4 1/km); measured 1104 mm, 365 mm, 1.65, 0.96
    assert 300 < m["rmse_mm"] < 3000 and 100 < m["mae_mm"] < m["rmse_mm"]
    assert 0.3 < m["irmse"] < 10 and 0.1 < m["imae"] < m["irmse"]
    assert 0.001 < m["rel"] < 0.1


def test_complete_gt_prints_the_kitti_table_for_kitti_depth(real_data, tmp_path, capsys):
    import cv2

    from sspn_ops.cli.main import main

    rgb, gt, root = _kitti_frame(real_data, "0000000005")
    cv2.imwrite(str(tmp_path / "sparse.png"), np.rint(gt * _scan_lines(gt) * 256).astype(np.uint16))
    argv = ["complete", "--rgb", str(root / "rgb/0000000005.png"), "--sparse", str(tmp_path / "sparse.png")]
    argv += ["--gt", str(root / "depth/0000000005.png"), "--out", str(tmp_path / "d.png"), "--levels", "4"]
    assert main(argv + ["--depth-scale", "kitti"]) == 0
    out = capsys.readouterr().out
    print(out)
    lines = out.splitlines()
    at = next(i for i, line in enumerate(lines) if line.startswith("method"))
    head, row = lines[at], lines[at + 2]  # ours first, then linear interpolation and the CSPN schedule
    assert head.split("  ")[0] == "method" and "RMSE mm" in head and "iRMSE 1/km" in head and "δ" not in head
    assert row.startswith("ours (training-free)") and lines[at + 3].startswith("linear interpolation")
    rmse_mm, mae_mm, irmse, imae, rel = (float(v) for v in row.split()[2:7])  # after "ours (training-free)"
    assert 100 < rmse_mm < 3000 and mae_mm < rmse_mm and 0.1 < irmse < 10 and imae < irmse and rel < 0.1
    # the same files with --metrics nyu: the NYU table, in metres
    assert main(argv + ["--depth-scale", "kitti", "--metrics", "nyu"]) == 0
    lines = capsys.readouterr().out.splitlines()
    at = max(i for i, line in enumerate(lines) if line.startswith("method"))  # print(out) above is captured too
    head, row = lines[at], lines[at + 2]
    assert head.split()[1:3] == ["RMSE", "m"] and "δ1.25³ %" in head
    assert float(row.split()[2]) == pytest.approx(rmse_mm / 1000, abs=1e-3)


def test_max_depth_takes_any_real_number_but_a_bool():
    import numpy as np

    from sspn_ops.metrics import depth_metrics

    gt = torch.tensor([[1.0, 2.0], [3.0, 20.0]])
    pred = gt.clone()
    pred[1, 1] = 40.0  # wrong only beyond the cap
    assert depth_metrics(pred, gt, max_depth=np.float32(10.0))["rmse"] == 0.0
    with pytest.raises(ValueError, match="max_depth must be a positive number of metres or None, got True"):
        depth_metrics(pred, gt, max_depth=True)
