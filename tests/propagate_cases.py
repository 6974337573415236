"""The shared table of propagation cases every backend is checked on, and input builders."""

from __future__ import annotations

import contextlib
import itertools
import math
from dataclasses import dataclass

import torch

from sspn_ops.backends.cpu.extension import set_forward_path
from sspn_ops.backends.registry import BACKENDS


@dataclass(frozen=True)
class Case:
    kernel_size: int = 3
    dilation: int = 1
    iterations: int = 3
    channels: int = 1
    batch: int = 2
    height: int = 9
    width: int = 8
    centre_given: bool = False
    confidence: bool = True
    sparse: bool = True
    center: str = "current"
    padding: str = "zeros"
    inject: str = "after"

    @property
    def id(self) -> str:
        return (
            f"k{self.kernel_size}d{self.dilation}t{self.iterations}c{self.channels}b{self.batch}"
            f"_{self.height}x{self.width}_{'K' if self.centre_given else 'K-1'}"
            f"_{'q' if self.confidence else 'noq'}_{'s' if self.sparse else 'nos'}"
            f"_{self.center}_{self.padding}_{self.inject}"
        )

    def options(self) -> dict:
        return dict(
            kernel_size=self.kernel_size,
            dilation=self.dilation,
            iterations=self.iterations,
            center=self.center,
            padding=self.padding,
            inject=self.inject,
        )


def make_inputs(case: Case, dtype=torch.float64, device="cpu", seed: int = 0, requires_grad: bool = False) -> dict:
    """Random inputs for `case`: affinities kept small enough that propagation stays bounded."""
    g = torch.Generator().manual_seed(seed)
    B, C, H, W = case.batch, case.channels, case.height, case.width
    kk = case.kernel_size**2
    K = kk if case.centre_given else kk - 1
    sign = torch.where(torch.rand(B, K, H, W, generator=g) < 0.2, -1.0, 1.0)
    t = {
        "x": torch.randn(B, C, H, W, generator=g),
        "affinity": sign * torch.rand(B, K, H, W, generator=g) / K,
        "confidence": torch.rand(B, 1, H, W, generator=g) if case.confidence else None,
        "sparse": torch.randn(B, C, H, W, generator=g) if case.sparse else None,
        # Some pixels fully replaced (weight 1), some untouched (0), some in between.
        "sparse_weight": (torch.rand(B, 1, H, W, generator=g) * (torch.rand(B, 1, H, W, generator=g) < 0.4)).clamp(
            max=1.0
        )
        if case.sparse
        else None,
    }
    if case.sparse:
        t["sparse_weight"][..., 0, 0] = 1.0
    return {
        k: None if v is None else v.to(device=device, dtype=dtype).requires_grad_(requires_grad) for k, v in t.items()
    }


def call(fn, inputs: dict, case: Case, **extra):
    return fn(
        inputs["x"],
        inputs["affinity"],
        confidence=inputs["confidence"],
        sparse=inputs["sparse"],
        sparse_weight=inputs["sparse_weight"],
        **case.options(),
        **extra,
    )


def tensors(inputs: dict) -> list:
    return [v for v in inputs.values() if v is not None]


def positional(case: Case, inputs: dict, backend: str):
    """``(fn, args)``: dilated_propagate on `case` with `backend` as a function of the inputs that
    are present, positionally, and those inputs (what gradcheck and gradgradcheck take)."""
    from sspn_ops import dilated_propagate

    names = [k for k, v in inputs.items() if v is not None]

    def fn(*ts):
        kw = dict(zip(names, ts))
        return dilated_propagate(
            kw["x"],
            kw["affinity"],
            confidence=kw.get("confidence"),
            sparse=kw.get("sparse"),
            sparse_weight=kw.get("sparse_weight"),
            backend=backend,
            **case.options(),
        )

    return fn, tuple(inputs[n] for n in names)


def _option_cases() -> list[Case]:
    """Every option combination, on kernels 3/5/7 with dilations, channels and sizes varied."""
    geometry = [
        dict(kernel_size=3, dilation=1, channels=1, height=9, width=8),
        dict(kernel_size=3, dilation=2, channels=2, height=7, width=11),
        dict(kernel_size=3, dilation=5, channels=3, height=6, width=5),  # reach beyond the image
        dict(kernel_size=5, dilation=1, channels=1, height=8, width=9),
        dict(kernel_size=5, dilation=3, channels=2, height=10, width=4),
        dict(kernel_size=7, dilation=1, channels=1, height=7, width=7),
        dict(kernel_size=7, dilation=4, channels=3, height=5, width=9),
    ]
    out = []
    for geo, (centre_given, conf, sparse, center, padding, inject) in itertools.product(
        geometry,
        itertools.product(
            [False, True],
            [False, True],
            [False, True],
            ["current", "initial"],
            ["zeros", "replicate"],
            ["after", "before"],
        ),
    ):
        out.append(
            Case(
                centre_given=centre_given,
                confidence=conf,
                sparse=sparse,
                center=center,
                padding=padding,
                inject=inject,
                **geo,
            )
        )
    return out


OPTION_CASES = _option_cases()

# Larger images where several steps are fused per sweep and bands meet (csrc/propagate/schedule.h).
FUSED_CASES = [
    Case(kernel_size=3, dilation=1, iterations=8, channels=1, batch=1, height=64, width=40),
    Case(
        kernel_size=3,
        dilation=2,
        iterations=7,
        channels=2,
        batch=3,
        height=50,
        width=21,
        centre_given=True,
        center="initial",
        padding="replicate",
        inject="before",
    ),
    Case(
        kernel_size=5,
        dilation=1,
        iterations=9,
        channels=1,
        batch=1,
        height=41,
        width=37,
        confidence=False,
        padding="replicate",
    ),
    Case(
        kernel_size=3,
        dilation=3,
        iterations=12,
        channels=1,
        batch=2,
        height=97,
        width=13,
        sparse=False,
        inject="before",
    ),
    Case(
        kernel_size=7,
        dilation=1,
        iterations=5,
        channels=2,
        batch=1,
        height=30,
        width=70,
        centre_given=True,
        center="initial",
    ),
    Case(kernel_size=3, dilation=5, iterations=8, channels=1, batch=1, height=120, width=80),
]

EDGE_CASES = [
    Case(iterations=0),
    Case(iterations=1),
    Case(height=1, width=1),
    Case(height=1, width=7, padding="replicate"),
    Case(height=6, width=1, dilation=2, padding="replicate", inject="before"),
    Case(kernel_size=7, dilation=5, height=3, width=4),  # H, W far below k*d
    Case(kernel_size=5, dilation=2, height=2, width=2, padding="replicate", centre_given=True),
    Case(batch=0),
    Case(channels=0),
    # kernel_size 1: no neighbours (a 0-channel affinity) or the centre weight alone (1 channel);
    # only the state's own weight, the confidence-free centre and the sparse blend remain.
    Case(kernel_size=1),
    Case(kernel_size=1, centre_given=True, center="initial", inject="before"),
    Case(kernel_size=1, confidence=False, padding="replicate", channels=2),
    Case(kernel_size=1, centre_given=True, sparse=False, iterations=5),
]


def fast_backends(device_type: str = "cpu") -> list[str]:
    """Every backend other than the reference that runs on `device_type` here."""
    return [
        n for n, b in BACKENDS.items() if n != "reference" and b.unavailable_reason is None and b.runs_on(device_type)
    ]


def path_variants(device_type: str = "cpu") -> list[str]:
    """fast_backends, with the CPU backend once per forward path of its kernels ("cpu@rows",
    "cpu@padded"; run them under `forward_path`), so that both are held to the reference."""
    names = fast_backends(device_type)
    if "cpu" in names:
        i = names.index("cpu")
        names[i : i + 1] = ["cpu@rows", "cpu@padded"]
    return names


@contextlib.contextmanager
def forward_path(variant: str):
    """Runs the block with the forward path a `path_variants` name asks for; yields the backend."""
    backend, _, path = variant.partition("@")
    if not path:
        yield backend
        return
    previous = set_forward_path(path)
    try:
        yield backend
    finally:
        set_forward_path(previous)


def bilinear_dcn(img, y, x):
    """torchvision deform_conv2d's bilinear sample of a (H,W) image: 0 when the point is at or
    beyond -1 or H (W); otherwise the corners inside the image, weighted."""
    H, W = img.shape
    if y <= -1 or y >= H or x <= -1 or x >= W:
        return 0.0
    y0, x0 = math.floor(y), math.floor(x)
    ly, lx = y - y0, x - x0
    total = 0.0
    for yy, wy in ((y0, 1 - ly), (y0 + 1, ly)):
        for xx, wx in ((x0, 1 - lx), (x0 + 1, lx)):
            if 0 <= yy < H and 0 <= xx < W:
                total += wy * wx * float(img[yy, xx])
    return total
