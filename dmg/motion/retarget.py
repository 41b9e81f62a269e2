"""Motion transfer between humanoid skeletons of any topology (world-space rotation deltas).

Each rig's rest pose is aligned once to a canonical T pose: for every joint with a role
(:mod:`dmg.motion.rigmap`) a rotation ``C_j`` (world space, ``(J, 4)`` w-first) takes its
rest frame onto the canonical one, built from two directions: the bone's own (towards its
child in the chain: +Y up the spine, +-X out along the arms, -Y down the legs, +Z from foot
to toe) and a body direction (the hip or shoulder line, +X, or the body's forward, +Z). A
pose is then a world-space *delta* per role, ``D_j = G_j C_j^-1`` (``G_j`` the joint's
global rotation), which means the same on every rig; the target's global rotation is
``D C_target``. Bones point the same way on both rigs, so a T-pose rig and an A-pose rig
exchange motion correctly, and Bandai's rest (every bone along +X) needs nothing special.

- Spine and neck chains of different lengths share their rotation: the target's joint at
  fraction ``u`` of its chain takes the source delta slerped at ``u`` of the source's chain
  (the pelvis at 0, the chest at 1), so the chest is exact and the bend is spread.
- Feet: the toe bone of a flat foot points down by a rig's own angle (ankle height against
  foot length), so a foot's canonical aim is its rig's flat-foot toe direction, not +Z, and
  a flat foot stays flat on the other rig (toes neither in the floor nor lifted). That
  angle and the hip height come from a :class:`Stance`: from a standing rest pose
  (:func:`stance_from_rest`, most DCC rigs) or measured on motion whose feet are down
  (:func:`stance_from_motion`, e.g. a database whose rest is no pose at all, as Bandai's).
- The root translation is the source pelvis position scaled by the hip-height ratio
  (target over source: the pelvis above the lowest foot joint when standing), written
  into the target's motion root so that the target pelvis lands there.
- Target joints without a role (twist bones, fingers, props) keep the rotations given in
  ``fill_lrot`` (the key's, interpolated by the caller) or their rest (identity).
- An optional role one rig lacks: a target clavicle follows the chest, a target toe the
  foot; a source-only one is dropped.

Vectorized over frames; loops over joints only. Construction (once per skeleton pair) does
the alignment; :meth:`Retargeter.transfer` is the cheap per-call part.
"""

from __future__ import annotations

import itertools
import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dmg.motion import rotations as rot
from dmg.motion.jit import Kernel
from dmg.motion.rigmap import SIDES, JointMap, find_joint_map
from dmg.motion.skeleton import Skeleton

log = logging.getLogger(__name__)

_X = np.array([1.0, 0.0, 0.0])
_Y = np.array([0.0, 1.0, 0.0])
_Z = np.array([0.0, 0.0, 1.0])
_EPS = 1e-6


def _norm(v: NDArray[np.float64]) -> float:
    """Length of a 3-vector: ``np.linalg.norm(v)`` bit for bit (it is ``sqrt(v.dot(v))``
    there too) without its checks, which cost most of a rig's alignment otherwise."""
    return math.sqrt(v.dot(v))


def _unit(v: NDArray[np.float64]) -> NDArray[np.float64]:
    n = _norm(v)
    return v / n if n > _EPS else np.zeros(3)


def _cross3(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    """Cross product of two 3-vectors (``np.cross`` costs ~20x more on one pair)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2],
                     a[0] * b[1] - a[1] * b[0]])


def _rest_positions(skeleton: Skeleton) -> NDArray[np.float64]:
    """``(J, 3)`` m, :meth:`Skeleton.rest_global_positions` bit for bit (identity rotations
    leave the offsets as they are: a sum down the hierarchy) without its forward kinematics'
    per-joint rotations, a third of a foreign request's preparation otherwise."""
    off = np.asarray(skeleton.offsets, np.float64)
    p = off.copy()
    for j, par in enumerate(skeleton.parents):
        if par >= 0:
            p[j] = off[j] + p[par]
    return p


def _frame(aim: NDArray[np.float64], sec: NDArray[np.float64]) -> NDArray[np.float64]:
    """Orthonormal basis (columns) with x along ``aim`` and y towards ``sec``."""
    x = _unit(aim)
    z = _unit(_cross3(x, sec))
    y = _cross3(z, x)
    out = np.empty((3, 3))
    out[:, 0], out[:, 1], out[:, 2] = x, y, z
    return out


@dataclass(frozen=True, eq=False)
class Stance:
    """How a rig stands: ``foot_pitch_rad``, the angle of the foot-to-toe bone below the
    horizontal with the sole flat (0 for a rig without toes), ``hip_height_m``, the pelvis
    above the lowest foot joint (metres), and ``reference``, the local rotations ``(J, 4)``
    of a standing pose that fixes each bone's twist (the body's sideways and forward
    directions in every bone's frame); None: the rest pose stands and is the reference."""

    foot_pitch_rad: float
    hip_height_m: float
    reference: NDArray[np.float64] | None = None
    hinges: Mapping[str, NDArray[np.float64]] = field(default_factory=dict)
    # Per side ("l", "r") and "head": the hand's (head's) mean twist (rad) about its bone
    # against the forearm (neck) over the motion measured (:func:`hand_twists`); absent:
    # the rest pose's (zero).
    hand_twist_rad: Mapping[str, float] = field(default_factory=dict)


HINGE_MIN_RAD = np.radians(10.0)  # bends smaller than this do not show a hinge's axis


def hinge_axes(
    jm: JointMap, lrot: NDArray[np.floating]
) -> dict[str, NDArray[np.float64]]:
    """The elbows' and knees' hinge axes (unit ``(3,)`` in the rest frame) measured on local
    rotations ``lrot (F, J, 4)``: the mean direction of the forearm's (shin's) rotation
    vector over the frames where it bends more than :data:`HINGE_MIN_RAD` (they bend one
    way, so the mean also fixes the sign). Keys ``elbow_l``, ``elbow_r``, ``knee_l``,
    ``knee_r``; a joint that never bends is left out.

    The hinge fixes the limb bones' twist anatomically: a rest pose says which way a bone
    points, not which way its elbow bends (CMU's forearm frames are turned 30 degrees from
    a palms-down T pose; Bandai's right arm is mirrored with its frame turned 180)."""
    q = np.asarray(lrot, np.float64)
    out: dict[str, NDArray[np.float64]] = {}
    for s in SIDES:
        for name, role in (("elbow", "forearm"), ("knee", "shin")):
            j = jm.side(role, s)
            assert j is not None
            v = rot.to_scaled_angle_axis(q[:, j])
            v = v[np.linalg.norm(v, axis=-1) > HINGE_MIN_RAD]
            if len(v):
                m = v.mean(axis=0)
                if _norm(m) > 1e-6:
                    out[f"{name}_{s}"] = m / _norm(m)
    return out


def hand_twists(
    skeleton: Skeleton, jm: JointMap, lrot: NDArray[np.floating]
) -> dict[str, float]:
    """Per side (``"l"``, ``"r"``), the circular mean (rad) over ``lrot (F, J, 4)`` of the
    hand's local twist about its bone (the forearm-to-hand rest direction): how far the
    rig's hand usually turns against its forearm (pronation); ``"head"`` likewise for the
    head against the joint below it. The rest pose says nothing about it: Bandai's
    rest lays every bone along +X, CMU's is a T pose, and a hand aligned by the forearm's
    hinge alone came out 15-30 degrees turned on CMU walks (left one way, right the other,
    the same on every clip). Mapping one rig's usual twist onto the other's removes that."""
    q = np.asarray(lrot, np.float64)
    p = _rest_positions(skeleton)
    out: dict[str, float] = {}
    below_head = (*jm.spine, *jm.neck)[-1]
    for s, hand, fore in (*((s, jm.side("hand", s), jm.side("forearm", s)) for s in SIDES),
                          ("head", jm.head, below_head)):
        assert hand is not None and fore is not None
        a = p[hand] - p[fore]
        if _norm(a) < _EPS or q.shape[0] == 0:
            continue
        a = a / _norm(a)
        h = q[:, hand]
        tw = 2.0 * np.arctan2(h[:, 1:] @ a, h[:, 0])
        out[s] = float(np.arctan2(np.mean(np.sin(tw)), np.mean(np.cos(tw))))
    return out


def with_hinges(
    stance: Stance, jm: JointMap, lrot: NDArray[np.floating], skeleton: Skeleton | None = None
) -> Stance:
    """``stance`` with the hinge axes measured on ``lrot (F, J, 4)`` (:func:`hinge_axes`)
    and, given the ``skeleton``, the hands' usual twist (:func:`hand_twists`)."""
    twists = {} if skeleton is None else hand_twists(skeleton, jm, lrot)
    return replace(stance, hinges=hinge_axes(jm, lrot), hand_twist_rad=twists)


def key_stances(
    stance: Stance, jm: JointMap, lrot: NDArray[np.floating], skeleton: Skeleton
) -> list[Stance]:
    """Per pose of ``lrot (K, J, 4)``, ``stance`` with the hinges and hand twists measured
    on that pose alone: ``with_hinges(stance, jm, lrot[k:k+1], skeleton)`` for every ``k``
    (within rounding), in a few array operations instead of some twenty per pose."""
    q = np.asarray(lrot, np.float64)
    K = q.shape[0]
    hinges: list[dict[str, NDArray[np.float64]]] = [{} for _ in range(K)]
    for s in SIDES:
        for name, role in (("elbow", "forearm"), ("knee", "shin")):
            j = jm.side(role, s)
            assert j is not None
            v = rot.to_scaled_angle_axis(q[:, j])
            n = np.sqrt(np.sum(v * v, axis=-1))
            for k in np.flatnonzero((n > HINGE_MIN_RAD) & (n > 1e-6)):
                hinges[k][f"{name}_{s}"] = v[k] / n[k]
    p = _rest_positions(skeleton)
    below_head = (*jm.spine, *jm.neck)[-1]
    twists: list[dict[str, float]] = [{} for _ in range(K)]
    for s, hand, fore in (*((s, jm.side("hand", s), jm.side("forearm", s)) for s in SIDES),
                          ("head", jm.head, below_head)):
        assert hand is not None and fore is not None
        a = p[hand] - p[fore]
        if _norm(a) < _EPS:
            continue
        a = a / _norm(a)
        h = q[:, hand]
        tw = 2.0 * np.arctan2(h[:, 1:] @ a, h[:, 0])
        tw = np.arctan2(np.sin(tw), np.cos(tw))
        for k in range(K):
            twists[k][s] = float(tw[k])
    return [replace(stance, hinges=hinges[k], hand_twist_rad=twists[k]) for k in range(K)]


def _pitch(toe_dir: NDArray[np.float64], up: NDArray[np.float64]) -> NDArray[np.float64]:
    """Angle (rad) of directions ``[..., 3]`` below the plane normal to ``up``."""
    n = np.linalg.norm(toe_dir, axis=-1)
    return np.arcsin(np.clip(-(toe_dir @ up) / np.maximum(n, _EPS), -1.0, 1.0))


def stance_from_rest(skeleton: Skeleton, jm: JointMap) -> Stance:
    """The :class:`Stance` of a rig whose rest pose stands (T or A pose, feet flat)."""
    p = _rest_positions(skeleton)
    up = _unit(p[jm.chest] - p[jm.pelvis])
    pitches, lows = [], []
    for s in SIDES:
        foot, toe = jm.side("foot", s), jm.side("toe", s)
        assert foot is not None
        lows.append(float(p[foot] @ up))
        if toe is not None:
            pitches.append(float(_pitch(p[toe] - p[foot], up)))
            lows.append(float(p[toe] @ up))
    hip = float(p[jm.pelvis] @ up) - min(lows)
    return Stance(float(np.mean(pitches)) if pitches else 0.0, hip if hip > _EPS else 1.0)


def stance_from_motion(
    skeleton: Skeleton, jm: JointMap, lrot: NDArray[np.floating], root: NDArray[np.floating],
    flat: NDArray[np.bool_],
) -> Stance:
    """The :class:`Stance` measured on motion ``lrot (F, J, 4)``, ``root (F, 3)`` m (Y up):
    ``flat (F, 2)`` is True where the left/right foot is flat on the floor (ankle and toe in
    contact). Pitch and hip height are medians over those frames, the reference pose the
    frame with both feet flat whose hip height is nearest the median (the rest pose's
    values where there are no such frames)."""
    rest = stance_from_rest(skeleton, jm)
    lrot = np.asarray(lrot, np.float64)
    _, g = rot.fk(lrot, skeleton.local_positions(np.asarray(root, np.float64)),
                  skeleton.parents)
    flat = np.asarray(flat, bool)
    pitches, hips = [], []
    for k, s in enumerate(SIDES):
        foot, toe = jm.side("foot", s), jm.side("toe", s)
        assert foot is not None
        rows = np.flatnonzero(flat[:, k])
        if rows.size == 0:
            continue
        low = g[rows, foot, 1]
        if toe is not None:
            pitches.append(_pitch(g[rows, toe] - g[rows, foot], _Y))
            low = np.minimum(low, g[rows, toe, 1])
        hips.append(g[rows, jm.pelvis, 1] - low)
    pitch = float(np.median(np.concatenate(pitches))) if pitches else rest.foot_pitch_rad
    hip = float(np.median(np.concatenate(hips))) if hips else rest.hip_height_m
    hinges = hinge_axes(jm, lrot)
    twists = hand_twists(skeleton, jm, lrot)
    both = np.flatnonzero(flat[:, 0] & flat[:, 1])
    if both.size == 0:
        return Stance(pitch, hip, None, hinges, twists)
    low = np.min(g[both][:, [jm.foot_l, jm.foot_r], 1], axis=1)
    best = both[int(np.argmin(np.abs(g[both, jm.pelvis, 1] - low - hip)))]
    return Stance(pitch, hip, lrot[best], hinges, twists)


_ALIGNED: dict[tuple[int, JointMap, int], tuple[Skeleton, Stance, NDArray[np.float64]]] = {}
_ALIGNED_SIZE = 32


def canonical_alignment(
    skeleton: Skeleton, jm: JointMap, stance: Stance | None = None
) -> NDArray[np.float64]:
    """``(J, 4)`` float64: per joint with a role, the world rotation taking its rest frame
    onto the canonical T pose's (:func:`_canonical_alignment`), cached per skeleton, map and
    stance object (a database's rig is aligned once, not per request)."""
    stance = stance or stance_from_rest(skeleton, jm)
    key = (id(skeleton), jm, id(stance))
    hit = _ALIGNED.get(key)
    if hit is not None and hit[0] is skeleton and hit[1] is stance:
        return hit[2]
    out = _canonical_alignment(skeleton, jm, stance)
    if len(_ALIGNED) >= _ALIGNED_SIZE:
        _ALIGNED.pop(next(iter(_ALIGNED)))
    _ALIGNED[key] = (skeleton, stance, out)
    return out


# (rest offsets, parents, root, map, foot pitch) -> the alignment matrices ``(J, 3, 3)`` of a
# rig standing in its rest (no reference pose) without hinges and twists: a keys' rig gets
# its hinges and twists from each request's keys, the rest of its alignment does not change.
_UNHINGED: dict[tuple[bytes, JointMap, float], NDArray[np.float64]] = {}


def _unhinged(skeleton: Skeleton, jm: JointMap, stance: Stance) -> NDArray[np.float64]:
    """The :data:`_UNHINGED` matrices ``(J, 3, 3)`` of a rig standing in its rest (computed
    once per rest offsets, parents, map and foot pitch)."""
    key = (np.asarray(skeleton.offsets, np.float64).tobytes()
           + np.asarray(skeleton.parents, np.int64).tobytes() + bytes([skeleton.root % 256]),
           jm, float(stance.foot_pitch_rad))
    base = _UNHINGED.get(key)
    if base is None:
        base = _alignment_matrices(skeleton, jm, replace(stance, hinges={}, hand_twist_rad={}))
        if len(_UNHINGED) >= _ALIGNED_SIZE:
            _UNHINGED.pop(next(iter(_UNHINGED)))
        _UNHINGED[key] = base
    return base


def _canonical_alignment(
    skeleton: Skeleton, jm: JointMap, stance: Stance
) -> NDArray[np.float64]:
    """``(J, 4)`` float64: per joint with a role, the world rotation taking its rest frame
    onto the canonical T pose's (identity for joints without a role); the feet's canonical
    aim is pitched down by ``stance.foot_pitch_rad``. For a rig standing in its rest, the
    joints that do not depend on the hinges and twists come from :data:`_UNHINGED` (the
    same values: each joint's alignment depends on its own inputs only)."""
    if stance.reference is not None:
        return rot.from_matrix(_alignment_matrices(skeleton, jm, stance))
    base = _unhinged(skeleton, jm, stance)
    only = {jm.head}
    for s in SIDES:
        arm = jm.arm(s)
        only.update(a for a in arm if a != jm.side("clavicle", s))
        only.update(int(j) for j in (jm.side("thigh", s), jm.side("shin", s)) if j is not None)
    return rot.from_matrix(_alignment_matrices(skeleton, jm, stance, base, only))


def _first_nonzero(*vs: NDArray[np.float64]) -> NDArray[np.float64]:
    """The first of ``vs`` that is not (nearly) zero, as a unit vector."""
    for v in vs:
        if _norm(v) > _EPS:
            return _unit(v)
    return _unit(vs[-1])


def _body_dirs(
    q: NDArray[np.float64], jm: JointMap,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Up, hip line (left minus right), shoulder line and forward of positions ``q``."""
    up = _first_nonzero(q[jm.chest] - q[jm.pelvis], q[jm.head] - q[jm.pelvis])
    hips = _first_nonzero(
        q[jm.thigh_l] - q[jm.thigh_r], q[jm.shin_l] - q[jm.shin_r],
        q[jm.foot_l] - q[jm.foot_r],
    )
    shoulders = _first_nonzero(q[jm.upperarm_l] - q[jm.upperarm_r], hips)
    fwd = _unit(_cross3(hips - (hips @ up) * up, up))
    return up, hips, shoulders, fwd


def _alignment_matrices(
    skeleton: Skeleton, jm: JointMap, stance: Stance,
    base: NDArray[np.float64] | None = None, only: set[int] | None = None,
) -> NDArray[np.float64]:
    """The rotation matrices ``(J, 3, 3)`` of :func:`_canonical_alignment`; given ``base``
    and ``only``, the joints in ``only`` computed, the others taken from ``base``."""
    flat_toe = np.array([0.0, -np.sin(stance.foot_pitch_rad), np.cos(stance.foot_pitch_rad)])
    p = _rest_positions(skeleton)
    # Rotation matrices, converted to quaternions in one call at the end (scipy's per-call
    # overhead is most of the cost of a rig's alignment otherwise).
    if base is None:
        mats = np.broadcast_to(np.eye(3), (skeleton.num_joints, 3, 3)).copy()
    else:
        mats = base.copy()

    first_nonzero = _first_nonzero

    # Aims come from the rest offsets (a bone's direction in its own frame); the twist
    # references (body directions) from a standing pose, in each bone's own frame.
    up, hips, shoulders, fwd = _body_dirs(p, jm)
    if stance.reference is None:
        g_ref = rot.identity((skeleton.num_joints,))
        ref_dirs = (up, hips, shoulders, fwd)
    else:
        g_ref, p_ref = rot.fk(np.asarray(stance.reference, np.float64),
                              skeleton.offsets, skeleton.parents)
        ref_dirs = _body_dirs(p_ref, jm)
    up_w, hips_w, shoulders_w, fwd_w = ref_dirs
    body = ((hips_w, _X), (fwd_w, _Z), (up_w, _Y), (shoulders_w, _X))

    def align(j: int, aim_r: NDArray[np.float64], aim_c: NDArray[np.float64],
              sec: tuple[NDArray[np.float64], NDArray[np.float64]],
              hinge: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None) -> None:
        if only is not None and j not in only:
            return
        aim_r = _unit(aim_r)
        # (direction in the bone's rest frame, its canonical direction): the hinge first;
        # a generator, as the first pair nearly always does.
        pairs = (p for p in ([] if hinge is None else [hinge]))
        ref = ((rot.inv_rotate(g_ref[j], w) if stance.reference is not None else w, c)
               for w, c in (sec, *body))
        for sec_r, sec_c in itertools.chain(pairs, ref):
            # A body direction nearly along the bone cannot fix its twist: try the next one.
            if _norm(_cross3(aim_r, _unit(sec_r))) > 0.2 and _norm(
                _cross3(aim_c, sec_c)
            ) > 0.2:
                mats[j] = _frame(aim_c, sec_c) @ _frame(aim_r, sec_r).T
                return
        mats[j] = rot.to_matrix(rot.between(aim_r, aim_c))

    torso = [jm.pelvis, *jm.spine, *jm.neck, jm.head]
    align(jm.pelvis, up, _Y, (hips_w, _X))
    for k, j in enumerate(torso[1:-1], start=1):
        nxt = first_nonzero(*(p[c] - p[j] for c in torso[k + 1 :]), up)
        align(j, nxt, _Y, (shoulders_w, _X))
    head_aim = first_nonzero(p[jm.head] - p[torso[-2]], up)
    align(jm.head, head_aim, _Y, (shoulders_w, _X))
    if "head" in stance.hand_twist_rad and (only is None or jm.head in only):  # as the hands
        mats[jm.head] = mats[jm.head] @ rot.to_matrix(
            rot.from_axis_angle(head_aim, stance.hand_twist_rad["head"]))
    for s, sign in zip(SIDES, (1.0, -1.0), strict=True):
        # Canonical hinges: a left elbow bends the hand forward from +X to +Z, about -Y (a
        # right one about +Y); a knee swings the shin back from -Y to -Z, about +X.
        h = stance.hinges.get(f"elbow_{s}")
        elbow = None if h is None else (h, -sign * _Y)
        h = stance.hinges.get(f"knee_{s}")
        knee = None if h is None else (h, _X)
        arm = jm.arm(s)
        upper = jm.side("upperarm", s)
        for a, b in zip(arm[:-1], arm[1:], strict=True):
            align(a, first_nonzero(p[b] - p[a], sign * shoulders), sign * _X, (fwd_w, _Z),
                  None if a == jm.side("clavicle", s) else elbow)
        hand, fore = jm.side("hand", s), jm.side("forearm", s)
        assert hand is not None and fore is not None and upper is not None
        hand_aim = first_nonzero(p[hand] - p[fore], sign * shoulders)
        align(hand, hand_aim, sign * _X, (fwd_w, _Z), elbow)
        tw = stance.hand_twist_rad.get(s)
        if tw is not None and (only is None or hand in only):
            # The rig's usual hand twist counts as canonical (C <- C T(tw), T about the
            # bone in the rest frame), so one rig's usual hand maps onto the other's.
            mats[hand] = mats[hand] @ rot.to_matrix(rot.from_axis_angle(hand_aim, tw))
        thigh, shin, foot, toe = (jm.side(r, s) for r in ("thigh", "shin", "foot", "toe"))
        assert thigh is not None and shin is not None and foot is not None
        align(thigh, first_nonzero(p[shin] - p[thigh], -up), -_Y, (fwd_w, _Z), knee)
        align(shin, first_nonzero(p[foot] - p[shin], -up), -_Y, (fwd_w, _Z), knee)
        if toe is not None:
            toe_dir = first_nonzero(p[toe] - p[foot], fwd)
            align(foot, toe_dir, flat_toe, (hips_w, _X))
            align(toe, toe_dir, flat_toe, (hips_w, _X))
        else:
            align(foot, first_nonzero(p[foot] - p[shin], -up), -_Y, (fwd_w, _Z))
    return mats


@dataclass(frozen=True, eq=False)
class _KeyRecipe:
    """What :func:`key_alignments` needs of a rig standing in its rest, a function of the rig
    alone: the unhinged matrices ``base (J, 3, 3)``; the hinged joints ``hinge_joints (N,)``
    with their hinge's name, their bone's aim in the rest frame ``aim_r (N, 3)`` (unit), the
    canonical frame of their hinge ``frame_c (N, 3, 3)`` and whether the canonical aim and
    hinge make one (``usable (N,)``); the twisted joints (hands, head) ``twist_joints (M,)``
    with their twist's name and their bone's aim ``twist_aim (M, 3)``."""

    base: NDArray[np.float64]
    hinge_joints: NDArray[np.int64]
    hinge_names: tuple[str, ...]
    aim_r: NDArray[np.float64]
    frame_c: NDArray[np.float64]
    usable: NDArray[np.bool_]
    twist_joints: NDArray[np.int64]
    twist_names: tuple[str, ...]
    twist_aim: NDArray[np.float64]


_RECIPES: dict[tuple[bytes, JointMap, float], _KeyRecipe] = {}


def _key_recipe(skeleton: Skeleton, jm: JointMap, stance: Stance) -> _KeyRecipe:
    """The :class:`_KeyRecipe` of a rig standing in its rest, cached as :func:`_unhinged`."""
    key = (np.asarray(skeleton.offsets, np.float64).tobytes()
           + np.asarray(skeleton.parents, np.int64).tobytes() + bytes([skeleton.root % 256]),
           jm, float(stance.foot_pitch_rad))
    hit = _RECIPES.get(key)
    if hit is not None:
        return hit
    p = _rest_positions(skeleton)
    up, _, shoulders, _ = _body_dirs(p, jm)
    hinged: list[tuple[int, NDArray[np.float64], NDArray[np.float64], NDArray[np.float64],
                       str]] = []
    twisted: list[tuple[int, NDArray[np.float64], str]] = []
    for s, sign in zip(SIDES, (1.0, -1.0), strict=True):
        arm = jm.arm(s)
        for a, b in zip(arm[:-1], arm[1:], strict=True):
            if a != jm.side("clavicle", s):
                hinged.append((a, _first_nonzero(p[b] - p[a], sign * shoulders), sign * _X,
                               -sign * _Y, f"elbow_{s}"))
        hand, fore = jm.side("hand", s), jm.side("forearm", s)
        thigh, shin, foot = (jm.side(r, s) for r in ("thigh", "shin", "foot"))
        assert hand is not None and fore is not None
        assert thigh is not None and shin is not None and foot is not None
        hand_aim = _first_nonzero(p[hand] - p[fore], sign * shoulders)
        hinged.append((hand, hand_aim, sign * _X, -sign * _Y, f"elbow_{s}"))
        twisted.append((hand, hand_aim, s))
        hinged.append((thigh, _first_nonzero(p[shin] - p[thigh], -up), -_Y, _X, f"knee_{s}"))
        hinged.append((shin, _first_nonzero(p[foot] - p[shin], -up), -_Y, _X, f"knee_{s}"))
    torso = [jm.pelvis, *jm.spine, *jm.neck, jm.head]
    twisted.append((jm.head, _first_nonzero(p[jm.head] - p[torso[-2]], up), "head"))
    out = _KeyRecipe(
        base=_unhinged(skeleton, jm, stance),
        hinge_joints=np.array([h[0] for h in hinged], np.int64),
        hinge_names=tuple(h[4] for h in hinged),
        aim_r=np.array([_unit(h[1]) for h in hinged]),
        frame_c=np.array([_frame(h[2], h[3]) for h in hinged]),
        usable=np.array([_norm(_cross3(h[2], h[3])) > 0.2 for h in hinged]),
        twist_joints=np.array([t[0] for t in twisted], np.int64),
        twist_names=tuple(t[2] for t in twisted),
        twist_aim=np.array([t[1] for t in twisted]),
    )
    if len(_RECIPES) >= _ALIGNED_SIZE:
        _RECIPES.pop(next(iter(_RECIPES)))
    _RECIPES[key] = out
    return out


def _cross_n(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    """``np.cross(a, b)`` of ``[..., 3]`` arrays (the same products, in one array)."""
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1]
    out[..., 1] = a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2]
    out[..., 2] = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    return out


def key_alignments(
    skeleton: Skeleton, jm: JointMap, stance: Stance, lrot: NDArray[np.floating]
) -> NDArray[np.float64]:
    """``(K, J, 4)``: :func:`canonical_alignment` of a rig standing in its rest (``stance``
    without a reference pose, :func:`stance_from_rest`) for each of the stances
    :func:`key_stances` measures on the poses ``lrot (K, J, 4)``, within rounding, batched
    over the keys and joints: only the joints the hinges and twists turn (upper arms,
    forearms, hands, thighs, shins, head) differ from the rest's alignment, each by one
    frame built from its hinge (where the pose bends it) and the hand's or head's twist
    (what the rig alone fixes, :class:`_KeyRecipe`, is worked out once per rig)."""
    q = np.asarray(lrot, np.float64)
    K = q.shape[0]
    stances = key_stances(stance, jm, q, skeleton)
    if stance.reference is not None:  # not a rig standing in its rest: one at a time
        return np.stack([canonical_alignment(skeleton, jm, st) for st in stances])
    rec = _key_recipe(skeleton, jm, stance)
    mats = np.broadcast_to(rec.base, (K, *rec.base.shape)).copy()
    # Where a key bends a joint: the frame of its hinge (the first candidate of
    # _alignment_matrices' align); elsewhere the rest's (no hinge) stays.
    zero = np.zeros(3)
    h = np.array([[st.hinges.get(n, zero) for n in rec.hinge_names] for st in stances])
    x = np.broadcast_to(rec.aim_r, h.shape)
    c = _cross_n(x, h)
    cn = np.sqrt(np.sum(c * c, axis=-1))
    ok = (cn > 0.2) & rec.usable
    if ok.any():
        z = c[ok] / cn[ok][:, None]
        frame_r = np.stack([x[ok], _cross_n(z, x[ok]), z], axis=-1)
        sub = mats[:, rec.hinge_joints]
        sub[ok] = np.broadcast_to(rec.frame_c, (*ok.shape, 3, 3))[ok] @ np.swapaxes(
            frame_r, -1, -2)
        mats[:, rec.hinge_joints] = sub
    tw = np.array([[st.hand_twist_rad.get(n, np.nan) for n in rec.twist_names]
                   for st in stances])
    ok = np.isfinite(tw)
    if ok.any():
        aim = np.broadcast_to(rec.twist_aim, (*tw.shape, 3))[ok]
        sub = mats[:, rec.twist_joints]
        sub[ok] = sub[ok] @ rot.to_matrix(rot.from_axis_angle(aim, tw[ok]))
        mats[:, rec.twist_joints] = sub
    return rot.from_matrix(mats)


def _chain_recipe(
    src: list[int], n_tgt: int
) -> list[tuple[int, int, float]]:
    """For each of ``n_tgt`` target chain joints, ``(source a, source b, weight of b)``;
    ``src[0]`` is the chain's base (pelvis or chest, fraction 0), the rest its joints."""
    n_src = len(src) - 1
    out = []
    for k in range(n_tgt):
        x = (k + 1) / n_tgt * n_src
        lo = min(int(np.floor(x + 1e-9)), n_src)
        hi = min(lo + 1, n_src)
        out.append((src[lo], src[hi], float(x - lo) if hi != lo else 0.0))
    return out


def _qmul(aw: float, ax: float, ay: float, az: float,
          bw: float, bx: float, by: float, bz: float) -> tuple[float, float, float, float]:
    """The Hamilton product ``a * b`` of two w-first quaternions given as components, in
    :func:`dmg.motion.rotations.mul`'s operations and order (a helper of
    :data:`_TRANSFER`, compiled into it)."""
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


def _transfer_kernel(grot_s: Any, c_src: Any, srcs: Any, a_idx: Any, b_idx: Any, w: Any,
                     mapped: Any, bridges: Any, parents: Any, c_tgt: Any, fill: Any,
                     out: Any) -> None:
    """The rotation part of :meth:`Retargeter.transfer` per frame ``f`` of ``grot_s (F, Js,
    4)`` (the source's global rotations): deltas ``grot_s[srcs] * inv(c_src[srcs])``, per mapped
    joint its first source's delta or the slerp of both at weight ``w``, times ``c_tgt``;
    bridges from their parents and ``fill``; local rotations into ``out (F, Jt, 4)``
    (``fill`` elsewhere), normalized. ``c_src``, ``c_tgt``, ``fill`` have 1 or F frames. The
    operations are :mod:`dmg.motion.rotations`' in their order."""
    F, S, J = grot_s.shape[0], srcs.shape[0], out.shape[1]
    d = np.empty((S, 4))
    g = np.empty((J, 4))
    for f in range(F):
        fs = f if c_src.shape[0] > 1 else 0
        ft = f if c_tgt.shape[0] > 1 else 0
        ff = f if fill.shape[0] > 1 else 0
        for k in range(S):
            aw, ax, ay, az = (grot_s[f, srcs[k], 0], grot_s[f, srcs[k], 1],
                              grot_s[f, srcs[k], 2], grot_s[f, srcs[k], 3])
            i = srcs[k]
            bw, bx, by, bz = (c_src[fs, i, 0], -c_src[fs, i, 1], -c_src[fs, i, 2],
                              -c_src[fs, i, 3])
            d[k, 0], d[k, 1], d[k, 2], d[k, 3] = _qmul(aw, ax, ay, az, bw, bx, by, bz)
        for m in range(mapped.shape[0]):
            j = mapped[m]
            a, b = a_idx[m], b_idx[m]
            aw, ax, ay, az = d[a, 0], d[a, 1], d[a, 2], d[a, 3]
            if w[m] > 0.0:  # rot.slerp(d[a], d[b], w[m])
                t = w[m]
                qw, qx, qy, qz = d[b, 0], d[b, 1], d[b, 2], d[b, 3]
                dot = aw * qw + ax * qx + ay * qy + az * qz
                if dot < 0.0:
                    qw, qx, qy, qz = -qw, -qx, -qy, -qz
                dot = abs(dot)
                theta = np.arccos(min(max(dot, -1.0), 1.0))
                st = np.sin(theta)
                if st < 1e-6:
                    wa, wb = 1.0 - t, t
                else:
                    wa, wb = np.sin((1.0 - t) * theta) / st, np.sin(t * theta) / st
                rw, rx, ry, rz = (wa * aw + wb * qw, wa * ax + wb * qx, wa * ay + wb * qy,
                                  wa * az + wb * qz)
                n = max(np.sqrt(rw * rw + rx * rx + ry * ry + rz * rz), 1e-12)
                aw, ax, ay, az = rw / n, rx / n, ry / n, rz / n
            bw, bx, by, bz = c_tgt[ft, j, 0], c_tgt[ft, j, 1], c_tgt[ft, j, 2], c_tgt[ft, j, 3]
            g[j, 0], g[j, 1], g[j, 2], g[j, 3] = _qmul(aw, ax, ay, az, bw, bx, by, bz)
        for i in range(bridges.shape[0]):
            j = bridges[i]
            p = parents[j]
            if p < 0:
                for c in range(4):
                    g[j, c] = fill[ff, j, c]
            else:
                aw, ax, ay, az = g[p, 0], g[p, 1], g[p, 2], g[p, 3]
                bw, bx, by, bz = fill[ff, j, 0], fill[ff, j, 1], fill[ff, j, 2], fill[ff, j, 3]
                g[j, 0], g[j, 1], g[j, 2], g[j, 3] = _qmul(aw, ax, ay, az, bw, bx, by, bz)
        for j in range(J):
            for c in range(4):
                out[f, j, c] = fill[ff, j, c]
        for m in range(mapped.shape[0]):
            j = mapped[m]
            p = parents[j]
            if p < 0:
                for c in range(4):
                    out[f, j, c] = g[j, c]
            else:
                aw, ax, ay, az = g[p, 0], -g[p, 1], -g[p, 2], -g[p, 3]
                bw, bx, by, bz = g[j, 0], g[j, 1], g[j, 2], g[j, 3]
                (out[f, j, 0], out[f, j, 1], out[f, j, 2], out[f, j, 3]) = _qmul(
                    aw, ax, ay, az, bw, bx, by, bz)
        for j in range(J):
            q0, q1, q2, q3 = out[f, j, 0], out[f, j, 1], out[f, j, 2], out[f, j, 3]
            n = max(np.sqrt(q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3), 1e-12)
            out[f, j, 0], out[f, j, 1], out[f, j, 2], out[f, j, 3] = q0 / n, q1 / n, q2 / n, q3 / n


def _transfer_signature(t: Any) -> Any:
    f3 = t.Array(t.float64, 3, "C", readonly=True)
    i1 = t.Array(t.int64, 1, "C", readonly=True)
    return t.none(f3, f3, i1, i1, i1, t.Array(t.float64, 1, "C", readonly=True), i1, i1, i1,
                  f3, f3, t.Array(t.float64, 3, "C"))


_TRANSFER = Kernel(_transfer_kernel, _transfer_signature, helpers=(_qmul,))


class Retargeter:
    """Transfers motion from ``source`` to ``target`` (any humanoid topologies).

    Built once per skeleton pair (the maps are found if not given; raises
    :class:`~dmg.motion.rigmap.RigMapError`); :meth:`transfer` is vectorized over frames.

    ``source_stance``/``target_stance``: how each rig stands (:class:`Stance`; default from
    its rest pose). ``root_scale``: the hip-height ratio, target over source.
    """

    def __init__(
        self,
        source: Skeleton,
        target: Skeleton,
        source_map: JointMap | None = None,
        target_map: JointMap | None = None,
        source_stance: Stance | None = None,
        target_stance: Stance | None = None,
    ) -> None:
        self.source = source
        self.target = target
        self.source_map = source_map or find_joint_map(source)
        self.target_map = target_map or find_joint_map(target)
        sm, tm = self.source_map, self.target_map
        s_st = source_stance or stance_from_rest(source, sm)
        t_st = target_stance or stance_from_rest(target, tm)
        self._c_src = canonical_alignment(source, sm, s_st)
        self._c_tgt = canonical_alignment(target, tm, t_st)
        self.root_scale = t_st.hip_height_m / s_st.hip_height_m
        # Per target joint: (source a, source b, weight of b), or absent: no role.
        recipe: dict[int, tuple[int, int, float]] = {tm.pelvis: (sm.pelvis, sm.pelvis, 0.0)}
        j: int
        for j, r in zip(tm.spine, _chain_recipe([sm.pelvis, *sm.spine], len(tm.spine)),
                        strict=True):
            recipe[j] = r
        for j, r in zip(tm.neck, _chain_recipe([sm.chest, *sm.neck], len(tm.neck)),
                        strict=True):
            recipe[j] = r
        recipe[tm.head] = (sm.head, sm.head, 0.0)
        for s in SIDES:
            for role in ("upperarm", "forearm", "hand", "thigh", "shin", "foot"):
                a = sm.side(role, s)
                assert a is not None
                recipe[int(tm.side(role, s))] = (a, a, 0.0)  # type: ignore[arg-type]
            for role, fallback in (("clavicle", sm.chest), ("toe", sm.side("foot", s))):
                tj = tm.side(role, s)
                if tj is not None:
                    src = sm.side(role, s)
                    src = fallback if src is None else src
                    assert src is not None
                    recipe[tj] = (src, src, 0.0)
        self._recipe = recipe
        # Joints without a role whose global rotation a joint with one needs (between it and
        # its mapped parent, e.g. CMU's hip joints); the others (fingers, twist leaves) keep
        # their fill as local rotation, their global one is never used.
        needed: set[int] = set()
        for j in recipe:
            p = int(target.parents[j])
            while p >= 0 and p not in recipe and p not in needed:
                needed.add(p)
                p = int(target.parents[p])
        self._bridges = sorted(needed)
        self._joint_sources: NDArray[np.int64] | None = None
        self._sources = sorted({x for a, b, _ in recipe.values() for x in (a, b)})
        # The transfer's index arrays (:func:`_transfer_kernel`): sources, per mapped joint
        # its two sources (positions in ``sources``) and the weight of the second, the
        # mapped joints, the bridges, the target's parents.
        at = {int(a): k for k, a in enumerate(self._sources)}
        mapped = sorted(recipe)
        self._plan = (
            np.array(self._sources, np.int64),
            np.array([at[recipe[j][0]] for j in mapped], np.int64),
            np.array([at[recipe[j][1]] for j in mapped], np.int64),
            np.array([recipe[j][2] for j in mapped], np.float64),
            np.array(mapped, np.int64), np.array(self._bridges, np.int64),
            np.asarray(target.parents, np.int64),
        )
        # The target's motion root must carry the pelvis (be it or above it).
        if target.root != tm.pelvis and target.root not in _ancestors_of(target, tm.pelvis):
            raise ValueError(
                f"the target's motion root {target.names[target.root]!r} is not the pelvis "
                f"{target.names[tm.pelvis]!r} nor above it"
            )
        log.debug("retargeter %d -> %d joints, root scale %.3f", source.num_joints,
                  target.num_joints, self.root_scale)

    @property
    def target_alignment(self) -> NDArray[np.float64]:
        """``(Jt, 4)``: the target rig's alignment (:func:`canonical_alignment`) in use."""
        return self._c_tgt

    def joint_sources(self) -> NDArray[np.int64]:
        """``(Jt,)`` per target joint, the source joint whose motion carries it: its role's
        (the first of two shared ones), for a joint without a role its nearest ancestor's
        (a twist bone or finger moves with its limb), the source pelvis above them all."""
        if self._joint_sources is None:  # a function of the two rigs: once (per pair's snaps)
            out = np.full(self.target.num_joints, self.source_map.pelvis, dtype=np.int64)
            for j in range(self.target.num_joints):
                r = self._recipe.get(j)
                if r is not None:
                    out[j] = r[0]
                elif self.target.parents[j] >= 0:
                    out[j] = out[int(self.target.parents[j])]
            out.setflags(write=False)
            self._joint_sources = out
        return self._joint_sources

    @property
    def unmapped_target_joints(self) -> tuple[int, ...]:
        """Target joints without a role (they keep ``fill_lrot`` or their rest)."""
        return tuple(j for j in range(self.target.num_joints) if j not in self._recipe)

    def transfer(
        self,
        lrot: NDArray[np.floating],
        root: NDArray[np.floating],
        fill_lrot: NDArray[np.floating] | None = None,
        target_alignment: NDArray[np.floating] | None = None,
        source_alignment: NDArray[np.floating] | None = None,
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The source motion ``lrot (F, Js, 4)``, ``root (F, 3)`` m on the target rig:
        ``(lrot (F, Jt, 4), root (F, 3) m)`` float64. ``fill_lrot (F, Jt, 4)`` or ``(Jt, 4)``:
        local rotations of the target's joints without a role (default: rest, identity);
        its values at joints with a role are ignored. ``target_alignment (F, Jt, 4)``: the
        target's alignment per frame (default :attr:`target_alignment` on every frame), e.g.
        one blended from one key's to the next; ``source_alignment (F, Js, 4)`` likewise
        (e.g. keys each with their own, transferred in one call)."""
        lrot_s = np.asarray(lrot, dtype=np.float64)
        root_s = np.asarray(root, dtype=np.float64)
        F = lrot_s.shape[0]
        src, tgt = self.source, self.target
        # One compiled FK (the bits of rot.fk): the global rotations of every source joint
        # and the source pelvis's position.
        grot_s, gpos_s = rot.fk_compiled(lrot_s, src.local_positions(root_s), src.parents)
        # Every mapped target joint's global rotation: its source delta (slerped along shared
        # chains) times its alignment; the joints without a role between them hang from
        # their parents with their fill; local rotations, normalized. One compiled pass
        # (numpy's per-call overhead was most of a pair's transfer).
        nt = tgt.num_joints
        c_src = (self._c_src[None] if source_alignment is None
                 else np.asarray(source_alignment, np.float64))
        c_tgt = (self._c_tgt[None] if target_alignment is None
                 else np.asarray(target_alignment, np.float64))
        fill = (rot.identity((1, nt)) if fill_lrot is None
                else np.asarray(fill_lrot, np.float64).reshape(-1, nt, 4))
        for name, arr in (("source_alignment", c_src), ("target_alignment", c_tgt),
                          ("fill_lrot", fill)):
            if arr.shape[0] not in (1, F):
                raise ValueError(f"{name} has {arr.shape[0]} frames, the motion {F}")
        out = np.empty((F, nt, 4))
        _TRANSFER(grot_s, np.ascontiguousarray(c_src), *self._plan,
                  np.ascontiguousarray(c_tgt), np.ascontiguousarray(fill), out)
        # Root: put the target pelvis at the scaled source pelvis. A root translation moves
        # the pelvis by the root's parent rotation (static) applied to it, linearly.
        want = self.root_scale * gpos_s[:, self.source_map.pelvis]
        # FK along the chain from the top joint to the pelvis only, root translation 0.
        chain = [self.target_map.pelvis, *_ancestors_of(tgt, self.target_map.pelvis)][::-1]
        g_rot = rot.identity((F,))
        g_pos = np.zeros((F, 3))
        g_par = g_rot
        for j in chain:
            if j == tgt.root:
                g_par = g_rot  # the root's parent frame (static joints above it)
                step = np.zeros(3)
            else:
                step = tgt.offsets[j]
            g_pos = g_pos + rot.rotate(g_rot, np.broadcast_to(step, (F, 3)))
            g_rot = rot.mul(g_rot, out[:, j])
        shift = want - g_pos
        root_t = shift if int(tgt.parents[tgt.root]) < 0 else rot.inv_rotate(g_par, shift)
        return out, root_t


def _ancestors_of(skeleton: Skeleton, j: int) -> list[int]:
    out = []
    p = int(skeleton.parents[j])
    while p >= 0:
        out.append(p)
        p = int(skeleton.parents[p])
    return out
