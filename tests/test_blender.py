"""Round trip into a real DCC: Blender (``bpy`` as a module) imports our UsdSkel files.

Blender runs in a subprocess (``tests/blender_check.py``) so its global state and import
time stay out of this process. Blender's world is Z-up metres: a Y-up stage is rotated on
import and a centimetre stage is scaled by ``metersPerUnit``, so either way the expected bone
heads are our FK positions mapped ``(x, y, z) -> (x, -z, y)``. The importer does not set
the scene's frame rate (see README, "USD and Blender"); the check applies the workaround.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dmg.io import load_motion, read_bvh
from dmg.io.usd import read_usd, write_usd
from dmg.motion.skeleton import Motion

pytestmark = pytest.mark.blender

HERE = Path(__file__).resolve().parent
BANDAI = "bandai-namco-1/data/dataset-1_run_normal_001.bvh"  # in the shared data folder
CMU_AMC = "cmu-asfamc/02/02_05.amc"
VENV_PYTHON = Path("/work/venv/bin/python")


def _blender_python() -> str:
    """A Python that can ``import bpy``: this one, or the project venv's."""
    candidates = [sys.executable] + ([str(VENV_PYTHON)] if VENV_PYTHON.exists() else [])
    why = []
    for py in candidates:
        r = subprocess.run([py, "-c", "import bpy"], capture_output=True, text=True, timeout=120)
        if r.returncode == 0:
            return py
        why.append(f"{py}: {(r.stderr.strip().splitlines() or ['?'])[-1]}")
    pytest.skip("bpy (Blender as a Python module) is not importable: " + "; ".join(why))


@pytest.fixture(scope="module")
def blender_python() -> str:
    return _blender_python()


@pytest.fixture(scope="module")
def bandai_run(shared_data: Path) -> Path:
    return shared_data / BANDAI


def _run_blender(
    py: str, usd: Path, frames: list[int], tmp_path: Path, *extra: str
) -> dict:
    out = tmp_path / "blender.json"
    r = subprocess.run(
        [py, str(HERE / "blender_check.py"), str(usd), str(out), *map(str, frames), *extra],
        capture_output=True, text=True, timeout=600,
    )
    assert r.returncode == 0, f"Blender check failed:\n{r.stdout[-2000:]}\n{r.stderr[-4000:]}"
    return json.loads(out.read_text())


def _check(report: dict, motion: Motion, frames: list[int]) -> float:
    names = list(motion.skeleton.names)
    assert report["import_result"] == ["FINISHED"]
    assert len(report["armatures"]) == 1, report["objects"]
    assert sorted(report["bones"]) == sorted(names)
    assert any(o.startswith("MESH:") for o in report["objects"]), "the bone mesh is missing"
    assert report["frame_start"] == 0 and report["frame_end"] == motion.num_frames - 1
    # Blender's importer ignores the stage's rate and keeps its default 24 fps (5.0); a
    # Blender that reads it is fine too. The README's workaround sets the right rate.
    assert report["fps_imported"] in (24.0, pytest.approx(motion.fps))
    assert report["fps"] == pytest.approx(motion.fps)
    order = [report["pose_bone_order"].index(n) for n in names]
    g = motion.global_positions()
    worst = 0.0
    for f in frames:
        heads = np.array(report["heads"][str(f)])[order]
        want = g[f][:, [0, 2, 1]] * np.array([1.0, -1.0, 1.0])  # Y-up -> Blender's Z-up
        worst = max(worst, float(np.abs(heads - want).max()))
    return worst


@pytest.mark.parametrize(("up", "units", "fmt"), [("Y", "m", "usda"), ("Z", "cm", "usdc")])
def test_bandai_in_blender(blender_python: str, bandai_run: Path, tmp_path: Path, up: str,
                           units: str, fmt: str):
    motion = read_bvh(bandai_run)
    path = tmp_path / f"run.{fmt}"
    write_usd(path, motion, up=up, units=units)
    frames = [0, 1, motion.num_frames // 3, motion.num_frames // 2, motion.num_frames - 1]
    report = _run_blender(blender_python, path, frames, tmp_path)
    assert _check(report, motion, frames) < 0.01  # 1 cm


def test_cmu_in_blender(blender_python: str, shared_data: Path, tmp_path: Path):
    motion = load_motion(shared_data / CMU_AMC).slice(0, 300)
    path = tmp_path / "cmu.usdc"
    write_usd(path, motion, up="Z", units="m")
    frames = [0, 100, 299]
    report = _run_blender(blender_python, path, frames, tmp_path)
    assert _check(report, motion, frames) < 0.01


def test_synthesized_inbetween_in_blender(blender_python: str, tmp_path: Path,
                                         synthesized_inbetween):  # type: ignore[no-untyped-def]
    usdc, bvh = synthesized_inbetween
    motion = read_bvh(bvh)
    frames = [0, 17, 30, motion.num_frames // 2, motion.num_frames - 1]
    report = _run_blender(blender_python, usdc, frames, tmp_path)
    assert _check(report, motion, frames) < 0.01  # 1 cm


def test_blender_sees_the_motion_move(blender_python: str, bandai_run: Path, tmp_path: Path):
    """Guards the position check against a Blender that ignores the animation: between two
    frames of a run the bones must move by much more than the 1 cm tolerance."""
    motion = read_bvh(bandai_run).slice(0, 40)
    path = tmp_path / "run.usdc"
    write_usd(path, motion)
    report = _run_blender(blender_python, path, [0, 39], tmp_path)
    moved = np.abs(np.array(report["heads"]["39"]) - np.array(report["heads"]["0"])).max()
    assert moved > 0.5


def test_blender_export_reads_back(blender_python: str, bandai_run: Path, tmp_path: Path):
    """dmg -> USD -> Blender -> Blender's own USD export -> read_usd: a stage authored by
    another tool (a rotated SkelRoot under an extra Xform, Blender's bone rest orientations,
    Z-up) must come back as the same motion."""
    motion = read_bvh(bandai_run)
    src, back = tmp_path / "run.usdc", tmp_path / "from_blender.usda"
    write_usd(src, motion, up="Y", units="cm")
    report = _run_blender(blender_python, src, [0], tmp_path, f"--export={back}")
    assert report["export_result"] == ["FINISHED"]
    again = read_usd(back)
    assert again.num_frames == motion.num_frames
    order = [again.skeleton.names.index(n) for n in motion.skeleton.names]
    err = np.abs(again.global_positions()[:, order] - motion.global_positions()).max()
    assert err < 1e-4
