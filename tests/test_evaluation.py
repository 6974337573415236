"""evaluate(): the mean over images of the per-image metrics."""

import math

import pytest
import torch

from sspn_ops.training.evaluation import evaluate


class _Constant(torch.nn.Module):
    def forward(self, rgb, sparse, mask):
        return {"depth": torch.ones_like(sparse)}


def _batch(gt_value):
    gt = torch.full((1, 1, 4, 5), gt_value)
    return {
        "rgb": torch.zeros(1, 3, 4, 5),
        "sparse": torch.zeros(1, 1, 4, 5),
        "mask": torch.zeros(1, 1, 4, 5),
        "gt": gt,
    }


def test_image_without_valid_ground_truth_is_left_out():
    # pred 1 m against gt 3 m (error 2 m, REL 2/3), then a frame whose ground truth is all invalid
    m = evaluate(_Constant(), [_batch(3.0), _batch(0.0)], torch.device("cpu"))
    assert m["rmse"] == pytest.approx(2.0) and m["mae"] == pytest.approx(2.0) and m["rel"] == pytest.approx(2 / 3)
    assert m["d125_3"] == 0.0
    assert math.isnan(evaluate(_Constant(), [_batch(0.0)], torch.device("cpu"))["rmse"])
    with pytest.raises(ValueError, match="empty"):
        evaluate(_Constant(), [], torch.device("cpu"))
