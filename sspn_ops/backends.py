"""The one place that chooses a backend, and says why the others cannot run.

A backend is a name, the device types it serves, a function with the contract's signature, and a
check that returns ``None`` when it can run or a sentence saying why not. ``backend=None`` picks,
for the input's device type, the first available backend in ``PREFERENCE``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional

import torch

from . import cpu_backend, reference, warp_backend


@dataclass(frozen=True)
class Backend:
    name: str
    device_types: tuple[str, ...]  # () = any device
    run: Callable[..., torch.Tensor]
    unavailable_reason: Optional[str]  # None when it can run on this installation

    def runs_on(self, device_type: str) -> bool:
        return not self.device_types or device_type in self.device_types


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
    "reference": Backend("reference", (), reference.propagate_unchecked, None),
    "cpu": Backend("cpu", ("cpu",), cpu_backend.run, cpu_backend.IMPORT_ERROR),
    # Warp's CPU device is serial: it runs there for tests, but is never chosen for CPU tensors.
    "warp": Backend("warp", ("cuda", "cpu"), warp_backend.run, warp_backend.IMPORT_ERROR),
}

# Fastest first, per device type.
PREFERENCE: dict[str, tuple[str, ...]] = {"cpu": ("cpu", "reference"), "cuda": ("warp", "reference")}


def register_backend(backend: Backend, prefer_for: tuple[str, ...] = ()) -> None:
    """Adds a backend (used by optional backends such as warp); `prefer_for` puts it first."""
    BACKENDS[backend.name] = backend
    for device_type in prefer_for:
        PREFERENCE[device_type] = (backend.name,) + tuple(n for n in PREFERENCE.get(device_type, ()) if n != backend.name)


def select_backend(name: Optional[str], device: torch.device) -> Backend:
    """Returns the backend to run on `device`; raises ValueError when `name` cannot run there."""
    device_type = device.type
    if name is None:
        for candidate in PREFERENCE.get(device_type, ()):
            b = BACKENDS[candidate]
            if b.unavailable_reason is None and b.runs_on(device_type):
                return b
        return BACKENDS["reference"]
    if not isinstance(name, str):
        raise TypeError(f"backend must be a string or None, got {name!r} of type {type(name).__name__}")
    if name not in BACKENDS:
        raise ValueError(f"backend must be one of {tuple(BACKENDS)} or None, got {name!r}")
    b = BACKENDS[name]
    if b.unavailable_reason is not None:
        raise ValueError(f"backend {name!r} cannot run: {b.unavailable_reason}")
    if not b.runs_on(device_type):
        raise ValueError(f"backend {name!r} runs on {'/'.join(b.device_types)} tensors, but the inputs are on {device}")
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
