"""float64 gradcheck of each backend's own backward kernel (not autograd through a loop)."""

import pytest
import torch
from propagate_cases import Case, fast_backends, make_inputs, positional

CASES = [
    Case(height=5, width=4, iterations=2),
    Case(height=5, width=4, iterations=3, centre_given=True, center="initial", padding="replicate", inject="before"),
    Case(kernel_size=5, dilation=2, height=6, width=5, iterations=2, padding="replicate"),
    Case(kernel_size=3, dilation=3, height=4, width=7, iterations=2, channels=2, inject="before"),
    Case(kernel_size=7, height=5, width=5, iterations=2, confidence=False, center="initial"),
    Case(height=4, width=4, iterations=2, sparse=False, padding="replicate", centre_given=True),
]


@pytest.mark.parametrize("backend", fast_backends("cpu"))
@pytest.mark.parametrize("case", CASES, ids=lambda c: c.id)
def test_gradcheck(backend, case):
    fn, args = positional(case, make_inputs(case, requires_grad=True), backend)
    assert torch.autograd.gradcheck(fn, args, eps=1e-6, atol=1e-8, rtol=1e-6)
