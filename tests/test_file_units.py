"""Lengths and up axis in files stay the rig's own: a centimetre, Z-up rig read from a file is
metres Y-up inside ``dmg`` and comes back out in centimetres, Z-up, from the BVH and USD
writers and from ``dmg synth --keys-from``, without being told again.

The rig is built in the test: a Bandai clip written as a cm Z-up BVH.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from pxr import Usd, UsdGeom, UsdSkel

from dmg.io import read_bvh, write_bvh
from dmg.io.usd import read_usd, write_usd
from dmg.motion.skeleton import Motion

WALK = "bandai-namco-1/data/dataset-1_walk_tired_001.bvh"


def _y_to_z(p: np.ndarray) -> np.ndarray:
    """Our Y-up positions in a Z-up world: ``(x, y, z) -> (x, -z, y)``."""
    return np.stack([p[..., 0], -p[..., 2], p[..., 1]], axis=-1)


@pytest.fixture(scope="module")
def walk(shared_data: Path) -> Motion:
    return read_bvh(shared_data / WALK).slice(0, 90)


@pytest.fixture(scope="module")
def zup_cm(walk: Motion, tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("zup") / "walk_zup_cm.bvh"
    write_bvh(path, walk, up="Z", metres_per_unit=0.01)
    return path


def _offset_lines(path: Path) -> np.ndarray:
    lines = path.read_text().splitlines()
    rows = [ln.split()[1:] for ln in lines if ln.strip().startswith("OFFSET")]
    return np.array(rows, dtype=np.float64)


def test_cm_zup_bvh_is_read_as_metres_y_up(walk: Motion, zup_cm: Path):
    m = read_bvh(zup_cm, up="Z")
    assert (m.units.metres_per_unit, m.units.up) == (0.01, "Z")
    np.testing.assert_allclose(m.global_positions(), walk.global_positions(), atol=1e-5)
    # The file itself is centimetres, Z-up: the Hips offset (metres, Y-up, inside) is
    # x 100 and (x, y, z) -> (x, -z, y) in the text.
    hips = walk.skeleton.index("Hips")
    np.testing.assert_allclose(
        _offset_lines(zup_cm)[hips], _y_to_z(walk.skeleton.offsets[hips]) * 100, atol=1e-5
    )


def test_bvh_writer_keeps_the_rig_convention(zup_cm: Path, tmp_path: Path):
    """Read and written back with no options: the same file (cm, Z-up)."""
    m = read_bvh(zup_cm, up="Z")
    again = tmp_path / "again.bvh"
    write_bvh(again, m)
    np.testing.assert_allclose(_offset_lines(again), _offset_lines(zup_cm), atol=1e-5)
    m2 = read_bvh(again, up="Z")
    assert (m2.units.metres_per_unit, m2.units.up) == (0.01, "Z")
    np.testing.assert_allclose(m2.global_positions(), m.global_positions(), atol=1e-5)


def test_usd_writer_keeps_the_rig_convention(walk: Motion, zup_cm: Path, tmp_path: Path):
    """No options: a cm, Z-up stage whose UsdSkel world positions are the FK mapped to
    Z-up centimetres; read back and written as BVH, it is cm Z-up again."""
    m = read_bvh(zup_cm, up="Z")
    path = tmp_path / "walk.usda"
    write_usd(path, m)
    stage = Usd.Stage.Open(str(path))
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z
    assert UsdGeom.GetStageMetersPerUnit(stage) == pytest.approx(0.01)
    skel = next(UsdSkel.Skeleton(p) for p in stage.Traverse() if p.IsA(UsdSkel.Skeleton))
    query = UsdSkel.Cache().GetSkelQuery(skel)
    g = walk.global_positions()
    for f in (0, 45, 89):
        world = np.array(query.ComputeJointWorldTransforms(UsdGeom.XformCache(Usd.TimeCode(f))))
        np.testing.assert_allclose(world[:, 3, :3], _y_to_z(g[f]) * 100, atol=1e-3)
    back = read_usd(path)
    assert (back.units.metres_per_unit, back.units.up) == (pytest.approx(0.01), "Z")
    bvh = tmp_path / "back.bvh"
    write_bvh(bvh, back)
    np.testing.assert_allclose(_offset_lines(bvh), _offset_lines(zup_cm), atol=1e-3)
    # Synthesized motion with no source stays metres, Y-up.
    plain = Motion(m.skeleton, m.local_rotations, m.root_positions, m.fps, name="plain")
    write_usd(tmp_path / "plain.usda", plain)
    s2 = Usd.Stage.Open(str(tmp_path / "plain.usda"))
    assert UsdGeom.GetStageUpAxis(s2) == UsdGeom.Tokens.y
    assert UsdGeom.GetStageMetersPerUnit(s2) == pytest.approx(1.0)


def test_synth_from_a_cm_zup_clip_writes_cm_zup(
    small_index: Path, zup_cm: Path, walk: Motion, tmp_path: Path
):
    """``dmg synth --keys-from`` a cm Z-up clip: the output BVH is cm, Z-up, and its keys are
    the clip's poses (within 1 mm once read back as the Z-up cm file it is)."""
    out = tmp_path / "out.bvh"
    r = subprocess.run(
        [sys.executable, "-m", "dmg.cli", "synth", "--index", str(small_index),
         "--keys-from", str(zup_cm), "--keys-up", "Z", "--every", "1", "--iterations", "4",
         "-o", str(out)],
        capture_output=True, text=True, timeout=600,
    )
    assert r.returncode == 0, r.stderr
    got = read_bvh(out, up="Z")
    assert got.units.metres_per_unit == 0.01
    np.testing.assert_allclose(_offset_lines(out)[1:], _offset_lines(zup_cm)[1:], atol=1e-4)
    g, want = got.global_positions(), walk.global_positions()
    step = round(walk.fps)
    for f in range(0, walk.num_frames, step):
        assert np.abs(g[f] - want[f]).max() < 1e-3, f
