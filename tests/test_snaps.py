"""Snaps: the metric (dmg.motion.snaps, dmg.index.reference) on real mocap with defects put
in by hand, and the synthesis causes it found (knee IK at full reach, splices)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dmg.index import Database, reference
from dmg.io import load_motion
from dmg.motion import rotations as rot
from dmg.motion import snaps
from dmg.motion.skeleton import Motion

WALKS = ("active_001", "angry_002", "childish_001", "happy_001", "proud_001", "sad_001",
         "old_001", "tired_001")
HELD = "normal_001"


@pytest.fixture(scope="module")
def walks(shared_data: Path) -> tuple[list[Motion], Motion]:
    data = shared_data / "bandai-namco-1" / "data"
    refs = [load_motion(data / f"dataset-1_walk_{w}.bvh") for w in WALKS]
    return refs, load_motion(data / f"dataset-1_walk_{HELD}.bvh")


@pytest.fixture(scope="module")
def walk_thresholds(walks: tuple[list[Motion], Motion]) -> np.ndarray:
    refs, _ = walks
    return snaps.joint_thresholds((m.global_positions(), m.fps) for m in refs)


def _knee_snap(m: Motion, t: int, knee: int) -> np.ndarray:
    """Global positions of ``m`` with the knee at frame ``t`` straightened (rest rotation)
    for that one frame: bent to straight and back, as the IK did at full reach."""
    lrot = np.asarray(m.local_rotations, np.float64).copy()
    lrot[t, knee] = [1.0, 0.0, 0.0, 0.0]
    _, g = rot.fk(lrot, m.skeleton.local_positions(m.root_positions), m.skeleton.parents)
    return g


def test_accelerations_of_a_parabola_at_any_rate() -> None:
    # x = 0.5 a t^2 has acceleration a everywhere, at 24, 30 and 120 fps alike.
    for fps in (24.0, 30.0, 120.0):
        t = np.arange(int(2 * fps)) / fps
        g = np.zeros((t.size, 2, 3))
        g[:, 1, 0] = 0.5 * 7.0 * t**2
        acc = snaps.joint_accelerations(g, fps)
        s = snaps.stride(fps)
        assert s == (4 if fps == 120 else 1)
        np.testing.assert_allclose(acc[s:-s, 1], 7.0, rtol=1e-9)
        assert np.all(acc[:s] == 0) and np.all(acc[-s:] == 0) and np.all(acc[:, 0] == 0)


def test_real_walk_has_no_snaps(walks, walk_thresholds) -> None:  # type: ignore[no-untyped-def]
    _, held = walks
    found = snaps.find_snaps(held.global_positions(), held.fps, walk_thresholds)
    assert found.count == 0, found


def test_one_frame_knee_snap_is_found(walks, walk_thresholds) -> None:  # type: ignore[no-untyped-def]
    _, held = walks
    names = list(held.skeleton.names)
    knee, foot = names.index("LowerLeg_R"), names.index("Foot_R")
    # A frame where the right knee is well bent (swing): the foot then jumps furthest.
    lrot = np.asarray(held.local_rotations, np.float64)
    bend = 2 * np.arccos(np.clip(np.abs(lrot[:, knee, 0]), 0, 1))
    t = int(np.argmax(bend[10:-10])) + 10
    assert np.degrees(bend[t]) > 30
    found = snaps.find_snaps(_knee_snap(held, t, knee), held.fps, walk_thresholds)
    assert t in found.frames
    assert set(found.frames.tolist()) <= {t - 1, t, t + 1}
    assert names[found.worst_joint] in ("Foot_R", "Toes_R")
    assert found.joints[found.frames == t][0] in (foot, foot + 1)


def test_root_jump_at_a_splice_is_found(walks, walk_thresholds) -> None:  # type: ignore[no-untyped-def]
    _, held = walks
    g = held.global_positions().astype(np.float64)
    t = held.num_frames // 2
    # The body (Hips and below; joint_Root above them stays) moves 3 cm between t-1 and t.
    g[t:, 1:] += np.array([0.03, 0.0, 0.0])
    found = snaps.find_snaps(g, held.fps, walk_thresholds)
    assert found.count >= 1 and set(found.frames.tolist()) <= {t - 1, t}
    assert held.skeleton.names[found.worst_joint] in ("Hips", "Spine", "Chest")
    # 1 cm (9 m/s^2 at 30 fps) is not: walking's hips reach ~20 m/s^2 (1.5 x p99.9).
    g2 = held.global_positions().astype(np.float64)
    g2[t:, 1:] += np.array([0.01, 0.0, 0.0])
    assert snaps.find_snaps(g2, held.fps, walk_thresholds).count == 0


def test_rate_does_not_change_the_verdict(walks, walk_thresholds) -> None:  # type: ignore[no-untyped-def]
    # The held-out walk resampled to 120 fps is judged against 30 fps references: still no
    # snap; a 3 cm jump in it still is one.
    _, held = walks
    g = held.global_positions().astype(np.float64)
    src = np.linspace(0, g.shape[0] - 1, 4 * (g.shape[0] - 1) + 1)
    i0 = np.minimum(np.floor(src).astype(int), g.shape[0] - 2)
    w = (src - i0)[:, None, None]
    g120 = (1 - w) * g[i0] + w * g[i0 + 1]
    assert snaps.find_snaps(g120, 120.0, walk_thresholds).count == 0
    g120[200:, 1:] += np.array([0.0, 0.0, 0.03])
    assert snaps.find_snaps(g120, 120.0, walk_thresholds).count >= 1


def test_thresholds_validate_their_input() -> None:
    with pytest.raises(ValueError, match="no reference motion"):
        snaps.joint_thresholds([(np.zeros((2, 3, 3)), 30.0)])
    with pytest.raises(ValueError, match="fps"):
        snaps.joint_accelerations(np.zeros((5, 3, 3)), 0.0)
    with pytest.raises(ValueError, match="shape"):
        snaps.find_snaps(np.zeros((5, 3, 3)), 30.0, np.ones(4))
    # A joint real motion never moves gets the floor, not 0 (float noise is no snap).
    thr = snaps.joint_thresholds([(np.zeros((10, 2, 3)), 30.0)])
    np.testing.assert_array_equal(thr, snaps.MIN_THRESHOLD_M_S2)


def test_database_thresholds_are_per_label_and_cached(db: Database) -> None:
    walk = reference.label_thresholds(db, "walk")
    run = reference.label_thresholds(db, "run")
    assert walk.shape == run.shape == (db.num_joints,)
    foot = db.roles.left_foot
    assert run[foot] > 1.5 * walk[foot]  # running's feet accelerate much harder
    assert reference.label_thresholds(db, "walk") is walk  # cached
    assert not walk.flags.writeable
    # A walk clip of the index is real walking: no snap against walking's thresholds.
    c = next(i for i, lab in enumerate(db.clip_labels) if lab.get("content") == "walk")
    m = db.clip_motion(c)
    assert snaps.find_snaps(m.global_positions(), db.fps, walk).count == 0
    both = reference.clip_thresholds(db, [c, next(
        i for i, lab in enumerate(db.clip_labels) if lab.get("content") == "run")])
    np.testing.assert_array_equal(both, np.maximum(walk, run))
    np.testing.assert_array_equal(reference.clip_thresholds(db, []),
                                  reference.label_thresholds(db, None))
