"""BVH reader/writer: hand-written files with hand-computed joint positions, malformed input,
units, FK against a naive per-frame 4x4 matrix FK, and read -> write -> read on real data."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation as R

from dmg.io import load_motion
from dmg.io.bvh import _motion_line, read_bvh, write_bvh
from dmg.io.errors import MotionFormatError

BANDAI1_CLIPS = 174  # shared/data/README.md: dataset 1 without its dance-long clip
BANDAI2_CLIPS = 2601  # shared/data/README.md
CMU_CLIPS = 14  # subjects 02 (10 trials) and 03 (4)

# ---- a hand-written chain ------------------------------------------------------------------
# Hips (6 channels, rotation order ZXY) -> Knee (3 channels, order YXZ) -> Foot (6 channels in
# a scrambled order, with position channels overriding the OFFSET) -> End Site.
# Units are centimetres. Foot's position channels say (0, -12, 0): its bone is 12, not 10.
CHAIN = """\
HIERARCHY
ROOT Hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT Knee
  {
    OFFSET 0 -10 0
    CHANNELS 3 Yrotation Xrotation Zrotation
    JOINT Foot
    {
      OFFSET 0 -10 0
      CHANNELS 6 Zrotation Yposition Xrotation Xposition Yrotation Zposition
      End Site
      {
        OFFSET 0 0 5
      }
    }
  }
}
MOTION
Frames: 4
Frame Time: {frame_time}
1 20 3 0 0 0   0 0 0   0 -12 0 0 0 0
0 20 0 90 0 0   0 0 0   0 -12 0 0 0 0
0 20 0 0 0 0   0 90 0   0 -12 0 0 0 0
0 20 0 0 0 0   90 90 0   0 -12 0 0 0 0
"""
# Hand-computed global positions in metres, frame by frame:
# 0: identity rotations, root at (1, 20, 3) cm.
# 1: Hips Rz(90) takes -Y to +X: the leg points along +X.
# 2: Knee Rx(90) takes -Y to -Z: the shin points along -Z.
# 3: Knee Ry(90) Rx(90) (intrinsic, channel order Y then X): -Y -> -Z -> -X.
#    (Read as Rx Ry it would give -Z: the order matters.)
CHAIN_GPOS = 0.01 * np.array(
    [
        [[1, 20, 3], [1, 10, 3], [1, -2, 3]],
        [[0, 20, 0], [10, 20, 0], [22, 20, 0]],
        [[0, 20, 0], [0, 10, 0], [0, 10, -12]],
        [[0, 20, 0], [0, 10, 0], [-12, 10, 0]],
    ],
    dtype=float,
)


def _write(tmp_path: Path, text: str, name: str = "clip.bvh", newline: str = "\n") -> Path:
    p = tmp_path / name
    p.write_bytes(text.replace("\n", newline).encode())
    return p


def _chain(frame_time: str = "0.0333333") -> str:
    return CHAIN.replace("{frame_time}", frame_time)


@pytest.fixture(scope="module")
def bandai1(shared_data) -> Path:
    d = shared_data / "bandai-namco-1" / "data"
    if not d.is_dir():
        pytest.skip(f"{d} not found")
    return d


# ---- hand-written files ----------------------------------------------------------------------


def test_chain_joint_positions_hand_computed(tmp_path):
    m = read_bvh(_write(tmp_path, _chain()), dtype=np.float64)
    assert m.skeleton.names == ("Hips", "Knee", "Foot")
    assert m.skeleton.parents.tolist() == [-1, 0, 1]
    assert m.skeleton.root == 0
    assert m.skeleton.rotation_orders == ("zxy", "yxz", "zxy")
    np.testing.assert_allclose(m.global_positions(), CHAIN_GPOS, atol=1e-9)
    # The Foot's position channels replaced its OFFSET (10 cm) with 12 cm.
    np.testing.assert_allclose(m.skeleton.offsets[2], [0, -0.12, 0], atol=1e-12)
    # End Site kept on its joint, in metres; NaN where there is none.
    np.testing.assert_allclose(m.skeleton.end_sites[2], [0, 0, 0.05])
    assert np.isnan(m.skeleton.end_sites[:2]).all()
    assert m.units.metres_per_unit == 0.01
    assert m.fps == 30.0


@pytest.mark.parametrize(
    ("frame_time", "fps"),
    [
        ("0.0333333", 30.0),
        ("3.333333e-02", 30.0),
        ("3.333333E-2", 30.0),
        (".033333333", 30.0),
        ("0.008333", 120.0),
        ("1e-1", 10.0),
        ("0.04", 25.0),
        ("0.0416667", 24.0),
    ],
)
def test_frame_time_any_float_form(tmp_path, frame_time, fps):
    m = read_bvh(_write(tmp_path, _chain(frame_time)))
    assert m.fps == pytest.approx(fps, rel=1e-9)


def test_odd_frame_rate_is_not_rounded(tmp_path):
    m = read_bvh(_write(tmp_path, _chain("0.0345")))
    assert m.fps == pytest.approx(1 / 0.0345, rel=1e-9)


@pytest.mark.parametrize("newline", ["\n", "\r\n"])
@pytest.mark.parametrize("tabs", [False, True])
def test_tabs_and_crlf(tmp_path, newline, tabs):
    text = _chain()
    if tabs:
        # Tabs for indentation and between numbers, as many exporters write them.
        text = re.sub(r"^( +)", lambda m: "\t" * (len(m.group(1)) // 2), text, flags=re.M)
        text = re.sub(r"(?<=\d) +(?=-?\d)", "\t", text)
        assert "\t" in text.split("MOTION")[1]
    m = read_bvh(_write(tmp_path, text, newline=newline), dtype=np.float64)
    np.testing.assert_allclose(m.global_positions(), CHAIN_GPOS, atol=1e-9)
    assert m.fps == 30.0


def test_position_channels_on_a_non_root_joint_animate_it(tmp_path):
    # Knee carries animated translation too; Hips stays put. The motion root is then the
    # first joint whose translation changes: the Knee.
    text = """\
HIERARCHY
ROOT Hips
{
\tOFFSET 0 100 0
\tCHANNELS 3 Zrotation Xrotation Yrotation
\tJOINT Knee
\t{
\t\tOFFSET 0 -50 0
\t\tCHANNELS 6 Xposition Yposition Zposition Xrotation Yrotation Zrotation
\t\tEnd Site
\t\t{
\t\t\tOFFSET 0 -40 0
\t\t}
\t}
}
MOTION
Frames: 2
Frame Time: 0.5
0 0 0  0 -50 0 0 0 0
0 0 0  30 -50 0 0 0 0
"""
    m = read_bvh(_write(tmp_path, text), dtype=np.float64)
    assert m.skeleton.root == 1
    g = m.global_positions()
    np.testing.assert_allclose(g[:, 0], [[0, 1, 0], [0, 1, 0]], atol=1e-12)
    np.testing.assert_allclose(g[:, 1], [[0, 0.5, 0], [0.3, 0.5, 0]], atol=1e-12)
    assert m.fps == 2.0


def test_fewer_than_three_rotation_channels(tmp_path):
    text = """\
HIERARCHY
ROOT A
{
  OFFSET 0 0 0
  CHANNELS 4 Xposition Yposition Zposition Zrotation
  JOINT B
  {
    OFFSET 100 0 0
    CHANNELS 1 Yrotation
    End Site
    {
      OFFSET 100 0 0
    }
  }
}
MOTION
Frames: 1
Frame Time: 0.1
0 0 0 90 0
"""
    m = read_bvh(_write(tmp_path, text), dtype=np.float64)
    np.testing.assert_allclose(m.global_positions()[0], [[0, 0, 0], [0, 1, 0]], atol=1e-12)


def test_write_then_read_hand_written(tmp_path):
    m = read_bvh(_write(tmp_path, _chain()), dtype=np.float64)
    out = tmp_path / "out.bvh"
    write_bvh(out, m)
    back = read_bvh(out, dtype=np.float64)
    assert back.skeleton.names == m.skeleton.names
    assert back.skeleton.rotation_orders == m.skeleton.rotation_orders
    assert back.fps == m.fps
    np.testing.assert_allclose(back.global_positions(), CHAIN_GPOS, atol=1e-6)
    np.testing.assert_allclose(back.skeleton.end_sites[2], [0, 0, 0.05], atol=1e-9)
    # The writer never leaves a half-written file or temp sibling behind.
    assert sorted(p.name for p in tmp_path.iterdir()) == ["clip.bvh", "out.bvh"]


# ---- malformed input -------------------------------------------------------------------------


def _line_of(text: str, needle: str) -> int:
    """1-based line number of the first line containing ``needle``."""
    for i, line in enumerate(text.splitlines(), start=1):
        if needle in line:
            return i
    raise AssertionError(needle)


def _expect_error(path: Path, line: int | None, *words: str) -> MotionFormatError:
    with pytest.raises(MotionFormatError) as ei:
        read_bvh(path)
    e = ei.value
    msg = str(e)
    assert e.path == str(path)
    assert str(path) in msg
    if line is not None:
        assert e.line == line, msg
        assert msg.startswith(f"{path}:{line}:"), msg
    for w in words:
        assert w.lower() in msg.lower(), msg
    return e


def test_error_unclosed_brace(tmp_path):
    text = _chain().replace("      }\n    }\n  }\n}\n", "      }\n    }\n  }\n", 1)
    _expect_error(_write(tmp_path, text), None, "unbalanced braces", "not closed")


def test_error_extra_closing_brace(tmp_path):
    text = _chain().replace("  }\n}\nMOTION", "  }\n}\n}\nMOTION")
    _expect_error(_write(tmp_path, text), _line_of(text, "MOTION") - 1, "unbalanced braces")


def test_error_data_width_differs_from_channels(tmp_path):
    # Every row one value short: 14 values, CHANNELS declare 15.
    head, body = _chain().split("Frame Time: 0.0333333\n")
    rows = [" ".join(r.split()[:-1]) for r in body.strip().splitlines()]
    text = head + "Frame Time: 0.0333333\n" + "\n".join(rows) + "\n"
    _expect_error(_write(tmp_path, text), _line_of(text, "Frame Time") + 1, "14", "15")


def test_error_one_row_of_other_width(tmp_path):
    text = _chain().replace("0 20 0 0 0 0   0 90 0", "0 20 0 0 0 0   0 90", 1)
    _expect_error(_write(tmp_path, text), _line_of(text, "0 20 0 0 0 0   0 90"), "14", "15")


def test_error_non_numeric_value(tmp_path):
    text = _chain().replace("0 20 0 90 0 0", "0 20 0 ninety 0 0", 1)
    _expect_error(_write(tmp_path, text), _line_of(text, "ninety"), "ninety")


@pytest.mark.parametrize("bad", ["nan", "NaN", "inf", "-inf"])
def test_error_non_finite_value(tmp_path, bad):
    text = _chain().replace("0 20 0 0 0 0   90 90 0", f"0 20 0 0 0 0   90 {bad} 0", 1)
    e = _expect_error(_write(tmp_path, text), _line_of(text, f"90 {bad} 0"), "finite")
    assert "column 8" in str(e)


def test_error_non_finite_offset(tmp_path):
    text = _chain().replace("OFFSET 0 -10 0", "OFFSET 0 nan 0", 1)
    _expect_error(_write(tmp_path, text), _line_of(text, "nan"), "OFFSET", "finite")


@pytest.mark.parametrize("declared", [3, 5])
def test_error_frame_count_disagrees_with_rows(tmp_path, declared):
    text = _chain().replace("Frames: 4", f"Frames: {declared}")
    _expect_error(_write(tmp_path, text), _line_of(text, "Frames:"), f"says {declared}", "4 rows")


def test_error_bad_frame_time(tmp_path):
    _expect_error(_write(tmp_path, _chain("zero")), None, "Frame Time", "zero")
    _expect_error(_write(tmp_path, _chain("0")), None, "Frame Time", "positive")


def test_error_absurd_nesting_depth(tmp_path):
    depth = 1000
    chans = "CHANNELS 3 Zrotation Xrotation Yrotation"
    lines = ["HIERARCHY", "ROOT j0", "{", "OFFSET 0 0 0", chans]
    for d in range(1, depth):
        lines += [f"JOINT j{d}", "{", "OFFSET 0 1 0", chans]
    lines += ["End Site", "{", "OFFSET 0 1 0", "}"] + ["}"] * depth
    lines += ["MOTION", "Frames: 1", "Frame Time: 0.1", " ".join(["0"] * (3 * depth))]
    text = "\n".join(lines) + "\n"
    e = _expect_error(_write(tmp_path, text), None, "nesting deeper")
    assert 0 < e.line < _line_of(text, "MOTION")


@pytest.mark.parametrize(
    ("mutate", "words"),
    [
        (lambda t: t.replace("HIERARCHY\n", ""), ("HIERARCHY",)),
        (lambda t: t.replace("MOTION\n", ""), ("MOTION",)),
        (lambda t: t.replace("Yrotation Xrotation Zrotation", "Yrotation Xrotation Wrotation"),
         ("Wrotation",)),
        (lambda t: t.replace("CHANNELS 3", "CHANNELS three"), ("three",)),
        (lambda t: t.replace("Frames: 4", "Frames: four"), ("four",)),
    ],
    ids=["no-hierarchy", "no-motion", "unknown-channel", "channel-count", "frames"],
)
def test_error_other_malformed_headers(tmp_path, mutate, words):
    _expect_error(_write(tmp_path, mutate(_chain())), None, *words)


def test_error_missing_file(tmp_path):
    _expect_error(tmp_path / "nope.bvh", None, "cannot read")


# ---- real data: units, FK -------------------------------------------------------------------


@pytest.mark.parametrize("clip", ["dataset-1_bow_normal_001", "dataset-1_call_normal_001"])
def test_bandai_units_and_standing_head_height(bandai1, clip):
    m = read_bvh(bandai1 / f"{clip}.bvh")
    assert m.units.metres_per_unit == 0.01
    assert m.units.format == "bvh" and m.units.up == "Y"
    assert m.fps == 30.0
    g = m.global_positions()
    head = g[0, m.skeleton.index("Head"), 1]
    assert 1.4 <= head <= 1.9, head
    # The feet are near the floor, not centimetres below it.
    assert abs(g[0, m.skeleton.index("Toes_L"), 1]) < 0.1


def _naive_bvh(path: Path) -> tuple[list[str], list[int], np.ndarray, list[list[str]], np.ndarray]:
    """An independent, simple BVH parse: names, parents, offsets, channels, data."""
    toks = path.read_text().split()
    names, parents, offsets, channels, stack = [], [], [], [], []
    i = 0
    while toks[i] != "MOTION":
        t = toks[i]
        if t in ("ROOT", "JOINT"):
            names.append(toks[i + 1])
            parents.append(stack[-1] if stack else -1)
            offsets.append(None)
            channels.append([])
            i += 2
        elif t == "End":
            # A placeholder entry, so the End Site's braces and OFFSET have a slot.
            names.append(None)
            parents.append(stack[-1])
            offsets.append(None)
            channels.append([])
            i += 2
        elif t == "{":
            stack.append(len(names) - 1)
            i += 1
        elif t == "}":
            stack.pop()
            i += 1
        elif t == "OFFSET":
            if names[stack[-1]] is not None:
                offsets[stack[-1]] = [float(x) for x in toks[i + 1 : i + 4]]
            i += 4
        elif t == "CHANNELS":
            n = int(toks[i + 1])
            channels[stack[-1]] = toks[i + 2 : i + 2 + n]
            i += 2 + n
        else:
            i += 1
    keep = [j for j, n in enumerate(names) if n is not None]
    remap = {j: k for k, j in enumerate(keep)}
    n_frames = int(toks[i + 2])
    data = np.array(toks[i + 6 :], dtype=float).reshape(n_frames, -1)
    return (
        [names[j] for j in keep],
        [remap.get(parents[j], -1) for j in keep],
        np.array([offsets[j] for j in keep]),
        [channels[j] for j in keep],
        data,
    )


def test_fk_equals_naive_matrix_fk_on_real_clip(bandai1):
    path = bandai1 / "dataset-1_kick_normal_001.bvh"
    names, parents, offsets, channels, data = _naive_bvh(path)
    m = read_bvh(path, dtype=np.float64)
    assert list(m.skeleton.names) == names
    F, J = data.shape[0], len(names)
    want = np.empty((F, J, 3))
    # Per frame, per joint: T = translate(offset or position channels) @ R(euler channels).
    for f in range(F):
        col = 0
        world = [None] * J
        for j in range(J):
            t = offsets[j].copy()
            axes, angles = "", []
            for c in channels[j]:
                if c.endswith("position"):
                    t["XYZ".index(c[0])] = data[f, col]
                else:
                    axes += c[0]
                    angles.append(data[f, col])
                col += 1
            local = np.eye(4)
            local[:3, :3] = R.from_euler(axes, angles, degrees=True).as_matrix()
            local[:3, 3] = t
            world[j] = local if parents[j] < 0 else world[parents[j]] @ local
            want[f, j] = world[j][:3, 3] * 0.01
    got = m.global_positions()
    # The reader keeps non-root translations as their mean (the files carry 6 channels on
    # every joint, with sub-micron noise), so the bound is the file's noise, then 1e-5 m.
    np.testing.assert_allclose(got, want, atol=1e-5)


# ---- real data: round trip ------------------------------------------------------------------


def _round_trip(src: Path, tmp_path: Path, motion=None, dtype: type = np.float32) -> float:
    """read -> write -> read; returns the largest joint position change in metres."""
    m = motion if motion is not None else load_motion(src, dtype=dtype)
    out = tmp_path / (src.stem + ".rt.bvh")
    write_bvh(out, m)
    # No unit given: the reader's guess from the skeleton's size must hold. BVH sources keep
    # their unit; other sources (ASF's 0.45 in) are written in centimetres.
    back = read_bvh(out, dtype=np.float64)
    want_unit = m.units.metres_per_unit if m.units.format == "bvh" else 0.01
    assert back.units.metres_per_unit == want_unit
    assert back.skeleton.names == m.skeleton.names
    assert back.skeleton.parents.tolist() == m.skeleton.parents.tolist()
    assert back.num_frames == m.num_frames
    assert back.fps == pytest.approx(m.fps, rel=1e-6)
    g0 = m.global_positions().astype(np.float64)
    g1 = back.global_positions()
    out.unlink()
    return float(np.abs(g1 - g0).max())


def _round_trip_all(files: list[Path], tmp_path: Path, dtype: type, expected: int) -> None:
    """Round-trip every file; ``expected`` is the dataset's known file count, so a folder that
    lost files (or a glob that matched nothing) fails instead of checking nothing."""
    assert len(files) == expected, f"{len(files)} files found, the dataset has {expected}"
    errs = {f.name: _round_trip(f, tmp_path, dtype=dtype) for f in files}
    assert len(errs) == expected  # distinct names: nothing checked twice, nothing skipped
    bad = {k: f"{v * 1e3:.4f} mm" for k, v in errs.items() if v > 1e-5}
    assert not bad, f"{len(bad)}/{len(errs)} files move joints by more than 1e-5 m: {bad}"


# Near gimbal lock (Bandai spines reach 89.87 degrees) the Euler angles the writer emits are
# ill-conditioned: float32 tracks (the reader's default) must still come back within 1e-5 m.
ROUND_TRIP_SAMPLE = [
    "dataset-1_walk_normal_001",
    "dataset-1_dance-short_normal_001",
    "dataset-1_slash_normal_002",
    "dataset-1_walk-left_sad_001",
]


@pytest.mark.parametrize("clip", ROUND_TRIP_SAMPLE)
def test_round_trip_bandai1_sample(bandai1, tmp_path, clip):
    src = bandai1 / f"{clip}.bvh"
    m = read_bvh(src)
    assert m.units.metres_per_unit == 0.01
    assert _round_trip(src, tmp_path, m) <= 1e-5


def test_round_trip_float32_near_gimbal_lock(bandai1, tmp_path):
    assert _round_trip(bandai1 / "dataset-1_walk_musical_002.bvh", tmp_path) <= 1e-5


def test_round_trip_float64_near_gimbal_lock(bandai1, tmp_path):
    src = bandai1 / "dataset-1_walk_musical_002.bvh"
    assert _round_trip(src, tmp_path, dtype=np.float64) <= 1e-5


@pytest.mark.slow  # bandai2_data unpacks the dataset-2 archive on first use
def test_round_trip_bandai2_sample(bandai2_data, tmp_path):
    assert _round_trip(bandai2_data / "dataset-2_walk_normal_001.bvh", tmp_path) <= 1e-5


@pytest.mark.slow
def test_round_trip_every_bandai1_file(bandai1, tmp_path):
    _round_trip_all(sorted(bandai1.glob("*.bvh")), tmp_path, np.float64, BANDAI1_CLIPS)


@pytest.mark.slow
def test_round_trip_every_bandai1_file_float32(bandai1, tmp_path):
    _round_trip_all(sorted(bandai1.glob("*.bvh")), tmp_path, np.float32, BANDAI1_CLIPS)


@pytest.mark.slow
@pytest.mark.parametrize("dtype", [np.float64, np.float32], ids=["float64", "float32"])
def test_round_trip_every_cmu_file(shared_data, tmp_path, dtype):
    files = sorted((shared_data / "cmu-asfamc").rglob("*.amc"))
    _round_trip_all(files, tmp_path, dtype, CMU_CLIPS)


@pytest.mark.slow
def test_round_trip_every_bandai2_file(bandai2_data, tmp_path):
    files = sorted(bandai2_data.glob("*.bvh"))
    _round_trip_all(files, tmp_path, np.float64, BANDAI2_CLIPS)


@pytest.mark.slow
def test_round_trip_every_bandai2_file_float32(bandai2_data, tmp_path):
    files = sorted(bandai2_data.glob("*.bvh"))
    _round_trip_all(files, tmp_path, np.float32, BANDAI2_CLIPS)


_MOTION_RE = re.compile(rb"^[ \t]*MOTION[ \t]*\r?$", re.MULTILINE)
_PIECES = [b"MOTION", b" ", b"\t", b"\r", b"\n", b"\r\n", b"x", b"MOTIO", b"N", b"MOTIONS",
           b"HIERARCHY\nROOT Hips\n"]


@settings(max_examples=400, deadline=None)
@given(st.lists(st.sampled_from(_PIECES), max_size=10))
def test_motion_line_found_as_the_regex_finds_it(pieces: list[bytes]) -> None:
    # The reader finds the MOTION line with bytes.find: the same line, start and end as
    # the regex that defines it, wherever "MOTION" also appears in other words or lines.
    raw = b"".join(pieces)
    m = _MOTION_RE.search(raw)
    assert _motion_line(raw) == (None if m is None else (m.start(), m.end()))
