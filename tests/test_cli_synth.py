"""``dmg synth`` locally and against a loopback server: one command, the same frames.

The index and the server are the fixtures of ``tests/test_server.py`` (a small real index of
Bandai dataset-1 walk/run clips, a real server with worker processes).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest
from test_server import _keys, _walk_clip, server  # noqa: F401 - fixture

from dmg.cli import build_parser, evaluate
from dmg.cli import main as dmg_main
from dmg.cli.synth import options_from_args, parse_labels
from dmg.index import Database
from dmg.io import read_bvh
from dmg.motion import rotations as rot
from dmg.motion.skeleton import Motion
from dmg.synthesis import RequestError, SynthesisOptions
from dmg.synthesis.keys import frames_every, keyframes_to_json

SEARCH = ("--k", "8", "--b", "2", "--iterations", "4", "--seed", "1")


def _run(tmp: Path, where: list[str], *argv: str) -> tuple[Motion, dict]:
    out, diag = tmp / "synthesized.bvh", tmp / "diag.json"
    tmp.mkdir(exist_ok=True)
    code = dmg_main(["synth", *where, *argv, *SEARCH, "-o", str(out), "--diagnostics", str(diag)])
    assert code == 0
    return read_bvh(out), json.loads(diag.read_text())


def _assert_same_frames(a: Motion, b: Motion) -> None:
    # The BVH text holds 6 decimals of Euler angles (degrees) and positions, so compare what
    # they mean: joint rotations and root positions (both files use the source's channel
    # order: tests/test_front_door.py).
    assert a.num_frames == b.num_frames and a.fps == b.fps
    assert a.skeleton.names == b.skeleton.names
    np.testing.assert_allclose(a.root_positions, b.root_positions, atol=1e-5)
    dots = np.abs(np.sum(np.asarray(a.local_rotations) * np.asarray(b.local_rotations), -1))
    np.testing.assert_allclose(dots, 1.0, atol=1e-6)  # the same rotation up to q ~ -q
    assert np.allclose(rot.normalize(a.local_rotations), a.local_rotations, atol=1e-6)


def _where(kind: str, small_index: Path, server) -> list[str]:  # noqa: F811 - fixture value
    return ["--index", str(small_index)] if kind == "local" else [
        "--server", f"127.0.0.1:{server.port}"
    ]


def test_local_and_remote_write_the_same_frames_for_a_clip_name(
    small_index: Path, server, db: Database, tmp_path: Path, capsys  # noqa: F811 - fixtures
) -> None:
    name, n = _walk_clip(db)
    argv = ("--keys-from", name, "--every", "1.5", "--label", "content=walk,run")
    local, ldiag = _run(tmp_path / "local", _where("local", small_index, server), *argv)
    remote, rdiag = _run(tmp_path / "remote", _where("remote", small_index, server), *argv)
    _assert_same_frames(local, remote)
    # Keys at frames_every's frames (the last frame included), so one pair fewer than keys.
    frames = frames_every(n, db.fps, 1.5)
    assert frames[-1] == n - 1
    assert len(ldiag["pairs"]) == len(rdiag["pairs"]) == len(frames) - 1
    assert ldiag["frames"] == rdiag["frames"] == frames[-1] + 1
    err = capsys.readouterr().err
    assert err.count(f"excluding {name}") == 2  # the key clip is excluded in both runs


def test_local_and_remote_write_the_same_frames_for_a_keys_file(
    small_index: Path, server, db: Database, tmp_path: Path  # noqa: F811 - fixtures
) -> None:
    keys = tmp_path / "keys.json"
    # The file asks for k=4 and max_iterations=2; --k/--iterations on the command line win,
    # --b is not given, so the file's b=1 holds.
    keys.write_text(json.dumps(keyframes_to_json(
        _keys(db, 4), SynthesisOptions(k=4, b=1, max_iterations=2, seed=9))))
    local, ldiag = _run(tmp_path / "local", _where("local", small_index, server),
                        "--keys", str(keys))
    remote, rdiag = _run(tmp_path / "remote", _where("remote", small_index, server),
                         "--keys", str(keys))
    _assert_same_frames(local, remote)
    assert [p["iterations"] for p in ldiag["pairs"]] == [p["iterations"] for p in rdiag["pairs"]]
    assert all(p["iterations"] <= 4 for p in ldiag["pairs"])


def test_label_values_split_on_commas_and_repeated_flags_merge() -> None:
    assert parse_labels(["content=walk,run"]) == {"content": ["walk", "run"]}
    assert parse_labels(["content=walk", "content=run,walk", "style=happy"]) == {
        "content": ["walk", "run"], "style": ["happy"],
    }
    with pytest.raises(RequestError):
        parse_labels(["content"])


def test_flags_override_only_when_given() -> None:
    args = build_parser().parse_args(["synth", "--index", "x", "--keys", "k.json", "-o", "o.bvh",
                                      "--b", "7", "--label", "content=walk,run"])
    base = SynthesisOptions(k=3, b=2, max_iterations=5, seed=4, exclude_clips=["c"])
    got = options_from_args(args, base)
    assert got == SynthesisOptions(k=3, b=7, max_iterations=5, seed=4,
                                   labels={"content": ["walk", "run"]}, exclude_clips=["c"])
    bare = build_parser().parse_args(["synth", "--index", "x", "--keys", "k.json", "-o", "o"])
    assert options_from_args(bare, SynthesisOptions()) == SynthesisOptions()
    assert isinstance(bare, argparse.Namespace) and bare.k is None and bare.iterations is None


@pytest.mark.parametrize("kind", ["local", "remote"])
def test_label_with_two_values_reaches_the_search(
    kind: str, small_index: Path, server, db: Database, tmp_path: Path  # noqa: F811
) -> None:
    # "walk,run" as one value would be refused as an unknown label value; both values are
    # known, and restricting to them changes nothing for walk keys in a walk/run database.
    name, _ = _walk_clip(db)
    argv = ("--keys-from", name, "--every", "2.0")
    both, _ = _run(tmp_path / "both", _where(kind, small_index, server), *argv,
                   "--label", "content=walk,run")
    none, _ = _run(tmp_path / "none", _where(kind, small_index, server), *argv)
    _assert_same_frames(both, none)
    out = tmp_path / "bad.bvh"
    assert dmg_main(["synth", *_where(kind, small_index, server), *argv, "-o", str(out),
                     "--label", "content=walk,swim"]) == 2


def test_eval_and_synth_read_label_flags_alike() -> None:
    # One parser for every KEY=VALUE label flag: commas separate values, repeats accumulate.
    want = {"content": ["walk", "run"], "style": ["happy"]}
    assert parse_labels(["content=walk,run", "style=happy"]) == want
    assert evaluate._labels("--labels", ["content=walk", "content=run", "style=happy"]) == want
    with pytest.raises(SystemExit, match="--search-label"):
        evaluate._labels("--search-label", ["content"])
