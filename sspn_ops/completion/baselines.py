"""Training-free depth-completion yardsticks: the classical baselines that the propagation in
:mod:`sspn_ops.completion.core` is measured against in docs/completion.md.

Every function takes ``(rgb, sparse, mask)``: rgb (H,W,3) uint8, sparse (H,W) depth in metres
(0 where unknown), mask (H,W) bool or float, the samples. A sample is a pixel where mask > 0 and
sparse is finite and > 0, the same rule as :func:`sspn_ops.complete_depth`. Each returns an
(H,W) float32 dense depth in metres, finite and > 0 at every pixel.

- :func:`linear_depth` and :func:`linear_inverse_depth`: piecewise-linear interpolation on the
  Delaunay triangulation of the sample pixels (Delaunay, "Sur la sphère vide", 1934), in depth
  and in inverse depth; the nearest sample outside the convex hull. Inverse depth is the
  natural variable for planes: a plane's 1/z is affine in pixel coordinates, so the 1/d
  variant reproduces planar scenes exactly, and the depth variant only fronto-parallel-ish ones.
- :func:`nearest`: the nearest sample (Voronoi cells).
- :func:`ip_basic_fast` and :func:`ip_basic_multiscale`: J. Ku, A. Harakeh, S. L. Waslander,
  "In Defense of Classical Image Processing: Fast Depth Completion on the CPU", CRV 2018
  (arXiv:1802.00036): morphology on inverted depth, ignoring the image.
- :func:`colorization`: A. Levin, D. Lischinski, Y. Weiss, "Colorization using Optimization",
  SIGGRAPH 2004, as the NYU Depth v2 toolbox's fill_depth_colorization.m applies it to depth
  (N. Silberman, D. Hoiem, P. Kohli, R. Fergus, ECCV 2012): the grey image sets the smoothness
  weights, so depth does not bleed across intensity edges.

scipy (triangulation, k-d tree, sparse solver, distance transform) and OpenCV (morphology and
blurs, which are what IP-Basic is made of) are optional dependencies of the package, so they are
imported inside the functions: importing this module needs only numpy.

:data:`BASELINES` maps the display names of docs/completion.md to the functions.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

# IP-Basic's constants (the paper's KITTI settings, kept as published).
_IPB_MAX_DEPTH = 100.0  # metres; inverted depth is max_depth - d, so near wins every max-dilation
_IPB_EMPTY = 0.1  # inverted values below this count as "no depth yet"
_IPB_NEAR = 15.0  # multiscale bands, metres: near <= 15 < medium <= 30 < far
_IPB_MEDIUM = 30.0


def _diamond(size: int) -> np.ndarray:
    r = size // 2
    y, x = np.ogrid[-r : r + 1, -r : r + 1]
    return (np.abs(x) + np.abs(y) <= r).astype(np.uint8)


def _cross(size: int) -> np.ndarray:
    k = np.zeros((size, size), np.uint8)
    k[size // 2, :] = 1
    k[:, size // 2] = 1
    return k


def _full(size: int) -> np.ndarray:
    return np.ones((size, size), np.uint8)


def _validate(rgb: np.ndarray, sparse: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Checks the three inputs; returns (sparse as float64, the boolean sample mask)."""
    rgb = np.asarray(rgb)
    sparse = np.asarray(sparse)
    mask = np.asarray(mask)
    if sparse.ndim != 2:
        raise ValueError(f"sparse must be an (H,W) depth map in metres, got shape {sparse.shape}")
    if not (np.issubdtype(sparse.dtype, np.floating) or np.issubdtype(sparse.dtype, np.integer)):
        raise ValueError(f"sparse must hold real depths in metres, got dtype {sparse.dtype}")
    shape = sparse.shape
    if rgb.shape != (*shape, 3):
        raise ValueError(f"rgb must have shape (H,W,3) = {(*shape, 3)} to match sparse, got {rgb.shape}")
    if rgb.dtype != np.uint8:
        raise ValueError(f"rgb must be uint8 (0..255), got dtype {rgb.dtype}")
    if mask.shape != shape:
        raise ValueError(f"mask must have the shape of sparse {shape}, got {mask.shape}")
    if mask.dtype == bool:
        m = mask.copy()
    elif np.issubdtype(mask.dtype, np.number):
        m = np.nan_to_num(mask.astype(np.float64), nan=0.0) > 0
    else:
        raise ValueError(f"mask must be bool or numeric, got dtype {mask.dtype}")
    d = sparse.astype(np.float64)
    with np.errstate(invalid="ignore"):
        m &= np.isfinite(d) & (d > 0)
    if not m.any():
        raise ValueError(
            "mask selects no sample (no pixel with mask > 0 and finite sparse depth > 0); "
            "need at least one sample to complete from"
        )
    return np.where(m, d, 0.0), m


def _sample_points(mask: np.ndarray) -> np.ndarray:
    rows, cols = np.nonzero(mask)
    return np.column_stack([cols, rows]).astype(np.float64)  # (x, y) = (column, row)


def _pixel_grid(shape: tuple[int, int]) -> np.ndarray:
    rows, cols = np.indices(shape)
    return np.column_stack([cols.ravel(), rows.ravel()]).astype(np.float64)


def _nearest_values(points: np.ndarray, values: np.ndarray, queries: np.ndarray) -> np.ndarray:
    from scipy.spatial import cKDTree

    _, idx = cKDTree(points).query(queries, k=1, workers=1)
    return values[idx]


def _delaunay_linear(points: np.ndarray, values: np.ndarray, queries: np.ndarray) -> np.ndarray:
    """Values interpolated linearly on the points' Delaunay triangles at the queries, NaN
    outside their convex hull (everywhere when there is no triangle)."""
    from scipy.interpolate import LinearNDInterpolator
    from scipy.spatial import Delaunay, QhullError

    try:
        # One triangulation; the interpolator reuses it instead of running Qhull again.
        return LinearNDInterpolator(Delaunay(points), values, fill_value=np.nan)(queries)
    except QhullError:  # fewer than 3 samples, or all on one line: no triangle
        return np.full(queries.shape[0], np.nan)


def triangulated(sparse: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Piecewise-linear depth on the samples' Delaunay triangles, and where it is defined.

    sparse (H,W) metres; mask (H,W) -> ``(depth, inside)``: (H,W) float32 metres, 0 outside the
    samples' convex hull, and (H,W) bool, the hull. Reconstruction uses it to complete views
    without inventing depth where no triangle reaches (as its propagation leaves unreached
    pixels empty).
    """
    sparse = np.asarray(sparse)
    d, m = _validate(np.zeros((*sparse.shape, 3), np.uint8), sparse, mask)  # (no image is used)
    out = _delaunay_linear(_sample_points(m), d[m], _pixel_grid(m.shape)).reshape(m.shape)
    inside = np.isfinite(out) | m
    depth = np.where(m, d, np.where(inside, out, 0.0))
    return depth.astype(np.float32), inside


def _piecewise_linear(values: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(H,W) float64: ``values`` (one per sample, in np.nonzero order) interpolated linearly on
    the samples' Delaunay triangles, nearest sample outside their convex hull."""
    points = _sample_points(mask)
    grid = _pixel_grid(mask.shape)
    out = _delaunay_linear(points, values, grid)
    outside = ~np.isfinite(out)
    if outside.any():
        out[outside] = _nearest_values(points, values, grid[outside])
    return out.reshape(mask.shape)


def _finish(depth: np.ndarray, d: np.ndarray, mask: np.ndarray) -> np.ndarray:
    # Interpolants stay within the samples' range in exact arithmetic; the clip only absorbs
    # rounding, so the promise "finite and > 0" holds at every pixel.
    lo, hi = d[mask].min(), d[mask].max()
    return np.clip(depth, lo, hi).astype(np.float32)


def linear_depth(rgb: np.ndarray, sparse: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Piecewise-linear depth on the Delaunay triangles of the samples (x = column, y = row);
    the nearest sample outside their convex hull. Ignores rgb.

    rgb (H,W,3) uint8; sparse (H,W) metres; mask (H,W) -> (H,W) float32 metres.
    Exact inside the hull where depth is affine in pixel coordinates; samples are kept exactly.
    """
    d, m = _validate(rgb, sparse, mask)
    return _finish(_piecewise_linear(d[m], m), d, m)


def linear_inverse_depth(rgb: np.ndarray, sparse: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """As :func:`linear_depth`, but interpolating 1/depth and inverting the result.

    rgb (H,W,3) uint8; sparse (H,W) metres; mask (H,W) -> (H,W) float32 metres.
    A plane's inverse depth is affine in pixel coordinates under a pinhole camera, so this is
    exact inside the hull on any planar facet, not only on fronto-parallel ones.
    """
    d, m = _validate(rgb, sparse, mask)
    return _finish(1.0 / _piecewise_linear(1.0 / d[m], m), d, m)


def nearest(rgb: np.ndarray, sparse: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Depth of the nearest sample in the image plane (Euclidean, pixels). Ignores rgb.

    rgb (H,W,3) uint8; sparse (H,W) metres; mask (H,W) -> (H,W) float32 metres.
    """
    d, m = _validate(rgb, sparse, mask)
    out = _nearest_values(_sample_points(m), d[m], _pixel_grid(m.shape)).reshape(m.shape)
    return out.astype(np.float32)


def _ipb_invert(d: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, float]:
    # 100 m is the paper's offset. A sample at or past it would invert to "empty" (or below 0)
    # and be lost, so only then is the offset raised, just past the farthest sample.
    max_depth = max(_IPB_MAX_DEPTH, float(d[mask].max()) + 1.0)
    inv = np.zeros(d.shape, np.float32)
    inv[mask] = max_depth - d[mask]
    return inv, max_depth


def _fill_from_nearest(inv: np.ndarray) -> np.ndarray:
    """Copies into every empty pixel of the inverted map its nearest filled pixel's value."""
    from scipy.ndimage import distance_transform_edt

    empty = inv <= _IPB_EMPTY
    if empty.any() and not empty.all():
        _, (rows, cols) = distance_transform_edt(empty, return_indices=True)
        inv = inv[rows, cols]
    return inv


def _ipb_uninvert(inv: np.ndarray, max_depth: float, d: np.ndarray, mask: np.ndarray) -> np.ndarray:
    # Whatever IP-Basic left empty takes the nearest filled value: a yardstick must answer at
    # every pixel.
    depth = max_depth - _fill_from_nearest(inv).astype(np.float64)
    # Dilations, medians and blurs pick or average the samples' inverted values, so the result
    # stays inside their range; float32 rounding near 100 m can still put the nearest sample
    # ~1e-5 m below itself, hence the floor. No ceiling: a depth mixed with an empty zero (what
    # the fills exist to prevent) reads near 100 m, and should show.
    return np.maximum(depth, d[mask].min()).astype(np.float32)


def _extend_top(inv: np.ndarray) -> np.ndarray:
    """Copies each column's topmost filled value up to row 0 (the sky above a LiDAR scan)."""
    filled = inv > _IPB_EMPTY
    top = np.argmax(filled, axis=0)  # 0 for an all-empty column, whose top value is then 0
    top_value = inv[top, np.arange(inv.shape[1])]
    above = np.arange(inv.shape[0])[:, None] < top[None, :]
    return np.where(above, top_value[None, :], inv)


def _top_mask(inv: np.ndarray) -> np.ndarray:
    """True from each column's topmost filled pixel down: where the multiscale fill may write."""
    top = np.argmax(inv > _IPB_EMPTY, axis=0)
    return np.arange(inv.shape[0])[:, None] >= top[None, :]


def ip_basic_fast(rgb: np.ndarray, sparse: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """IP-Basic, the paper's fast version as benchmarked on KITTI (extrapolation to the top of
    the frame and the Gaussian blur, its lowest-RMSE setting). Ignores rgb.

    rgb (H,W,3) uint8; sparse (H,W) metres; mask (H,W) -> (H,W) float32 metres.

    On inverted depth (100 m - d, so that every max-filter prefers the nearer surface): 5x5
    diamond dilation, 5x5 closing, empty pixels from a 7x7 dilation, each column's top value
    extended upwards, empty pixels from a 31x31 dilation, 5x5 median, 5x5 Gaussian on the filled
    pixels, re-inversion. One addition: pixels still empty before the blurs take their nearest
    filled neighbour's value. A dense KITTI scan has next to none left by then, but a few
    hundred scattered indoor samples leave holes wider than 31 px, and the Gaussian would mix
    their zeros into the border of the filled region, which reads back as depths near 100 m.
    """
    import cv2

    d, m = _validate(rgb, sparse, mask)
    inv, max_depth = _ipb_invert(d, m)

    inv = cv2.dilate(inv, _diamond(5))
    inv = cv2.morphologyEx(inv, cv2.MORPH_CLOSE, _full(5))
    empty = inv <= _IPB_EMPTY
    inv[empty] = cv2.dilate(inv, _full(7))[empty]

    inv = _extend_top(inv)
    empty = inv <= _IPB_EMPTY
    inv[empty] = cv2.dilate(inv, _full(31))[empty]

    inv = _fill_from_nearest(inv)
    inv = cv2.medianBlur(inv, 5)
    filled = inv > _IPB_EMPTY
    inv[filled] = cv2.GaussianBlur(inv, (5, 5), 0)[filled]
    return _ipb_uninvert(inv, max_depth, d, m)


def _median_keeping_depth(inv: np.ndarray, where: np.ndarray) -> np.ndarray:
    """5x5 median at ``where``, except where the window is mostly empty and its median is "no
    depth": there the pixel keeps its value."""
    import cv2

    median = cv2.medianBlur(inv, 5)
    # The original writes the median everywhere in `where`, deleting any depth whose 5x5 window
    # is mostly empty. On KITTI's dense scan lines that is a stray return at most; on a few
    # hundred scattered indoor samples it is most of them (355 of 500 on a 640x480 frame, and a
    # lone sample leaves nothing at all), so that deletion alone is not kept.
    keep = where & (median > _IPB_EMPTY)
    out = inv.copy()
    out[keep] = median[keep]
    return out


def ip_basic_multiscale(rgb: np.ndarray, sparse: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """IP-Basic's multi-scale version with its extra noise removal and the bilateral blur, no
    extrapolation (the authors' configuration of it). Ignores rgb.

    rgb (H,W,3) uint8; sparse (H,W) metres; mask (H,W) -> (H,W) float32 metres.

    Samples are binned by depth (near <= 15 m < medium <= 30 m < far) and dilated, on inverted
    depth, with a 7x7, 5x5 and 3x3 cross kernel respectively (a LiDAR's far returns lie closer
    together in the image, so they need less), nearer bins overwriting farther ones; then a 5x5
    closing, a 5x5 median on filled pixels, a 9x9 fill of empty pixels below each column's
    topmost depth, six rounds of 5x5 fills there, a 5x5 median and a bilateral blur (5 px,
    sigma 0.5 m, 2 px) on filled pixels, re-inversion. Indoors (everything under 15 m) only the near kernel is used.

    Two additions, both for sparse indoor samples: the medians never turn a depth into "empty"
    (the original's does so wherever the 5x5 window is mostly empty, which deletes isolated
    samples: 355 of 500 on a 640x480 frame), and above each column's topmost depth, and wherever
    the fills did not reach, the nearest filled value is used, since a yardstick must answer
    everywhere. Neither changes the output on the KITTI-like scan of the tests.
    """
    import cv2

    d, m = _validate(rgb, sparse, mask)
    inv, max_depth = _ipb_invert(d, m)
    bands = [
        (m & (d > _IPB_MEDIUM), _cross(3)),
        (m & (d > _IPB_NEAR) & (d <= _IPB_MEDIUM), _cross(5)),
        (m & (d <= _IPB_NEAR), _cross(7)),
    ]
    merged = inv.copy()
    for band, kernel in bands:  # far first, so nearer bins win where they overlap
        dilated = cv2.dilate(np.where(band, inv, 0).astype(np.float32), kernel)
        reached = dilated > _IPB_EMPTY
        merged[reached] = dilated[reached]

    inv = cv2.morphologyEx(merged, cv2.MORPH_CLOSE, _full(5))
    inv = _median_keeping_depth(inv, inv > _IPB_EMPTY)

    empty = (inv <= _IPB_EMPTY) & _top_mask(inv)
    inv[empty] = cv2.dilate(inv, _full(9))[empty]

    below_top = _top_mask(inv)
    for _ in range(6):
        empty = (inv <= _IPB_EMPTY) & below_top
        inv[empty] = cv2.dilate(inv, _full(5))[empty]

    filled = (inv > _IPB_EMPTY) & below_top
    inv = _median_keeping_depth(inv, filled)
    inv[filled] = cv2.bilateralFilter(inv, 5, 0.5, 2.0)[filled]
    return _ipb_uninvert(inv, max_depth, d, m)


def colorization(rgb: np.ndarray, sparse: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Levin-Lischinski-Weiss colorization applied to depth, as the NYU Depth v2 toolbox's
    fill_depth_colorization.m does (alpha = 1, window radius 1). One sparse solve.

    rgb (H,W,3) uint8; sparse (H,W) metres; mask (H,W) -> (H,W) float32 metres.

    With g the grey image in [0, 1], each pixel i asks to equal the weighted mean of its 3x3
    neighbours n, with weights ``exp(-(g_n - g_i)^2 / s_i)`` normalised to sum 1, where
    ``s_i = 0.6 * var(window of i, centre included)``, raised to at least
    ``min_n (g_n - g_i)^2 / ln(100)`` (so the closest neighbour's weight is >= 0.01 before the
    normalisation) and to at least 2e-6. A sample adds the data term ``x_i = d_i`` to its row
    (the toolbox's ``(A + G) x = G d``), with depth scaled by its maximum for the solve. As in
    the toolbox, that term is soft: a sample's output is the mean of its depth and of its
    neighbours' weighted mean, so samples move where the neighbourhood disagrees with them.
    """
    from scipy.sparse import csr_matrix
    from scipy.sparse.linalg import spsolve

    d, m = _validate(rgb, sparse, mask)
    h, w = m.shape
    n = h * w
    # MATLAB's rgb2gray weights (ITU-R BT.601), which the toolbox used.
    grey = np.asarray(rgb, np.float64) @ np.array([0.2989, 0.5870, 0.1140]) / 255.0

    # The 8 neighbours as shifted views of an edge-padded copy; `inside` marks the real ones
    # (the toolbox's window is clipped at the border, not padded).
    offsets = [(dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if (dy, dx) != (0, 0)]
    padded = np.pad(grey, 1, mode="edge")
    index = np.arange(n).reshape(h, w)
    padded_index = np.pad(index, 1, mode="edge")
    rr, cc = np.indices((h, w))
    g_nb = np.stack([padded[1 + dy : 1 + dy + h, 1 + dx : 1 + dx + w] for dy, dx in offsets])
    idx_nb = np.stack([padded_index[1 + dy : 1 + dy + h, 1 + dx : 1 + dx + w] for dy, dx in offsets])
    inside = np.stack([(rr + dy >= 0) & (rr + dy < h) & (cc + dx >= 0) & (cc + dx < w) for dy, dx in offsets])

    count = 1 + inside.sum(0)
    mean = (grey + np.where(inside, g_nb, 0).sum(0)) / count
    var = ((grey - mean) ** 2 + np.where(inside, (g_nb - mean) ** 2, 0).sum(0)) / count
    diff2 = np.where(inside, (g_nb - grey) ** 2, np.inf)
    csig = np.maximum(0.6 * var, diff2.min(0) / np.log(100.0))
    csig = np.maximum(csig, 2e-6)
    weight = np.where(inside, np.exp(-diff2 / csig), 0.0)
    weight /= weight.sum(0)

    scale = d[m].max()
    known = m.ravel().astype(np.float64)
    rows = np.concatenate([np.tile(index.ravel(), len(offsets)), index.ravel()])
    cols = np.concatenate([idx_nb.reshape(-1), index.ravel()])
    vals = np.concatenate([-weight.reshape(-1), 1.0 + known])
    keep = vals != 0  # border padding and underflowed weights: no entry at all
    system = csr_matrix((vals[keep], (rows[keep], cols[keep])), shape=(n, n))
    rhs = known * (d.ravel() / scale)
    # CSR hands SuperLU the transpose, whose columns are diagonally dominant (each row here is
    # 1, +1 at a sample, minus weights summing to 1), so partial pivoting can keep the diagonal
    # and a symmetric ordering survives it: minimum degree on A^T + A (the 9-point stencil's
    # pattern) solves 640x480 in ~2.6 s, the default COLAMD in ~6.5 s.
    x = spsolve(system, rhs, permc_spec="MMD_AT_PLUS_A")
    return _finish(x.reshape(h, w) * scale, d, m)


#: Display name (as in docs/completion.md) -> baseline, all ``f(rgb, sparse, mask) -> depth``.
BASELINES: dict[str, Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]] = {
    "linear": linear_depth,
    "linear 1/d": linear_inverse_depth,
    "nearest": nearest,
    "IP-Basic fast": ip_basic_fast,
    "IP-Basic multiscale": ip_basic_multiscale,
    "colorization": colorization,
}
