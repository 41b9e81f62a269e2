"""The keys JSON format (``dmg synth --keys KEYS.json``) and keys taken from a clip.

```json
{
  "options": {"k": 16, "b": 4, "max_iterations": 12, "seed": 0,
              "labels": {"content": ["walk"]}},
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
``heading_deg`` (0 = +Z, 90 = +X) or ``heading_rad``.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from dmg.motion.skeleton import Motion
from dmg.synthesis.request import ExplicitPose, Keyframe, Placement, RequestError, SynthesisOptions


def _placement(d: dict[str, Any], where: str) -> Placement:
    try:
        if "heading_deg" in d:
            heading = np.radians(float(d["heading_deg"]))
        else:
            heading = float(d.get("heading_rad", 0.0))
        return Placement(x_m=float(d["x_m"]), z_m=float(d["z_m"]), heading_rad=float(heading))
    except (KeyError, TypeError, ValueError) as e:
        raise RequestError(where, f"placement needs numbers x_m, z_m, heading_deg ({e})") from None


def keyframes_from_json(data: dict[str, Any]) -> tuple[list[Keyframe], SynthesisOptions]:
    """Keyframes and options from the parsed keys JSON (see module doc)."""
    if not isinstance(data, dict) or not isinstance(data.get("keyframes"), list):
        raise RequestError("keyframes", "the keys file must be an object with a 'keyframes' list")
    keys = []
    for i, k in enumerate(data["keyframes"]):
        where = f"keyframes[{i}]"
        if not isinstance(k, dict):
            raise RequestError(where, "must be an object")
        try:
            t = float(k["time_s"])
        except (KeyError, TypeError, ValueError):
            raise RequestError(f"{where}.time_s", "missing or not a number") from None
        pl = _placement(k["placement"], f"{where}.placement") if "placement" in k else None
        if "pose" in k:
            p = k["pose"]
            try:
                pose = ExplicitPose(
                    root_position=np.asarray(p["root_position_m"], dtype=np.float64),
                    local_rotations=np.asarray(p["local_rotations_wxyz"], dtype=np.float64),
                )
            except (KeyError, TypeError, ValueError) as e:
                raise RequestError(
                    f"{where}.pose", f"needs root_position_m and local_rotations_wxyz arrays ({e})"
                ) from None
            keys.append(Keyframe(time_s=t, pose=pose, placement=pl))
        else:
            clip = k.get("clip")
            frame = k.get("frame")
            if not isinstance(clip, str) or not isinstance(frame, int):
                raise RequestError(where, "give 'clip' (string) and 'frame' (integer), or 'pose'")
            keys.append(Keyframe(time_s=t, clip=clip, frame=frame, placement=pl))
    o = data.get("options", {}) or {}
    try:
        options = SynthesisOptions(
            k=int(o.get("k", 16)),
            b=int(o.get("b", 4)),
            max_iterations=int(o.get("max_iterations", 12)),
            seed=int(o.get("seed", 0)),
            labels={str(a): [str(v) for v in vs] for a, vs in (o.get("labels") or {}).items()},
            exclude_clips=[str(c) for c in o.get("exclude_clips", [])],
        )
    except (TypeError, ValueError, AttributeError) as e:
        raise RequestError("options", f"invalid options ({e})") from None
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
            "seed": options.seed,
            "labels": options.labels,
            "exclude_clips": options.exclude_clips,
        }
    return res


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


def keyframes_from_clip(motion: Motion, every_s: float) -> tuple[list[Keyframe], list[int]]:
    """Keys at the clip's frames 0, n, 2n, ... (n = round(every_s * fps)) up to its last frame,
    as explicit poses. Returns the keys and their frame indices."""
    if not (np.isfinite(every_s) and every_s > 0):
        raise RequestError("every", f"must be a positive number of seconds, got {every_s}")
    n = max(1, int(round(every_s * motion.fps)))
    frames = list(range(0, motion.num_frames, n))
    if len(frames) < 2:
        raise RequestError(
            "every", f"{every_s} s gives fewer than 2 keys in a {motion.duration_s:.2f} s clip"
        )
    keys = [
        Keyframe(
            time_s=f / motion.fps,
            pose=ExplicitPose(
                root_position=np.asarray(motion.root_positions[f], np.float64),
                local_rotations=np.asarray(motion.local_rotations[f], np.float64),
            ),
        )
        for f in frames
    ]
    return keys, frames
