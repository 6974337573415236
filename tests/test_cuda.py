"""CUDA: every GPU backend against the reference on the GPU, opcheck, compile, CUDA graphs,
streams, half precision. Skipped without a CUDA device (CI); run on the GPU machine."""

import numpy as np
import pytest
import torch
from propagate_cases import EDGE_CASES, FUSED_CASES, OPTION_CASES, Case, call, fast_backends, make_inputs, tensors

from sspn_ops import dilated_propagate, reference

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
GPU_BACKENDS = fast_backends("cuda") if torch.cuda.is_available() else []


# kernel_size 1: an affinity with no channel at all, which no kernel may read.
_K1 = [c for c in EDGE_CASES if c.kernel_size == 1]


@pytest.mark.parametrize("backend", GPU_BACKENDS)
@pytest.mark.parametrize("case", OPTION_CASES[::3] + FUSED_CASES + _K1, ids=lambda c: c.id)
def test_matches_reference_on_cuda(backend, case):
    inputs = make_inputs(case, device="cuda", requires_grad=True)
    ref = call(reference.dilated_propagate, inputs, case)
    out = call(dilated_propagate, inputs, case, backend=backend)
    torch.testing.assert_close(out, ref, rtol=0, atol=1e-12)
    g = torch.randn_like(out)
    for a, b in zip(
        torch.autograd.grad(out, tensors(inputs), g), torch.autograd.grad(ref, tensors(inputs), g, allow_unused=True)
    ):
        torch.testing.assert_close(a, torch.zeros_like(a) if b is None else b, rtol=0, atol=1e-9)


def test_default_backend_on_cuda_is_warp():
    from sspn_ops.backends.registry import select_backend

    assert select_backend(None, torch.device("cuda")).name == "warp"


@pytest.mark.parametrize("backend", GPU_BACKENDS)
def test_opcheck_on_cuda(backend):
    case = Case(height=7, width=6, iterations=3, centre_given=True, inject="before")
    inputs = make_inputs(case, dtype=torch.float32, device="cuda", requires_grad=True)
    o = case.options()
    op = getattr(torch.ops.sspn_ops, f"dilated_propagate_{backend}").default
    torch.library.opcheck(
        op,
        (
            inputs["x"],
            inputs["affinity"],
            inputs["confidence"],
            inputs["sparse"],
            inputs["sparse_weight"],
            o["kernel_size"],
            o["dilation"],
            o["iterations"],
            o["center"],
            o["padding"],
            o["inject"],
            True,
        ),
    )


@pytest.mark.parametrize("backend", GPU_BACKENDS)
def test_compile_fullgraph_on_cuda(backend):
    case = Case(height=32, width=24, iterations=4)
    inputs = make_inputs(case, dtype=torch.float32, device="cuda", requires_grad=True)

    def f(*ts):
        x, a, q, s, w = ts
        return (
            dilated_propagate(x, a, confidence=q, sparse=s, sparse_weight=w, backend=backend, **case.options()) ** 2
        ).sum()

    args = tuple(tensors(inputs))
    got = torch.autograd.grad(torch.compile(f, fullgraph=True)(*args), args)
    want = torch.autograd.grad(f(*args), args)
    for a, b in zip(got, want):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("backend", GPU_BACKENDS)
def test_cuda_graph_capture_and_replay(backend):
    case = Case(height=40, width=30, iterations=5, batch=1)
    inputs = make_inputs(case, dtype=torch.float32, device="cuda")
    stream = torch.cuda.Stream()
    with torch.cuda.stream(stream):
        call(dilated_propagate, inputs, case, backend=backend)  # warm-up (kernel build) outside capture
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph, stream=stream):
            out = call(dilated_propagate, inputs, case, backend=backend)
    fresh = make_inputs(case, dtype=torch.float32, device="cuda", seed=7)
    for k, v in fresh.items():
        if v is not None:
            inputs[k].copy_(v)
    graph.replay()
    torch.cuda.synchronize()
    torch.testing.assert_close(out, call(reference.dilated_propagate, fresh, case))


@pytest.mark.parametrize("backend", GPU_BACKENDS)
def test_runs_on_the_current_stream(backend):
    case = Case(height=256, width=256, iterations=8, batch=2)
    inputs = make_inputs(case, dtype=torch.float32, device="cuda")
    side = torch.cuda.Stream()
    side.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(side):
        out = call(dilated_propagate, inputs, case, backend=backend)
        out2 = out * 2  # ordered after our kernels only if they ran on `side`
    torch.cuda.current_stream().wait_stream(side)
    torch.testing.assert_close(out2, 2 * call(reference.dilated_propagate, inputs, case))


@pytest.mark.parametrize("backend", GPU_BACKENDS)
@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_half_precision_within_same_dtype_reference_error(backend, dtype):
    case = FUSED_CASES[0]
    inputs = make_inputs(case, dtype=dtype, device="cuda")
    exact = call(reference.dilated_propagate, {k: None if v is None else v.float() for k, v in inputs.items()}, case)
    out = call(dilated_propagate, inputs, case, backend=backend)
    same = call(reference.dilated_propagate, inputs, case)
    assert out.dtype == dtype
    assert (out.float() - exact).abs().max() <= (same.float() - exact).abs().max() + torch.finfo(dtype).eps


_TILE_CASES = [
    (FUSED_CASES[1], (3, 8, 8)),  # several tiles a side, replicate padding, 2 channels, 3 images
    (Case(channels=2, dilation=2, iterations=5, height=33, width=45), (2, 4, 5)),
    (Case(batch=1, height=200, width=300, dilation=5, iterations=3), (1, 32, 32)),
    (Case(batch=1, height=80, width=120, dilation=2, iterations=8, inject="before"), (8, 16, 16)),
]


@pytest.mark.skipif("warp" not in GPU_BACKENDS, reason="warp backend unavailable")
@pytest.mark.parametrize("case,plan", _TILE_CASES, ids=[f"{c.id}-N{p[0]}_{p[1]}x{p[2]}" for c, p in _TILE_CASES])
def test_warp_tiles_match_one_step_kernels_on_cuda(case, plan):
    """The staged-tile kernels (backends/warp/tiles.py) against the one-step kernels, forward and
    every gradient, float64."""
    from sspn_ops.backends.warp import tiles

    inputs = make_inputs(case, device="cuda", requires_grad=True)
    results = []
    for p in ("off", tiles.TilePlan(*plan)):
        with tiles.use(p):
            out = call(dilated_propagate, inputs, case, backend="warp")
            g = torch.ones_like(out)
            results.append([out, *torch.autograd.grad(out, tensors(inputs), g)])
    for want, got in zip(*results):
        torch.testing.assert_close(got, want, rtol=1e-13, atol=1e-13)


@pytest.mark.skipif("warp" not in GPU_BACKENDS, reason="warp backend unavailable")
@pytest.mark.parametrize("shape", [(1, 1, 700, 1000), (2, 3, 61, 47)])
def test_warp_matches_reference_on_a_large_and_an_odd_image(shape):
    """More blocks than the GPU holds at once (700x1000), and a size that is no multiple of the
    block, with several channels."""
    B, C, H, W = shape
    case = Case(batch=B, channels=C, height=H, width=W, iterations=6, dilation=3)
    inputs = make_inputs(case, device="cuda", requires_grad=True)
    ref = call(reference.dilated_propagate, inputs, case)
    out = call(dilated_propagate, inputs, case, backend="warp")
    torch.testing.assert_close(out, ref, rtol=0, atol=1e-12)
    g = torch.randn_like(out)
    for a, b in zip(
        torch.autograd.grad(out, tensors(inputs), g), torch.autograd.grad(ref, tensors(inputs), g, allow_unused=True)
    ):
        torch.testing.assert_close(a, torch.zeros_like(a) if b is None else b, rtol=0, atol=1e-9)


@pytest.mark.skipif("warp" not in GPU_BACKENDS, reason="warp backend unavailable")
@pytest.mark.parametrize("case", [c for c in OPTION_CASES if c.sparse][::9], ids=lambda c: c.id)
def test_warp_gradients_when_sparse_inputs_need_none(case):
    """The training case: sparse depth is data, so the backward skips its gradients."""
    inputs = make_inputs(case, device="cuda", requires_grad=True)
    for name in ("sparse", "sparse_weight"):
        inputs[name] = inputs[name].detach()
    wrt = [t for t in tensors(inputs) if t.requires_grad]
    g = torch.randn_like(inputs["x"])
    got = torch.autograd.grad(call(dilated_propagate, inputs, case, backend="warp"), wrt, g)
    want = torch.autograd.grad(call(reference.dilated_propagate, inputs, case), wrt, g, allow_unused=True)
    for a, b in zip(got, want):
        torch.testing.assert_close(a, torch.zeros_like(a) if b is None else b, rtol=0, atol=1e-9)


def _deformable_inputs(B=2, C=2, H=37, W=29, k=3, device="cuda", dtype=torch.float64, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(B, C, H, W, generator=g, dtype=dtype)
    aff = torch.rand(B, k * k, H, W, generator=g, dtype=dtype) / (k * k)
    off = 2 * torch.randn(B, 2 * k * k, H, W, generator=g, dtype=dtype)
    sw = (torch.rand(B, 1, H, W, generator=g, dtype=dtype) < 0.3).to(dtype)
    sparse = torch.randn(B, C, H, W, generator=g, dtype=dtype)
    return [t.to(device) for t in (x, aff, off, sparse, sw)]


@pytest.mark.skipif("warp" not in GPU_BACKENDS, reason="warp backend unavailable")
@pytest.mark.parametrize("k,d,inject", [(3, 1, "before"), (3, 2, "after"), (5, 1, "before")])
def test_deformable_warp_matches_reference_and_is_deterministic_on_cuda(k, d, inject, deterministic):
    from sspn_ops import deformable_propagate

    ts = [t.requires_grad_() for t in _deformable_inputs(k=k)]
    x, aff, off, sparse, sw = ts
    kw = dict(kernel_size=k, dilation=d, iterations=3, sparse=sparse, sparse_weight=sw, inject=inject)
    ref = deformable_propagate(x, aff, off, backend="reference", **kw)
    runs = []
    for _ in range(2):
        out = deformable_propagate(x, aff, off, backend="warp", **kw)
        g = torch.ones_like(out)
        runs.append([out] + list(torch.autograd.grad(out, ts, g)))
    torch.testing.assert_close(runs[0][0], ref, rtol=0, atol=1e-12)
    for got, want in zip(runs[0][1:], torch.autograd.grad(ref, ts, torch.ones_like(ref))):
        torch.testing.assert_close(got, want, rtol=0, atol=1e-9)
    if deterministic:  # the default backward's float atomics may sum in any order
        for a, b in zip(runs[0], runs[1]):
            assert torch.equal(a, b), (
                "under use_deterministic_algorithms the warp deformable backward must be deterministic"
            )


@pytest.mark.skipif("warp" not in GPU_BACKENDS, reason="warp backend unavailable")
@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_deformable_warp_half_precision_on_cuda(dtype):
    from sspn_ops import deformable_propagate

    x, aff, off, sparse, sw = _deformable_inputs()
    kw = dict(iterations=3, sparse=sparse, sparse_weight=sw)
    exact = deformable_propagate(x, aff, off, backend="reference", **kw)
    half = [t.to(dtype).requires_grad_() for t in (x, aff, off)]
    kw_half = dict(iterations=3, sparse=sparse.to(dtype), sparse_weight=sw.to(dtype))
    out = deformable_propagate(*half, backend="warp", **kw_half)
    same = deformable_propagate(*[t.detach() for t in half], backend="reference", **kw_half)
    assert out.dtype == dtype
    assert (out.double() - exact).abs().max() <= (same.double() - exact).abs().max() + torch.finfo(dtype).eps
    assert all(g.dtype == dtype and torch.isfinite(g).all() for g in torch.autograd.grad(out.float().sum(), half))


@pytest.mark.skipif("warp" not in GPU_BACKENDS, reason="warp backend unavailable")
@pytest.mark.parametrize("k,d", [(3, 1), (3, 2), (5, 1)])
def test_deformable_step_equals_torchvision_deform_conv2d(k, d):
    torchvision = pytest.importorskip("torchvision")
    from sspn_ops import deformable_propagate

    x, aff, off, _, _ = _deformable_inputs(k=k, dtype=torch.float32)
    ts = [t.requires_grad_() for t in (x, aff, off)]
    C = x.shape[1]
    want = torchvision.ops.deform_conv2d(
        x, off, torch.ones(C, 1, k, k, device="cuda"), padding=d * (k // 2), dilation=d, mask=aff
    )
    got = deformable_propagate(x, aff, off, kernel_size=k, dilation=d, iterations=1, backend="warp")
    torch.testing.assert_close(got, want, rtol=0, atol=1e-5)
    g = torch.randn_like(want)
    for a, b in zip(torch.autograd.grad(got, ts, g), torch.autograd.grad(want, ts, g)):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4)


@pytest.mark.skipif("warp" not in GPU_BACKENDS, reason="warp backend unavailable")
def test_deformable_warp_opcheck_and_graph_capture_on_cuda():
    from sspn_ops import deformable_propagate

    x, aff, off, sparse, sw = _deformable_inputs(B=1, C=1, H=9, W=8, dtype=torch.float32)
    torch.library.opcheck(
        torch.ops.sspn_ops.deformable_propagate_warp.default, (x, aff, off, sparse, sw, 3, 1, 2, "before", True)
    )
    out = torch.empty_like(x)
    s = torch.cuda.Stream()
    s.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(s):
        out.copy_(deformable_propagate(x, aff, off, iterations=4, sparse=sparse, sparse_weight=sw, backend="warp"))
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph, stream=s):
            out.copy_(deformable_propagate(x, aff, off, iterations=4, sparse=sparse, sparse_weight=sw, backend="warp"))
    torch.cuda.current_stream().wait_stream(s)
    x.mul_(0.5)
    graph.replay()
    torch.cuda.synchronize()
    want = deformable_propagate(x, aff, off, iterations=4, sparse=sparse, sparse_weight=sw, backend="reference")
    torch.testing.assert_close(out, want, rtol=1e-5, atol=1e-6)


@pytest.mark.skipif("warp" not in GPU_BACKENDS, reason="warp backend unavailable")
@pytest.mark.parametrize(
    "case",
    [Case(), Case(iterations=5, centre_given=True, center="initial", inject="before"), FUSED_CASES[1]],
    ids=lambda c: c.id,
)
def test_eager_path_and_custom_op_bit_identical_on_cuda(monkeypatch, case):
    from sspn_ops.backends import custom_op

    inputs = make_inputs(case, dtype=torch.float32, device="cuda", requires_grad=True)
    results = []
    for traced in (False, True):
        monkeypatch.setattr(custom_op, "tracing", lambda x, traced=traced: traced)
        out = call(dilated_propagate, inputs, case, backend="warp")
        g = torch.linspace(-1, 1, out.numel(), device="cuda").view_as(out)
        results.append([out, *torch.autograd.grad(out, tensors(inputs), g)])
    for a, b in zip(*results):
        assert torch.equal(a, b)


@pytest.mark.skipif("warp" not in GPU_BACKENDS, reason="warp backend unavailable")
def test_deformable_eager_path_and_custom_op_bit_identical_on_cuda(monkeypatch):
    from sspn_ops import deformable_propagate
    from sspn_ops.backends import custom_op

    x, aff, off, sparse, sw = _deformable_inputs(B=2, C=1, H=19, W=17, dtype=torch.float32)
    ts = [t.requires_grad_() for t in (x, aff, off)]
    results = []
    torch.use_deterministic_algorithms(True)  # the default backward adds with atomics
    try:
        for traced in (False, True):
            monkeypatch.setattr(custom_op, "tracing", lambda x, traced=traced: traced)
            out = deformable_propagate(x, aff, off, iterations=4, sparse=sparse, sparse_weight=sw, backend="warp")
            results.append([out, *torch.autograd.grad(out.square().sum(), ts)])
    finally:
        torch.use_deterministic_algorithms(False)
    for a, b in zip(*results):
        assert torch.equal(a, b)


@pytest.mark.skipif("warp" not in GPU_BACKENDS, reason="warp backend unavailable")
def test_eager_calls_on_a_side_stream_and_in_the_callers_graph_capture():
    """The launches follow torch's current stream: a call on a side stream, and forward and
    backward captured in the caller's CUDA graph, give the default stream's result."""
    from sspn_ops.bench.harness import captured

    case = Case(batch=1, height=33, width=29, iterations=6)
    inputs = make_inputs(case, dtype=torch.float32, device="cuda", requires_grad=True)
    weight = torch.randn_like(inputs["x"])

    def forward_backward():
        out = call(dilated_propagate, inputs, case, backend="warp")
        return [out.detach(), *torch.autograd.grad((out * weight).sum(), tensors(inputs))]

    want = forward_backward()
    s = torch.cuda.Stream()
    s.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(s):
        got = forward_backward()
    torch.cuda.current_stream().wait_stream(s)
    for a, b in zip(got, want):
        assert torch.equal(a, b)
    static = [torch.empty_like(t) for t in want]

    def step():
        for dst, src in zip(static, forward_backward()):
            dst.copy_(src)

    replay = captured(step, torch.device("cuda"))
    with torch.no_grad():
        inputs["x"].mul_(0.5)
    replay()
    torch.cuda.synchronize()
    for a, b in zip(static, forward_backward()):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


@pytest.mark.skipif("warp" not in GPU_BACKENDS, reason="warp backend unavailable")
@pytest.mark.parametrize(
    "case",
    [
        Case(batch=1, height=40, width=30, iterations=8),
        Case(iterations=5, centre_given=True, center="initial", inject="before"),
        Case(iterations=3, confidence=False, sparse=False, padding="replicate"),
    ],
    ids=lambda c: c.id,
)
def test_call_graphs_replay_what_the_launches_do(monkeypatch, case):
    """Each call's launches, replayed from a cached CUDA graph (same buffers) or captured anew
    (new buffers, old ones still alive), give the direct launches' results bit for bit."""
    from sspn_ops.backends.warp import launcher as warp_launch

    inputs = make_inputs(case, dtype=torch.float32, device="cuda", requires_grad=True)
    g = torch.randn_like(inputs["x"])

    def forward_backward(ins):
        out = call(dilated_propagate, ins, case, backend="warp")
        return [out.detach(), *torch.autograd.grad(out, tensors(ins), g)]

    monkeypatch.setattr(warp_launch, "GRAPH_CALLS", False)
    want = forward_backward(inputs)
    monkeypatch.setattr(warp_launch, "GRAPH_CALLS", True)
    warp_launch.clear_graphs()
    kept = []
    for i in range(4):  # first call direct, then captures, then replays
        ins = (
            inputs
            if i % 2 == 0
            else {k: None if v is None else v.detach().clone().requires_grad_() for k, v in inputs.items()}
        )
        kept.append(ins)
        for a, b in zip(forward_backward(ins), want):
            assert torch.equal(a, b)
    graphs = warp_launch._LOCAL.graphs.by_shape
    assert sum(len(v) for v in graphs.values()) >= 1


@pytest.mark.skipif("warp" not in GPU_BACKENDS, reason="warp backend unavailable")
def test_a_steady_two_scale_loop_replays_its_call_graphs():
    """In a training-like loop (two scales, an upsampling between, forward and backward) whose
    buffers repeat from one iteration to the next, every warp call after the first few is a
    graph replay: neither a capture nor a direct launch."""
    import torch.nn.functional as F

    from sspn_ops.backends.warp import launcher as warp_launch

    gen = torch.Generator().manual_seed(0)
    leaves = [
        torch.rand(1, 1, 20, 30, generator=gen),
        torch.rand(1, 8, 20, 30, generator=gen) / 8,
        torch.rand(1, 8, 40, 60, generator=gen) / 8,
        torch.rand(1, 1, 40, 60, generator=gen),
    ]
    x, a0, a1, q1 = (t.cuda().requires_grad_() for t in leaves)

    def once():
        s = dilated_propagate(x, a0, dilation=2, iterations=4, backend="warp")
        s = F.interpolate(s, size=(40, 60), mode="bilinear", align_corners=False)
        s = dilated_propagate(s, a1, dilation=3, iterations=4, confidence=q1, backend="warp")
        torch.autograd.grad(s.square().sum(), (x, a0, a1, q1))

    for _ in range(6):
        once()
    warp_launch.graph_outcomes(reset=True)
    for _ in range(10):
        once()
    torch.cuda.synchronize()
    outcomes = warp_launch.graph_outcomes()
    assert outcomes == {("forward", "replay"): 20, ("backward", "replay"): 20}, outcomes


@pytest.mark.skipif("warp" not in GPU_BACKENDS, reason="warp backend unavailable")
@pytest.mark.parametrize(
    "value", [float("nan"), float("inf"), float("-inf"), 1e30], ids=["nan", "+inf", "-inf", "1e30"]
)
@pytest.mark.parametrize("iterations", [1, 3])
def test_deformable_warp_non_finite_offsets_on_cuda(value, iterations, deterministic):
    """docs/design.md, "The op": a sample at a NaN or ±Inf offset is NaN; on CUDA the float to
    int conversion of a NaN would give 0 (an index inside the image), so this is where a missing
    check would show as a finite, wrong value. Both backwards agree with the reference."""
    from sspn_ops import deformable_propagate

    x, aff, off, sparse, sw = _deformable_inputs(H=9, W=8)
    bad = [(0, 2, 0, 1, 3), (0, 6, 1, 1, 3), (1, 4, 1, 8, 0), (1, 0, 0, 0, 7)]  # (b, pos, dy|dx, row, col)
    for b, pos, comp, r, c in bad:
        off[b, 2 * pos + comp, r, c] = value
    ts = [t.requires_grad_() for t in (x, aff, off, sparse, sw)]
    kw = dict(iterations=iterations, sparse=ts[3], sparse_weight=ts[4])
    out = deformable_propagate(*ts[:3], backend="warp", **kw)
    ref = deformable_propagate(*ts[:3], backend="reference", **kw)
    if iterations == 1 and value != 1e30:
        for b, _, _, r, c in bad:
            assert torch.isnan(out[b, :, r, c]).all()
        assert int(torch.isnan(out).sum()) == len({(b, r, c) for b, _, _, r, c in bad}) * x.shape[1]
    torch.testing.assert_close(out, ref, rtol=0, atol=1e-12, equal_nan=True)
    g = torch.ones_like(out)
    for a, b in zip(torch.autograd.grad(out, ts, g), torch.autograd.grad(ref, ts, g)):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-9, equal_nan=True)


@pytest.mark.parametrize("backend", GPU_BACKENDS)
def test_channels_last_and_transposed_inputs_on_cuda(backend):
    """Both ops take channels_last and strided inputs on CUDA: forward and gradients equal the
    contiguous call's."""
    from sspn_ops import deformable_propagate

    case = Case(height=11, width=9, channels=2, iterations=3)
    inputs = make_inputs(case, device="cuda")
    layouts = (
        lambda t: t.contiguous(memory_format=torch.channels_last),
        lambda t: t.transpose(2, 3).contiguous().transpose(2, 3),
    )
    names = ("x", "affinity", "confidence", "sparse", "sparse_weight")

    def dilated(*t):
        return call(dilated_propagate, dict(zip(names, t)), case, backend=backend)

    def deformable(x, aff, off, sparse, sw):
        return deformable_propagate(x, aff, off, iterations=2, sparse=sparse, sparse_weight=sw, backend=backend)

    for layout in layouts:
        for op, ts in ((dilated, [inputs[n] for n in names]), (deformable, _deformable_inputs(H=11, W=9))):
            plain = [t.detach().clone().requires_grad_() for t in ts]
            odd = [layout(t.detach()).requires_grad_() for t in ts]
            want, got = op(*plain), op(*odd)
            g = torch.randn_like(want)
            assert torch.equal(got, want)
            for a, b in zip(torch.autograd.grad(got, odd, layout(g)), torch.autograd.grad(want, plain, g)):
                torch.testing.assert_close(a, b, rtol=0, atol=1e-12)


def test_complete_depth_on_cuda_matches_the_cpu():
    """The training-free completion on the GPU (warp) against the CPU backend: the plane solve
    turns last-bit float32 differences into ~1e-4 relative ones (tests/test_completion.py)."""
    pytest.importorskip("cv2")
    from sspn_ops.completion.core import complete_depth
    from sspn_ops.completion.demo_scene import room_scene
    from sspn_ops.completion.sampling import sift_keypoints, sparse_from_depth

    rgb, gt = room_scene(120, 160)
    sparse, mask = sparse_from_depth(gt, sift_keypoints(rgb, 200))
    cpu = complete_depth(rgb, sparse, mask)
    gpu = complete_depth(rgb, torch.from_numpy(sparse).cuda(), torch.from_numpy(mask).cuda())
    assert gpu.is_cuda
    np.testing.assert_allclose(gpu.cpu().numpy(), cpu, rtol=2e-3, atol=0)
