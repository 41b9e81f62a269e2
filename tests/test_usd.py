"""UsdSkel export/import checked through OpenUSD's own evaluation (UsdSkel.Cache), its
validators, and the round trip back into a Motion, on real Bandai and CMU clips."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from pxr import Gf, Usd, UsdGeom, UsdSkel, UsdValidation  # usd-core: a dependency, not optional

from dmg.io import MotionFormatError, load_motion, read_bvh, save_motion
from dmg.io import usd as dusd
from dmg.motion import rotations as rot
from dmg.motion.skeleton import Motion

BANDAI = "bandai-namco-1/data/dataset-1_walk_active_001.bvh"  # in the shared data folder
CMU_AMC = "cmu-asfamc/02/02_01.amc"

Z_UP = rot.from_axis_angle(np.array([1.0, 0.0, 0.0]), np.array(np.pi / 2))


@pytest.fixture(scope="module")
def bandai(shared_data: Path) -> Motion:
    return read_bvh(shared_data / BANDAI)


@pytest.fixture(scope="module")
def cmu(shared_data: Path) -> Motion:
    # 240 frames at 120 fps are plenty and keep the test quick.
    return load_motion(shared_data / CMU_AMC).slice(0, 240)


def _to_stage(p: np.ndarray, up: str, units: str) -> np.ndarray:
    """Our Y-up metres -> stage coordinates."""
    q = Z_UP if up == "Z" else rot.identity()
    return rot.rotate(q, p) * (100.0 if units == "cm" else 1.0)


def _skel_query(stage: Usd.Stage) -> UsdSkel.SkeletonQuery:
    cache = UsdSkel.Cache()
    root = UsdSkel.Root(stage.GetDefaultPrim())
    assert root, "defaultPrim must be the SkelRoot"
    cache.Populate(root, Usd.TraverseInstanceProxies())
    skels = [p for p in Usd.PrimRange(root.GetPrim()) if p.IsA(UsdSkel.Skeleton)]
    assert len(skels) == 1
    query = cache.GetSkelQuery(UsdSkel.Skeleton(skels[0]))
    assert query and query.GetAnimQuery(), "skeleton must have a bound animation"
    return query


def _usd_world_positions(stage: Usd.Stage, frames: list[int]) -> np.ndarray:
    """``(len(frames), J, 3)`` joint world positions evaluated by UsdSkel, stage units."""
    query = _skel_query(stage)
    out = []
    for f in frames:
        xf = UsdGeom.XformCache(Usd.TimeCode(f))
        m = np.array(query.ComputeJointWorldTransforms(xf))
        out.append(m[:, 3, :3])
    return np.array(out)


def _validation_errors(stage: Usd.Stage) -> list[str]:
    validators = UsdValidation.ValidationRegistry().GetOrLoadAllValidators()
    assert validators, "usd-core ships validators; none were loaded"
    errors = UsdValidation.ValidationContext(validators).Validate(stage)
    return [
        f"{e.GetValidator().GetMetadata().name if e.GetValidator() else '?'}: {e.GetMessage()}"
        for e in errors
        if e.GetType() in (UsdValidation.ValidationErrorType.Error,
                           UsdValidation.ValidationErrorType.Warn)
    ]


@pytest.mark.parametrize("fmt", ["usda", "usdc"])
@pytest.mark.parametrize("units", ["m", "cm"])
@pytest.mark.parametrize("up", ["Y", "Z"])
def test_bandai_stage_matches_fk(bandai: Motion, tmp_path: Path, up: str, units: str, fmt: str):
    path = tmp_path / f"walk.{fmt}"
    dusd.write_usd(path, bandai, up=up, units=units, keyframes=[0, 30, 60])
    stage = Usd.Stage.Open(str(path))

    assert UsdGeom.GetStageUpAxis(stage) == up
    assert UsdGeom.GetStageMetersPerUnit(stage) == pytest.approx(0.01 if units == "cm" else 1.0)
    assert stage.GetTimeCodesPerSecond() == pytest.approx(bandai.fps)
    assert stage.GetFramesPerSecond() == pytest.approx(bandai.fps)
    assert stage.GetStartTimeCode() == 0
    assert stage.GetEndTimeCode() == bandai.num_frames - 1

    query = _skel_query(stage)
    ok, why = query.GetTopology().Validate()
    assert ok, why
    joints = [str(j) for j in query.GetJointOrder()]
    assert joints[:3] == ["joint_Root", "joint_Root/Hips", "joint_Root/Hips/Spine"]
    anim = UsdSkel.Animation(query.GetAnimQuery().GetPrim())
    assert len(anim.GetTranslationsAttr().GetTimeSamples()) == bandai.num_frames
    assert len(anim.GetRotationsAttr().GetTimeSamples()) == bandai.num_frames

    frames = [0, 1, 37, 90, bandai.num_frames - 1]
    got = _usd_world_positions(stage, frames)
    want = _to_stage(bandai.global_positions()[frames], up, units)
    scale = 100.0 if units == "cm" else 1.0
    assert np.abs(got - want).max() / scale < 1e-4

    assert _validation_errors(stage) == []


def test_rest_and_bind_transforms(bandai: Motion, tmp_path: Path):
    path = tmp_path / "walk.usda"
    dusd.write_usd(path, bandai, up="Z", units="cm")
    stage = Usd.Stage.Open(str(path))
    query = _skel_query(stage)
    skel = query.GetSkeleton()
    bind = np.array(skel.GetBindTransformsAttr().Get())
    rest = np.array(skel.GetRestTransformsAttr().Get())
    # Bind transforms are the rest pose's world matrices: FK of the rest locals.
    assert np.allclose(bind[:, 3, :3], _to_stage(bandai.skeleton.rest_global_positions(), "Z",
                                                 "cm"), atol=1e-6)
    assert np.allclose(rest[:, 3, :3], _to_stage(bandai.skeleton.offsets, "Z", "cm"), atol=1e-6)
    rest_world = np.array(query.ComputeJointSkelTransforms(Usd.TimeCode.Default(), atRest=True))
    assert np.allclose(rest_world, bind, atol=1e-6)


def test_validators_catch_a_broken_binding(bandai: Motion, tmp_path: Path):
    """The validator check above is only meaningful if it can fail: drop SkelBindingAPI from
    the mesh while keeping its skel: properties and the validators must complain."""
    path = tmp_path / "walk.usda"
    dusd.write_usd(path, bandai.slice(0, 5))
    stage = Usd.Stage.Open(str(path))
    mesh = stage.GetDefaultPrim().GetChild("Bones")
    assert mesh.HasAPI(UsdSkel.BindingAPI)
    mesh.RemoveAPI(UsdSkel.BindingAPI)
    assert any("SkelBindingApi" in e for e in _validation_errors(stage))


def test_mesh_is_rigidly_bound_and_follows_the_bones(bandai: Motion, tmp_path: Path):
    path = tmp_path / "walk.usdc"
    dusd.write_usd(path, bandai, up="Z", units="cm")
    stage = Usd.Stage.Open(str(path))
    query = _skel_query(stage)
    mesh = UsdGeom.Mesh(stage.GetDefaultPrim().GetChild("Bones"))
    binding = UsdSkel.BindingAPI(mesh.GetPrim())
    idx = binding.GetJointIndicesPrimvar()
    wts = binding.GetJointWeightsPrimvar()
    assert idx.GetElementSize() == 1 and wts.GetElementSize() == 1
    assert idx.GetInterpolation() == UsdGeom.Tokens.vertex
    points = np.array(mesh.GetPointsAttr().Get(), dtype=np.float64)
    jidx = np.array(idx.Get())
    assert np.all(np.array(wts.Get()) == 1.0) and len(jidx) == len(points)
    assert np.array(binding.GetGeomBindTransformAttr().Get()) == pytest.approx(np.eye(4))

    # Faces are wound counter-clockwise seen from outside (USD rightHanded): each quad's
    # normal points away from its box's centre.
    counts = np.array(mesh.GetFaceVertexCountsAttr().Get())
    faces = np.array(mesh.GetFaceVertexIndicesAttr().Get()).reshape(-1, 4)
    assert np.all(counts == 4)
    quad = points[faces]
    normal = np.cross(quad[:, 1] - quad[:, 0], quad[:, 2] - quad[:, 0])
    box_centre = points.reshape(-1, 8, 3).mean(axis=1)[faces[:, 0] // 8]
    assert np.all(np.einsum("ij,ij->i", normal, quad.mean(axis=1) - box_centre) > 0)

    # Linear blend skinning with weight 1: the head of each box (its first four points,
    # around the bound joint in the bind pose) lands around that joint at every frame.
    bind = np.array(query.GetSkeleton().GetBindTransformsAttr().Get())
    inv_bind = np.linalg.inv(bind)
    f = 77
    world = np.array(query.ComputeJointWorldTransforms(UsdGeom.XformCache(Usd.TimeCode(f))))
    hom = np.concatenate([points, np.ones((len(points), 1))], axis=1)
    skinned = np.einsum("pi,pij->pj", hom, inv_bind[jidx] @ world[jidx])[:, :3]
    heads = skinned.reshape(-1, 8, 3)[:, :4].mean(axis=1)
    owner = jidx.reshape(-1, 8)[:, 0]
    want = _to_stage(bandai.global_positions()[f], "Z", "cm")[owner]
    assert np.abs(heads - want).max() < 1e-3  # cm


@pytest.mark.parametrize("fmt", ["usda", "usdc"])
@pytest.mark.parametrize("units", ["m", "cm"])
@pytest.mark.parametrize("up", ["Y", "Z"])
def test_bandai_round_trip(bandai: Motion, tmp_path: Path, up: str, units: str, fmt: str):
    path = tmp_path / f"walk.{fmt}"
    dusd.write_usd(path, bandai, up=up, units=units)
    back = load_motion(path)  # through the dispatcher in dmg.io
    assert back.skeleton.names == bandai.skeleton.names
    assert np.array_equal(back.skeleton.parents, bandai.skeleton.parents)
    assert back.skeleton.root == bandai.skeleton.root
    assert back.skeleton.rotation_orders == bandai.skeleton.rotation_orders
    assert back.num_frames == bandai.num_frames
    assert back.fps == pytest.approx(bandai.fps)
    assert back.name == bandai.name
    assert back.units.up == up and back.units.format == "usd"
    assert np.abs(back.global_positions() - bandai.global_positions()).max() < 1e-4
    assert np.allclose(back.skeleton.offsets, bandai.skeleton.offsets, atol=1e-5)


def test_usd_to_bvh_keeps_the_motion(bandai: Motion, tmp_path: Path):
    dusd.write_usd(tmp_path / "walk.usdc", bandai, up="Z", units="cm")
    back = dusd.read_usd(tmp_path / "walk.usdc")
    assert (back.units.up, back.units.metres_per_unit) == ("Z", 0.01)
    # The BVH writer converts back to what the source used: a Z-up file in centimetres.
    save_motion(tmp_path / "walk.bvh", back)
    again = read_bvh(tmp_path / "walk.bvh", up="Z")
    assert again.units.metres_per_unit == 0.01
    assert np.abs(again.global_positions() - bandai.global_positions()).max() < 1e-4


def test_round_trip_honours_the_skel_root_transform(bandai: Motion, tmp_path: Path):
    """A stage from elsewhere may place the SkelRoot with an xform; read_usd folds it in."""
    clip = bandai.slice(0, 20)
    path = tmp_path / "walk.usda"
    dusd.write_usd(path, clip, up="Z", units="cm")
    stage = Usd.Stage.Open(str(path))
    xf = UsdGeom.Xformable(stage.GetDefaultPrim())
    xf.AddTranslateOp().Set(Gf.Vec3d(100.0, 50.0, 0.0))  # stage Z-up cm: +1 m x, +0.5 m y
    xf.AddRotateZOp().Set(90.0)
    stage.GetRootLayer().Save()
    back = dusd.read_usd(path)
    yaw = rot.from_axis_angle(np.array([0.0, 1.0, 0.0]), np.array(np.pi / 2))  # Z-up +Z = Y-up +Y
    want = rot.rotate(yaw, clip.global_positions()) + np.array([1.0, 0.0, -0.5])
    assert np.abs(back.global_positions() - want).max() < 1e-4


def test_cmu_stage_matches_fk_and_round_trips(cmu: Motion, tmp_path: Path):
    for up, units in (("Y", "m"), ("Z", "cm")):
        path = tmp_path / f"cmu_{up}_{units}.usdc"
        dusd.write_usd(path, cmu, up=up, units=units)
        stage = Usd.Stage.Open(str(path))
        ok, why = _skel_query(stage).GetTopology().Validate()
        assert ok, why
        frames = [0, 60, 239]
        got = _usd_world_positions(stage, frames)
        want = _to_stage(cmu.global_positions()[frames], up, units)
        assert np.abs(got - want).max() / (100.0 if units == "cm" else 1.0) < 1e-4
        assert _validation_errors(stage) == []
        back = dusd.read_usd(path)
        assert back.skeleton.names == cmu.skeleton.names
        assert np.abs(back.global_positions() - cmu.global_positions()).max() < 1e-4


def test_export_bytes(bandai: Motion, tmp_path: Path):
    clip = bandai.slice(0, 30)
    crate = dusd.export_usd_bytes(clip, "usdc", up="Z")
    text = dusd.export_usd_bytes(clip, "usda", units="cm")
    assert crate.startswith(b"PXR-USDC")
    assert text.startswith(b"#usda 1.0")
    for data, suffix in ((crate, ".usdc"), (text, ".usda")):
        p = tmp_path / f"bytes{suffix}"
        p.write_bytes(data)
        assert np.abs(dusd.read_usd(p).global_positions() - clip.global_positions()).max() < 1e-4
    with pytest.raises(ValueError, match="fmt"):
        dusd.export_usd_bytes(clip, "fbx")


def test_keyframes_are_recorded(bandai: Motion, tmp_path: Path):
    path = tmp_path / "k.usda"
    dusd.write_usd(path, bandai, keyframes=[60, 0, 30, 30])
    assert dusd.read_keyframes(path) == [0, 30, 60]
    with pytest.raises(ValueError, match="keyframes"):
        dusd.write_usd(tmp_path / "bad.usda", bandai, keyframes=[bandai.num_frames])
    assert not (tmp_path / "bad.usda").exists()


def test_bad_options_and_paths(bandai: Motion, tmp_path: Path):
    with pytest.raises(ValueError, match="up"):
        dusd.write_usd(tmp_path / "a.usda", bandai, up="X")
    with pytest.raises(ValueError, match="units"):
        dusd.write_usd(tmp_path / "a.usda", bandai, units="in")
    with pytest.raises(ValueError, match="must end"):
        dusd.write_usd(tmp_path / "a.fbx", bandai)
    assert list(tmp_path.iterdir()) == []


def _leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


def test_interrupted_write_leaves_no_file(bandai: Motion, tmp_path: Path, monkeypatch):
    target = tmp_path / "out.usdc"
    # 1. A real failure after the data is written: the target name is taken by a folder,
    #    so the final rename fails. The folder survives and no temp file is left behind.
    target.mkdir()
    with pytest.raises(OSError):
        dusd.write_usd(target, bandai)
    assert target.is_dir() and _leftovers(tmp_path) == ["out.usdc"]
    target.rmdir()

    # 2. The export itself dies half-way (disk full, killed worker): it has written part of
    #    the temp file when it raises. An existing file keeps its old content.
    target.write_bytes(b"old")

    def dying_export(layer, tmp):
        Path(tmp).write_bytes(b"PXR-USDC partial")
        raise OSError("No space left on device")

    monkeypatch.setattr(dusd, "_export", dying_export)
    with pytest.raises(OSError, match="space"):
        dusd.write_usd(target, bandai)
    assert target.read_bytes() == b"old"
    assert _leftovers(tmp_path) == ["out.usdc"]


def test_invalid_motion_is_refused_before_writing(bandai: Motion, tmp_path: Path):
    lrot = bandai.local_rotations.copy()
    lrot[len(lrot) // 2, 3] = np.nan  # a corrupt frame half-way through
    broken = Motion(bandai.skeleton, lrot, bandai.root_positions, bandai.fps)
    with pytest.raises(ValueError, match="NaN"):
        dusd.write_usd(tmp_path / "x.usda", broken)
    assert _leftovers(tmp_path) == []


def test_read_errors(tmp_path: Path):
    with pytest.raises(MotionFormatError, match="no such file"):
        dusd.read_usd(tmp_path / "missing.usda")
    junk = tmp_path / "junk.usda"
    junk.write_text("this is not usd\n")
    with pytest.raises(MotionFormatError, match="not a readable USD"):
        dusd.read_usd(junk)
    empty = tmp_path / "empty.usda"
    stage = Usd.Stage.CreateNew(str(empty))
    UsdSkel.Skeleton.Define(stage, "/Root/Skel")  # no animation bound
    stage.Save()
    with pytest.raises(MotionFormatError, match="animationSource"):
        dusd.read_usd(empty)


def test_synthesized_inbetween_exports_a_valid_stage(synthesized_inbetween):  # type: ignore[no-untyped-def]
    # The product's path: keys -> dmg synth -> .usdc. UsdSkel must see exactly the motion the
    # same synthesis wrote to BVH, and the stage must pass OpenUSD's validators.
    usdc, bvh = synthesized_inbetween
    motion = read_bvh(bvh)
    assert motion.num_frames > 60
    stage = Usd.Stage.Open(str(usdc))
    assert stage.GetTimeCodesPerSecond() == pytest.approx(motion.fps)
    assert stage.GetEndTimeCode() == motion.num_frames - 1
    ok, why = _skel_query(stage).GetTopology().Validate()
    assert ok, why
    frames = [0, 15, 30, motion.num_frames // 2, motion.num_frames - 1]
    got = _usd_world_positions(stage, frames)
    # The keys came from a cm BVH: the stage is in the rig's own centimetres.
    assert UsdGeom.GetStageMetersPerUnit(stage) == pytest.approx(0.01)
    want = _to_stage(motion.global_positions()[frames], "Y", "cm")
    assert np.abs(got - want).max() < 1e-3
    assert _validation_errors(stage) == []
