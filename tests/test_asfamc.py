"""ASF/AMC reader: a hand-made skeleton that pins the axis/dof convention, the CMU data,
round trip through BVH, and malformed files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dmg.io import load_motion
from dmg.io.asfamc import find_asf, read_amc, read_asf
from dmg.io.bvh import read_bvh, write_bvh
from dmg.io.errors import MotionFormatError
from dmg.motion import rotations as rot

CMU_MPU = 0.0254 / 0.45  # metres per CMU ASF unit (CMU FAQ: value / 0.45 * 2.54 / 100)

# ---- hand-made skeleton ---------------------------------------------------------------------
# root -> thigh -> shin, and root -> arm (no dofs, never listed in the AMC).
# thigh points +z with axis Rz(90): its local x is world +y, so "rx 90" must turn it about
# world +y (L = C M C^-1): +z -> +x. (M alone would give -y; C^-1 M C would give -x.)
ASF = """\
# hand-made test skeleton
:version 1.10
:name TEST
:units
  mass 1.0
  length 0.45
  angle deg
:documentation
   free text, even (parentheses) and 1 2 3 numbers
:root
   order TX TY TZ RX RY RZ
   axis XYZ
   position 0 0 0
   orientation 0 0 0
:bonedata
  begin
     id 1
     name thigh
     direction 0 0 1
     length 2
     axis 0 0 90  XYZ
    dof rx rz
    limits (-180.0 180.0)
           (-180.0 180.0)
  end
  begin
     id 2
     name shin
     direction 1 0 0
     length 1
     axis 0 0 0  XYZ
    dof rx ry rz
    limits (-inf inf)
           (-inf inf)
           (-inf inf)
  end
  begin
     id 3
     name arm
     direction 0 1 0
     length 0.5
     axis 0 0 0 XYZ
  end
:hierarchy
  begin
    root thigh arm
    thigh shin
  end
"""

# Frames and the world positions (ASF units) of thigh, shin and the shin's end, by hand:
FRAMES = [
    # 1: translation only, thigh rx 90: thigh (0,0,2) about +y -> (2,0,0); shin (1,0,0) -> (0,0,-1)
    ("root 1 2 3 0 0 0", "thigh 90 0", "shin 0 0 0",
     [(1, 2, 3), (3, 2, 3), (3, 2, 2)]),
    # 2: thigh rx 90 then rz 90 (fixed axes, listed order): Rz(90) Ry(90) (0,0,2) = (0,2,0);
    #    shin ry 90 under that thigh: G = Rz(90) Ry(90) Ry(90) = Rz(90) Ry(180),
    #    (1,0,0) -> (-1,0,0) -> (0,-1,0)
    ("root 0 0 0 0 0 0", "thigh 90 90", "shin 0 90 0",
     [(0, 0, 0), (0, 2, 0), (0, 1, 0)]),
    # 3: root ry 90: thigh (0,0,2) -> (2,0,0); shin end (1,0,0) -> (0,0,-1)
    ("root 0 0 0 0 90 0", "thigh 0 0", "shin 0 0 0",
     [(0, 0, 0), (2, 0, 0), (2, 0, -1)]),
    # 4: root rx 90 then rz 90 (order line): Rz Rx (0,0,2) = Rz (0,-2,0) = (2,0,0);
    #    shin end Rz Rx (1,0,0) = (0,1,0)
    ("root 0 0 0 90 0 90", "thigh 0 0", "shin 0 0 0",
     [(0, 0, 0), (2, 0, 0), (2, 1, 0)]),
]


def _amc(frames: list[tuple[str, str, str, list]]) -> str:
    lines = ["# hand-made", ":FULLY-SPECIFIED", ":DEGREES"]
    for i, (root, thigh, shin, _) in enumerate(frames, start=1):
        lines += [str(i), root, thigh, shin]
    return "\n".join(lines) + "\n"


@pytest.fixture
def tiny(tmp_path: Path) -> tuple[Path, Path]:
    asf = tmp_path / "07.asf"
    amc = tmp_path / "07_01.amc"
    asf.write_text(ASF)
    amc.write_text(_amc(FRAMES))
    return asf, amc


def _world(motion, names):
    grot, gpos = motion.fk()
    sk = motion.skeleton
    out = [gpos[:, sk.index(n)] for n in names]
    shin = sk.index("shin")
    out.append(gpos[:, shin] + rot.rotate(grot[:, shin], sk.end_sites[shin]))
    return np.stack(out, axis=1)


def test_tiny_skeleton_rest_pose(tiny):
    asf, _ = tiny
    sk = read_asf(asf)
    assert sk.names == ("root", "thigh", "shin", "arm")
    assert list(sk.parents) == [-1, 0, 1, 0]
    # Joints sit at bone starts: thigh at the root, shin at the thigh's end.
    np.testing.assert_allclose(sk.offsets, np.array([[0, 0, 0], [0, 0, 0], [0, 0, 2], [0, 0, 0]])
                               * CMU_MPU, atol=1e-12)
    np.testing.assert_allclose(sk.end_sites[2], [CMU_MPU, 0, 0], atol=1e-12)
    np.testing.assert_allclose(sk.end_sites[3], [0, 0.5 * CMU_MPU, 0], atol=1e-12)
    assert np.all(np.isnan(sk.end_sites[:2]))


def test_tiny_axis_and_dof_convention(tiny):
    """Hand-computed world positions pin L = C M C^-1 and the fixed-axis, listed dof order."""
    _, amc = tiny
    m = read_amc(amc, dtype=np.float64)
    assert m.num_frames == len(FRAMES)
    got = _world(m, ["thigh", "shin"])
    want = np.array([f[3] for f in FRAMES], dtype=np.float64) * CMU_MPU
    np.testing.assert_allclose(got, want, atol=1e-12)
    # The bone without dofs stays at identity.
    np.testing.assert_allclose(m.local_rotations[:, 3], rot.identity((len(FRAMES),)))
    assert m.units.format == "asf/amc" and m.units.up == "Y" and m.units.angles == "deg"
    assert m.units.metres_per_unit == pytest.approx(CMU_MPU)


def test_tiny_missing_bone_keeps_identity(tiny, tmp_path):
    """A frame without a bone line (slow path) gives that bone zero dofs = identity."""
    asf, _ = tiny
    text = _amc(FRAMES[:2]) + "3\nroot 1 2 3 0 0 0\nthigh 90 0\n"
    amc = tmp_path / "gap.amc"
    amc.write_text(text)
    m = read_amc(amc, asf=asf, dtype=np.float64)
    assert m.num_frames == 3
    got = _world(m, ["thigh", "shin"])
    np.testing.assert_allclose(got[:2], np.array([f[3] for f in FRAMES[:2]]) * CMU_MPU, atol=1e-12)
    # Frame 3 is frame 1 with the shin at identity: the same as frame 1 (shin was 0 0 0 there).
    np.testing.assert_allclose(got[2], np.array(FRAMES[0][3]) * CMU_MPU, atol=1e-12)
    np.testing.assert_allclose(m.local_rotations[2, 2], [1, 0, 0, 0], atol=1e-12)


def test_tiny_radians_and_fps(tiny, tmp_path):
    asf, _ = tiny
    text = _amc(FRAMES[:1]).replace(":DEGREES", ":RADIANS")
    text = text.replace("thigh 90 0", f"thigh {np.pi / 2!r} 0")
    amc = tmp_path / "rad.amc"
    amc.write_text(text)
    m = read_amc(amc, asf=asf, dtype=np.float64, fps=30.0)
    assert m.fps == 30.0 and m.units.angles == "rad"
    np.testing.assert_allclose(_world(m, ["thigh", "shin"])[0], np.array(FRAMES[0][3]) * CMU_MPU,
                               atol=1e-12)


def test_find_asf_by_subject_prefix(tmp_path):
    (tmp_path / "07.asf").write_text(ASF)
    (tmp_path / "08.asf").write_text(ASF)
    (tmp_path / "08_02.amc").write_text(_amc(FRAMES))
    assert find_asf(tmp_path / "08_02.amc").name == "08.asf"
    m = load_motion(tmp_path / "08_02.amc")
    assert m.num_frames == len(FRAMES) and m.name == "08_02"
    (tmp_path / "09_01.amc").write_text(_amc(FRAMES))
    with pytest.raises(MotionFormatError, match="pass asf="):
        read_amc(tmp_path / "09_01.amc")


# ---- malformed input ------------------------------------------------------------------------


def _lineno(text: str, needle: str) -> int:
    return next(i for i, line in enumerate(text.splitlines(), start=1) if needle in line)


@pytest.mark.parametrize(
    ("old", "new", "needle", "match"),
    [
        ("shin 0 0 0", "shank 0 0 0", "shank", "unknown bone 'shank'"),
        ("thigh 90 0", "thigh 90 0 5", "thigh 90 0 5", "has 3 values"),
        ("thigh 90 90", "thigh 90 abc", "thigh 90 abc", "expected a number"),
        ("thigh 90 90", "thigh 90 nan", "thigh 90 nan", "not finite"),
        ("shin 0 90 0", "shin 0 inf 0", "shin 0 inf 0", "not finite"),
    ],
)
def test_malformed_amc(tiny, tmp_path, old, new, needle, match):
    asf, amc = tiny
    text = amc.read_text()
    assert old in text
    text = text.replace(old, new, 1)
    bad = tmp_path / "bad.amc"
    bad.write_text(text)
    with pytest.raises(MotionFormatError, match=match) as e:
        read_amc(bad, asf=asf)
    assert e.value.line == _lineno(text, needle)
    assert f"bad.amc:{e.value.line}:" in str(e.value)


def test_malformed_amc_data_before_frame(tiny, tmp_path):
    asf, _ = tiny
    bad = tmp_path / "bad.amc"
    bad.write_text(":DEGREES\nroot 0 0 0 0 0 0\n1\nroot 0 0 0 0 0 0\n")
    with pytest.raises(MotionFormatError, match="before 'root'") as e:
        read_amc(bad, asf=asf)
    assert e.value.line == 2


@pytest.mark.parametrize(
    ("old", "new", "needle", "match"),
    [
        ("    thigh shin", "    thigh shim", "thigh shim", "unknown bone 'shim'"),
        ("    thigh shin", "    thigh shin\n    shin thigh", "shin thigh", "second parent"),
        ("    root thigh arm", "    root thigh", None, "not connected to root"),
        ("     direction 1 0 0", "     direction 1 x 0", "direction 1 x", "expected a number"),
        ("    dof rx ry rz", "    dof rx ry rw", "dof rx ry rw", "unknown dof 'rw'"),
        ("     axis 0 0 90  XYZ", "     axis 0 0 90  XYW", "XYW", "permutation of XYZ"),
        ("  length 0.45", "  length -1", "length -1", "must be > 0"),
    ],
)
def test_malformed_asf(tmp_path, old, new, needle, match):
    assert old in ASF
    text = ASF.replace(old, new, 1)
    bad = tmp_path / "bad.asf"
    bad.write_text(text)
    with pytest.raises(MotionFormatError, match=match) as e:
        read_asf(bad)
    if needle is not None:
        assert e.value.line == _lineno(text, needle)
    else:
        assert e.value.line > 0  # points at the definition of the orphaned bone


def test_malformed_asf_missing_sections(tmp_path):
    bad = tmp_path / "bad.asf"
    bad.write_text(ASF.split(":bonedata")[0])
    with pytest.raises(MotionFormatError, match="no :bonedata"):
        read_asf(bad)
    bad.write_text(ASF.split(":hierarchy")[0])
    with pytest.raises(MotionFormatError, match="no :hierarchy"):
        read_asf(bad)
    bad.write_text(ASF.replace("     length 1\n", "", 1))
    with pytest.raises(MotionFormatError, match="'shin' needs a direction and a length"):
        read_asf(bad)


# ---- real CMU data --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def cmu_dir(shared_data: Path) -> Path:
    d = shared_data / "cmu-asfamc"
    if not d.is_dir():
        pytest.skip(f"no CMU data at {d}")
    return d


@pytest.fixture(scope="module")
def cmu_motions(cmu_dir: Path):
    files = sorted(cmu_dir.glob("0[23]/*.amc"))
    return {f.stem: read_amc(f) for f in files}


def test_cmu_all_clips_load(cmu_motions):
    assert len(cmu_motions) == 14
    assert sum(m.num_frames for m in cmu_motions.values()) == 22_897
    for m in cmu_motions.values():
        assert m.fps == 120.0
        assert m.skeleton.num_joints == 31 and m.skeleton.names[0] == "root"
        assert m.local_rotations.dtype == np.float32
        assert np.all(np.isfinite(m.local_rotations)) and np.all(np.isfinite(m.root_positions))
        assert m.units.metres_per_unit == pytest.approx(CMU_MPU)


@pytest.mark.parametrize("subject", ["02", "03"])
def test_cmu_rest_height(cmu_dir, subject):
    sk = read_asf(cmu_dir / subject / f"{subject}.asf")
    rest = sk.rest_global_positions()
    tips = rest + np.nan_to_num(sk.end_sites)  # toes and top of the head are End Sites
    height = tips[:, 1].max() - tips[:, 1].min()
    assert 1.5 < height < 1.9, height


def test_cmu_walk_stands_on_floor_and_feet_alternate(cmu_motions):
    m = cmu_motions["02_01"]  # walk
    sk = m.skeleton
    grot, g = m.fk()
    head = sk.index("head")
    top = g[:, head, 1] + rot.rotate(grot[:, head], sk.end_sites[head])[:, 1]
    feet = [sk.index(n) for n in ("lfoot", "ltoes", "rfoot", "rtoes")]
    lowest = g[:, feet, 1].min(axis=1)
    standing = np.median(top - lowest)
    assert 1.5 < standing < 1.9, standing
    # Floor near y = 0 (CMU is Y-up) and both feet reach it.
    assert -0.03 < g[..., 1].min() < 0.05
    for toe in ("ltoes", "rtoes"):
        assert g[:, sk.index(toe), 1].min() - lowest.min() < 0.03
    # Walking forward: the feet swap places along the walking direction several times.
    d = g[-1, 0] - g[0, 0]
    d[1] = 0.0
    assert np.linalg.norm(d) > 2.0  # ~3.4 m in 2.9 s
    lead = (g[:, sk.index("lfoot")] - g[:, sk.index("rfoot")]) @ (d / np.linalg.norm(d))
    assert np.count_nonzero(np.diff(np.sign(lead))) >= 4
    assert lead.max() > 0.3 and lead.min() < -0.3


def test_cmu_bone_lengths_constant(cmu_motions):
    for name in ("02_01", "03_01"):
        m = cmu_motions[name]
        g = m.global_positions().astype(np.float64)
        p = m.skeleton.parents
        lengths = np.linalg.norm(g[:, 1:] - g[:, p[1:]], axis=-1)
        np.testing.assert_allclose(lengths, np.broadcast_to(
            np.linalg.norm(m.skeleton.offsets[1:], axis=-1), lengths.shape), atol=1e-5)


def _round_trip(m, tmp_path):
    out = tmp_path / f"{m.name}.bvh"
    write_bvh(out, m)
    # BVH has no unit field: tell the reader the unit the writer used (the source unit).
    back = read_bvh(out)
    assert back.skeleton.names == m.skeleton.names
    assert back.num_frames == m.num_frames and back.fps == pytest.approx(m.fps)
    err = np.abs(back.global_positions().astype(np.float64)
                 - m.global_positions().astype(np.float64)).max()
    assert err < 1e-5, err


def test_cmu_round_trip_bvh(cmu_motions, tmp_path):
    _round_trip(cmu_motions["02_01"], tmp_path)


@pytest.mark.slow
def test_cmu_round_trip_bvh_all(cmu_motions, tmp_path):
    for m in cmu_motions.values():
        _round_trip(m, tmp_path)


def test_cmu_slow_path_matches_fast_path(cmu_dir, cmu_motions, tmp_path):
    """Deleting one bone line forces the line-by-line parser; all else must be identical,
    and CRLF line endings must not matter."""
    src = cmu_dir / "02" / "02_01.amc"
    fast = cmu_motions["02_01"]
    lines = src.read_text().splitlines()
    frame10 = lines.index("10")
    gap = next(i for i in range(frame10, len(lines)) if lines[i].startswith("rtoes "))
    amc = tmp_path / "02_01.amc"
    amc.write_text("\r\n".join(lines[:gap] + lines[gap + 1 :]) + "\r\n")
    slow = read_amc(amc, asf=cmu_dir / "02" / "02.asf")
    rtoes = fast.skeleton.index("rtoes")
    keep = np.ones(fast.local_rotations.shape[:2], dtype=bool)
    keep[9, rtoes] = False
    np.testing.assert_array_equal(slow.local_rotations[keep], fast.local_rotations[keep])
    np.testing.assert_array_equal(slow.root_positions, fast.root_positions)
    np.testing.assert_allclose(slow.local_rotations[9, rtoes], [1, 0, 0, 0], atol=1e-7)
    crlf = tmp_path / "crlf.amc"
    crlf.write_text("\r\n".join(lines) + "\r\n")
    np.testing.assert_array_equal(
        read_amc(crlf, asf=cmu_dir / "02" / "02.asf").local_rotations, fast.local_rotations
    )


def test_tiny_root_orientation_offsets_motion(tmp_path):
    """The :root orientation pre-set (Euler order ``axis``) rotates the whole motion: O M."""
    asf = tmp_path / "07.asf"
    asf.write_text(ASF.replace("orientation 0 0 0", "orientation 0 90 0"))
    amc = tmp_path / "07_01.amc"
    amc.write_text(_amc([("root 1 2 3 0 0 0", "thigh 0 0", "shin 0 0 0", []),
                         ("root 0 0 0 90 0 0", "thigh 0 0", "shin 0 0 0", [])]))
    got = _world(read_amc(amc, dtype=np.float64), ["thigh", "shin"]) / CMU_MPU
    # Frame 1: Ry(90) takes the thigh (0,0,2) to (2,0,0) and the shin end (1,0,0) to (0,0,-1);
    # the translation is not rotated.
    np.testing.assert_allclose(got[0], [(1, 2, 3), (3, 2, 3), (3, 2, 2)], atol=1e-12)
    # Frame 2: Ry(90) Rx(90): (0,0,2) -> (0,-2,0) -> (0,-2,0); (1,0,0) -> (1,0,0) -> (0,0,-1).
    np.testing.assert_allclose(got[1], [(0, 0, 0), (0, -2, 0), (0, -2, -1)], atol=1e-12)
