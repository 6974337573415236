"""evaluate(): the mean over images of the per-image metrics."""

import math

import numpy as np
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


def test_max_depth_and_every_prediction_reaches_the_sink():
    seen = []

    def sink(index, pred):
        seen.append((index.tolist(), tuple(pred.shape)))

    near = dict(_batch(3.0), index=torch.tensor([0]))
    far = dict(_batch(30.0), index=torch.tensor([1]))  # beyond a 10 m cap: left out
    m = evaluate(_Constant(), [near, far], torch.device("cpu"), max_depth=10.0, on_prediction=sink)
    assert m["rmse"] == pytest.approx(2.0)
    assert seen == [([0], (1, 1, 4, 5)), ([1], (1, 1, 4, 5))]
    assert evaluate(_Constant(), [near, far], torch.device("cpu"))["rmse"] == pytest.approx((2 + 29) / 2)


class _Frames:
    """What PredictionWriter needs of a dataset."""

    def __init__(self, scale, names):
        self.prediction_scale, self.names = scale, names

    def prediction_name(self, i):
        return self.names[i]


@pytest.mark.parametrize(
    "scale,names,tolerance",
    [
        (256.0, ["drive/image_02/0000000005.png", "drive/image_02/0000000006.png"], 0.5 / 256),  # KITTI
        (None, ["official/00001.npy", "official/00002.npy"], 0.0),  # NYU: float32 metres, exact
        (1000.0, ["sync_depth_00000.png", "sync_depth_00050.png"], 0.5 / 1000),  # a folder in mm
    ],
)
def test_saved_predictions_round_trip(tmp_path, scale, names, tolerance):
    from sspn_ops.training.predictions import PredictionWriter, read_prediction

    g = torch.Generator().manual_seed(0)
    pred = torch.rand(2, 1, 6, 7, generator=g) * 60 + 0.5  # within uint16 mm (65.5 m)
    pred[0, 0, 0, 0] = -1.0  # a PNG has no negative depth: written as 0, "none"
    writer = PredictionWriter(tmp_path / "pred", _Frames(scale, names))
    writer(torch.tensor([1, 0]), pred)
    assert writer.written == [tmp_path / "pred" / names[1], tmp_path / "pred" / names[0]]
    for row, index in enumerate((1, 0)):  # the batch's row 0 is frame 1
        back = read_prediction(tmp_path / "pred" / names[index], scale)
        want = pred[row, 0].numpy() if scale is None else pred[row, 0].clamp(min=0).numpy()  # .npy: as predicted
        assert back.shape == (6, 7) and back.dtype == np.float32
        assert np.abs(back - want).max() <= tolerance + 1e-6
    if scale is not None:
        import cv2

        img = cv2.imread(str(tmp_path / "pred" / names[1]), cv2.IMREAD_UNCHANGED)
        assert img.dtype == np.uint16 and img[0, 0] == 0
        assert img[1, 1] == round(float(pred[0, 0, 1, 1]) * scale)
    leftovers = [p for p in (tmp_path / "pred").rglob("*") if p.is_file() and p.name.startswith(".")]
    assert leftovers == []


def test_a_failed_write_keeps_the_previous_file(tmp_path, monkeypatch):
    from sspn_ops.training import predictions

    target = tmp_path / "a.png"
    predictions.write_atomic(target, b"old")

    def broken_replace(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(predictions.os, "replace", broken_replace)
    with pytest.raises(OSError, match="disk full"):
        predictions.write_atomic(target, b"new")
    assert target.read_bytes() == b"old" and sorted(p.name for p in tmp_path.iterdir()) == ["a.png"]


def test_save_pred_must_be_a_folder(tmp_path):
    from sspn_ops.training.predictions import PredictionWriter

    (tmp_path / "file").write_text("")
    with pytest.raises(ValueError, match="--save-pred must be a folder, got the file"):
        PredictionWriter(tmp_path / "file", _Frames(None, []))
