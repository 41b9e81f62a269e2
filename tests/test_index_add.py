"""``Database.add`` / ``dmg index add``: clips added to an existing index equal a build of
all the clips, only the new files are parsed, duplicates and misfits are clear errors, and a
failed add leaves the index file untouched. Timing proportionality is benchmarked, not
tested (``bench/index.py``)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dmg.index import Database, DatabaseError
from dmg.index import build as _build
from dmg.index.fileformat import read_index, write_index
from dmg.index.knn import _NODE
from dmg.io import read_bvh
from dmg.io.bvh import write_bvh


@pytest.fixture(scope="module")
def d1_files(shared_data: Path) -> list[Path]:
    d = shared_data / "bandai-namco-1" / "data"
    if not d.is_dir():
        pytest.skip(f"{d} missing")
    # Every 9th clip: 20 clips of several actors (skeleton variants) and contents.
    return sorted(d.glob("*.bvh"))[::9][:20]


@pytest.fixture(scope="module")
def split_index(d1_files: list[Path], tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    """(index of the first 12 files extended by the other 8, index built from all 20)."""
    tmp = tmp_path_factory.mktemp("add")
    part, full = tmp / "part.dmgidx", tmp / "full.dmgidx"
    Database.build(d1_files[:12], progress=False, workers=1).save(part)
    Database.build(d1_files, progress=False, workers=1).save(full)
    added = Database.add(part, d1_files[12:], progress=False, workers=1)
    return added, Database.load(full), part


def test_add_equals_build_from_scratch(split_index) -> None:  # type: ignore[no-untyped-def]
    added, full, _ = split_index
    assert added.num_clips == full.num_clips == 20
    assert added.num_frames == full.num_frames
    # Same code path over the same clips in the same order: bit-identical arrays, the
    # kd-tree order included (and so the same PCA basis, fitted at load).
    for name in Database._ARRAYS:
        a, b = getattr(added, name), getattr(full, name)
        assert a.dtype == b.dtype and a.shape == b.shape, name
        assert np.array_equal(a, b), name
    assert added.clip_names == full.clip_names
    assert added.clip_sources == full.clip_sources
    assert added.clip_labels == full.clip_labels
    assert added.meta["roles"] == full.meta["roles"]
    assert added.meta["rigs"] == full.meta["rigs"]  # rig entries carried over and counted
    assert added.meta["clip_rigs"] == full.meta["clip_rigs"]
    assert added.offsets.shape[0] > 1  # several actors: variants were merged, not re-made
    q = np.asarray(full.features[::97], np.float32) + 0.01
    fa, da = added.knn(q, 16, min_remaining=10)
    fb, db_ = full.knn(q, 16, min_remaining=10)
    assert np.array_equal(fa, fb) and np.array_equal(da, db_)
    assert added.meta["added"][0]["clips"] == 8
    assert added.meta["source_key"] != full.meta["source_key"]  # never a cache hit


def test_add_parses_only_new_files(d1_files, tmp_path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    index = tmp_path / "a.dmgidx"
    Database.build(d1_files[:3], progress=False, workers=1).save(index)
    seen: list[str] = []
    real = _build._load

    def spy(p: str):  # type: ignore[no-untyped-def]
        seen.append(Path(p).name)
        return real(p)

    monkeypatch.setattr(_build, "_load", spy)
    db = Database.add(index, d1_files[3:5], progress=False, workers=1)
    assert sorted(seen) == sorted(f.name for f in d1_files[3:5])
    assert db.num_clips == 5


def test_duplicate_clip_is_an_error_and_leaves_the_index(d1_files, tmp_path) -> None:  # type: ignore[no-untyped-def]
    index = tmp_path / "a.dmgidx"
    Database.build(d1_files[:3], progress=False, workers=1).save(index)
    before = index.read_bytes()
    with pytest.raises(DatabaseError, match=r"already in the index"):
        Database.add(index, [d1_files[1]], progress=False, workers=1)
    # Same stem from another folder is the same clip name.
    other = tmp_path / "elsewhere"
    other.mkdir()
    (other / d1_files[2].name).write_bytes(d1_files[2].read_bytes())
    with pytest.raises(DatabaseError, match=d1_files[2].stem):
        Database.add(index, [other], progress=False, workers=1)
    assert index.read_bytes() == before


def test_misfit_frame_rate_is_an_error(d1_files, tmp_path) -> None:  # type: ignore[no-untyped-def]
    index = tmp_path / "a.dmgidx"
    Database.build(d1_files[:2], progress=False, workers=1).save(index)
    m = read_bvh(d1_files[5])
    m.fps = 60.0
    odd = tmp_path / "sixty.bvh"
    write_bvh(odd, m)
    before = index.read_bytes()
    with pytest.raises(DatabaseError, match=r"60 fps, but the database is 30 fps"):
        Database.add(index, [odd], progress=False, workers=1)
    assert index.read_bytes() == before


def test_cli_index_add(d1_files, tmp_path) -> None:  # type: ignore[no-untyped-def]
    index = tmp_path / "cli.dmgidx"
    env = dict(os.environ, PYTHONUNBUFFERED="1")

    def dmg(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([sys.executable, "-m", "dmg.cli", *args], capture_output=True,
                              text=True, timeout=300, env=env)

    r = dmg("index", "build", *map(str, d1_files[:2]), "-o", str(index), "-q", "--workers", "1")
    assert r.returncode == 0, r.stderr
    r = dmg("index", "add", str(index), *map(str, d1_files[2:4]), "-q", "--workers", "1")
    assert r.returncode == 0, r.stderr
    assert "added 2 clips" in r.stdout and "clips:             4" in r.stdout
    r = dmg("index", "add", str(index), str(d1_files[0]), "-q")
    assert r.returncode == 2
    assert "dmg index add: error:" in r.stderr and "already in the index" in r.stderr
    r = dmg("index", "add", str(tmp_path / "missing.dmgidx"), str(d1_files[0]), "-q")
    assert r.returncode == 2 and "missing.dmgidx" in r.stderr


def test_stored_tree_answers_like_a_built_one(split_index) -> None:  # type: ignore[no-untyped-def]
    _, full, _ = split_index
    assert full._knn._stored is not None  # the tree comes from the file, not a build
    fresh = Database({k: getattr(full, k) for k in Database._ARRAYS if k != "kd_order"},
                     dict(full.meta))
    assert fresh._knn._stored is None
    q = np.asarray(full.features[::53], np.float32) + 0.02
    for kw in ({}, {"min_remaining": 20}):
        fa, da = full.knn(q, 32, **kw)  # type: ignore[arg-type]
        fb, db_ = fresh.knn(q, 32, **kw)  # type: ignore[arg-type]
        assert np.array_equal(fa, fb) and np.allclose(da, db_, atol=1e-6)
    tree, _ = full._knn.tree(None)
    assert np.shares_memory(tree.data, full._knn._stored["kd_points"])  # mapped, not copied


def test_crafted_tree_nodes_are_refused(split_index, tmp_path) -> None:  # type: ignore[no-untyped-def]
    """A file whose checksums match but whose node buffer points outside the tree (a crafted
    file: scipy would follow it unchecked) is refused at load."""
    _, _, part = split_index
    arrays, meta = read_index(part, (), mmap=False)
    nodes = arrays["kd_nodes"].copy().view(_NODE)
    inner = np.flatnonzero(nodes["split_dim"] != -1)
    nodes["_less"][inner[0]] = nodes.size + 5
    arrays["kd_nodes"] = nodes.view(np.uint8)
    bad = tmp_path / "bad.dmgidx"
    write_index(bad, arrays, meta)
    with pytest.raises(DatabaseError, match=r"kd_nodes less children"):
        Database.load(bad)
