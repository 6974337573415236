"""NLSPNPropagation against a per-sample loop written from NLSPN's published module."""

import numpy as np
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


def _nlspn_args(**changes):
    """NLSPN's argparse Namespace as its src/config.py makes it (the fields NLSPN reads, and a
    few it does not)."""
    import argparse

    fields = dict(
        prop_time=2,
        prop_kernel=3,
        affinity="TGASS",
        affinity_gamma=0.5,
        conf_prop=True,
        preserve_input=True,
        legacy=False,
        max_depth=10.0,
        model_name="NLSPN",
    )
    fields.update(changes)
    return argparse.Namespace(**{k: v for k, v in fields.items() if v is not _ABSENT})


_ABSENT = object()


@pytest.mark.parametrize(
    "changes",
    [
        dict(),
        dict(legacy=True),
        dict(affinity="ASS", affinity_gamma=_ABSENT),  # gamma is read for TGASS only
        dict(affinity="TC", preserve_input=False),
        dict(conf_prop=False, legacy=_ABSENT),  # legacy is read with conf_prop only
    ],
    ids=lambda c: "-".join(f"{k}={'absent' if v is _ABSENT else v}" for k, v in c.items()) or "default",
)
def test_upstream_constructor_equals_the_keyword_form(changes):
    """NLSPN(args, ch_g, ch_f, k_g, k_f), upstream's own call, builds the module the keywords do."""
    from sspn_ops.compat.nlspn import NLSPNPropagation as NLSPN  # the whole port

    args = _nlspn_args(**changes)
    torch.manual_seed(0)
    up = NLSPN(args, 4, 1, 3, args.prop_kernel).double()
    keywords = {
        k: getattr(args, k, default)
        for k, default in (
            ("prop_time", 18),
            ("affinity", "TGASS"),
            ("affinity_gamma", 0.5),
            ("conf_prop", True),
            ("preserve_input", True),
            ("legacy", False),
        )
    }
    torch.manual_seed(0)
    kw = NLSPNPropagation(4, 1, 3, 3, **keywords).double()
    assert up.args is args and kw.args is None
    for name in ("prop_time", "affinity", "conf_prop", "preserve_input", "legacy", "ch_g", "ch_f", "k_g", "k_f"):
        assert getattr(up, name) == getattr(kw, name), name
    assert up.state_dict().keys() == kw.state_dict().keys()
    for (n, a), b in zip(up.state_dict().items(), kw.state_dict().values()):
        assert torch.equal(a, b), n
    torch.nn.init.normal_(up.conv_offset_aff.weight, std=0.3)
    kw.load_state_dict(up.state_dict(), strict=True)
    feat, guidance, conf, fix = _data()
    y_up, *_ = up(feat, guidance, conf, fix)
    y_kw, *_ = kw(feat, guidance, conf, fix)
    assert torch.equal(y_up, y_kw)
    torch.testing.assert_close(y_up.detach(), _expected(up, feat, guidance, conf, fix)[0], rtol=0, atol=1e-10)


def test_upstream_constructor_keywords_override_args_and_sizes_by_keyword():
    args = _nlspn_args(prop_time=18)
    m = NLSPNPropagation(args, 8, 1, 3, 3, prop_time=3, backend="reference")
    assert m.prop_time == 3 and m.backend == "reference" and m.preserve_input
    m = NLSPNPropagation(args, 8, 1, k_g=5, k_f=3)
    assert (m.ch_g, m.ch_f, m.k_g, m.k_f) == (8, 1, 5, 3)
    m = NLSPNPropagation(ch_g=8, k_f=5, prop_time=np.int64(4))
    assert (m.ch_g, m.ch_f, m.k_g, m.k_f, m.prop_time) == (8, 1, 3, 5, 4) and type(m.prop_time) is int


def test_completionformer_takes_the_upstream_form():
    args = _nlspn_args(prop_time=6, preserve_input=False)
    m = completionformer(args, 8, 1, 3, 3)
    assert m.tanh_divisor == 100.0 and m.prop_time == 6 and not m.preserve_input and m.args is args
    assert completionformer(8).prop_time == 6


@pytest.mark.parametrize(
    "make,exc,match",
    [
        (
            lambda: NLSPNPropagation(_nlspn_args(prop_time=_ABSENT), 8, 1, 3, 3),
            TypeError,
            r"args \(Namespace\) has no field 'prop_time', which NLSPN reads .* pass prop_time=\.\.\. as a keyword",
        ),
        (
            lambda: NLSPNPropagation(_nlspn_args(affinity_gamma=_ABSENT), 8, 1, 3, 3),
            TypeError,
            r"args \(Namespace\) has no field 'affinity_gamma'",
        ),
        (
            lambda: NLSPNPropagation(_nlspn_args(legacy=_ABSENT), 8, 1, 3, 3),
            TypeError,
            r"args \(Namespace\) has no field 'legacy'",
        ),
        (
            lambda: NLSPNPropagation(_nlspn_args(), 8, 1, 3),
            TypeError,
            r"NLSPN\(args, ch_g, ch_f, k_g, k_f\) needs all four sizes, as upstream's does; missing k_f",
        ),
        (
            lambda: NLSPNPropagation(_nlspn_args(), 8, 1, 3, 3, 3),
            TypeError,
            r"NLSPN\(args, ch_g, ch_f, k_g, k_f\) takes at most 4 sizes after args, got \(8, 1, 3, 3, 3\)",
        ),
        (
            lambda: NLSPNPropagation(8, 1, 3, 3, 3),
            TypeError,
            r"NLSPNPropagation\(ch_g, ch_f, k_g, k_f\) takes at most 4 sizes after self, got \(8, 1, 3, 3, 3\)",
        ),
        (
            lambda: NLSPNPropagation(8, ch_g=8),
            TypeError,
            r"got two values for ch_g: 8 by position and 8 by keyword",
        ),
        (lambda: NLSPNPropagation(), TypeError, r"NLSPNPropagation\(ch_g, ch_f, k_g, k_f\) needs ch_g"),
        (lambda: NLSPNPropagation(8, 0), ValueError, r"ch_f must be >= 1, got 0"),
        (lambda: NLSPNPropagation(8, 1, 3, 4), ValueError, r"kernel_size must be odd"),
        (
            lambda: NLSPNPropagation(_nlspn_args(affinity="XX"), 8, 1, 3, 3),
            ValueError,
            r"affinity must be one of \('AS', 'ASS', 'TC', 'TGASS'\), got 'XX'",
        ),
        (
            lambda: NLSPNPropagation(_nlspn_args(affinity_gamma="0.5"), 8, 1, 3, 3),
            TypeError,
            r"affinity_gamma must be a real number, got '0.5'",
        ),
    ],
)
def test_constructor_errors(make, exc, match):
    with pytest.raises(exc, match=match):
        make()


@pytest.mark.parametrize(
    "inputs,match",
    [
        (
            dict(guidance=torch.zeros(1, 4, 4, 5)),
            r"guidance has shape \(1, 4, 4, 5\), expected \(\*, 8, \*, \*\), i.e. \(B,ch_g,H,W\) with ch_g = 8",
        ),
        (
            dict(feat_init=torch.zeros(1, 2, 4, 5)),
            r"feat_init has shape \(1, 2, 4, 5\), expected \(1, 1, 4, 5\), i.e. \(B,ch_f,H,W\) with ch_f = 1",
        ),
        (dict(feat_init=torch.zeros(1, 1, 5, 4)), r"feat_init has shape \(1, 1, 5, 4\), expected \(1, 1, 4, 5\)"),
        (
            dict(confidence=torch.zeros(1, 1, 4, 1)),  # used to broadcast
            r"confidence has shape \(1, 1, 4, 1\), expected \(1, 1, 4, 5\), i.e. \(B,1,H,W\), guidance's B, H, W "
            r"\(NLSPN's forward",
        ),
        (dict(confidence=torch.zeros(2, 1, 4, 5)), r"confidence has shape \(2, 1, 4, 5\), expected \(1, 1, 4, 5\)"),
        (dict(feat_fix=torch.zeros(1, 1, 4, 4)), r"feat_fix must have feat_init's shape \(1, 1, 4, 5\)"),
    ],
)
def test_forward_checks_the_shapes_nlspn_takes(inputs, match):
    m = NLSPNPropagation(8)
    args = dict(
        feat_init=torch.zeros(1, 1, 4, 5),
        guidance=torch.zeros(1, 8, 4, 5),
        confidence=torch.zeros(1, 1, 4, 5),
        feat_fix=torch.zeros(1, 1, 4, 5),
    )
    args.update(inputs)
    with pytest.raises(ValueError, match=match):
        m(**args)
