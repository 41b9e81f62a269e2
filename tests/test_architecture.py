"""The layering of ARCHITECTURE.md holds, and the distribution installs only its own names."""

from __future__ import annotations

import subprocess
import sys
from importlib.metadata import distribution
from pathlib import Path

import dmg

REPO = Path(__file__).resolve().parents[1]


def test_import_contracts_are_kept() -> None:
    # The same command CI runs; it reads the contracts from pyproject.toml.
    res = subprocess.run(
        [str(Path(sys.executable).with_name("lint-imports")), "--no-cache"],
        cwd=REPO, capture_output=True, text=True, timeout=300,
    )
    assert res.returncode == 0, res.stdout[-4000:] + res.stderr[-2000:]
    assert "3 kept, 0 broken" in res.stdout


def test_distribution_installs_only_dmg_prefixed_packages() -> None:
    # `pip install` must not put generic top-level names such as `server` or `clients`
    # into site-packages, where they would shadow or be shadowed by another project's.
    top = set(distribution("dmg").read_text("top_level.txt").split())  # type: ignore[union-attr]
    assert top == {"dmg", "dmg_server", "dmg_clients"}


def test_curated_api_resolves_every_name() -> None:
    for name in dmg.__all__:
        assert getattr(dmg, name) is not None, name
    assert dmg.Database.__module__.startswith("dmg.index")
    assert dmg.synthesize.__module__ == "dmg.synthesis.stream"
