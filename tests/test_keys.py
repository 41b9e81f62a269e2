"""The keys file (loaded through :func:`dmg.synthesis.keys.load_keys`) and keys from a clip.

Unknown keys are errors at every level, naming the field and the nearest valid key; omitted
options take :class:`SynthesisOptions`' defaults; keys every N seconds include the last frame.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from dmg.motion.skeleton import Motion, Skeleton
from dmg.synthesis import ExplicitPose, Keyframe, Placement, RequestError, SynthesisOptions
from dmg.synthesis.keys import (
    frames_every,
    keyframes_from_clip,
    keyframes_to_json,
    load_keys,
)


def _frame_key(t: float = 0.0, **extra: Any) -> dict[str, Any]:
    return {"time_s": t, "clip": "walk", "frame": 3, **extra}


def _write(tmp_path: Path, data: Any) -> Path:
    path = tmp_path / "keys.json"
    path.write_text(json.dumps(data))
    return path


def _load_error(tmp_path: Path, data: Any) -> RequestError:
    with pytest.raises(RequestError) as e:
        load_keys(_write(tmp_path, data))
    return e.value


def test_a_full_keys_file_loads(tmp_path: Path) -> None:
    data = {
        "options": {"k": 8, "b": 2, "max_iterations": 20, "seed": 5,
                    "labels": {"content": ["walk"]}, "exclude_clips": ["run"]},
        "keyframes": [
            _frame_key(0.0, placement={"x_m": 1.0, "z_m": 2.0, "heading_deg": 90}),
            {"time_s": 2.0, "pose": {"root_position_m": [0.0, 0.9, 3.0],
                                     "local_rotations_wxyz": [[1, 0, 0, 0], [1, 0, 0, 0]]},
             "placement": {"x_m": 0.0, "z_m": 0.0, "heading_rad": 0.5}},
        ],
    }
    keys, options = load_keys(_write(tmp_path, data))
    assert options == SynthesisOptions(k=8, b=2, max_iterations=20, seed=5,
                                       labels={"content": ["walk"]}, exclude_clips=["run"])
    assert keys[0].clip == "walk" and keys[0].frame == 3 and keys[0].pose is None
    assert keys[0].placement is not None
    assert (keys[0].placement.x_m, keys[0].placement.z_m) == (1.0, 2.0)
    assert keys[0].placement.heading_rad == pytest.approx(np.pi / 2)
    assert keys[1].clip is None and keys[1].pose is not None
    assert keys[1].pose.local_rotations.shape == (2, 4)
    assert keys[1].placement is not None and keys[1].placement.heading_rad == 0.5


def test_omitted_options_take_the_request_defaults(tmp_path: Path) -> None:
    _, options = load_keys(_write(tmp_path, {"keyframes": [_frame_key(0.0), _frame_key(1.0)]}))
    assert options == SynthesisOptions()


def test_keys_file_round_trips(tmp_path: Path) -> None:
    keys = [Keyframe(0.0, clip="walk", frame=3, placement=Placement(1.0, -2.0, 0.25)),
            Keyframe(1.5, pose=ExplicitPose(np.array([0.0, 0.9, 1.0]), np.eye(4)[:3]))]
    options = SynthesisOptions(k=3, seed=9, labels={"content": ["run"]})
    back, opts = load_keys(_write(tmp_path, keyframes_to_json(keys, options)))
    assert opts == options
    assert back[0].clip == "walk" and back[0].frame == 3
    assert back[0].placement is not None
    assert back[0].placement.heading_rad == pytest.approx(0.25)
    assert back[1].pose is not None
    assert np.array_equal(back[1].pose.local_rotations, np.eye(4)[:3])


@pytest.mark.parametrize(
    ("data", "field", "suggestion"),
    [
        ({"keyframes": [], "optoins": {}}, "optoins", "options"),
        ({"keyframes": [], "options": {"max_iteration": 3}}, "options.max_iteration",
         "max_iterations"),
        ({"keyframes": [], "options": {"kk": 3}}, "options.kk", "k"),
        ({"keyframes": [_frame_key(0.0), {"time_s": 1.0, "clip": "walk", "frme": 2}]},
         "keyframes[1].frme", "frame"),
        ({"keyframes": [_frame_key(0.0, placement={"x_m": 0, "z_m": 0, "heading_dg": 9})]},
         "keyframes[0].placement.heading_dg", "heading_deg"),
        ({"keyframes": [{"time_s": 0.0, "pose": {"root_position": [0, 0, 0],
                                                 "local_rotations_wxyz": [[1, 0, 0, 0]]}}]},
         "keyframes[0].pose.root_position", "root_position_m"),
    ],
)
def test_unknown_keys_are_errors_naming_the_nearest_valid_key(
    tmp_path: Path, data: dict[str, Any], field: str, suggestion: str
) -> None:
    e = _load_error(tmp_path, data)
    unknown = field.rsplit(".", 1)[-1]
    assert e.field == field
    assert e.problem == f"unknown key {unknown!r} (did you mean {suggestion!r}?)"
    assert str(e) == f"{field}: {e.problem}"


def test_unknown_key_without_a_near_one_lists_the_valid_keys(tmp_path: Path) -> None:
    e = _load_error(tmp_path, {"keyframes": [], "options": {"zzzz": 1}})
    assert e.field == "options.zzzz"
    assert "valid keys: k, b, max_iterations, budget_ms, seed, labels, exclude_clips" in e.problem


@pytest.mark.parametrize(
    ("data", "field"),
    [
        ({"keyframes": "nope"}, "keyframes"),
        ({"keyframes": [{"clip": "walk", "frame": 0}]}, "keyframes[0].time_s"),
        ({"keyframes": [_frame_key(0.0, frame=1.5)]}, "keyframes[0].frame"),
        ({"keyframes": [{"time_s": 0.0}]}, "keyframes[0]"),
        ({"keyframes": [_frame_key(0.0, placement={"x_m": "1", "z_m": 0})]},
         "keyframes[0].placement.x_m"),
        ({"keyframes": [{"time_s": 0.0, "pose": {"root_position_m": [0, 0, 0]}}]},
         "keyframes[0].pose.local_rotations_wxyz"),
        ({"keyframes": [], "options": {"k": 2.5}}, "options.k"),
        ({"keyframes": [], "options": {"labels": {"content": "walk"}}},
         "options.labels[content]"),
    ],
)
def test_malformed_values_name_the_field_as_spelled_in_the_file(
    tmp_path: Path, data: dict[str, Any], field: str
) -> None:
    assert _load_error(tmp_path, data).field == field


def test_unreadable_or_invalid_json_is_a_request_error(tmp_path: Path) -> None:
    with pytest.raises(RequestError) as e:
        load_keys(tmp_path / "missing.json")
    assert e.value.field == "keys"
    path = tmp_path / "bad.json"
    path.write_text("{")
    with pytest.raises(RequestError) as e:
        load_keys(path)
    assert e.value.field == "keys" and "invalid JSON" in e.value.problem


# --------------------------------------------------------------------------------------------
# Keys from a clip


def _clip(num_frames: int, fps: float = 30.0) -> Motion:
    skel = Skeleton(names=("hips", "spine"), parents=np.array([-1, 0], np.int32),
                    offsets=np.array([[0.0, 0.0, 0.0], [0.0, 0.1, 0.0]]))
    lrot = np.zeros((num_frames, 2, 4), np.float32)
    lrot[..., 0] = 1.0
    root = np.zeros((num_frames, 3), np.float32)
    root[:, 2] = np.arange(num_frames) * 0.01  # each frame distinct
    return Motion(skeleton=skel, local_rotations=lrot, root_positions=root, fps=fps, name="c")


def test_keys_from_a_clip_include_its_last_frame() -> None:
    clip = _clip(100)  # 0 .. 99: keys every 1 s are 0, 30, 60, 90, and the last frame, 99
    keys, frames = keyframes_from_clip(clip, 1.0)
    assert frames == [0, 30, 60, 90, 99] == frames_every(100, 30.0, 1.0)
    assert [k.time_s for k in keys] == [f / 30.0 for f in frames]
    last = keys[-1].pose
    assert last is not None
    assert np.array_equal(last.root_position, clip.root_positions[99])


def test_keys_from_a_clip_on_the_grid_do_not_repeat_the_last_frame() -> None:
    _, frames = keyframes_from_clip(_clip(91), 1.0)
    assert frames == [0, 30, 60, 90]


@pytest.mark.parametrize("every", [0.0, -1.0, float("nan")])
def test_keys_from_a_clip_refuse_a_bad_interval(every: float) -> None:
    with pytest.raises(RequestError) as e:
        keyframes_from_clip(_clip(100), every)
    assert e.value.field == "every"


def test_keys_from_a_one_frame_clip_are_refused() -> None:
    with pytest.raises(RequestError) as e:
        keyframes_from_clip(_clip(1), 1.0)
    assert e.value.field == "every"
