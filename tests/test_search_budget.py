"""Keys anywhere, any gap (issue 10): the per-pair wall-clock budget, long gaps at natural
speed, impossible requests reported with a reason, slow/fast pairs flagged, and the
``budget_ms`` option through keys file and wire. On the small dataset-1 index (conftest)."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from dmg import wire
from dmg.cli import main as cli_main
from dmg.cli.synth import Progress
from dmg.evaluation import scenes as sc
from dmg.index import Database
from dmg.synthesis import Keyframe, RequestError, SynthesisOptions, synthesize
from dmg.synthesis.diagnostics import PairDiagnostics
from dmg.synthesis.keys import keyframes_from_json, keyframes_to_json
from dmg.synthesis.request import Placement, default_budget_ms, iteration_cap, validate


def _walk_frame(db: Database, i: int = 0) -> tuple[str, int]:
    """A walking frame (moving at least 0.6 m/s) of the index."""
    frames = sc.key_candidates(db)["walk"]
    f = int(frames[(i * 997) % frames.size])
    c = int(db.clip_ids[f])
    return db.clip_names[c], int(f - db.clip_starts[c])


def _keys(db: Database, gap_s: float, dist_m: float, turn_deg: float = 0.0) -> list[Keyframe]:
    (ca, fa), (cb, fb) = _walk_frame(db, 0), _walk_frame(db, 1)
    return [
        Keyframe(0.0, clip=ca, frame=fa, placement=Placement(0.0, 0.0, 0.0)),
        Keyframe(gap_s, clip=cb, frame=fb,
                 placement=Placement(0.0, dist_m, float(np.radians(turn_deg)))),
    ]


def test_budget_ms_bounds_the_wall_clock_of_a_pair(db: Database) -> None:
    # Unreachable keys (40 m in 2 s) and the largest iteration cap: only the budget stops it.
    keys = _keys(db, 2.0, 40.0)
    # One-off costs (snap thresholds of the labels, first-use caches) are not the search's.
    list(synthesize(db, keys, SynthesisOptions(max_iterations=1, budget_ms=1)))
    t0 = time.perf_counter()
    (seg,) = synthesize(db, keys, SynthesisOptions(max_iterations=200, budget_ms=50))
    wall = time.perf_counter() - t0
    d = seg.diagnostics
    assert d.stop_reason == "budget_ms" and d.budget_ms == 50
    assert wall < 1.0, f"a 50-ms budget pair took {wall:.2f} s"
    # Without the budget the same search runs far longer (it is the budget that bounds it).
    assert d.iterations < iteration_cap(200, 2.0)


def test_default_budget_grows_with_the_gap() -> None:
    assert default_budget_ms(10.0) > default_budget_ms(2.0) >= 250
    assert iteration_cap(12, 0.5) == 12 and iteration_cap(12, 10.0) == 120


def test_long_gap_connects_at_natural_speed(db: Database) -> None:
    # 10 s at 1.2 m/s with a turn: the trees must cover the duration, not only the distance.
    keys = _keys(db, 10.0, 12.0, turn_deg=40.0)
    # A generous budget: the iteration cap decides, so a loaded machine gives the same result.
    (seg,) = synthesize(db, keys, SynthesisOptions(budget_ms=60_000))
    d = seg.diagnostics
    assert d.connected, d
    assert 0.8 <= d.time_warp <= 1.25, d.time_warp
    assert d.reason == "" and d.warp_flag == ""


def test_impossible_request_is_best_effort_with_a_reason(db: Database) -> None:
    keys = _keys(db, 2.0, 40.0)  # 20 m/s
    (seg,) = synthesize(db, keys, SynthesisOptions(budget_ms=200))
    d = seg.diagnostics
    assert not d.connected
    assert "impossible at natural speed" in d.reason and "20.0 m/s" in d.reason, d.reason
    # A label filter that leaves only slower motion says so, naming the filter.
    keys = _keys(db, 2.0, 8.0)  # 4 m/s: faster than any walk
    (seg,) = synthesize(db, keys, SynthesisOptions(labels={"content": ["walk"]}, budget_ms=200))
    assert "content=walk" in seg.diagnostics.reason, seg.diagnostics.reason
    assert seg.motion.num_frames == 61  # still the whole pair, keys exact


def _diag(**kw: object) -> PairDiagnostics:
    base = dict(pair_index=0, connected=True, iterations=3, out_tree_nodes=10,
                in_tree_nodes=12, connections_found=1, path_cost=0.1, path_frames=32,
                frames=61, time_warp=1.0, foot_skate_cm_s=3.0, key_error_m=0.0,
                search_ms=5.0, ms=9.0)
    base.update(kw)
    return PairDiagnostics(**base)  # type: ignore[arg-type]


@pytest.mark.parametrize("warp, flag", [(0.52, "slow 0.52x"), (1.6, "fast 1.60x"),
                                        (1.0, "ok"), (0.8, "ok"), (1.25, "ok")])
def test_cli_line_flags_slow_and_fast_pairs(capsys: pytest.CaptureFixture[str], warp: float,
                                            flag: str) -> None:
    Progress(False, 1).pair(_diag(time_warp=warp, reason="because"), 60, 0.01, 0.0)
    line = capsys.readouterr().out
    assert line.startswith(f"pair 1/1 {flag}"), line
    Progress(True, 1).pair(_diag(time_warp=warp), 60, 0.01, 0.0)
    obj = json.loads(capsys.readouterr().out)
    assert obj["diagnostics"]["warp_flag"] == ("" if flag == "ok" else flag)


def test_budget_ms_round_trips_keys_file_and_wire(db: Database) -> None:
    keys = _keys(db, 2.0, 2.5)
    for budget in (123.5, None):
        doc = json.loads(json.dumps(keyframes_to_json(keys, SynthesisOptions(budget_ms=budget))))
        _, opts = keyframes_from_json(doc)
        assert opts.budget_ms == budget
        back = wire.options_from_proto(wire.options_to_proto(opts))
        assert back.budget_ms == budget
    # Old keys files (no budget_ms) keep working; bad values name the field.
    _, opts = keyframes_from_json({"keyframes": doc["keyframes"],
                                   "options": {"max_iterations": 12}})
    assert opts.budget_ms is None and opts.max_iterations == 12
    with pytest.raises(RequestError, match="options.budget_ms"):
        keyframes_from_json({"keyframes": doc["keyframes"], "options": {"budget_ms": "fast"}})
    for bad in (0.0, -5.0, float("nan"), 1e9):
        with pytest.raises(RequestError) as e:
            validate(db, keys, SynthesisOptions(budget_ms=bad))
        assert e.value.field == "options.budget_ms"


def test_diagnostics_fields_round_trip_the_wire() -> None:
    d = _diag(budget_ms=450.0, reason="impossible at natural speed: ...", time_warp=0.6,
              blend_distance_m=0.05)
    back = wire.pair_diagnostics_from_proto(wire.pair_diagnostics_to_proto(d))
    assert back == d and back.warp_flag == "slow 0.60x"


def test_scenes_are_replayable_and_spaced_as_asked(db: Database, tmp_path) -> None:  # type: ignore[no-untyped-def]
    a, b = sc.make_scenes(db, 3, seed=4), sc.make_scenes(db, 3, seed=4)
    assert [s.keyframes for s in a] == [s.keyframes for s in b]  # same seed, same scenes
    for s in a:
        assert len(s.keyframes) == sc.KEYS_PER_SCENE
        for i, (gap, kind) in enumerate(zip(s.gaps_s, s.kinds, strict=True)):
            ka, kb = s.keyframes[i], s.keyframes[i + 1]
            assert ka.placement is not None and kb.placement is not None
            assert gap in sc.GAPS_S and kb.time_s - ka.time_s == pytest.approx(gap)
            speed = np.hypot(kb.placement.x_m - ka.placement.x_m,
                             kb.placement.z_m - ka.placement.z_m) / gap
            lo, hi = sc.SPEEDS_M_S[kind]
            assert lo - 1e-9 <= speed <= hi + 1e-9
            turn = np.degrees(np.angle(np.exp(1j * (kb.placement.heading_rad
                                                    - ka.placement.heading_rad))))
            assert abs(turn) <= sc.MAX_TURN_DEG + 1e-9
            assert db.clip_labels[db.clip_index(str(kb.clip))]["content"] == kind
    lines: list[str] = []
    report = sc.evaluate_scenes(db, 1, 4, SynthesisOptions(budget_ms=300), tmp_path,
                                echo=lines.append)
    assert len(report["pairs"]) == 3 and (tmp_path / "scenes.png").stat().st_size > 0
    assert any("time to first pair" in line for line in lines)
    for path in report["failed_scene_keys"]:  # each replays as a keys file
        keys, opts = keyframes_from_json(json.loads(open(path).read()))
        assert len(keys) == sc.KEYS_PER_SCENE and opts.seed == 4


def test_dmg_eval_scenes_cli(small_index, tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    out = tmp_path / "sc"
    rc = cli_main(["eval", "--index", str(small_index), "--scenes", "1", "--seed", "2",
                   "--scenes-out", str(out), "--json", str(tmp_path / "r.json"),
                   "--budget-ms", "300"])
    text = capsys.readouterr().out
    assert rc == 0, text
    assert "scenes: 1 from seed 2" in text and "time to first pair" in text
    assert (out / "scenes.png").is_file()
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["seed"] == 2 and len(report["pairs"]) == 3
    # Neither held-out clips nor scenes: a clear error; a bad budget names its field.
    assert cli_main(["eval", "--index", str(small_index)]) == 2
    assert "--holdout" in capsys.readouterr().err
    assert cli_main(["eval", "--index", str(small_index), "--scenes", "1",
                     "--scenes-out", str(out), "--budget-ms", "0"]) == 2
    assert "options.budget_ms" in capsys.readouterr().err
