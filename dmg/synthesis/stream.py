"""In-betweening with Dynamic Motion Graphs: the streaming per-pair generator.

``synthesize(db, keyframes, options)`` yields one finished :class:`Segment` per keyframe
pair as soon as it resolves. Each pair starts exactly at its first key and ends exactly at
its second, so the frames of a yielded segment are final: later pairs never rewrite them.

Per pair: bidirectional search (:mod:`dmg.synthesis.search`) → best connection in the DAG
(:mod:`dmg.synthesis.graph`) → pieces placed in the world and spliced with decaying offsets,
the connection cross-faded (:mod:`dmg.synthesis.blend`) → a uniform time warp to the requested
gap → foot skate cleanup (:mod:`dmg.synthesis.refine`) → expressed on the keyframes' skeleton.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Collection, Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from dmg.index import Database
from dmg.index.reference import clip_thresholds
from dmg.motion import features as feat
from dmg.motion import rotations as rot
from dmg.motion import snaps
from dmg.motion.contacts import foot_skate_cm_s
from dmg.motion.curves import smoothstep
from dmg.motion.roles import leg_length
from dmg.motion.skeleton import Motion, Skeleton
from dmg.synthesis.blend import (
    TRANSITION_FRAMES,
    Piece,
    apply_offset,
    blend_connection,
    join_pieces,
    meet_key_velocities,
    pose_offset,
    splice_backward,
    splice_forward,
    spread_connection,
    time_warp,
)
from dmg.synthesis.diagnostics import WARP_RANGE, PairDiagnostics, warp_flag
from dmg.synthesis.refine import clean_foot_skate, remove_snaps
from dmg.synthesis.request import (
    Keyframe,
    SynthesisOptions,
    allowed_frames,
    default_budget_ms,
    iteration_cap,
    validate,
)
from dmg.synthesis.rig import needs_rig, synthesize_on_rig
from dmg.synthesis.search import (
    KeyPose,
    SearchParams,
    SearchResult,
    alignment,
    fastest_speed_m_s,
    place,
    search_pair,
)

log = logging.getLogger(__name__)

# Nearest database frames whose recorded velocities, averaged, give an explicit-pose key its
# velocity: one frame's can be mid-step of the wrong kind; 8 lowered snaps, NPSS and skate
# on the held-out protocol (1, 8 and 32 measured; see README "Snaps").
KEY_VELOCITY_NEIGHBOURS = 8
CLIPS_REPORTED = 16  # at most this many names in PairDiagnostics.clips_used


@dataclass(frozen=True)
class Segment:
    """One resolved pair. ``motion`` holds its frames on the output skeleton: pair 0 includes
    key 0, every pair includes its end key. ``start_frame`` is the index of the first frame
    in the whole output timeline."""

    pair_index: int
    start_frame: int
    motion: Motion
    connected: bool
    diagnostics: PairDiagnostics
    # (n + 1, 4) bool: the database path's foot contacts (left ankle, left toe, right ankle,
    # right toe) on the pair's frames at the database rate, key a to key b both included, as
    # the foot clean-up used them; the rig layer pins the feet on another rig with them.
    contacts: NDArray[np.bool_] | None = None


# --------------------------------------------------------------------------------------------
# Keys in the world


@dataclass(frozen=True)
class _Key:
    lrot: NDArray[np.float64]  # (J, 4), root rotation in the world
    root: NDArray[np.float64]  # (3,)
    gpos: NDArray[np.float64]  # (J, 3)
    skeleton: Skeleton
    frame: int  # db frame or -1
    pose: KeyPose


def _resolve_key(db: Database, k: Keyframe, key_skeleton: Skeleton | None = None) -> _Key:
    if k.clip is not None:
        f = int(db.clip_starts[db.clip_index(k.clip)]) + int(k.frame or 0)
        skel = db.skeleton_of(f)
        lrot = np.asarray(db.local_rotations[f], np.float64).copy()
        root = np.asarray(db.root_positions[f], np.float64).copy()
    else:
        assert k.pose is not None
        f = -1
        skel = key_skeleton or db.skeleton
        lrot = rot.normalize(np.asarray(k.pose.local_rotations, np.float64))
        root = np.asarray(k.pose.root_position, np.float64).copy()
    sr = skel.root
    lpos = skel.offsets.copy()
    lpos[sr] = root
    _, gpos = rot.fk(lrot, lpos, skel.parents)
    if k.placement is not None:
        theta, shift = alignment(
            gpos,
            np.array([k.placement.x_m, 0.0, k.placement.z_m]),
            k.placement.heading_rad,
            db.roles,
        )
        lrot[sr] = rot.mul(rot.from_yaw(np.array(theta)), lrot[sr])
        root = place(root, theta, shift)
        # FK again rather than moving gpos: joints above the motion root stay put.
        lpos[sr] = root
        _, gpos = rot.fk(lrot, lpos, skel.parents)
    leg = leg_length(skel.offsets, db.roles)
    fe = feat.features(gpos, db.roles, leg)
    pts = feat.world_feature_points(gpos, db.roles)
    return _Key(lrot, root, gpos, skel, f, KeyPose(points=pts, feature=fe, gpos=gpos, frame=f))


Step = tuple[NDArray[np.float64], NDArray[np.float64]]  # (J, 3) rad/frame, (3,) m/frame


def _key_velocity(db: Database, plan: _Plan, k: _Key) -> Step | None:
    """The step a key is passed through with: the recorded velocity (central difference
    within its clip) of the key's database frame, or for an explicit pose the mean of its
    :data:`KEY_VELOCITY_NEIGHBOURS` nearest database frames' in feature space (the request's
    label filter and exclusions), each turned to the key's heading and scaled to the
    output's leg length. A function of the key alone: both pairs sharing the key compute the
    same step without seeing each other's frames (the pair cache needs pairs independent).
    None where no database frame qualifies."""
    if k.frame >= 0:
        nbs = np.array([k.frame])
    else:
        nb, _ = db.knn(k.pose.feature, KEY_VELOCITY_NEIGHBOURS, labels=plan.labels,
                       allowed=plan.allowed)
        nbs = np.asarray(nb).reshape(-1)
        nbs = nbs[nbs >= 0]
    c = np.asarray(db.clip_ids[nbs])
    lo = np.maximum(nbs - 1, np.asarray(db.clip_starts)[c])
    hi = np.minimum(nbs + 1, np.asarray(db.clip_stops)[c] - 1)
    ok = hi > lo
    if not ok.any():
        return None
    nbs, lo, hi = nbs[ok], lo[ok], hi[ok]
    span = (hi - lo).astype(np.float64)
    sr = db.skeleton.root
    q_lo = np.asarray(db.local_rotations[lo], np.float64)
    q_hi = np.asarray(db.local_rotations[hi], np.float64)
    w = rot.to_scaled_angle_axis(rot.abs_w(rot.mul(q_hi, rot.conj(q_lo)))) / span[:, None, None]
    v = (np.asarray(db.root_positions[hi], np.float64)
         - np.asarray(db.root_positions[lo], np.float64)) / span[:, None]
    # Each database frame's heading onto the key's (a placement or another recording).
    q_f = np.asarray(db.local_rotations[nbs, sr], np.float64)
    turn = rot.yaw(rot.mul(k.lrot[sr][None], rot.conj(q_f)))
    w[:, sr] = rot.rotate(turn, w[:, sr])
    ratio = plan.leg_out / np.asarray(db.leg_lengths)[np.asarray(db.skeleton_ids[nbs])]
    v = rot.rotate(turn, v) * ratio[:, None]
    return w.mean(axis=0), v.mean(axis=0)


def _key_step(db: Database, plan: _Plan, i: int) -> Step | None:
    """Key ``i``'s :func:`_key_velocity`, computed once per request (a key is shared by two
    pairs; its step is a function of the key alone, so caching it keeps pairs independent)."""
    if i not in plan.key_steps:
        plan.key_steps[i] = _key_velocity(db, plan, plan.keys[i])
    return plan.key_steps[i]


# --------------------------------------------------------------------------------------------
# Pieces


def _piece(
    db: Database,
    frames: NDArray[np.int64],
    theta: float,
    shift: NDArray[np.float64],
    anchor: int,
    leg_out: float,
) -> Piece:
    """Database frames placed in the world and scaled to the output skeleton's leg length."""
    sr = db.skeleton.root
    q = rot.from_yaw(np.array(theta))
    allf = np.concatenate([[anchor], frames])
    lrot = np.asarray(db.local_rotations[allf], np.float64).copy()
    lrot[:, sr] = rot.mul(q, lrot[:, sr])
    root = np.asarray(db.root_positions[allf], np.float64)
    ratio = leg_out / float(db.leg_lengths[int(db.skeleton_ids[anchor])])
    if abs(ratio - 1.0) > 1e-6:
        # Root motion scales with the legs: heights absolutely, travel relative to the anchor.
        base = root[0].copy()
        base[1] = 0.0
        root = base + ratio * (root - base)
    root = place(root, theta, shift)
    return Piece(
        lrot=lrot[1:],
        root=root[1:],
        contacts=np.asarray(db.contacts[frames]),
        frames=frames,
        anchor_lrot=lrot[0],
        anchor_root=root[0],
    )


def _chain_pieces(
    db: Database,
    res: SearchResult,
    leg_out: float,
    out_node: int,
    in_node: int,
    out_until: int | None,
    in_from: int | None,
) -> tuple[list[Piece], list[Piece]]:
    """Pieces along T_out from the key to ``out_node`` (its segment cut after ``out_until``)
    and along T_in from ``in_node`` (its segment starting at ``in_from``) to the key."""
    ot, it = res.out_tree, res.in_tree
    clip_of = np.asarray(db.clip_ids)
    outs = []
    for n in reversed(ot.chain(out_node)):
        stop = ot.seg_stop[n] if (n != out_node or out_until is None) else out_until + 1
        # The frames after the piece in its clip: the next piece cross-fades from them.
        more = min(stop + TRANSITION_FRAMES, int(db.clip_stops[clip_of[stop - 1]]))
        frames = np.arange(ot.seg_start[n], more)
        p = _piece(db, frames, ot.theta[n], ot.shift[n], ot.anchor[n], leg_out)
        outs.append(_follow(p, stop - ot.seg_start[n], after=True))
    ins = []
    for n in it.chain(in_node):
        start = it.seg_start[n] if (n != in_node or in_from is None) else in_from
        less = max(start - TRANSITION_FRAMES, int(db.clip_starts[clip_of[start]]))
        frames = np.arange(less, it.seg_stop[n])
        p = _piece(db, frames, it.theta[n], it.shift[n], it.anchor[n], leg_out)
        ins.append(_follow(p, start - less, after=False))
    return outs, ins


def _follow(p: Piece, cut: int, after: bool) -> Piece:
    """``p`` split at ``cut`` into the piece and its ``follow`` frames (the last frames
    when ``after``, else the first)."""
    body, extra = (slice(0, cut), slice(cut, None)) if after else (slice(cut, None), slice(0, cut))
    return Piece(lrot=p.lrot[body], root=p.root[body], contacts=p.contacts[body],
                 frames=p.frames[body], anchor_lrot=p.anchor_lrot, anchor_root=p.anchor_root,
                 follow_lrot=p.lrot[extra], follow_root=p.root[extra])


def _key_contacts(k: _Key, db: Database, beside: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """``(1, 4)`` contacts at a key: the database's for a frame reference; for an explicit
    pose, those of the path frame ``beside`` it (the key's nearest database pose), so that a
    planted foot stays planted into the key instead of sliding free around it."""
    if k.frame >= 0:
        return np.asarray(db.contacts[k.frame])[None]
    return np.asarray(beside if len(beside) else np.zeros((1, 4), bool)).reshape(1, 4)


@dataclass(frozen=True)
class _Path:
    """The chosen path's frames from key a to key b, both included, before the time warp:
    ``lrot (m, J, 4)``, ``root (m, 3)`` m in the world, ``contacts (m, 4)``, source db
    ``frames (m,)`` (-1 for explicit-pose keys) and the distance (m) of the blend that joins
    the two trees (NaN when there is none)."""

    lrot: NDArray[np.float64]
    root: NDArray[np.float64]
    contacts: NDArray[np.bool_]
    frames: NDArray[np.int64]
    blend_distance_m: float


_CLOSEST_CHUNK = 1 << 22  # float64 values per block of the node-distance matrix (32 MiB)


class _Cancelled(Exception):
    """The stop event was seen while a pair was being assembled (internal)."""


def _closest_nodes(
    out_points: NDArray[np.float64],
    in_points: NDArray[np.float64],
    stop_event: threading.Event | None = None,
) -> tuple[int, int, float]:
    """The (out node, in node) pair with the smallest mean distance (m) of their five feature
    points, and that distance; the first out node on ties.

    An exact kd-tree query of every out node against the in nodes, in blocks of out nodes
    with a look at the stop event between them: the whole ``(N_out, N_in, 15)`` difference
    of two large unconnected trees (thousands of nodes each) took a second or more."""
    kd = cKDTree(in_points)
    best_out, best_d = 0, np.inf
    rows = max(1, _CLOSEST_CHUNK // max(1, in_points.shape[0] * in_points.shape[1]))
    for start in range(0, out_points.shape[0], rows):
        if stop_event is not None and stop_event.is_set():
            raise _Cancelled
        d, _ = kd.query(out_points[start : start + rows], k=1)
        io = int(np.argmin(d))
        if d[io] < best_d:  # strictly: an earlier block keeps a tie
            best_out, best_d = start + io, float(d[io])
    # The winner's distances once more, exactly as a whole matrix row: first in node on ties.
    row = np.linalg.norm(out_points[best_out][None] - in_points, axis=-1) / np.sqrt(5)
    ii = int(np.argmin(row))
    return best_out, ii, float(row[ii])


def _assemble(
    db: Database,
    res: SearchResult,
    ka: _Key,
    kb: _Key,
    leg_out: float,
    stop_event: threading.Event | None = None,
) -> _Path:
    """Frames from key a to key b (both included) along the chosen path."""
    c = res.connection
    if c is not None:
        outs, ins = _chain_pieces(
            db, res, leg_out, c.out_node, c.in_node, c.out_frame + c.window - 1, c.in_frame
        )
        last, first = outs[-1], ins[0]
        raw = (last.lrot[-1:].copy(), last.root[-1:].copy(), first.lrot[:1].copy(),
               first.root[:1].copy()) if len(last) and len(first) else None
        splice_forward(outs, ka.lrot, ka.root)
        splice_backward(ins, kb.lrot, kb.root)
        o = join_pieces(outs, db.num_joints)
        i = join_pieces(ins, db.num_joints)
        w = c.window
        spread_connection(o, i, w)
        o_after = i_before = None
        if raw is not None and last.follow_lrot is not None and first.follow_lrot is not None:
            # Each side's own continuation in its clip, carrying the offset that side ends
            # (or starts) with after the splices and the spread.
            assert last.follow_root is not None and first.follow_root is not None
            e = pose_offset(o.lrot[-1], o.root[-1], raw[0][0], raw[1][0])
            o_after = apply_offset(last.follow_lrot, last.follow_root, *e,
                                   np.ones(last.follow_lrot.shape[0]))
            e = pose_offset(i.lrot[0], i.root[0], raw[2][0], raw[3][0])
            i_before = apply_offset(first.follow_lrot, first.follow_root, *e,
                                    np.ones(first.follow_lrot.shape[0]))
        m_lrot, m_root = blend_connection(o, i, w, o_after, i_before)
        lrot = np.concatenate([ka.lrot[None], m_lrot, kb.lrot[None]])
        root = np.concatenate([ka.root[None], m_root, kb.root[None]])
        half = w // 2
        con = np.concatenate(
            [
                _key_contacts(ka, db, o.contacts[:1]),
                o.contacts[:-w],
                o.contacts[-w:][:half],
                i.contacts[:w][half:],
                i.contacts[w:],
                _key_contacts(kb, db, i.contacts[-1:]),
            ]
        )
        frames = np.concatenate(
            [[ka.frame], o.frames[:-w], o.frames[-w:][:half], i.frames[:w][half:],
             i.frames[w:], [kb.frame]]
        )
        return _Path(lrot, root, con, frames, round(c.distance, 4))
    # Best effort: the closest pair of nodes, joined by a blend over the whole in-side.
    io, ii, dist = _closest_nodes(
        res.out_tree.points_array(), res.in_tree.points_array(), stop_event
    )
    outs, ins = _chain_pieces(db, res, leg_out, io, ii, None, None)
    splice_forward(outs, ka.lrot, ka.root)
    splice_backward(ins, kb.lrot, kb.root)
    o = join_pieces(outs, db.num_joints)
    i = join_pieces(ins, db.num_joints)
    lrot = np.concatenate([ka.lrot[None], o.lrot])
    root = np.concatenate([ka.root[None], o.root])
    tail_lrot = np.concatenate([i.lrot, kb.lrot[None]])
    tail_root = np.concatenate([i.root, kb.root[None]])
    # Long blend: the in-side is offset to continue the out-side, fading to zero at key b.
    drot, droot = pose_offset(lrot[-1], root[-1], tail_lrot[0], tail_root[0])
    n = tail_lrot.shape[0]
    wts = 1.0 - smoothstep(np.linspace(0.0, 1.0, n + 1)[1:])
    wts[-1] = 0.0
    tail_lrot, tail_root = apply_offset(tail_lrot, tail_root, drot, droot, wts)
    lrot = np.concatenate([lrot, tail_lrot])
    root = np.concatenate([root, tail_root])
    con = np.concatenate(
        [_key_contacts(ka, db, o.contacts[:1]), o.contacts, i.contacts,
         _key_contacts(kb, db, i.contacts[-1:])]
    )
    frames = np.concatenate([[ka.frame], o.frames, i.frames, [kb.frame]])
    return _Path(lrot, root, con, frames, round(dist, 4))


def _direct_path(ka: _Key, kb: _Key) -> _Path:
    """The two keys alone: the search grew nothing to join them with."""
    return _Path(
        lrot=np.stack([ka.lrot, kb.lrot]),
        root=np.stack([ka.root, kb.root]),
        contacts=np.zeros((2, 4), bool),
        frames=np.array([ka.frame, kb.frame]),
        blend_distance_m=float("nan"),
    )


# --------------------------------------------------------------------------------------------
# The steps of one request: resolve keys, then per pair solve (search), finish, diagnose.


class _LazyKeys:
    """The request's keys in the world, each resolved on first use (forward kinematics, about
    1 ms a key): a request computing only some of its pairs (``pairs``) pays for theirs."""

    def __init__(self, resolve: Callable[[int], _Key], n: int) -> None:
        self._resolve = resolve
        self._keys: dict[int, _Key] = {}
        self._n = n

    def __len__(self) -> int:
        return self._n

    def __getitem__(self, j: int) -> _Key:
        key = self._keys.get(j)
        if key is None:
            key = self._keys[j] = self._resolve(j)
        return key


@dataclass(frozen=True)
class _Plan:
    """A validated request resolved against the database, shared by all its pairs.

    keys: the keys in the world. key_frames: each key's frame on the output timeline.
    out_skel / leg_out (m): the output skeleton (the first key's) and its leg length.
    labels / allowed: the search's label filter and allowed db frames (None: all).
    """

    keys: _LazyKeys
    key_frames: NDArray[np.int64]
    out_skel: Skeleton
    leg_out: float
    params: SearchParams
    labels: dict[str, list[str]] | None
    allowed: NDArray[np.bool_] | None
    seed: int
    budget_ms: float | None = None  # per pair; None: default_budget_ms(gap)
    # Each key's step (:func:`_key_velocity`) once computed: both pairs at a key use it.
    key_steps: dict[int, Step | None] = field(default_factory=dict)


@dataclass(frozen=True)
class _Finished:
    """One pair's final frames on the output skeleton, key a to key b both included."""

    lrot: NDArray[np.float64]  # (n + 1, J, 4)
    root: NDArray[np.float64]  # (n + 1, 3) m
    path: _Path  # what was warped onto them
    contacts: NDArray[np.bool_] | None = None  # (n + 1, 4) the path's, warped likewise


def _resolve(
    db: Database,
    keyframes: Sequence[Keyframe],
    options: SynthesisOptions,
    params: SearchParams | None,
    skeleton: Skeleton | None,
) -> _Plan:
    """Keys placed in the world, the output timeline and the search settings."""
    p = params or SearchParams()
    p = replace(p, k=options.k, b=options.b, max_iterations=options.max_iterations)
    keys = _LazyKeys(lambda j: _resolve_key(db, keyframes[j], skeleton), len(keyframes))
    times = np.array([k.time_s for k in keyframes])
    out_skel = keys[0].skeleton
    return _Plan(
        keys=keys,
        key_frames=np.round((times - times[0]) * db.fps).astype(np.int64),
        out_skel=out_skel,
        leg_out=leg_length(out_skel.offsets, db.roles),
        params=p,
        labels={k: list(v) for k, v in options.labels.items()} or None,
        allowed=allowed_frames(db, options),
        seed=options.seed,
        budget_ms=options.budget_ms,
    )


def _pair_frames(plan: _Plan, i: int) -> int:
    """Output frames from key ``i`` to key ``i + 1`` (the gap; the pair spans one more)."""
    return int(plan.key_frames[i + 1] - plan.key_frames[i])


def _pair_budget_ms(db: Database, plan: _Plan, i: int) -> float:
    """Pair ``i``'s wall-clock search budget: the request's, or sized to its gap."""
    if plan.budget_ms is not None:
        return float(plan.budget_ms)
    return default_budget_ms(_pair_frames(plan, i) / db.fps)


def _pair_reason(
    db: Database, plan: _Plan, i: int, res: SearchResult, time_warp: float
) -> str:
    """Why pair ``i`` is best effort or off its recorded speed (empty when neither): what was
    impossible about the request, else what ended the search."""
    flag = warp_flag(time_warp)
    if res.connected and not flag:
        return ""
    gap_s = _pair_frames(plan, i) / db.fps
    ra, rb = plan.keys[i].root, plan.keys[i + 1].root
    dist = float(np.hypot(*(rb - ra)[[0, 2]]))
    pace = dist / gap_s
    fastest = fastest_speed_m_s(db, plan.labels, plan.allowed)
    within = "the label filter " + ", ".join(
        f"{k}={'/'.join(v)}" for k, v in (plan.labels or {}).items()
    ) if plan.labels else "the database"
    ya = feat.root_frames(plan.keys[i].gpos, db.roles)[1]
    yb = feat.root_frames(plan.keys[i + 1].gpos, db.roles)[1]
    turn = abs(float(np.degrees(np.angle(np.exp(1j * (yb - ya))))))
    asks = (f"the keys ask for {pace:.1f} m/s over {dist:.1f} m with a {turn:.0f} deg turn in "
            f"{gap_s:.1f} s")
    parts = []
    if pace > fastest * WARP_RANGE[1]:
        parts.append(
            f"impossible at natural speed: the keys are {dist:.1f} m apart in {gap_s:.1f} s "
            f"({pace:.1f} m/s), faster than anything {within} holds "
            f"({fastest:.1f} m/s, {fastest * WARP_RANGE[1]:.1f} m/s at 1.25x)"
        )
    elif plan.labels and fastest < 0.2 and pace > 0.5:
        parts.append(f"{within} leaves no locomotion (fastest {fastest:.2f} m/s) for keys "
                     f"{dist:.1f} m apart")
    if not res.connected:
        ended = {
            "budget_ms": f"the {_pair_budget_ms(db, plan, i):.0f}-ms budget ran out",
            "max_iterations": f"the iteration cap ran out ({res.iterations})",
            "node_limit": "the node cap (memory budget) was reached",
            "cancelled": "the call was cancelled",
        }.get(res.stop_reason, res.stop_reason)
        parts.append(f"best effort: the trees did not meet ({ended}, "
                     f"{len(res.out_tree)}+{len(res.in_tree)} nodes; {asks})")
    elif flag:
        ended = "the budget ran out" if res.stop_reason == "budget_ms" else "the search ended"
        parts.append(f"{flag}: no connection lasting 0.8-1.25x the gap was found before "
                     f"{ended} ({asks}); the closest one is played at this warp")
    return "; ".join(parts)


def _solve_pair(
    db: Database, plan: _Plan, i: int, stop_event: threading.Event | None
) -> SearchResult:
    """The bidirectional search of pair ``i``, seeded by the request seed and the pair, within
    its wall-clock budget (``options.budget_ms``, by default sized to the gap) and an
    iteration cap that grows with the gap (``max_iterations`` per second of gap)."""
    n = _pair_frames(plan, i)
    params = replace(
        plan.params,
        budget_ms=_pair_budget_ms(db, plan, i),
        max_iterations=iteration_cap(plan.params.max_iterations, n / db.fps),
    )
    return search_pair(
        db,
        plan.keys[i].pose,
        plan.keys[i + 1].pose,
        n,
        params,
        labels=plan.labels,
        allowed=plan.allowed,
        stop_event=stop_event,
        rng=np.random.default_rng([plan.seed, i]),
    )


def _finish_pair(
    db: Database,
    plan: _Plan,
    i: int,
    res: SearchResult,
    stop_event: threading.Event | None = None,
) -> _Finished:
    """Assemble the path, warp it to the gap, pass both keys with their own velocity
    (:func:`_key_velocity`), clean foot skate, and restore the keys. A pair
    depends on its own two keys only (never on its neighbours' frames), so any subset of the
    pairs can be computed alone (``synthesize(pairs=...)``, the server's pair cache).
    Raises :class:`_Cancelled` if ``stop_event`` is set during the closest-node scan of a
    best-effort pair (the one step that grows with the trees)."""
    ka, kb = plan.keys[i], plan.keys[i + 1]
    n = _pair_frames(plan, i)
    if len(res.out_tree) + len(res.in_tree) > 2:
        path = _assemble(db, res, ka, kb, plan.leg_out, stop_event)
    else:
        path = _direct_path(ka, kb)
    m = path.lrot.shape[0] - 1
    lrot_w, root_w, src = time_warp(rot.unroll(path.lrot, axis=0), path.root, n + 1)
    con_w = path.contacts[np.clip(np.round(src).astype(np.int64), 0, m)]
    # Both pairs at a key pass it with the key's own velocity: no step there between them.
    lrot_w, root_w = meet_key_velocities(lrot_w, root_w, _key_step(db, plan, i),
                                         _key_step(db, plan, i + 1))
    lrot_w, root_w = clean_foot_skate(plan.out_skel, db.roles, lrot_w, root_w, con_w, [0, n],
                                      db.fps)
    # De-spike last, on what is sent: the database's own glitches the path copied, and the
    # knees the foot IK straightens at toe-off (run before the IK, the smoothing is undone
    # by the pins and the IK's own snaps remain; README "Snaps").
    lrot_w, root_w = remove_snaps(plan.out_skel, lrot_w, root_w,
                                  clip_thresholds(db, _path_clips(db, path)), [0, n], db.fps)
    lrot_w = rot.normalize(lrot_w)
    # Keys are exact: restore them bit for bit (normalization may touch the last digit).
    lrot_w[0], root_w[0] = ka.lrot, ka.root
    lrot_w[-1], root_w[-1] = kb.lrot, kb.root
    return _Finished(lrot_w, root_w, path, con_w)


def _path_clips(db: Database, path: _Path) -> list[int]:
    """The database clips a path plays (its key frames are ``-1``)."""
    return [int(x) for x in np.unique(db.clip_ids[path.frames[path.frames >= 0]])]


def _pair_snaps(
    db: Database, plan: _Plan, i: int, g: NDArray[np.float64], used: list[int],
    before: _Finished | None,
) -> snaps.Snaps:
    """Snaps of pair ``i`` (frames ``g (n + 1, J, 3)``, key a to key b) on the output
    timeline: the frames from key a (measured with ``before``, the previous pair, whose last
    frame is key a) to the one before key b, against the thresholds of the clips ``used``."""
    s = snaps.stride(db.fps)
    skel = plan.out_skel
    lead = 0
    if before is not None:
        tail = slice(-s - 1, -1)  # the previous pair's frames before key a
        _, gb = rot.fk(before.lrot[tail], skel.local_positions(before.root[tail]),
                       skel.parents)
        lead = gb.shape[0]
        g = np.concatenate([gb, g])
    found = snaps.find_snaps(g, db.fps, clip_thresholds(db, used))
    at = found.frames - lead
    keep = (at >= 0) & (at < g.shape[0] - lead - 1)
    return snaps.Snaps(frames=at[keep] + int(plan.key_frames[i]), joints=found.joints[keep],
                       ratios=found.ratios[keep])


def _diagnose(
    db: Database,
    plan: _Plan,
    i: int,
    res: SearchResult,
    done: _Finished,
    t0: float,
    t_search: float,
    before: _Finished | None = None,
) -> PairDiagnostics:
    """The pair's typed record; ``t0`` and ``t_search`` (perf_counter s) are when its work
    and its search started and ended; ``before`` the previous pair (for the snaps at key a)."""
    ka, kb = plan.keys[i], plan.keys[i + 1]
    n = _pair_frames(plan, i)
    m = done.path.lrot.shape[0] - 1
    skel = plan.out_skel
    _, g = rot.fk(done.lrot, skel.local_positions(done.root), skel.parents)
    used = _path_clips(db, done.path)
    snapped = _pair_snaps(db, plan, i, g, used, before)
    conn = res.connection
    foot = list(db.roles.contact_joints)
    skate = round(foot_skate_cm_s(g, db.fps, foot), 3)
    key_error = float(max(np.abs(g[0] - ka.gpos).max(), np.abs(g[-1] - kb.gpos).max()))
    return PairDiagnostics(
        pair_index=i,
        connected=res.connected,
        iterations=res.iterations,
        out_tree_nodes=len(res.out_tree),
        in_tree_nodes=len(res.in_tree),
        connections_found=res.connections_found,
        path_cost=round(float(conn.cost), 4) if conn is not None else float("nan"),
        path_frames=int(m + 1),
        frames=int(n + 1),
        time_warp=round(m / n, 4) if n else 1.0,
        foot_skate_cm_s=skate,
        key_error_m=key_error,
        search_ms=round((t_search - t0) * 1000, 2),
        ms=round((time.perf_counter() - t0) * 1000, 2),
        blend_distance_m=done.path.blend_distance_m,
        clips_used=tuple(db.clip_names[u] for u in used)[:CLIPS_REPORTED],
        stop_reason=res.stop_reason,
        budget_ms=round(_pair_budget_ms(db, plan, i), 1),
        reason=_pair_reason(db, plan, i, res, m / n if n else 1.0),
        snap_frames=snapped.count,
        snap_joint=skel.names[snapped.worst_joint] if snapped.count else "",
        snap_ratio=round(snapped.worst_ratio, 3),
        snap_at=tuple(int(f) for f in snapped.frames),
    )


def synthesize(
    db: Database,
    keyframes: Sequence[Keyframe],
    options: SynthesisOptions | None = None,
    stop_event: threading.Event | None = None,
    params: SearchParams | None = None,
    skeleton: Skeleton | None = None,
    joint_map: Mapping[str, Any] | None = None,
    pairs: Collection[int] | None = None,
) -> Iterator[Segment]:
    """Yield one :class:`Segment` per keyframe pair, as each resolves (see module doc).

    Never raises for a pair that cannot be connected: that pair is joined best-effort and
    marked ``connected=False``. Returns early, without yielding more, once ``stop_event`` is
    set (checked before each pair, by the search inside every iteration — between leaf chunks, kd
    query chunks and node batches, so within tens of milliseconds — and while a pair is
    assembled). Raises
    :class:`RequestError` for invalid input before any work.

    skeleton: the skeleton of explicit-pose keys (default the database's). The output is on
    the first key's skeleton. Any humanoid topology (``joint_map``: role overrides, see
    :mod:`dmg.motion.rigmap`) or an ``options.fps`` other than the database's goes through
    :mod:`dmg.synthesis.rig` (retargeted both ways, resampled; still pair by pair).

    pairs: compute only these pair indices (the others are skipped, not yielded); each is
    bit-identical to the same pair of a full run, since a pair depends only on its own two
    keys, the first key's skeleton, the options and its index (its random generator is
    seeded by ``[seed, index]``). A server's pair cache relies on this
    (:mod:`dmg.synthesis.cache`). Default: every pair.
    """
    options = options or SynthesisOptions()
    validate(db, keyframes, options, skeleton=skeleton, joint_map=joint_map)
    if needs_rig(db, skeleton, options):
        # Each pair on another rig depends on its own two keys too: only the wanted ones run.
        yield from synthesize_on_rig(
            db, keyframes, options, skeleton,
            lambda keys, opts, skel: synthesize(db, keys, opts, stop_event, params, skel,
                                                pairs=pairs),
            joint_map, pairs,
        )
        return
    plan = _resolve(db, keyframes, options, params, skeleton)
    done: _Finished | None = None  # the previous pair's, for the snaps at the shared key
    done_i = -2
    wanted = None if pairs is None else frozenset(int(p) for p in pairs)
    for i in range(len(plan.keys) - 1):
        if stop_event is not None and stop_event.is_set():
            return
        if wanted is not None and i not in wanted:
            continue
        t0 = time.perf_counter()
        res = _solve_pair(db, plan, i, stop_event)
        if stop_event is not None and stop_event.is_set():
            return
        t_search = time.perf_counter()
        before = done if done_i == i - 1 else None  # the snaps at key a need pair i - 1's frames
        try:
            done, done_i = _finish_pair(db, plan, i, res, stop_event), i
        except _Cancelled:
            return
        if stop_event is not None and stop_event.is_set():
            return
        diag = _diagnose(db, plan, i, res, done, t0, t_search, before)
        first = 0 if i == 0 else 1
        motion = Motion(
            skeleton=plan.out_skel,
            local_rotations=done.lrot[first:].astype(np.float32),
            root_positions=done.root[first:].astype(np.float32),
            fps=db.fps,
            name=f"pair{i}",
        )
        yield Segment(
            pair_index=i,
            start_frame=int(plan.key_frames[i]) + first,
            motion=motion,
            connected=res.connected,
            diagnostics=diag,
            contacts=done.contacts,
        )


def concatenate(segments: Sequence[Segment], name: str = "synthesized") -> Motion:
    """The whole motion of a finished synthesis (segments in pair order)."""
    if not segments:
        raise ValueError("no segments")
    s0 = segments[0].motion
    return Motion(
        skeleton=s0.skeleton,
        local_rotations=np.concatenate([s.motion.local_rotations for s in segments]),
        root_positions=np.concatenate([s.motion.root_positions for s in segments]),
        fps=s0.fps,
        name=name,
    )
