"""The search's guide (issue 10): a curve between the keys that steers both trees in place,
time and heading, and transition candidates that let a walking tree break into a run. On
the small dataset-1 index (conftest: 6 walks, 4 runs)."""

from __future__ import annotations

import numpy as np
import pytest

from dmg.evaluation import scenes as sc
from dmg.index import Database
from dmg.synthesis import Keyframe, SynthesisOptions, synthesize
from dmg.synthesis import search as se
from dmg.synthesis.request import Placement
from dmg.synthesis.search import SearchParams

FPS = 30.0
# The guide and what it steers, all off: the search as it was before them.
UNGUIDED = SearchParams(guide_weight=0.0, guide_child_weight=0.0, heading_s=0.0)


def _straight(target: int = 120) -> se._Guide:
    """Keys 4 m apart along +Z, both facing +Z: the guide is the line, at 1 m/s over 4 s."""
    p0, p1, m = np.zeros(2), np.array([0.0, 4.0]), np.array([0.0, 4.0])
    return se._Guide(p0, p1, m, m, target, FPS, 0.5)


def test_guide_between_keys_facing_along_the_chord_is_the_line_at_the_pace() -> None:
    g = _straight()
    t = np.array([0, 30, 60, 120])
    on_line = np.stack([np.zeros(4), t / 30.0], axis=1)  # 1 m/s along +Z
    assert np.allclose(g.deviation(t, on_line, np.zeros(4), True), 0.0, atol=1e-12)
    assert np.allclose(g.speed(t, True), 1.0)
    # T_in counts time back from key b: 30 frames before it is 3 m along.
    assert g.deviation(np.array([30]), np.array([[0.0, 3.0]]), np.zeros(1), False)[0] == (
        pytest.approx(0.0, abs=1e-12))
    # A metre beside the line (heading back onto it) is a metre off; so is being a second
    # late at 1 m/s.
    assert g.deviation(np.array([60]), np.array([[1.0, 2.0]]), np.array([-np.pi / 4]),
                       True)[0] == pytest.approx(1.0)
    assert g.deviation(np.array([60]), np.array([[0.0, 1.0]]), np.zeros(1), True)[0] == (
        pytest.approx(1.0))
    # Heading across the line: heading_s x speed x the unit-circle chord of 90 degrees.
    assert g.deviation(np.array([60]), np.array([[0.0, 2.0]]), np.array([np.pi / 2]), True)[
        0] == pytest.approx(0.5 * 1.0 * np.sqrt(2))


def test_a_node_beside_the_guide_is_measured_against_the_heading_back_onto_it() -> None:
    g = _straight()  # along +Z at 1 m/s; pursuit_s 1: a 1-m offset is closed over 1 m
    t, beside = np.array([60]), np.array([[1.0, 2.0]])  # a metre to +X of the guide's point
    back, along = np.array([-np.pi / 4]), np.zeros(1)
    # T_out should head back onto the guide (45 degrees toward -X): only its offset counts,
    # and heading straight on costs the turn it is missing.
    assert g.deviation(t, beside, back, True)[0] == pytest.approx(1.0)
    assert g.deviation(t, beside, along, True)[0] == pytest.approx(
        1.0 + 0.5 * 1.0 * 2 * np.sin(np.pi / 8))
    # T_in grows into the past: its earlier frames lie on the guide, so it travels away from
    # it (toward +X), and heading back would take it across.
    assert g.deviation(t, beside, -back, False)[0] == pytest.approx(1.0)
    assert g.deviation(t, beside, back, False)[0] > g.deviation(t, beside, along, False)[0]
    # Within the slack a node has not strayed: the tangent; beyond it, the excess is closed.
    slack = se._Guide(g.p0, g.p1, g.m0, g.m1, g.target, FPS, 0.5, 1.0, 0.3)
    assert slack.deviation(t, np.array([[0.25, 2.0]]), along, True)[0] == pytest.approx(0.25)
    assert slack.deviation(t, beside, np.array([-np.arctan(0.7)]), True)[0] == (
        pytest.approx(1.0))
    # On the guide the reference is its tangent, whatever the pursuit time.
    on = np.array([[0.0, 2.0]])
    for p in (0.25, 1.0, 4.0):
        gp = se._Guide(g.p0, g.p1, g.m0, g.m1, g.target, FPS, 0.5, p)
        assert gp.deviation(t, on, along, True)[0] == pytest.approx(0.0, abs=1e-12)


def test_guide_turns_from_one_keys_facing_to_the_others(db: Database) -> None:
    f = int(sc.key_candidates(db)["walk"][0])
    g0 = np.asarray(db.global_positions[f], np.float64)
    yaw0 = float(se.feat.heading_angles(g0, db.roles))

    def placed(yaw: float, x: float, z: float) -> se.KeyPose:
        q = se.rot.from_yaw(np.array(yaw - yaw0))
        g = se.rot.rotate(q, g0)
        g += np.array([x, 0.0, z]) - g[db.skeleton.root] * np.array([1, 0, 1])
        return se.KeyPose(points=g[list(db.roles.feature_joints)], feature=db.features[f],
                          gpos=g)

    turn = np.radians(60.0)
    a, b = placed(0.0, 0.0, 0.0), placed(turn, 4 * np.sin(turn / 2), 4 * np.cos(turn / 2))
    g = se._Guide.between(a, b, 120, db, 0.5)
    t = np.array([0, 60, 120])
    # The guide leaves key a along its facing and reaches key b along b's, so a node there
    # facing that way is on it, and one facing the chord at the keys is off by the angle.
    ends = np.stack([g.p0, g.p1])
    assert np.allclose(g.deviation(t[[0, 2]], ends, np.array([0.0, turn]), True), 0.0,
                       atol=1e-9)
    chord = np.full(2, turn / 2)
    assert np.all(g.deviation(t[[0, 2]], ends, chord, True) > 0.1)


def _walk_into_run_pairs(db: Database, n: int) -> list[list[Keyframe]]:
    """``n`` pairs from a walk frame to a run frame at running spacing (2.2-3.2 m/s) over
    2 or 4 s, turning 40-60 degrees either way: the turn and the change of gait the scenes
    evaluation asks for."""
    rng = np.random.default_rng(5)
    cand = sc.key_candidates(db)

    def ref(f: int) -> tuple[str, int]:
        c = int(db.clip_ids[f])
        return db.clip_names[c], int(f - db.clip_starts[c])

    pairs = []
    for i in range(n):
        gap = 2.0 if i % 2 == 0 else 4.0
        dist = float(rng.uniform(2.2, 3.2)) * gap
        turn = float(np.radians(rng.choice([-1, 1]) * rng.uniform(40, 60)))
        (ca, fa), (cb, fb) = ref(int(rng.choice(cand["walk"]))), ref(int(rng.choice(cand["run"])))
        pairs.append([
            Keyframe(0.0, clip=ca, frame=fa, placement=Placement(0.0, 0.0, 0.0)),
            Keyframe(gap, clip=cb, frame=fb, placement=Placement(
                dist * np.sin(turn / 2), dist * np.cos(turn / 2), turn)),
        ])
    return pairs


def test_walk_into_a_turning_run_connects_at_natural_speed(db: Database) -> None:
    # A large budget so that the iteration cap, not the machine's load, ends a search.
    opts = SynthesisOptions(budget_ms=60000)

    def warps(params: SearchParams | None) -> list[float]:
        out = []
        for keys in _walk_into_run_pairs(db, 6):
            (seg,) = synthesize(db, keys, opts, params=params)
            d = seg.diagnostics
            out.append(d.time_warp if d.connected else np.inf)
        return out

    guided = warps(None)
    assert all(0.8 <= w <= 1.25 for w in guided), guided
    # Without the guide the same pairs end off their recorded speed (or best effort).
    unguided = warps(UNGUIDED)
    assert sum(not 0.8 <= w <= 1.25 for w in unguided) >= 2, unguided


def test_transition_candidates_move_at_the_asked_speed_and_respect_the_filters(
    db: Database,
) -> None:
    se.prepare_search(db)
    trees = se._band_trees(db)
    assert se._band_trees(db) is trees  # built once per database
    speeds = se._root_speeds(db)
    for band, (kd, frames) in trees.items():
        assert kd.n == frames.size <= se.SPEED_BAND_FRAMES
        assert np.all(se._speed_band(speeds[frames]) == band)
    walk = int(sc.key_candidates(db)["walk"][0])
    run_band = int(se._speed_band(np.array([2.8]))[0])
    allowed = np.ones(db.num_frames, bool)
    run_clip = next(c for c, lab in enumerate(db.clip_labels) if lab["content"] == "run")
    allowed[int(db.clip_starts[run_clip]):int(db.clip_stops[run_clip])] = False
    ctx = se._GrowContext(db=db, params=SearchParams(), labels={"content": ["run"]},
                          allowed=allowed, unit=1.0, pace=2.8, guide=_straight())
    for forward in (True, False):
        f, d = se._transition_candidates(ctx, np.asarray(db.features[walk])[None],
                                         np.array([run_band]), 4, forward)
        got = f[f >= 0]
        assert got.size > 0 and np.all(np.diff(d[f >= 0]) >= 0)
        assert np.all(se._speed_band(speeds[got]) == run_band)
        assert allowed[got].all()  # the excluded run clip gives none
        assert all(db.clip_labels[int(c)]["content"] == "run" for c in db.clip_ids[got])
        room = db.frames_left(got) if forward else got - db.clip_starts[db.clip_ids[got]]
        assert np.all(room >= SearchParams().min_segment)
