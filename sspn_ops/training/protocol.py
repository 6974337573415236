"""The data settings of a run (which dataset, how sparse depth is drawn, crop, resize, depth
ranges) and where each value came from: the command line, a named preset (``--protocol``), the
checkpoint being evaluated, or the dataset's default, in that order of precedence.

Presets are the protocols papers evaluate with:

- ``nlspn``: the sparse-to-dense NYUv2 protocol (Ma & Karaman, ICRA 2018) that NLSPN and every
  NYUv2 depth-completion table since use: 500 depth samples drawn uniformly at random from the
  valid ground truth, the 480x640 frame resized to 240x320 and then centre-cropped to 228x304,
  max depth 10 m (the network's range and the cap on the ground truth evaluated).
- ``sspn``: the Sparse SPN paper's NYUv2 protocol: 448x608 centre crop of the 480x640 frame, at
  most 800 SIFT keypoints.

``train`` stores the resolved values in its checkpoint (:func:`checkpoint_settings` reads them
back), so ``eval`` repeats the training protocol without repeating its options.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping, Optional

#: Every data setting, in the order they are printed.
FIELDS = ("data", "sampling", "points", "size", "resize_first", "crop", "max_depth", "eval_max_depth", "depth_scale")
#: Default max depth (metres) per dataset: the scale of the networks' depth input and output.
MAX_DEPTH = {"nyu": 10.0, "kitti": 90.0, "folder": 10.0}
#: The datasets' default crops (None: the whole frame) and where they are taken.
CROP = {"nyu": (448, 608), "kitti": (240, 1216), "folder": None}
CROP_AT = {"nyu": "centre", "kitti": "bottom", "folder": "centre"}
#: Which metrics table each dataset prints (sspn_ops.metrics.TABLES).
METRICS = {"nyu": "nyu", "kitti": "kitti", "folder": "nyu"}
#: Version of the settings a checkpoint stores under ``config["extra"]``; older checkpoints
#: stored crop=None for "the dataset's default crop", these store the crop itself.
SETTINGS_VERSION = 2


@dataclass(frozen=True)
class Preset:
    description: str
    values: dict


PRESETS = {
    "nlspn": Preset(
        "sparse-to-dense NYUv2 (NLSPN and the NYUv2 tables since): 500 random samples, "
        "resize 240x320, centre crop 228x304, max depth 10 m",
        dict(
            data="nyu",
            sampling="random",
            points=500,
            size=(240, 320),
            resize_first=True,
            crop=(228, 304),
            max_depth=10.0,
            eval_max_depth=10.0,
        ),
    ),
    "sspn": Preset(
        "the Sparse SPN paper's NYUv2: centre crop 448x608, at most 800 SIFT keypoints",
        dict(
            data="nyu",
            sampling="keypoint",
            points=800,
            size=None,
            resize_first=False,
            crop=(448, 608),
            max_depth=10.0,
            eval_max_depth=None,
        ),
    ),
}


def dataset_defaults(data: str) -> dict:
    """The value of every field of :data:`FIELDS` when nothing else sets it, for ``data``."""
    if data not in MAX_DEPTH:
        raise ValueError(f"dataset must be one of {', '.join(MAX_DEPTH)}, got {data!r}")
    return dict(
        data=data,
        # KITTI's input is its LiDAR; elsewhere the Sparse SPN paper's keypoints.
        sampling="lidar" if data == "kitti" else "keypoint",
        points=800,
        size=None,
        resize_first=False,
        crop=CROP[data],
        max_depth=MAX_DEPTH[data],
        eval_max_depth=None,
        # None: millimetres for 16-bit files, and an error for 8-bit ones (read_depth), which
        # would otherwise read as a scene 0-0.25 m deep.
        depth_scale=None,
    )


@dataclass(frozen=True)
class DataSettings:
    """Resolved settings: ``values`` (every field of :data:`FIELDS`) and ``sources`` (field ->
    "option", "protocol NAME", "checkpoint" or "default")."""

    values: dict
    sources: dict
    protocol: Optional[str] = None
    notes: tuple = field(default_factory=tuple)

    def __getitem__(self, name: str) -> Any:
        return self.values[name]

    @property
    def metrics(self) -> str:
        return METRICS[self.values["data"]]

    def to_config(self) -> dict:
        """What ``train`` stores in the checkpoint's ``config["extra"]``."""
        return {**self.values, "protocol": self.protocol, "settings_version": SETTINGS_VERSION}

    def describe(self, fields: tuple[str, ...] = FIELDS) -> str:
        """One line per setting: name, value, source; the header names the preset."""
        title = "data settings"
        if self.protocol:
            title += f" (--protocol {self.protocol}: {PRESETS[self.protocol].description})"
        v = self.values
        hidden = {"depth_scale"} if v["data"] != "folder" else set()
        if v["size"] is None:
            hidden.add("resize_first")  # the order of crop and resize matters only with a resize
        shown = [f for f in fields if f not in hidden]
        rows = [(_LABELS[f], format_value(f, v), self.sources[f]) for f in shown]
        rows.append(("metrics", f"{self.metrics} table", "dataset"))
        w0, w1 = (max(len(r[i]) for r in rows) for i in (0, 1))
        lines = [title + ":"] + [f"  {a.ljust(w0)}  {b.ljust(w1)}  {c}" for a, b, c in rows]
        return "\n".join(lines + [f"  note: {n}" for n in self.notes])


_LABELS = {
    "data": "data",
    "sampling": "sampling",
    "points": "points",
    "size": "resize",
    "resize_first": "order",
    "crop": "crop",
    "max_depth": "max depth",
    "eval_max_depth": "evaluated depth",
    "depth_scale": "depth scale",
}


def format_value(name: str, values: Mapping[str, Any]) -> str:
    """Setting ``name`` of ``values`` as :meth:`DataSettings.describe` prints it."""
    value, data = values[name], values["data"]
    if name in ("size", "crop"):
        if value is None:
            return "none (whole frame)" if name == "crop" else "none"
        text = f"{value[0]}x{value[1]} (HxW)"
        return text + (f", {CROP_AT[data]}" if name == "crop" else "")
    if name == "resize_first":
        return "resize, then crop" if value else "crop, then resize"
    if name == "max_depth":
        return f"{value:g} m (the network's range)"
    if name == "eval_max_depth":
        return "ground truth > 0" if value is None else f"ground truth in (0, {value:g}] m"
    if name == "points":
        return "every LiDAR return" if values["sampling"] == "lidar" else f"at most {value}"
    if name == "depth_scale":
        return (
            "1000 units per metre for 16-bit files (8-bit: give --depth-scale)"
            if value is None
            else (f"{value:g} units per metre")
        )
    return str(value)


def check_settings(values: Mapping[str, Any]) -> None:
    """ValueError naming the setting, the value and what was expected."""
    from .data import SAMPLINGS

    if values["sampling"] not in SAMPLINGS:
        raise ValueError(f"sampling must be one of {', '.join(SAMPLINGS)}, got {values['sampling']!r}")
    p = values["points"]
    if isinstance(p, bool) or not isinstance(p, int) or p < 1:
        raise ValueError(f"points must be an integer >= 1, got {p!r}")
    for name in ("crop", "size"):
        v = values[name]
        if v is not None and (len(v) != 2 or any(isinstance(s, bool) or not isinstance(s, int) or s < 1 for s in v)):
            raise ValueError(f"{name} must be (height, width) in pixels or None, got {v!r}")
    for name in ("max_depth", "eval_max_depth"):
        v = values[name]
        if v is None and name == "eval_max_depth":
            continue
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0:
            raise ValueError(f"{name} must be a positive number of metres, got {v!r}")


def checkpoint_settings(config: Mapping[str, Any]) -> dict:
    """The data settings a checkpoint's ``config`` (``TrainConfig`` as a dict) holds, by field.

    Checkpoints written before the settings were versioned stored crop=None for the dataset's
    default crop; that None is dropped (the default applies) rather than read as "no crop".
    """
    extra = config.get("extra") or {}
    out = {f: extra[f] for f in FIELDS if f in extra}
    if "max_depth" in config:
        out["max_depth"] = config["max_depth"]
    if extra.get("settings_version", 1) < SETTINGS_VERSION and out.get("crop") is None:
        out.pop("crop", None)
    for name in ("crop", "size"):
        if out.get(name) is not None:
            out[name] = tuple(int(v) for v in out[name])
    if "depth_scale" in out and isinstance(out["depth_scale"], str):
        out.pop("depth_scale")  # older checkpoints kept the option's text; folder data only
    return out


def resolve(
    explicit: Mapping[str, Any],
    *,
    protocol: Optional[str] = None,
    checkpoint: Optional[Mapping[str, Any]] = None,
    fixed: tuple[str, ...] = (),
) -> DataSettings:
    """Resolves every field of :data:`FIELDS`.

    Args:
        explicit: the values given on the command line (absent key: not given; crop/size None:
            explicitly none).
        protocol: a preset name of :data:`PRESETS`, or None.
        checkpoint: :func:`checkpoint_settings` of the checkpoint evaluated, or None (training).
        fixed: fields that only the checkpoint may set (``max_depth`` in evaluation: the
            network was trained for it); an explicit value for them is an error.

    The checkpoint's values apply only when it was trained on the same dataset as resolved here
    (another dataset's sampling or crop would not fit); ``fixed`` fields apply regardless.
    """
    unknown = set(explicit) - set(FIELDS)
    if unknown:
        raise ValueError(f"unknown data settings {sorted(unknown)}; expected some of {', '.join(FIELDS)}")
    if protocol is not None and protocol not in PRESETS:
        raise ValueError(f"protocol must be one of {', '.join(PRESETS)}, got {protocol!r}")
    for name in fixed:
        if name in explicit:
            raise ValueError(
                f"{name} is the checkpoint's ({(checkpoint or {}).get(name)!r}) and cannot be changed here"
            )
    preset = PRESETS[protocol].values if protocol else {}
    ckpt = dict(checkpoint or {})
    layers = [(explicit, "option"), (preset, f"protocol {protocol}"), (ckpt, "checkpoint")]
    data, data_source = next(((layer["data"], src) for layer, src in layers if "data" in layer), ("nyu", "default"))
    if protocol and preset["data"] != data:
        raise ValueError(f"--protocol {protocol} is a {preset['data']} protocol, but the data is {data!r}")
    notes = []
    if ckpt.get("data", data) != data:
        notes.append(f"the checkpoint was trained on {ckpt['data']} data: its data settings are not used")
        ckpt = {k: v for k, v in ckpt.items() if k in fixed}
        layers[2] = (ckpt, "checkpoint")
    defaults = dataset_defaults(data)
    values, sources = {"data": data}, {"data": data_source}
    for name in FIELDS[1:]:
        for layer, src in ([layers[2]] if name in fixed else []) + layers + [(defaults, "default")]:
            if name in layer:
                values[name], sources[name] = layer[name], src
                break
    check_settings(values)
    return DataSettings(values, sources, protocol, tuple(notes))
