"""Choosing where sparse depth is known: image keypoints (SIFT, FAST) or uniform random pixels.

Keypoint detectors stand in for what SfM/SLAM would triangulate: points cluster on texture and
leave textureless regions empty, which is the situation Sparse SPN is built for. Points are
returned as an (N, 2) int64 array of (x, y) = (column, row) pixel coordinates, strongest first.
OpenCV is imported only here, lazily, so that the core op needs nothing beyond torch and numpy.
"""

from __future__ import annotations

from typing import Optional, Union

import numpy as np

ArrayLike = Union[np.ndarray, "torch.Tensor"]  # noqa: F821  (torch only for the annotation)


def _cv2():
    try:
        import cv2
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError(
            "keypoint sampling needs OpenCV: pip install opencv-python-headless (or pip install 'sspn_ops[complete]')"
        ) from exc
    return cv2


def _as_numpy(name: str, value: object) -> np.ndarray:
    if isinstance(value, np.ndarray):
        return value
    try:
        import torch

        if isinstance(value, torch.Tensor):
            return value.detach().cpu().numpy()
    except ImportError:  # pragma: no cover
        pass
    raise TypeError(f"{name} must be a numpy array or torch tensor, got {type(value).__name__}")


def to_gray_uint8(rgb: ArrayLike) -> np.ndarray:
    """(H,W,3) RGB or (H,W) gray, uint8 (0..255) or float (0..1) -> (H,W) uint8 gray."""
    img = _as_numpy("rgb", rgb)
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    if not (img.ndim == 2 or (img.ndim == 3 and img.shape[2] == 3)):
        raise ValueError(f"rgb must have shape (H,W,3) or (H,W), got {img.shape}")
    if img.dtype != np.uint8:
        if not np.issubdtype(img.dtype, np.floating):
            raise TypeError(f"rgb must be uint8 (0..255) or float (0..1), got dtype {img.dtype}")
        img = np.clip(np.nan_to_num(img) * 255.0 + 0.5, 0, 255).astype(np.uint8)
    if img.ndim == 3:
        img = _cv2().cvtColor(np.ascontiguousarray(img), _cv2().COLOR_RGB2GRAY)
    return np.ascontiguousarray(img)


def _check_max_points(max_points: object, name: str = "max_points") -> int:
    if isinstance(max_points, bool) or not isinstance(max_points, (int, np.integer)) or max_points < 1:
        raise ValueError(f"{name} must be an integer >= 1, got {max_points!r}")
    return int(max_points)


def _strongest(keypoints, max_points: int, shape: tuple[int, int], allowed: Optional[np.ndarray] = None) -> np.ndarray:
    """Keypoints -> unique integer pixels, strongest response first, ties broken by position.

    Sorting on (-response, y, x) rather than trusting the detector's order makes the result
    deterministic across OpenCV builds and thread counts; several keypoints (SIFT's
    orientations, nearby scales) can round to one pixel, and we keep that pixel once.
    ``allowed`` (H,W) bool: pixels outside it are dropped after rounding (OpenCV's mask test
    rounds x.5 up, numpy to even, so a sub-pixel keypoint on the mask's edge can land outside).
    """
    H, W = shape
    if not keypoints:
        return np.zeros((0, 2), np.int64)
    pts = np.array([kp.pt for kp in keypoints], np.float64)
    resp = np.array([kp.response for kp in keypoints], np.float64)
    xy = np.clip(np.rint(pts), 0, [W - 1, H - 1]).astype(np.int64)
    if allowed is not None:
        keep = allowed[xy[:, 1], xy[:, 0]]
        xy, resp = xy[keep], resp[keep]
    order = np.lexsort((xy[:, 0], xy[:, 1], -resp))
    xy = xy[order]
    _, first = np.unique(xy[:, 1] * W + xy[:, 0], return_index=True)
    return xy[np.sort(first)][:max_points]


#: OpenCV's default SIFT contrast threshold.
SIFT_CONTRAST_THRESHOLD = 0.04


def sift_keypoints(
    rgb: ArrayLike,
    max_points: int = 800,
    *,
    mask: Optional[ArrayLike] = None,
    contrast_threshold: float = SIFT_CONTRAST_THRESHOLD,
) -> np.ndarray:
    """SIFT keypoints of the grayscale image (OpenCV), strongest first, at most ``max_points``.

    Args:
        rgb: (H,W,3) RGB or (H,W) gray image, uint8 or float in [0, 1].
        max_points: cap on the number of points (the paper uses 800).
        mask: optional (H,W) array; only pixels where it is nonzero are eligible (e.g. where
            the ground-truth depth is valid: then every point returned has depth, and there
            are ``max_points`` of them whenever the detector finds that many there).
        contrast_threshold: SIFT's ``contrastThreshold`` (OpenCV's default 0.04); lower finds
            weaker keypoints too, after the strong ones (the order is by response), e.g. to
            fill ``max_points`` inside a sparse mask.

    Returns:
        (N,2) int64 array of (x, y) pixel coordinates, N <= max_points, unique, deterministic.
    """
    n = _check_max_points(max_points)
    if (
        isinstance(contrast_threshold, bool)
        or not isinstance(contrast_threshold, (int, float))
        or contrast_threshold < 0
    ):
        raise ValueError(f"contrast_threshold must be a number >= 0, got {contrast_threshold!r}")
    gray = to_gray_uint8(rgb)
    cv2 = _cv2()
    # Detect without OpenCV's own cap: its nfeatures cut keeps ties in an unspecified order.
    allowed = None if mask is None else _check_mask(mask, gray.shape)
    sift = cv2.SIFT_create(contrastThreshold=float(contrast_threshold))
    keypoints = sift.detect(gray, None if allowed is None else allowed.astype(np.uint8) * 255)
    return _strongest(keypoints, n, gray.shape, allowed)


def fast_keypoints(
    rgb: ArrayLike, max_points: int = 800, *, threshold: int = 20, mask: Optional[ArrayLike] = None
) -> np.ndarray:
    """FAST corners (OpenCV, non-maximum suppression on), strongest first; as :func:`sift_keypoints`.

    ``threshold`` is FAST's intensity threshold (0..255 grey levels).
    """
    n = _check_max_points(max_points)
    if isinstance(threshold, bool) or not isinstance(threshold, (int, np.integer)) or not 0 <= threshold <= 255:
        raise ValueError(f"threshold must be an integer in 0..255, got {threshold!r}")
    gray = to_gray_uint8(rgb)
    cv2 = _cv2()
    allowed = None if mask is None else _check_mask(mask, gray.shape)
    keypoints = cv2.FastFeatureDetector_create(threshold=int(threshold), nonmaxSuppression=True).detect(
        gray, None if allowed is None else allowed.astype(np.uint8) * 255
    )
    return _strongest(keypoints, n, gray.shape, allowed)


def uniform_points(
    shape: tuple[int, int], count: int, *, seed: int = 0, mask: Optional[ArrayLike] = None
) -> np.ndarray:
    """``count`` distinct pixels drawn uniformly (without replacement) from an (H,W) image.

    With ``mask`` only its nonzero pixels are drawn from (fewer if it has fewer). Returns
    (N,2) int64 (x, y), in draw order; the same seed gives the same points.
    """
    if len(shape) != 2 or any(not isinstance(s, (int, np.integer)) or s < 1 for s in shape):
        raise ValueError(f"shape must be (H, W) with positive integers, got {shape!r}")
    count = _check_max_points(count, "count")
    H, W = int(shape[0]), int(shape[1])
    allowed = np.arange(H * W) if mask is None else np.flatnonzero(_check_mask(mask, (H, W)))
    rng = np.random.default_rng(seed)
    flat = rng.choice(allowed, size=min(count, allowed.size), replace=False)
    return np.stack([flat % W, flat // W], 1).astype(np.int64)


def sparse_from_depth(depth: ArrayLike, points: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """Sparse depth at ``points`` taken from a dense (or semi-dense) depth map.

    Args:
        depth: (H,W) depth, any unit (kept); 0, negative, NaN and inf count as invalid.
        points: (N,2) integer (x, y) pixel coordinates inside the image.

    Returns:
        ``(sparse, mask)``: (H,W) float32 depth, zero where no valid sample, and (H,W) float32
        mask, 1 at the points whose depth is valid (invalid ones are skipped), 0 elsewhere.
    """
    d = _as_numpy("depth", depth)
    if d.ndim != 2:
        raise ValueError(f"depth must have shape (H,W), got {d.shape}")
    p = _as_numpy("points", points)
    if p.ndim != 2 or p.shape[1] != 2:
        raise ValueError(f"points must have shape (N,2) of (x, y), got {p.shape}")
    H, W = d.shape
    p = p.astype(np.int64)
    outside = (p[:, 0] < 0) | (p[:, 0] >= W) | (p[:, 1] < 0) | (p[:, 1] >= H)
    if outside.any():
        raise ValueError(
            f"points must lie inside the {W}x{H} image (x < {W}, y < {H}); "
            f"got {int(outside.sum())} outside, e.g. {p[outside][0].tolist()}"
        )
    sparse = np.zeros((H, W), np.float32)
    mask = np.zeros((H, W), np.float32)
    v = d[p[:, 1], p[:, 0]].astype(np.float32)
    ok = np.isfinite(v) & (v > 0)
    sparse[p[ok, 1], p[ok, 0]] = v[ok]
    mask[p[ok, 1], p[ok, 0]] = 1.0
    return sparse, mask


def _check_mask(mask: ArrayLike, shape: tuple[int, int]) -> np.ndarray:
    m = _as_numpy("mask", mask)
    if m.shape != tuple(shape):
        raise ValueError(f"mask must have the image's shape {tuple(shape)}, got {m.shape}")
    return m != 0


#: SIFT contrast thresholds tried in turn by :func:`sift_keypoints_filled`, strongest first.
SIFT_FILL_THRESHOLDS = (SIFT_CONTRAST_THRESHOLD, 0.02, 0.01, 0.005)


def sift_keypoints_filled(rgb: ArrayLike, max_points: int, mask: ArrayLike) -> tuple[np.ndarray, float]:
    """SIFT keypoints inside ``mask``, lowering the contrast threshold until ``max_points`` are found.

    Where the depth covers a fifth of the frame (KITTI), the strong keypoints there are too
    few (93 of 800 on one frame); weaker ones fill up, the strongest still first. Returns the
    (N,2) int64 (x, y) points and the threshold that found them (the last one tried if none did).
    """
    for contrast in SIFT_FILL_THRESHOLDS:
        points = sift_keypoints(rgb, max_points, mask=mask, contrast_threshold=contrast)
        if len(points) >= max_points:
            break
    return points, contrast
