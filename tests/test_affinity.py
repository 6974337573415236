import pytest
import torch

from sspn_ops import normalize_affinity


def test_tgass_matches_nlspn_formula_by_hand():
    raw = torch.tensor([0.3, -2.0, 1.0, 0.0, 5.0, -0.1, 0.2, 0.7]).view(1, 8, 1, 1)
    a = torch.tanh(raw) / 4.0  # default gamma: NLSPN's 0.5 * 8
    total = a.abs().sum() + 1e-4
    want = a / max(total.item(), 1.0)
    torch.testing.assert_close(normalize_affinity(raw, "tgass"), want)


def test_tgass_keeps_small_affinities_and_bounds_large_ones():
    small = torch.full((1, 8, 2, 2), 0.01)
    out = normalize_affinity(small, "tgass", gamma=4.0)
    torch.testing.assert_close(out, torch.tanh(small) / 4.0)  # abs-sum < 1: not rescaled
    big = torch.full((1, 8, 2, 2), 10.0)
    out = normalize_affinity(big, "tgass", gamma=1.0)
    assert torch.all(out.abs().sum(1) <= 1.0)


def test_abs_normalises_to_unit_abs_sum_and_takes_eps():
    raw = torch.randn(2, 8, 5, 5)
    out = normalize_affinity(raw, "abs")
    torch.testing.assert_close(out.abs().sum(1), torch.ones(2, 5, 5))
    out_eps = normalize_affinity(raw, "abs", eps=1e-6)
    torch.testing.assert_close(out_eps, raw / (raw.abs().sum(1, keepdim=True) + 1e-6))


def test_softmax():
    raw = torch.randn(1, 9, 3, 3)
    torch.testing.assert_close(normalize_affinity(raw, "softmax").sum(1), torch.ones(1, 3, 3))


def test_gradients_flow():
    raw = torch.randn(1, 8, 3, 3, requires_grad=True)
    for method in ("tgass", "abs", "softmax"):
        (normalize_affinity(raw, method) ** 2).sum().backward()
    assert raw.grad is not None and torch.isfinite(raw.grad).all()


@pytest.mark.parametrize(
    "kwargs,exc,match",
    [
        (dict(method="l2"), ValueError, r"method must be one of \('tgass', 'abs', 'softmax'\), got 'l2'"),
        (dict(method="tgass", gamma=0.0), ValueError, r"gamma must be > 0, got 0.0"),
    ],
)
def test_bad_arguments(kwargs, exc, match):
    with pytest.raises(exc, match=match):
        normalize_affinity(torch.zeros(1, 8, 2, 2), **kwargs)


def test_bad_raw():
    with pytest.raises(ValueError, match=r"raw must be 4-D \(B,K,H,W\), got shape \(8, 2, 2\)"):
        normalize_affinity(torch.zeros(8, 2, 2))
    with pytest.raises(TypeError, match="raw must be a torch.Tensor, got list"):
        normalize_affinity([1.0])
