"""Reading and writing what people have: RGB images, depth maps, sparse points.

- Images: anything OpenCV reads (PNG, JPEG, PPM, ...), returned as (H,W,3) uint8 RGB.
- Depth: a 16-bit (or 8-bit) PNG/PGM of integers with ``scale`` units per metre (1000: mm,
  NYUv2/ScanNet; 256: KITTI; 5000: TUM RGB-D), or a float ``.npy`` in metres. 0, negative
  and non-finite values are invalid and become 0. An 8-bit image has no usual scale (as
  millimetres it would hold 0..0.255 m), so reading one needs ``scale`` given.
- Writing: a 16-bit PNG holds 0..65535 units, so at ``scale`` units per metre depth up to
  65535 / scale metres (65.5 m in mm, 256 m at KITTI's 256); deeper values are an error,
  never clipped silently (:func:`check_png_range` names a scale that fits).
- Sparse points: a depth image as above (0 = no sample), or an (N,3) array of x, y, depth
  (column, row, metres) in ``.npy`` or text (``.txt``/``.csv``, whitespace or comma separated).

Errors name the file and say what was expected. OpenCV is imported here, lazily.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Optional, Union

import numpy as np

PathLike = Union[str, os.PathLike]
#: Units per metre of common 16-bit depth formats.
DEPTH_SCALES = {"mm": 1000.0, "kitti": 256.0, "tum": 5000.0}
NPY_SUFFIXES = (".npy",)
TEXT_SUFFIXES = (".txt", ".csv", ".xyz")


def _cv2():
    try:
        import cv2
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError("reading images needs OpenCV: pip install opencv-python-headless") from exc
    return cv2


def _existing(name: str, path: PathLike) -> Path:
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{name} file not found: {str(p)!r}")
    return p


def parse_depth_scale(value: Union[str, float, None]) -> Optional[float]:
    """``"mm"``/``"kitti"``/``"tum"`` or a positive number of units per metre -> float (None stays None)."""
    if value is None:
        return None
    if isinstance(value, str):
        key = value.strip().lower()
        if key in DEPTH_SCALES:
            return DEPTH_SCALES[key]
        try:
            value = float(key)
        except ValueError:
            raise ValueError(
                f"depth scale must be a positive number of units per metre or one of "
                f"{', '.join(DEPTH_SCALES)}, got {value!r}"
            ) from None
    if not (isinstance(value, (int, float)) and np.isfinite(value) and value > 0):
        raise ValueError(f"depth scale must be a positive number of units per metre, got {value!r}")
    return float(value)


def read_rgb(path: PathLike) -> np.ndarray:
    """Reads an image file as (H,W,3) uint8 RGB (grey images are repeated to 3 channels)."""
    p = _existing("rgb", path)
    cv2 = _cv2()
    img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"rgb file {str(p)!r} could not be read as an image (expected PNG, JPEG, PPM, ...)")
    if img.dtype == np.uint16:  # 16-bit colour: keep the top 8 bits
        img = (img >> 8).astype(np.uint8)
    if img.dtype != np.uint8:
        raise ValueError(f"rgb file {str(p)!r} has pixel type {img.dtype}, expected 8- or 16-bit colour")
    if img.ndim == 2:
        return np.ascontiguousarray(np.repeat(img[:, :, None], 3, 2))
    if img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def _clean(depth: np.ndarray) -> np.ndarray:
    d = depth.astype(np.float32)
    d[~np.isfinite(d) | (d <= 0)] = 0.0
    return d


def _eight_bit(p: Path, scale_name: str) -> ValueError:
    return ValueError(
        f"depth file {str(p)!r} is 8-bit (values 0..255; as millimetres 0..0.255 m): give its units per "
        f"metre with {scale_name} (a number, or mm, kitti, tum), or use a 16-bit PNG or a .npy of metres"
    )


def read_depth(path: PathLike, scale: Union[str, float, None] = None, *, scale_name: str = "scale") -> np.ndarray:
    """Reads a depth map as (H,W) float32 metres, 0 where invalid.

    Args:
        path: integer image (PNG, PGM, TIFF: value / ``scale`` metres) or ``.npy`` (float
            metres; an integer ``.npy`` is divided by ``scale`` too).
        scale: units per metre of integer files (default 1000, millimetres), or "mm",
            "kitti" (256), "tum" (5000). 8-bit files have no default: ValueError without it.
        scale_name: what the error messages call ``scale`` (the CLI: ``--depth-scale``).
    """
    p = _existing("depth", path)
    s = parse_depth_scale(scale)
    if p.suffix.lower() in NPY_SUFFIXES:
        arr = _load_npy("depth", p)
        if arr.ndim == 3 and 1 in (arr.shape[0], arr.shape[-1]):
            arr = arr.reshape(arr.shape[1:] if arr.shape[0] == 1 else arr.shape[:2])
        if arr.ndim != 2:
            raise ValueError(f"depth file {str(p)!r} holds an array of shape {arr.shape}, expected (H,W)")
        if np.issubdtype(arr.dtype, np.integer):
            if arr.dtype.itemsize == 1 and s is None:
                raise _eight_bit(p, scale_name)
            return _clean(arr / (s or 1000.0))
        if not np.issubdtype(arr.dtype, np.floating):
            raise ValueError(f"depth file {str(p)!r} holds dtype {arr.dtype}, expected float metres")
        return _clean(arr)
    cv2 = _cv2()
    # UNCHANGED, not ANYDEPTH: ANYDEPTH alone converts a colour image to grey, which would read
    # a colour-mapped preview (or an RGB frame given by mistake) as depth without a word.
    img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"depth file {str(p)!r} could not be read (expected a 16-bit PNG/PGM or a .npy of metres)")
    if img.ndim != 2:
        raise ValueError(f"depth file {str(p)!r} has {img.shape[2]} channels, expected a single-channel depth image")
    if np.issubdtype(img.dtype, np.floating):  # float TIFF/EXR: metres
        return _clean(img)
    if img.dtype.itemsize == 1 and s is None:
        raise _eight_bit(p, scale_name)
    return _clean(img.astype(np.float64) / (s or 1000.0))


def depth_is_scaled(path: PathLike) -> bool:
    """Whether :func:`read_depth`/:func:`read_sparse` divide this file's values by the scale:
    True for integer images and integer ``.npy`` arrays; False for float metres (``.npy``,
    float TIFF/EXR/PFM) and for point lists (``.txt``/``.csv``, (N,3) ``.npy``). Reads the
    ``.npy`` header only; images are decoded only for formats that can hold floats."""
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix in TEXT_SUFFIXES:
        return False
    if suffix in NPY_SUFFIXES:
        try:
            arr = np.load(str(p), mmap_mode="r", allow_pickle=False)
        except (ValueError, OSError):
            return False
        if arr.ndim == 2 and arr.shape[1] == 3:
            return False  # (N,3) points in metres (read_sparse)
        return bool(np.issubdtype(arr.dtype, np.integer))
    if suffix in (".tif", ".tiff", ".exr", ".pfm", ".hdr"):
        img = _cv2().imread(str(p), _cv2().IMREAD_UNCHANGED)
        return img is not None and not np.issubdtype(img.dtype, np.floating)
    return True  # PNG, PGM, PPM, ...: integers


#: Where a depth map is implausible as metres: below / above these, the scale is probably wrong.
PLAUSIBLE_MAX_DEPTH = (0.3, 300.0)
#: Sparse depth covering more of the image than this is not sparse (a dense map given by mistake?).
SPARSE_DENSITY_LIMIT = 0.30


def depth_range_warning(
    depth: np.ndarray, *, name: str, scale: Optional[float], scaled: bool, scale_name: str = "scale"
) -> Optional[str]:
    """A one-line warning if the largest valid depth (metres) is implausible (below 0.3 m or
    above 300 m, :data:`PLAUSIBLE_MAX_DEPTH`), else None. ``scaled``: whether the file's
    values were divided by ``scale`` (:func:`depth_is_scaled`), which is then the likely culprit."""
    d = np.asarray(depth)
    valid = d[np.isfinite(d) & (d > 0)]
    if valid.size == 0:
        return None
    top = float(valid.max())
    lo, hi = PLAUSIBLE_MAX_DEPTH
    if lo <= top <= hi:
        return None
    how = "only reaches" if top < lo else "reaches"
    if scaled:
        units = f"{scale_name} {scale or 1000.0:g} units per metre" + ("" if scale else ", the default")
        return (
            f"{name} {how} {top:.4g} m at {units}; is that the scale of the file? (mm = 1000, kitti = 256, tum = 5000)"
        )
    return f"{name} {how} {top:.4g} m, read as metres; are its values metres?"


def density_warning(mask: np.ndarray, *, name: str) -> Optional[str]:
    """A one-line warning if more than 30% of the pixels have a sample
    (:data:`SPARSE_DENSITY_LIMIT`), else None."""
    m = np.asarray(mask)
    fraction = float((m > 0).mean()) if m.size else 0.0
    if fraction <= SPARSE_DENSITY_LIMIT:
        return None
    return (
        f"{name} has depth at {fraction:.0%} of the pixels: that is dense, not sparse (a ground-truth map given "
        f"as sparse input?); every sample is kept as it is"
    )


def _load_npy(name: str, p: Path) -> np.ndarray:
    try:
        return np.load(str(p), allow_pickle=False)
    except (ValueError, OSError) as exc:
        raise ValueError(f"{name} file {str(p)!r} is not a readable .npy array: {exc}") from None


def points_to_sparse(
    points: np.ndarray, shape: tuple[int, int], *, name: str = "sparse"
) -> tuple[np.ndarray, np.ndarray]:
    """(N,3) x, y, depth (column, row, metres) -> (H,W) sparse depth and mask (float32).

    Coordinates are rounded to the nearest pixel; points outside the image are an error;
    invalid depths (<= 0, non-finite) are skipped; where several land on one pixel the last wins.
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"{name} points must have shape (N,3) of x, y, depth, got {pts.shape}")
    H, W = shape
    xy = np.rint(pts[:, :2])
    bad = ~np.isfinite(xy).all(1) | (xy[:, 0] < 0) | (xy[:, 0] >= W) | (xy[:, 1] < 0) | (xy[:, 1] >= H)
    if bad.any():
        raise ValueError(
            f"{name} has {int(bad.sum())} points outside the {W}x{H} image "
            f"(x in 0..{W - 1}, y in 0..{H - 1}), e.g. {pts[bad][0].tolist()}"
        )
    ok = np.isfinite(pts[:, 2]) & (pts[:, 2] > 0)
    x, y = xy[ok, 0].astype(np.int64), xy[ok, 1].astype(np.int64)
    sparse = np.zeros((H, W), np.float32)
    mask = np.zeros((H, W), np.float32)
    sparse[y, x] = pts[ok, 2]
    mask[y, x] = 1.0
    return sparse, mask


def read_sparse(
    path: PathLike, shape: tuple[int, int], scale: Union[str, float, None] = None, *, scale_name: str = "scale"
) -> tuple[np.ndarray, np.ndarray]:
    """Reads sparse depth for an image of ``shape`` = (H, W) as ``(sparse, mask)`` (H,W) float32.

    ``path`` is a depth image (as :func:`read_depth`, 0 = no sample), a ``.npy`` holding an
    (H,W) depth map or an (N,3) array of x, y, depth, or a text file of N lines ``x y depth``.
    Raises ValueError if the size differs from ``shape`` or no valid sample remains, or for an
    8-bit image without ``scale`` (``scale_name`` is what the message calls it).
    """
    p = _existing("sparse", path)
    suffix = p.suffix.lower()
    if suffix in TEXT_SUFFIXES:
        try:
            pts = np.loadtxt(str(p), delimiter="," if suffix == ".csv" else None, ndmin=2, comments="#")
        except ValueError as exc:
            raise ValueError(f"sparse file {str(p)!r} is not a table of 'x y depth' rows: {exc}") from None
        sparse, mask = points_to_sparse(pts, shape, name=f"sparse file {str(p)!r}")
    elif (
        suffix in NPY_SUFFIXES
        and (arr := _load_npy("sparse", p)).ndim == 2
        and arr.shape[1] == 3
        and arr.shape != tuple(shape)
    ):
        sparse, mask = points_to_sparse(arr, shape, name=f"sparse file {str(p)!r}")
    else:
        sparse = read_depth(p, scale, scale_name=scale_name)
        if sparse.shape != tuple(shape):
            raise ValueError(
                f"sparse file {str(p)!r} is {sparse.shape[1]}x{sparse.shape[0]} (WxH) but the image is "
                f"{shape[1]}x{shape[0]}; they must match (or give an (N,3) x, y, depth array)"
            )
        mask = (sparse > 0).astype(np.float32)
    if not mask.any():
        raise ValueError(f"sparse file {str(p)!r} has no valid sample (every depth is 0, negative or not finite)")
    return sparse, mask


#: The largest value of a 16-bit PNG.
PNG_MAX = 65535


def largest_png_scale(max_depth: float) -> int:
    """The largest whole number of units per metre at which ``max_depth`` metres fits a 16-bit PNG."""
    return max(int(np.floor((PNG_MAX + 0.5) / max_depth)), 0) if max_depth > 0 else 0


def check_png_range(
    max_depth: float, scale: float, *, what: str = "the depth", scale_name: str = "scale", npy_hint: str = ""
) -> None:
    """ValueError (one line) if ``max_depth`` metres does not fit a 16-bit PNG at ``scale``
    units per metre, naming the largest depth and a scale that fits; ``npy_hint`` is how to ask
    for a lossless float ``.npy`` instead."""
    if not np.isfinite(max_depth) or np.rint(max_depth * scale) <= PNG_MAX:
        return
    fits = largest_png_scale(max_depth)
    named = [f"{k}, {v:g}" for k, v in sorted(DEPTH_SCALES.items(), key=lambda kv: -kv[1]) if v <= fits]
    suggestion = (
        f"{scale_name} {fits} or less" + (f" (e.g. {named[0]})" if named else "")
        if fits >= 1
        else "no whole number of units per metre"
    )
    raise ValueError(
        f"{what} reaches {max_depth:.2f} m, beyond the {PNG_MAX / scale:.6g} m that a 16-bit PNG holds at "
        f"{scale_name} {scale:g}: it fits at {suggestion}"
        + (f"; or {npy_hint} (float metres, lossless)" if npy_hint else "; or save float metres as .npy (lossless)")
    )


def encode_depth_png(depth: np.ndarray, scale: Union[str, float, None] = None, *, clip: bool = False) -> bytes:
    """(H,W) metres -> the bytes of a 16-bit PNG of ``round(depth · scale)`` (default 1000: mm).

    NaN, inf and depth <= 0 become 0 (no depth). Depth beyond ``65535 / scale`` metres is a
    ValueError (:func:`check_png_range`), or with ``clip=True`` becomes 65535.
    """
    s = parse_depth_scale(scale) or 1000.0
    d = np.asarray(depth, np.float64)
    d = np.where(np.isfinite(d) & (d > 0), d, 0.0)
    if d.ndim != 2:
        raise ValueError(f"depth must have shape (H,W), got {d.shape}")
    if not clip and d.size:
        check_png_range(float(d.max()), s)
    out = np.clip(np.rint(d * s), 0, PNG_MAX).astype(np.uint16)
    ok, buf = _cv2().imencode(".png", out)
    if not ok:  # pragma: no cover - OpenCV encodes any uint16 array
        raise ValueError("OpenCV could not encode the depth as PNG")
    return buf.tobytes()


def write_depth_png(
    path: PathLike, depth: np.ndarray, scale: Union[str, float, None] = None, *, clip: bool = False
) -> Path:
    """Writes (H,W) metres as a 16-bit PNG of ``round(depth · scale)`` (default 1000: mm).

    Depth that does not fit (beyond ``65535 / scale`` metres) is a ValueError naming a scale
    that fits, unless ``clip=True`` (then 65535). The file is written to a temporary beside
    it and renamed into place, so an existing file is never left half-written.
    """
    from .atomic_outputs import AtomicOutputs

    data = encode_depth_png(depth, scale, clip=clip)
    p = Path(path)
    with AtomicOutputs([p]) as outputs:
        outputs.write(p, data)
        outputs.commit()
    return p
