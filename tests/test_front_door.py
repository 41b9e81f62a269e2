"""What a newcomer meets first (issue 14): clip listing, keys from a motion file, readiness,
dependable JSON lines, one channel order for local and remote BVH, versions, refusals.

Real components only: the small dataset-1 index and the loopback server of
``tests/test_server.py``, real files from the shared data folder, ``dmg`` in-process or as
``python -m dmg.cli`` subprocesses.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_datasets import _small_bandai2, dirs  # noqa: F401 - fixture
from test_server import BANDAI1, _walk_clip, server  # noqa: F401 - fixture

from dmg import wire
from dmg.cli import main as dmg_main
from dmg.index import Database
from dmg.io import datasets as ds
from dmg.io import read_bvh
from dmg.synthesis import RequestError
from dmg.synthesis.keys import keyframes_from_json, load_keys
from dmg_server.service import start_server

SEARCH = ("--k", "8", "--b", "2", "--iterations", "4", "--seed", "1")


def _addr(server) -> str:  # noqa: F811 - fixture value
    return f"127.0.0.1:{server.port}"


def _jsonl(text: str) -> list[dict]:
    return [json.loads(line) for line in text.splitlines() if line.startswith("{")]


# --------------------------------------------------------------------------------------------
# 1. Clip names


def test_index_clips_lists_names_frames_and_labels_locally_and_from_a_server(
    small_index: Path, server, db: Database, capsys  # noqa: F811 - fixtures
) -> None:
    assert dmg_main(["index", "clips", str(small_index), "--json"]) == 0
    local = json.loads(capsys.readouterr().out)
    assert [r["name"] for r in local] == list(db.clip_names)
    for r, c in zip(local, range(db.num_clips), strict=True):
        assert r["frames"] == int(db.clip_stops[c] - db.clip_starts[c])
        assert r["labels"]["content"] in ("walk", "run")
    assert dmg_main(["index", "clips", "--server", _addr(server), "--json"]) == 0
    assert json.loads(capsys.readouterr().out) == local  # the same rows from the server

    assert dmg_main(["index", "clips", str(small_index), "--label", "content=run"]) == 0
    out = capsys.readouterr().out.splitlines()
    runs = [r["name"] for r in local if r["labels"]["content"] == "run"]
    assert out[0].split() == ["NAME", "FRAMES", "SECONDS", "LABELS"]
    assert [line.split()[0] for line in out[1:]] == runs
    assert "content=run" in out[1]


def test_index_clips_refuses_an_unknown_label_key_and_a_missing_source(
    small_index: Path, capsys  # noqa: F811 - fixture
) -> None:
    assert dmg_main(["index", "clips", str(small_index), "--label", "mood=sad"]) == 2
    assert "no clip has a label 'mood'" in capsys.readouterr().err
    assert dmg_main(["index", "clips"]) == 2
    assert "give an INDEX file or --server" in capsys.readouterr().err


# --------------------------------------------------------------------------------------------
# 2. Explicit poses


def test_keys_from_a_database_clip_writes_frame_references_that_synth_reads(
    small_index: Path, db: Database, tmp_path: Path, capsys  # noqa: F811 - fixtures
) -> None:
    name, _ = _walk_clip(db)
    keys = tmp_path / "keys.json"
    assert dmg_main(["keys", "from", str(BANDAI1 / f"{name}.bvh"), "--frames", "0,30,60",
                     "--index", str(small_index), "-o", str(keys)]) == 0
    assert "frame references" in capsys.readouterr().out
    data = json.loads(keys.read_text())
    assert data["keyframes"] == [{"time_s": t, "clip": name, "frame": f}
                                 for t, f in ((0.0, 0), (1.0, 30), (2.0, 60))]
    out = tmp_path / "out.bvh"
    assert dmg_main(["synth", "--index", str(small_index), "--keys", str(keys), *SEARCH,
                     "-o", str(out)]) == 0
    assert read_bvh(out).num_frames == 61


def test_keys_from_a_file_outside_the_database_writes_real_explicit_poses(
    small_index: Path, db: Database, tmp_path: Path, capsys  # noqa: F811 - fixtures
) -> None:
    src = BANDAI1 / "dataset-1_walk_tired_001.bvh"  # not in the small index
    assert not db.has_clip(src.stem)
    keys = tmp_path / "keys.json"
    assert dmg_main(["keys", "from", str(src), "--frames", "10,40,70", "--times", "0,1,2.5",
                     "--index", str(small_index), "-o", str(keys)]) == 0
    assert "explicit poses" in capsys.readouterr().out
    loaded, _ = load_keys(keys)
    motion = read_bvh(src)
    assert [k.time_s for k in loaded] == [0.0, 1.0, 2.5]
    for k, f in zip(loaded, (10, 40, 70), strict=True):
        assert k.pose is not None and k.clip is None
        np.testing.assert_allclose(k.pose.root_position, motion.root_positions[f], atol=1e-6)
        np.testing.assert_allclose(k.pose.local_rotations, motion.local_rotations[f], atol=1e-6)
        # A real standing pose, not the rest pose: the hips are at hip height and the joints
        # are rotated.
        assert 0.7 < k.pose.root_position[1] < 1.1
        assert np.abs(k.pose.local_rotations[:, 0]).min() < 0.99
    out = tmp_path / "out.bvh"
    assert dmg_main(["synth", "--index", str(small_index), "--keys", str(keys), *SEARCH,
                     "-o", str(out)]) == 0
    # --explicit writes poses even for a database clip.
    name, _ = _walk_clip(db)
    assert dmg_main(["keys", "from", str(BANDAI1 / f"{name}.bvh"), "--frames", "0,30",
                     "--index", str(small_index), "--explicit", "-o", str(keys)]) == 0
    assert all("pose" in k for k in json.loads(keys.read_text())["keyframes"])


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--frames", "0,60,9999"], "--frames: frame 9999 is outside"),
        (["--frames", "0,x"], "--frames expects whole numbers"),
        (["--frames", "0,60", "--times", "0,1,2"], "--times lists 3 time(s) for 2 frame(s)"),
        (["--frames", "60,0"], "key times must increase strictly"),
    ],
)
def test_keys_from_refuses_bad_frames_naming_the_flag(
    tmp_path: Path, capsys, argv: list[str], message: str
) -> None:
    out = tmp_path / "k.json"
    src = BANDAI1 / "dataset-1_walk_tired_001.bvh"
    assert dmg_main(["keys", "from", str(src), *argv, "-o", str(out)]) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_a_pasted_placeholder_pose_names_the_exact_row_and_shape() -> None:
    data = {"keyframes": [{"time_s": 4.0, "pose": {
        "root_position_m": [1.0, 0.9, 4.8],
        "local_rotations_wxyz": [[1, 0, 0, 0], "... one per joint"]}}]}
    with pytest.raises(RequestError) as e:
        keyframes_from_json(data)
    assert e.value.field == "keyframes[0].pose.local_rotations_wxyz[1]"
    assert "[w, x, y, z]" in e.value.problem and "(J, 4)" in e.value.problem
    assert "inhomogeneous" not in e.value.problem
    data["keyframes"][0]["pose"]["root_position_m"] = [1.0, 0.9]
    with pytest.raises(RequestError) as e:
        keyframes_from_json(data)
    assert e.value.field == "keyframes[0].pose.root_position_m"
    assert "3 numbers" in e.value.problem


# --------------------------------------------------------------------------------------------
# 3. Readiness


def test_status_reports_serving_database_and_rate(server, capsys) -> None:  # noqa: F811
    assert dmg_main(["status", "--server", _addr(server)]) == 0
    out = capsys.readouterr().out
    assert "health:   SERVING" in out
    assert "database: 10 clips" in out and "rate:     30 fps" in out
    assert dmg_main(["status", "--server", _addr(server), "--json"]) == 0
    st = json.loads(capsys.readouterr().out)
    assert st["health"] == "SERVING" and st["database"]["clips"] == 10


def test_status_fails_while_loading_and_when_nothing_listens(capsys) -> None:
    rs = start_server(0, host="127.0.0.1", workers=1)  # listening, database not loaded
    try:
        port = rs.port
        assert dmg_main(["status", "--server", f"127.0.0.1:{port}", "--json"]) == 1
        assert json.loads(capsys.readouterr().out)["health"] == "NOT_SERVING"
    finally:
        rs.stop(grace=0)
    assert dmg_main(["status", "--server", f"127.0.0.1:{port}", "--timeout", "2"]) == 1
    assert "UNREACHABLE" in capsys.readouterr().out


# --------------------------------------------------------------------------------------------
# 4. JSON lines


def _check_stream(objs: list[dict], pairs: int) -> None:
    assert [o["type"] for o in objs] == ["header", *["pair"] * pairs, "summary"]
    header, body, summary = objs[0], objs[1:-1], objs[-1]
    assert header["pair_count"] == pairs
    assert [p["pair_index"] for p in body] == list(range(pairs))
    # frame_count: frames the pair adds to the output; diagnostics.frames: key to key, both
    # keys counted (one more for every pair after the first).
    start = 0
    for p in body:
        assert p["start_frame"] == start
        start += p["frame_count"]
        assert p["diagnostics"]["frames"] == p["frame_count"] + (p["pair_index"] > 0)
    assert summary["frame_count"] == start


def test_jsonl_locally_and_remotely_gives_the_same_objects(
    small_index: Path, server, db: Database, tmp_path: Path, capsys  # noqa: F811 - fixtures
) -> None:
    name, _ = _walk_clip(db)
    runs = {}
    for where in (["--index", str(small_index)], ["--server", _addr(server)]):
        assert dmg_main(["synth", *where, "--keys-from", name, "--every", "1", *SEARCH,
                         "-o", str(tmp_path / "o.bvh"), "--progress", "jsonl"]) == 0
        objs = _jsonl(capsys.readouterr().out)
        _check_stream(objs, len(objs) - 2)
        runs[where[0]] = objs
    local, remote = runs["--index"], runs["--server"]
    assert [sorted(o) for o in local] == [sorted(o) for o in remote]
    assert [o.get("frame_count") for o in local] == [o.get("frame_count") for o in remote]


@pytest.mark.parametrize("where", ["local", "remote"])
def test_jsonl_failure_ends_with_a_result_line(
    small_index: Path, server, db: Database, tmp_path: Path, capsys, where: str  # noqa: F811
) -> None:
    src = ["--index", str(small_index)] if where == "local" else ["--server", _addr(server)]
    keys = tmp_path / "k.json"
    keys.write_text(json.dumps({"keyframes": [
        {"time_s": 0.0, "clip": db.clip_names[0], "frame": 0},
        {"time_s": 1.0, "clip": "no-such-clip", "frame": 3}]}))
    code = dmg_main(["synth", *src, "--keys", str(keys), "-o", str(tmp_path / "o.bvh"),
                     "--progress", "jsonl"])
    captured = capsys.readouterr()
    objs = _jsonl(captured.out)
    assert code == 2 and len(objs) == 1  # no header for a refused request
    last = objs[-1]
    assert last == {"type": "result", "status": "error", "code": "NOT_FOUND",
                    "field": "keyframes[1].clip", "message": last["message"], "exit_code": 2}
    assert "no-such-clip" in last["message"]
    # The field is named once, locally and from the server alike.
    assert captured.err.count("keyframes[1].clip") == 1


def test_jsonl_interrupt_ends_with_a_result_line(small_index: Path, db: Database) -> None:  # noqa: F811
    name, _ = _walk_clip(db)
    # The child gets a terminal's Ctrl-C: a test run launched as a background job (`cmd &`)
    # ignores SIGINT, which a child inherits, and Python then leaves it ignored.
    before = signal.signal(signal.SIGINT, signal.SIG_DFL)
    try:
        p = subprocess.Popen(
            [sys.executable, "-m", "dmg.cli", "synth", "--index", str(small_index), "--keys-from",
             name, "--every", "0.1", "--iterations", "40", "-o", "/dev/null.bvh", "--progress",
             "jsonl"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )
    finally:
        signal.signal(signal.SIGINT, before)
    with p:
        assert p.stdout is not None
        first = json.loads(p.stdout.readline())
        assert first["type"] == "header" and first["pair_count"] > 20
        # After the first pair, while the other 80 are being synthesized.
        assert json.loads(p.stdout.readline())["type"] == "pair"
        p.send_signal(signal.SIGINT)
        rest, err = p.communicate(timeout=120)
    last = _jsonl(rest)[-1]
    assert p.returncode == 130, err
    assert last["type"] == "result" and last["status"] == "interrupted"
    assert last["code"] == "CANCELLED" and last["exit_code"] == 130


def test_index_with_server_is_refused(small_index: Path, server, tmp_path: Path,  # noqa: F811
                                      capsys) -> None:
    assert dmg_main(["synth", "--index", str(small_index), "--server", _addr(server),
                     "--keys-from", "x", "--every", "1", "-o", str(tmp_path / "o.bvh"),
                     "--progress", "jsonl"]) == 2
    captured = capsys.readouterr()
    assert "not both" in captured.err
    assert _jsonl(captured.out)[-1]["field"] == "--index"


# --------------------------------------------------------------------------------------------
# 6. Consistency


def _header(path: Path) -> str:
    text = path.read_text()
    return text[: text.index("MOTION")]


def test_local_and_remote_bvh_use_the_source_channel_order(
    small_index: Path, server, db: Database, tmp_path: Path  # noqa: F811 - fixtures
) -> None:
    name, _ = _walk_clip(db)
    out = {}
    for where, src in (("local", ["--index", str(small_index)]),
                       ("remote", ["--server", _addr(server)])):
        out[where] = tmp_path / f"{where}.bvh"
        assert dmg_main(["synth", *src, "--keys-from", name, "--every", "1", *SEARCH,
                         "-o", str(out[where])]) == 0
    assert _header(out["local"]) == _header(out["remote"])
    # The rotation channels of every joint in the source's order (the writer keeps position
    # channels only where they are animated).
    def rotations(text: str) -> list[list[str]]:
        return [[c for c in line.split()[2:] if c.endswith("rotation")]
                for line in text.splitlines() if "CHANNELS" in line]

    source = rotations((BANDAI1 / f"{name}.bvh").read_text())
    assert rotations(_header(out["remote"])) == source
    assert source[1] == ["Zrotation", "Xrotation", "Yrotation"]


def test_wire_skeleton_keeps_rotation_orders_and_end_sites(db: Database) -> None:  # noqa: F811
    sk = db.skeleton
    back = wire.skeleton_from_proto(wire.skeleton_to_proto(sk))
    assert back.rotation_orders == sk.rotation_orders and sk.rotation_orders
    np.testing.assert_array_equal(np.isnan(back.end_sites), np.isnan(sk.end_sites))
    np.testing.assert_allclose(np.nan_to_num(back.end_sites), np.nan_to_num(sk.end_sites))
    msg = wire.skeleton_to_proto(sk)
    del msg.rotation_orders[1:]
    with pytest.raises(ValueError, match="rotation_orders"):
        wire.skeleton_from_proto(msg)


@pytest.mark.parametrize(("module", "name"), [("dmg.cli", "dmg"),
                                              ("dmg_server.main", "dmg-server")])
def test_version(module: str, name: str) -> None:
    r = subprocess.run([sys.executable, "-m", module, "--version"], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0
    assert r.stdout.strip() == f"{name} 0.1.0"


def test_datasets_fetch_says_unpacked_when_it_unpacked(dirs, monkeypatch, capsys) -> None:  # noqa: F811
    data, cache = dirs
    monkeypatch.setitem(ds.REGISTRY, "bandai-namco-2", _small_bandai2(data))
    assert dmg_main(["datasets", "fetch", "bandai-namco-2", "--no-progress"]) == 0
    first = capsys.readouterr()
    folder = cache / "unpacked" / "bandai-namco-2"
    assert first.out.strip() == str(folder)
    assert f"unpacked {data / 'bandai-namco-2.tar.xz'} into {folder}" in first.err
    assert dmg_main(["datasets", "fetch", "bandai-namco-2", "--no-progress"]) == 0
    assert "already present, nothing downloaded" in capsys.readouterr().err
