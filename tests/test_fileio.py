"""Atomic writes: nothing half-written, no temporary left behind, ordinary permissions."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest

from dmg.io.atomic import atomic_path, atomic_write


@pytest.fixture
def umask_022():  # type: ignore[no-untyped-def]
    old = os.umask(0o022)
    yield
    os.umask(old)


def _mode(p: Path) -> int:
    return stat.S_IMODE(p.stat().st_mode)


def test_atomic_write_replaces_and_leaves_no_temporary(tmp_path: Path, umask_022) -> None:  # type: ignore[no-untyped-def]
    out = tmp_path / "sub" / "a.txt"
    with atomic_write(out) as f:
        f.write("hello")
        assert not out.exists()  # nobody sees it before the block ends
    assert out.read_text() == "hello"
    assert sorted(p.name for p in out.parent.iterdir()) == ["a.txt"]
    assert _mode(out) == 0o644  # what open() would give, not mkstemp's 0600


def test_atomic_write_failure_keeps_the_old_file(tmp_path: Path) -> None:
    out = tmp_path / "a.txt"
    out.write_text("old")
    with pytest.raises(RuntimeError), atomic_write(out) as f:
        f.write("half")
        raise RuntimeError("writer failed")
    assert out.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["a.txt"]


def test_atomic_write_keeps_an_existing_files_mode(tmp_path: Path) -> None:
    out = tmp_path / "a.txt"
    out.write_text("old")
    out.chmod(0o640)
    with atomic_write(out) as f:
        f.write("new")
    assert out.read_text() == "new" and _mode(out) == 0o640


def test_atomic_path_for_writers_that_want_a_filename(tmp_path: Path, umask_022) -> None:  # type: ignore[no-untyped-def]
    out = tmp_path / "scene.usda"
    with atomic_path(out) as tmp:
        assert tmp.parent == tmp_path and tmp.suffix == ".usda" and tmp != out
        tmp.write_text("#usda 1.0\n")
    assert out.read_text() == "#usda 1.0\n" and _mode(out) == 0o644
    with pytest.raises(ValueError), atomic_path(out) as tmp:
        tmp.write_text("broken")
        raise ValueError("export failed")
    assert out.read_text() == "#usda 1.0\n"
    assert [p.name for p in tmp_path.iterdir()] == ["scene.usda"]
