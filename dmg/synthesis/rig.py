"""Synthesis for keys on any rig and output at any frame rate.

:func:`dmg.synthesis.stream.synthesize` hands a request here when the keys' skeleton has
another topology than the database's or an output ``fps`` other than the database's is
asked for (:func:`needs_rig`). Then, per request:

1. every key is put on both rigs: an explicit pose on the keys' rig is placed (its
   ``placement``) on that rig and retargeted onto the database skeleton
   (:class:`dmg.motion.retarget.Retargeter`); a database frame reference is placed on the
   database rig and retargeted onto the keys' rig;
2. the database-rig keys are synthesized as any request (the same search, blend, refine);
3. each :class:`Segment`, as soon as it is yielded, is transferred back onto the keys' rig
   (joints without a role keep the keys' rotations, slerped from key to key), the
   residual at both keys (the rigs' round trip is not exact where chains differ) is spread
   over the pair so the keys are reproduced exactly, foot skate is cleaned with two-bone IK
   on the keys' own legs, and the pair is resampled to the output rate (slerp/lerp, keys
   exact). The upper body's detail over the slerp of the pair's keys is kept as far as
   the database knows the keys (:func:`detail_weight`). Its diagnostics are recomputed on
   that rig and at that rate.

Segments keep streaming pair by pair.
"""

from __future__ import annotations

import logging
import time
import weakref
from collections.abc import Callable, Collection, Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dmg.index import Database
from dmg.index.reference import clip_thresholds
from dmg.motion import features as feat
from dmg.motion import resample, retarget, snaps
from dmg.motion import rotations as rot
from dmg.motion.contacts import HEIGHT_OFF, detect_contacts, foot_skate_cm_s
from dmg.motion.curves import smoothstep
from dmg.motion.resample import resample_arrays
from dmg.motion.retarget import (
    Retargeter,
    Stance,
    key_alignments,
    stance_from_motion,
    stance_from_rest,
)
from dmg.motion.rigmap import JointMap, RigMapError, find_joint_map
from dmg.motion.roles import JointRoles, leg_length
from dmg.motion.skeleton import Motion, Skeleton
from dmg.synthesis import rig_despike, rig_ik
from dmg.synthesis.diagnostics import PairDiagnostics
from dmg.synthesis.refine import fade_frames
from dmg.synthesis.request import (
    ExplicitPose,
    Keyframe,
    RequestError,
    SynthesisOptions,
    allowed_frames,
)
from dmg.synthesis.rig_ik import clean_foot_skate, two_bone_ik
from dmg.synthesis.search import alignment, place

log = logging.getLogger(__name__)

# The core synthesis on the database rig: (keys, options, skeleton) -> segments.
Core = Callable[[list[Keyframe], SynthesisOptions, Skeleton | None], Iterator[Any]]


def foreign(db: Database, skeleton: Skeleton | None) -> bool:
    """The keys' skeleton has another topology than the database's."""
    return skeleton is not None and skeleton.topology_key() != db.skeleton.topology_key()


def needs_rig(db: Database, skeleton: Skeleton | None, options: SynthesisOptions) -> bool:
    """The request needs this module: a foreign skeleton or an output rate other than the
    database's."""
    fps = options.fps
    return foreign(db, skeleton) or (fps is not None and abs(fps - db.fps) > 1e-9)


def joint_map_of(
    skeleton: Skeleton, overrides: Mapping[str, Any] | None = None, field: str = "skeleton"
) -> JointMap:
    """The skeleton's :class:`JointMap` or a :class:`RequestError` naming ``field`` (the
    joint map's field when overrides were given)."""
    try:
        return find_joint_map(skeleton, overrides)
    except RigMapError as e:
        raise RequestError("joint_map" if overrides else field, str(e)) from None


@dataclass(frozen=True)
class RigPair:
    """The keys' rig against the database's: maps, the keys' roles, the two retargeters
    with the keys' rig standing as its rest says (``rest_stance``, no hinges or hand
    twists: a function of the rig alone) and the database's floor (``db_floor_m (4,)`` m,
    :func:`database_floor`).

    The keys' rig's elbow and knee hinges and usual hand twist (which its rest pose cannot
    tell) are measured on each key's own pose (:meth:`key_alignments`): the key goes onto the
    database rig with them, and a pair comes back with its alignment blended from key a's
    to key b's (:func:`pair_on_rig`). Never on other keys, so every pair is a function of
    its own two keys (``synthesize(pairs=...)`` and the pair cache rely on it)."""

    skeleton: Skeleton
    joint_map: JointMap
    roles: JointRoles
    to_db: Retargeter
    from_db: Retargeter
    db_floor_m: NDArray[np.float64]
    db_clearance_m: tuple[float, float]
    rest_stance: Stance
    floor_m: NDArray[np.float64]  # (4,) its contact joints above its lowest one at rest, m
    db_legs: Legs | None = None  # the database rig cut to its legs (:func:`legs_of`)
    legs: Legs | None = None  # the keys' rig cut to its legs
    # (U,) the keys' rig's upper body: its first spine joint and every joint below it
    upper: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))

    def key_alignments(self, lrot: NDArray[np.floating]) -> NDArray[np.float64]:
        """``(K, J, 4)``: the keys' rig's alignment for each key pose of ``lrot (K, J, 4)``,
        its hinges and hand twists measured on that pose alone
        (:func:`dmg.motion.retarget.key_alignments`). The
        key goes onto the database rig with it (``to_db.transfer(...,
        source_alignment=)``) and comes back with it (``from_db.transfer(...,
        target_alignment=)``); the hip height, hence the root scale, is the rest's."""
        return key_alignments(self.skeleton, self.joint_map, self.rest_stance, lrot)


# (id(db), key rig, overrides) -> (a weak reference to db, its RigPair). The weak reference
# tells a live database from a new one that got a dead one's id, without keeping any index
# alive.
_CACHE: dict[tuple[int, bytes, tuple[Any, ...]], tuple[weakref.ref[Database], RigPair]] = {}
_CACHE_SIZE = 16


def rig_pair(
    db: Database, skeleton: Skeleton, overrides: Mapping[str, Any] | None = None
) -> RigPair:
    """The :class:`RigPair` of ``skeleton`` against ``db``, cached per database, rig and
    overrides (it is a function of them alone)."""
    key = (
        id(db),
        np.asarray(skeleton.offsets).tobytes() + "\0".join(skeleton.names).encode()
        + np.asarray(skeleton.parents).tobytes() + bytes([skeleton.root % 256]),
        tuple(sorted((k, str(v)) for k, v in (overrides or {}).items())),
    )
    hit = _CACHE.get(key)
    if hit is not None and hit[0]() is db:
        return hit[1]
    jm = joint_map_of(skeleton, overrides)
    db_map = joint_map_of(db.skeleton, None, "database skeleton")
    st = database_stance(db, db_map)
    key_st = stance_from_rest(skeleton, jm)
    floor, clearance = database_floor(db)
    out = RigPair(
        skeleton=skeleton,
        joint_map=jm,
        roles=jm.joint_roles(),
        to_db=Retargeter(skeleton, db.skeleton, jm, db_map, key_st, st),
        from_db=Retargeter(db.skeleton, skeleton, db_map, jm, st, key_st),
        db_floor_m=floor,
        db_clearance_m=clearance,
        rest_stance=key_st,
        floor_m=_rest_floor(skeleton, jm.joint_roles()),
        db_legs=legs_of(db.skeleton, db_map.joint_roles()),
        legs=legs_of(skeleton, jm.joint_roles()),
        upper=upper_body(skeleton, jm),
    )
    if len(_CACHE) >= _CACHE_SIZE and key not in _CACHE:
        _CACHE.pop(next(iter(_CACHE)))
    _CACHE[key] = (weakref.ref(db), out)
    return out


STANCE_SAMPLE = 20_000  # database frames measured for its stance (evenly spaced)


def _rest_floor(skeleton: Skeleton, roles: JointRoles) -> NDArray[np.float64]:
    """``(4,)`` m: the contact joints' heights above the lowest of them in the rig's
    standing rest: each joint's height when the rig stands on a floor at 0."""
    h = skeleton.rest_global_positions()[list(roles.contact_joints), 1]
    return np.asarray(h - h.min(), np.float64)


def database_stance(db: Database, db_map: JointMap) -> Stance:
    """How the database's rig stands (:func:`dmg.motion.retarget.stance_from_motion`),
    measured on up to :data:`STANCE_SAMPLE` frames where a foot's ankle and toe are both in
    contact: a database rest need not be a pose (Bandai's bones all point along +X)."""
    step = max(1, db.num_frames // STANCE_SAMPLE)
    rows = np.arange(0, db.num_frames, step)
    con = np.asarray(db.contacts[rows])
    flat = np.stack([con[:, 0] & con[:, 1], con[:, 2] & con[:, 3]], axis=1)
    return stance_from_motion(db.skeleton, db_map, np.asarray(db.local_rotations[rows]),
                              np.asarray(db.root_positions[rows]), flat)


def database_floor(db: Database) -> tuple[NDArray[np.float64], tuple[float, float]]:
    """``(floor (4,), (lowest, highest))`` m, over up to :data:`STANCE_SAMPLE` evenly spaced
    database frames: each contact joint's median height while in contact (where its feet
    stand), and the range of the frames' clearance (their lowest contact joint above its
    floor: a pose standing higher than every frame of the database is on raised ground)."""
    step = max(1, db.num_frames // STANCE_SAMPLE)
    rows = np.arange(0, db.num_frames, step)
    h = np.asarray(db.global_positions[rows][:, list(db.roles.contact_joints), 1], np.float64)
    con = np.asarray(db.contacts[rows], bool)
    floor = np.array([float(np.median(h[con[:, j], j])) if con[:, j].any() else 0.0
                      for j in range(h.shape[1])])
    clear = np.min(h - floor, axis=1)
    return floor, (float(clear.min()), float(clear.max()))


GROUND_MIN_M = 0.01  # ground offsets below this are not tried (a key standing on the floor)


def ground_offsets(
    db: Database, options: SynthesisOptions, lrot: NDArray[np.float64],
    root: NDArray[np.float64], floor_m: NDArray[np.float64], clearance_m: tuple[float, float],
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``(ground (K,), clearance (K,))`` m: how much higher each key ``lrot (K, J, 4)``,
    ``root (K, 3)`` (database rig) stands than the database would have the pose, and the
    height its lowest contact joint keeps above the floor once lowered by that.

    The key's lowest contact joint stands ``c`` above that joint's floor ``floor_m (4,)``;
    lowered by ``c`` onto the floor, its nearest database frame (the request's labels and
    exclusions) has its own lowest joint ``q`` up (a run's flight, a foot lifted: 0 for a
    foot down), so the ground is ``c - q``. It is 0 where the key as it is lies nearer the
    database than lowered (a jump's apex in a database with jumps; asked only where ``c`` is
    within the database's ``clearance_m`` range, which no frame outside it can be). Keys on
    raised ground
    (CMU 03 walks 10-40 cm up on blocks) are otherwise a pose no frame of a flat-floor
    database has: the features keep height, so their nearest frames lie 2-4x farther than
    a floor key's, the trees grow from poor frames and never meet. Each key is judged alone,
    so both pairs at a key see the same key."""
    _, g = rot.fk_compiled(lrot, db.skeleton.local_positions(root), db.skeleton.parents)
    cj = list(db.roles.contact_joints)
    c = np.min(g[:, cj, 1] - floor_m, axis=1)
    ground, clearance = np.zeros(len(c)), c.copy()
    try_at = np.flatnonzero(np.abs(c) > GROUND_MIN_M)
    if try_at.size == 0:
        return ground, clearance
    lifted = g[try_at].copy()
    lifted[..., 1] -= c[try_at, None]
    # As it is, a pose standing beyond every frame's clearance is nowhere near them (and a
    # kd-tree query far from its points is the slow kind: 3 ms against 0.2).
    both = try_at[(c[try_at] >= clearance_m[0]) & (c[try_at] <= clearance_m[1])]
    leg = leg_length(db.skeleton.offsets, db.roles)
    fe = feat.features(np.concatenate([lifted, g[both]]), db.roles, leg)
    nb, d32 = db.knn(fe, 1, labels=options.labels or None, allowed=allowed_frames(db, options))
    d = np.asarray(d32, np.float64).reshape(-1)
    f = np.asarray(nb).reshape(-1)[: try_at.size]
    d_as_is = np.full(try_at.size, np.inf)
    d_as_is[np.searchsorted(try_at, both)] = d[try_at.size :]
    q = np.min(np.asarray(db.global_positions[np.maximum(f, 0)][:, cj, 1], np.float64)
               - floor_m, axis=1)
    low = (d[: try_at.size] < d_as_is) & (f >= 0)
    ground[try_at] = np.where(low, c[try_at] - q, 0.0)
    clearance[try_at] = np.where(low, q, c[try_at])
    return ground, clearance


# --------------------------------------------------------------------------------------------
# How much of the database's detail a pair keeps

# The upper body keeps all of the database path's detail over the slerp of its two keys while
# both keys lie within DETAIL_FULL_BELOW of their nearest database frames, none once one lies
# DETAIL_NONE_ABOVE away, and a share in between (feature distance in leg lengths, the keys
# as the search sees them). Why: a database path is only as near the keys' motion as its
# frames are to the keys. Far keys (CMU 03's slow walk on raised ground, 02's jumps, punches
# and swordplay against a Bandai walk/run index) get a path whose arm swing and head turning
# are the database's own, not the keys' (twice subject 03's): their spectrum is farther from
# the truth than the slerp's. Calibrated on clips outside the cross-rig bench (CMU 02_04 to
# 02_10 cross-rig and 35 Bandai dataset-1 locomotion clips, keys every 1 s against the
# dataset-2 index; the ramp that minimised the mean of both sets' NPSS ratios). Legs and root
# keep the path whole: the feet stand where the search and the foot clean-up put them.
DETAIL_FULL_BELOW = 0.19
DETAIL_NONE_ABOVE = 0.27


def upper_body(skel: Skeleton, jm: JointMap) -> NDArray[np.int64]:
    """``(U,)`` int64: the first spine joint of ``jm`` and every joint below it in ``skel``
    (spine, neck, head, arms, hands and whatever hangs off them), in index order."""
    top = jm.spine[0] if jm.spine else jm.head
    parents = np.asarray(skel.parents)
    inside = np.zeros(skel.num_joints, bool)
    inside[top] = True
    for j in range(skel.num_joints):  # parents may come after children: walk up each joint
        k = j
        while k >= 0 and not inside[k]:
            k = int(parents[k])
        inside[j] = k >= 0
    return np.flatnonzero(inside).astype(np.int64)


def nearest_frame_distance(
    db: Database, options: SynthesisOptions, lrot: NDArray[np.float64],
    root: NDArray[np.float64],
) -> NDArray[np.float64]:
    """``(K,)``: each pose ``lrot (K, J, 4)``, ``root (K, 3)`` m on the database rig against
    its nearest database frame the request may use (labels, exclusions): feature distance
    in leg lengths (:func:`dmg.motion.features.features`, :meth:`Database.knn`)."""
    _, g = rot.fk_compiled(lrot, db.skeleton.local_positions(root), db.skeleton.parents)
    fe = feat.features(g, db.roles, leg_length(db.skeleton.offsets, db.roles))
    nb, d = db.knn(fe, 1, labels=options.labels or None, allowed=allowed_frames(db, options))
    # No frame allowed (a label nothing has): nothing to measure by, keep the detail.
    return np.where(np.asarray(nb).reshape(-1) >= 0, np.asarray(d, np.float64).reshape(-1), 0.0)


def detail_weight(nearest_a: float, nearest_b: float) -> float:
    """The share in [0, 1] of the database path's upper-body detail a pair keeps, from its
    keys' nearest database frames (feature distances in leg lengths): 1 up to
    :data:`DETAIL_FULL_BELOW` for the farther key, 0 from :data:`DETAIL_NONE_ABOVE`, linear
    in between."""
    d = max(nearest_a, nearest_b)
    return float(np.clip((DETAIL_NONE_ABOVE - d) / (DETAIL_NONE_ABOVE - DETAIL_FULL_BELOW),
                         0.0, 1.0))


def keep_detail(
    lrot: NDArray[np.float64], joints: NDArray[np.int64], weight: float
) -> NDArray[np.float64]:
    """``lrot (n + 1, J, 4)`` of one pair (first and last frame its keys) with the detail of
    ``joints`` over the slerp of the keys scaled by ``weight``: each of those local
    rotations becomes ``slerp * (slerp^-1 * lrot)^weight`` (a slerp from the keys' slerp
    towards the frame), so the keys stay exact (the detail is the identity there),
    ``weight`` 1 leaves the pair as it is and 0 gives the slerp."""
    if weight >= 1.0 or joints.size == 0:
        return lrot
    n = lrot.shape[0] - 1
    sub = lrot[:, joints]
    lin = rot.slerp_track(sub[0], sub[-1], np.linspace(0.0, 1.0, n + 1))
    out = lrot.copy()
    out[:, joints] = rot.slerp(lin, sub, np.asarray(weight))
    return out


# --------------------------------------------------------------------------------------------
# Keys on both rigs


@dataclass(frozen=True)
class _RigKey:
    lrot: NDArray[np.float64]  # (Jt, 4) on the keys' rig, placed
    root: NDArray[np.float64]  # (3,) m
    gpos: NDArray[np.float64]  # (Jt, 3) m
    align: NDArray[np.float64] | None = None  # (Jt, 4) the keys' rig's alignment at this key
    lift_m: float = 0.0  # the ground's height under the key on its rig, if it was lowered
    # Its nearest database frame, as the search sees the key (on the database rig, lowered):
    # feature distance in leg lengths; 0 for a database frame (:func:`detail_weight`).
    nearest: float = 0.0


def _placed(
    skel: Skeleton, roles: JointRoles, lrot: NDArray[np.float64], root: NDArray[np.float64],
    k: Keyframe,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """A pose with the key's placement applied (as the core does on the database rig):
    ``(lrot (J, 4), root (3,))``."""
    lrot = np.array(lrot, np.float64)
    root = np.array(root, np.float64)
    if k.placement is not None:
        _, gpos = rot.fk_compiled(lrot, skel.local_positions(root), skel.parents)
        theta, shift = alignment(
            gpos, np.array([k.placement.x_m, 0.0, k.placement.z_m]), k.placement.heading_rad,
            roles,
        )
        lrot[skel.root] = rot.mul(rot.from_yaw(np.array(theta)), lrot[skel.root])
        root = place(root, theta, shift)
    return lrot, root


def _keys_on_both(
    db: Database, rig: RigPair | None, keyframes: Sequence[Keyframe], skeleton: Skeleton,
    options: SynthesisOptions, needed: Collection[int] | None = None,
) -> tuple[list[Keyframe], list[_RigKey]]:
    """The database-rig keys (explicit poses, placed, no placement left) and the placed keys
    on the keys' rig. ``rig`` None: the same topology (only the rate differs). A key
    retargeted onto the database rig goes with its own hinges (:meth:`RigPair.key_alignments`) and
    is lowered onto its floor by :func:`ground_offsets` (the transfer back and the keys'
    residual put the height back: the pair between two raised keys stays raised).
    ``needed``: the keys the pairs to compute use (default all); the others only get a
    stand-in of the right shape (the rig's rest alignment, not lowered)."""
    K = len(keyframes)
    db_lrot = np.empty((K, db.num_joints, 4))
    db_root = np.empty((K, 3))
    t_lrot = np.empty((K, skeleton.num_joints, 4))
    t_root = np.empty((K, 3))
    from_db = [i for i, k in enumerate(keyframes) if k.clip is not None]
    to_db = [i for i, k in enumerate(keyframes) if k.clip is None]
    work = [i for i in to_db if needed is None or i in needed]
    roles = db.roles if rig is None else rig.roles
    for i, k in enumerate(keyframes):
        if k.clip is not None:
            f = int(db.clip_starts[db.clip_index(k.clip)]) + int(k.frame or 0)
            db_lrot[i], db_root[i] = _placed(
                db.skeleton_of(f), db.roles, np.asarray(db.local_rotations[f], np.float64),
                np.asarray(db.root_positions[f], np.float64), k,
            )
        else:
            assert k.pose is not None
            t_lrot[i], t_root[i] = _placed(
                skeleton, roles, rot.normalize(np.asarray(k.pose.local_rotations, np.float64)),
                np.asarray(k.pose.root_position, np.float64), k,
            )
    if rig is None:
        t_lrot[from_db], t_root[from_db] = db_lrot[from_db], db_root[from_db]
        db_lrot[to_db], db_root[to_db] = t_lrot[to_db], t_root[to_db]
    else:
        if from_db:  # the rig's rest stance: there is no pose on the rig to measure
            t_lrot[from_db], t_root[from_db] = rig.from_db.transfer(db_lrot[from_db],
                                                                    db_root[from_db])
        align = np.broadcast_to(rig.from_db.target_alignment, (K, *t_lrot.shape[1:])).copy()
        rest = [i for i in to_db if i not in work]
        if rest:
            db_lrot[rest], db_root[rest] = rig.to_db.transfer(t_lrot[rest], t_root[rest])
        if work:  # each key with its own hinges and hand twists, in one transfer
            align[work] = rig.key_alignments(t_lrot[work])
            db_lrot[work], db_root[work] = rig.to_db.transfer(
                t_lrot[work], t_root[work], source_alignment=align[work])
    _, g = rot.fk_compiled(t_lrot, skeleton.local_positions(t_root), skeleton.parents)
    lift = np.zeros(K)
    if rig is not None and work:
        off, clear = ground_offsets(db, options, db_lrot[work], db_root[work],
                                    rig.db_floor_m, rig.db_clearance_m)
        db_root[work, 1] -= off
        # The ground under a lowered key on its own rig: as high as both rigs say. On the
        # database rig it is the offset (scaled), which also holds the transfer's height
        # error (a flat-floor CMU key comes out up to 5 cm off the Bandai floor: no ground
        # to follow); on the keys' rig its lowest contact joint above that joint's standing
        # height, less its match's clearance, which counts a foot lifted in push-off as
        # ground (the rigs' toe joints sit at other heights: 1 cm on CMU, 4 on Bandai).
        cj = list(rig.roles.contact_joints)
        scale = rig.from_db.root_scale
        own = np.min(g[work][:, cj, 1] - rig.floor_m, axis=1) - clear * scale
        db_says = off * scale
        agree = np.sign(own) == np.sign(db_says)
        lift[work] = np.where(agree, np.sign(own) * np.minimum(np.abs(own), np.abs(db_says)),
                               0.0)
        # Within a foot's contact height of the floor is the floor (a heel lifted, a run's
        # flight: not ground to follow).
        lift[np.abs(lift) < HEIGHT_OFF * leg_length(skeleton.offsets, rig.roles)] = 0.0
    nearest = np.zeros(K)
    if rig is not None and work:
        nearest[work] = nearest_frame_distance(db, options, db_lrot[work], db_root[work])
    db_keys = [replace(k, clip=None, frame=None, placement=None,
                       pose=ExplicitPose(root_position=db_root[i], local_rotations=db_lrot[i]))
               for i, k in enumerate(keyframes)]
    rig_keys = [_RigKey(t_lrot[i], t_root[i], g[i], None if rig is None else align[i],
                        float(lift[i]), float(nearest[i])) for i in range(K)]
    return db_keys, rig_keys


# --------------------------------------------------------------------------------------------
# One pair back on the keys' rig


def _exact_keys(
    lrot: NDArray[np.float64], root: NDArray[np.float64], ka: _RigKey, kb: _RigKey
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Spread the residual at both keys over the pair (a displacement map, smooth), so the
    first and last frames are the keys. Shapes ``(n + 1, J, 4)``, ``(n + 1, 3)``."""
    n = lrot.shape[0] - 1
    s = smoothstep(np.linspace(0.0, 1.0, n + 1))
    off_a = rot.mul_inv(ka.lrot, lrot[0])
    off_b = rot.mul_inv(kb.lrot, lrot[-1])
    off = rot.slerp_track(off_a, off_b, s)
    lrot = rot.mul(off, lrot)
    root = root + (1.0 - s)[:, None] * (ka.root - root[0]) + s[:, None] * (kb.root - root[-1])
    lrot[0], root[0] = ka.lrot, ka.root
    lrot[-1], root[-1] = kb.lrot, kb.root
    return lrot, root


def _on_ground(
    root: NDArray[np.float64], ka: _RigKey, kb: _RigKey, s: NDArray[np.float64], fps: float
) -> NDArray[np.float64]:
    """``root (n + 1, 3)`` m raised onto the ground under the keys (their ``lift_m``, blended
    by ``s (n + 1,)`` from key a to key b), then each key's remaining height error (the
    transfer's, e.g. a foot longer on one rig) faded in near its key only, over
    :func:`dmg.synthesis.refine.fade_frames` frames: spread over the pair it would sink or
    float the feet mid-pair by the mean of both keys' errors."""
    n = root.shape[0] - 1
    root = root.copy()
    root[:, 1] += (1.0 - s) * ka.lift_m + s * kb.lift_m
    t = np.arange(n + 1, dtype=np.float64)
    for err, dist in ((ka.root[1] - root[0, 1], t), (kb.root[1] - root[-1, 1], n - t)):
        width = min(fade_frames(float(err), fps), n)
        if width > 0:
            root[:, 1] += err * (1.0 - smoothstep(np.clip(dist / width, 0.0, 1.0)))
    return root


TOE_SOFT_M = 0.005  # a lift below this (m) is eased in quadratically (no kink where it starts)


def keep_foot_clearance(
    skel: Skeleton, roles: JointRoles, lrot: NDArray[np.float64], root: NDArray[np.float64],
    want_m: NDArray[np.float64], floor_m: NDArray[np.float64], fps: float,
    fk: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None,
) -> NDArray[np.float64]:
    """``lrot (F, J, 4)`` (``fk``: its global rotations and positions, if at hand) with each
    leg lifted (two-bone IK on hip and knee, the foot's
    world rotation kept) where one of its contact joints (``roles.contact_joints``: left
    ankle, toe, right ankle, toe) stands lower than ``want_m (F, 4)`` m above its floor
    ``floor_m (4,)`` (NaN: that joint is left out); none at the first and last frame
    (keys), faded in from them over :func:`dmg.synthesis.refine.fade_frames` of the lift
    there (``fps``).

    The transfer copies the foot's rotation, not its joints' clearance: rigs put the ankle
    and toe joints at other places in the foot (CMU's toe at the sole, Bandai's 4 cm up a
    foot pitched 40 degrees), so the same swing passes a CMU toe 2 cm nearer the floor than
    the Bandai one it copies (on Bandai walks transferred onto CMU, p10 of the swing toe's
    height 1 cm against 3) and the feet skim the floor."""
    out = lrot.copy()
    grot, gpos = fk or rot.fk_compiled(lrot, skel.local_positions(root), skel.parents)
    n = lrot.shape[0] - 1
    t = np.arange(n + 1, dtype=np.float64)
    legs = []
    cj = list(roles.contact_joints)
    for k, (hip, knee, ankle) in enumerate((
            (roles.left_upleg, roles.left_knee, roles.left_foot),
            (roles.right_upleg, roles.right_knee, roles.right_foot))):
        mine = [c for c in (2 * k, 2 * k + 1) if np.isfinite(floor_m[c])]
        if not mine:
            continue
        rise = np.max(np.stack([floor_m[c] + want_m[:, c] - gpos[:, cj[c], 1]
                                for c in mine]), axis=0)
        # Only ever raised (a toe higher than the database's is no skate), C1 from 0 up.
        e = TOE_SOFT_M
        rise = np.where(rise <= 0.0, 0.0, np.where(rise < e, rise * rise / (2 * e),
                                                    rise - e / 2))
        w = np.ones(n + 1)
        for end, dist in ((0, t), (n, n - t)):
            width = max(fade_frames(float(rise[end]), fps), 1)
            w = np.minimum(w, smoothstep(np.clip(dist / width, 0.0, 1.0)))
        legs.append((hip, knee, ankle, rise * w))
    if not legs:
        return out
    hips, knees, ankles = (np.array([leg[c] for leg in legs]) for c in range(3))
    lift = np.stack([leg[3] for leg in legs], axis=1)
    # Only the frames with a lift (the IK leaves a target on its own ankle as it is, within
    # ~1e-16): the keys and most of the stance are not solved at all.
    f = np.flatnonzero((lift > 0.0).any(axis=1) & (t > 0) & (t < n))
    if f.size == 0:
        return out
    target = gpos[f][:, ankles]
    target[..., 1] += lift[f]
    parents = skel.parents[hips]
    g_par = grot[f][:, parents]
    hip_l, knee_l = two_bone_ik(g_par, gpos[f][:, hips], gpos[f][:, knees], gpos[f][:, ankles],
                                target, lrot[f][:, hips], lrot[f][:, knees])
    knee_g = rot.mul(rot.mul(g_par, hip_l), knee_l)
    rows = out[f]
    rows[:, hips], rows[:, knees] = hip_l, knee_l
    rows[:, ankles] = rot.inv_mul(knee_g, grot[f][:, ankles])
    out[f] = rows
    return out


@dataclass(frozen=True)
class Legs:
    """A rig cut to its legs and the joints above them up to the first joint (``joints``,
    indices into the rig, in order): the foot clean-up changes only the legs' rotations and
    the root's height, and its forward kinematics cost per joint (CMU: 11 joints of 31)."""

    joints: NDArray[np.int64]
    skeleton: Skeleton
    roles: JointRoles


def legs_of(skel: Skeleton, roles: JointRoles) -> Legs | None:
    """The :class:`Legs` of ``skel``; None when its motion root is not above the legs (the
    clean-up then runs on the whole rig)."""
    keep: set[int] = set()
    for j in (roles.left_upleg, roles.left_knee, roles.left_foot, roles.left_toe,
              roles.right_upleg, roles.right_knee, roles.right_foot, roles.right_toe):
        while j >= 0 and j not in keep:
            keep.add(j)
            j = int(skel.parents[j])
    if skel.root not in keep:
        return None
    joints = np.array(sorted(keep), np.int64)
    new = {int(j): k for k, j in enumerate(joints)}
    parents = np.array([new.get(int(skel.parents[j]), -1) for j in joints], np.int32)
    sub = Skeleton(tuple(skel.names[j] for j in joints), parents, skel.offsets[joints],
                   root=new[skel.root])
    # Roles outside the legs (hips, head, hands) are unused by the clean-up: the root.
    far = {f: new.get(getattr(roles, f), new[skel.root]) for f in JointRoles.__dataclass_fields__}
    return Legs(joints, sub, JointRoles(**far))


@dataclass(frozen=True)
class RigRequest:
    """A request resolved for :func:`pair_on_rig`: the keys' rig (``rig`` None: the
    database's own, only resampled), the output ``fps``, the keys on that rig, their frames
    on the output timeline, the contact joints and the leg (m); ``db_keys``: the keys on the
    database rig as the core holds them (explicit poses)."""

    db_fps: float
    skeleton: Skeleton
    rig: RigPair | None
    roles: JointRoles
    fps: float
    keys: tuple[_RigKey, ...]
    key_frames: NDArray[np.int64]
    contact: tuple[int, ...]
    leg_m: float
    db_keys: tuple[Keyframe, ...]
    legs: Legs | None = None

    def db_key_frame(self, i: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Key ``i`` on the database rig as the core's segments carry it (normalized, float32
        values): ``(lrot (Jdb, 4), root (3,))``."""
        pose = self.db_keys[i].pose
        assert pose is not None
        lrot = rot.normalize(np.asarray(pose.local_rotations, np.float64))
        root = np.asarray(pose.root_position, np.float64)
        return (lrot.astype(np.float32).astype(np.float64),
                root.astype(np.float32).astype(np.float64))


def prepare(
    db: Database,
    keyframes: Sequence[Keyframe],
    options: SynthesisOptions,
    skeleton: Skeleton | None,
    joint_map: Mapping[str, Any] | None = None,
    pairs: Collection[int] | None = None,
) -> tuple[RigRequest, list[Keyframe]]:
    """The :class:`RigRequest` and the keys on the database rig (explicit, placed), worked
    out fully for the keys of ``pairs`` (default all pairs)."""
    skel = skeleton or db.skeleton
    rig = rig_pair(db, skel, joint_map) if foreign(db, skel) else None
    roles = db.roles if rig is None else rig.roles
    fps = float(options.fps if options.fps is not None else db.fps)
    needed = None if pairs is None else {j for i in pairs for j in (int(i), int(i) + 1)}
    db_keys, rig_keys = _keys_on_both(db, rig, keyframes, skel, options, needed)
    times = np.array([k.time_s for k in keyframes])
    req = RigRequest(
        db_fps=db.fps, skeleton=skel, rig=rig, roles=roles, fps=fps, keys=tuple(rig_keys),
        key_frames=np.round((times - times[0]) * fps).astype(np.int64),
        contact=tuple(roles.contact_joints), leg_m=leg_length(skel.offsets, roles),
        db_keys=tuple(db_keys), legs=legs_of(skel, roles) if rig is None else rig.legs,
    )
    return req, db_keys


def pair_on_rig(
    req: RigRequest, i: int, lrot_db: NDArray[np.float64], root_db: NDArray[np.float64],
    contacts_db: NDArray[np.bool_] | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Pair ``i`` of the database-rig synthesis, ``lrot_db (n + 1, Jdb, 4)`` and ``root_db
    (n + 1, 3)`` m from key a to key b, on the keys' rig at the output rate: transferred
    (joints without a role slerped from key to key), the keys' residual spread, foot skate
    cleaned with IK on the rig's legs, resampled; the keys exact. Returns ``(lrot (m + 1,
    J, 4), root (m + 1, 3))`` float64. ``contacts_db (n + 1, 4)``: the database path's foot
    contacts (:attr:`Segment.contacts`); the feet are pinned on the rig where the path has
    them down, whatever their height (CMU 03 walks on raised ground the database's flat
    floor never has: a floor from the keys then misses its steps). None: detected on the
    rig against the floor of the pair's two keys (each contact joint's lower height)."""
    skel, rig = req.skeleton, req.rig
    ka, kb = req.keys[i], req.keys[i + 1]
    n_db = lrot_db.shape[0] - 1
    if rig is None:
        lrot, root = lrot_db, root_db
    else:
        # Joints without a role are slerped from key to key; the transfer ignores the fill
        # of the others (most of the rig), so only theirs is computed.
        fill = np.repeat(ka.lrot[None], n_db + 1, axis=0)
        free = list(rig.from_db.unmapped_target_joints)
        if free:
            s = np.linspace(0.0, 1.0, n_db + 1)
            fill[:, free] = rot.slerp_track(ka.lrot[free], kb.lrot[free], s)
        # The keys' rig's alignment goes from key a's to key b's (hinges and hand twists
        # measured on each key alone), so each key comes back as it went.
        s = smoothstep(np.linspace(0.0, 1.0, n_db + 1))
        assert ka.align is not None and kb.align is not None
        align = rot.slerp_track(ka.align, kb.align, s)
        lrot, root = rig.from_db.transfer(lrot_db, root_db, fill, align)
        root = _on_ground(root, ka, kb, s, req.db_fps)
        lrot, root = _exact_keys(lrot, root, ka, kb)
        if contacts_db is not None and contacts_db.shape == (n_db + 1, len(req.contact)):
            con = np.asarray(contacts_db, bool)
        else:
            _, g = rot.fk_compiled(lrot, skel.local_positions(root), skel.parents)
            cj = list(req.contact)
            floor = np.minimum(ka.gpos[cj, 1], kb.gpos[cj, 1])
            con = detect_contacts(g, req.db_fps, cj, req.leg_m, floor)
        legs = req.legs
        sub_skel, sub_roles = (skel, req.roles) if legs is None else (legs.skeleton,
                                                                       legs.roles)
        cols = slice(None) if legs is None else legs.joints
        sub, root, fk = clean_foot_skate(sub_skel, sub_roles, lrot[:, cols], root, con,
                                         [0, n_db], req.db_fps)
        want, floor = _foot_clearance(rig, lrot_db, root_db, con, sub_roles, fk[1], s, ka, kb)
        lrot[:, cols] = keep_foot_clearance(sub_skel, sub_roles, sub, root, want, floor,
                                            req.db_fps, fk)
    n_out = int(req.key_frames[i + 1] - req.key_frames[i])
    if n_out != n_db:
        lrot, root = resample_arrays(rot.unroll_track(lrot), root,
                                     np.linspace(0.0, n_db, n_out + 1))
    lrot = rot.normalize_compiled(lrot)
    lrot[0], root[0] = ka.lrot, ka.root
    lrot[-1], root[-1] = kb.lrot, kb.root
    if rig is not None:
        lrot = keep_detail(lrot, rig.upper, detail_weight(ka.nearest, kb.nearest))
    return lrot, root


def _foot_clearance(
    rig: RigPair, lrot_db: NDArray[np.float64], root_db: NDArray[np.float64],
    con: NDArray[np.bool_], roles: JointRoles, g: NDArray[np.float64],
    s: NDArray[np.float64], ka: _RigKey, kb: _RigKey,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """For :func:`keep_foot_clearance` on one pair whose rig positions are ``g (n + 1, J,
    3)``: ``(want (n + 1, 4), floor (4,))`` m, the
    database path's contact joints above their floor scaled to the keys' rig (hip-height
    ratio), and the rig's floors: each contact joint's lowest height where the contacts
    ``con`` have it down (less the ground under the keys), NaN where it never is. So the
    feet stand as the transfer puts them and only the swing's clearance is the
    database's."""
    db_legs = rig.db_legs
    if db_legs is None:
        db_skel, db_roles = rig.to_db.target, rig.to_db.target_map.joint_roles()
    else:  # the legs alone: their heights are all it needs
        db_skel, db_roles, lrot_db = db_legs.skeleton, db_legs.roles, lrot_db[:, db_legs.joints]
    _, g_db = rot.fk_compiled(lrot_db, db_skel.local_positions(root_db), db_skel.parents)
    want = (g_db[:, list(db_roles.contact_joints), 1] - rig.db_floor_m) * rig.from_db.root_scale
    ground = (1.0 - s) * ka.lift_m + s * kb.lift_m
    h = g[:, list(roles.contact_joints), 1] - ground[:, None]
    floor = np.full(4, np.nan)
    for c in range(4):
        if con[:, c].any():
            floor[c] = float(np.min(h[con[:, c], c]))
    return want + ground[:, None], floor


def synthesize_on_rig(
    db: Database,
    keyframes: Sequence[Keyframe],
    options: SynthesisOptions,
    skeleton: Skeleton | None,
    core: Core,
    joint_map: Mapping[str, Any] | None = None,
    pairs: Collection[int] | None = None,
) -> Iterator[Any]:
    """Segments on ``skeleton`` (default the database's) at ``options.fps`` (default the
    database's rate); ``core`` runs the database-rig synthesis (the stream's own
    ``synthesize`` with the same database, stop event, search parameters and the same
    ``pairs``: each pair on the rig depends only on its own two keys, like the core's, and
    only the keys of ``pairs`` are worked out). ``joint_map``: role overrides of the keys'
    rig (:func:`dmg.motion.rigmap.find_joint_map`). Yields the stream's ``Segment`` type."""
    req, db_keys = prepare(db, keyframes, options, skeleton, joint_map, pairs)
    skel, fps, kf_out = req.skeleton, req.fps, req.key_frames
    prev_g: NDArray[np.float64] | None = None  # the previous pair's frames on the rig
    prev_i = -2
    for seg in core(db_keys, replace(options, fps=None), db.skeleton):
        t0 = time.perf_counter()
        i = int(seg.pair_index)
        m = seg.motion
        lrot_db = np.asarray(m.local_rotations, np.float64)
        root_db = np.asarray(m.root_positions, np.float64)
        if i > 0:  # the core's segment starts after key a: the key, as the core holds it
            lrot_a, root_a = req.db_key_frame(i)
            lrot_db = np.concatenate([lrot_a[None], lrot_db])
            root_db = np.concatenate([root_a[None], root_db])
        ka, kb = req.keys[i], req.keys[i + 1]
        lrot, root = pair_on_rig(req, i, lrot_db, root_db, seg.contacts)
        n_out = lrot.shape[0] - 1
        # The transfer and the rig's own foot clean-up add spikes of their own (h10g).
        thr = _rig_thresholds(db, req.rig, seg.diagnostics)
        lrot, root = _remove_snaps(skel, lrot, root, thr, fps)
        _, g = rot.fk_compiled(lrot, skel.local_positions(root), skel.parents)
        d: PairDiagnostics = seg.diagnostics
        # The snaps at key a are measured with the previous pair's frames when it was computed
        # in this run (as the core's diagnostics).
        found = _snaps_on_rig(thr, g, prev_g if prev_i == i - 1 else None, fps)
        prev_g, prev_i = g, i
        diag = replace(
            d,
            snap_frames=found.count,
            snap_joint=skel.names[found.worst_joint] if found.count else "",
            snap_ratio=round(found.worst_ratio, 3),
            snap_at=tuple(int(f) + int(kf_out[i]) for f in found.frames),
            frames=n_out + 1,
            foot_skate_cm_s=round(foot_skate_cm_s(g, fps, list(req.contact)), 3),
            key_error_m=float(max(np.abs(g[0] - ka.gpos).max(), np.abs(g[-1] - kb.gpos).max())),
            ms=round(d.ms + (time.perf_counter() - t0) * 1000, 2),
        )
        first = 0 if i == 0 else 1
        motion = Motion(
            skeleton=skel,
            local_rotations=lrot[first:].astype(np.float32),
            root_positions=root[first:].astype(np.float32),
            fps=fps,
            name=m.name,
        )
        yield replace(seg, start_frame=int(kf_out[i]) + first, motion=motion, diagnostics=diag)


def _extended(x: NDArray[np.float64], pad: int) -> NDArray[np.float64]:
    """``x (F, ...)`` with ``pad`` frames before and after, continuing each end's last
    step linearly (unrolled quaternion components too: a step is a few degrees at most)."""
    j = np.arange(pad, 0, -1, dtype=np.float64).reshape(-1, *([1] * (x.ndim - 1)))
    head = x[0] + j * (x[0] - x[1])
    tail = x[-1] + j[::-1] * (x[-1] - x[-2])
    return np.concatenate([head, x, tail])


def _remove_snaps(
    skel: Skeleton, lrot: NDArray[np.float64], root: NDArray[np.float64],
    thresholds: NDArray[np.float64], fps: float,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """:func:`refine.remove_snaps` (compiled: :func:`rig_despike.remove_snaps`) on one pair
    ``lrot (F, J, 4)``, ``root (F, 3)`` m with its two keys (first and last frame) exact,
    seen with each end continued at its own velocity.

    Why: alone, the pass smooths a pair as if the motion stopped at its ends (the Gaussian
    repeats the end frame), so near a key the eased frames slow down towards the key and
    speed up again after it in the next pair. At 120 fps the snap metric's second
    difference (stride 4) spans both pairs there and sees that dip as a spike (h15g: 6 of
    CMU 03_04's 9 snap frames). The continuation needs nothing from the neighbouring pair,
    so each pair stays independent of the others."""
    if lrot.shape[0] < 3:
        return lrot, root
    # The second difference at a key spans `s` frames each side: with `s` frames of
    # continuation the pass measures the frames at and beside each key, and the frame its
    # Gaussian repeats lies `s` frames past the key instead of on it. (Continuing over the
    # widest window of the pass, 2.5 sigma of its last round, gave the same snaps on the
    # cross-rig bench at a higher cost: 2.1 against 1.3 ms per pair, mean.)
    pad = snaps.stride(fps)
    n = lrot.shape[0] - 1
    ql = rot.unroll_track(lrot)
    ext_l = rot.normalize_compiled(_extended(ql, pad))
    ext_r = _extended(root, pad)
    out_l, out_r = rig_despike.remove_snaps(skel, ext_l, ext_r, thresholds, [pad, pad + n], fps)
    if out_l is ext_l:
        return lrot, root
    out_l = np.array(out_l[pad : pad + n + 1])
    out_r = np.array(out_r[pad : pad + n + 1])
    out_l[0], out_r[0], out_l[-1], out_r[-1] = lrot[0], root[0], lrot[-1], root[-1]
    return out_l, out_r


def _rig_thresholds(db: Database, rig: RigPair | None, d: PairDiagnostics
                    ) -> NDArray[np.float64]:
    """Snap thresholds ``(J,)`` m/s^2 on the keys' rig: those of the database clips the pair
    used, each rig joint taking its source joint's (:meth:`Retargeter.joint_sources`),
    scaled by the rigs' size ratio."""
    thr = clip_thresholds(db, [db.clip_index(n) for n in d.clips_used])
    if rig is not None:
        thr = np.maximum(thr[rig.from_db.joint_sources()] * rig.from_db.root_scale,
                         snaps.MIN_THRESHOLD_M_S2)
    return thr


def _snaps_on_rig(
    thr: NDArray[np.float64], g: NDArray[np.float64], before: NDArray[np.float64] | None,
    fps: float,
) -> snaps.Snaps:
    """Snaps of one pair on the keys' rig at the output rate (frames from key a, measured
    with the previous pair's frames ``before``, to the one before key b, relative to key a)
    against the rig's thresholds ``thr (J,)`` m/s^2 (:func:`_rig_thresholds`)."""
    s = snaps.stride(fps)
    lead = 0
    if before is not None:
        tail = before[-s - 1 : -1]
        lead = tail.shape[0]
        g = np.concatenate([tail, g])
    found = snaps.find_snaps(g, fps, thr)
    at = found.frames - lead
    keep = (at >= 0) & (at < g.shape[0] - lead - 1)
    return snaps.Snaps(frames=at[keep], joints=found.joints[keep], ratios=found.ratios[keep])


def warm() -> None:
    """Compile (or load from numba's on-disk cache) the rig path's kernels in this process:
    the FK, the pose tracks' unroll and normalization, the leg IK and the foot clean-up's
    steps, the transfer, the Catmull-Rom resampling and the de-spiking. A server can call it
    at start (in a thread); otherwise the first request on a foreign rig or at another rate
    pays it: about 10 s of compiling with an empty cache (2 cores), 0.7 s loading a filled
    one."""
    for kernel in (rot._FK, rot._SLERP_TRACK, rot._UNROLL, rot._NORMALIZE, *rig_ik.KERNELS,
                   retarget._TRANSFER, resample._CATMULL_ROM, *rig_despike.KERNELS):
        kernel.compiled()


__all__ = [
    "RigPair",
    "RigRequest",
    "detail_weight",
    "keep_detail",
    "pair_on_rig",
    "prepare",
    "foreign",
    "joint_map_of",
    "needs_rig",
    "rig_pair",
    "synthesize_on_rig",
    "warm",
]
