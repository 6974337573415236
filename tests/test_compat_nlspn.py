"""NLSPNPropagation against a per-sample loop written from NLSPN's published module."""

import pytest
import torch
from propagate_cases import bilinear_dcn as _bilinear_dcn

from sspn_ops.compat.nlspn import NLSPNPropagation, completionformer


def _expected(m, feat_init, guidance, confidence, feat_fix):
    """NLSPN's forward, spelled out sample by sample (k_f = 3)."""
    k, num = m.k_f, m.num
    B, _, H, W = guidance.shape
    oa = m.conv_offset_aff(guidance).detach().double()
    o1, o2, a = oa[:, :num], oa[:, num : 2 * num], oa[:, 2 * num :]
    cat = torch.cat((o1, o2), 1)  # pairs (2n, 2n+1) of this concatenation are (dy, dx)
    offs = []  # per window position: (dy, dx) maps
    j = 0
    for pos in range(num + 1):
        if pos == m.idx_ref:
            offs.append((torch.zeros(B, H, W, dtype=torch.float64), torch.zeros(B, H, W, dtype=torch.float64)))
        else:
            offs.append((cat[:, 2 * j].clone(), cat[:, 2 * j + 1].clone()))
            j += 1
    scale = float(m.aff_scale_const.detach())
    if m.affinity == "TC":
        a = torch.tanh(a / m.tanh_divisor) / scale
    elif m.affinity == "TGASS":
        a = torch.tanh(a / m.tanh_divisor) / (scale + 1e-8)
    if m.conf_prop:
        conf = torch.zeros(B, num, H, W, dtype=torch.float64)
        j = 0
        for pos in range(num + 1):
            hh, ww = pos // k, pos % k
            if pos == m.idx_ref:
                continue
            dy, dx = offs[pos]
            if m.conf_mode == "corrected":
                sy, sx = dy + hh - (k - 1) / 2, dx + ww - (k - 1) / 2
            else:
                if m.legacy:  # the in-place update moves the propagation offsets too
                    dy += hh - (k - 1) / 2
                    dx += ww - (k - 1) / 2
                sy, sx = dy, dx
            for b in range(B):
                for r in range(H):
                    for c in range(W):
                        conf[b, j, r, c] = _bilinear_dcn(
                            confidence[b, 0].double(), r + float(sy[b, r, c]), c + float(sx[b, r, c])
                        )
            j += 1
        a = a * conf
    total = a.abs().sum(1, keepdim=True) + 1e-4
    if m.affinity in ("ASS", "TGASS"):
        total = torch.where(total < 1, torch.ones_like(total), total)
    if m.affinity in ("AS", "ASS", "TGASS"):
        a = a / total
    ref = 1 - a.sum(1, keepdim=True)
    aff = torch.cat([a[:, : m.idx_ref], ref, a[:, m.idx_ref :]], 1)
    mask = ((feat_fix > 0).sum(1, keepdim=True) > 0).double() if m.preserve_input else None
    feat = feat_init.double()
    for _ in range(m.prop_time):
        if mask is not None:
            feat = (1 - mask) * feat + mask * feat_fix.double()
        new = torch.zeros_like(feat)
        for b in range(B):
            for r in range(H):
                for c in range(W):
                    s = 0.0
                    for pos in range(num + 1):
                        dy, dx = offs[pos]
                        py = r + pos // k - 1 + float(dy[b, r, c])
                        px = c + pos % k - 1 + float(dx[b, r, c])
                        s += float(aff[b, pos, r, c]) * _bilinear_dcn(feat[b, 0], py, px)
                    new[b, 0, r, c] = s
        feat = new
    return feat, aff


def _module(**kw):
    torch.manual_seed(0)
    m = NLSPNPropagation(4, prop_time=2, **kw).double()
    torch.nn.init.normal_(m.conv_offset_aff.weight, std=0.3)
    torch.nn.init.normal_(m.conv_offset_aff.bias, std=0.3)
    return m


def _data(H=4, W=5):
    g = torch.Generator().manual_seed(1)
    guidance = torch.randn(1, 4, H, W, generator=g, dtype=torch.float64)
    feat = torch.rand(1, 1, H, W, generator=g, dtype=torch.float64)
    conf = torch.rand(1, 1, H, W, generator=g, dtype=torch.float64)
    fix = feat * (torch.rand(1, 1, H, W, generator=g) < 0.4)
    return feat, guidance, conf, fix


@pytest.mark.parametrize(
    "kw",
    [
        dict(),
        dict(legacy=True),
        dict(conf_mode="corrected"),
        dict(affinity="AS"),
        dict(affinity="ASS"),
        dict(affinity="TC", preserve_input=False),
        dict(conf_prop=False),
    ],
    ids=lambda kw: "-".join(f"{k}={v}" for k, v in kw.items()) or "default",
)
def test_matches_published_loop(kw):
    m = _module(**kw)
    feat, guidance, conf, fix = _data()
    y, steps, offset, aff, const = m(feat, guidance, conf if m.conf_prop else None, fix)
    want_y, want_aff = _expected(m, feat, guidance, conf, fix)
    torch.testing.assert_close(aff.detach(), want_aff, rtol=0, atol=1e-10)
    torch.testing.assert_close(y.detach(), want_y, rtol=0, atol=1e-10)
    assert len(steps) == 2 and offset.shape == (1, 18, 4, 5) and const.shape == (1,)


def test_completionformer_flavour():
    torch.manual_seed(0)
    m = completionformer(4, prop_time=2).double()
    torch.nn.init.normal_(m.conv_offset_aff.weight, std=30.0)
    assert m.tanh_divisor == 100.0 and not m.preserve_input and completionformer(4).prop_time == 6
    feat, guidance, conf, fix = _data()
    y, *_ = m(feat, guidance, conf, fix)
    torch.testing.assert_close(y.detach(), _expected(m, feat, guidance, conf, fix)[0], rtol=0, atol=1e-10)


def test_checkpoint_with_nlspn_names_loads_strictly():
    m = NLSPNPropagation(8)
    state = {
        "conv_offset_aff.weight": torch.randn(24, 8, 3, 3),
        "conv_offset_aff.bias": torch.randn(24),
        "aff_scale_const": torch.tensor([4.0]),
        "w": torch.ones(1, 1, 3, 3),
        "b": torch.zeros(1),
        "w_conf": torch.ones(1, 1, 1, 1),
    }
    m.load_state_dict(state, strict=True)
    torch.testing.assert_close(m.conv_offset_aff.bias, state["conv_offset_aff.bias"])


def test_gradients_reach_the_guidance_convolution():
    m = _module()
    feat, guidance, conf, fix = _data()
    y, *_ = m(feat, guidance, conf, fix)
    y.sum().backward()
    assert m.conv_offset_aff.weight.grad is not None and torch.isfinite(m.conv_offset_aff.weight.grad).all()
    assert m.aff_scale_const.grad is not None  # TGASS's gamma is trainable, as upstream


def test_bad_arguments():
    with pytest.raises(ValueError, match=r"affinity must be one of \('AS', 'ASS', 'TC', 'TGASS'\), got 'XX'"):
        NLSPNPropagation(8, affinity="XX")
    m = NLSPNPropagation(8)
    with pytest.raises(ValueError, match="confidence is required when conf_prop=True"):
        m(torch.zeros(1, 1, 4, 4), torch.zeros(1, 8, 4, 4))
    with pytest.raises(ValueError, match="feat_fix must have feat_init's shape"):
        m(torch.zeros(1, 1, 4, 4), torch.zeros(1, 8, 4, 4), torch.zeros(1, 1, 4, 4), None)
