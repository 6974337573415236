"""Results are bit-identical run to run and for any thread count (no atomics, fixed order)."""

import pytest
import torch
from propagate_cases import FUSED_CASES, call, forward_path, make_inputs, path_variants, tensors

from sspn_ops import dilated_propagate


def _run(backend, case):
    inputs = make_inputs(case, dtype=torch.float32, requires_grad=True, seed=3)
    out = call(dilated_propagate, inputs, case, backend=backend)
    g = torch.randn(out.shape, generator=torch.Generator().manual_seed(4))
    return [out.detach()] + list(torch.autograd.grad(out, tensors(inputs), g))


@pytest.mark.parametrize("variant", path_variants("cpu"))
@pytest.mark.parametrize("case", FUSED_CASES, ids=lambda c: c.id)
def test_bit_identical_across_runs_and_thread_counts(variant, case, threads):
    with forward_path(variant) as backend:
        torch.set_num_threads(1)
        first = _run(backend, case)
        for n in (1, 2, 3, 5):
            torch.set_num_threads(n)
            for a, b in zip(first, _run(backend, case)):
                assert torch.equal(a, b), f"differs with {n} threads"
