"""Snaps: the metric (dmg.motion.snaps, dmg.index.reference) on real mocap with defects put
in by hand, and the synthesis causes it found (knee IK at full reach, splices)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dmg.evaluation import protocol as ev
from dmg.index import Database, reference
from dmg.io import load_motion
from dmg.motion import rotations as rot
from dmg.motion import snaps
from dmg.motion.skeleton import Motion
from dmg.synthesis import Keyframe, SynthesisOptions, concatenate, synthesize
from dmg.synthesis.blend import Piece, blend_connection, meet_key_velocities, splice_forward
from dmg.synthesis.keys import load_keys
from dmg.synthesis.refine import (
    RAMP_FRAMES,
    SOFT_REACH_FRACTION,
    _fade,
    clean_foot_skate,
    fade_frames,
    two_bone_ik,
)
from dmg.synthesis.request import ExplicitPose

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



def test_prepare_measures_every_label_at_load(small_index: Path) -> None:
    db = Database.load(small_index)  # a fresh object: nothing cached for it yet
    reference.prepare(db)
    cached = reference._cache[db]
    assert set(db.label_values()["content"]) | {None} <= set(cached)
    assert reference.label_thresholds(db, "walk") is cached["walk"]  # the first pair pays 0


def test_small_ground_truth_is_topped_up_from_the_index(db: Database, shared_data: Path
                                                        ) -> None:
    # dmg eval's real motion of a label is its held-out ground truth; one clip of 200-odd
    # frames is far too few for a 99.9th percentile (it rests on no frame at all), so it is
    # topped up to MIN_REFERENCE_FRAMES with the index's clips of the same label.
    path = shared_data / "bandai-namco-1" / "data" / "dataset-1_walk_normal_001.bvh"
    chosen = [(path, {"content": "walk"})]
    alone = ev.snap_thresholds(chosen)["walk"]
    pooled = ev.snap_thresholds(chosen, db=db)["walk"]
    m = load_motion(path)
    s = snaps.stride(m.fps)
    gt = snaps.joint_accelerations(m.global_positions(), m.fps)[s:-s]
    short = reference.MIN_REFERENCE_FRAMES - gt.shape[0]
    top = reference.label_accelerations(db, "walk", short)
    assert 0 < top.shape[0] <= short
    np.testing.assert_allclose(
        pooled, snaps.thresholds_from_accelerations(np.concatenate([gt, top])), rtol=1e-6)
    np.testing.assert_array_equal(alone, snaps.thresholds_from_accelerations(gt))
    assert not np.array_equal(alone, pooled)
    # A label the index lacks, or a ground truth of another skeleton, stays alone.
    other = ev.snap_thresholds([(path, {"content": "no-such-label"})], db=db)["no-such-label"]
    np.testing.assert_array_equal(other, alone)


# --------------------------------------------------------------------------------------------
# Causes: the knee IK at full reach, pins, splices; and the result on the README's example


def _leg_chain(m: Motion, frames: np.ndarray) -> dict[str, np.ndarray]:
    skel = m.skeleton
    names = list(skel.names)
    hip, knee, ankle = (names.index(n) for n in ("UpperLeg_L", "LowerLeg_L", "Foot_L"))
    lrot = np.asarray(m.local_rotations, np.float64)[frames]
    grot, gpos = rot.fk(lrot, skel.local_positions(np.asarray(m.root_positions)[frames]),
                        skel.parents)
    return {"lrot": lrot, "grot": grot, "gpos": gpos, "hip": hip, "knee": knee,
            "ankle": ankle, "parent": int(skel.parents[hip])}


def _knee_angles(c: dict[str, np.ndarray], hip_l: np.ndarray, knee_l: np.ndarray,
                 m: Motion, frames: np.ndarray) -> np.ndarray:
    lrot = c["lrot"].copy()
    lrot[:, c["hip"]], lrot[:, c["knee"]] = hip_l, knee_l
    _, g = rot.fk(lrot, m.skeleton.local_positions(np.asarray(m.root_positions)[frames]),
                  m.skeleton.parents)
    u = g[:, c["hip"]] - g[:, c["knee"]]
    v = g[:, c["ankle"]] - g[:, c["knee"]]
    cos = np.sum(u * v, -1) / np.linalg.norm(u, axis=-1) / np.linalg.norm(v, axis=-1)
    return np.degrees(np.arccos(np.clip(cos, -1, 1)))


def test_long_reach_does_not_straighten_the_knee_in_one_frame(walks) -> None:  # type: ignore[no-untyped-def]
    # A planted foot the body walks away from: the ankle's target recedes from the hip at
    # 5 mm per frame from 96% to 104% of the leg's length (beyond reach). The exact two-bone
    # solution straightens the knee ~14 degrees in the frame the target leaves its reach; the
    # soft reach spreads it over frames.
    _, m = walks
    frames = np.full(17, 40)
    c = _leg_chain(m, frames)
    a = c["gpos"][:, c["hip"]]
    full = float(np.linalg.norm(m.skeleton.offsets[c["knee"]])
                 + np.linalg.norm(m.skeleton.offsets[c["ankle"]]))
    direction = c["gpos"][0, c["ankle"]] - a[0]
    direction /= np.linalg.norm(direction)
    reach = full * 0.96 + 0.005 * np.arange(frames.size)
    target = a + reach[:, None] * direction
    hip_l, knee_l = two_bone_ik(c["grot"][:, c["parent"]], a, c["gpos"][:, c["knee"]],
                                c["gpos"][:, c["ankle"]], target, c["lrot"][:, c["hip"]],
                                c["lrot"][:, c["knee"]])
    knee = _knee_angles(c, hip_l, knee_l, m, frames)
    assert knee[0] < 170 and knee[-1] > 176  # bent at the start, (nearly) straight at the end
    assert np.max(np.abs(np.diff(knee))) < 8.0, np.round(np.diff(knee), 1)
    # Reachable targets are still reached (the softening starts just short of full reach).
    lr = c["lrot"].copy()
    lr[:, c["hip"]], lr[:, c["knee"]] = hip_l, knee_l
    _, reached = rot.fk(lr, m.skeleton.local_positions(np.asarray(m.root_positions)[frames]),
                        m.skeleton.parents)
    ok = reach < (1 - 2 * SOFT_REACH_FRACTION) * full
    err = np.linalg.norm(reached[:, c["ankle"]] - target, axis=-1)
    assert ok.sum() >= 3 and err[ok].max() < 1e-3


def test_ik_keeps_a_straight_standing_leg_steady(walks) -> None:  # type: ignore[no-untyped-def]
    # A nearly straight leg whose ankle target moves 1 mm per frame: the knee must not swing
    # from side to side (the per-frame bend plane of a straight leg is noise).
    _, m = walks
    lrot = np.asarray(m.local_rotations, np.float64)
    names = list(m.skeleton.names)
    knee_j = names.index("LowerLeg_L")
    bend = 2 * np.degrees(np.arccos(np.clip(np.abs(lrot[:, knee_j, 0]), 0, 1)))
    f = int(np.argmin(bend))
    frames = np.full(20, f)
    c = _leg_chain(m, frames)
    target = c["gpos"][:, c["ankle"]] + np.arange(20)[:, None] * np.array([0.001, 0.0005, 0.0])
    hip_l, knee_l = two_bone_ik(c["grot"][:, c["parent"]], c["gpos"][:, c["hip"]],
                                c["gpos"][:, c["knee"]], c["gpos"][:, c["ankle"]], target,
                                c["lrot"][:, c["hip"]], c["lrot"][:, c["knee"]])
    lr = c["lrot"].copy()
    lr[:, c["hip"]], lr[:, c["knee"]] = hip_l, knee_l
    _, g = rot.fk(lr, m.skeleton.local_positions(np.asarray(m.root_positions)[frames]),
                  m.skeleton.parents)
    acc = snaps.joint_accelerations(g, m.fps)[:, c["knee"]]
    assert acc.max() < 2.0, acc.round(2)  # m/s^2; a swinging knee shows tens


def test_a_target_on_its_ankle_changes_nothing_short_of_full_reach(walks) -> None:  # type: ignore[no-untyped-def]
    # Frames whose leg is short of the soft zone keep their pose; a straight leg bends a
    # little (the soft reach never quite arrives), its ankle staying within s / e of place.
    _, m = walks
    frames = np.arange(20, 140)
    c = _leg_chain(m, frames)
    a, k, t = c["gpos"][:, c["hip"]], c["gpos"][:, c["knee"]], c["gpos"][:, c["ankle"]]
    hip_l, knee_l = two_bone_ik(c["grot"][:, c["parent"]], a, k, t, t,
                                c["lrot"][:, c["hip"]], c["lrot"][:, c["knee"]])
    full = float(np.linalg.norm(m.skeleton.offsets[c["knee"]])
                 + np.linalg.norm(m.skeleton.offsets[c["ankle"]]))
    short = np.linalg.norm(t - a, axis=-1) < (1 - 2 * SOFT_REACH_FRACTION) * full
    assert 10 < short.sum() < frames.size  # both kinds of frame are in the walk
    for new, old in ((hip_l, c["lrot"][:, c["hip"]]), (knee_l, c["lrot"][:, c["knee"]])):
        # The clip's rotations are float32 (their norms are 1 within ~2e-7), so "unchanged" is
        # to float32 precision; a real bend of the leg moves the dot product by > 1e-4.
        np.testing.assert_allclose(np.abs(np.sum(new * old, -1))[short], 1, atol=1e-6)
    lr = c["lrot"].copy()
    lr[:, c["hip"]], lr[:, c["knee"]] = hip_l, knee_l
    _, g = rot.fk(lr, m.skeleton.local_positions(np.asarray(m.root_positions)[frames]),
                  m.skeleton.parents)
    assert np.linalg.norm(g[:, c["ankle"]] - t, axis=-1).max() < SOFT_REACH_FRACTION * full / 2


def test_pin_fade_is_as_long_as_the_offset_needs() -> None:
    assert fade_frames(0.0, 30.0) == RAMP_FRAMES
    assert fade_frames(0.10, 30.0) > 2 * RAMP_FRAMES  # 10 cm: ~0.35 s
    assert fade_frames(0.10, 120.0) == pytest.approx(4 * fade_frames(0.10, 30.0), abs=4)
    # Between two runs the faded offsets never exceed the larger of the two.
    off = np.zeros((30, 3))
    mask = np.zeros(30, bool)
    mask[:10] = mask[14:] = True
    off[:10, 0] = 0.1
    off[14:, 0] = 0.1
    out = _fade(off, mask, 30.0)
    assert out[:, 0].max() <= 0.1 + 1e-12 and np.all(out[10:14, 0] > 0.05)


def test_a_pin_lets_go_without_a_velocity_step() -> None:
    # Inside the run the pin holds the foot while the path's foot moves on (the offset grows
    # 2 cm per frame); where the run ends the offset carries that step on and decays, so the
    # foot leaves the pin accelerating from rest instead of taking the path's speed at once.
    off = np.zeros((40, 3))
    mask = np.zeros(40, bool)
    mask[:12] = True
    off[:12, 0] = -0.02 * np.arange(12)
    out = _fade(off, mask, 30.0)
    step = np.diff(out[:, 0])
    assert abs(step[11] - step[10]) < 0.005  # was a 2 cm/frame step (the fade starts flat)
    # The foot then comes to its path's speed over frames: no velocity change as large as
    # the one-frame step the release used to be.
    assert np.max(np.abs(np.diff(step[10:]))) < 0.8 * 0.02
    assert abs(out[-1, 0]) < 1e-3 and np.all(np.abs(out[12:, 0]) < 0.3)
    np.testing.assert_array_equal(out[:12], off[:12])  # the run itself stays pinned


def test_a_straight_standing_leg_stays_still_through_a_key(db: Database, walks) -> None:  # type: ignore[no-untyped-def]
    # A pose held still, both feet in contact, a key in the middle: every pin target is its
    # own ankle, so nothing needs correcting. Its left leg is straight, as a standing leg is
    # in the data: lowering the root by millimetres (a target "beyond 99.5% of the leg") or
    # the soft reach bends such a knee by degrees, while the key keeps its pose: a one-frame
    # straight knee, a snap of ~45 m/s^2 at every key of standing clips.
    _, m = walks
    skel, roles = m.skeleton, db.roles
    g = m.global_positions()
    hip, knee, ankle = roles.left_upleg, roles.left_knee, roles.left_foot
    full = np.linalg.norm(skel.offsets[knee]) + np.linalg.norm(skel.offsets[ankle])
    f = int(np.argmax(np.linalg.norm(g[:, ankle] - g[:, hip], axis=-1)))
    assert np.linalg.norm(g[f, ankle] - g[f, hip]) > 0.999 * full
    n = 61
    lrot = np.repeat(np.asarray(m.local_rotations[f : f + 1], np.float64), n, axis=0)
    root = np.repeat(np.asarray(m.root_positions[f : f + 1], np.float64), n, axis=0)
    out_rot, out_root = clean_foot_skate(skel, roles, lrot, root, np.ones((n, 4), bool),
                                         [0, 30, 60], m.fps)
    np.testing.assert_allclose(out_root, root, atol=1e-9)  # no drop: nothing out of reach
    _, g_out = rot.fk(out_rot, skel.local_positions(out_root), skel.parents)
    acc = snaps.joint_accelerations(g_out, m.fps)
    # Away from keys the soft reach may still bend the straight knee a little; it comes in
    # over the key ramps, a few m/s^2, not a one-frame jump.
    assert acc[:, knee].max() < 8.0, acc[25:36, knee].round(1)
    np.testing.assert_allclose(g_out[:, ankle], g[[f] * n, ankle], atol=SOFT_REACH_FRACTION * full)


@pytest.fixture(scope="module")
def example_index(shared_data: Path) -> Database:
    """The clips examples/keys.json keys on, and a few more dataset-1 walks to search."""
    data = shared_data / "bandai-namco-1" / "data"
    styles = ("normal_001", "happy_001", "sad_001", "normal_002", "happy_002", "sad_002",
              "proud_001", "tired_001", "active_001", "old_001")
    return Database.build([data / f"dataset-1_walk_{s}.bvh" for s in styles], progress=False)


def _example(db: Database) -> list:  # type: ignore[type-arg]
    keys, opts = load_keys(Path(__file__).resolve().parents[1] / "examples" / "keys.json")
    return list(synthesize(db, keys, opts))


def test_examples_keys_snaps_are_counted_and_few(example_index: Database) -> None:
    # The README's example, on an index of dataset-1 walks (the full dataset-1 index is
    # bench/snaps.py's). The per-pair counts add up to what the metric finds on the whole
    # output, and stay below what the engine gave before the fixes (8 frames up to 2.1x).
    db = example_index
    segs = _example(db)
    assert all(s.connected for s in segs)
    out = concatenate(segs)
    used = sorted({db.clip_index(c) for s in segs for c in s.diagnostics.clips_used})
    whole = snaps.find_snaps(out.global_positions(), db.fps, reference.clip_thresholds(db, used))
    per_pair = [f for s in segs for f in s.diagnostics.snap_at]
    # Per pair, thresholds are those of that pair's clips (a subset of all used): never fewer.
    assert set(whole.frames.tolist()) <= set(per_pair)
    # (6 frames since pairs no longer take their entry velocity from the previous pair.)
    assert len(per_pair) < 8 and max(s.diagnostics.snap_ratio for s in segs) < 2.5


def test_examples_keys_have_no_snaps(example_index: Database) -> None:
    segs = _example(example_index)
    assert not [s.diagnostics.snap_at for s in segs if s.diagnostics.snap_frames]


# --------------------------------------------------------------------------------------------
# Velocity at shared keys: each key's own, met by both pairs, pairs still independent


def test_a_pair_leaves_and_reaches_its_keys_with_the_given_steps() -> None:
    rng = np.random.default_rng(4)
    n, joints = 40, 5
    w = np.cumsum(rng.normal(0.0, 0.02, (n + 1, joints, 3)), axis=0)
    lrot = rot.from_scaled_angle_axis(w)
    root = np.cumsum(rng.normal(0.0, 0.01, (n + 1, 3)), axis=0)
    v_a = (rng.normal(0.0, 0.02, (joints, 3)), np.array([0.03, 0.0, -0.01]))
    v_b = (rng.normal(0.0, 0.02, (joints, 3)), np.array([-0.02, 0.001, 0.02]))
    out_rot, out_root = meet_key_velocities(lrot, root, v_a, v_b)
    # Keys exact; the steps next to them are the wanted ones (root exactly, rotations to
    # second order in the step size); the middle is untouched.
    assert np.array_equal(out_rot[[0, -1]], lrot[[0, -1]])
    assert np.array_equal(out_root[[0, -1]], root[[0, -1]])
    np.testing.assert_allclose(out_root[1] - out_root[0], v_a[1], atol=1e-12)
    np.testing.assert_allclose(out_root[-1] - out_root[-2], v_b[1], atol=1e-12)
    step_a = rot.to_scaled_angle_axis(rot.abs_w(rot.mul(out_rot[1], rot.conj(out_rot[0]))))
    step_b = rot.to_scaled_angle_axis(rot.abs_w(rot.mul(out_rot[-1], rot.conj(out_rot[-2]))))
    np.testing.assert_allclose(step_a, v_a[0], atol=2e-3)
    np.testing.assert_allclose(step_b, v_b[0], atol=2e-3)
    assert np.array_equal(out_root[12:-12], root[12:-12])
    # None leaves an end as it is.
    same_rot, same_root = meet_key_velocities(lrot, root, None, None)
    assert np.array_equal(same_rot, lrot) and np.array_equal(same_root, root)


def _posed_keys(walk: Motion, n: int) -> list[Keyframe]:
    """``n`` explicit-pose keys 1 s apart from a walk that is not in the index."""
    step = round(float(walk.fps))
    return [Keyframe(time_s=float(i), pose=ExplicitPose(
        np.asarray(walk.root_positions[i * step], np.float64),
        np.asarray(walk.local_rotations[i * step], np.float64))) for i in range(n)]


def test_posed_keys_pairs_are_independent_and_meet_at_keys(db: Database, walks) -> None:  # type: ignore[no-untyped-def]
    _, held = walks
    keys = _posed_keys(held, 4)
    opts = SynthesisOptions(seed=2)
    full = list(synthesize(db, keys, opts))
    part = list(synthesize(db, keys, opts, pairs={1}))
    assert [s.pair_index for s in part] == [1]
    ref = full[1]
    assert part[0].start_frame == ref.start_frame
    assert np.array_equal(part[0].motion.local_rotations, ref.motion.local_rotations)
    assert np.array_equal(part[0].motion.root_positions, ref.motion.root_positions)
    # At each shared key the root arrives and leaves with the same horizontal step (the key's
    # own; the foot clean-up may still lower the hips a little after it).
    m = concatenate(full)
    root = np.asarray(m.root_positions, np.float64)
    for s in full[1:]:
        k = s.start_frame - 1
        step_in, step_out = root[k] - root[k - 1], root[k + 1] - root[k]
        assert np.abs((step_out - step_in)[[0, 2]]).max() < 1e-6, (k, step_in, step_out)


# --------------------------------------------------------------------------------------------
# Transition blending: a splice or a connection turns the velocity over frames, not in one


def _walking_piece(start: float, step: float, n: int, follow: int, joints: int = 3) -> Piece:
    """A piece whose root moves ``step`` m per frame along x from ``start`` (its anchor one
    step before), with ``follow`` frames of its own continuation."""
    x = start + step * np.arange(-1, n + follow)
    root = np.stack([x, np.zeros_like(x), np.zeros_like(x)], axis=1)
    lrot = np.tile(np.array([1.0, 0.0, 0.0, 0.0]), (root.shape[0], joints, 1))
    return Piece(lrot=lrot[1 : n + 1], root=root[1 : n + 1], contacts=np.zeros((n, 4), bool),
                 frames=np.arange(n), anchor_lrot=lrot[0], anchor_root=root[0],
                 follow_lrot=lrot[n + 1 :], follow_root=root[n + 1 :])


def test_a_splice_turns_the_velocity_over_frames() -> None:
    # A walk at 2 cm/frame spliced onto a run at 6 cm/frame (matched on pose: the run's
    # anchor is where the walk ends). Without transition blending the root's speed steps by
    # 4 cm/frame in one frame (36 m/s^2 at 30 fps); blended from the walk's own
    # continuation it turns over TRANSITION_FRAMES (the two paths part linearly, so the
    # fade peaks at about a third of the step).
    lrot0, root0 = np.tile(np.array([1.0, 0.0, 0.0, 0.0]), (3, 1)), np.zeros(3)
    for follow, limit in ((0, None), (10, 0.016)):  # < 40% of the 4 cm step
        walk = _walking_piece(0.02, 0.02, 20, follow)
        run = _walking_piece(0.40 + 0.06, 0.06, 20, 0)  # its anchor where the walk ends
        splice_forward([walk, run], lrot0, root0)
        x = np.concatenate([[0.0], walk.root[:, 0], run.root[:, 0]])
        jump = np.abs(np.diff(x, 2)).max()
        if limit is None:
            assert jump > 0.035  # the one-frame step
        else:
            assert jump < limit, jump
        np.testing.assert_allclose(np.diff(x)[-5:], 0.06, atol=1e-9)  # then the run's pace
        np.testing.assert_allclose(np.diff(x)[:15], 0.02, atol=1e-9)  # the walk untouched


def test_a_connection_fades_over_both_sides_continuations() -> None:
    # The trees meet in a 1-frame window between a walk (out side) and a run (in side): the
    # cross-fade also takes CONNECT_EXTRA_FRAMES of each side's own continuation.
    o = _walking_piece(0.0, 0.02, 20, 5)
    x_in = 0.02 * 19 + 0.06 * np.arange(-5, 21)
    i_root = np.stack([x_in, np.zeros_like(x_in), np.zeros_like(x_in)], axis=1)
    i_lrot = np.tile(np.array([1.0, 0.0, 0.0, 0.0]), (x_in.size, 3, 1))
    i = Piece(lrot=i_lrot[5:], root=i_root[5:], contacts=np.zeros((21, 4), bool),
              frames=np.arange(21))
    hard = blend_connection(o, i, 1)[1][:, 0]
    soft = blend_connection(o, i, 1, (o.follow_lrot, o.follow_root),
                            (i_lrot[:5], i_root[:5]))[1][:, 0]
    assert hard.shape == soft.shape == (40,)
    assert np.abs(np.diff(soft, 2)).max() < 0.6 * np.abs(np.diff(hard, 2)).max()
    np.testing.assert_array_equal(soft[:15], hard[:15])  # far from the window: unchanged
    np.testing.assert_array_equal(soft[-15:], hard[-15:])


def test_a_planted_foot_keeps_its_keys_toe_path_through_a_splice_dip(db: Database, walks) -> None:  # type: ignore[no-untyped-def]
    # A held standing pose, both feet in contact, keys at 0 and 60. Right after key 0 the
    # right leg dips and the foot pitches for a few frames (what a splice's decaying local
    # offsets do where they no longer cancel in world space): the ankle sinks and the toe
    # swings about it. The clean-up lifts the sunk ankle back and turns the foot so that the
    # toe stays on the key's toe path, with no snap there; keys stay bit for bit.
    _, m = walks
    skel, roles = m.skeleton, db.roles
    names = list(skel.names)
    hip, foot, toe = roles.right_upleg, roles.right_foot, roles.right_toe
    assert skel.parents[toe] == foot and names[toe] == "Toes_R"
    n = 61
    f = 10
    lrot = np.repeat(np.asarray(m.local_rotations[f : f + 1], np.float64), n, axis=0)
    root = np.repeat(np.asarray(m.root_positions[f : f + 1], np.float64), n, axis=0)
    t = np.arange(n, dtype=np.float64)
    dip = np.where(t <= 10, np.sin(np.pi * t / 10.0), 0.0)  # 0 at the key, peak at frame 5
    x = np.array([1.0, 0.0, 0.0])
    lrot[:, hip] = rot.mul(rot.from_axis_angle(x, 0.05 * dip), lrot[:, hip])
    lrot[:, foot] = rot.mul(rot.from_axis_angle(x, -0.15 * dip), lrot[:, foot])
    _, g_in = rot.fk(lrot, skel.local_positions(root), skel.parents)
    key_toe, key_ankle = g_in[0, toe], g_in[0, foot]
    assert np.linalg.norm(g_in[5, toe] - key_toe) > 0.01  # the dip moves the toe by cm
    out_rot, out_root = clean_foot_skate(skel, roles, lrot, root, np.ones((n, 4), bool),
                                         [0, 60], m.fps)
    np.testing.assert_array_equal(out_rot[[0, 60]], lrot[[0, 60]])
    np.testing.assert_array_equal(out_root[[0, 60]], root[[0, 60]])
    _, g = rot.fk(out_rot, skel.local_positions(out_root), skel.parents)
    # The ankle is not below its key's height, and the toe stays within 2 mm of its key's.
    assert g[:12, foot, 1].min() > key_ankle[1] - 1e-3, g[:12, foot, 1] - key_ankle[1]
    assert np.linalg.norm(g[:12, toe] - key_toe, axis=-1).max() < 2e-3
    acc = snaps.joint_accelerations(g, m.fps)
    acc_in = snaps.joint_accelerations(g_in, m.fps)
    assert acc[1:12, toe].max() < 0.25 * acc_in[1:12, toe].max(), acc[1:12, toe].round(2)
