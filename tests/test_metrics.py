"""Metrics against values computed by hand (formulas in sspn_ops/metrics.py)."""

import math

import numpy as np
import pytest
import torch

from sspn_ops.metrics import NAMES, depth_metrics, format_metrics_table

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
