"""Shared pytest fixtures."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from dmg.index import Database
from dmg.io import datasets


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The read-only real-data folder (``$DMG_SHARED_DATA`` or ``../shared/data``)."""
    path = Path(
        os.environ.get("DMG_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data")
    )
    if not path.is_dir():
        pytest.skip(f"shared data folder not found: {path}")
    return path


@pytest.fixture(scope="session")
def bandai2_data(shared_data: Path) -> Path:
    """The ``data/`` folder of Bandai Namco dataset 2 (2,601 BVH clips), found the way the
    app finds it: ``dmg.io.datasets.locate`` in ``$DMG_DATA`` (a ``bandai-namco-2/`` folder,
    or the archive unpacked once into ``<$DMG_CACHE>/unpacked/``). When ``$DMG_DATA`` does not
    hold it, the shared data folder is tried the same way. Only slow tests should ask for it:
    the first use unpacks 455 MB (~10 s). Skips only when the archive is nowhere."""
    entry = datasets.get_entry("bandai-namco-2")
    folder = datasets.locate(entry.name)
    if folder is None:
        with pytest.MonkeyPatch.context() as mp:
            mp.setenv(datasets.ENV_DATA, str(shared_data))
            folder = datasets.locate(entry.name)
    if folder is None:
        pytest.skip(
            f"dataset 2 not found: no {entry.name}/ folder nor {entry.packed[0].path} in "
            f"${datasets.ENV_DATA} ({datasets.data_dir()}) or in {shared_data}"
        )
    return folder / "data"


@pytest.fixture(scope="session")
def synthesized_inbetween(shared_data: Path, tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    """An in-between synthesized as a user would: ``dmg index build`` over a few dataset-1
    walks, then ``dmg synth --keys-from`` a held-out walk every 1 s, once to ``.usdc`` and
    once (same seed, so the same frames) to ``.bvh``. Returns ``(usdc, bvh)`` paths."""
    data = shared_data / "bandai-namco-1" / "data"
    clips = [data / f"dataset-1_walk_{s}_001.bvh" for s in ("normal", "angry", "happy", "proud")]
    held_out = data / "dataset-1_walk_tired_001.bvh"
    missing = [p for p in [*clips, held_out] if not p.is_file()]
    if missing:
        pytest.skip(f"dataset-1 clips missing: {missing[:2]}")
    out = tmp_path_factory.mktemp("inbetween")

    def dmg(*args: str) -> None:
        r = subprocess.run([sys.executable, "-m", "dmg.cli", *args], capture_output=True,
                           text=True, timeout=600)
        assert r.returncode == 0, f"dmg {' '.join(args)} failed:\n{r.stdout}\n{r.stderr}"

    index = out / "walks.dmgidx"
    dmg("index", "build", *map(str, clips), "-o", str(index))
    usdc, bvh = out / "inbetween.usdc", out / "inbetween.bvh"
    for path in (usdc, bvh):
        dmg("synth", "--index", str(index), "--keys-from", str(held_out), "--every", "1",
            "-o", str(path))
    return usdc, bvh


@pytest.fixture(scope="session")
def small_index(shared_data: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The server tests' index: the first 6 walk and 4 run clips of Bandai dataset 1."""
    folder = shared_data / "bandai-namco-1" / "data"
    files = sorted(folder.glob("dataset-1_walk_*.bvh"))[:6] + sorted(
        folder.glob("dataset-1_run_*.bvh")
    )[:4]
    assert len(files) == 10, f"dataset 1 incomplete under {folder}"
    path = tmp_path_factory.mktemp("index") / "small.dmgidx"
    Database.build(files, progress=False).save(path)
    return path


@pytest.fixture(scope="session")
def db(small_index: Path) -> Database:
    """:func:`small_index` loaded (modules with their own ``db`` fixture override it)."""
    return Database.load(small_index)

