"""Bidirectional search for one keyframe pair (Krueger, Zinke, Weber 2012, section 2).

``T_out`` grows forward in time from key ``a``, ``T_in`` backward from key ``b``. Each
iteration takes the ``b`` best unexpanded nodes of each tree by ``D_node`` (world-space
distance of hands, feet and head to the closest node of the other tree), asks the database
for the ``k`` nearest poses of each (F_E^15 is alignment-free, so a node's query is just its
database frame's feature), and appends the segments that follow (T_out) or precede (T_in)
them up to the next ground-contact change, rigidly aligned (yaw + horizontal shift) to the
node. New segments are checked for a window of frames close, in world space, to a segment of
the other tree; the best connection over the whole graph is kept.

Beyond the paper: D_node also counts time (a node's place on the pair's timeline, as the
distance covered at the keys' pace), so long gaps grow trees that meet in time as well as in
space; a connection must last 0.8-1.25x the gap (natural speed once warped); and the trees
grow until they connect or a wall-clock budget, an iteration cap or the node cap ends them.

Also beyond it: a guide (:class:`_Guide`, a curve from key a to key b along the keys'
facings, traversed over the gap) says where a path would plausibly be at each moment. A
node's distance off it, in place, time and travel heading, is added to D_node, and once the
plain search has had its strict iterations (or where a leaf strayed) it also ranks the
leaf's children, which then include a few poses moving at the guide's speed (a walking
pose's nearest poses are all walks). Without it, two trees meet at the corner of a turn
facing apart, or a walking tree never keeps up with a running one, and the pair is played
off its speed or best effort.
"""

from __future__ import annotations

import hashlib
import logging
import threading
import time
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree
from scipy.spatial.distance import cdist

from dmg.index import Database, reference
from dmg.index.labels import clip_mask
from dmg.motion import features as feat
from dmg.motion import rotations as rot
from dmg.motion.contacts import contact_changes
from dmg.synthesis.graph import Connection, Tree, path_cost
from dmg.synthesis.request import SynthesisOptions

log = logging.getLogger(__name__)

_DEFAULTS = SynthesisOptions()  # k, b and max_iterations default to the request's

# Memory per grown segment frame (15 world coordinates, node/frame/time/left, kd-tree share)
# and per node (tree lists, alignment, points), in bytes: the node cap's unit.
BYTES_PER_SEGMENT_FRAME = 200
BYTES_PER_NODE_ENTRY = 600
# Work between two looks at the stop event: leaves of one expansion, rows of one kd query,
# nodes added. Each step is a few milliseconds, so a stop is seen within 50 ms.
_STOP_LEAVES = 4
_STOP_ROWS = 4096
_STOP_NODES = 1024

# A leaf's database neighbours are approximate within 20% of the distance (cKDTree's eps):
# their 3k nearest were the exact ones for 99.8% of the search's queries on a 10 M-frame index
# and for all of them on dataset 2's, at 56% and 69% of the exact query's time. Exact
# queries there cost 4x dataset 2's, most of a 10 M-frame pair's extra latency.
KNN_EPS = 0.2

# Why a pair's search ended (``SearchResult.stop_reason``).
STOP_CONNECTED = "connected"  # connected, and the extra iterations after it ran
STOP_BUDGET = "max_iterations"  # the iteration cap ran out
STOP_TIME = "budget_ms"  # the wall-clock budget ran out
STOP_NODE_LIMIT = "node_limit"  # the node cap (memory budget) was reached: best effort
STOP_CANCELLED = "cancelled"  # the stop event (cancel, deadline) was set


class _Stopped(Exception):
    """The stop event was seen inside an iteration (internal to :func:`search_pair`)."""


def _check(stop_event: threading.Event | None) -> None:
    if stop_event is not None and stop_event.is_set():
        raise _Stopped


@dataclass(frozen=True)
class SearchParams:
    """k: neighbours per expanded node. b: nodes expanded per tree and iteration.
    max_iterations: budget. min_segment/max_segment: segment length bounds in frames.
    window: blend window in frames. connect_distance_m: largest mean world-space distance of
    the five feature points over a window for a connection. duration_weight: metres-equivalent
    cost of a 100% deviation from the requested duration. max_warp: accepted duration ratio.
    fallback_warp / fallback_loosen: the duration ratio accepted, and the factor on the last
    distance threshold, by one last pass when the budget ends unconnected.
    speed_weight: metres-equivalent cost per m/s of root-speed difference between a node and
    a neighbour (F_E^15 is a pose, blind to speed: without it a walk's key matches runs).
    extra_iterations: iterations run after the first connection (better paths are cheap
    then). strict_iterations / loosen_per_iteration / max_loosen: after that many iterations
    without a connection, the distance threshold grows by this fraction per iteration, up
    to ``max_loosen`` times the strict one.
    budget_ms: wall-clock budget of the pair's search (0: none): the trees grow until they
    connect, the budget is spent, ``max_iterations`` ran or the node cap is reached.
    time_weight: how far apart in time two nodes of the trees count, as a multiple of the
    pace between the keys (m/s): D_node measures space-time, so the trees grow to cover
    the gap's duration as well as its distance.
    heading_s: how far apart two nodes facing different ways count: the distance their
    roots drift apart in this many seconds at the keys' pace, per radian of heading
    difference (so trees meet facing the same way, not crossing at an angle).
    pursuit_s: a node beside the guide should head back onto it within this many seconds
    (at the guide's speed), for the part of its offset beyond ``guide_slack_m``: the
    heading it is measured against turns toward the guide
    (:meth:`_Guide._pursuit_heading`), so a tree that strayed is steered back, not along.
    guide_weight: metres-equivalent (added to D_node) per metre a node lies off the pair's
    guide (:class:`_Guide`), in choosing the leaves to expand. guide_child_weight: the same
    in choosing a leaf's children, from ``strict_iterations`` on, or earlier for a leaf
    more than ``guide_slack_m`` off the guide; such leaves also get transition candidates
    (neighbours moving at the guide's speed, :func:`_transition_candidates`).
    """

    k: int = _DEFAULTS.k
    b: int = _DEFAULTS.b
    max_iterations: int = _DEFAULTS.max_iterations
    min_segment: int = 6
    max_segment: int = 30
    window: int = 6
    connect_distance_m: float = 0.12
    duration_weight: float = 0.6
    max_warp: float = 1.25
    fallback_warp: float = 2.0
    fallback_loosen: float = 1.5
    extra_iterations: int = 1
    strict_iterations: int = 4
    loosen_per_iteration: float = 0.2
    max_loosen: float = 4.0
    budget_ms: float = 0.0
    time_weight: float = 0.5
    heading_s: float = 0.5
    pursuit_s: float = 1.0
    guide_weight: float = 1.0
    guide_child_weight: float = 0.5
    guide_slack_m: float = 0.3
    speed_weight: float = 0.05
    memory_budget_mb: float = 64.0
    max_nodes: int = 0

    def node_cap(self) -> int:
        """Nodes of both trees together that one pair may grow: ``max_nodes`` if set, else
        derived from ``memory_budget_mb`` at ``BYTES_PER_NODE`` each (a node's segment
        frames, world points and connection kd-tree share, and its tree entry). The default
        64 MB gives about 10,000 nodes: a default request grows under 2,000, while
        k=256, b=64 grew 32,000 per iteration and 1.9 GB in a few minutes before the cap.
        Also bounds the connection kd-tree to about 150,000 frames a tree (built in < 50 ms).
        """
        if self.max_nodes > 0:
            return self.max_nodes
        per_node = self.max_segment * BYTES_PER_SEGMENT_FRAME + BYTES_PER_NODE_ENTRY
        return max(2, int(self.memory_budget_mb * 1e6 // per_node))


@dataclass
class KeyPose:
    """A key in the world: db-frame-free description used by the search.

    points: (5, 3) world hands/feet/head (m). feature: (15,) F_E^15. gpos: (J, 3) world joint
    positions (m). frame: db frame if the key is one (else -1).
    """

    points: NDArray[np.float64]
    feature: NDArray[np.float32]
    gpos: NDArray[np.float64]
    frame: int = -1


@dataclass
class SearchResult:
    out_tree: Tree
    in_tree: Tree
    connection: Connection | None
    connected: bool
    iterations: int
    connections_found: int
    stop_reason: str = STOP_BUDGET


@dataclass(frozen=True)
class _SegmentFrames:
    """Frames of some of one tree's segments, in world space, one row per frame.

    points: (n, 15) world feature points (m). node: (n,) owning node. frame: (n,) db frame.
    time: (n,) frames from (T_out) or to (T_in) the tree's key. left: (n,) frames after this
    one in its segment (room for the blend window).
    """

    points: NDArray[np.float64]
    node: NDArray[np.int64]
    frame: NDArray[np.int64]
    time: NDArray[np.int64]
    left: NDArray[np.int64]

    @staticmethod
    def concat(parts: list[_SegmentFrames]) -> _SegmentFrames:
        return _SegmentFrames(
            points=np.concatenate([p.points for p in parts]),
            node=np.concatenate([p.node for p in parts]),
            frame=np.concatenate([p.frame for p in parts]),
            time=np.concatenate([p.time for p in parts]),
            left=np.concatenate([p.left for p in parts]),
        )


class _Segments:
    """All frames of one tree's segments in world space, for connection queries.

    The kd-trees over them form a forest of contiguous row ranges, merged like a binary
    counter (a new range is merged with the last one while that is at most twice its size),
    so each growth indexes only its own rows and every row is re-indexed O(log n) times: one
    kd-tree rebuilt over everything after every growth was a sixth of a long pair's search.
    """

    def __init__(self) -> None:
        self.parts: list[_SegmentFrames] = []
        self._cat: _SegmentFrames | None = None
        self._forest: list[tuple[int, cKDTree]] = []  # (first row, tree over its rows)
        self._indexed = 0

    def add(self, part: _SegmentFrames) -> None:
        self.parts.append(part)
        self._cat = None if self._cat is None else _SegmentFrames.concat([self._cat, part])

    def arrays(self) -> _SegmentFrames | None:
        """All segment frames so far (None if none)."""
        if self._cat is None and self.parts:
            self._cat = _SegmentFrames.concat(self.parts)
        return self._cat

    def _update(self) -> None:
        cat = self.arrays()
        if cat is None or self._indexed == cat.points.shape[0]:
            return
        start, stop = self._indexed, cat.points.shape[0]
        while self._forest and self._forest[-1][1].n <= 2 * (stop - start):
            start = self._forest.pop()[0]
        self._forest.append((start, _kd(cat.points[start:stop])))
        self._indexed = stop

    def query(
        self,
        points: NDArray[np.float64],
        k: int,
        radius: float,
        stop_event: threading.Event | None,
    ) -> NDArray[np.int64]:
        """``(n, k)`` rows of :meth:`arrays` among the ``k`` nearest to each point within
        ``radius`` (approximate, eps=1), ``len(arrays)`` where fewer: as ``cKDTree.query``.
        In chunks of rows with a look at the stop event between them (rows are independent
        queries, so the result is the one of a single call)."""
        self._update()
        total = self._indexed
        out = []
        for c0 in range(0, points.shape[0], _STOP_ROWS):
            _check(stop_event)
            q = points[c0 : c0 + _STOP_ROWS]
            dists, rows = [], []
            for start, kd in self._forest:
                kk = min(k, kd.n)
                d, nc = kd.query(q, k=kk, distance_upper_bound=radius, eps=1.0)
                d, nc = np.asarray(d).reshape(-1, kk), np.asarray(nc).reshape(-1, kk)
                dists.append(d)
                rows.append(np.where(nc < kd.n, nc + start, total))
            d_all, r_all = np.concatenate(dists, axis=1), np.concatenate(rows, axis=1)
            if d_all.shape[1] > k:
                best = np.argsort(d_all, axis=1, kind="stable")[:, :k]
                r_all = np.take_along_axis(r_all, best, axis=1)
            out.append(r_all)
        return np.concatenate(out) if out else np.zeros((0, k), np.int64)


def _kd(points: NDArray[np.float64]) -> cKDTree:
    return cKDTree(points, leafsize=32, balanced_tree=False, compact_nodes=False)


@dataclass(frozen=True)
class _GrowContext:
    """What growing a tree needs beyond the tree itself, fixed for one pair.

    unit: feature distance -> mean metres. pace: m/s between the keys,
    standing in for the keys' own (unknown) speed. guide: the pair's guide path.
    """

    db: Database
    params: SearchParams
    labels: dict[str, list[str]] | None
    allowed: NDArray[np.bool_] | None
    unit: float
    pace: float
    guide: _Guide
    stop_event: threading.Event | None = None


@dataclass(frozen=True)
class _Guide:
    """Where a path between the keys would plausibly be at each moment: the cubic Hermite
    curve from key a's root to key b's on the ground, leaving a and reaching b along the
    keys' facings (tangents as long as the chord), at a uniform rate over the gap.

    Space-time D_node says how close the trees are to each other, not where they should
    meet: two straight-running trees meet at the corner of a turn, facing apart by the whole
    turn, or a walking tree never keeps up with a running one. Nodes far off the guide (in
    place for their time, or in heading) are expanded later and their segments taken less.

    p0, p1: (2,) key roots (x, z) m; m0, m1: (2,) tangents m; target: gap (frames);
    heading_s: metres of deviation per radian of heading, per m/s of the guide's speed.
    pursuit_s / slack_m: a node more than ``slack_m`` beside the guide is measured against
    the heading that closes the excess in ``pursuit_s`` (:meth:`_pursuit_heading`).
    """

    p0: NDArray[np.float64]
    p1: NDArray[np.float64]
    m0: NDArray[np.float64]
    m1: NDArray[np.float64]
    target: int
    fps: float
    heading_s: float
    pursuit_s: float = 1.0
    slack_m: float = 0.0

    @staticmethod
    def between(a: KeyPose, b: KeyPose, target: int, db: Database, heading_s: float,
                pursuit_s: float = 1.0, slack_m: float = 0.0) -> _Guide:
        ya = float(feat.heading_angles(a.gpos, db.roles))
        yb = float(feat.heading_angles(b.gpos, db.roles))
        r = db.skeleton.root
        p0 = np.asarray(a.gpos[r], np.float64)[[0, 2]]
        p1 = np.asarray(b.gpos[r], np.float64)[[0, 2]]
        length = float(np.hypot(*(p1 - p0)))
        m0 = length * np.array([np.sin(ya), np.cos(ya)])
        m1 = length * np.array([np.sin(yb), np.cos(yb)])
        return _Guide(p0, p1, m0, m1, max(int(target), 1), float(db.fps), heading_s,
                      pursuit_s, slack_m)

    def deviation(
        self,
        time: NDArray[np.int64],
        root_xz: NDArray[np.float64],
        yaw: NDArray[np.float64],
        forward: bool,
    ) -> NDArray[np.float64]:
        """``(n,)`` metres off the guide of nodes at ``time`` frames from their tree's key
        (``forward``: T_out), ground root ``root_xz (n, 2)`` and heading ``yaw (n,)`` rad:
        distance to the guide's point at that moment, plus the heading difference (chord of
        the unit circle, about the angle) times ``heading_s`` times the guide's speed."""
        t = np.asarray(time, np.float64)
        s = np.clip((t if forward else self.target - t) / self.target, 0.0, 1.0)[:, None]
        s2, s3 = s * s, s * s * s
        p = ((2 * s3 - 3 * s2 + 1) * self.p0 + (s3 - 2 * s2 + s) * self.m0
             + (-2 * s3 + 3 * s2) * self.p1 + (s3 - s2) * self.m1)
        v = ((6 * s2 - 6 * s) * self.p0 + (3 * s2 - 4 * s + 1) * self.m0
             + (-6 * s2 + 6 * s) * self.p1 + (3 * s2 - 2 * s) * self.m1)
        speed = np.hypot(v[:, 0], v[:, 1]) * self.fps / self.target  # m/s along the guide
        off = np.asarray(root_xz) - p
        ref = self._pursuit_heading(v, off, speed, forward)
        turn = 2.0 * np.abs(np.sin(0.5 * (np.asarray(yaw) - ref)))
        return np.hypot(*off.T) + self.heading_s * speed * turn

    def _pursuit_heading(
        self,
        v: NDArray[np.float64],
        off: NDArray[np.float64],
        speed: NDArray[np.float64],
        forward: bool,
    ) -> NDArray[np.float64]:
        """``(n,)`` the heading (rad) a node should travel: along the guide's tangent ``v``
        (n, 2) where it is on the guide, else turned to close its sideways offset (the part
        of ``off`` (n, 2) m across the tangent beyond ``slack_m``) within ``pursuit_s`` at
        the guide's ``speed`` (n,) m/s (pure pursuit). A T_in node (not ``forward``) grows into the
        past, so it should travel away from the guide: its earlier frames lie on it.

        Measured against the tangent alone, the turn that brings a stray tree back costs as
        much as the offset it removes, and a tree that drifted a metre aside in its first
        steps (a walk's sway, a run clip's curve) runs beside the other one to the end."""
        along = v / np.maximum(np.hypot(v[:, 0], v[:, 1]), 1e-9)[:, None]
        across = np.stack([along[:, 1], -along[:, 0]], axis=1)
        lateral = np.sum(off * across, axis=1)  # metres to the side of the guide
        # Within the slack a node has not strayed (a walk sways, a clip curves a little):
        # the tangent alone, as nodes on the guide; beyond it, the excess is closed.
        lateral = np.sign(lateral) * np.maximum(np.abs(lateral) - self.slack_m, 0.0)
        ahead = np.maximum(speed, 0.5) * self.pursuit_s  # metres to close it in
        sign = -1.0 if forward else 1.0
        aim = along * ahead[:, None] + sign * across * lateral[:, None]
        return np.asarray(np.arctan2(aim[:, 0], aim[:, 1]))

    def speed(self, time: NDArray[np.int64], forward: bool) -> NDArray[np.float64]:
        """``(n,)`` the guide's ground speed (m/s) at ``time`` frames from a tree's key."""
        t = np.asarray(time, np.float64)
        s = np.clip((t if forward else self.target - t) / self.target, 0.0, 1.0)[:, None]
        s2 = s * s
        v = ((6 * s2 - 6 * s) * self.p0 + (3 * s2 - 4 * s + 1) * self.m0
             + (-6 * s2 + 6 * s) * self.p1 + (3 * s2 - 2 * s) * self.m1)
        return np.asarray(np.hypot(v[:, 0], v[:, 1]) * self.fps / self.target)


@dataclass(frozen=True)
class _ConnectLimits:
    """When two windows connect: requested duration ``target`` (frames), largest mean
    point distance ``distance_m`` over the window, accepted duration ratio ``max_warp``;
    ``stop_event`` is looked at between query chunks."""

    target: int
    distance_m: float
    max_warp: float
    stop_event: threading.Event | None = None


def _change_positions(db: Database) -> NDArray[np.int64]:
    """Sorted db frames where the contacts change, plus every clip's first frame (segments
    never cross clips): (C,) int64, about one frame in ten. Cached on the database object.

    This, not a per-frame table, is what each worker keeps: at 10 M frames the two per-frame
    tables it replaces were 160 MB per worker; :func:`_next_change`/:func:`_prev_change`
    give the same values by a binary search."""
    cached = getattr(db, "_change_pos", None)
    if cached is not None:
        return cached
    change = contact_changes(np.asarray(db.contacts))
    change[np.asarray(db.clip_starts)] = True
    pos = np.flatnonzero(change).astype(np.int64)
    db._change_pos = pos  # type: ignore[attr-defined]
    return pos


def _next_change(db: Database, f: NDArray[np.int64]) -> NDArray[np.int64]:
    """Per db frame in ``f``: the next frame (> f) where contacts change, clamped to the
    clip's last frame. (n,) int64."""
    pos = _change_positions(db)
    i = np.searchsorted(pos, f, side="right")
    nxt = np.where(i < pos.size, pos[np.minimum(i, pos.size - 1)], db.num_frames)
    stops = np.asarray(db.clip_stops)[np.asarray(db.clip_ids)[f]] - 1
    return np.minimum(nxt, stops).astype(np.int64)


def _prev_change(db: Database, f: NDArray[np.int64]) -> NDArray[np.int64]:
    """Per db frame in ``f``: the previous frame (< f) where contacts change, clamped to the
    clip's first frame. (n,) int64."""
    pos = _change_positions(db)
    i = np.searchsorted(pos, f, side="left") - 1
    prv = np.where(i >= 0, pos[np.maximum(i, 0)], -1)
    starts = np.asarray(db.clip_starts)[np.asarray(db.clip_ids)[f]]
    return np.maximum(prv, starts).astype(np.int64)


def _speeds_at(db: Database, f: NDArray[np.int64]) -> NDArray[np.float64]:
    """Horizontal root speed (m/s) at db frames ``f`` (n,): the forward difference within
    the clip (the backward one at a clip's last frame; 0 for a one-frame clip). Computed
    from the mapped root positions, bit-identical to :func:`_root_speeds`' entries, so no
    worker keeps a per-frame table of them."""
    f = np.asarray(f, np.int64)
    cid = np.asarray(db.clip_ids)[f]
    last = np.asarray(db.clip_stops)[cid] - 1
    single = last == np.asarray(db.clip_starts)[cid]
    # The frame whose forward difference is used: f itself, or the one before a clip's end.
    g = np.where(f == last, np.maximum(f - 1, 0), f)
    g = np.minimum(g, max(db.num_frames - 2, 0))
    rp = db.root_positions
    a = np.asarray(rp[g], np.float64)[:, [0, 2]]
    b = np.asarray(rp[np.minimum(g + 1, db.num_frames - 1)], np.float64)[:, [0, 2]]
    v = np.linalg.norm(b - a, axis=1) * db.fps
    return np.where(single, 0.0, v)


def _root_speeds(db: Database) -> NDArray[np.float64]:
    """Horizontal root speed (m/s) per db frame, forward difference within each clip (the
    backward one at a clip's last frame): (F,) float64, computed on each call (not cached:
    at 10 M frames it is 80 MB a worker would keep)."""
    r = np.asarray(db.root_positions, np.float64)[:, [0, 2]]
    v = np.zeros(db.num_frames)
    if db.num_frames > 1:
        step = np.linalg.norm(np.diff(r, axis=0), axis=1) * db.fps
        v[:-1] = step
        last = np.asarray(db.clip_stops) - 1
        v[last] = np.where(last > np.asarray(db.clip_starts), v[np.maximum(last - 1, 0)], 0.0)
    return v


def prepare_search(db: Database, labels: dict[str, list[str]] | None = None) -> None:
    """Build now what the first search would otherwise build on the database inside its
    budget: the kd-tree for ``labels``, the contact-change positions, the speed bands'
    kd-trees (transition candidates), the fastest speed for
    ``labels`` and the snap thresholds of every content label (the diagnostics count snaps
    against them)."""
    db.prepare(labels)
    _change_positions(db)
    _band_trees(db)
    fastest_speed_m_s(db, labels)
    reference.prepare(db)


FASTEST_PERCENTILE = 99.0  # the database's "fastest" motion: this percentile of root speed
_FASTEST_CACHE_SIZE = 64  # label filter x exclusion combinations remembered per database
_FASTEST_LOCK = threading.Lock()  # in-process servers search from several threads


def _fastest_key(
    labels: dict[str, list[str]] | None, allowed: NDArray[np.bool_] | None
) -> tuple[object, ...]:
    """Cache key of a (label filter, allowed frames) pair: the filter's sorted items and a
    digest of the packed mask (~1 ms at 10 M frames, against ~120 ms for the percentile)."""
    lab = tuple(sorted((k, tuple(v)) for k, v in labels.items())) if labels else ()
    if allowed is None:
        return (lab, None)
    bits = np.packbits(np.asarray(allowed, bool))
    return (lab, int(np.asarray(allowed).size), hashlib.blake2b(bits.tobytes()).digest())


def fastest_speed_m_s(
    db: Database,
    labels: dict[str, list[str]] | None = None,
    allowed: NDArray[np.bool_] | None = None,
) -> float:
    """The fastest horizontal root speed (m/s) the search can play at recorded speed: the
    99th percentile over the database frames the label filter and ``allowed`` leave (0 when
    they leave none). A pair whose keys are farther apart than this times the largest warp
    cannot be met at natural speed. Cached on the database per filter and mask (it is an
    O(frames) percentile, asked for by every pair that ends best effort or off its speed)."""
    key = _fastest_key(labels, allowed)
    with _FASTEST_LOCK:
        cache: dict[tuple[object, ...], float] | None = getattr(db, "_fastest_cache", None)
        if cache is None:
            cache = {}
            db._fastest_cache = cache  # type: ignore[attr-defined]
        hit = cache.get(key)
    if hit is not None:
        return hit
    mask = np.ones(db.num_frames, bool) if allowed is None else np.asarray(allowed, bool).copy()
    if labels:
        clips = clip_mask(db.clip_labels, db.label_values(), labels)
        mask &= clips[np.asarray(db.clip_ids)]
    v = _root_speeds(db)[mask]
    fastest = float(np.percentile(v, FASTEST_PERCENTILE)) if v.size else 0.0
    with _FASTEST_LOCK:
        if len(cache) >= _FASTEST_CACHE_SIZE:
            cache.pop(next(iter(cache)))  # the oldest: a bounded cache, not an LRU
        cache[key] = fastest
    return fastest


def alignment(
    db_gpos: NDArray[np.floating],
    target_origin: NDArray[np.floating],
    target_yaw: float,
    roles: object,
) -> tuple[float, NDArray[np.float64]]:
    """Yaw ``theta`` and ``shift`` placing a db pose's root frame onto a target root frame."""
    origin, yaw = feat.root_frames(np.asarray(db_gpos, np.float64), roles)  # type: ignore[arg-type]
    theta = float(target_yaw - yaw)
    q = rot.from_yaw(np.array(theta))
    shift = np.asarray(target_origin, np.float64) - rot.rotate(q, origin)
    shift[1] = 0.0
    return theta, shift


def place(
    points: NDArray[np.floating], theta: float, shift: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Apply an alignment to db-space points ``[..., 3]``."""
    q = rot.from_yaw(np.array(theta))
    return rot.rotate(q, np.asarray(points, np.float64)) + shift


def search_pair(
    db: Database,
    key_a: KeyPose,
    key_b: KeyPose,
    target_frames: int,
    params: SearchParams,
    *,
    labels: dict[str, list[str]] | None = None,
    allowed: NDArray[np.bool_] | None = None,
    stop_event: threading.Event | None = None,
    rng: np.random.Generator | None = None,
) -> SearchResult:
    """Grow T_out from ``key_a`` and T_in from ``key_b`` until they connect (see module doc).

    The search stops at the first of: connected (plus ``extra_iterations``), the wall-clock
    ``params.budget_ms``, ``params.max_iterations``, the node cap, or ``stop_event``.
    Leaves are chosen by space-time D_node: a node's distance to the other tree counts its
    hands, feet and head in the world and its time on the pair's timeline (frames from key a;
    a T_in node sits at ``target - time``), the time measured as the distance covered at
    the pace between the keys. So a long gap grows deep trees that meet in time too, instead
    of shallow ones that meet in space at a fraction of the duration.
    """
    _change_positions(db)
    # The budget counts the search itself, not the database's one-time tables above.
    t_start = time.perf_counter()
    rng = rng or np.random.default_rng(0)
    T = max(int(target_frames), 1)
    max_time = int(np.ceil(T * params.max_warp))
    # The keys' own speed is unknown (single poses): the pace between them stands in for it.
    ra, rb = key_a.gpos[db.skeleton.root], key_b.gpos[db.skeleton.root]
    pace = float(np.hypot(*(rb - ra)[[0, 2]])) * db.fps / T
    ctx = _GrowContext(
        db=db,
        params=params,
        labels=labels,
        allowed=allowed,
        unit=float(np.mean(db.leg_lengths)) / np.sqrt(5),  # feature distance -> mean metres
        pace=pace,
        guide=_Guide.between(key_a, key_b, T, db, params.heading_s, params.pursuit_s,
                             params.guide_slack_m),
        stop_event=stop_event,
    )
    # Metres per frame of time difference in D_node, over the 5 points (15-d norm): at least
    # a slow walk's pace, so that keys placed on one spot still grow to the gap's duration.
    m_per_frame = params.time_weight * max(pace, 0.5) / db.fps * np.sqrt(5)
    # Metres per radian of heading difference, likewise (the roots' drift in heading_s).
    m_per_rad = params.heading_s * max(pace, 0.5) * np.sqrt(5)

    trees = (Tree(forward=True), Tree(forward=False))
    keys = (key_a, key_b)
    for tree, key in zip(trees, keys, strict=True):
        tree.add(
            frame=key.frame,
            theta=0.0,
            shift=np.zeros(3),
            time=0,
            parent=-1,
            cost=0.0,
            points=key.points,
            yaw=float(feat.root_frames(key.gpos, db.roles)[1]),
            root=np.asarray(key.gpos[db.skeleton.root], np.float64)[[0, 2]],
        )
    segs = (_Segments(), _Segments())
    best: Connection | None = None
    found = 0
    iterations = 0
    stop_after: int | None = None
    cap = params.node_cap()
    reason = STOP_BUDGET
    budget_s = params.budget_ms / 1e3 if params.budget_ms > 0 else np.inf
    d_node = [np.zeros(0), np.zeros(0)]  # per tree: space-time distance to the other tree
    seen = [0, 0]  # nodes of each tree that d_node of the other already accounts for
    try:
        for it in range(params.max_iterations):
            _check(stop_event)
            if len(trees[0]) + len(trees[1]) >= cap:
                reason = STOP_NODE_LIMIT
                break
            if it and time.perf_counter() - t_start >= budget_s:
                reason = STOP_CONNECTED if best is not None else STOP_TIME
                break
            iterations = it + 1
            # D_node: space-time distance of every node to the closest node of the other tree.
            # Trees only grow, so each node's distance only shrinks: update it with the
            # nodes added since the last iteration instead of querying everything again.
            pts = [_spacetime(t, T, m_per_frame, m_per_rad) for t in trees]
            d_node = [_update_d_node(d_node[s], pts[s], pts[1 - s], seen[1 - s], stop_event)
                      for s in (0, 1)]
            seen = [len(trees[0]), len(trees[1])]
            for side in (0, 1):
                _check(stop_event)
                tree = trees[side]
                cand = np.flatnonzero(
                    ~np.asarray(tree.expanded, bool)
                    & (tree.time_array() < max_time - params.min_segment)
                ).astype(np.int64)
                room = cap - len(trees[0]) - len(trees[1])
                if cand.size == 0 or room <= 0:
                    continue
                dn = (d_node[side][cand] + 1e-6 * rng.random(cand.size)
                      + params.guide_weight * np.sqrt(5) * ctx.guide.deviation(
                          tree.time_array()[cand], tree.root_array()[cand],
                          tree.yaw_array()[cand], tree.forward))
                # Never more leaves than the node cap leaves room for (k nodes each at most):
                # the default request is far below it, so its leaves are unchanged.
                n_leaves = min(params.b, max(1, -(-room // params.k)))
                leaves = cand[np.argsort(dn)[:n_leaves]]
                # Children follow the guide only once the plain search has had its strict
                # iterations: pose-nearest children keep the motion closest to the database's.
                new = _grow(ctx, tree, keys[side], leaves, room, it >= params.strict_iterations)
                if new is None:
                    continue
                segs[side].add(new)
                # Fast motions (runs) move the feature points far between frames; when the
                # strict threshold has found nothing for a while, accept looser windows.
                limits = _ConnectLimits(
                    T, params.connect_distance_m * _loosen(params, it), params.max_warp,
                    stop_event,
                )
                c, n_found = _connect(trees, segs, side, new, limits, params)
                found += n_found
                if c is not None and (best is None or c.cost < best.cost):
                    best = c
            if best is not None and stop_after is None:
                stop_after = it + params.extra_iterations
            if stop_after is not None and it >= stop_after:
                reason = STOP_CONNECTED
                break
        else:
            if best is not None:
                reason = STOP_CONNECTED
        if best is None and segs[0].parts:
            # Budget spent without a connection: the trees usually do meet, but at a duration
            # the warp limit rejects (the database moves faster than the keys ask for) or
            # just beyond the last distance threshold. One pass over everything grown,
            # accepting a larger warp and a wider distance, still beats the best-effort
            # long blend (the pair's diagnostics flag the warp).
            _check(stop_event)
            everything = segs[0].arrays()
            assert everything is not None
            loosen = _loosen(params, iterations - 1) * params.fallback_loosen
            limits = _ConnectLimits(
                T, params.connect_distance_m * loosen, params.fallback_warp, stop_event
            )
            best, n_found = _connect(trees, segs, 0, everything, limits, params)
            found += n_found
    except _Stopped:
        reason = STOP_CANCELLED
    if reason == STOP_NODE_LIMIT:
        log.info("pair search stopped at the node cap (%d nodes): best effort", cap)
    return SearchResult(
        trees[0], trees[1], best, best is not None, iterations, found, reason
    )


def _loosen(params: SearchParams, it: int) -> float:
    """Factor on the connection distance after ``it`` iterations (see :class:`SearchParams`)."""
    late = max(0, it - params.strict_iterations)
    return min(1.0 + params.loosen_per_iteration * late, params.max_loosen)


def _min_dist(
    a: NDArray[np.float64], b: NDArray[np.float64], stop_event: threading.Event | None
) -> NDArray[np.float64]:
    """``(len(a),)`` distance of each row of ``a`` to its nearest row of ``b`` (inf if ``b``
    is empty), brute force in blocks of about 2**21 pairs (a few ms each)."""
    out = np.full(a.shape[0], np.inf)
    if a.shape[0] == 0 or b.shape[0] == 0:
        return out
    rows = max(1, (1 << 21) // b.shape[0])
    for r0 in range(0, a.shape[0], rows):
        _check(stop_event)
        out[r0 : r0 + rows] = cdist(a[r0 : r0 + rows], b).min(axis=1)
    return out


def _update_d_node(
    d: NDArray[np.float64],
    pts: NDArray[np.float64],
    other: NDArray[np.float64],
    other_seen: int,
    stop_event: threading.Event | None,
) -> NDArray[np.float64]:
    """D_node of one tree's nodes ``pts`` against all of ``other``, given ``d`` for its
    first ``len(d)`` nodes against the other's first ``other_seen`` nodes."""
    old = np.minimum(d, _min_dist(pts[: d.size], other[other_seen:], stop_event))
    return np.concatenate([old, _min_dist(pts[d.size :], other, stop_event)])


def _spacetime(
    tree: Tree, target: int, m_per_frame: float, m_per_rad: float
) -> NDArray[np.float64]:
    """``(n, 18)``: each node's 15 world point coordinates, its time on the pair's timeline
    (frames after key a) in metres (``m_per_frame``) and its heading as a point on a circle
    of radius ``m_per_rad`` (two headings a small angle apart differ by about that angle
    times ``m_per_rad``)."""
    t = tree.time_array().astype(np.float64)
    if not tree.forward:
        t = target - t
    yaw = tree.yaw_array()
    return np.concatenate([tree.points_array(), (t * m_per_frame)[:, None],
                           m_per_rad * np.stack([np.sin(yaw), np.cos(yaw)], axis=1)], axis=1)


# Transition candidates: database frames grouped by root speed in bands a factor
# SPEED_BAND_RATIO wide from SPEED_BAND_FLOOR_M_S up (slower: one standing band), each with a
# kd-tree over at most SPEED_BAND_FRAMES of its frames (chosen evenly), built on first use.
# 4,000 rather than 20,000: every server worker holds its own trees (0.6 MB a band, up to
# ~16 bands), and at 10 M frames 20,000 took a worker 228 MiB beyond the shared map against
# the 200 allowed; scenes (seeds 1-4) and the held-out 2-s figures came out the same.
SPEED_BAND_RATIO = 1.25
SPEED_BAND_FLOOR_M_S = 0.25
SPEED_BAND_FRAMES = 4000
_BAND_LOCK = threading.Lock()


def _speed_band(v: NDArray[np.float64]) -> NDArray[np.int64]:
    """Band index of root speeds ``v`` (m/s): -1 below the floor (standing), then 0, 1, ..."""
    v = np.asarray(v, np.float64)
    b = np.floor(np.log(np.maximum(v, 1e-9) / SPEED_BAND_FLOOR_M_S) / np.log(SPEED_BAND_RATIO))
    return np.where(v < SPEED_BAND_FLOOR_M_S, -1, b).astype(np.int64)


def _band_trees(db: Database) -> dict[int, tuple[cKDTree, NDArray[np.int64]]]:
    """Per speed band that has frames: the kd-tree over (up to :data:`SPEED_BAND_FRAMES` of)
    the database frames whose root speed lies in it, and those frames. Built at once on
    first use (one pass over the root speeds) and cached on the database: at most about
    0.6 MB a band, whatever the database's size."""
    with _BAND_LOCK:
        cached: dict[int, tuple[cKDTree, NDArray[np.int64]]] | None = getattr(
            db, "_band_trees", None)
        if cached is not None:
            return cached
        # int8 bands from speeds in blocks, one pass per band: no (F,) float64 or int64
        # arrays (80 MB each at 10 M frames).
        bands = np.empty(db.num_frames, np.int8)
        for c0 in range(0, db.num_frames, 1 << 20):
            f = np.arange(c0, min(c0 + (1 << 20), db.num_frames), dtype=np.int64)
            bands[f] = np.clip(_speed_band(_speeds_at(db, f)), -1, 127)
        trees = {}
        for band in np.unique(bands).tolist():
            frames = np.flatnonzero(bands == band).astype(np.int64)
            if frames.size > SPEED_BAND_FRAMES:
                frames = frames[np.linspace(0, frames.size - 1, SPEED_BAND_FRAMES).astype(np.int64)]
            trees[band] = (cKDTree(np.asarray(db.features[frames], np.float64)), frames)
        db._band_trees = trees  # type: ignore[attr-defined]
        return trees


def _transition_candidates(
    ctx: _GrowContext,
    queries: NDArray[np.float32],
    bands: NDArray[np.int64],
    count: int,
    forward: bool,
) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """Per query pose ``(n, 15)``: the ``count`` nearest frames of its speed ``bands`` (n,)
    that the request may use (label filter, ``allowed``, room for a segment), as db frames
    ``(n, count)`` (-1 where fewer) and feature distances. A walking pose's nearest poses
    are all walks (a run's nearest pose is some three times farther than its 16th nearest
    walk): only these let a tree change its gait when the guide asks for another speed."""
    db, params = ctx.db, ctx.params
    out_f = np.full((len(queries), count), -1, np.int64)
    out_d = np.full((len(queries), count), np.inf)
    clips_ok = None
    if ctx.labels:
        clips_ok = clip_mask(db.clip_labels, db.label_values(), ctx.labels)
    trees = _band_trees(db)
    for band in np.unique(bands):
        hit = trees.get(int(band))
        if hit is None:
            continue
        kd, frames = hit
        rows = np.flatnonzero(bands == band)
        fetch = min(kd.n, 4 * count)
        d, i = kd.query(np.asarray(queries[rows], np.float64), k=fetch)
        d, i = np.asarray(d).reshape(rows.size, fetch), np.asarray(i).reshape(rows.size, fetch)
        f = frames[i]
        cid = np.asarray(db.clip_ids)[f]
        if forward:
            ok = db.frames_left(f) >= params.min_segment
        else:
            ok = f - np.asarray(db.clip_starts)[cid] >= params.min_segment
        if ctx.allowed is not None:
            ok &= ctx.allowed[f]
        if clips_ok is not None:
            ok &= clips_ok[cid]
        for r, row in enumerate(rows):  # loops over leaves, not frames
            sel = np.flatnonzero(ok[r])[:count]
            out_f[row, : sel.size] = f[r, sel]
            out_d[row, : sel.size] = d[r, sel]
    return out_f, out_d


def _travel_yaw(
    db: Database,
    first: NDArray[np.int64],
    length: NDArray[np.int64],
    theta: NDArray[np.float64],
    node_frame: NDArray[np.int64],
) -> NDArray[np.float64]:
    """World heading (rad, yaw about +Y from +Z) of each segment ``(n,)``: the direction its
    root travels from its first to its last frame, turned by the alignment ``theta``; where
    the root moves less than 5 cm (standing), the facing at ``node_frame``. The facing
    alone swings some 15 degrees either way with every step, more than a turn accumulates
    over a few segments, so it cannot steer turns."""
    rp = db.root_positions
    last = first + length - 1
    d = np.asarray(rp[last], np.float64)[:, [0, 2]] - np.asarray(rp[first], np.float64)[:, [0, 2]]
    travel = np.arctan2(d[:, 0], d[:, 1])
    facing = feat.heading_angles(np.asarray(db.global_positions[node_frame], np.float64),
                                 db.roles)
    return theta + np.where(np.hypot(d[:, 0], d[:, 1]) >= 0.05, travel, facing)


def _grow(
    ctx: _GrowContext,
    tree: Tree,
    key: KeyPose,
    leaves: NDArray[np.int64],
    room: int | None = None,
    late: bool = False,
) -> _SegmentFrames | None:
    """Expand ``leaves`` by their k nearest database poses, adding the new nodes to ``tree``
    (at most ``room`` of them); returns the new segments' frames (None if no neighbour gave
    a segment). Raises :class:`_Stopped` when the stop event is set.

    Each leaf's ``3k`` nearest poses are placed first, and the k kept are those whose pose,
    speed and segment (where it leaves the tree: off the pair's guide, :class:`_Guide`)
    fit best: pose-nearest alone, a walking leaf's children all walk straight on."""
    stop = ctx.stop_event
    room = np.iinfo(np.int64).max if room is None else room
    db, params = ctx.db, ctx.params
    roles = db.roles
    fj = list(roles.feature_joints)
    gpos = db.global_positions
    queries = np.stack(
        [key.feature if n == 0 else np.asarray(db.features[tree.frame[n]]) for n in leaves]
    )
    min_rem = params.min_segment if tree.forward else -params.min_segment
    nb_f, nb_d = db.knn(
        queries, params.k * 3, labels=ctx.labels, min_remaining=min_rem, allowed=ctx.allowed,
        eps=KNN_EPS,
    )
    leaf_frame = np.array([0 if n == 0 else tree.frame[n] for n in leaves], np.int64)
    leaf_v = np.where(np.asarray(leaves) == 0, ctx.pace, _speeds_at(db, leaf_frame))
    # Children follow the guide once the plain search has had its strict iterations
    # (``late``), or where the leaf has strayed from the guide: pose-nearest children keep
    # the motion closest to the database's, and on held-out keys steering them from the
    # start cost foot skate.
    lv = np.asarray(leaves)
    leaf_dev = ctx.guide.deviation(tree.time_array()[lv], tree.root_array()[lv],
                                   tree.yaw_array()[lv], tree.forward)
    steer = np.where(late | (leaf_dev > params.guide_slack_m), params.guide_child_weight, 0.0)
    if steer.any():
        # Steered leaves moving at a speed far from the guide's get a few neighbours of its
        # speed.
        need = ctx.guide.speed(tree.time_array()[lv], tree.forward)
        off = (steer > 0) & ((leaf_v * SPEED_BAND_RATIO < need)
                             | (leaf_v > need * SPEED_BAND_RATIO))
        if off.any():
            extra_f = np.full((len(leaves), max(1, params.k // 4)), -1, np.int64)
            extra_d = np.full(extra_f.shape, np.inf)
            extra_f[off], extra_d[off] = _transition_candidates(
                ctx, queries[off], _speed_band(need[off]), extra_f.shape[1], tree.forward)
            nb_f = np.concatenate([nb_f, extra_f], axis=1)
            nb_d = np.concatenate([np.asarray(nb_d, np.float64), extra_d], axis=1)
    # Every candidate (leaf row, neighbour) at once: its segment, alignment and guide fit.
    row, col = np.nonzero(nb_f >= 0)
    if row.size == 0:
        for leaf in leaves:
            tree.expanded[int(leaf)] = True
        return None
    f = nb_f[row, col].astype(np.int64)
    clip_start = np.asarray(db.clip_starts)[np.asarray(db.clip_ids)[f]]
    if tree.forward:
        end = np.maximum(_next_change(db, f), f + params.min_segment)
        end = np.minimum(np.minimum(end, f + params.max_segment), f + db.frames_left(f))
        first, length = f + 1, end - f
    else:
        start = np.minimum(_prev_change(db, f), f - params.min_segment)
        start = np.maximum(np.maximum(start, f - params.max_segment), clip_start)
        first, length = start, f - start
    # Alignment of each neighbour onto its leaf's root frame (yaw + horizontal shift).
    _check(stop)
    leaf_g = np.stack(
        [key.gpos if n == 0 else place(gpos[tree.frame[n]], tree.theta[n], tree.shift[n])
         for n in leaves]
    )
    l_origin, l_yaw = feat.root_frames(leaf_g, roles)
    n_origin = np.empty((f.size, 3))
    n_yaw = np.empty(f.size)
    for c0 in range(0, f.size, _STOP_NODES):
        _check(stop)
        sl = slice(c0, c0 + _STOP_NODES)
        n_origin[sl], n_yaw[sl] = feat.root_frames(np.asarray(gpos[f[sl]], np.float64), roles)
    theta = l_yaw[row] - n_yaw
    q = rot.from_yaw(theta)
    shift = l_origin[row] - rot.rotate(q, n_origin)
    shift[:, 1] = 0.0
    node_frame = first + length - 1 if tree.forward else first
    node_time = np.asarray(tree.time, np.int64)[np.asarray(leaves)[row]] + length
    node_yaw = _travel_yaw(db, first, np.maximum(length, 1), theta, node_frame)
    node_root = (rot.rotate(q, np.asarray(db.root_positions[node_frame], np.float64))
                 + shift)[:, [0, 2]]
    # Rank by pose distance plus root-speed difference (metres-equivalent) plus how far the
    # segment leaves the pair's guide, then keep k per leaf, skipping neighbours a few frames
    # from one already taken (same motion).
    nb_v = _speeds_at(db, f)
    score = nb_d[row, col] * ctx.unit + params.speed_weight * np.abs(nb_v - leaf_v[row])
    score = score + steer[row] * ctx.guide.deviation(node_time, node_root, node_yaw,
                                                             tree.forward)
    score = np.where(length > 0, score, np.inf)
    cand = np.lexsort((score, row))  # by leaf, best first within a leaf
    chosen: list[int] = []
    gap = params.min_segment // 2 + 1
    _check(stop)
    starts = np.searchsorted(row[cand], np.arange(len(leaves)))
    stops = np.searchsorted(row[cand], np.arange(len(leaves)), side="right")
    for li, leaf in enumerate(leaves):
        if li % _STOP_LEAVES == _STOP_LEAVES - 1:
            _check(stop)
        if len(chosen) >= room:
            break
        tree.expanded[int(leaf)] = True
        taken = 0
        blocked: set[int] = set()  # frames within `gap` of one already taken
        for c in cand[starts[li]:stops[li]].tolist():
            if taken >= params.k or len(chosen) >= room:
                break
            fc = int(f[c])
            if fc in blocked or not np.isfinite(score[c]):
                continue
            taken += 1
            blocked.update(range(fc - gap + 1, fc + gap))
            chosen.append(c)
    if not chosen:
        return None
    sel = np.asarray(chosen, np.int64)
    f, first, length, theta, shift = f[sel], first[sel], length[sel], theta[sel], shift[sel]
    q = q[sel]
    leaf_arr = np.asarray(leaves, np.int64)[row[sel]]
    # The path cost counts the transitions only (the guide steers, it does not judge).
    dist_arr = (nb_d[row[sel], col[sel]] * ctx.unit
                + params.speed_weight * np.abs(nb_v[sel] - leaf_v[row[sel]]))
    node_yaw, node_root = node_yaw[sel], node_root[sel]
    # All segment frames at once.
    seg_id = np.repeat(np.arange(f.size), length)
    offs = np.arange(seg_id.size) - np.repeat(np.cumsum(length) - length, length)
    frames = first[seg_id] + offs
    pts = np.empty((frames.size, 15))
    for c0 in range(0, frames.size, 8 * _STOP_NODES):
        _check(stop)
        sl = slice(c0, c0 + 8 * _STOP_NODES)
        sid = seg_id[sl]
        p = rot.rotate(q[sid][:, None, :], np.asarray(gpos[frames[sl]][:, fj], np.float64))
        pts[sl] = (p + shift[sid][:, None, :]).reshape(-1, 15)
    left = length[seg_id] - 1 - offs  # frames after this one in its segment
    nodes = np.empty(f.size, dtype=np.int64)
    ends = np.cumsum(length) - 1
    _check(stop)
    for s in range(f.size):
        if s % _STOP_NODES == _STOP_NODES - 1:
            _check(stop)
        leaf = int(leaf_arr[s])
        node_row = ends[s] if tree.forward else ends[s] - length[s] + 1
        nodes[s] = tree.add(
            frame=int(frames[node_row]),
            theta=float(theta[s]),
            shift=shift[s],
            time=tree.time[leaf] + int(length[s]),
            parent=leaf,
            cost=tree.cost[leaf] + float(dist_arr[s]),
            points=pts[node_row].reshape(5, 3),
            seg_start=int(first[s]),
            seg_stop=int(first[s] + length[s]),
            anchor=int(f[s]),
            yaw=float(node_yaw[s]),
            root=node_root[s],
        )
    leaf_time = np.asarray(tree.time)[leaf_arr][seg_id]
    if tree.forward:
        times = leaf_time + 1 + offs  # frames after key a
    else:
        times = leaf_time + length[seg_id] - offs  # frames before key b
    return _SegmentFrames(points=pts, node=nodes[seg_id], frame=frames, time=times, left=left)


def _connect(
    trees: tuple[Tree, Tree],
    segs: tuple[_Segments, _Segments],
    side: int,
    new: _SegmentFrames,
    limits: _ConnectLimits,
    params: SearchParams,
) -> tuple[Connection | None, int]:
    """Best connection between the segment frames ``new`` of tree ``side`` and the other
    tree, and how many frame pairs connected.

    A pair of frames (one per tree) starts a blend window of up to ``window`` frames forward
    in both segments; it connects when the mean world-space point distance over the window
    is below ``limits.distance_m`` and the path's duration is within ``limits.max_warp``.
    """
    other = segs[1 - side]
    cat = other.arrays()
    if cat is None:
        return None, 0
    pts, node, frame, times, left = new.points, new.node, new.frame, new.time, new.left
    o_pts, o_node, o_frame, o_time, o_left = cat.points, cat.node, cat.frame, cat.time, cat.left
    target, warp, connect_distance_m = limits.target, limits.max_warp, limits.distance_m
    # Only frames that some frame of the other tree could complete to an allowed duration
    # (early on, when both trees are shallow, that is none of them).
    live = np.flatnonzero(
        (times + o_time.max() >= target / warp) & (times + o_time.min() <= target * warp)
    )
    if live.size == 0:
        return None, 0
    _check(limits.stop_event)
    radius = connect_distance_m * np.sqrt(5)
    kq = min(4, len(o_pts))
    # Approximate (eps=1): the candidates are only starts of windows checked exactly below,
    # and exact 15-d queries against a tree the query points are far from cost seconds on
    # large unconnected trees (measured: nearest found within 1.5% median, 4% p99, 30x faster).
    near = other.query(pts[live], kq, radius, limits.stop_event)
    i, jj = np.nonzero(near < len(o_pts))
    if i.size == 0:
        return None, 0
    j = near[i, jj]
    i = live[i]
    dur = times[i] + o_time[j]
    ok = (dur >= target / warp) & (dur <= target * warp)
    i, j, dur = i[ok], j[ok], dur[ok]
    if i.size == 0:
        return None, 0
    w = params.window
    win = np.minimum(np.minimum(left[i], o_left[j]) + 1, w)
    steps = np.arange(w)
    # Window distances in chunks of rows (elementwise, so chunking changes no value): all at
    # once, a large pair of trees needed gigabytes here.
    dist = np.empty(i.size)
    for c0 in range(0, i.size, 4 * _STOP_ROWS):
        _check(limits.stop_event)
        sl = slice(c0, c0 + 4 * _STOP_ROWS)
        ic, jc, wc = i[sl], j[sl], win[sl]
        valid = steps[None, :] < wc[:, None]
        ii = np.where(valid, ic[:, None] + steps, ic[:, None])
        jw = np.where(valid, jc[:, None] + steps, jc[:, None])
        if side == 0:
            ia, ib = pts[ii], o_pts[jw]
        else:
            ia, ib = o_pts[jw], pts[ii]
        d = np.linalg.norm(ia - ib, axis=-1) / np.sqrt(5)
        dist[sl] = (d * valid).sum(axis=1) / wc
    good = dist <= connect_distance_m
    if not good.any():
        return None, 0
    i, j, dur, win, dist = i[good], j[good], dur[good], win[good], dist[good]
    if side == 0:
        n_out, n_in = node[i], o_node[j]
        f_out, f_in, t_out, t_in = frame[i], o_frame[j], times[i], o_time[j]
    else:
        n_out, n_in = o_node[j], node[i]
        f_out, f_in, t_out, t_in = o_frame[j], frame[i], o_time[j], times[i]
    cost_out = np.asarray(trees[0].cost)[n_out]
    cost_in = np.asarray(trees[1].cost)[n_in]
    # Shorter windows blend more abruptly: charge for it.
    blend = dist * (1.0 + 0.5 * (w - win) / w)
    cost = path_cost(cost_out, cost_in, blend, dur, target, params.duration_weight)
    b = int(np.argmin(cost))
    return Connection(
        out_node=int(n_out[b]),
        in_node=int(n_in[b]),
        out_frame=int(f_out[b]),
        in_frame=int(f_in[b]),
        window=int(win[b]),
        time_out=int(t_out[b]),
        time_in=int(t_in[b]),
        distance=float(dist[b]),
        cost=float(cost[b]),
    ), int(i.size)
