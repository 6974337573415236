"""Shape checks of the compat adapters: each adapter takes the tensors its upstream code takes,
and says so, naming the argument, the shape received and the shape expected, instead of letting
a wrong shape broadcast through or fail deep inside the op with the op's own argument names."""

from __future__ import annotations

from typing import Optional, Sequence

from torch import Tensor

from ..spec.contract import MAX_KERNEL_SIZE


def check_shape(name: str, t: object, expected: Sequence[Optional[int]], letters: str, where: str = "") -> None:
    """Raises unless ``t`` is a tensor of shape ``expected`` (None: any size there).

    ``letters`` is the expected shape in letters, e.g. "(B,1,H,W)"; ``where`` names the
    adapter and why, for the message."""
    if not isinstance(t, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor {letters}, got {type(t).__name__}")
    shape = tuple(t.shape)
    if len(shape) != len(expected) or any(e is not None and s != e for s, e in zip(shape, expected)):
        want = "(" + ", ".join("*" if e is None else str(e) for e in expected) + ")"
        raise ValueError(f"{name} has shape {shape}, expected {want}, i.e. {letters}{where}")


def kernel_size_from_channels(name: str, t: Tensor, centre: bool, letters: str, where: str = "") -> int:
    """The odd kernel size k whose window has t's channel count: k*k weights (``centre``
    included) or k*k-1; raises ValueError naming the argument when no odd k <= 15 fits."""
    check_shape(name, t, (None, None, None, None), letters, where)
    channels = t.shape[1]
    for k in range(1 if centre else 3, MAX_KERNEL_SIZE + 1, 2):
        if k * k - (0 if centre else 1) == channels:
            return k
    sizes = ", ".join(str(k * k - (0 if centre else 1)) for k in range(3, 9, 2))
    raise ValueError(
        f"{name} has {channels} channels (shape {tuple(t.shape)}), expected {letters}: "
        f"k*k{'' if centre else '-1'} for an odd kernel size k <= {MAX_KERNEL_SIZE} ({sizes}, ...){where}"
    )


def check_sparse_pair(sparse: object, mask: object, shape: Sequence[int], letters: str, where: str = "") -> None:
    """sparse and mask together or neither, each of ``shape``."""
    if (sparse is None) != (mask is None):
        given, missing = ("sparse", "mask") if sparse is not None else ("mask", "sparse")
        raise ValueError(f"{given} was given without {missing}: pass both or neither{where}")
    if sparse is not None:
        check_shape("sparse", sparse, shape, letters, where)
        check_shape("mask", mask, shape, letters, where)
