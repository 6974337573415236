"""A trained checkpoint as a completion function: images and sparse depth in, dense depth out."""

from __future__ import annotations

from typing import Callable, Optional

import numpy as np
import torch

from .checkpoint import model_from_checkpoint
from .options import model_takes_normals

#: (rgb (B,H,W,3) uint8, sparse (B,H,W) metres, mask (B,H,W)[, normals (B,H,W,3)]) -> dense (B,H,W) metres.
BatchRunner = Callable[..., np.ndarray]


def check_normals_given(
    takes_normals: bool,
    given: bool,
    checkpoint: str,
    *,
    normals_name: str = "normals",
    checkpoint_name: str = "checkpoint",
    how_to_give: str = "none given",
) -> None:
    """The one rule for normals at inference: given exactly when the checkpoint's model takes
    them. Raises ValueError naming the arguments as the caller calls them (a command's flags,
    a function's parameters)."""
    if takes_normals and not given:
        raise ValueError(
            f"{checkpoint_name} {checkpoint!r}: its model takes surface normals (trained with --normals); {how_to_give}"
        )
    if not takes_normals and given:
        raise ValueError(
            f"{normals_name} given, but the model of {checkpoint_name} {checkpoint!r} takes none (trained without "
            "--normals)"
        )


def model_runner(checkpoint: str, device: str, backend: Optional[str] = None) -> BatchRunner:
    """The trained model of ``checkpoint`` on ``device``, as a batched function (no gradients):
    ``run(rgb, sparse, mask, normals=None)``, rgb (B,H,W,3) uint8, sparse (B,H,W) metres, mask
    (B,H,W), normals (B,H,W,3) unit vectors in the camera frame (x right, y down, z forward) for a
    model trained with them, else None -> dense (B,H,W) metres. ``run.takes_normals`` says which.

    Raises:
        ValueError: ``device`` is not a torch device; the file is not an sspn-ops checkpoint;
            (from ``run``) normals missing for a model that takes them, or given to one that takes none.
        FileNotFoundError: no such checkpoint.
    """
    try:
        dev = torch.device(device)
    except RuntimeError as exc:
        raise ValueError(f"device {device!r} is not a torch device: {exc}") from None
    model = model_from_checkpoint(checkpoint, backend=backend, map_location=dev).to(dev)
    takes_normals = model_takes_normals(model)

    def run(rgb: np.ndarray, sparse: np.ndarray, mask: np.ndarray, normals: Optional[np.ndarray] = None) -> np.ndarray:
        check_normals_given(takes_normals, normals is not None, checkpoint)
        img = torch.from_numpy(np.ascontiguousarray(rgb, dtype=np.float32).transpose(0, 3, 1, 2) / 255.0).to(dev)
        sp = torch.from_numpy(np.asarray(sparse, dtype=np.float32))[:, None].to(dev)
        m = torch.from_numpy(np.asarray(mask, dtype=np.float32))[:, None].to(dev)
        with torch.no_grad():
            if normals is None:
                return model(img, sp, m)["depth"][:, 0].float().cpu().numpy()
            n = torch.from_numpy(np.ascontiguousarray(np.asarray(normals, dtype=np.float32).transpose(0, 3, 1, 2)))
            return model(img, sp, m, normals=n.to(dev))["depth"][:, 0].float().cpu().numpy()

    run.takes_normals = takes_normals
    return run
