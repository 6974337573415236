"""The compat adapters against loops written here from each codebase's published conventions."""

import pytest
import torch
import torch.nn.functional as F
from propagate_cases import fast_backends

from sspn_ops.compat import bpnet, cspn, penet

BACKENDS = ["reference"] + fast_backends("cpu")


def _penet_step_loop(kernel, inp, inp0, k, d):
    """PENet's CSPNAccelerate step as published: unfold with zero padding, centre tap <- input0,
    sum of kernel * patch over the window."""
    B, _, H, W = inp.shape
    cols = F.unfold(inp, k, dilation=d, padding=d * (k - 1) // 2)  # (B, k*k, H*W)
    cols = cols.clone()
    cols[:, (k * k - 1) // 2] = inp0.reshape(B, H * W)
    return (cols * kernel.reshape(B, k * k, H * W)).sum(1).view(B, 1, H, W)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("k,d", [(3, 1), (5, 1), (7, 1), (3, 2), (5, 2), (7, 2)])
def test_penet_cspn_accelerate_step(backend, k, d):
    g = torch.Generator().manual_seed(k * 10 + d)
    B, H, W = 2, 13, 11
    kernel = torch.randn(B, k * k, H, W, generator=g, dtype=torch.float64, requires_grad=True)
    inp = torch.randn(B, 1, H, W, generator=g, dtype=torch.float64, requires_grad=True)
    inp0 = torch.randn(B, 1, H, W, generator=g, dtype=torch.float64, requires_grad=True)
    module = penet.CSPNAccelerate(k, dilation=d, padding=d * (k - 1) // 2, backend=backend)
    got, want = module(kernel, inp, inp0), _penet_step_loop(kernel, inp, inp0, k, d)
    torch.testing.assert_close(got, want, rtol=0, atol=1e-12)
    gg = torch.randn_like(got)
    for a, b in zip(
        torch.autograd.grad(got, (kernel, inp, inp0), gg), torch.autograd.grad(want, (kernel, inp, inp0), gg)
    ):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-10)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("k", [3, 5, 7])
def test_penet_loop_in_one_call_float32(backend, k):
    g = torch.Generator().manual_seed(k)
    B, H, W = 1, 20, 17
    raw = torch.randn(B, k * k - 1, H, W, generator=g)
    raw = raw / raw.abs().sum(1, keepdim=True)
    kernel = torch.cat([raw[:, : (k * k - 1) // 2], 1 - raw.sum(1, keepdim=True), raw[:, (k * k - 1) // 2 :]], 1)
    h0 = torch.rand(B, 1, H, W, generator=g)
    mask = (torch.rand(B, 1, H, W, generator=g) < 0.1).float()
    sparse = torch.rand(B, 1, H, W, generator=g) * mask
    h = h0
    for _ in range(6):
        h = _penet_step_loop(kernel, h, h0, k, 1)
        h = (1 - mask) * h + mask * sparse
    got = penet.penet_propagate(kernel, h0, sparse, mask, iterations=6, backend=backend)
    assert (got - h).abs().max().item() <= 1e-6


@pytest.mark.parametrize("k", [3, 5, 7])
def test_penet_generate_matches_published_normalisation_and_names(k):
    torch.manual_seed(0)
    gen = penet.CSPNGenerateAccelerate(16, k).eval()
    names = set(gen.state_dict())
    assert {
        "generate.0.weight",
        "generate.1.weight",
        "generate.1.bias",
        "generate.1.running_mean",
        "generate.1.running_var",
    } <= names
    feature = torch.randn(2, 16, 9, 8)
    out = gen(feature)
    guide = gen.generate(feature)
    guide = guide / guide.abs().sum(1, keepdim=True)  # no epsilon, as PENet
    half = (k * k - 1) // 2
    torch.testing.assert_close(out[:, :half], guide[:, :half])
    torch.testing.assert_close(out[:, half + 1 :], guide[:, half:])
    torch.testing.assert_close(out[:, half], 1 - guide.sum(1))


@pytest.mark.parametrize("k", [3, 5, 7])
def test_penet_kernel_trans_moves_source_weights_to_gather_form(k):
    g = torch.Generator().manual_seed(k)
    B, H, W = 1, 9, 10
    src = torch.randn(B, k * k, H, W, generator=g, dtype=torch.float64)
    got = penet.kernel_trans(src, penet.encoder(k, dtype=torch.float64))
    # Loop: pixel p's gather weight for the neighbour at offset off (channel m) is the weight the
    # source q = p + off gave towards -off (channel k*k-1-m); zero when q is outside.
    want = torch.zeros_like(src)
    half = k // 2
    for m in range(k * k):
        dy, dx = m // k - half, m % k - half
        for r in range(H):
            for c in range(W):
                qr, qc = r + dy, c + dx
                if 0 <= qr < H and 0 <= qc < W:
                    want[:, m, r, c] = src[:, k * k - 1 - m, qr, qc]
    torch.testing.assert_close(got, want, rtol=0, atol=0)


def _cspn_loop(guidance, h0, sparse, mask, steps):
    """The original CSPN as published: scatter-form guidance (lt, t, rt, l, r, lb, b, rb) shifted
    to the target, normalised there by its abs-sum, centre (1 - sum) h0, sparse replaced."""
    B, _, H, W = guidance.shape
    offsets = [(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)]
    gathered = torch.zeros_like(guidance)
    for j, (dy, dx) in enumerate(offsets):
        # what the pixel at q sends towards q + (dy, dx) arrives at t = q + (dy, dx)
        for r in range(H):
            for c in range(W):
                qr, qc = r - dy, c - dx
                if 0 <= qr < H and 0 <= qc < W:
                    n = offsets.index((-dy, -dx))  # at t, the sender sits at offset -(dy, dx)
                    gathered[:, n, r, c] = guidance[:, j, qr, qc]
    w = gathered / gathered.abs().sum(1, keepdim=True)
    h = h0
    for _ in range(steps):
        acc = (1 - w.sum(1, keepdim=True)) * h0
        padded = F.pad(h, (1, 1, 1, 1))
        for n, (dy, dx) in enumerate(offsets):
            acc = acc + w[:, n : n + 1] * padded[:, :, 1 + dy : 1 + dy + H, 1 + dx : 1 + dx + W]
        h = (1 - mask) * acc + mask * sparse
    return h


@pytest.mark.parametrize("backend", BACKENDS)
def test_original_cspn(backend):
    g = torch.Generator().manual_seed(5)
    B, H, W = 2, 8, 9
    guidance = torch.randn(B, 8, H, W, generator=g, dtype=torch.float64)
    h0 = torch.rand(B, 1, H, W, generator=g, dtype=torch.float64)
    mask = (torch.rand(B, 1, H, W, generator=g) < 0.2).double()
    sparse = torch.rand(B, 1, H, W, generator=g, dtype=torch.float64) * mask
    got = cspn.cspn_propagate(guidance, h0, sparse, mask, iterations=5, backend=backend)
    torch.testing.assert_close(got, _cspn_loop(guidance, h0, sparse, mask, 5), rtol=0, atol=1e-10)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("k", [3, 5, 7])
def test_bpnet(backend, k):
    g = torch.Generator().manual_seed(k)
    B, H, W = 1, 10, 12
    raw = torch.randn(B, k * k - 1, H, W, generator=g, dtype=torch.float64)
    x = torch.rand(B, 1, H, W, generator=g, dtype=torch.float64)
    w = raw / (raw.abs().sum(1, keepdim=True) + 1e-6)
    h = x
    half = k // 2
    for _ in range(3):
        cols = F.unfold(h, k, padding=half).view(B, k * k, H, W)
        nb = torch.cat([cols[:, : (k * k) // 2], cols[:, (k * k) // 2 + 1 :]], 1)
        h = (1 - w.sum(1, keepdim=True)) * h + (w * nb).sum(1, keepdim=True)
    torch.testing.assert_close(bpnet.bpnet_propagate(x, raw, iterations=3, backend=backend), h, rtol=0, atol=1e-12)


def test_penet_bad_arguments():
    with pytest.raises(ValueError, match=r"padding must be dilation\*\(kernel_size-1\)//2 = 2 .* got 1"):
        penet.CSPNAccelerate(5, padding=1)
    with pytest.raises(ValueError, match="stride must be 1"):
        penet.CSPNAccelerate(3, stride=2)
    with pytest.raises(
        ValueError, match=r"guidance has shape \(1, 9, 4, 4\), expected \(\*, 8, \*, \*\), i.e. \(B,8,H,W\)"
    ):
        cspn.scatter_to_gather(torch.zeros(1, 9, 4, 4))


def _z(*shape):
    return torch.zeros(*shape, dtype=torch.float64)


# Every adapter's inputs against the shapes its upstream code takes: (call, exception, message).
# B=2, H=5, W=6 throughout; k=3 unless named.
CSPN_STEP = penet.CSPNAccelerate(3)
GENERATE = penet.CSPNGenerateAccelerate(4, 3)
SHAPE_ERRORS = [
    (
        lambda: CSPN_STEP(_z(2, 9, 5, 6), _z(2, 1, 5, 6), _z(2, 1, 5, 1)),  # used to broadcast
        r"input0 has shape \(2, 1, 5, 1\), expected \(2, 1, 5, 6\), i.e. \(B,1,H,W\), input's shape \(PENet's "
        r"CSPNAccelerate.forward\(kernel, input, input0\)\)",
    ),
    (
        lambda: CSPN_STEP(_z(2, 9, 5, 6), _z(2, 1, 5, 6), _z(1, 1, 5, 6)),
        r"input0 has shape \(1, 1, 5, 6\), expected \(2, 1, 5, 6\)",
    ),
    (
        lambda: CSPN_STEP(_z(2, 9, 5, 6), _z(2, 3, 5, 6), _z(2, 3, 5, 6)),
        r"input has shape \(2, 3, 5, 6\), expected \(\*, 1, \*, \*\), i.e. \(B,1,H,W\)",
    ),
    (
        lambda: CSPN_STEP(_z(2, 25, 5, 6), _z(2, 1, 5, 6), _z(2, 1, 5, 6)),
        r"kernel has shape \(2, 25, 5, 6\), expected \(2, 9, 5, 6\), i.e. \(B,k\*k,H,W\) with k = kernel_size = 3",
    ),
    (
        lambda: CSPN_STEP(_z(2, 9, 5, 6), [[0.0]], _z(2, 1, 5, 6)),
        r"input must be a torch.Tensor \(B,1,H,W\), got list",
    ),
    (
        lambda: GENERATE(_z(2, 5, 5, 6).float()),
        r"feature has shape \(2, 5, 5, 6\), expected \(\*, 4, \*, \*\), i.e. \(B,in_channels,H,W\) "
        r"with in_channels = 4",
    ),
    (
        lambda: penet.penet_propagate(_z(2, 8, 5, 6), _z(2, 1, 5, 6), iterations=2),
        r"kernel has 8 channels \(shape \(2, 8, 5, 6\)\), expected \(B,k\*k,H,W\): k\*k for an odd kernel size k <= 15 "
        r"\(9, 25, 49, ...\) \(penet_propagate",
    ),
    (
        lambda: penet.penet_propagate(_z(2, 9, 5, 6), _z(2, 1, 6, 5), iterations=2),
        r"h0 has shape \(2, 1, 6, 5\), expected \(2, 1, 5, 6\), i.e. \(B,1,H,W\), kernel's batch and size",
    ),
    (
        lambda: penet.penet_propagate(_z(2, 9, 5, 6), _z(2, 1, 5, 6), _z(2, 1, 5, 6), None, iterations=2),
        r"sparse was given without mask: pass both or neither",
    ),
    (
        lambda: penet.penet_propagate(_z(2, 9, 5, 6), _z(2, 1, 5, 6), _z(2, 1, 5, 6), _z(2, 2, 5, 6), iterations=2),
        r"mask has shape \(2, 2, 5, 6\), expected \(2, 1, 5, 6\), i.e. \(B,1,H,W\), h0's shape",
    ),
    (
        lambda: penet.kernel_trans(_z(2, 9, 5, 6), penet.encoder(5, dtype=torch.float64)),
        r"weight has shape \(25, 25, 5, 5\), expected \(9, 9, 3, 3\), i.e. \(k\*k,k\*k,k,k\), encoder\(3\)'s",
    ),
    (
        lambda: penet.kernel_trans(_z(2, 10, 5, 6), penet.encoder(3, dtype=torch.float64)),
        r"kernel has 10 channels \(shape \(2, 10, 5, 6\)\), expected \(B,k\*k,H,W\)",
    ),
    (
        lambda: cspn.cspn_propagate(_z(2, 8, 5, 6), _z(2, 1, 5, 5)),
        r"h0 has shape \(2, 1, 5, 5\), expected \(2, 1, 5, 6\), i.e. \(B,1,H,W\), guidance's batch and size "
        r"\(cspn_propagate",
    ),
    (
        lambda: cspn.cspn_propagate(_z(2, 8, 5, 6), _z(2, 1, 5, 6), _z(2, 1, 5, 6), _z(2, 1, 1, 1)),
        r"mask has shape \(2, 1, 1, 1\), expected \(2, 1, 5, 6\)",
    ),
    (
        lambda: cspn.cspn_propagate(_z(2, 9, 5, 6), _z(2, 1, 5, 6)),
        r"guidance has shape \(2, 9, 5, 6\), expected \(\*, 8, \*, \*\), i.e. \(B,8,H,W\), CSPN's scatter form",
    ),
    (
        lambda: bpnet.bpnet_affinity(_z(2, 9, 5, 6)),
        r"raw has 9 channels \(shape \(2, 9, 5, 6\)\), expected \(B,k\*k-1,H,W\): k\*k-1 for an odd kernel size "
        r"k <= 15 \(8, 24, 48, ...\) \(bpnet_affinity\(raw\)\)",
    ),
    (
        lambda: bpnet.bpnet_propagate(_z(2, 1, 5, 6), _z(2, 7, 5, 6), iterations=1),
        r"raw has 7 channels \(shape \(2, 7, 5, 6\)\), expected \(B,k\*k-1,H,W\)",
    ),
    (
        lambda: bpnet.bpnet_propagate(_z(2, 1, 5, 6), _z(1, 8, 5, 6), iterations=1),
        r"raw has shape \(1, 8, 5, 6\), expected \(2, 8, 5, 6\), i.e. \(B,k\*k-1,H,W\), x's batch and size",
    ),
    (
        lambda: bpnet.bpnet_propagate(_z(2, 1, 5, 6), _z(2, 8, 5, 6), iterations=1, sparse=_z(2, 1, 5, 6)),
        r"sparse was given without mask: pass both or neither \(bpnet_propagate",
    ),
    (
        lambda: bpnet.bpnet_propagate(
            _z(2, 1, 5, 6), _z(2, 8, 5, 6), iterations=1, sparse=_z(2, 1, 5, 6), mask=_z(2, 1, 6, 5)
        ),
        r"mask has shape \(2, 1, 6, 5\), expected \(2, 1, 5, 6\), i.e. \(B,1,H,W\)",
    ),
    (
        lambda: bpnet.bpnet_propagate(_z(2, 5, 6), _z(2, 8, 5, 6), iterations=1),
        r"x has shape \(2, 5, 6\), expected \(\*, \*, \*, \*\), i.e. \(B,C,H,W\)",
    ),
]


@pytest.mark.parametrize("call,match", SHAPE_ERRORS, ids=[m[:60] for _, m in SHAPE_ERRORS])
def test_adapters_check_the_shapes_upstream_takes(call, match):
    exc = TypeError if "must be a torch.Tensor" in match else ValueError
    with pytest.raises(exc, match=match):
        call()


def test_penet_step_accepts_numpy_integers():
    import numpy as np

    m = penet.CSPNAccelerate(np.int64(3), dilation=np.int64(2), padding=np.int32(2))
    k, x = torch.rand(1, 9, 5, 6, dtype=torch.float64), torch.rand(1, 1, 5, 6, dtype=torch.float64)
    torch.testing.assert_close(m(k, x, x), _penet_step_loop(k, x, x, 3, 2), rtol=0, atol=1e-12)
