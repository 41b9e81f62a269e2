"""Foreign joint names in UsdSkel: Mixamo (``mixamorig:Hips``), 3ds Max Biped
(``Bip001 L Clavicle``) and Blender (``thigh.L``) names are not valid USD path elements.

The stage gets valid, unique, deterministic joint paths and keeps the original names in the
Skeleton's ``jointNames``; :func:`read_usd` gives them back. Blender imports the armature with
every bone under the path element names, and the README's rename snippet
(``tests/blender_check.py --restore-names``) gives the bones their original names back with
the animation still on them.
"""

from __future__ import annotations

import json
import subprocess
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from pxr import Sdf, Usd, UsdGeom, UsdSkel, UsdValidation

from dmg.io import read_bvh
from dmg.io.usd import joint_paths, read_usd, write_usd
from dmg.motion import rotations as rot
from dmg.motion.skeleton import Motion, Skeleton

HERE = Path(__file__).resolve().parent
BANDAI = "bandai-namco-1/data/dataset-1_run_normal_001.bvh"

# Bandai joint -> a foreign name: Mixamo namespaces, Biped spaces, Blender dots, a leading
# digit, and two names that make the same identifier ("thigh.L" and "thigh_L", on the two
# legs).
FOREIGN = {
    "joint_Root": "mixamorig:Root", "Hips": "mixamorig:Hips", "Spine": "mixamorig:Spine",
    "Chest": "mixamorig:Spine1", "Neck": "mixamorig:Neck", "Head": "mixamorig:Head",
    "Shoulder_L": "Bip001 L Clavicle", "UpperArm_L": "mixamorig:LeftArm",
    "LowerArm_L": "mixamorig:LeftForeArm", "Hand_L": "mixamorig:LeftHand",
    "Shoulder_R": "Bip001 R Clavicle", "UpperArm_R": "mixamorig:RightArm",
    "LowerArm_R": "mixamorig:RightForeArm", "Hand_R": "mixamorig:RightHand",
    "UpperLeg_L": "thigh.L", "LowerLeg_L": "shin.L", "Foot_L": "foot.L", "Toes_L": "1toe.L",
    "UpperLeg_R": "thigh_L", "LowerLeg_R": "shin.R", "Foot_R": "foot.R", "Toes_R": "1toe.R",
}


@pytest.fixture(scope="module")
def foreign(shared_data: Path) -> Motion:
    """A Bandai run, 12 frames, on a rig renamed to foreign names (same topology)."""
    m = read_bvh(shared_data / BANDAI).slice(0, 12)
    names = tuple(FOREIGN[n] for n in m.skeleton.names)
    return replace(m, skeleton=replace(m.skeleton, names=names))


def _skel(stage: Usd.Stage) -> UsdSkel.Skeleton:
    return next(UsdSkel.Skeleton(p) for p in stage.Traverse() if p.IsA(UsdSkel.Skeleton))


def test_joint_paths_are_valid_unique_and_deterministic(foreign: Motion):
    paths = joint_paths(foreign.skeleton)
    assert paths == joint_paths(foreign.skeleton)
    elements = [p.rsplit("/", 1)[-1] for p in paths]
    assert all(Sdf.Path.IsValidIdentifier(e) for e in elements), elements
    assert all(Sdf.Path.IsValidPathString(p) for p in paths)
    # Unique over the whole rig (Blender's bone names are), not only among siblings.
    assert len({e.lower() for e in elements}) == len(elements)
    by_name = dict(zip(foreign.skeleton.names, elements, strict=True))
    assert by_name["mixamorig:Hips"] == "mixamorig_Hips"
    assert by_name["Bip001 L Clavicle"] == "Bip001_L_Clavicle"
    assert by_name["1toe.L"] == "_1toe_L"
    # "thigh.L" comes first in joint order and keeps the plain identifier.
    assert by_name["thigh.L"] == "thigh_L" and by_name["thigh_L"] == "thigh_L_2"
    # Each path is its parent's path plus its own element.
    for j, p in enumerate(foreign.skeleton.parents):
        if p >= 0:
            assert paths[j] == f"{paths[p]}/{elements[j]}"


def test_hand_computed_rig_through_usdskel(tmp_path: Path):
    """Three joints with foreign names, one frame with the hips turned 90 degrees about +Z:
    UsdSkel's own skeleton query gives the world positions worked out by hand."""
    skel = Skeleton(
        names=("mixamorig:Hips", "thigh.L", "Bip001 L Calf"),
        parents=np.array([-1, 0, 1]),
        offsets=np.array([[0.0, 1.0, 0.0], [0.1, 0.0, 0.0], [0.0, -0.5, 0.0]]),
    )
    lrot = rot.identity((1, 3))
    lrot[0, 0] = rot.from_axis_angle(np.array([0.0, 0.0, 1.0]), np.array(np.pi / 2))
    motion = Motion(skel, lrot, np.array([[0.0, 1.0, 0.0]]), fps=30.0, name="tiny")
    # By hand: +X turns to +Y and -Y to +X under 90 degrees about Z.
    want = np.array([[0.0, 1.0, 0.0], [0.0, 1.1, 0.0], [0.5, 1.1, 0.0]])
    path = tmp_path / "tiny.usda"
    write_usd(path, motion, mesh=False)
    stage = Usd.Stage.Open(str(path))
    query = UsdSkel.Cache().GetSkelQuery(_skel(stage))
    assert [str(j) for j in query.GetJointOrder()] == [
        "mixamorig_Hips", "mixamorig_Hips/thigh_L", "mixamorig_Hips/thigh_L/Bip001_L_Calf"
    ]
    world = np.array(query.ComputeJointWorldTransforms(UsdGeom.XformCache(Usd.TimeCode(0))))
    np.testing.assert_allclose(world[:, 3, :3], want, atol=1e-6)
    assert list(_skel(stage).GetJointNamesAttr().Get()) == list(skel.names)
    back = read_usd(path)
    assert back.skeleton.names == skel.names
    np.testing.assert_allclose(back.global_positions()[0], want, atol=1e-6)


def test_foreign_rig_round_trip(foreign: Motion, tmp_path: Path):
    """The renamed rig: a valid stage (validators), UsdSkel's world transforms equal our FK,
    and read_usd restores names, rotations and positions."""
    path = tmp_path / "mixamo.usdc"
    write_usd(path, foreign)
    stage = Usd.Stage.Open(str(path))
    validators = UsdValidation.ValidationRegistry().GetOrLoadAllValidators()
    errors = [
        e.GetMessage() for e in UsdValidation.ValidationContext(validators).Validate(stage)
        if e.GetType() == UsdValidation.ValidationErrorType.Error
    ]
    assert errors == []
    query = UsdSkel.Cache().GetSkelQuery(_skel(stage))
    ok, why = query.GetTopology().Validate()
    assert ok, why
    g = foreign.global_positions()
    mpu = UsdGeom.GetStageMetersPerUnit(stage)  # the BVH rig's own centimetres
    assert mpu == pytest.approx(0.01)
    for f in (0, 5, 11):
        world = np.array(query.ComputeJointWorldTransforms(UsdGeom.XformCache(Usd.TimeCode(f))))
        np.testing.assert_allclose(world[:, 3, :3] * mpu, g[f], atol=1e-5)
    back = read_usd(path)
    assert back.skeleton.names == foreign.skeleton.names
    np.testing.assert_array_equal(back.skeleton.parents, foreign.skeleton.parents)
    np.testing.assert_allclose(back.global_positions(), g, atol=1e-5)
    d = np.abs(np.sum(back.local_rotations * foreign.local_rotations, axis=-1))
    assert d.min() > 1 - 1e-6


@pytest.mark.blender
def test_foreign_rig_in_blender(foreign: Motion, tmp_path: Path):
    """Blender imports the whole armature (every bone, animated), under the path element
    names; the README's rename gives the bones their original names, animation kept."""
    from test_blender import _blender_python

    py = _blender_python()
    path = tmp_path / "mixamo.usda"
    write_usd(path, foreign)
    out = tmp_path / "blender.json"
    frames = [0, 11]
    r = subprocess.run(
        [py, str(HERE / "blender_check.py"), str(path), str(out), *map(str, frames),
         "--restore-names"],
        capture_output=True, text=True, timeout=600,
    )
    assert r.returncode == 0, f"Blender check failed:\n{r.stdout[-2000:]}\n{r.stderr[-4000:]}"
    report = json.loads(out.read_text())
    assert report["import_result"] == ["FINISHED"]
    assert len(report["armatures"]) == 1, report["objects"]
    elements = [p.rsplit("/", 1)[-1] for p in joint_paths(foreign.skeleton)]
    assert sorted(report["imported_bones"]) == sorted(elements)
    names = list(foreign.skeleton.names)
    assert report["renamed"] == sum(e != n for e, n in zip(elements, names, strict=True))
    assert sorted(report["bones"]) == sorted(names)
    order = [report["pose_bone_order"].index(n) for n in names]
    g = foreign.global_positions()
    for f in frames:
        heads = np.array(report["heads"][str(f)])[order]
        want = g[f][:, [0, 2, 1]] * np.array([1.0, -1.0, 1.0])  # Y-up -> Blender's Z-up
        np.testing.assert_allclose(heads, want, atol=0.01)
