"""The demo's built-in scene: a deterministic synthetic room with its exact depth.

A pinhole camera (focal 525 px at 640x480, scaled with the width) looks into a 4.4 m wide,
2.6 m high, 6.5 m deep room, turned 10° to the left and 5° down. Surfaces are ray-cast
exactly, so the depth is exact (z-depth in metres). Some surfaces are textured (brick left
wall, checkered wooden floor, a patterned box), which is where SIFT finds keypoints; others
are textureless (back and right walls, ceiling, a smooth ball), which leaves the large empty
regions of real keypoint input. Lambertian shading from one point light gives the
textureless surfaces smooth gradients and the edges between surfaces contrast.
"""

from __future__ import annotations

import numpy as np

ROOM = dict(x=(-2.2, 2.2), y=(-1.3, 1.3), z=(-0.5, 6.0))  # y points down; the camera is at the origin
BOX = dict(x=(0.2, 1.3), y=(0.45, 1.3), z=(2.6, 3.6))
BALL = dict(center=(-0.9, 0.85, 3.9), radius=0.45)
LIGHT = np.array([0.3, -1.1, 2.5])


def _rotation(yaw_deg: float, pitch_deg: float) -> np.ndarray:
    y, p = np.radians(yaw_deg), np.radians(pitch_deg)
    ry = np.array([[np.cos(y), 0, np.sin(y)], [0, 1, 0], [-np.sin(y), 0, np.cos(y)]])
    rx = np.array([[1, 0, 0], [0, np.cos(p), -np.sin(p)], [0, np.sin(p), np.cos(p)]])
    return ry @ rx


def _noise(rng: np.random.Generator, u: np.ndarray, v: np.ndarray, cells: float) -> np.ndarray:
    """Blocky value noise in 0..1 at surface coordinates (u, v) in metres, ``cells`` per metre."""
    table = rng.random((97, 89))
    return table[np.floor(u * cells).astype(np.int64) % 97, np.floor(v * cells).astype(np.int64) % 89]


def room_scene(height: int = 480, width: int = 640, *, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Renders the room.

    Returns:
        ``(rgb, depth)``: (H,W,3) uint8 RGB and (H,W) float32 z-depth in metres (all valid).
        The same arguments always give the same arrays.
    """
    for name, v in (("height", height), ("width", width)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 16:
            raise ValueError(f"{name} must be an integer >= 16, got {v!r}")
    rng = np.random.default_rng(seed)
    f = 525.0 * width / 640.0
    vv, uu = np.mgrid[0:height, 0:width].astype(np.float64)
    dirs_cam = np.stack([(uu + 0.5 - width / 2) / f, (vv + 0.5 - height / 2) / f, np.ones_like(uu)], -1)
    dirs = dirs_cam @ _rotation(-10.0, -5.0).T  # world direction of each pixel's ray; camera z-component 1
    t = np.full((height, width), np.inf)
    normal = np.zeros((height, width, 3))
    surface = np.full((height, width), -1)

    def take(tt: np.ndarray, n: np.ndarray, sid: int) -> None:
        hit = np.isfinite(tt) & (tt > 1e-6) & (tt < t)
        t[hit] = tt[hit]
        normal[hit] = n if n.ndim == 1 else n[hit]
        surface[hit] = sid

    with np.errstate(divide="ignore", invalid="ignore"):
        # Room: inside faces of a box; the ray leaves through exactly one of them.
        for axis, (lo, hi) in enumerate((ROOM["x"], ROOM["y"], ROOM["z"])):
            for bound, sign, sid in ((lo, 1.0, 2 * axis), (hi, -1.0, 2 * axis + 1)):
                tt = bound / dirs[..., axis]
                n = np.zeros(3)
                n[axis] = sign
                take(np.where(tt > 0, tt, np.inf), n, sid)
        # Box: slab intersection, entering face.
        lo = np.stack([BOX["x"][0], BOX["y"][0], BOX["z"][0]])
        hi = np.stack([BOX["x"][1], BOX["y"][1], BOX["z"][1]])
        t1, t2 = lo / dirs, hi / dirs
        tmin, tmax = np.minimum(t1, t2), np.maximum(t1, t2)
        enter, leave = tmin.max(-1), tmax.min(-1)
        face = tmin.argmax(-1)
        hit = (enter < leave) & (enter > 0)
        n_box = -np.sign(np.take_along_axis(dirs, face[..., None], -1)) * np.eye(3)[face]
        take(np.where(hit, enter, np.inf), n_box, 6)
        # Ball.
        c, r = np.array(BALL["center"]), BALL["radius"]
        a = (dirs**2).sum(-1)
        b = -2 * (dirs @ c)
        disc = b * b - 4 * a * (c @ c - r * r)
        tb = np.where(disc >= 0, (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a), np.inf)
        p_ball = dirs * tb[..., None]
        take(tb, (p_ball - c) / r, 7)

    p = dirs * t[..., None]
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    albedo = np.zeros((height, width, 3))
    colours = {1: (0.80, 0.78, 0.74), 2: (0.93, 0.93, 0.92), 5: (0.62, 0.70, 0.80), 0: (0.74, 0.36, 0.28)}
    for sid, col in colours.items():
        albedo[surface == sid] = col
    # Left wall (x = lo, id 0): bricks 0.25 x 0.1 m with mortar lines and per-brick tint.
    m = surface == 0
    row = np.floor(y[m] / 0.1)
    col = np.floor(z[m] / 0.25 + 0.5 * (row % 2))
    mortar = (np.abs(y[m] / 0.1 - np.rint(y[m] / 0.1)) < 0.08) | (
        np.abs(z[m] / 0.25 + 0.5 * (row % 2) - np.rint(z[m] / 0.25 + 0.5 * (row % 2))) < 0.03
    )
    tint = _noise(rng, row, col, 1.0)
    albedo[m] = np.where(mortar[:, None], 0.85, np.array(colours[0]) * (0.7 + 0.5 * tint[:, None]))
    # Floor (y = hi, id 3): 0.5 m checker of two woods with grain noise.
    m = surface == 3
    check = (np.floor(x[m] / 0.5) + np.floor(z[m] / 0.5)) % 2
    grain = _noise(rng, x[m], z[m], 40.0)
    wood = np.where(check[:, None] > 0, (0.55, 0.38, 0.22), (0.78, 0.62, 0.42))
    albedo[m] = wood * (0.75 + 0.4 * grain[:, None])
    # Box (id 6): coloured patches on each face.
    m = surface == 6
    u_, v_ = np.where(np.abs(normal[m, 2]) > 0.5, x[m], z[m]), np.where(np.abs(normal[m, 1]) > 0.5, z[m], y[m])
    patch = _noise(rng, u_, v_, 12.0)
    albedo[m] = np.stack([0.25 + 0.6 * patch, 0.55 - 0.3 * patch, 0.2 + 0.5 * (1 - patch)], -1)
    albedo[surface == 7] = (0.85, 0.70, 0.15)
    albedo[surface == 4] = (0.9, 0.9, 0.88)  # wall behind the camera (rarely seen)

    to_light = LIGHT - p
    dist = np.linalg.norm(to_light, axis=-1, keepdims=True)
    lambert = np.clip((normal * to_light / dist).sum(-1), 0, 1) / (1 + 0.04 * dist[..., 0] ** 2)
    shade = 0.35 + 0.9 * lambert
    rgb = np.clip(albedo * shade[..., None], 0, 1)
    return (rgb * 255 + 0.5).astype(np.uint8), t.astype(np.float32)
