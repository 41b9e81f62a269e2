"""Keys on any rig, output on that rig at its rate (dmg.synthesis.rig through
``synthesize``): every zoo rig and CMU 02/03 clips, keys reproduced within 1 mm, frames at
the output rate, streaming pair by pair, the per-pair diagnostics on the target rig, the
local CLI on an .amc, the cross-rig evaluation, and the errors of bad requests."""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from test_server import client, server  # noqa: F401 - fixtures (a real server on loopback)

from dmg.evaluation.protocol import evaluate_clip
from dmg.index import Database
from dmg.io import load_motion
from dmg.motion import features as feat
from dmg.motion import rotations as rot
from dmg.motion import snaps
from dmg.motion.contacts import detect_contacts
from dmg.motion.jit import Kernel
from dmg.motion.rigmap import find_joint_map
from dmg.motion.roles import leg_length
from dmg.motion.skeleton import Motion
from dmg.synthesis import (
    RequestError,
    SynthesisOptions,
    concatenate,
    refine,
    rig_despike,
    rig_ik,
    synthesize,
)
from dmg.synthesis import rig as rigmod
from dmg.synthesis.keys import keyframes_at
from dmg.synthesis.refine import clean_foot_skate
from tests import rigzoo

KEY_ERROR_M = 1e-3


def _keys_every(m: Motion, every_s: float) -> tuple[list, list[int]]:
    frames = list(range(0, m.num_frames, round(every_s * m.fps)))
    return keyframes_at(m, frames), frames


def _check_result(m: Motion, segs: list, frames: list[int], fps: float) -> Motion:
    """Pairs in order, frame counts at ``fps``, keys within 1 mm on the rig, diagnostics."""
    assert [s.pair_index for s in segs] == list(range(len(frames) - 1))
    out = concatenate(segs)
    assert out.skeleton is m.skeleton and out.fps == fps
    out_keys = [round(f / m.fps * fps) for f in frames]
    assert out.num_frames == out_keys[-1] + 1
    g = out.global_positions()
    gk = m.global_positions()[frames]
    assert np.abs(g[out_keys] - gk).max() <= KEY_ERROR_M
    for s, a, b in zip(segs, out_keys[:-1], out_keys[1:], strict=True):
        d = s.diagnostics
        assert d.frames == b - a + 1 and s.start_frame == (a if s.pair_index == 0 else a + 1)
        assert d.key_error_m <= KEY_ERROR_M
        assert np.isfinite(d.foot_skate_cm_s) and d.ms > 0
    assert np.all(np.isfinite(g))
    return out


@pytest.mark.parametrize("rig", rigzoo.RIGS)
def test_keys_from_every_zoo_rig(db: Database, shared_data: Path, rig: str) -> None:
    m, _ = rigzoo.zoo(shared_data, rig)
    keys, frames = _keys_every(m, 1.0)
    segs = list(synthesize(db, keys, SynthesisOptions(fps=m.fps), skeleton=m.skeleton))
    _check_result(m, segs, frames, m.fps)


@pytest.mark.parametrize(("clip", "fps"), [("02/02_01", 120.0), ("02/02_01", 24.0),
                                           ("02/02_02", 30.0), ("03/03_01", 120.0)])
def test_cmu_clips_at_any_rate(db: Database, shared_data: Path, clip: str, fps: float) -> None:
    m = load_motion(shared_data / "cmu-asfamc" / f"{clip}.amc").slice(0, 361)
    keys, frames = _keys_every(m, 1.0)
    segs = list(synthesize(db, keys, SynthesisOptions(fps=fps), skeleton=m.skeleton))
    out = _check_result(m, segs, frames, fps)
    if clip.startswith("03"):
        return  # subject 03 walks on uneven terrain: no one floor level to compare
    # On the floor, like the recording: feet neither sunk nor floating (ankles 2 cm; toes
    # 3 cm: a database toe-off rolls the foot further than this subject's).
    jm = find_joint_map(m.skeleton)
    feet = [jm.foot_l, jm.toe_l, jm.foot_r, jm.toe_r]
    low_out = np.percentile(out.global_positions()[:, feet, 1], 1, axis=0)
    low_gt = np.percentile(m.global_positions()[:, feet, 1], 1, axis=0)
    assert np.abs(low_out - low_gt)[[0, 2]].max() < 0.02
    assert np.abs(low_out - low_gt)[[1, 3]].max() < 0.03


def test_segments_stream(db: Database, shared_data: Path) -> None:
    """The first pair arrives before the later ones are computed (a generator, pair by
    pair), and a stop event ends the stream."""
    import threading

    m, _ = rigzoo.zoo(shared_data, "ue")
    keys, _ = _keys_every(m, 0.5)
    stop = threading.Event()
    gen = synthesize(db, keys, SynthesisOptions(fps=60.0), stop_event=stop, skeleton=m.skeleton)
    first = next(gen)
    assert first.pair_index == 0 and first.motion.fps == 60.0
    stop.set()
    assert list(gen) == []


def test_same_rig_other_rate(db: Database) -> None:
    """The database's own rig at another rate: only resampled, keys exact."""
    c = db.clip_names[0]
    n = int(db.clip_stops[0] - db.clip_starts[0])
    from dmg.synthesis import Keyframe

    keys = [Keyframe(time_s=f / db.fps, clip=c, frame=f) for f in (0, 30, min(60, n - 1))]
    segs = list(synthesize(db, keys, SynthesisOptions(fps=60.0)))
    out = concatenate(segs)
    assert out.fps == 60.0 and out.num_frames == 2 * (keys[-1].frame or 0) + 1
    assert all(s.diagnostics.key_error_m <= KEY_ERROR_M for s in segs)


def test_joint_map_argument(db: Database, shared_data: Path) -> None:
    m, _ = rigzoo.zoo(shared_data, "cmu")
    keys, frames = _keys_every(m, 1.0)
    segs = list(synthesize(db, keys, SynthesisOptions(fps=m.fps), skeleton=m.skeleton,
                           joint_map={"hand_l": "lhand", "hand_r": "rhand"}))
    _check_result(m, segs, frames, m.fps)


def test_request_errors(db: Database, shared_data: Path) -> None:
    m, _ = rigzoo.zoo(shared_data, "mixamo")
    keys, _ = _keys_every(m, 1.0)
    for fps in (0.5, 1001.0, float("nan"), True):
        with pytest.raises(RequestError) as e:
            list(synthesize(db, keys, SynthesisOptions(fps=fps), skeleton=m.skeleton))
        assert e.value.field == "options.fps"
    with pytest.raises(RequestError) as e:
        list(synthesize(db, keys, SynthesisOptions(fps=m.fps), skeleton=m.skeleton,
                        joint_map={"hand_l": "nosuch"}))
    assert e.value.field == "joint_map" and "mixamorig:LeftHand" in str(e.value)
    # Keys closer than one output frame.
    with pytest.raises(RequestError) as e:
        list(synthesize(db, [keys[0], type(keys[0])(time_s=0.04, pose=keys[1].pose)],
                        SynthesisOptions(fps=10.0), skeleton=m.skeleton))
    assert e.value.field == "keyframes[1].time_s"


def test_unmappable_skeleton_is_refused(db: Database, shared_data: Path) -> None:
    """No legs: neither the names nor the shape give feet."""
    arms_only, _ = rigzoo.zoo(shared_data, "cmu")
    for side in "lr":
        for name in ("toes", "foot", "tibia", "femur", "hipjoint"):
            arms_only = rigzoo.remove_joint(arms_only, side + name)
    keys, _ = _keys_every(arms_only, 1.0)
    with pytest.raises(RequestError) as e:
        list(synthesize(db, keys, SynthesisOptions(), skeleton=arms_only.skeleton))
    assert e.value.field == "skeleton"
    assert "foot_l" in str(e.value) and "lhumerus" in str(e.value)


def test_cli_keys_from_amc(db: Database, small_index: Path, shared_data: Path,
                           tmp_path: Path) -> None:
    """``dmg synth --keys-from some_cmu.amc --every 1 -o out.bvh``: the output is on the CMU
    rig at its 120 fps, the keys exact; ``--fps 24`` and a joint-map file are taken."""
    amc = shared_data / "cmu-asfamc" / "02" / "02_01.amc"
    out = tmp_path / "out.bvh"
    diag = tmp_path / "d.json"
    r = subprocess.run([sys.executable, "-m", "dmg.cli", "synth", "--index", str(small_index),
                        "--keys-from", str(amc), "--every", "1", "-o", str(out),
                        "--diagnostics", str(diag)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    got = load_motion(out)
    src = load_motion(amc)
    assert got.fps == 120.0 and got.skeleton.names == src.skeleton.names
    assert got.num_frames == 343  # keys at 0, 1, 2 s and the last frame
    frames = [0, 120, 240, 342]
    err = np.abs(got.global_positions()[frames] - src.global_positions()[frames]).max()
    assert err < 2e-3  # the BVH text has 6 decimals of the CMU unit (5.6 cm)
    d = json.loads(diag.read_text())
    assert d["fps"] == 120.0 and d["frames"] == 343
    jm = tmp_path / "map.json"
    jm.write_text(json.dumps({"roles": {"hand_l": "lhand"}}))
    r = subprocess.run([sys.executable, "-m", "dmg.cli", "synth", "--index", str(small_index),
                        "--keys-from", str(amc), "--every", "1", "--fps", "24",
                        "--joint-map", str(jm), "-o", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert load_motion(out).fps == 24.0
    jm.write_text(json.dumps({"roles": {"hand_l": "nosuch"}}))
    r = subprocess.run([sys.executable, "-m", "dmg.cli", "synth", "--index", str(small_index),
                        "--keys-from", str(amc), "--every", "1", "--joint-map", str(jm),
                        "-o", str(out), "--progress", "jsonl"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 2
    last = json.loads(r.stdout.strip().splitlines()[-1])
    assert last["field"] == "joint_map" and "lwrist" in last["message"]


def test_cross_rig_evaluation(db: Database, shared_data: Path) -> None:
    """A CMU clip against a Bandai index: scored on the CMU rig at 120 fps, keys exact, the
    interpolation baseline on the same rig."""
    m = load_motion(shared_data / "cmu-asfamc" / "02" / "02_01.amc")
    r = evaluate_clip(db, m, 1.0)
    assert r.frames == 241 and r.keys == 3 and all(r.connected)
    for method in ("dmg", "interpolation"):
        assert r.metrics[method]["key_error_mm"] < 1.0
    assert r.metrics["dmg"]["mpjpe_cm"] < 30.0
    gt = rot.normalize(np.asarray(m.local_rotations[:241], np.float64))
    assert np.isfinite(r.metrics["dmg"]["npss"]) and gt.shape[0] == r.frames


def test_cli_remote_keys_from_amc(server, shared_data: Path, tmp_path: Path) -> None:  # noqa: F811
    """The same command against a server: ``--fps`` and ``--joint-map`` travel on the wire,
    the frames come back on the CMU rig at that rate."""
    amc = shared_data / "cmu-asfamc" / "02" / "02_01.amc"
    out = tmp_path / "out.bvh"
    jm = tmp_path / "map.json"
    jm.write_text(json.dumps({"roles": {"hand_l": "lhand", "hand_r": "rhand"}}))
    r = subprocess.run([sys.executable, "-m", "dmg.cli", "synth", "--server",
                        f"127.0.0.1:{server.port}", "--keys-from", str(amc), "--every", "1",
                        "--fps", "60", "--joint-map", str(jm), "-o", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    got, src = load_motion(out), load_motion(amc)
    assert got.fps == 60.0 and got.num_frames == 172 and got.skeleton.names == src.skeleton.names
    err = np.abs(got.global_positions()[[0, 60, 120, 171]]
                 - src.global_positions()[[0, 120, 240, 342]]).max()
    assert err < 2e-3
    jm.write_text(json.dumps({"roles": {"hand_l": "nosuch"}}))
    r = subprocess.run([sys.executable, "-m", "dmg.cli", "synth", "--server",
                        f"127.0.0.1:{server.port}", "--keys-from", str(amc), "--every", "1",
                        "--joint-map", str(jm), "-o", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "nosuch" in r.stderr


def test_placed_keys_and_database_frames_on_a_foreign_rig(db: Database,
                                                          shared_data: Path) -> None:
    """A key's placement moves it on the caller's rig (ground position and heading of its
    own hip line), and database-frame keys come out on the caller's rig too."""
    from dmg.motion.features import heading_angles
    from dmg.synthesis import Keyframe, Placement

    m, _ = rigzoo.zoo(shared_data, "ue")
    keys, _ = _keys_every(m, 1.0)
    keys[1] = Keyframe(time_s=keys[1].time_s, pose=keys[1].pose,
                       placement=Placement(x_m=1.5, z_m=-0.5, heading_rad=0.3))
    clip = db.clip_names[0]
    keys[2] = Keyframe(time_s=keys[2].time_s, clip=clip, frame=10)
    segs = list(synthesize(db, keys, SynthesisOptions(fps=m.fps), skeleton=m.skeleton))
    out = concatenate(segs)
    g = out.global_positions()
    roles = find_joint_map(m.skeleton).joint_roles()
    k1 = round(keys[1].time_s * m.fps)
    assert np.allclose(g[k1, roles.hips, [0, 2]], [1.5, -0.5], atol=1e-3)
    assert abs(float(heading_angles(g[k1], roles)) - 0.3) < 1e-3
    assert all(s.diagnostics.key_error_m <= KEY_ERROR_M for s in segs)
    assert out.skeleton is m.skeleton


def test_joint_map_with_the_database_rig(db: Database) -> None:
    """A map sent with the database's own topology is checked, not ignored: a joint the rig
    lacks, or a role other than the one the database gives it, names ``joint_map``; a map
    that agrees passes."""
    from dmg.synthesis import Keyframe

    m = db.clip_motion(0)
    keys = [Keyframe(time_s=f / db.fps, pose=keyframes_at(m, [f])[0].pose) for f in (0, 30)]
    own = find_joint_map(db.skeleton).as_names(db.skeleton)
    for bad, what in (({"hand_l": "nosuch"}, "nosuch"),
                      ({"hand_l": own["hand_r"], "hand_r": own["hand_l"]}, "hand_l")):
        with pytest.raises(RequestError) as e:
            list(synthesize(db, keys, SynthesisOptions(), skeleton=db.skeleton, joint_map=bad))
        assert e.value.field == "joint_map" and what in str(e.value)
    segs = list(synthesize(db, keys, SynthesisOptions(), skeleton=db.skeleton,
                           joint_map={"hand_l": own["hand_l"]}))
    assert len(segs) == 1


def test_keys_on_raised_ground(db: Database, shared_data: Path) -> None:
    """Keys standing 25 cm up (a flat-floor walk lifted onto a stage) are searched on the
    database's floor -- the key on the database rig stands there, its nearest frame as near
    as the unlifted key's -- and the pair between them stays on the raised ground."""
    m = load_motion(shared_data / "cmu-asfamc" / "02" / "02_01.amc").slice(0, 241)
    keys, frames = _keys_every(m, 1.0)
    up = [replace(k, pose=replace(k.pose, root_position=k.pose.root_position + [0, 0.25, 0]))
          for k in keys]
    opts = SynthesisOptions(fps=m.fps)
    _, flat_db = rigmod.prepare(db, keys, opts, m.skeleton)
    req, up_db = rigmod.prepare(db, up, opts, m.skeleton)
    assert req.rig is not None
    leg = leg_length(db.skeleton.offsets, db.roles)

    def lowest_and_nearest(k) -> tuple[float, float]:
        lp = db.skeleton.local_positions(np.asarray(k.pose.root_position))
        _, g = rot.fk(np.asarray(k.pose.local_rotations), lp, db.skeleton.parents)
        low = float(np.min(g[list(db.roles.contact_joints), 1] - req.rig.db_floor_m))
        _, d = db.knn(feat.features(g, db.roles, leg), 1)
        return low, float(np.ravel(d)[0])

    for a, b in zip(flat_db, up_db, strict=True):
        (low_a, d_a), (low_b, d_b) = lowest_and_nearest(a), lowest_and_nearest(b)
        assert abs(low_b - low_a) < 0.06 and d_b < d_a + 0.05  # searched as on the floor
    assert all(0.2 < k.lift_m < 0.3 for k in req.keys)  # the ground under the keys
    segs = list(synthesize(db, up, opts, skeleton=m.skeleton))
    raised = Motion(skeleton=m.skeleton, local_rotations=m.local_rotations,
                    root_positions=m.root_positions + np.float32([0, 0.25, 0]), fps=m.fps)
    out = _check_result(raised, segs, frames, m.fps)
    jm = find_joint_map(m.skeleton)
    feet = out.global_positions()[:, [jm.foot_l, jm.toe_l, jm.foot_r, jm.toe_r], 1]
    gt = m.global_positions()[:, [jm.foot_l, jm.toe_l, jm.foot_r, jm.toe_r], 1]
    # Mid-pair too the feet stand on the stage (as low as the flat walk's plus 25 cm).
    assert abs(float(np.percentile(feet, 2) - np.percentile(gt, 2)) - 0.25) < 0.03


def test_swing_clearance_of_the_database_is_kept(db: Database, shared_data: Path) -> None:
    """A Bandai walk transferred onto the CMU rig: the feet cleaned as a pair's are, then
    each leg lifted where a contact joint passes lower than the Bandai one above its floor
    (scaled); the swing's toes no longer skim the floor, the stance feet stay, the first
    and last frames (keys) are untouched."""
    cmu = load_motion(shared_data / "cmu-asfamc" / "02" / "02_01.amc")
    rig = rigmod.rig_pair(db, cmu.skeleton)
    walk = next(i for i, n in enumerate(db.clip_names) if "_walk_" in n)
    src = db.clip_motion(walk).slice(0, 91)
    g_src = src.global_positions()
    cj_db, cj = list(db.roles.contact_joints), list(rig.roles.contact_joints)
    con = detect_contacts(g_src, src.fps, cj_db)
    lrot, root = rig.from_db.transfer(src.local_rotations, src.root_positions)
    lrot, root = clean_foot_skate(cmu.skeleton, rig.roles, lrot, root, con, [0, 90], src.fps)
    _, g = rot.fk(lrot, cmu.skeleton.local_positions(root), cmu.skeleton.parents)
    floor = np.array([g[con[:, c], cj[c], 1].min() for c in range(4)])
    want = (g_src[:, cj_db, 1] - rig.db_floor_m) * rig.from_db.root_scale
    kept = rigmod.keep_foot_clearance(cmu.skeleton, rig.roles, lrot, root, want, floor,
                                      src.fps)
    _, g2 = rot.fk(kept, cmu.skeleton.local_positions(root), cmu.skeleton.parents)
    assert np.array_equal(kept[[0, 90]], lrot[[0, 90]])
    swing = ~con[:, 1] & (np.arange(91) > 10) & (np.arange(91) < 80)
    before = g[swing, cj[1], 1] - floor[1] - want[swing, 1]
    after = g2[swing, cj[1], 1] - floor[1] - want[swing, 1]
    assert before.min() < -0.01 and after.min() > -0.005  # it was lower; now it is not
    for side in (0, 2):  # a foot flat on the floor stays where it stands
        stance = con[:, side] & con[:, side + 1]
        foot = cj[side : side + 2]
        assert stance.any() and np.abs(g2[stance][:, foot] - g[stance][:, foot]).max() < 0.005


def test_compiled_leg_ik_is_refines(db: Database, shared_data: Path) -> None:
    """The rig path's compiled foot clean-up and two-bone IK (dmg.synthesis.rig_ik) compute
    refine's: Bandai walk and run pairs transferred onto the CMU rig's legs, cleaned with
    their database contacts, agree with :func:`refine.clean_foot_skate` within 1e-9 (and its
    FK is the result's); the IK alone, one leg and two, soft and exact, a straight leg (its
    hinge from the thigh) included, within 1e-12. A change to refine's steps that is not
    made in rig_ik fails here."""
    cmu = load_motion(shared_data / "cmu-asfamc" / "02" / "02_01.amc")
    rig = rigmod.rig_pair(db, cmu.skeleton)
    legs = rigmod.legs_of(cmu.skeleton, rig.roles)
    assert legs is not None
    cj_db = list(db.roles.contact_joints)
    clips = [i for i, n in enumerate(db.clip_names) if "_walk_" in n or "_run_" in n][:3]
    moved = 0.0
    for ci in clips:
        for start in (0, 40):
            src = db.clip_motion(ci).slice(start, start + 31)
            con = detect_contacts(src.global_positions(), src.fps, cj_db)
            lrot, root = rig.from_db.transfer(src.local_rotations, src.root_positions)
            args = (legs.skeleton, legs.roles, lrot[:, legs.joints], root, con, [0, 30], src.fps)
            want = clean_foot_skate(*args)
            got = rig_ik.clean_foot_skate(*args)
            assert np.abs(got[0] - want[0]).max() < 1e-9
            assert np.abs(got[1] - want[1]).max() < 1e-12
            fk = rot.fk(got[0], legs.skeleton.local_positions(got[1]), legs.skeleton.parents)
            assert all(np.array_equal(a, b) for a, b in zip(got[2], fk, strict=True))
            moved = max(moved, float(np.abs(want[0] - lrot[:, legs.joints]).max()))
    assert moved > 1e-3  # the clean-up did something to compare
    sk, r = legs.skeleton, legs.roles
    lrot, root = rig.from_db.transfer(db.clip_motion(clips[0]).local_rotations[:31],
                                      db.clip_motion(clips[0]).root_positions[:31])
    lrot = lrot[:, legs.joints]
    lrot[:20, r.left_knee] = rot.identity((20,))  # a straight left leg: the fallback hinge
    grot, gpos = rot.fk(lrot, sk.local_positions(root), sk.parents)
    hips = np.array([r.left_upleg, r.right_upleg])
    knees, ankles = np.array([r.left_knee, r.right_knee]), np.array([r.left_foot, r.right_foot])
    rng = np.random.default_rng(5)
    target = gpos[:, ankles] + rng.normal(0.0, 0.08, (31, 2, 3))
    ik = (grot[:, sk.parents[hips]], gpos[:, hips], gpos[:, knees], gpos[:, ankles], target,
          lrot[:, hips], lrot[:, knees])
    for soft in (1.0, rng.uniform(0.0, 1.0, (31, 1)), rng.uniform(0.0, 1.0, (31, 2))):
        for a, b in zip(rig_ik.two_bone_ik(*ik, soft), refine.two_bone_ik(*ik, soft), strict=True):
            assert a.shape == b.shape and np.abs(a - b).max() < 1e-12
    one = [x[:, 1] for x in ik]
    for a, b in zip(rig_ik.two_bone_ik(*one, np.linspace(0, 1, 31)),
                    refine.two_bone_ik(*one, np.linspace(0, 1, 31)), strict=True):
        assert a.shape == b.shape and np.abs(a - b).max() < 1e-12
    straight = [x[:20, :1] for x in ik]
    for a, b in zip(rig_ik.two_bone_ik(*straight), refine.two_bone_ik(*straight), strict=True):
        assert np.abs(a - b).max() < 1e-12


@pytest.mark.parametrize("off", [3, 6])
def test_rig_despike_does_not_slow_a_pair_at_its_keys(shared_data: Path, off: int) -> None:
    """Two neighbouring 1-s pairs of a CMU walk at 120 fps, each with a 1-cm root glitch
    ``off`` frames from their shared key, de-spiked apart (as the rig path does): joined, no
    snap is left. The pass alone leaves some: it cannot measure the frames within a stride of
    a key, and its Gaussian repeats a pair's end frame, so the eased frames slow down into
    the key, which the stride-4 second difference across the key sees as a spike (h15g: CMU
    03_04's snaps at keys). The rig's pass continues each end at its own velocity."""
    m = load_motion(shared_data / "cmu-asfamc" / "02" / "02_01.amc")
    skel = m.skeleton
    lrot = rot.normalize(np.asarray(m.local_rotations, np.float64))
    root = np.asarray(m.root_positions, np.float64)
    thr = snaps.joint_thresholds([(m.global_positions(), m.fps)])
    k = 150
    Pair = tuple[np.ndarray, np.ndarray]

    def joined(despike: Callable[[np.ndarray, np.ndarray], Pair]) -> Motion:
        parts = []
        for a, b, f in ((k - 120, k, k - off), (k, k + 120, k + off)):
            lr, rr = lrot[a : b + 1].copy(), root[a : b + 1].copy()
            rr[f - a, 0] += 0.01
            out_l, out_r = despike(lr, rr)
            # The keys stay exact.
            assert np.array_equal(out_l[[0, -1]], lr[[0, -1]])
            assert np.array_equal(out_r[[0, -1]], rr[[0, -1]])
            parts.append((out_l, out_r))
        return Motion(skeleton=skel, fps=m.fps,
                      local_rotations=np.concatenate([parts[0][0], parts[1][0][1:]]),
                      root_positions=np.concatenate([parts[0][1], parts[1][1][1:]]))

    def alone(lr: np.ndarray, rr: np.ndarray) -> Pair:
        return refine.remove_snaps(skel, lr, rr, thr, [0, lr.shape[0] - 1], m.fps)

    def on_rig(lr: np.ndarray, rr: np.ndarray) -> Pair:
        return rigmod._remove_snaps(skel, lr, rr, thr, m.fps)

    # The case is one the pass alone leaves snapping (so the test can fail).
    assert snaps.find_snaps(joined(alone).global_positions(), m.fps, thr).frames.size > 0
    found = snaps.find_snaps(joined(on_rig).global_positions(), m.fps, thr)
    assert found.frames.size == 0, found.frames


def _glitched_pairs(shared_data: Path) -> list[tuple[np.ndarray, np.ndarray]]:
    """1-s pairs of CMU walks at 120 fps (ends continued as the rig does), some with a root
    glitch or a kinked knee, for the compiled de-spike's comparison with refine's."""
    out = []
    for clip in ("02/02_01", "03/03_01"):
        m = load_motion(shared_data / "cmu-asfamc" / f"{clip}.amc")
        lrot = rot.normalize(np.asarray(m.local_rotations, np.float64))
        root = np.asarray(m.root_positions, np.float64)
        knee = find_joint_map(m.skeleton).joint_roles().right_knee
        for a, glitch in ((0, None), (100, "root"), (200, "knee"), (260, "both")):
            lr, rr = lrot[a : a + 121].copy(), root[a : a + 121].copy()
            if glitch in ("root", "both"):
                rr[57:60, 1] += 0.02
            if glitch in ("knee", "both"):
                lr[70:72, knee] = rot.mul(rot.from_axis_angle(np.array([1.0, 0.0, 0.0]),
                                                              np.array(0.3)), lr[70:72, knee])
            out.append((lr, rr))
    return out


def test_compiled_despike_is_refines(shared_data: Path) -> None:
    """:func:`dmg.synthesis.rig_despike.remove_snaps` (refine's rounds loop with the compiled
    steps, ``rig_despike.COMPILED_STEPS``) returns refine's :func:`refine.remove_snaps`
    (numpy's steps) bit for bit: CMU walk pairs at 120 fps, clean and with root and knee
    glitches that take several rounds (root translation smoothing included), and the input
    arrays themselves when nothing snaps. A change to one of refine's steps that is not made
    in its compiled one fails here."""
    m = load_motion(shared_data / "cmu-asfamc" / "02" / "02_01.amc")
    skel = m.skeleton
    thr = snaps.joint_thresholds([(m.global_positions(), m.fps)])
    changed = 0
    for lr, rr in _glitched_pairs(shared_data):
        keys = [0, lr.shape[0] - 1]
        want = refine.remove_snaps(skel, lr, rr, thr, keys, m.fps)
        got = rig_despike.remove_snaps(skel, lr, rr, thr, keys, m.fps)
        assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])
        assert (got[0] is lr) == (want[0] is lr)
        changed += want[0] is not lr
        g = rot.fk(lr, skel.local_positions(rr), skel.parents)[1]
        assert np.array_equal(rig_despike.joint_accelerations(g, m.fps),
                              snaps.joint_accelerations(g, m.fps))
    assert changed >= 4  # the glitched pairs were smoothed (the comparison is not vacuous)


def test_compiled_clean_up_steps_are_refines(db: Database, shared_data: Path) -> None:
    """The rig path's compiled pin offsets, key toe pins and fades (dmg.synthesis.rig_ik)
    return refine's bit for bit, and its toe turn within 1e-15: on Bandai walks and runs
    transferred onto the CMU rig's legs with their contacts, keys at the ends and, to take
    the branch pinning between two keys of one run, inside the runs too."""
    cmu = load_motion(shared_data / "cmu-asfamc" / "02" / "02_01.amc")
    rig = rigmod.rig_pair(db, cmu.skeleton)
    legs = rigmod.legs_of(cmu.skeleton, rig.roles)
    assert legs is not None
    sk, r = legs.skeleton, legs.roles
    cj_db = list(db.roles.contact_joints)
    clips = [i for i, n in enumerate(db.clip_names) if "_walk_" in n or "_run_" in n][:3]
    pinned = 0
    for ci in clips:
        src = db.clip_motion(ci).slice(0, 61)
        con = detect_contacts(src.global_positions(), src.fps, cj_db)
        lrot, root = rig.from_db.transfer(src.local_rotations, src.root_positions)
        g = rot.fk(lrot[:, legs.joints], sk.local_positions(root), sk.parents)[1]
        for keys in (np.array([0, 60]), np.array([0, 12, 20, 41, 60]), np.array([30, 5])):
            near = refine._near_keys(61, keys, src.fps)
            for ankle, toe, ca, ct in ((r.left_foot, r.left_toe, 0, 1),
                                       (r.right_foot, r.right_toe, 2, 3)):
                heel, toe_down = con[:, ca], con[:, ct]
                toe_only = toe_down & ~heel
                want = refine._pin_offsets(g[:, ankle], g[:, toe], heel, toe_only, keys)
                assert np.array_equal(rig_ik.pin_offsets(g[:, ankle], g[:, toe], heel,
                                                         toe_only, keys), want)
                pinned += int(np.abs(want).max() > 1e-4)
                w = refine._key_toe_pins(g[:, toe], toe_down, keys, near)
                assert all(np.array_equal(a, b) for a, b in zip(
                    rig_ik.key_toe_pins(g[:, toe], toe_down, keys, near), w, strict=True))
                assert np.array_equal(rig_ik.fade(want, heel | toe_only, src.fps),
                                      refine._fade(want, heel | toe_only, src.fps))
                assert np.array_equal(rig_ik.fade(want, np.zeros(61, bool), src.fps), want)
    assert pinned > 10
    # Two keys in one phase of a run (the pin moves from one to the other), and a run of
    # three phases with no key (pinned at its middle frame).
    heel = np.zeros(61, bool)
    heel[5:40] = True
    toe_only = np.zeros(61, bool)
    toe_only[40:47] = True
    toe_only[50:58] = True
    heel[47:50] = True
    for keys in (np.array([10, 30]), np.array([60, 30, 12]), np.array([0])):
        want = refine._pin_offsets(g[:, r.left_foot], g[:, r.left_toe], heel, toe_only, keys)
        assert np.array_equal(rig_ik.pin_offsets(g[:, r.left_foot], g[:, r.left_toe], heel,
                                                 toe_only, keys), want)
        assert np.array_equal(rig_ik.fade(want, heel | toe_only, 30.0),
                              refine._fade(want, heel | toe_only, 30.0))
    grot, gpos = rot.fk(lrot[:, legs.joints], sk.local_positions(root), sk.parents)
    toes, ankles = np.array([r.left_toe, r.right_toe]), np.array([r.left_foot, r.right_foot])
    rng = np.random.default_rng(3)
    pins = [(np.clip(rng.uniform(-0.5, 1.0, 61), 0.0, 1.0),
             gpos[:, t] + rng.normal(0.0, 0.02, (61, 3))) for t in toes]
    targets = [gpos[:, a] for a in ankles]
    want = refine._turn_to_toe_pins(sk, toes, ankles, grot[:, ankles], pins, targets)
    got = rig_ik.turn_to_toe_pins(sk, toes, ankles, grot[:, ankles], pins, targets)
    assert np.abs(got - want).max() < 1e-15 and np.abs(want - grot[:, ankles]).max() > 1e-3


def test_kernels_share_the_runs_helper() -> None:
    """The clean-up kernels' one ``runs`` helper (``rig_ik._runs``, compiled into each by
    :class:`Kernel`'s ``helpers``) finds refine's runs, in Python and compiled into the fade
    (masks with runs at both ends, none, and all True); a helper from another module is
    refused (numba's on-disk cache would not see its changes)."""
    rng = np.random.default_rng(4)
    off = rng.normal(0.0, 0.05, (61, 3))
    for n in (1, 2, 7, 61):
        for p in (0.0, 0.3, 0.7, 1.0):
            m = rng.random(n) < p
            assert [tuple(r) for r in rig_ik._runs(m).tolist()] == refine._intervals(m)
            assert np.array_equal(rig_ik.fade(off[:n], m, 120.0),
                                  refine._fade(off[:n], m, 120.0))
    with pytest.raises(ValueError, match="helpers"):
        Kernel(test_kernels_share_the_runs_helper, lambda t: None, (rig_ik._runs,))


def test_compiled_unroll_and_normalize_are_numpys() -> None:
    """:func:`rot.unroll_track` and :func:`rot.normalize_compiled` give numpy's
    :func:`rot.unroll` (first axis) and :func:`rot.normalize` bit for bit (zero quaternions
    included)."""
    rng = np.random.default_rng(2)
    for shape in ((130, 31, 4), (2, 1, 4), (1, 5, 4)):
        q = rng.normal(size=shape)
        q[0, 0] = 0.0
        assert np.array_equal(rot.unroll_track(q), rot.unroll(q, axis=0))
        assert np.array_equal(rot.normalize_compiled(q), rot.normalize(q))
        n = rot.normalize(q)
        assert np.array_equal(rot.normalize_compiled(n), rot.normalize(n))
    with pytest.raises(ValueError):
        rot.unroll_track(np.zeros((3, 4)))


def test_keep_detail_scales_the_detail_over_the_keys_slerp() -> None:
    """:func:`rig.keep_detail`: weight 1 leaves the pair, 0 gives the slerp of its keys on
    those joints, 0.5 half the angle from the slerp; the keys and the other joints exact."""
    rng = np.random.default_rng(3)
    n, J = 40, 5
    lrot = rot.normalize(rng.normal(size=(n + 1, J, 4)))
    joints = np.array([1, 3], np.int64)
    lin = rot.slerp_track(lrot[0, joints], lrot[-1, joints], np.linspace(0.0, 1.0, n + 1))

    def angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return 2.0 * np.arccos(np.clip(np.abs(np.sum(a * b, axis=-1)), 0.0, 1.0))

    assert rigmod.keep_detail(lrot, joints, 1.0) is lrot
    zero = rigmod.keep_detail(lrot, joints, 0.0)
    assert angle(zero[:, joints], lin).max() < 1e-6
    half = rigmod.keep_detail(lrot, joints, 0.5)
    full_off = angle(lrot[:, joints], lin)
    np.testing.assert_allclose(angle(half[:, joints], lin), 0.5 * full_off, atol=1e-6)
    for out in (zero, half):
        assert angle(out[[0, -1]], lrot[[0, -1]]).max() < 1e-6  # the keys
        np.testing.assert_array_equal(out[:, [0, 2, 4]], lrot[:, [0, 2, 4]])


def test_far_keys_keep_less_of_the_databases_detail(db: Database, shared_data: Path,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    """Keys far from every database frame (CMU 03's slow walk on raised ground against a
    Bandai walk/run index) get less of the database path's upper-body detail over the slerp
    of the pair's keys: each pair's detail from the first spine joint up is the path's
    scaled by :func:`rig.detail_weight` of its keys' nearest-frame distances (as the search
    sees the keys); legs and root are the path's either way, and the keys exact."""
    m = load_motion(shared_data / "cmu-asfamc" / "03" / "03_03.amc").slice(0, 1201)
    keys, frames = _keys_every(m, 1.0)
    opts = SynthesisOptions(fps=m.fps)
    req, db_keys = rigmod.prepare(db, keys, opts, m.skeleton)
    assert req.rig is not None
    leg = leg_length(db.skeleton.offsets, db.roles)
    for k, dk in zip(req.keys, db_keys, strict=True):  # the key as the search sees it
        assert dk.pose is not None
        lp = db.skeleton.local_positions(np.asarray(dk.pose.root_position))
        _, g = rot.fk(np.asarray(dk.pose.local_rotations), lp, db.skeleton.parents)
        _, d = db.knn(feat.features(g, db.roles, leg), 1)
        assert abs(k.nearest - float(np.ravel(d)[0])) < 1e-5
    w = np.array([rigmod.detail_weight(a.nearest, b.nearest)
                  for a, b in zip(req.keys[:-1], req.keys[1:], strict=True)])
    assert w.min() == 0.0 and w.max() > 0.5  # both kinds of pair against this index
    upper = req.rig.upper
    jm = find_joint_map(m.skeleton)
    assert jm.spine[0] in upper and jm.hand_l in upper and jm.head in upper
    assert not {jm.pelvis, jm.thigh_l, jm.foot_r} & set(upper.tolist())
    lower = [j for j in range(m.skeleton.num_joints) if j not in set(upper.tolist())]
    # The path's detail kept whole (every pair at weight 1), then the rule.
    monkeypatch.setattr(rigmod, "DETAIL_FULL_BELOW", 1e9)
    monkeypatch.setattr(rigmod, "DETAIL_NONE_ABOVE", 2e9)
    whole = concatenate(list(synthesize(db, keys, opts, skeleton=m.skeleton)))
    monkeypatch.undo()
    out = _check_result(m, list(synthesize(db, keys, opts, skeleton=m.skeleton)), frames,
                        m.fps)

    def angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        c = np.abs(np.sum(np.asarray(a, np.float64) * np.asarray(b, np.float64), axis=-1))
        return np.degrees(2.0 * np.arccos(np.clip(c, 0.0, 1.0)))

    lr, lw = np.asarray(out.local_rotations), np.asarray(whole.local_rotations)
    np.testing.assert_allclose(out.root_positions, whole.root_positions, atol=1e-6)
    assert angle_deg(lr[:, lower], lw[:, lower]).max() < 0.1
    for i, (a, b) in enumerate(zip(frames[:-1], frames[1:], strict=True)):
        lin = rot.slerp_track(lr[a, upper], lr[b, upper], np.linspace(0.0, 1.0, b - a + 1))
        kept = angle_deg(lr[a : b + 1, upper], lin)
        path = angle_deg(lw[a : b + 1, upper], lin)
        # The path's detail is 15-60 degrees here; the de-spiking pass runs after the rule
        # (and float32 frames): within a degree but for a few frames near a spike.
        err = np.abs(kept - w[i] * path)
        assert np.percentile(err, 99) < 1.5 and err.max() < 5.0, (i, w[i], err.max())
        if w[i] == 0.0:
            assert path.max() > 5.0  # there was detail to take away
