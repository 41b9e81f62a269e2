"""Motion transfer between rigs (dmg.motion.retarget): identity, round trips through every
rig of the zoo within stated tolerances, bone directions across T and A poses, the root's
hip-height scaling, and a database rig whose rest is no pose (Bandai)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from dmg.index import Database
from dmg.motion import rotations as rot
from dmg.motion.retarget import (
    Retargeter,
    _alignment_matrices,
    _canonical_alignment,
    canonical_alignment,
    hand_twists,
    hinge_axes,
    key_alignments,
    key_stances,
    stance_from_rest,
    with_hinges,
)
from dmg.motion.rigmap import find_joint_map
from dmg.motion.skeleton import Motion
from dmg.synthesis import refine
from dmg.synthesis.rig import database_stance
from tests import rigzoo

# Round trip CMU -> rig -> CMU, largest joint position error (m) over the clip. Exact (float
# noise) where the rigs have the same chains; the spine and neck chains of other lengths
# share their rotation (a bent spine is spread over other joints), a few millimetres there.
ROUND_TRIP_M = {
    "extra_spine": 0.01, "short_spine": 0.02,
}
EXACT_M = 1e-5


def _gpos(m: Motion, lrot: np.ndarray, root: np.ndarray) -> np.ndarray:
    return rot.fk(lrot, m.skeleton.local_positions(root), m.skeleton.parents)[1]


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_identity(shared_data: Path, dtype: type) -> None:
    m = rigzoo.cmu_source(shared_data)
    rt = Retargeter(m.skeleton, m.skeleton)
    lrot, root = rt.transfer(m.local_rotations.astype(dtype), m.root_positions.astype(dtype),
                             m.local_rotations)
    err = np.abs(_gpos(m, lrot, root) - m.global_positions()).max()
    assert err < (1e-4 if dtype == np.float32 else EXACT_M)


@pytest.mark.parametrize("rig", ["cmu", "ue_root", "twist", "small_cm_zup"])
def test_fast_fks_are_the_fk_bit_for_bit(shared_data: Path, rig: str) -> None:
    """The compiled FK the rig path and the transfer use, and the foot clean-up's
    positions-only FK after lowering the root, give :func:`rot.fk`'s values exactly (they
    are there for speed; the rig's output must not change). Also batched over two leading
    axes with ``(J, 3)`` offsets broadcast, and a bad hierarchy is refused the same way."""
    m, _ = rigzoo.zoo(shared_data, rig)
    sk = m.skeleton
    lrot = np.asarray(m.local_rotations[:61], np.float64)
    lpos = sk.local_positions(np.asarray(m.root_positions[:61], np.float64))
    grot, gpos = rot.fk(lrot, lpos, sk.parents)
    fast = rot.fk_compiled(lrot, lpos, sk.parents)
    assert np.array_equal(fast[0], grot) and np.array_equal(fast[1], gpos)
    q = rot.normalize(np.random.default_rng(3).normal(size=(3, 5, sk.num_joints, 4)))
    for a, b in zip(rot.fk_compiled(q, sk.offsets, sk.parents), rot.fk(q, sk.offsets, sk.parents),
                    strict=True):
        assert a.shape == b.shape and np.array_equal(a, b)
    bad = np.array(sk.parents)
    bad[1] = 2
    with pytest.raises(ValueError, match="parents must precede"):
        rot.fk_compiled(lrot, lpos, bad)
    lpos[:, sk.root, 1] -= 0.03  # the clean-up lowers the root: rotations stay
    assert np.array_equal(refine._positions(grot, lpos, sk.parents),
                          rot.fk(lrot, lpos, sk.parents)[1])


@pytest.mark.parametrize("rig", ["cmu", "apose", "twist", "biped"])
def test_cached_part_of_the_alignment_is_the_full_alignment(shared_data: Path, rig: str) -> None:
    """A keys' rig's alignment reuses its hinge- and twist-free joints across requests:
    bit for bit the full computation, for keys of other hinges and twists each time."""
    m, _ = rigzoo.zoo(shared_data, rig)
    jm = find_joint_map(m.skeleton)
    for sl in (slice(0, 2), slice(60, 63), slice(0, 240, 12)):
        st = with_hinges(stance_from_rest(m.skeleton, jm), jm, m.local_rotations[sl], m.skeleton)
        assert st.hinges and st.hand_twist_rad
        full = rot.from_matrix(_alignment_matrices(m.skeleton, jm, st))
        assert np.array_equal(_canonical_alignment(m.skeleton, jm, st), full)


def test_both_legs_in_one_ik_batch_are_each_leg_alone(shared_data: Path) -> None:
    """The foot clean-up solves both legs in one batch: bit for bit each leg's own solve."""
    m = rigzoo.cmu_source(shared_data)
    sk, r = m.skeleton, find_joint_map(m.skeleton).joint_roles()
    lrot = np.asarray(m.local_rotations[:61], np.float64)
    grot, gpos = rot.fk(lrot, sk.local_positions(np.asarray(m.root_positions[:61])), sk.parents)
    legs = [(r.left_upleg, r.left_knee, r.left_foot), (r.right_upleg, r.right_knee, r.right_foot)]
    shift = np.linspace(0.0, 0.08, 61)[:, None] * np.array([1.0, -0.5, 0.3])
    alone = [refine.two_bone_ik(grot[:, sk.parents[h]], gpos[:, h], gpos[:, k], gpos[:, a],
                                gpos[:, a] + shift, lrot[:, h], lrot[:, k]) for h, k, a in legs]
    h, k, a = (np.array(x) for x in zip(*legs, strict=True))
    both = refine.two_bone_ik(grot[:, sk.parents[h]], gpos[:, h], gpos[:, k], gpos[:, a],
                              gpos[:, a] + shift[:, None], lrot[:, h], lrot[:, k])
    for i, (hip_l, knee_l) in enumerate(alone):
        assert np.array_equal(both[0][:, i], hip_l) and np.array_equal(both[1][:, i], knee_l)
    assert not np.allclose(both[0], lrot[:, h])  # the targets moved: the solve did something


@pytest.mark.parametrize("rig", [r for r in rigzoo.RIGS if not r.startswith("fps")])
def test_round_trip_through_zoo(shared_data: Path, rig: str) -> None:
    """CMU -> rig -> CMU reproduces the motion (joints without roles carried as given)."""
    src = rigzoo.cmu_source(shared_data)
    tgt, _ = rigzoo.zoo(shared_data, rig)
    there = Retargeter(src.skeleton, tgt.skeleton)
    back = Retargeter(tgt.skeleton, src.skeleton)
    lrot_t, root_t = there.transfer(src.local_rotations, src.root_positions)
    lrot_b, root_b = back.transfer(lrot_t, root_t, src.local_rotations)
    err = np.abs(_gpos(src, lrot_b, root_b) - src.global_positions()).max()
    assert err < ROUND_TRIP_M.get(rig, EXACT_M), f"{rig}: {err * 1000:.3f} mm"


@pytest.mark.parametrize("rig", ["apose", "ue", "twist", "small_cm_zup"])
def test_bones_point_the_same_way(shared_data: Path, rig: str) -> None:
    """Every mapped bone of the target points where the source's does (a T-pose rig's
    motion on an A-pose rig has its arms where they were, not 45 degrees lower)."""
    src = rigzoo.cmu_source(shared_data)
    tgt, _ = rigzoo.zoo(shared_data, rig)
    rt = Retargeter(src.skeleton, tgt.skeleton)
    lrot, root = rt.transfer(src.local_rotations, src.root_positions)
    gs, gt = src.global_positions(), _gpos(tgt, lrot, root)
    ms, mt = find_joint_map(src.skeleton), find_joint_map(tgt.skeleton)
    for s in ("l", "r"):
        for a, b in (("upperarm", "forearm"), ("forearm", "hand"), ("thigh", "shin"),
                     ("shin", "foot"), ("foot", "toe")):
            ds = gs[:, ms.side(b, s)] - gs[:, ms.side(a, s)]
            dt = gt[:, mt.side(b, s)] - gt[:, mt.side(a, s)]
            cos = np.sum(ds * dt, -1) / np.linalg.norm(ds, axis=-1) / np.linalg.norm(dt, axis=-1)
            assert np.degrees(np.arccos(np.clip(cos, -1, 1))).max() < 0.5, (rig, a, b, s)


def test_root_scales_with_hip_height(shared_data: Path) -> None:
    src = rigzoo.cmu_source(shared_data)
    small, _ = rigzoo.zoo(shared_data, "small_cm_zup")
    rt = Retargeter(src.skeleton, small.skeleton)
    assert rt.root_scale == pytest.approx(0.7, abs=1e-9)
    lrot, root = rt.transfer(src.local_rotations, src.root_positions, src.local_rotations)
    np.testing.assert_allclose(_gpos(small, lrot, root), 0.7 * src.global_positions(),
                               atol=1e-6)


def test_vectorized_cost(shared_data: Path) -> None:
    """A 2-s pair (61 frames at 30 fps) transfers in a few milliseconds."""
    import time

    src = rigzoo.cmu_source(shared_data)
    tgt, _ = rigzoo.zoo(shared_data, "ue")
    rt = Retargeter(src.skeleton, tgt.skeleton)
    lrot, root = src.local_rotations[:61], src.root_positions[:61]
    rt.transfer(lrot, root)
    t = time.perf_counter()
    for _ in range(5):
        rt.transfer(lrot, root)
    assert (time.perf_counter() - t) / 5 < 0.05


def test_database_rig_without_a_pose_rest(db: Database, shared_data: Path) -> None:
    """Bandai's rest has every bone along +X: its stance (flat-foot pitch, hip height,
    hinges) is measured on its frames, and its flat feet land flat on the CMU rig."""
    src = rigzoo.cmu_source(shared_data)
    db_map = find_joint_map(db.skeleton)
    st = database_stance(db, db_map)
    assert 0.5 < st.hip_height_m < 1.2 and 0.0 < st.foot_pitch_rad < 1.2
    assert set(st.hinges) == {"elbow_l", "elbow_r", "knee_l", "knee_r"}
    cmu_map = find_joint_map(src.skeleton)
    cmu_st = with_hinges(stance_from_rest(src.skeleton, cmu_map), cmu_map, src.local_rotations)
    rt = Retargeter(db.skeleton, src.skeleton, db_map, cmu_map, st, cmu_st)
    con = np.asarray(db.contacts)
    rows = np.flatnonzero(con[:, 0] & con[:, 1])[::25][:400]
    lrot, root = rt.transfer(db.local_rotations[rows], db.root_positions[rows])
    g = _gpos(src, lrot, root)
    toe = g[:, cmu_map.toe_l] - g[:, cmu_map.foot_l]
    pitch = np.arcsin(-toe[:, 1] / np.linalg.norm(toe, axis=-1))
    assert abs(np.median(pitch) - cmu_st.foot_pitch_rad) < np.radians(3)
    # The knee bends forward on the CMU rig as on Bandai's (not sideways, not backwards).
    thigh = g[:, cmu_map.shin_l] - g[:, cmu_map.thigh_l]
    shin = g[:, cmu_map.foot_l] - g[:, cmu_map.shin_l]
    hips = g[:, cmu_map.thigh_l] - g[:, cmu_map.thigh_r]
    bend = np.cross(thigh, shin)
    bent = np.linalg.norm(bend, axis=-1) > 0.02 * np.linalg.norm(thigh, axis=-1) * 0.4
    assert np.mean(np.sum(bend[bent] * hips[bent], -1) > 0) > 0.9


def test_hinges_of_the_cmu_rig(shared_data: Path) -> None:
    """CMU's elbows bend about the forearm's local -Y/+Y (tilted towards Z by the ASF axes),
    the knees about +X: the canonical hinges, found on its walk."""
    src = rigzoo.cmu_source(shared_data)
    h = hinge_axes(find_joint_map(src.skeleton), src.local_rotations)
    assert h["elbow_l"][1] < -0.7 and h["elbow_r"][1] > 0.7
    assert h["knee_l"][0] > 0.8 and h["knee_r"][0] > 0.8


def test_usual_hand_twist_is_calibrated(shared_data: Path) -> None:
    """A rig whose hands usually turn 40 degrees further about the forearm (the same walk,
    the hand joints' local rotations twisted): with each rig's usual twist measured
    (:func:`hand_twists` through :func:`with_hinges`), its hands come out on the other rig
    as that rig's own; without it they stay 40 degrees turned."""
    src = rigzoo.cmu_source(shared_data)
    skel, jm = src.skeleton, find_joint_map(src.skeleton)
    p = skel.rest_global_positions()
    lrot = np.asarray(src.local_rotations, np.float64).copy()
    phi = np.radians(40.0)
    for s in ("l", "r"):
        hand, fore = jm.side("hand", s), jm.side("forearm", s)
        axis = (p[hand] - p[fore]) / np.linalg.norm(p[hand] - p[fore])
        lrot[:, hand] = rot.mul(lrot[:, hand], rot.from_axis_angle(axis, phi))
    tw0, tw1 = hand_twists(skel, jm, src.local_rotations), hand_twists(skel, jm, lrot)
    for s in ("l", "r"):
        assert abs(np.degrees(tw1[s] - tw0[s]) - 40.0) < 3.0
    st_src = with_hinges(stance_from_rest(skel, jm), jm, lrot, skel)
    st_tgt = with_hinges(stance_from_rest(skel, jm), jm, src.local_rotations, skel)
    root = np.asarray(src.root_positions, np.float64)
    want = rot.fk(np.asarray(src.local_rotations, np.float64), skel.local_positions(root),
                  skel.parents)[0]

    def hand_error_deg(rt: Retargeter) -> float:
        out, r = rt.transfer(lrot, root)
        g = rot.fk(out, skel.local_positions(r), skel.parents)[0]
        d = rot.mul(rot.conj(want[:, [jm.hand_l, jm.hand_r]]), g[:, [jm.hand_l, jm.hand_r]])
        return float(np.degrees(2 * np.arccos(np.clip(np.abs(d[..., 0]), 0, 1))).mean())

    assert hand_error_deg(Retargeter(skel, skel, jm, jm, st_src, st_tgt)) < 5.0
    no_twist = Retargeter(skel, skel, jm, jm, replace(st_src, hand_twist_rad={}),
                          replace(st_tgt, hand_twist_rad={}))
    assert hand_error_deg(no_twist) > 30.0


@pytest.mark.parametrize("rig", ["cmu", "apose", "extra_spine", "biped"])
def test_key_alignments_are_each_keys_alignment(shared_data: Path, rig: str) -> None:
    """The batched per-key alignment equals each key's stance aligned on its own
    (:func:`canonical_alignment` of :func:`key_stances`, itself ``with_hinges`` per key)."""
    m, _ = rigzoo.zoo(shared_data, rig)
    jm = find_joint_map(m.skeleton)
    st = stance_from_rest(m.skeleton, jm)
    lrot = rot.normalize(np.asarray(m.local_rotations[::9][:12], np.float64))
    stances = key_stances(st, jm, lrot, m.skeleton)
    for k in (0, 5):
        one = with_hinges(st, jm, lrot[k : k + 1], m.skeleton)
        assert one.hinges.keys() == stances[k].hinges.keys()
        for name, axis in one.hinges.items():
            assert np.allclose(axis, stances[k].hinges[name], atol=1e-12)
        assert one.hand_twist_rad == pytest.approx(stances[k].hand_twist_rad, abs=1e-12)
    want = np.stack([canonical_alignment(m.skeleton, jm, s) for s in stances])
    got = key_alignments(m.skeleton, jm, st, lrot)
    assert np.allclose(got, want, atol=1e-9)
    assert not np.allclose(got[0], got[5], atol=1e-3)  # the keys' hinges do differ


def _numpy_transfer_rotations(rt: Retargeter, lrot: np.ndarray, fill: np.ndarray,
                              c_tgt: np.ndarray, c_src: np.ndarray) -> np.ndarray:
    """The transfer's rotations as the numpy code the compiled pass replaced computed them."""
    F, tgt = lrot.shape[0], rt.target
    grot_s = rot.fk(lrot, rt.source.offsets, rt.source.parents)[0]
    srcs = np.asarray(rt._sources)
    at = {int(a): k for k, a in enumerate(srcs)}
    mapped = np.array(sorted(rt._recipe))
    a_idx = np.array([at[rt._recipe[j][0]] for j in mapped])
    b_idx = np.array([at[rt._recipe[j][1]] for j in mapped])
    w = np.array([rt._recipe[j][2] for j in mapped])
    d_src = rot.mul_inv(grot_s[:, srcs], c_src[:, srcs])
    d = d_src[:, a_idx]
    shared = w > 0.0
    if shared.any():
        d[:, shared] = rot.slerp(d_src[:, a_idx[shared]], d_src[:, b_idx[shared]],
                                 np.broadcast_to(w[shared], (F, int(shared.sum()))))
    grot = np.empty((F, tgt.num_joints, 4))
    grot[:, mapped] = rot.mul(d, c_tgt[:, mapped])
    for j in rt._bridges:
        p = int(tgt.parents[j])
        grot[:, j] = fill[:, j] if p < 0 else rot.mul(grot[:, p], fill[:, j])
    out = np.array(fill, copy=True)
    par = tgt.parents[mapped]
    child = mapped[par >= 0]
    out[:, child] = rot.inv_mul(grot[:, tgt.parents[child]], grot[:, child])
    out[:, mapped[par < 0]] = grot[:, mapped[par < 0]]
    return rot.normalize(out)


@pytest.mark.parametrize("rig", ["cmu", "ue_root", "twist", "short_spine", "extra_spine"])
def test_compiled_transfer_is_the_numpy_transfer(db: Database, shared_data: Path,
                                                 rig: str) -> None:
    """The compiled transfer pass gives the numpy formulation's rotations bit for bit (or
    within 1e-15 where a shared chain's slerp calls another library's sin and arccos), both
    ways between a zoo rig and the Bandai rig, with per-frame alignments and fills."""
    m, _ = rigzoo.zoo(shared_data, rig)
    rng = np.random.default_rng(7)
    for rt, src in ((Retargeter(m.skeleton, db.skeleton), m),
                    (Retargeter(db.skeleton, m.skeleton), db.clip_motion(0))):
        lrot = np.asarray(src.local_rotations[:31], np.float64)
        F, nt = lrot.shape[0], rt.target.num_joints
        fill = rot.normalize(rng.normal(size=(F, nt, 4)))
        c_tgt = rot.normalize(rt.target_alignment + rng.normal(0, 0.05, (F, nt, 4)))
        c_src = rot.normalize(rt._c_src + rng.normal(0, 0.05, (F, *rt._c_src.shape)))
        got, _ = rt.transfer(lrot, np.zeros((F, 3)), fill, c_tgt, c_src)
        want = _numpy_transfer_rotations(rt, lrot, fill, c_tgt, c_src)
        assert np.abs(got - want).max() < 1e-15
        got, _ = rt.transfer(lrot, np.zeros((F, 3)))  # the defaults: rest fill, own alignments
        want = _numpy_transfer_rotations(rt, lrot, rot.identity((F, nt)),
                                         np.broadcast_to(rt.target_alignment, (F, nt, 4)),
                                         np.broadcast_to(rt._c_src, (F, *rt._c_src.shape)))
        assert np.abs(got - want).max() < 1e-15
    with pytest.raises(ValueError, match="target_alignment has 2 frames"):
        rt.transfer(lrot, np.zeros((F, 3)), None, c_tgt[:2])


def test_slerp_track_is_slerp() -> None:
    """The compiled pose-to-pose slerp the rig path uses is :func:`rot.slerp` within 1e-15,
    opposite hemispheres and (nearly) equal quaternions included; bad shapes are refused."""
    rng = np.random.default_rng(11)
    a = rot.normalize(rng.normal(size=(9, 4)))
    b = rot.normalize(rng.normal(size=(9, 4)))
    b[3], b[4], b[5] = a[3], -a[4], rot.normalize(a[5] + 1e-9)
    t = np.linspace(0.0, 1.0, 31) ** 1.3
    assert np.abs(rot.slerp_track(a, b, t) - rot.slerp(a[None], b[None], t[:, None])).max() < 1e-15
    with pytest.raises(ValueError, match="shape"):
        rot.slerp_track(a, b[:3], t)
