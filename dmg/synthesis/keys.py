"""The keys JSON format (``dmg synth --keys KEYS.json``) and keys taken from a clip.

```json
{
  "options": {"k": 8, "b": 2, "max_iterations": 20, "seed": 0,
              "labels": {"content": ["walk"]}, "exclude_clips": []},
  "keyframes": [
    {"time_s": 0.0, "clip": "dataset-1_walk_normal_001", "frame": 0},
    {"time_s": 2.0, "clip": "dataset-1_walk_normal_001", "frame": 60,
     "placement": {"x_m": 1.5, "z_m": 2.0, "heading_deg": 90}},
    {"time_s": 4.0, "pose": {"root_position_m": [0.0, 0.9, 3.0],
                             "local_rotations_wxyz": [[1, 0, 0, 0], "... one per joint"]}}
  ]
}
```

Times in seconds, increasing. A key is a database frame (``clip`` name as listed by
``dmg index info``, ``frame`` index within that clip) or an explicit ``pose`` on the
database skeleton (metres, Y-up, w-first unit quaternions, root rotation in the world).
``placement`` (optional) puts the key's root on the ground plane at ``x_m, z_m`` facing
``heading_deg`` (0 = +Z, 90 = +X) or ``heading_rad``. Options left out take the defaults of
:class:`~dmg.synthesis.request.SynthesisOptions`.

Parsing checks the file's shape (types, required keys, no unknown keys: a typo such as
``max_iteration`` would otherwise be silently ignored); what the values mean (ranges, clip
names, times) is checked once, by :func:`dmg.synthesis.request.validate`. Errors name the
field as written here, e.g. ``keyframes[2].placement.x_m``.
"""

from __future__ import annotations

import difflib
import json
import os
import re
from collections.abc import Collection
from pathlib import Path
from typing import Any

import numpy as np

from dmg.motion.skeleton import Motion
from dmg.synthesis.request import ExplicitPose, Keyframe, Placement, RequestError, SynthesisOptions

# The keys each level of a keys file may hold.
TOP_KEYS = ("keyframes", "options")
OPTION_KEYS = (
    "k", "b", "max_iterations", "budget_ms", "seed", "labels", "exclude_clips", "fps",
    "bypass_cache",
)
KEYFRAME_KEYS = ("time_s", "clip", "frame", "pose", "placement")
PLACEMENT_KEYS = ("x_m", "z_m", "heading_deg", "heading_rad")
POSE_KEYS = ("root_position_m", "local_rotations_wxyz")


def _check_keys(d: dict[str, Any], valid: Collection[str], where: str) -> None:
    """Refuse a key not in ``valid``, suggesting the nearest valid one."""
    for key in d:
        if key in valid:
            continue
        near = difflib.get_close_matches(str(key), list(valid), n=1)
        hint = f"did you mean {near[0]!r}?" if near else f"valid keys: {', '.join(valid)}"
        field = f"{where}.{key}" if where else str(key)
        raise RequestError(field, f"unknown key {key!r} ({hint})")


def _object(value: Any, where: str) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise RequestError(where, f"must be an object, got {type(value).__name__}")
    return value


def _number(d: dict[str, Any], key: str, where: str) -> float:
    v = d.get(key)
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise RequestError(f"{where}.{key}", "missing or not a number")
    return float(v)


def _integer(d: dict[str, Any], key: str, where: str, default: int) -> int:
    v = d.get(key, default)
    if isinstance(v, bool) or not isinstance(v, int):
        raise RequestError(f"{where}.{key}", f"must be an integer, got {v!r}")
    return v


def _placement(d: dict[str, Any], where: str) -> Placement:
    _check_keys(d, PLACEMENT_KEYS, where)
    if "heading_deg" in d and "heading_rad" in d:
        raise RequestError(f"{where}.heading_rad", "give heading_deg or heading_rad, not both")
    if "heading_deg" in d:
        heading = float(np.radians(_number(d, "heading_deg", where)))
    elif "heading_rad" in d:
        heading = _number(d, "heading_rad", where)
    else:
        heading = 0.0
    return Placement(
        x_m=_number(d, "x_m", where), z_m=_number(d, "z_m", where), heading_rad=heading
    )


def _numbers(v: Any) -> bool:
    return isinstance(v, list) and all(
        isinstance(x, (int, float)) and not isinstance(x, bool) for x in v
    )


def _pose(d: dict[str, Any], where: str) -> ExplicitPose:
    """An explicit pose; a malformed array names its exact path and the shape expected
    (``J`` is the database skeleton's joint count, checked by ``validate``)."""
    _check_keys(d, POSE_KEYS, where)
    for key in POSE_KEYS:
        if key not in d:
            raise RequestError(f"{where}.{key}", "missing")
    root, lrot = d["root_position_m"], d["local_rotations_wxyz"]
    if not _numbers(root) or len(root) != 3:
        raise RequestError(
            f"{where}.root_position_m",
            f"must be [x, y, z]: 3 numbers, metres, Y-up; got {_show(root)}",
        )
    if not isinstance(lrot, list) or not lrot:
        raise RequestError(
            f"{where}.local_rotations_wxyz",
            f"must be a list of J rows [w, x, y, z], one per joint of the database skeleton "
            f"(shape (J, 4)); got {_show(lrot)}",
        )
    for j, row in enumerate(lrot):
        if not _numbers(row) or len(row) != 4:
            raise RequestError(
                f"{where}.local_rotations_wxyz[{j}]",
                f"must be [w, x, y, z]: 4 numbers (a unit quaternion, w first); got "
                f"{_show(row)} (the whole array has shape (J, 4), one row per joint; "
                f"'dmg keys from' writes it from a motion file)",
            )
    return ExplicitPose(
        root_position=np.asarray(root, dtype=np.float64),
        local_rotations=np.asarray(lrot, dtype=np.float64),
    )


def _show(v: Any, limit: int = 40) -> str:
    """``v`` as JSON, shortened for a message."""
    text = json.dumps(v)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _keyframe(k: Any, where: str) -> Keyframe:
    k = _object(k, where)
    _check_keys(k, KEYFRAME_KEYS, where)
    t = _number(k, "time_s", where)
    pl = pose = None
    if "placement" in k:
        pl = _placement(_object(k["placement"], f"{where}.placement"), f"{where}.placement")
    if "pose" in k:
        pose = _pose(_object(k["pose"], f"{where}.pose"), f"{where}.pose")
    clip = frame = None
    if "clip" in k or "frame" in k:
        clip, frame = k.get("clip"), k.get("frame")
        if not isinstance(clip, str):
            raise RequestError(f"{where}.clip", "give 'clip' (string) and 'frame', or 'pose'")
        if isinstance(frame, bool) or not isinstance(frame, int):
            raise RequestError(f"{where}.frame", "give 'clip' and 'frame' (integer), or 'pose'")
    elif pose is None:
        raise RequestError(where, "give 'clip' (string) and 'frame' (integer), or 'pose'")
    # A key with both a frame and a pose is refused by validate (one request model).
    return Keyframe(time_s=t, clip=clip, frame=frame, pose=pose, placement=pl)


def _budget(o: dict[str, Any]) -> float | None:
    """``options.budget_ms``: a number (ms) or absent/null (sized to the gap); the range is
    checked by ``validate``."""
    v = o.get("budget_ms")
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise RequestError("options.budget_ms", f"must be a number of milliseconds, got {v!r}")
    return float(v)


def _options(o: dict[str, Any]) -> SynthesisOptions:
    _check_keys(o, OPTION_KEYS, "options")
    defaults = SynthesisOptions()
    labels = _object(o.get("labels") or {}, "options.labels")
    for name, values in labels.items():
        if not isinstance(values, list):
            raise RequestError(f"options.labels[{name}]", "must be a list of label values")
    exclude = o.get("exclude_clips", [])
    if not isinstance(exclude, list):
        raise RequestError("options.exclude_clips", "must be a list of clip names")
    bypass = o.get("bypass_cache", False)
    if not isinstance(bypass, bool):
        raise RequestError("options.bypass_cache", "must be true or false")
    return SynthesisOptions(
        k=_integer(o, "k", "options", defaults.k),
        b=_integer(o, "b", "options", defaults.b),
        max_iterations=_integer(o, "max_iterations", "options", defaults.max_iterations),
        budget_ms=_budget(o),
        seed=_integer(o, "seed", "options", defaults.seed),
        labels={str(a): [str(v) for v in vs] for a, vs in labels.items()},
        exclude_clips=[str(c) for c in exclude],
        fps=None if o.get("fps") is None else _number(o, "fps", "options"),
        bypass_cache=bypass,
    )


def keyframes_from_json(data: Any) -> tuple[list[Keyframe], SynthesisOptions]:
    """Keyframes and options from the parsed keys JSON (see module doc)."""
    if not isinstance(data, dict) or not isinstance(data.get("keyframes"), list):
        raise RequestError("keyframes", "the keys file must be an object with a 'keyframes' list")
    _check_keys(data, TOP_KEYS, "")
    keys = [_keyframe(k, f"keyframes[{i}]") for i, k in enumerate(data["keyframes"])]
    options = _options(_object(data.get("options") or {}, "options"))
    return keys, options


def load_keys(path: str | os.PathLike[str]) -> tuple[list[Keyframe], SynthesisOptions]:
    """Read a keys JSON file; :class:`RequestError` names what is wrong."""
    try:
        data = json.loads(Path(path).read_text())
    except OSError as e:
        raise RequestError("keys", f"cannot read {path}: {e.strerror}") from None
    except json.JSONDecodeError as e:
        raise RequestError("keys", f"{path}: invalid JSON at line {e.lineno}: {e.msg}") from None
    return keyframes_from_json(data)


def keyframes_to_json(
    keys: list[Keyframe], options: SynthesisOptions | None = None
) -> dict[str, Any]:
    out: list[dict[str, Any]] = []
    for k in keys:
        d: dict[str, Any] = {"time_s": k.time_s}
        if k.pose is not None:
            d["pose"] = {
                "root_position_m": np.asarray(k.pose.root_position).tolist(),
                "local_rotations_wxyz": np.asarray(k.pose.local_rotations).tolist(),
            }
        else:
            d["clip"], d["frame"] = k.clip, k.frame
        if k.placement is not None:
            d["placement"] = {
                "x_m": k.placement.x_m,
                "z_m": k.placement.z_m,
                "heading_deg": float(np.degrees(k.placement.heading_rad)),
            }
        out.append(d)
    res: dict[str, Any] = {"keyframes": out}
    if options is not None:
        res["options"] = {
            "k": options.k,
            "b": options.b,
            "max_iterations": options.max_iterations,
            **({} if options.budget_ms is None else {"budget_ms": options.budget_ms}),
            "seed": options.seed,
            "labels": options.labels,
            "exclude_clips": options.exclude_clips,
        }
        if options.fps is not None:
            res["options"]["fps"] = options.fps
        if options.bypass_cache:
            res["options"]["bypass_cache"] = True
    return res


_NUMBER_LIST = re.compile(r"\[\s*(-?[0-9][^\[\]{}\"]*?)\s*\]", re.S)


def dumps_keys(data: dict[str, Any]) -> str:
    """A keys JSON document as text: indented, but every list of numbers (a position, a
    quaternion) on one line, so a pose reads as one ``[w, x, y, z]`` row per joint."""
    text = json.dumps(data, indent=2)
    return _NUMBER_LIST.sub(lambda m: "[" + ", ".join(re.split(r",\s*", m.group(1))) + "]",
                            text) + "\n"


def frames_every(num_frames: int, fps: float, every_s: float) -> list[int]:
    """Key frame indices every ``every_s`` seconds of a ``num_frames`` clip at ``fps``: frames
    ``round(i * every_s * fps)`` for i = 0, 1, ..., and always the last frame, so the keys span
    the whole clip (the one definition of "keys every N seconds").

    Raises :class:`RequestError` (field ``every``) unless ``every_s`` is a positive number."""
    if not (np.isfinite(every_s) and every_s > 0):
        raise RequestError("every", f"must be a positive number of seconds, got {every_s}")
    if num_frames < 1:
        return []
    steps = np.round(np.arange(0.0, (num_frames - 1) / fps + 1e-9, every_s) * fps).astype(int)
    return sorted({*steps.tolist(), num_frames - 1})


def keyframes_at(motion: Motion, frames: list[int]) -> list[Keyframe]:
    """Explicit-pose keys at ``frames`` of ``motion`` (time ``frame / fps`` seconds)."""
    return [
        Keyframe(
            time_s=f / motion.fps,
            pose=ExplicitPose(
                root_position=np.asarray(motion.root_positions[f], np.float64),
                local_rotations=np.asarray(motion.local_rotations[f], np.float64),
            ),
        )
        for f in frames
    ]


def keyframes_from_clip(motion: Motion, every_s: float) -> tuple[list[Keyframe], list[int]]:
    """Keys every ``every_s`` seconds of the clip, its last frame included
    (:func:`frames_every`), as explicit poses. Returns the keys and their frame indices."""
    frames = frames_every(motion.num_frames, motion.fps, every_s)
    if len(frames) < 2:
        raise RequestError(
            "every", f"{every_s} s gives fewer than 2 keys in a {motion.duration_s:.2f} s clip"
        )
    keys = keyframes_at(motion, frames)
    return keys, frames
