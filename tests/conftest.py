"""Shared pytest fixtures."""

from __future__ import annotations

import os
from pathlib import Path

import pytest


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
def synthesized_inbetween(shared_data: Path, tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    """An in-between synthesized as a user would: ``dmg index build`` over a few dataset-1
    walks, then ``dmg synth --keys-from`` a held-out walk every 1 s, once to ``.usdc`` and
    once (same seed, so the same frames) to ``.bvh``. Returns ``(usdc, bvh)`` paths."""
    import subprocess
    import sys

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
