"""The paper's ablation as named models (sspn_ops/models/configurations.py): every configuration
builds, runs forward and backward, round-trips its state dict; the sparse-input confidence at 1
is the mask blending exactly; old 9-channel SSPN checkpoints load through legacy_options; the
parameter counts and the table of docs/training.md; a couple of configurations fit a real frame."""

import copy
import io
import re
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

from sspn_ops.compat.cspn import cspn_propagate, scatter_to_gather
from sspn_ops.models import (
    CONFIGURATIONS,
    CSPN,
    MODELS,
    NLSPN,
    PAPER_PARAMETERS_M,
    SSPN,
    build_model,
    count_parameters,
    legacy_options,
)
from sspn_ops.training.loss import multiscale_l1_loss

NAMES = list(CONFIGURATIONS)
DOCS = Path(__file__).resolve().parents[1] / "docs" / "training.md"
SECTION = "## The paper's ablation as named models"

# name -> (class, number of scales, whether it predicts a sparse confidence)
EXPECTED = {
    "cspn": (CSPN, 1, False),
    "cspn-dil": (CSPN, 1, False),
    "cspn-c2f": (CSPN, 4, False),
    "cspn-normals": (CSPN, 1, False),
    "cspn-conf": (CSPN, 1, True),
    "cspn-dil-c2f": (CSPN, 4, False),
    "sspn": (SSPN, 4, True),
    "nlspn": (NLSPN, 1, False),
    "nlspn-24": (NLSPN, 1, False),
}


def batch(B=1, H=64, W=96, seed=0, normals=False):
    g = torch.Generator().manual_seed(seed)
    rgb = torch.rand(B, 3, H, W, generator=g)
    gt = 1 + 4 * torch.rand(B, 1, H, W, generator=g)
    mask = (torch.rand(B, 1, H, W, generator=g) < 0.05).float()
    n = F.normalize(torch.randn(B, 3, H, W, generator=g), dim=1) if normals else None
    return rgb, gt * mask, mask, n, gt


def randomise_heads(model, seed=1):
    """Heads far from their near-identity start, so that propagation does something."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for n, m in model.named_modules():
            if isinstance(m, torch.nn.Conv2d) and "backbone" not in n:
                m.weight.copy_(torch.randn(m.weight.shape, generator=g) * 0.05)
                m.bias.copy_(torch.randn(m.bias.shape, generator=g) * 0.5)
    return model


@pytest.fixture(scope="module")
def built():
    """``built(name)``: a copy of ``build_model(name)`` built once per module under seed 0 (a
    build initialises 27 M parameters: the slow part); ``built(name, copy=False)``: the shared
    instance, not to be changed."""
    cache = {}

    def get(name, copy_=True):
        if name not in cache:
            torch.manual_seed(0)
            cache[name] = build_model(name)
        return copy.deepcopy(cache[name]) if copy_ else cache[name]

    return get


def test_the_table_lists_every_name():
    assert NAMES == list(EXPECTED)
    assert set(MODELS) <= set(NAMES)
    for name, c in CONFIGURATIONS.items():
        assert c.model is EXPECTED[name][0] and c.paper_row and c.description, name


@pytest.mark.parametrize("name", NAMES)
def test_builds_runs_forward_and_backward(built, name):
    cls, scales, confident = EXPECTED[name]
    model = built(name).train()
    assert type(model) is cls
    uses_normals = model.backbone.use_normals
    assert uses_normals == ("normals" in name)
    rgb, sparse, mask, normals, gt = batch(normals=uses_normals)
    out = model(rgb, sparse, mask, normals)
    assert len(out["scales"]) == scales and out["scales"][-1] is out["depth"]
    assert out["depth"].shape == (1, 1, 64, 96)
    if scales == 4:
        assert [tuple(s.shape[-2:]) for s in out["scales"]] == [(8, 12), (16, 24), (32, 48), (64, 96)]
        assert out["initial"].shape == (1, 1, 8, 12)
    assert ("sparse_confidence" in out) == confident
    if confident:
        confs = out["sparse_confidence"]
        assert [tuple(c.shape) for c in confs] == [(1, 1, *s.shape[-2:]) for s in out["scales"]]
        assert all(((c >= 0) & (c <= 1)).all() for c in confs)
    assert all(torch.isfinite(s).all() for s in out["scales"])
    multiscale_l1_loss(out["scales"], gt).backward()
    for n, p in model.named_parameters():
        if n.startswith("propagation."):  # NLSPN's module: some of its parameters are unused upstream too
            assert p.grad is None or torch.isfinite(p.grad).all(), n
            continue
        assert p.grad is not None and torch.isfinite(p.grad).all(), n
    heads = [m for n, m in model.named_modules() if isinstance(m, torch.nn.Conv2d) and "backbone" not in n]
    assert all(h.weight.grad.abs().sum() > 0 for h in heads), name


def test_configuration_options_and_overrides(built):
    def get(name):
        return built(name, copy_=False)

    assert get("cspn-dil").dilation == 2
    assert get("cspn-c2f").dilations == [1, 1, 1, 1] and get("cspn-c2f").iterations == 8
    assert get("cspn-dil-c2f").dilations == [2, 3, 4, 5]
    assert get("cspn").iterations == 24 and get("cspn").dilation == 1
    assert get("nlspn").propagation.prop_time == 18
    assert get("nlspn-24").propagation.prop_time == 24
    assert get("sspn").sparse_confidence and not get("cspn").sparse_confidence
    assert get("cspn-normals").backbone.in_channels == 7
    # keyword arguments override the table's; names are case-insensitive
    assert build_model("cspn-dil", dilation=3).dilation == 3
    assert build_model("CSPN-Normals", normals=False).backbone.in_channels == 4


def test_bad_names_and_options():
    with pytest.raises(ValueError, match="model must be one of " + re.escape(", ".join(NAMES)) + ", got 'dyspn'"):
        build_model("dyspn")
    with pytest.raises(ValueError, match="model must be one of .*, got 3"):
        build_model(3)
    with pytest.raises(ValueError, match=r"dilations is per scale and needs coarse_to_fine=True, got dilations=\[2"):
        CSPN(dilations=(2, 3, 4, 5))
    with pytest.raises(ValueError, match=r"dilations must have 4 entries \(one per scale\), got \[2, 3\]"):
        CSPN(coarse_to_fine=True, dilations=(2, 3))
    with pytest.raises(ValueError, match="dilation must be >= 1, got 0"):
        CSPN(dilation=0)
    with pytest.raises(TypeError, match="sparse_confidence must be True or False, got 'yes'"):
        SSPN(sparse_confidence="yes")
    with pytest.raises(TypeError, match="coarse_to_fine must be True or False, got 1"):
        CSPN(coarse_to_fine=1)
    with pytest.raises(TypeError, match="unexpected keyword argument 'sparse_confidence'"):
        build_model("nlspn", sparse_confidence=True)


def with_sparse_confidence_one(base, conf, conf_channel):
    """(model without the sparse confidence, the same model with it and its channel at +inf)."""
    base = randomise_heads(base).eval()
    conf = conf.eval()
    old, state = base.state_dict(), {}
    for k, v in conf.state_dict().items():
        if v.shape == old[k].shape:
            state[k] = old[k]
        else:  # a head: the same channels, plus the sparse confidence's with a huge bias
            assert v.shape[0] == old[k].shape[0] + 1 == conf_channel + 1 and v.shape[1:] == old[k].shape[1:], k
            state[k] = torch.cat([old[k], torch.full_like(v[:1], 1e4 if k.endswith("bias") else 0.0)])
    conf.load_state_dict(state, strict=True)
    return base, conf


NO_CONFIDENCE = {"sparse_confidence": False}
WITH_CONFIDENCE = {"sparse_confidence": True}


@pytest.mark.parametrize(
    "without, with_, conf_channel",
    [
        (("sspn", NO_CONFIDENCE), ("sspn", {}), 9),
        (("cspn", {}), ("cspn-conf", {}), 9),
        (("cspn-dil-c2f", {}), ("cspn-dil-c2f", WITH_CONFIDENCE), 8),
    ],
    ids=["sspn", "cspn", "cspn-dil-c2f"],
)
def test_sparse_confidence_one_is_the_mask_blending_exactly(built, without, with_, conf_channel):
    def make(name, kw):
        return build_model(name, **kw) if kw else built(name)

    base, conf = with_sparse_confidence_one(make(*without), make(*with_), conf_channel)
    rgb, sparse, mask, _, _ = batch(1, 48, 64)
    with torch.no_grad():
        want, got = base(rgb, sparse, mask), conf(rgb, sparse, mask)
    assert all(torch.equal(c, torch.ones_like(c)) for c in got["sparse_confidence"])
    assert "sparse_confidence" not in want
    assert (want["depth"] - want["initial"].mean()).abs().mean() > 0.1  # the propagation moved the depth
    for a, b in zip(want["scales"], got["scales"]):
        assert torch.equal(a, b)
    # and a lower confidence blends the samples in: the output moves off them
    with torch.no_grad():
        finest = conf.heads[-1] if hasattr(conf, "heads") else conf.head
        finest.bias[conf_channel] = -2.0
        moved = conf(rgb, sparse, mask)["depth"]
    assert not torch.allclose(moved[mask > 0], want["depth"][mask > 0], atol=1e-3)


def test_sparse_confidence_learns(built):
    model = randomise_heads(built("sspn")).train()
    rgb, sparse, mask, _, gt = batch(1, 32, 48)
    multiscale_l1_loss(model(rgb, sparse, mask)["scales"], gt).backward()
    for h in model.heads:  # the confidence channel's bias gets a gradient at every scale
        assert h.bias.grad[9].abs() > 0


def test_cspn_is_compat_cspn_propagate_exactly(built):
    """CSPN's default path (now through the dilated scatter form) is compat's cspn_propagate bit for bit."""
    model = randomise_heads(built("cspn")).eval()
    rgb, sparse, mask, _, _ = batch(1, 32, 48)
    with torch.no_grad():
        out = model.head(model.backbone(rgb, sparse * mask)[1])
        initial = out[:, :1] * model.backbone.max_depth
        want = cspn_propagate(out[:, 1:], initial, sparse * mask, mask, iterations=24)
        got = model(rgb, sparse, mask)["depth"]
    assert torch.equal(got, want)


@pytest.mark.parametrize("d", [1, 2, 3])
def test_dilated_scatter_to_gather(d):
    g = torch.randn(2, 8, 9, 11, dtype=torch.float64)
    out = scatter_to_gather(g, d)
    offsets = [(dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if (dy, dx) != (0, 0)]
    for n, (dy, dx) in enumerate(offsets):  # gather n of p = what p + d·off_n sends back, channel 7 - n
        for r in range(9):
            for c in range(11):
                rr, cc = r + d * dy, c + d * dx
                expect = g[:, 7 - n, rr, cc] if 0 <= rr < 9 and 0 <= cc < 11 else torch.zeros(2, dtype=g.dtype)
                assert torch.equal(out[:, n, r, c], expect), (n, r, c)


@pytest.mark.parametrize("name", NAMES)
def test_state_dict_round_trip(built, name):
    model = randomise_heads(built(name)).eval()
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.normal_(std=0.1)
                m.running_var.uniform_(0.5, 2.0)
    buf = io.BytesIO()
    torch.save(model.state_dict(), buf)
    buf.seek(0)
    state = torch.load(buf, weights_only=True)
    again = built(name).eval()  # the built model (a fresh build's structure), every tensor zeroed
    with torch.no_grad():
        for t in again.state_dict().values():
            t.zero_()
    again.load_state_dict(state, strict=True)
    for k, v in model.state_dict().items():
        assert torch.equal(again.state_dict()[k], v), k
    rgb, sparse, mask, normals, _ = batch(1, 32, 48, normals=model.backbone.use_normals)
    with torch.no_grad():
        assert torch.equal(again(rgb, sparse, mask, normals)["depth"], model(rgb, sparse, mask, normals)["depth"])
    # What a checkpoint without model options gets from its state dict: the model's own options.
    options = legacy_options(state, name)
    assert options.pop("normals") == model.backbone.use_normals
    assert options == ({} if isinstance(model, NLSPN) else {"sparse_confidence": model.sparse_confidence})


def test_legacy_sspn_checkpoint_loads_with_legacy_options(built):
    """A state dict of before the sparse confidence: 9-channel heads (8 affinities + 1 confidence)."""
    old = SSPN(sparse_confidence=False).state_dict()
    assert [tuple(old[f"heads.{i}.weight"].shape[:2]) for i in range(4)] == [(9, 192), (9, 96), (9, 64), (9, 32)]
    with pytest.raises(RuntimeError, match="size mismatch for heads.0.weight"):
        built("sspn").load_state_dict(old, strict=True)
    assert legacy_options(old) == {"normals": False, "sparse_confidence": False}
    assert legacy_options(old, "sspn") == {"normals": False, "sparse_confidence": False}
    build_model("sspn", **legacy_options(old)).load_state_dict(old, strict=True)
    ddp = {f"module.{k}": v for k, v in old.items()}  # a DDP-wrapped model's keys
    assert legacy_options(ddp) == {"normals": False, "sparse_confidence": False}
    # without a name: today's SSPN, CSPN and NLSPN, and normals from conv1
    assert legacy_options(built("sspn", copy_=False).state_dict()) == {"normals": False, "sparse_confidence": True}
    assert legacy_options(built("cspn", copy_=False).state_dict()) == {"normals": False, "sparse_confidence": False}
    assert legacy_options(built("nlspn", copy_=False).state_dict()) == {"normals": False}
    old["backbone.encoder.conv1.weight"] = torch.zeros(64, 7, 7, 7)
    assert legacy_options(old) == {"normals": True, "sparse_confidence": False}
    with pytest.raises(TypeError, match="state_dict must be a mapping of parameter names to tensors, got list"):
        legacy_options([1, 2])
    with pytest.raises(ValueError, match="model must be one of"):
        legacy_options({}, "dyspn")


def test_parameter_counts_and_the_docs_table(built):
    counts = {name: count_parameters(built(name, copy_=False)) / 1e6 for name in NAMES}
    for name, millions in counts.items():
        paper = PAPER_PARAMETERS_M[CONFIGURATIONS[name].model.__name__.lower()]
        assert abs(millions / paper - 1) < 0.03, (name, millions, paper)
    text = DOCS.read_text()
    assert SECTION in text
    section = text.split(SECTION, 1)[1].split("\n## ", 1)[0]
    rows = {}
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) >= 4 and cells[0].startswith("`"):
            rows[cells[0].strip("`")] = cells
    assert list(rows) == NAMES
    for name, cells in rows.items():
        assert cells[1] == CONFIGURATIONS[name].paper_row, name
        assert cells[-1] == f"{counts[name]:.2f}", (name, cells[-1], counts[name])


def real_frame(path, size=(48, 64), points=100, seed=0):
    """One NYUv2 frame of the sparse-to-dense .h5 layout, resized by area, ``points`` random samples."""
    h5py = pytest.importorskip("h5py")
    with h5py.File(path, "r") as f:
        rgb = torch.from_numpy(f["rgb"][()]).float()[None] / 255
        depth = torch.from_numpy(f["depth"][()]).float()[None, None]
    rgb, gt = F.interpolate(rgb, size=size, mode="area"), F.interpolate(depth, size=size, mode="area")
    g = torch.Generator().manual_seed(seed)
    mask = torch.zeros_like(gt).flatten()
    mask[torch.randperm(mask.numel(), generator=g)[:points]] = 1
    mask = mask.view_as(gt) * (gt > 0)
    return rgb, gt * mask, mask, gt


def depth_normals(depth: torch.Tensor) -> torch.Tensor:
    """(B,3,H,W) unit normals of a depth map from its image gradients (a test input, not an estimator)."""
    dzdx = torch.nn.functional.pad(depth[..., :, 1:] - depth[..., :, :-1], (0, 1))
    dzdy = torch.nn.functional.pad(depth[..., 1:, :] - depth[..., :-1, :], (0, 0, 0, 1))
    n = torch.cat([-dzdx, -dzdy, torch.ones_like(depth)], 1)
    return n / n.norm(dim=1, keepdim=True)


@pytest.mark.slow
@pytest.mark.parametrize("name", NAMES)
def test_fits_a_real_frame(real_data, built, name):
    """12 Adam steps (the training recipe's lr) on one real NYUv2 frame at 48x64, 100 samples:
    the loss falls by a quarter or more (mean of the last 3 / the first 3: sspn 0.61, cspn-dil-c2f
    0.68). Models that take normals get the ground truth's, from its depth gradients."""
    files = sorted(real_data.rglob("derived_h5/*.h5"))
    if not files:
        pytest.skip("needs an NYUv2 .h5 frame")
    rgb, sparse, mask, gt = real_frame(files[0])
    torch.manual_seed(0)
    model = built(name).train()
    normals = None
    if any(m.in_channels == 7 for m in model.modules() if isinstance(m, torch.nn.Conv2d)):  # conv1: RGB+depth+normals
        normals = depth_normals(gt)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    losses = []
    for _ in range(12):
        loss = multiscale_l1_loss(model(rgb, sparse, mask, normals)["scales"], gt)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    print(name, "losses", [round(v, 3) for v in losses])
    assert sum(losses[-3:]) < 0.75 * sum(losses[:3]), losses


def test_cspn_weights_stay_finite_where_every_neighbour_is_outside():
    from sspn_ops.models.cspn import cspn_weights

    w = cspn_weights(torch.randn(1, 8, 2, 2), 2)  # dilation 2 on a 2x2 scale: no neighbour inside
    assert torch.isfinite(w).all() and (w == 0).all()
