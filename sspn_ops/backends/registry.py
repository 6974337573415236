"""The one place that chooses a backend for both ops, and says why the others cannot run.

A backend is a name, the device types it serves, one run function per op it implements (the
op's checked arguments in, the result out) and a check that is ``None`` when it can run on this
installation or a sentence saying why not. ``backend=None`` picks, for the inputs' device type,
the first backend in ``PREFERENCE`` that can run and implements the op.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional

import torch

from .cpu import deformable as deformable_cpu
from .cpu import dilated as cpu_backend
from .cpu.extension import IMPORT_ERROR as CPU_IMPORT_ERROR
from .custom_op import DEFORMABLE, DILATED
from .warp import deformable as deformable_warp
from .warp import dilated as warp_backend
from .warp.launcher import IMPORT_ERROR as WARP_IMPORT_ERROR

Run = Callable[[tuple, tuple], torch.Tensor]  # (tensors, options) in the registered op's order -> result


@dataclass(frozen=True)
class Backend:
    name: str
    device_types: tuple[str, ...]  # () = any device
    unavailable_reason: Optional[str]  # None when it can run on this installation
    dilated: Run  # dilated_propagate on checked arguments
    deformable: Optional[Run] = None  # deformable_propagate, or None where not implemented

    def runs_on(self, device_type: str) -> bool:
        return not self.device_types or device_type in self.device_types

    def runner(self, op: str) -> Optional[Run]:
        return self.dilated if op == "dilated_propagate" else self.deformable


@dataclass(frozen=True)
class BackendStatus:
    """What ``available_backends()`` reports for one backend."""

    name: str
    available: bool
    devices: str
    reason: str  # why it cannot run, or "" when it can

    def __str__(self) -> str:
        state = "available" if self.available else f"unavailable: {self.reason}"
        return f"{self.name:<10} {self.devices:<28} {state}"


# Filled once at import, so that choosing a backend under torch.compile is plain dictionary
# reads that dynamo traces without a graph break.
BACKENDS: dict[str, Backend] = {
    "reference": Backend("reference", (), None, DILATED.reference, DEFORMABLE.reference),
    "cpu": Backend("cpu", ("cpu",), CPU_IMPORT_ERROR, cpu_backend.OPS.run, deformable_cpu.OPS.run),
    # Warp's CPU device is serial: it runs there for tests, but is never chosen for CPU tensors.
    "warp": Backend("warp", ("cuda", "cpu"), WARP_IMPORT_ERROR, warp_backend.OPS.run, deformable_warp.OPS.run),
}

# Fastest first, per device type.
PREFERENCE: dict[str, tuple[str, ...]] = {"cpu": ("cpu", "reference"), "cuda": ("warp", "reference")}


def register_backend(backend: Backend, prefer_for: tuple[str, ...] = ()) -> None:
    """Adds a backend (used by optional backends); `prefer_for` puts it first for those device types."""
    BACKENDS[backend.name] = backend
    for device_type in prefer_for:
        PREFERENCE[device_type] = (backend.name,) + tuple(
            n for n in PREFERENCE.get(device_type, ()) if n != backend.name
        )


def _default(op: str, device_type: str) -> Backend:
    # Attribute reads, not runs_on()/runner() calls: this runs on every call of the op.
    dilated = op == "dilated_propagate"
    for candidate in PREFERENCE.get(device_type, ()):
        b = BACKENDS[candidate]
        if (
            b.unavailable_reason is None
            and (not b.device_types or device_type in b.device_types)
            and (b.dilated if dilated else b.deformable) is not None
        ):
            return b
    return BACKENDS["reference"]


def select_backend(name: Optional[str], device: torch.device, op: str = "dilated_propagate") -> Backend:
    """Returns the backend that runs `op` on `device`; raises ValueError, saying why, when the
    named one cannot."""
    device_type = device.type
    if name is None:
        return _default(op, device_type)
    if not isinstance(name, str):
        raise TypeError(f"backend must be a string or None, got {name!r} of type {type(name).__name__}")
    if name not in BACKENDS:
        raise ValueError(f"backend must be one of {tuple(BACKENDS)} or None, got {name!r}")
    b = BACKENDS[name]
    if b.runner(op) is None:
        implemented = tuple(n for n, c in BACKENDS.items() if c.runner(op) is not None)
        raise ValueError(f"backend {name!r} does not implement {op} yet; use one of {implemented}")
    if b.unavailable_reason is not None:
        raise ValueError(f"backend {name!r} cannot run: {b.unavailable_reason}")
    if not b.runs_on(device_type):
        raise ValueError(
            f"backend {name!r} runs on {' and '.join(b.device_types)} tensors, but the inputs are on {device}"
        )
    return b


def available_backends() -> dict[str, BackendStatus]:
    """Every known backend, whether it can run here and, if not, why."""
    out = {}
    for name, b in BACKENDS.items():
        types = [t for t in b.device_types if t != "cuda" or torch.cuda.is_available()]
        devices = "/".join(types) if b.device_types else "any device"
        if "cuda" in b.device_types and not torch.cuda.is_available():
            devices += " (no CUDA device here)"
        out[name] = BackendStatus(name, b.unavailable_reason is None, devices, b.unavailable_reason or "")
    return out
