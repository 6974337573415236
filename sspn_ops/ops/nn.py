"""``nn.Module`` wrappers over the ops, for models that configure propagation once."""

from __future__ import annotations

from typing import Optional, Sequence, Union

from torch import Tensor, nn

from ..spec.contract import check_options
from .affinity import normalize_affinity
from .dilated import dilated_propagate
from .schedule import coarse_to_fine_propagate


class DilatedPropagation(nn.Module):
    """:func:`sspn_ops.dilated_propagate` with its options fixed at construction.

    ``normalize`` ("tgass", "abs", "softmax" or None) is applied to the affinity first, so the
    module can take raw network output. No parameters; forward takes
    ``(x, affinity, confidence=None, sparse=None, sparse_weight=None)``, shapes as the op.
    """

    def __init__(
        self,
        kernel_size: int = 3,
        dilation: int = 1,
        iterations: int = 1,
        *,
        center: str = "current",
        padding: str = "zeros",
        inject: str = "after",
        normalize: Optional[str] = None,
        backend: Optional[str] = None,
    ) -> None:
        super().__init__()
        check_options(
            kernel_size=kernel_size,
            dilation=dilation,
            iterations=iterations,
            center=center,
            padding=padding,
            inject=inject,
        )
        # Python ints (NumPy integers are accepted): the op's fast argument check takes exactly those.
        self.kernel_size, self.dilation, self.iterations = int(kernel_size), int(dilation), int(iterations)
        self.center, self.padding, self.inject = center, padding, inject
        self.normalize, self.backend = normalize, backend

    def forward(
        self,
        x: Tensor,
        affinity: Tensor,
        confidence: Optional[Tensor] = None,
        sparse: Optional[Tensor] = None,
        sparse_weight: Optional[Tensor] = None,
    ) -> Tensor:
        if self.normalize is not None:
            affinity = normalize_affinity(affinity, self.normalize)
        return dilated_propagate(
            x,
            affinity,
            kernel_size=self.kernel_size,
            dilation=self.dilation,
            iterations=self.iterations,
            confidence=confidence,
            sparse=sparse,
            sparse_weight=sparse_weight,
            center=self.center,
            padding=self.padding,
            inject=self.inject,
            backend=self.backend,
        )

    def extra_repr(self) -> str:
        return (
            f"kernel_size={self.kernel_size}, dilation={self.dilation}, iterations={self.iterations}, "
            f"center={self.center!r}, padding={self.padding!r}, inject={self.inject!r}, normalize={self.normalize!r}"
        )


class CoarseToFinePropagation(nn.Module):
    """:func:`sspn_ops.coarse_to_fine_propagate` with its schedule fixed at construction."""

    def __init__(
        self,
        iterations: Union[int, Sequence[int]] = 8,
        dilations: Optional[Sequence[int]] = None,
        *,
        kernel_size: int = 3,
        center: str = "current",
        padding: str = "zeros",
        inject: str = "after",
        normalize: Optional[str] = None,
        backend: Optional[str] = None,
    ) -> None:
        super().__init__()
        self.iterations, self.dilations, self.kernel_size = iterations, dilations, kernel_size
        self.center, self.padding, self.inject = center, padding, inject
        self.normalize, self.backend = normalize, backend

    def forward(
        self,
        initial: Tensor,
        affinities: Sequence[Tensor],
        confidences=None,
        sparse=None,
        sparse_weight=None,
        return_all: bool = False,
    ):
        if self.normalize is not None:
            affinities = [normalize_affinity(a, self.normalize) for a in affinities]
        return coarse_to_fine_propagate(
            initial,
            affinities,
            confidences=confidences,
            sparse=sparse,
            sparse_weight=sparse_weight,
            iterations=self.iterations,
            dilations=self.dilations,
            kernel_size=self.kernel_size,
            center=self.center,
            padding=self.padding,
            inject=self.inject,
            backend=self.backend,
            return_all=return_all,
        )
