"""The one loader of the compiled extension (``_C``: csrc/ through python/bindings.cpp).

Everything that needs the C++ kernels imports ``native`` from here, so a tree without a built
extension fails in one place, with one message, and only when a CPU kernel is asked for.
"""

from __future__ import annotations

import os
import warnings
from typing import Optional

import numpy as np
import torch
from torch import Tensor

try:
    from . import _C as native
except ImportError as exc:  # the package was used from a tree without a built extension
    native = None
    IMPORT_ERROR: Optional[str] = (
        f"the compiled extension sspn_ops.backends.cpu._C could not be imported ({exc}); reinstall with `pip install .`"
    )
else:
    IMPORT_ERROR = None

CPU_CAPABILITY_ENV = "SSPN_CPU_CAPABILITY"
CPU_CAPABILITIES = ("default", "avx2", "avx512")


def cpu_capability() -> str:
    """The instruction set the C++ kernels' hot loops run with: "default" (SSE2 on x86-64, NEON
    on Arm), "avx2" or "avx512"; the widest this CPU has unless set otherwise
    (:func:`set_cpu_capability`, or the SSPN_CPU_CAPABILITY environment variable at import)."""
    require_extension()
    return native.cpu_capability()


def set_cpu_capability(name: str) -> str:
    """Makes the kernels use the instruction set `name` (one of CPU_CAPABILITIES, at most what
    the CPU has); returns the previous one. Every choice gives bit-identical results: this is for
    tests and benchmarks, or to rule the vector code out when hunting a problem."""
    require_extension()
    if name not in CPU_CAPABILITIES:
        raise ValueError(f"name must be one of {CPU_CAPABILITIES}, got {name!r}")
    return native.set_cpu_capability(name)


def supported_cpu_capabilities() -> tuple[str, ...]:
    """The instruction sets the kernels can use on this CPU, narrowest first."""
    require_extension()
    best = native.best_cpu_capability()
    return CPU_CAPABILITIES[: CPU_CAPABILITIES.index(best) + 1]


def _capability_from_environment() -> None:
    """SSPN_CPU_CAPABILITY, as PyTorch's ATEN_CPU_CAPABILITY: a narrower instruction set for the
    kernels; one the CPU lacks, or an unknown name, is reported and the widest available kept."""
    name = os.environ.get(CPU_CAPABILITY_ENV)
    if native is None or not name:
        return
    try:
        set_cpu_capability(name)
    except ValueError as exc:
        warnings.warn(f"{CPU_CAPABILITY_ENV}={name!r} ignored: {exc}", RuntimeWarning, stacklevel=2)


_NUMPY_DTYPES = {torch.float32: np.dtype(np.float32), torch.float64: np.dtype(np.float64)}


def require_extension() -> None:
    """Raises the import error of the extension, if it could not be loaded."""
    if native is None:
        raise RuntimeError(IMPORT_ERROR)


def workspace_states(shape: tuple, like: Tensor) -> Tensor:
    """An uninitialised tensor from the C++ workspace cache: saved states never reach the user,
    so they can reuse cached pages instead of faulting in fresh ones on every call."""
    return torch.from_numpy(native.empty(list(shape), _NUMPY_DTYPES[like.dtype]))


def set_forward_path(path: str) -> str:
    """Chooses the forward the C++ kernels run: "auto" (the default: the padded one on small
    images, docs/design.md, "Small images"), "rows" or "padded". For tests and benchmarks that
    compare the two; returns the previous choice."""
    require_extension()
    return native.set_forward_path(path)


def release_workspace() -> None:
    """Frees the scratch memory the C++ kernels cache between calls (no-op without the extension)."""
    if native is not None:
        native.release_workspace()


def workspace_cached_bytes() -> int:
    """Bytes the C++ workspace cache holds now (0 without the extension)."""
    return 0 if native is None else int(native.workspace_cached_bytes())


_capability_from_environment()
