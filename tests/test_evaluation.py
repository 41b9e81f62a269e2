"""The evaluation protocol: baselines, metrics of a result, and ``dmg eval`` end to end on a
small dataset-1 index with held-out clips."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from dmg.cli import main
from dmg.evaluation import protocol as ev
from dmg.index import Database
from dmg.io import load_motion
from dmg.motion import rotations as rot
from dmg.motion.contacts import FLOOR_PERCENTILE, floor_levels
from dmg.synthesis.keys import frames_every

TRAIN = [f"dataset-1_walk_{s}_00{t}" for s in ("normal", "angry", "happy", "proud") for t in (1, 2)]
HELD = ["dataset-1_walk_tired_001", "dataset-1_walk_normal_001"]  # the second is in the index


@pytest.fixture(scope="module")
def folder(shared_data: Path) -> Path:
    f = shared_data / "bandai-namco-1" / "data"
    missing = [n for n in TRAIN + HELD if not (f / f"{n}.bvh").is_file()]
    assert not missing, f"dataset-1 walks missing from the shared data: {missing}"
    return f


@pytest.fixture(scope="module")
def index(folder: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    db = Database.build([folder / f"{n}.bvh" for n in TRAIN], progress=False, workers=2)
    out = tmp_path_factory.mktemp("idx") / "walks.dmgidx"
    db.save(out)
    return out


@pytest.fixture(scope="module")
def holdout(folder: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("holdout")
    for n in HELD:
        for ext in (".bvh", ".json"):
            if (folder / f"{n}{ext}").is_file():
                (d / f"{n}{ext}").symlink_to(folder / f"{n}{ext}")
    assert len(list(d.iterdir())) == 2 * len(HELD)  # every clip with its labels
    return d


def test_key_frames() -> None:
    assert ev.key_frames(121, 30.0, 2.0).tolist() == [0, 60, 120]
    assert ev.key_frames(120, 30.0, 2.0).tolist() == [0, 60]
    with pytest.raises(ValueError):
        ev.key_frames(10, 30.0, 0.0)


def test_key_frames_follow_the_shared_rule_on_its_grid() -> None:
    # frames_every keys the last frame too; the protocol keeps only the regular grid, so the
    # clip is evaluated up to its last regular key and every pair spans one whole gap.
    for n, fps, gap in [(121, 30.0, 2.0), (146, 30.0, 2.0), (61, 30.0, 1.0), (100, 25.0, 0.5),
                        (7, 30.0, 1.0)]:
        shared = frames_every(n, fps, gap)
        keys = ev.key_frames(n, fps, gap).tolist()
        grid = [round(i * gap * fps) for i in range(n) if round(i * gap * fps) < n]
        assert keys == sorted(set(grid)), (n, fps, gap)
        assert set(keys) <= set(shared) and set(shared) - set(keys) <= {n - 1}
    # 25 fps, 0.5 s: 12.5 frames; keys at the nearest frames of the true times.
    assert ev.key_frames(40, 25.0, 0.5).tolist() == [0, 12, 25, 38]


def test_protocol_floor_is_the_contacts_floor(folder: Path) -> None:
    # One floor level for contacts, the foot-skate metric and the previews.
    m = load_motion(folder / f"{HELD[0]}.bvh")
    g = m.global_positions()
    feet = [3, 4, 7, 8]
    np.testing.assert_allclose(floor_levels(g[:, feet, 1]),
                               np.percentile(g[:, feet, 1], FLOOR_PERCENTILE, axis=0))


def test_baselines(folder: Path) -> None:
    m = load_motion(folder / f"{HELD[0]}.bvh")
    lrot = rot.normalize(np.asarray(m.local_rotations, np.float64))
    root = np.asarray(m.root_positions, np.float64)
    keys = np.array([0, 30, 60])
    il, ir = ev.interpolate_keys(lrot, root, keys)
    assert il.shape == (61, m.skeleton.num_joints, 4) and ir.shape == (61, 3)
    assert np.array_equal(ir[keys], root[keys])
    assert np.allclose(ir[15], 0.5 * (root[0] + root[30]))
    mid = rot.slerp(lrot[30], lrot[60], np.full(lrot.shape[1:2], 0.5))
    assert np.allclose(np.abs(np.sum(il[45] * mid, -1)), 1.0, atol=1e-9)
    zl, zr = ev.zero_velocity_keys(lrot, root, keys)
    assert np.array_equal(zr[:30], np.repeat(root[[0]], 30, axis=0))
    assert np.array_equal(zr[59], root[30]) and np.array_equal(zr[60], root[60])
    # Ground truth scores zero against itself; a baseline does not.
    skel, foot = m.skeleton, [16, 17, 20, 21]
    s0 = ev.score(skel, lrot[:61], root[:61], lrot[:61], root[:61], keys, m.fps, foot)
    assert s0["l2p_cm"] == 0 and s0["key_error_mm"] == 0 and s0["smoothness"] == 1.0
    assert s0["foot_skate_cm_s"] == s0["gt_foot_skate_cm_s"]
    s1 = ev.score(skel, lrot[:61], root[:61], il, ir, keys, m.fps, foot)
    assert s1["l2p_cm"] > 1.0 and s1["key_error_mm"] < 1e-6 and s1["npss"] > 0


def test_dmg_eval_cli(index: Path, holdout: Path, tmp_path: Path,
                      capsys: pytest.CaptureFixture[str]) -> None:
    js, png = tmp_path / "ev.json", tmp_path / "ev.png"
    rc = main(["eval", "--index", str(index), "--holdout", str(holdout), "--gap", "2",
               "--gap", "1", "--json", str(js), "--plot", str(png), "-q"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "interpolation" in out and "zero-velocity" in out and "walk" in out
    rep = json.loads(js.read_text())
    assert rep["clips_evaluated"] == 2 and rep["gaps_s"] == [2.0, 1.0]
    assert rep["excluded_from_index"] == [HELD[1]]  # in the index: excluded from the search
    rows = {(r["label"], r["gap_s"], r["method"]): r for r in rep["table"]}
    dmg, interp = rows[("walk", 2.0, "dmg")], rows[("walk", 2.0, "interpolation")]
    assert dmg["success"] == 1.0 and dmg["key_error_mm_max"] <= 1.0
    # (On this 8-clip index DMG's MPJPE is above interpolation's; the quality claims are
    # measured on dataset 2 by 'dmg eval', not asserted here.)
    zero = rows[("walk", 2.0, "zero-velocity")]
    assert zero["mpjpe_cm"] > interp["mpjpe_cm"] and np.isfinite(dmg["mpjpe_cm"])
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_clip_in_index_is_excluded(folder: Path, index: Path) -> None:
    db = Database.load(index)
    m = load_motion(folder / f"{TRAIN[0]}.bvh")
    m.name = TRAIN[0]
    r = ev.evaluate_clip(db, m, 2.0, label="walk")
    assert r.excluded_from_index
    # The clip's own frames are never used:
    # a copy of the ground truth would score ~0; the synthesis from other clips cannot.
    assert r.metrics["dmg"]["mpjpe_cm"] > 0.5


def test_wrong_topology_is_rejected(index: Path, shared_data: Path) -> None:
    """A clip of another rig is evaluated on its own rig (tests/test_any_rig.py) if it maps
    onto the humanoid roles; one whose joints cannot be mapped is rejected."""
    from dataclasses import replace

    db = Database.load(index)
    amc = sorted((shared_data / "cmu-asfamc").rglob("*.amc"))
    assert amc, "no CMU clips in the shared data"
    m = load_motion(amc[0])
    s = m.skeleton
    # Nonsense names and the rest rotated to lie on its side: neither names nor shape map.
    off = s.offsets[:, [1, 0, 2]]
    m = replace(m, skeleton=replace(s, names=tuple(f"j{i}" for i in range(s.num_joints)),
                                    offsets=off))
    with pytest.raises(ev.EvaluationError, match="missing roles"):
        ev.evaluate_clip(db, m, 2.0)


# --------------------------------------------------------------------------------------------
# Pictures: ground truth, dmg and interpolation as stick figures


GOLD = np.array([0xE8, 0xA3, 0x17])  # dmg.evaluation.preview's keyframe colour


def _count(img: np.ndarray, colour: np.ndarray, tol: int = 12) -> int:
    return int(np.count_nonzero(np.all(np.abs(img.astype(np.int16) - colour) <= tol, axis=-1)))


def test_preview_selection() -> None:
    chosen = [(Path(f"{c}{i}.bvh"), {"content": c}) for c in ("walk", "run", "dance")
              for i in range(3)]
    chosen.append((Path("nolabel.bvh"), {}))
    names = [p.name for p in ev.preview_selection(chosen, 5)]
    # Unlabelled clips count as content "?", which sorts first.
    assert names == ["nolabel.bvh", "dance0.bvh", "run0.bvh", "walk0.bvh", "dance1.bvh"]
    assert ev.preview_selection(chosen, 0) == []
    assert len(ev.preview_selection(chosen, 50)) == len(chosen)


def test_dmg_eval_previews(index: Path, holdout: Path, folder: Path, tmp_path: Path,
                           capsys: pytest.CaptureFixture[str]) -> None:
    from PIL import Image

    out, js = tmp_path / "previews", tmp_path / "ev.json"
    rc = main(["eval", "--index", str(index), "--holdout", str(holdout), "--gap", "2",
               "--previews", str(out), "--previews-count", "1", "--json", str(js), "-q"])
    assert rc == 0
    # Both held-out clips are walks: the first one (by path) is drawn.
    want = out / f"{HELD[1]}_gap2s.png"
    assert f"wrote preview {want}" in capsys.readouterr().out
    assert sorted(out.iterdir()) == [want]  # nothing else, no temporary files left
    assert json.loads(js.read_text())["previews"] == [str(want)]
    assert "motions" not in json.loads(js.read_text())["results"][0]
    # 195 frames, keys every 60: 0, 60, 120, 180 -> three intervals, each key and two
    # in-betweens per interval (10 poses of 200x340), rows ground truth / dmg / interpolation
    # under a 24 px caption.
    n = load_motion(folder / f"{HELD[1]}.bvh").num_frames
    assert n == 195
    img = np.asarray(Image.open(want).convert("RGB"))
    assert img.shape == (24 + 3 * 340, 10 * 200, 3)
    rows = [img[24 + r * 340: 24 + (r + 1) * 340] for r in range(3)]
    for row in rows:
        panels = [row[:, i * 200:(i + 1) * 200] for i in range(10)]
        assert all(np.count_nonzero(np.any(p < 200, axis=-1)) > 500 for p in panels)  # a figure
        gold = [_count(p, GOLD) for p in panels]
        # The four keys (panels 0, 3, 6, 9) are gold in every row; in-betweens are not.
        assert [i for i, g in enumerate(gold) if g > 300] == [0, 3, 6, 9], gold
    # Keys are the same pose in every row; in-betweens differ between methods.
    assert np.count_nonzero(np.any(rows[0][:, 1000:1200] != rows[2][:, 1000:1200], -1)) > 500


def test_preview_clip_gif(index: Path, folder: Path, tmp_path: Path) -> None:
    from PIL import Image

    db = Database.load(index)
    m = load_motion(folder / f"{HELD[0]}.bvh")
    m.name = HELD[0]
    r = ev.evaluate_clip(db, m, 1.0, label="walk", keep_motions=True)
    assert r.motions is not None and r.motions.keys.tolist() == list(range(0, 241, 30))
    kept = r.motions.motions
    assert set(kept) == {"ground truth", *ev.METHODS}
    assert all(x.num_frames == r.frames == 241 for x in kept.values())
    assert np.array_equal(kept["ground truth"].root_positions, m.root_positions[:241])
    assert "motions" not in r.to_json()
    assert ev.evaluate_clip(db, m, 1.0).motions is None

    path = ev.preview_clip(r, tmp_path / "walk.gif", max_intervals=1)
    im = Image.open(path)
    # Frames 0..30 at 30 fps shown at 15 fps: 16 frames; three 360x400 columns.
    assert im.size == (3 * 360, 400) and im.n_frames == 16
    im.seek(15)  # the second key: gold in every column
    last = np.asarray(im.convert("RGB"))
    assert all(_count(last[:, c * 360:(c + 1) * 360], GOLD) > 300 for c in range(3))
    with pytest.raises(ValueError, match="keep_motions"):
        ev.preview_clip(ev.evaluate_clip(db, m, 2.0), tmp_path / "x.png")


def _result(clip: str, label: str, gap: float) -> ev.ClipResult:
    return ev.ClipResult(clip=clip, label=label, gap_s=gap, frames=100, keys=3,
                         excluded_from_index=False, metrics={},
                         motions=ev.ClipMotions(keys=np.array([0, 50, 99]), motions={}))


def test_previews_spread_over_kinds_of_motion_and_cover_every_gap() -> None:
    # Dataset 2's contents: three raise-hands labels sort first; they must not take all three.
    labels = ["raise-up-both-hand", "raise-up-left-hand", "raise-up-right-hand", "run",
              "walk", "walk-turn-left", "wave-both-hand"]
    results = [_result(f"{lab}_{i}", lab, g) for lab in labels for i in range(2)
               for g in (1.0, 2.0)]
    results.append(_result("walk_long", "walk", 4.0))  # the only clip long enough for 4 s
    results += [_result("walk_long", "walk", g) for g in (1.0, 2.0)]
    picked = ev.choose_previews(results, 3)
    clips = list(dict.fromkeys(r.clip for r in picked))
    assert clips[0] == "walk_long"  # evaluated at every gap: preferred
    kinds = {r.label.split("-")[0] for r in picked}
    assert len(kinds) == 3 and len(clips) == 3
    assert {r.gap_s for r in picked} == {1.0, 2.0, 4.0}
    # Every chosen clip is drawn at every gap it has.
    assert sorted((r.clip, r.gap_s) for r in picked if r.clip == "walk_long") == [
        ("walk_long", 1.0), ("walk_long", 2.0), ("walk_long", 4.0)]
    # A gap only a fourth clip has gets that clip too.
    only4 = [r for r in results if r.clip != "walk_long"] + [_result("x", "walk", 4.0)]
    assert {r.gap_s for r in ev.choose_previews(only4, 3)} == {1.0, 2.0, 4.0}


def test_dmg_eval_counts_clips_and_runs_apart_and_names_skipped_clips_once(
        index: Path, holdout: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out, js = tmp_path / "previews", tmp_path / "ev.json"
    # normal_001 (195 frames) is too short for a 7 s gap; tired_001 (247 frames) is not.
    rc = main(["eval", "--index", str(index), "--holdout", str(holdout), "--gap", "2",
               "--gap", "7", "--iterations", "4", "--previews", str(out), "--previews-count",
               "1", "--json", str(js), "-q"])
    assert rc == 0
    captured = capsys.readouterr()
    assert ("2 clip(s) evaluated of 2 selected; 3 clip x gap run(s) at gap(s) 2, 7 s, "
            "1 run(s) skipped") in captured.out
    skipped = [line for line in captured.err.splitlines() if line.startswith("skipped:")]
    assert skipped == [f"skipped: {HELD[1]} at 7 s: 195 frames is too short for a 7 s gap"]
    # The column legend under the table and in --help.
    assert "columns (means over clips" in captured.out and "MPJPE" in captured.out
    # One clip, drawn at every gap: the one evaluated at both.
    assert sorted(p.name for p in out.iterdir()) == [f"{HELD[0]}_gap2s.png",
                                                     f"{HELD[0]}_gap7s.png"]
    report = json.loads(js.read_text())
    assert report["runs_evaluated"] == 3 and report["clips_evaluated"] == 2
    assert report["skipped"] == [{"clip": HELD[1], "gap_s": 7.0,
                                  "reason": "195 frames is too short for a 7 s gap"}]


def test_skip_lines_end_with_and_n_more() -> None:
    from dmg.cli.evaluate import skip_lines

    skipped = [{"clip": f"c{i}", "gap_s": 4.0, "reason": "too short"} for i in range(12)]
    lines = skip_lines(skipped, 10)
    assert len(lines) == 11 and lines[0] == "skipped: c0 at 4 s: too short"
    assert lines[-1].startswith("... and 2 more skipped")
    assert len(skip_lines(skipped, 0)) == 12
