"""The one loader of the compiled extension (``_C``: csrc/ through python/bindings.cpp).

Everything that needs the C++ kernels imports ``native`` from here, so a tree without a built
extension fails in one place, with one message, and only when a CPU kernel is asked for.
"""

from __future__ import annotations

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
