"""Synthesis on real data: search, graph, blends, refinement and the streaming generator.

A small index of Bandai dataset-1 walks and runs (a few styles) is built once per session;
``walk_normal_001`` is in it but every synthesis here excludes it, so it acts as held out.
"""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import pytest

from dmg.evaluation import metrics
from dmg.index import Database
from dmg.motion import features as feat
from dmg.motion import rotations as rot
from dmg.motion.contacts import detect_contacts, floor_levels, foot_skate_cm_s
from dmg.motion.skeleton import Skeleton
from dmg.synthesis import (
    ExplicitPose,
    Keyframe,
    Placement,
    RequestError,
    SynthesisOptions,
    concatenate,
    stream,
    synthesize,
)
from dmg.synthesis.blend import Piece, blend_window, splice_forward, time_warp
from dmg.synthesis.graph import path_cost
from dmg.synthesis.refine import _pin_offsets, clean_foot_skate, two_bone_ik
from dmg.synthesis.search import KeyPose, SearchParams, SearchResult, _root_speeds, search_pair

HOLDOUT = "dataset-1_walk_normal_001"
STYLES = ("normal", "angry", "masculinity", "happy", "proud", "tired")


@pytest.fixture(scope="session")
def db(shared_data: Path) -> Database:
    folder = shared_data / "bandai-namco-1" / "data"
    names = [f"dataset-1_walk_{s}_00{t}" for s in STYLES for t in (1, 2)]
    names += [f"dataset-1_walk-{d}_{s}_001" for d in ("left", "right") for s in STYLES[:2]]
    names += [f"dataset-1_run_{s}_001" for s in STYLES[:4]]
    files = [folder / f"{n}.bvh" for n in names]
    missing = [f for f in files if not f.is_file()]
    if missing:
        pytest.skip(f"dataset-1 clips missing: {missing[:2]}")
    d = Database.build(files, progress=False, workers=2)
    d.prepare()
    return d


@pytest.fixture(scope="session")
def holdout(db: Database) -> tuple[int, int]:
    """(first db frame, frames) of the held-out clip."""
    c = db.clip_index(HOLDOUT)
    return int(db.clip_starts[c]), int(db.clip_stops[c] - db.clip_starts[c])


def _opts(**kw: object) -> SynthesisOptions:
    return SynthesisOptions(exclude_clips=[HOLDOUT], **kw)  # type: ignore[arg-type]


def _keys(db: Database, frames: list[int]) -> list[Keyframe]:
    return [Keyframe(time_s=f / db.fps, clip=HOLDOUT, frame=f) for f in frames]


def _key_pose(db: Database, f: int) -> KeyPose:
    g = np.asarray(db.global_positions[f], np.float64)
    return KeyPose(points=feat.world_feature_points(g, db.roles),
                   feature=np.asarray(db.features[f]), gpos=g, frame=f)


def _allowed(db: Database) -> np.ndarray:
    c = db.clip_index(HOLDOUT)
    a = np.ones(db.num_frames, bool)
    a[int(db.clip_starts[c]):int(db.clip_stops[c])] = False
    return a


@pytest.fixture(scope="session")
def walk_result(db: Database, holdout: tuple[int, int]):  # type: ignore[no-untyped-def]
    """Search result of a 2-s walk pair (frames 30 and 90 of the held-out clip)."""
    s, _ = holdout
    return search_pair(db, _key_pose(db, s + 30), _key_pose(db, s + 90), 60, SearchParams(),
                       allowed=_allowed(db), rng=np.random.default_rng(0))


@pytest.fixture(scope="session")
def walk_segments(db: Database, holdout: tuple[int, int]):  # type: ignore[no-untyped-def]
    """Keys every 2 s over the held-out walk, synthesized; with each segment, how many pair
    searches had run when it arrived (streaming: one per segment so far, never more)."""
    _, n = holdout
    frames = list(range(0, n, 60))
    searches: list[int] = []
    real_search = stream.search_pair

    def counting_search(*args, **kwargs) -> SearchResult:  # type: ignore[no-untyped-def]
        searches.append(1)
        return real_search(*args, **kwargs)

    segs, searched = [], []
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(stream, "search_pair", counting_search)
        for seg in synthesize(db, _keys(db, frames), _opts()):
            searched.append(len(searches))
            segs.append(seg)
    return frames, segs, searched


class CountingEvent(threading.Event):
    """A stop event that counts how often it is checked and, once armed with ``arm(n)``, sets
    itself at the (n+1)-th check after that: a cancellation at a known point of the work,
    independent of the machine's speed."""

    def __init__(self) -> None:
        super().__init__()
        self.checks = 0
        self.checks_after_set = 0
        self._set_at: int | None = None

    def arm(self, n: int) -> None:
        self._set_at = self.checks + n + 1

    def is_set(self) -> bool:
        self.checks += 1
        if self._set_at is not None and self.checks >= self._set_at and not super().is_set():
            self.set()
        if super().is_set():
            self.checks_after_set += 1
            return True
        return False


# --------------------------------------------------------------------------------------------
# Search and graph


def test_search_grows_both_trees_and_connects(walk_result) -> None:  # type: ignore[no-untyped-def]
    r = walk_result
    assert len(r.out_tree) > 1 and len(r.in_tree) > 1
    assert r.out_tree.forward and not r.in_tree.forward
    assert r.connected and r.connection is not None
    c = r.connection
    assert 0 < c.out_node < len(r.out_tree) and 0 < c.in_node < len(r.in_tree)
    assert c.distance <= SearchParams().connect_distance_m
    assert 60 / SearchParams().max_warp <= c.duration <= 60 * SearchParams().max_warp
    assert np.isfinite(c.cost) and c.cost >= c.distance


def test_search_falls_back_to_a_slower_warp_before_best_effort(db: Database, holdout) -> None:  # type: ignore[no-untyped-def]
    # 40 recorded frames of walk asked to last 60: a 1.5x warp. With the regular limit at
    # 1.02 no connection is allowed during the budget (the search would have to find a path
    # slowing down to within 2% of the gap in 3 iterations); the last pass accepts up to 2x.
    s, _ = holdout
    a, b = _key_pose(db, s + 30), _key_pose(db, s + 70)
    strict = SearchParams(max_warp=1.02, fallback_warp=1.02, max_iterations=3)
    r0 = search_pair(db, a, b, 60, strict, allowed=_allowed(db), rng=np.random.default_rng(0))
    assert not r0.connected and r0.connection is None
    relaxed = SearchParams(max_warp=1.02, fallback_warp=2.0, max_iterations=3)
    r1 = search_pair(db, a, b, 60, relaxed, allowed=_allowed(db), rng=np.random.default_rng(0))
    assert r1.connected and r1.connection is not None
    c = r1.connection
    assert 60 / 2.0 <= c.duration < 60 / 1.02  # shorter than the regular limit allows
    # The same trees were grown: the fallback only looks again at what the budget built.
    assert len(r1.out_tree) == len(r0.out_tree) and len(r1.in_tree) == len(r0.in_tree)


@pytest.mark.parametrize("frame", [30, 45])
def test_neighbours_follow_the_pace_between_keys(db: Database, holdout, frame: int) -> None:  # type: ignore[no-untyped-def]
    # The same key pose, with key b placed 0.6 m or 6 m ahead (0.3 or 3 m/s over 2 s): pose
    # alone cannot tell them apart; the speed term picks slower or faster database motion
    # (the guide, which also would, is off here: tests/test_search_guide.py).
    s, _ = holdout
    a = _key_pose(db, s + frame)
    root = db.skeleton.root
    ahead = np.asarray(db.global_positions[s + frame + 60, root] - a.gpos[root], np.float64)
    ahead[1] = 0.0
    ahead /= np.linalg.norm(ahead)

    def children_speed(pace: float, weight: float) -> float:
        b = _key_pose(db, s + frame)
        shift = ahead * pace * 2.0
        b = KeyPose(points=b.points + shift, feature=b.feature, gpos=b.gpos + shift, frame=-1)
        r = search_pair(db, a, b, 60, SearchParams(max_iterations=1, speed_weight=weight,
                                                         guide_weight=0.0),
                        allowed=_allowed(db), rng=np.random.default_rng(0))
        anchors = np.asarray(r.out_tree.anchor[1:])
        return float(np.mean(_root_speeds(db)[anchors]))

    assert children_speed(0.3, 0.0) == children_speed(3.0, 0.0)  # blind without the term
    assert children_speed(0.3, 0.05) < children_speed(3.0, 0.05)


def test_graph_chains_are_topological_with_nondecreasing_cost(walk_result) -> None:  # type: ignore[no-untyped-def]
    for tree in (walk_result.out_tree, walk_result.in_tree):
        assert tree.parent[0] == -1 and tree.cost[0] == 0.0 and tree.time[0] == 0
        for node in range(1, len(tree)):
            assert tree.parent[node] < node  # creation order is a topological order
            chain = tree.chain(node)
            assert chain[0] == node and tree.parent[chain[-1]] == 0
            # Key -> node: costs never decrease, time strictly grows by each edge's length.
            path = [0, *reversed(chain)]
            costs = np.array([tree.cost[n] for n in path])
            assert np.all(np.diff(costs) >= 0.0)
            times = np.array([tree.time[n] for n in path])
            lengths = np.array([tree.seg_stop[n] - tree.seg_start[n] for n in path[1:]])
            assert np.array_equal(np.diff(times), lengths) and np.all(lengths > 0)


def test_path_cost_charges_duration_deviation() -> None:
    base = path_cost(0.2, 0.3, 0.05, 60, 60, 0.6)
    assert base == pytest.approx(0.55)
    assert path_cost(0.2, 0.3, 0.05, 72, 60, 0.6) == pytest.approx(0.55 + 0.6 * 0.2)
    # Relative: a 20% deviation costs the same for any gap.
    assert path_cost(0, 0, 0, 144, 120, 0.6) == pytest.approx(path_cost(0, 0, 0, 72, 60, 0.6))


# --------------------------------------------------------------------------------------------
# Blending


def _clip_pose(db: Database, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return (np.asarray(db.local_rotations[frames], np.float64),
            np.asarray(db.root_positions[frames], np.float64))


def test_blend_window_endpoints(db: Database) -> None:
    a_l, a_r = _clip_pose(db, np.arange(100, 106))
    b_l, b_r = _clip_pose(db, np.arange(400, 406))
    lr, rr = blend_window(a_l, a_r, b_l, b_r)
    assert lr.shape == a_l.shape and rr.shape == a_r.shape
    da = np.linalg.norm(rr - a_r, axis=-1)
    db_ = np.linalg.norm(rr - b_r, axis=-1)
    # Starts near a, ends near b, never exactly either (both ends stay outside the window).
    assert da[0] < 0.1 * db_[0] and db_[-1] < 0.1 * da[-1]
    assert da[0] > 0 and db_[-1] > 0
    w = da / (da + db_)
    assert np.all(np.diff(w) > 0)
    # Blending a window with itself changes nothing.
    same_l, same_r = blend_window(a_l, a_r, a_l, a_r)
    assert np.allclose(same_r, a_r) and np.allclose(np.abs(np.sum(same_l * a_l, -1)), 1.0)


def test_time_warp_keeps_ends_and_length(db: Database) -> None:
    lr, rr = _clip_pose(db, np.arange(200, 260))
    for n_out in (40, 60, 81):
        wl, wr, src = time_warp(lr, rr, n_out)
        assert wl.shape == (n_out, *lr.shape[1:]) and wr.shape == (n_out, 3)
        assert np.array_equal(wl[0], lr[0]) and np.array_equal(wl[-1], lr[-1])
        assert np.array_equal(wr[0], rr[0]) and np.array_equal(wr[-1], rr[-1])
        assert src[0] == 0 and src[-1] == 59 and np.all(np.diff(src) > 0)


def test_splice_forward_continues_previous_frame(db: Database) -> None:
    # The piece follows db frame 400 (its anchor); the previous frame is a nearby pose of
    # another moment (frame 403), displaced 8 cm: what a search match looks like.
    anchor = 400
    frames = np.arange(anchor + 1, anchor + 31)
    pl, pr = _clip_pose(db, frames)
    al, ar = _clip_pose(db, np.array([anchor]))
    prev_l, prev_r = _clip_pose(db, np.array([anchor + 3]))
    prev_l, prev_r = prev_l[0], prev_r[0] + np.array([0.08, 0.0, -0.03])
    piece = Piece(lrot=pl.copy(), root=pr.copy(), contacts=np.asarray(db.contacts[frames]),
                  frames=frames, anchor_lrot=al[0], anchor_root=ar[0])
    splice_forward([piece], prev_l, prev_r)
    # The first frame continues the previous one by (about) the source's own step...
    natural = pr[0] - ar[0]
    jump_before = np.linalg.norm(pr[0] - prev_r - natural)
    jump_after = np.linalg.norm(piece.root[0] - prev_r - natural)
    assert jump_before > 0.05 and jump_after < 0.1 * jump_before
    dq_nat = rot.mul(pl[0], rot.conj(al[0]))  # the source's own rotation step
    dq = rot.mul(piece.lrot[0], rot.conj(rot.mul(dq_nat, prev_l)))
    dq0 = rot.mul(pl[0], rot.conj(rot.mul(dq_nat, prev_l)))
    err = np.abs(rot.to_scaled_angle_axis(rot.abs_w(dq))).max()
    err0 = np.abs(rot.to_scaled_angle_axis(rot.abs_w(dq0))).max()
    assert err < 0.2 * err0
    # ...and the offset has decayed by the end: the tail is the source motion.
    assert np.allclose(piece.root[-5:], pr[-5:]) and np.allclose(piece.lrot[-5:], pl[-5:])


# --------------------------------------------------------------------------------------------
# Refinement


@pytest.mark.parametrize("offset", [
    (0.02, 0.01, 0.0), (0.0, 0.05, 0.0),
    (0.06, 0.04, -0.05),
])
def test_two_bone_ik_reaches_reachable_target(db: Database, offset: tuple[float, ...]) -> None:
    skel = db.skeleton
    r = db.roles
    f = np.arange(300, 340)
    lrot, root = _clip_pose(db, f)
    lpos = np.repeat(skel.offsets[None], f.size, axis=0)
    lpos[:, skel.root] = root
    grot, gpos = rot.fk(lrot, lpos, skel.parents)
    hip, knee, ankle = r.left_upleg, r.left_knee, r.left_foot
    target = gpos[:, ankle] + np.array(offset)
    parent = skel.parents[hip]
    hip_l, knee_l = two_bone_ik(grot[:, parent], gpos[:, hip], gpos[:, knee], gpos[:, ankle],
                                target, lrot[:, hip], lrot[:, knee])
    out = lrot.copy()
    out[:, hip], out[:, knee] = hip_l, knee_l
    _, g2 = rot.fk(out, lpos, skel.parents)
    assert np.linalg.norm(g2[:, ankle] - target, axis=-1).max() < 1e-3
    # Bone lengths are rotations only: the hip did not move.
    assert np.allclose(g2[:, hip], gpos[:, hip])


@pytest.mark.parametrize("keys", [[], [15], [3, 7]])
def test_pin_offsets_chain_heel_and_toe_phases(keys: list[int]) -> None:
    # A foot sliding 1 cm/frame in x: heel down for frames 0-9, then toe only for 10-19.
    t = np.arange(24, dtype=np.float64)
    ankle = np.stack([0.01 * t, np.full(24, 0.08), np.zeros(24)], axis=1)
    toe = ankle + np.array([0.0, -0.05, 0.15])
    heel = np.zeros(24, bool)
    heel[:10] = True
    toe_only = np.zeros(24, bool)
    toe_only[10:20] = True
    k = np.asarray(keys, dtype=np.int64)
    off = _pin_offsets(ankle, toe, heel, toe_only, k)
    held_ankle = (ankle + off)[:10]
    held_toe = (toe + off)[10:20]
    assert np.ptp(held_ankle[:, 0]) < 1e-12 or len(keys) == 2  # planted (or key to key)
    assert np.ptp(held_toe[:, 0]) < 1e-12 or len(keys) == 2
    assert np.all(off[:, 1] == 0.0) and np.all(off[20:] == 0.0)  # horizontal, runs only
    # No jump where the heel lifts: the offset steps by the slide of one frame, no more.
    assert abs(off[10, 0] - off[9, 0]) <= 0.01 + 1e-12
    for key in keys:
        assert np.all(off[key] == 0.0)  # keys stay where they are
    if len(keys) == 2:  # pinned at both keys, the pin moving linearly between them
        assert np.allclose(np.diff(held_ankle[3:8, 0]), 0.01)


def test_clean_foot_skate_reduces_skate_and_keeps_keys(db: Database, walk_segments) -> None:  # type: ignore[no-untyped-def]
    frames, segs, _ = walk_segments
    m = concatenate(segs)
    skel, fps, foot = m.skeleton, db.fps, list(db.roles.contact_joints)
    lrot = np.asarray(m.local_rotations, np.float64)
    root = np.asarray(m.root_positions, np.float64).copy()
    _, g = m.fk()
    contacts = detect_contacts(g, fps, foot, float(np.mean(db.leg_lengths)))
    # Make it skate: a sideways root drift, zero at the keys (30 cm per pair at most).
    t = np.arange(m.num_frames)
    keys = np.asarray(frames)
    phase = np.interp(t, keys, np.arange(keys.size, dtype=np.float64)) % 1.0
    root[:, 0] += 0.3 * np.sin(np.pi * phase)
    lpos = np.repeat(skel.offsets[None], t.size, axis=0)
    lpos[:, skel.root] = root
    floor = floor_levels(g[:, foot, 1])
    base = foot_skate_cm_s(g, fps, foot, floor)
    before = foot_skate_cm_s(rot.fk(lrot, lpos, skel.parents)[1], fps, foot, floor)
    lr2, rr2 = clean_foot_skate(skel, db.roles, lrot, root, contacts, keys)
    lpos[:, skel.root] = rr2
    after = foot_skate_cm_s(rot.fk(lr2, lpos, skel.parents)[1], fps, foot, floor)
    # Most of the added skate is removed (the drift moves feet during real contacts).
    assert before > base + 2.0
    assert after - base < 0.5 * (before - base)
    assert np.array_equal(lr2[keys], lrot[keys]) and np.array_equal(rr2[keys], root[keys])


# --------------------------------------------------------------------------------------------
# The generator


def test_generator_yields_pairs_in_order_and_streams(walk_segments) -> None:  # type: ignore[no-untyped-def]
    frames, segs, searched = walk_segments
    assert len(frames) >= 4
    assert [s.pair_index for s in segs] == list(range(len(frames) - 1))
    # Each segment arrives as soon as its own pair is solved, before the next pair's search
    # starts (the timing figure is bench/cancel.py's).
    assert searched == list(range(1, len(frames)))
    assert all(s.diagnostics.search_ms <= s.diagnostics.ms for s in segs)


def test_generator_frames_contiguous_and_keys_exact(db: Database, holdout, walk_segments) -> None:  # type: ignore[no-untyped-def]
    start, _ = holdout
    frames, segs, _ = walk_segments
    pos = 0
    for s in segs:
        assert s.start_frame == pos
        pos += s.motion.num_frames
    assert pos == frames[-1] + 1
    m = concatenate(segs)
    assert m.num_frames == frames[-1] + 1
    g = m.global_positions()
    gt = np.asarray(db.global_positions[[start + f for f in frames]])
    assert metrics.max_key_error_m(g[frames], gt) <= 1e-3
    assert all(s.connected for s in segs)
    assert all(s.diagnostics.key_error_m <= 1e-3 for s in segs)


def test_same_seed_same_frames(db: Database) -> None:
    keys = _keys(db, [0, 45, 90])
    a = concatenate(list(synthesize(db, keys, _opts(seed=3))))
    b = concatenate(list(synthesize(db, keys, _opts(seed=3))))
    assert np.array_equal(a.local_rotations, b.local_rotations)
    assert np.array_equal(a.root_positions, b.root_positions)


def _counting_searches(mp: pytest.MonkeyPatch) -> list[SearchResult]:
    """Record every pair search the generator runs (its result, iterations included)."""
    results: list[SearchResult] = []
    real_search = stream.search_pair

    def counting_search(*args, **kwargs) -> SearchResult:  # type: ignore[no-untyped-def]
        results.append(real_search(*args, **kwargs))
        return results[-1]

    mp.setattr(stream, "search_pair", counting_search)
    return results


def test_stop_event_between_pairs_stops_before_any_more_work(
    db: Database, holdout, monkeypatch: pytest.MonkeyPatch  # type: ignore[no-untyped-def]
) -> None:
    _, n = holdout
    searches = _counting_searches(monkeypatch)
    stop = CountingEvent()
    gen = synthesize(db, _keys(db, list(range(0, n, 30))), _opts(), stop_event=stop)
    first = next(gen)
    assert first.pair_index == 0 and len(searches) == 1
    stop.set()
    checks = stop.checks
    assert list(gen) == []
    # One look at the event, and no second search was started.
    assert stop.checks == checks + 1 and len(searches) == 1


def test_stop_event_during_search_stops_the_search(
    db: Database, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Pair 1 cannot connect (key 2 is 50 m away), so without the event its search would run
    # all 30 iterations; the event is set at the search's third iteration.
    searches = _counting_searches(monkeypatch)
    keys = [Keyframe(0.0, clip=HOLDOUT, frame=0), Keyframe(2.0, clip=HOLDOUT, frame=60),
            Keyframe(4.0, clip=HOLDOUT, frame=120, placement=Placement(50.0, 0.0, 0.0))]
    stop = CountingEvent()
    gen = synthesize(db, keys, _opts(max_iterations=30), stop_event=stop)
    assert next(gen).pair_index == 0
    # The search looks at the event inside its iterations too (between leaf chunks, kd
    # query chunks, node batches): set it at the 20th look, a few iterations in.
    stop.arm(20)
    assert list(gen) == []  # nothing more after the stop
    assert len(searches) == 2
    s1 = searches[1]
    assert 1 < s1.iterations < 30 and not s1.connected and s1.stop_reason == "cancelled"
    # After the event was set: the search looked once and stopped where it was (no fallback
    # pass), and the generator looked once.
    assert stop.checks_after_set == 2


def test_closest_nodes_in_blocks_equal_the_whole_matrix(monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(1)
    po, pi = rng.random((50, 15)), rng.random((40, 15))
    pi[7] = po[33] + 1e-3  # one clear winner, late in the out nodes
    pi[9] = pi[7]  # tied with a later in node: the first one counts
    whole = np.linalg.norm(po[:, None] - pi[None], axis=-1) / np.sqrt(5)
    io, ii = np.unravel_index(np.argmin(whole), whole.shape)
    expected = (int(io), int(ii), float(whole[io, ii]))
    assert expected[:2] == (33, 7)
    for chunk in (15, 15 * 40 * 3, 1 << 22):  # one row, three rows, everything per block
        monkeypatch.setattr(stream, "_CLOSEST_CHUNK", chunk)
        assert stream._closest_nodes(po, pi) == expected


def test_unconnectable_pair_is_best_effort(db: Database) -> None:
    keys = [Keyframe(0.0, clip=HOLDOUT, frame=0, placement=Placement(0.0, 0.0, 0.0)),
            Keyframe(2.0, clip=HOLDOUT, frame=60, placement=Placement(50.0, 0.0, 0.0))]
    segs = list(synthesize(db, keys, _opts(max_iterations=1)))
    assert len(segs) == 1
    s = segs[0]
    assert s.connected is False and s.diagnostics.best_effort is True
    assert s.motion.num_frames == 61
    assert np.all(np.isfinite(s.motion.local_rotations)) and np.all(
        np.isfinite(s.motion.root_positions))
    # Key b stands where it was placed, its pose (below the root) exactly the clip's.
    start = int(db.clip_starts[db.clip_index(HOLDOUT)])
    origin, yaw = feat.root_frames(s.motion.global_positions()[-1], db.roles)
    assert np.allclose(origin[[0, 2]], [50.0, 0.0], atol=1e-4) and abs(float(yaw)) < 1e-4
    below = [j for j in range(db.num_joints) if j != db.skeleton.root]
    assert np.allclose(s.motion.local_rotations[-1, below], db.local_rotations[start + 60, below],
                       atol=1e-6)


def test_key_error_diagnostic_with_placement(db: Database) -> None:
    keys = [Keyframe(0.0, clip=HOLDOUT, frame=0, placement=Placement(0.0, 0.0, 0.0)),
            Keyframe(2.0, clip=HOLDOUT, frame=60, placement=Placement(5.0, 0.0, 0.0))]
    s = next(synthesize(db, keys, _opts(max_iterations=1)))
    assert s.diagnostics.key_error_m <= 1e-3


def test_best_effort_when_closest_node_is_a_key(db: Database) -> None:
    keys = _keys(db, [0, 60])
    keys[0].placement = Placement(x_m=3.0, z_m=-2.0, heading_rad=1.0)
    keys[1].placement = Placement(x_m=3.0, z_m=0.0, heading_rad=1.0)
    segs = list(synthesize(db, keys, _opts()))
    assert len(segs) == 1 and segs[0].motion.num_frames == 61


def test_placement_moves_key(db: Database) -> None:
    # Both keys moved by one rigid transform: the root frame of key 0 onto (3, -2), heading 1.
    start = int(db.clip_starts[db.clip_index(HOLDOUT)])
    o, y = feat.root_frames(np.asarray(db.global_positions[[start, start + 60]], np.float64),
                            db.roles)
    theta = 1.0 - float(y[0])
    ob = rot.rotate(rot.from_yaw(np.array(theta)), o[1] - o[0]) + np.array([3.0, 0.0, -2.0])
    keys = _keys(db, [0, 60])
    keys[0].placement = Placement(x_m=3.0, z_m=-2.0, heading_rad=1.0)
    keys[1].placement = Placement(x_m=float(ob[0]), z_m=float(ob[2]),
                                  heading_rad=float(y[1]) + theta)
    m = concatenate(list(synthesize(db, keys, _opts())))
    origin, yaw = feat.root_frames(m.global_positions()[0], db.roles)
    assert np.allclose(origin[[0, 2]], [3.0, -2.0], atol=1e-4)
    assert abs((float(yaw) - 1.0 + np.pi) % (2 * np.pi) - np.pi) < 1e-4
    origin_b, _ = feat.root_frames(m.global_positions()[-1], db.roles)
    assert np.allclose(origin_b[[0, 2]], ob[[0, 2]], atol=1e-4)


def test_explicit_pose_keys(db: Database, holdout) -> None:  # type: ignore[no-untyped-def]
    start, _ = holdout
    keys = [Keyframe(time_s=f / db.fps, pose=ExplicitPose(
        np.asarray(db.root_positions[start + f], np.float64),
        np.asarray(db.local_rotations[start + f], np.float64))) for f in (0, 60)]
    m = concatenate(list(synthesize(db, keys, _opts())))
    gt = np.asarray(db.global_positions[[start, start + 60]])
    assert m.num_frames == 61
    assert metrics.max_key_error_m(m.global_positions()[[0, 60]], gt) <= 1e-3


@pytest.mark.parametrize(
    ("change", "field"),
    [
        (lambda k, o: (k[:1], o), "keyframes"),
        (lambda k, o: ([k[0], Keyframe(0.0, clip=HOLDOUT, frame=5)], o), "keyframes[1].time_s"),
        (lambda k, o: ([k[0], Keyframe(float("nan"), clip=HOLDOUT, frame=5)], o),
         "keyframes[1].time_s"),
        (lambda k, o: ([Keyframe(0.0, clip="nope", frame=0), k[1]], o), "keyframes[0].clip"),
        (lambda k, o: ([Keyframe(0.0, clip=HOLDOUT, frame=10**6), k[1]], o),
         "keyframes[0].frame"),
        (lambda k, o: ([Keyframe(0.0), k[1]], o), "keyframes[0]"),
        (lambda k, o: ([Keyframe(0.0, pose=ExplicitPose(np.zeros(3), np.ones((3, 4)))), k[1]],
                       o), "keyframes[0].pose.local_rotations_wxyz"),
        (lambda k, o: ([Keyframe(0.0, pose=ExplicitPose(np.full(3, np.nan),
                                                        k[0].pose.local_rotations)), k[1]], o),
         "keyframes[0].pose.root_position_m"),
        (lambda k, o: ([k[0], Keyframe(2.0, clip=HOLDOUT, frame=60,
                                       placement=Placement(0.0, float("inf"), 0.0))], o),
         "keyframes[1].placement.z_m"),
        (lambda k, o: ([k[0], Keyframe(2.0, clip=HOLDOUT, frame=60,
                                       placement=Placement(2e4, 0.0, 0.0))], o),
         "keyframes[1].placement.x_m"),
        (lambda k, o: (k, SynthesisOptions(k=0)), "options.k"),
        (lambda k, o: (k, SynthesisOptions(max_iterations=1000)), "options.max_iterations"),
        (lambda k, o: (k, SynthesisOptions(labels={"content": ["fly"]})),
         "options.labels[content]"),
        (lambda k, o: (k, SynthesisOptions(exclude_clips=["nope"])), "options.exclude_clips[0]"),
    ],
)
def test_validation_errors_name_the_field(db: Database, change, field: str) -> None:  # type: ignore[no-untyped-def]
    start = int(db.clip_starts[db.clip_index(HOLDOUT)])
    pose_key = Keyframe(0.0, pose=ExplicitPose(np.asarray(db.root_positions[start], np.float64),
                                               np.asarray(db.local_rotations[start], np.float64)))
    keys, opts = change([pose_key, _keys(db, [60])[0]], _opts())
    with pytest.raises(RequestError) as e:
        next(synthesize(db, keys, opts))
    assert e.value.field == field
    assert field in str(e.value)


def test_skeleton_of_another_topology_is_refused(db: Database) -> None:
    """Another topology is fine if it maps onto the humanoid roles (tests/test_any_rig.py);
    one without a right leg does not."""
    skel = db.skeleton
    keep = [j for j, n in enumerate(skel.names) if not n.endswith("Leg_R")
            and n not in ("Foot_R", "Toes_R")]
    other = Skeleton(names=tuple(skel.names[j] for j in keep),
                     parents=np.array([keep.index(int(skel.parents[j])) if skel.parents[j] >= 0
                                       else -1 for j in keep]),
                     offsets=skel.offsets[keep], root=keep.index(skel.root))
    with pytest.raises(RequestError) as e:
        next(synthesize(db, _keys(db, [0, 60]), _opts(), skeleton=other))
    assert e.value.field == "skeleton" and "foot_r" in str(e.value)
