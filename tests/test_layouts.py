"""Non-contiguous and channels_last inputs, the sizes at the edges of the contract."""

import pytest
import torch
from propagate_cases import Case, call, make_inputs

from sspn_ops import dilated_propagate, reference


def test_channels_last_and_non_contiguous_inputs():
    case = Case(height=10, width=9, channels=3, iterations=3)
    inputs = make_inputs(case, dtype=torch.float32)
    want = call(reference.dilated_propagate, inputs, case)
    odd = dict(inputs)
    odd["x"] = inputs["x"].to(memory_format=torch.channels_last)
    odd["affinity"] = inputs["affinity"].transpose(2, 3).contiguous().transpose(2, 3)  # strided, not contiguous
    assert not odd["affinity"].is_contiguous()
    big = torch.zeros(case.batch, 1, case.height, 2 * case.width)
    big[..., ::2] = inputs["confidence"]
    odd["confidence"] = big[..., ::2]
    got = call(dilated_propagate, odd, case, backend="cpu")
    torch.testing.assert_close(got, want)


def test_expanded_batch_broadcast_input():
    case = Case(batch=3, height=7, width=7)
    inputs = make_inputs(case, dtype=torch.float32)
    inputs["affinity"] = inputs["affinity"][:1].expand(3, -1, -1, -1)
    torch.testing.assert_close(
        call(dilated_propagate, inputs, case, backend="cpu"), call(reference.dilated_propagate, inputs, case)
    )


@pytest.mark.parametrize(
    "case",
    [Case(batch=0), Case(channels=0), Case(height=1, width=1), Case(kernel_size=7, dilation=5, height=3, width=2)],
    ids=lambda c: c.id,
)
def test_degenerate_sizes(case):
    inputs = make_inputs(case, dtype=torch.float32, requires_grad=True)
    out = call(dilated_propagate, inputs, case, backend="cpu")
    assert out.shape == inputs["x"].shape
    torch.testing.assert_close(out, call(reference.dilated_propagate, inputs, case))
    out.sum().backward()
    assert inputs["affinity"].grad is not None and inputs["affinity"].grad.shape == inputs["affinity"].shape


def test_default_backend_on_cpu_is_the_fused_one():
    from sspn_ops.backends.registry import select_backend

    assert select_backend(None, torch.device("cpu")).name == "cpu"


def test_available_backends_reports_every_backend():
    from sspn_ops import available_backends

    status = available_backends()
    assert {"reference", "cpu"} <= set(status)
    assert status["reference"].available and status["reference"].reason == ""
    for s in status.values():
        assert s.available or s.reason, f"{s.name} is unavailable without a reason"
        assert s.name in str(s)
