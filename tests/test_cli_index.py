"""``dmg index build`` / ``dmg index info`` end to end, as a user runs them (subprocess)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from dmg import cli
from dmg.index import Database


def _dmg(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.run(
        [sys.executable, "-m", "dmg.cli", *args],
        capture_output=True, text=True, timeout=300, cwd=cwd, env=env,
    )


@pytest.fixture(scope="module")
def bandai1_data(shared_data) -> Path:
    d = shared_data / "bandai-namco-1" / "data"
    assert d.is_dir(), f"{d} missing from the shared data"
    return d


@pytest.fixture(scope="module")
def built_index(bandai1_data, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("cli") / "bandai1.dmgidx"
    r = _dmg("index", "build", str(bandai1_data), "-o", str(out), "--quiet")
    assert r.returncode == 0, r.stderr
    assert out.is_file()
    assert f"wrote {out}" in r.stdout
    assert "frames:            31914" in r.stdout
    return out


def test_index_info_json(built_index):
    r = _dmg("index", "info", str(built_index), "--json")
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)
    for key in ("clips", "frames", "fps", "joints", "duration_s", "labels"):
        assert key in info, key
    assert info["clips"] == 174
    assert info["frames"] == 31914
    assert info["fps"] == 30.0
    assert info["joints"] == 22
    assert info["duration_s"] == pytest.approx(31914 / 30, abs=1e-3)
    assert "walk" in info["labels"]["content"] and "normal" in info["labels"]["style"]
    assert info["index_bytes"] == built_index.stat().st_size
    assert info["skeleton_variants"] == 3


def test_index_info_text(built_index):
    r = _dmg("index", "info", str(built_index))
    assert r.returncode == 0, r.stderr
    assert "clips:             174" in r.stdout
    assert "fps:               30" in r.stdout
    assert "labels[content]:" in r.stdout


def test_index_build_files_and_folders_in_process(bandai1_data, tmp_path, capsys):
    # main([...]) directly: the same entry point, without a subprocess.
    out = tmp_path / "two.dmgidx"
    walk = bandai1_data / "dataset-1_walk_normal_001.bvh"
    run = bandai1_data / "dataset-1_run_normal_001.bvh"
    assert cli.main(["index", "build", str(walk), str(run), "-o", str(out), "-q",
                     "--workers", "1"]) == 0
    capsys.readouterr()
    assert cli.main(["index", "info", str(out), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["clips"] == 2
    assert info["labels"]["content"] == ["run", "walk"]


def test_index_build_bad_path(tmp_path):
    missing = tmp_path / "no-such-folder"
    out = tmp_path / "x.dmgidx"
    r = _dmg("index", "build", str(missing), "-o", str(out), "-q")
    assert r.returncode != 0
    assert str(missing) in r.stderr and "no such file or folder" in r.stderr
    assert "Traceback" not in r.stderr
    assert not out.exists()


def test_index_build_malformed_file(tmp_path):
    bad = tmp_path / "bad.bvh"
    bad.write_text("HIERARCHY\nROOT a\n{\n OFFSET 0 0 0\nMOTION\nFrames: 1\nFrame Time: 0.1\n\n")
    out = tmp_path / "x.dmgidx"
    r = _dmg("index", "build", str(bad), "-o", str(out), "-q")
    assert r.returncode != 0
    assert str(bad) in r.stderr and "Traceback" not in r.stderr
    assert not out.exists()


def test_index_info_bad_index(tmp_path):
    junk = tmp_path / "junk.dmgidx"
    junk.write_bytes(b"not an index at all")
    r = _dmg("index", "info", str(junk), "--json")
    assert r.returncode != 0
    assert str(junk) in r.stderr and "not a dmg index" in r.stderr
    assert "Traceback" not in r.stderr
    r = _dmg("index", "info", str(tmp_path / "missing.dmgidx"))
    assert r.returncode != 0 and "cannot read" in r.stderr and "Traceback" not in r.stderr


def test_index_build_requires_output(bandai1_data):
    r = _dmg("index", "build", str(bandai1_data))
    assert r.returncode == 2
    assert "-o/--output" in r.stderr


def test_index_build_of_a_folder_with_a_bad_file_lists_it_and_indexes_the_rest(
    shared_data: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # A studio folder with one broken export: the good clips are indexed, the bad one named.
    folder = tmp_path / "library"
    folder.mkdir()
    for name in ("dataset-1_walk_normal_001", "dataset-1_run_normal_001"):
        (folder / f"{name}.bvh").write_bytes(
            (shared_data / "bandai-namco-1" / "data" / f"{name}.bvh").read_bytes())
    (folder / "broken.bvh").write_text("HIERARCHY\n")
    out = tmp_path / "lib.dmgidx"
    assert cli.main(["index", "build", str(folder), "-o", str(out), "-q", "--workers", "2"]) == 0
    err = capsys.readouterr().err
    assert "skipped 1 file(s):" in err and "broken.bvh" in err
    assert Database.load(out).num_clips == 2
