"""UsdSkel export and import.

Stage layout written by :func:`write_usd`::

    /<Name>            SkelRoot (defaultPrim)
      Skeleton         Skeleton + SkelBindingAPI, skel:animationSource -> Animation
        Animation      SkelAnimation: translations float3[], rotations quatf[] (one time
                       sample per frame), scales half3[] (constant, so a default value)
      Bones            Mesh + SkelBindingAPI: one tapered box per bone, rigidly bound

Conversions happen only here, at the edge: ``dmg`` is Y-up metres with w-first quaternions;
the stage may be Z-up and/or centimetres. Z-up is our Y-up world rotated +90 degrees about X,
``(x, y, z) -> (x, -z, y)``. It is applied as a change of basis ``C`` to every joint
(``q' = C q C^-1``, ``t' = C t``), so world transforms become ``C G C^-1``: positions map by
``C`` and the rest pose keeps identity joint orientations, which is what DCCs expect of a
Z-up rig. ``Vt.QuatfArray.FromNumpy`` wants x-y-z-w rows; we convert from w-first here.

:func:`read_usd` reads the first Skeleton with a bound animation back into a
:class:`~dmg.motion.skeleton.Motion`, honouring ``upAxis``, ``metersPerUnit`` and the skeleton
prim's world transform.
"""

from __future__ import annotations

import json
import logging
import os
import tempfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from dmg.io.atomic import atomic_path
from dmg.io.errors import MotionFormatError
from dmg.motion import rotations as rot
from dmg.motion.skeleton import Motion, Skeleton, SourceUnits

log = logging.getLogger(__name__)

__all__ = ["export_usd_bytes", "read_usd", "write_usd"]

USD_SUFFIXES = (".usd", ".usda", ".usdc")
_UNITS = {"m": 1.0, "cm": 0.01}
# Our Y-up world -> Z-up: +90 degrees about X, (x, y, z) -> (x, -z, y).
_Y_TO_Z = rot.from_axis_angle(np.array([1.0, 0.0, 0.0]), np.array(np.pi / 2))
_USER = "userProperties:dmg:"


def _pxr():
    # Imported lazily, the one function-local import here: usd-core's pxr takes 0.2-0.4 s to
    # load and most uses of dmg (index builds, BVH, the server) never touch USD.
    from pxr import Gf, Sdf, Usd, UsdGeom, UsdSkel, Vt

    return Gf, Sdf, Usd, UsdGeom, UsdSkel, Vt


def _prim_name(name: str) -> str:
    """A valid USD prim identifier from a clip or joint name (``dataset-1_walk`` ->
    ``dataset_1_walk``, ``mixamorig:Hips`` -> ``mixamorig_Hips``, ``thigh.L`` -> ``thigh_L``).

    ASCII letters, digits and ``_`` only: OpenUSD accepts UTF-8 identifiers, DCC importers
    (Blender) do not all do.
    """
    out = "".join(c if c.isascii() and (c.isalnum() or c == "_") else "_" for c in name)
    out = out or "_"
    return out if not out[0].isdigit() else f"_{out}"


def joint_paths(skeleton: Skeleton) -> list[str]:
    """UsdSkel joint paths in topological order, e.g. ``joint_Root/Hips/Spine``.

    Each path element is the joint's name made a valid identifier (:func:`_prim_name`), and
    unique over the whole skeleton, not only among siblings: Blender names its bones after
    the last path element and an armature's bone names must be unique, so ``thigh.L`` and
    ``thigh_L`` in one rig become ``thigh_L`` and ``thigh_L_2`` (the first in joint order
    keeps the plain name; the same skeleton always gets the same paths). The original names
    go to the Skeleton's ``jointNames`` and come back from :func:`read_usd`.
    """
    taken: set[str] = set()
    elements: list[str] = []
    for name in skeleton.names:
        base = _prim_name(name)
        elem, n = base, 1
        while elem.lower() in taken:  # case-insensitively: some file systems and DCCs fold
            n += 1
            elem = f"{base}_{n}"
        taken.add(elem.lower())
        elements.append(elem)
    paths: list[str] = []
    for j, p in enumerate(skeleton.parents):
        paths.append(elements[j] if p < 0 else f"{paths[p]}/{elements[j]}")
    return paths


def _to_matrices(lrot: NDArray[np.floating], lpos: NDArray[np.floating]) -> NDArray[np.float64]:
    """``[..., 4, 4]`` USD matrices (row vectors: rotation transposed, translation in row 3)."""
    m = np.zeros((*lrot.shape[:-1], 4, 4))
    m[..., :3, :3] = np.swapaxes(rot.to_matrix(np.asarray(lrot, dtype=np.float64)), -1, -2)
    m[..., 3, :3] = lpos
    m[..., 3, 3] = 1.0
    return m


def _from_matrices(
    m: NDArray[np.float64],
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Rotation ``[..., 4]`` (w-first), translation ``[..., 3]``, scale ``[..., 3]`` of USD
    matrices ``[..., 4, 4]`` (scale and shear are taken out by normalizing the rows)."""
    lin = np.swapaxes(m[..., :3, :3], -1, -2)  # column-vector convention
    scale = np.linalg.norm(lin, axis=-2)
    q = rot.from_matrix(lin / np.maximum(scale[..., None, :], 1e-12))
    return q, np.array(m[..., 3, :3]), scale


def _basis(up: str) -> NDArray[np.float64]:
    """Quaternion of the change of basis from our Y-up world to the stage's ``up`` axis."""
    if up == "Y":
        return rot.identity()
    if up == "Z":
        return _Y_TO_Z
    raise ValueError(f"up must be 'Y' or 'Z', got {up!r}")


def _stage_convention(motion: Motion, up: str | None, units: str | None) -> tuple[str, float]:
    """``(up axis, metersPerUnit)`` of the stage written for ``motion``.

    Unset (``None``) they are the rig's own, from ``motion.units``: its up axis, and its
    length unit when it came from a BVH or USD file (a cm BVH rig gives a cm stage). Other
    sources (ASF's 0.45 inch, synthesized motion) give metres.
    """
    up = (up or motion.units.up or "Y").upper()
    _basis(up)
    if units is None:
        mpu = float(motion.units.metres_per_unit)
        if motion.units.format in ("bvh", "usd") and np.isfinite(mpu) and mpu > 0:
            return up, mpu
        return up, 1.0
    if units not in _UNITS:
        raise ValueError(f"units must be one of {sorted(_UNITS)}, got {units!r}")
    return up, _UNITS[units]


# --------------------------------------------------------------------------------------------
# Bone mesh


# A tapered box around a bone along +d with side axes u, v (right-handed u, v, d):
# vertices 0-3 around the head, 4-7 around the tail; faces wound counter-clockwise seen from
# outside (USD's default rightHanded orientation). Checked by tests/test_usd.py.
_BOX_CORNERS = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], dtype=np.float64)
_BOX_FACES = np.array(
    [[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7]],
    dtype=np.int32,
)


def _bone_segments(
    skeleton: Skeleton,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.int32]]:
    """Rest-pose bone segments: heads ``(B, 3)``, tails ``(B, 3)`` metres, and the joint each
    bone is rigidly bound to ``(B,)``.

    A bone goes from each joint to each child (bound to the joint), from a joint to its End
    Site, and for leaves without one (Bandai's End Sites are zero length) a short stub along
    the parent bone. Bones at or above the motion root are skipped: they would be a static
    stick from the floor origin to the hips.
    """
    gpos = skeleton.rest_global_positions()
    parents = skeleton.parents
    above_root = np.zeros(skeleton.num_joints, dtype=bool)
    j = skeleton.root
    while j >= 0:
        above_root[j] = True
        j = parents[j]
    heads, tails, owner = [], [], []
    for j in range(1, skeleton.num_joints):
        p = parents[j]
        if not above_root[j] and np.linalg.norm(skeleton.offsets[j]) > 1e-6:
            heads.append(gpos[p])
            tails.append(gpos[j])
            owner.append(p)
    ends = skeleton.end_sites
    assert ends is not None
    for j in range(skeleton.num_joints):
        if above_root[j] or skeleton.children(j):
            continue
        end = ends[j]
        if np.all(np.isfinite(end)) and np.linalg.norm(end) > 1e-6:
            tail = gpos[j] + end
        else:
            p = parents[j]
            d = gpos[j] - gpos[p] if p >= 0 else np.array([0.0, 0.1, 0.0])
            length = np.linalg.norm(d)
            tail = gpos[j] + d / max(length, 1e-9) * float(np.clip(0.5 * length, 0.05, 0.15))
        heads.append(gpos[j])
        tails.append(tail)
        owner.append(j)
    return np.array(heads).reshape(-1, 3), np.array(tails).reshape(-1, 3), np.array(
        owner, dtype=np.int32
    )


def bone_mesh(
    skeleton: Skeleton,
) -> tuple[NDArray[np.float64], NDArray[np.int32], NDArray[np.int32]]:
    """A tapered box per bone in the rest pose: points ``(8B, 3)`` metres Y-up, face vertex
    indices ``(6B*4,)`` (all quads) and the joint index of each point ``(8B,)``."""
    heads, tails, owner = _bone_segments(skeleton)
    axis = tails - heads
    length = np.linalg.norm(axis, axis=-1, keepdims=True)
    d = axis / np.maximum(length, 1e-9)
    # Side axis: anything not parallel to the bone; X for vertical bones, Y otherwise.
    ref = np.where(np.abs(d[:, 1:2]) > 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    u = np.cross(ref, d)
    u /= np.linalg.norm(u, axis=-1, keepdims=True)
    v = np.cross(d, u)
    width = np.clip(0.12 * length, 0.012, 0.04)  # half-width at the head, metres
    taper = np.array([1.0, 0.55])
    ends = np.stack([heads, tails], axis=1)  # (B, 2, 3)
    pts = (
        ends[:, :, None, :]
        + (width[:, None, None, :] * taper[None, :, None, None])
        * (
            _BOX_CORNERS[None, None, :, 0:1] * u[:, None, None, :]
            + _BOX_CORNERS[None, None, :, 1:2] * v[:, None, None, :]
        )
    ).reshape(-1, 3)
    faces = (_BOX_FACES[None] + 8 * np.arange(len(heads))[:, None, None]).reshape(-1)
    return pts, faces.astype(np.int32), np.repeat(owner, 8).astype(np.int32)


# --------------------------------------------------------------------------------------------
# Export


def _build_stage(
    motion: Motion,
    *,
    up: str | None = None,
    units: str | None = None,
    mesh: bool = True,
    keyframes: Sequence[int] | None = None,
):
    """An in-memory stage holding ``motion`` as UsdSkel."""
    Gf, Sdf, Usd, UsdGeom, UsdSkel, Vt = _pxr()
    up, mpu = _stage_convention(motion, up, units)
    skel_def = motion.skeleton
    n_frames, n_joints = motion.num_frames, skel_def.num_joints
    lrot = np.asarray(motion.local_rotations, dtype=np.float64)
    lpos = motion.local_positions().astype(np.float64)
    if n_frames == 0:
        raise ValueError("cannot export a motion with no frames")
    if not (np.all(np.isfinite(lrot)) and np.all(np.isfinite(lpos))):
        raise ValueError("motion contains NaN or Inf rotations or positions")

    c = _basis(up)
    scale = 1.0 / mpu
    # Change of basis on every joint: world transforms become C G C^-1 (see module doc).
    s_rot = rot.abs_w(rot.normalize(rot.mul(rot.mul(c, lrot), rot.conj(c))))
    s_pos = rot.rotate(c, lpos) * scale
    rest_lpos = rot.rotate(c, skel_def.offsets) * scale
    rest_gpos = rot.rotate(c, skel_def.rest_global_positions()) * scale
    ident = rot.identity((n_joints,))

    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z if up == "Z" else UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, mpu)
    stage.SetTimeCodesPerSecond(float(motion.fps))
    stage.SetFramesPerSecond(float(motion.fps))
    stage.SetStartTimeCode(0)
    stage.SetEndTimeCode(n_frames - 1)

    root = UsdSkel.Root.Define(stage, Sdf.Path("/" + _prim_name(motion.name or "Motion")))
    stage.SetDefaultPrim(root.GetPrim())
    root_prim = root.GetPrim()
    root_prim.SetCustomDataByKey("dmg:name", motion.name)
    root_prim.SetCustomDataByKey("dmg:source", motion.source)
    root_prim.SetCustomDataByKey("dmg:labels", json.dumps(motion.labels, sort_keys=True))

    paths = joint_paths(skel_def)
    skel = UsdSkel.Skeleton.Define(stage, root.GetPath().AppendChild("Skeleton"))
    skel.CreateJointsAttr(Vt.TokenArray(paths))
    skel.CreateJointNamesAttr(Vt.TokenArray(list(skel_def.names)))
    skel.CreateBindTransformsAttr(Vt.Matrix4dArray.FromNumpy(_to_matrices(ident, rest_gpos)))
    skel.CreateRestTransformsAttr(Vt.Matrix4dArray.FromNumpy(_to_matrices(ident, rest_lpos)))
    sprim = skel.GetPrim()
    # What a BVH writer needs to reproduce the source file, kept as user properties.
    sprim.CreateAttribute(_USER + "motionRoot", Sdf.ValueTypeNames.Int, custom=True).Set(
        int(skel_def.root)
    )
    if skel_def.rotation_orders is not None:
        sprim.CreateAttribute(
            _USER + "rotationOrders", Sdf.ValueTypeNames.StringArray, custom=True
        ).Set(Vt.StringArray(list(skel_def.rotation_orders)))
    ends = np.asarray(skel_def.end_sites)
    has_end = np.all(np.isfinite(ends), axis=-1)
    if np.any(has_end):
        sprim.CreateAttribute(
            _USER + "endSiteJoints", Sdf.ValueTypeNames.IntArray, custom=True
        ).Set(Vt.IntArray([int(j) for j in np.flatnonzero(has_end)]))
        sprim.CreateAttribute(
            _USER + "endSiteOffsets", Sdf.ValueTypeNames.Float3Array, custom=True
        ).Set(Vt.Vec3fArray.FromNumpy(
            (rot.rotate(c, ends[has_end]) * scale).astype(np.float32)
        ))

    anim = UsdSkel.Animation.Define(stage, skel.GetPath().AppendChild("Animation"))
    anim.CreateJointsAttr(Vt.TokenArray(paths))
    t_attr = anim.CreateTranslationsAttr()
    r_attr = anim.CreateRotationsAttr()
    # Scales never change: one default value rather than a sample per frame.
    anim.CreateScalesAttr(Vt.Vec3hArray.FromNumpy(np.ones((n_joints, 3), dtype=np.float16)))
    xyzw = np.ascontiguousarray(s_rot[..., [1, 2, 3, 0]], dtype=np.float32)
    s_pos32 = np.ascontiguousarray(s_pos, dtype=np.float32)
    for f in range(n_frames):  # USD's API takes one time sample per call
        t_attr.Set(Vt.Vec3fArray.FromNumpy(s_pos32[f]), Usd.TimeCode(f))
        r_attr.Set(Vt.QuatfArray.FromNumpy(xyzw[f]), Usd.TimeCode(f))
    if keyframes is not None:
        keys = sorted({int(k) for k in keyframes})
        if any(not 0 <= k < n_frames for k in keys):
            raise ValueError(f"keyframes must be frame indices in [0, {n_frames}), got {keys}")
        anim.GetPrim().CreateAttribute(
            _USER + "keyframes", Sdf.ValueTypeNames.IntArray, custom=True
        ).Set(Vt.IntArray(keys))

    binding = UsdSkel.BindingAPI.Apply(sprim)
    binding.CreateAnimationSourceRel().SetTargets([anim.GetPath()])

    if mesh:
        pts, faces, owner = bone_mesh(skel_def)
        pts = rot.rotate(c, pts) * scale
        geo = UsdGeom.Mesh.Define(stage, root.GetPath().AppendChild("Bones"))
        geo.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(pts.astype(np.float32)))
        geo.CreateFaceVertexCountsAttr(Vt.IntArray([4] * (len(faces) // 4)))
        geo.CreateFaceVertexIndicesAttr(Vt.IntArray(faces.tolist()))
        geo.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
        geo.CreateExtentAttr(
            Vt.Vec3fArray.FromNumpy(np.stack([pts.min(0), pts.max(0)]).astype(np.float32))
        )
        geo.CreateDisplayColorPrimvar(UsdGeom.Tokens.constant).Set(
            Vt.Vec3fArray([Gf.Vec3f(0.55, 0.62, 0.72)])
        )
        mbind = UsdSkel.BindingAPI.Apply(geo.GetPrim())
        mbind.CreateSkeletonRel().SetTargets([skel.GetPath()])
        mbind.CreateJointIndicesPrimvar(False, 1).Set(Vt.IntArray(owner.tolist()))
        mbind.CreateJointWeightsPrimvar(False, 1).Set(Vt.FloatArray([1.0] * len(owner)))
        mbind.CreateGeomBindTransformAttr(Gf.Matrix4d(1.0))
    return stage


def write_usd(
    path: str | os.PathLike[str],
    motion: Motion,
    *,
    up: str | None = None,
    units: str | None = None,
    mesh: bool = True,
    keyframes: Sequence[int] | None = None,
) -> None:
    """Write ``motion`` as UsdSkel to ``path`` (``.usda`` text, ``.usdc``/``.usd`` crate),
    atomically.

    up: ``"Y"`` or ``"Z"`` stage up axis. units: ``"m"`` or ``"cm"`` (``metersPerUnit``).
    Unset, both are the rig's own (``motion.units``: a cm Z-up BVH rig gives a cm Z-up
    stage; synthesized motion without a source, metres Y-up).
    mesh: add a rigidly skinned box-per-bone mesh so any viewer shows the motion.
    keyframes: frame indices to record on the animation (``userProperties:dmg:keyframes``).
    """
    path = Path(path)
    if path.suffix.lower() not in USD_SUFFIXES:
        raise ValueError(f"USD path must end in one of {USD_SUFFIXES}, got {path.name!r}")
    stage = _build_stage(motion, up=up, units=units, mesh=mesh, keyframes=keyframes)
    with atomic_path(path) as tmp:
        _export(stage.GetRootLayer(), tmp)
    log.debug("wrote %s: %d frames, %d joints", path, motion.num_frames, motion.skeleton.num_joints)


def _export(layer, tmp: Path) -> None:
    # The temp sibling keeps the target's suffix, so USD picks the same file format.
    if not layer.Export(str(tmp)):
        raise OSError(f"USD failed to export the stage to {tmp}")


def export_usd_bytes(motion: Motion, fmt: str = "usdc", **opts: object) -> bytes:
    """The bytes of a ``.usdc`` or ``.usda`` file holding ``motion`` (options as
    :func:`write_usd`), for streaming over the wire."""
    if fmt not in ("usdc", "usda"):
        raise ValueError(f"fmt must be 'usdc' or 'usda', got {fmt!r}")
    stage = _build_stage(motion, **opts)  # type: ignore[arg-type]
    with tempfile.TemporaryDirectory(prefix="dmg-usd-") as d:
        tmp = Path(d) / f"motion.{fmt}"
        _export(stage.GetRootLayer(), tmp)
        return tmp.read_bytes()


# --------------------------------------------------------------------------------------------
# Import


def _sample_times(anim_query, stage) -> NDArray[np.float64]:
    times = np.array(anim_query.GetJointTransformTimeSamples(), dtype=np.float64)
    if len(times) < 2:
        # A static pose (or a single sample): one frame at the first authored/default time.
        return times[:1] if len(times) else np.array([np.nan])
    step = float(np.median(np.diff(times)))
    # Uniform samples are read as they are; anything else is resampled at the median step.
    return times[0] + step * np.arange(int(round((times[-1] - times[0]) / step)) + 1)


def read_usd(path: str | os.PathLike[str], skeleton_path: str | None = None) -> Motion:
    """Read the first Skeleton with a bound SkelAnimation (or the one at ``skeleton_path``)
    into a :class:`Motion` in ``dmg`` conventions (metres, Y-up, w-first).

    The motion root is the first joint (topological order) whose translation is animated;
    every other joint's translation is taken from the first frame as its rest offset.
    """
    Gf, Sdf, Usd, UsdGeom, UsdSkel, Vt = _pxr()
    path = Path(path)
    if not path.is_file():
        raise MotionFormatError(path, 0, "no such file")
    try:
        stage = Usd.Stage.Open(str(path))
    except Exception as e:  # pxr raises Tf.ErrorException for unreadable layers
        raise MotionFormatError(path, 0, f"not a readable USD file: {e}") from None
    if stage is None:
        raise MotionFormatError(path, 0, "not a readable USD file")

    cache = UsdSkel.Cache()
    query = None
    candidates = (
        [stage.GetPrimAtPath(skeleton_path)] if skeleton_path else stage.Traverse()
    )
    for prim in candidates:
        if not prim or not prim.IsA(UsdSkel.Skeleton):
            continue
        q = cache.GetSkelQuery(UsdSkel.Skeleton(prim))
        if q and q.GetAnimQuery():
            query = q
            break
    if query is None:
        raise MotionFormatError(path, 0, "no Skeleton with a bound SkelAnimation "
                                "(skel:animationSource) in the stage")
    skel = query.GetSkeleton()
    sprim = skel.GetPrim()
    topo = query.GetTopology()
    ok, why = topo.Validate()
    if not ok:
        raise MotionFormatError(path, 0, f"invalid skeleton topology at {sprim.GetPath()}: {why}")
    parents = np.array(topo.GetParentIndices(), dtype=np.int32)
    if len(parents) == 0 or parents[0] != -1 or np.any(parents[1:] < 0):
        raise MotionFormatError(
            path, 0, f"skeleton {sprim.GetPath()} must have a single root joint first; "
            f"parents are {parents.tolist()}"
        )
    joints = [str(t) for t in query.GetJointOrder()]
    names_attr = skel.GetJointNamesAttr().Get()
    names = (
        tuple(str(n) for n in names_attr)
        if names_attr is not None and len(names_attr) == len(joints)
        else tuple(Sdf.Path(j).name for j in joints)
    )

    times = _sample_times(query.GetAnimQuery(), stage)
    codes = [Usd.TimeCode.Default() if np.isnan(t) else Usd.TimeCode(float(t)) for t in times]
    local = np.stack([np.array(query.ComputeJointLocalTransforms(t)) for t in codes])
    # Fold the skeleton prim's world transform (SkelRoot/Xform ancestors) into the joints:
    # a uniform scale (Blender writes cm rigs as a 0.01-scaled SkelRoot) scales every joint
    # translation, the rigid rest goes into joint 0.
    world = np.array(UsdGeom.Xformable(sprim).ComputeLocalToWorldTransform(codes[0]))
    w_scale = 1.0
    if not np.allclose(world, np.eye(4)):
        row_norms = np.linalg.norm(world[:3, :3], axis=1)
        w_scale = float(np.mean(row_norms))
        if not np.allclose(row_norms, w_scale, rtol=1e-4):
            log.warning("%s: non-uniform scale %s above the skeleton read as %.4g",
                        path, row_norms, w_scale)
        rigid = world.copy()
        rigid[:3, :3] /= w_scale
        local[:, :, 3, :3] *= w_scale
        local[:, 0] = local[:, 0] @ rigid
    s_rot, s_pos, s_scale = _from_matrices(local)
    if not np.allclose(s_scale, 1.0, atol=1e-3):
        # A uniform scale on the root (e.g. a SkelRoot scaled for units) becomes a unit change.
        log.warning("%s: joint scales ignored (range %.4g..%.4g)", path,
                    s_scale.min(), s_scale.max())

    up = str(UsdGeom.GetStageUpAxis(stage)).upper()
    mpu = float(UsdGeom.GetStageMetersPerUnit(stage))
    c = _basis(up if up in ("Y", "Z") else "Y")
    lrot = rot.abs_w(rot.normalize(rot.mul(rot.mul(rot.conj(c), s_rot), c)))
    lpos = rot.rotate(rot.conj(c), s_pos) * mpu

    motion_root = _motion_root(lpos, sprim)
    offsets = lpos[0].copy()
    moving = np.ptp(lpos, axis=0).max(axis=-1) > 1e-5
    moving[motion_root] = False
    if np.any(moving):
        log.warning("%s: animated translations of %s are dropped (only %s is translated)",
                    path, [names[j] for j in np.flatnonzero(moving)], names[motion_root])
    rest = np.array(query.ComputeJointLocalTransforms(Usd.TimeCode.Default(), atRest=True))
    if rest.shape == (len(names), 4, 4):
        offsets[motion_root] = rot.rotate(rot.conj(c), rest[motion_root, 3, :3]) * (
            mpu * w_scale
        )

    ends = np.full((len(names), 3), np.nan)
    ej = sprim.GetAttribute(_USER + "endSiteJoints").Get()
    eo = sprim.GetAttribute(_USER + "endSiteOffsets").Get()
    if ej is not None and eo is not None and len(ej) == len(eo):
        ends[np.array(ej, dtype=int)] = rot.rotate(rot.conj(c), np.array(eo, dtype=np.float64))
        ends *= mpu
    orders = sprim.GetAttribute(_USER + "rotationOrders").Get()
    skeleton = Skeleton(
        names=names,
        parents=parents,
        offsets=offsets,
        root=motion_root,
        end_sites=ends,
        rotation_orders=tuple(orders) if orders is not None and len(orders) == len(names)
        else None,
    )
    fps = float(stage.GetTimeCodesPerSecond())
    if len(times) > 1:
        fps /= float(times[1] - times[0])
    root_prim = sprim.GetParent()
    while root_prim and not root_prim.IsA(UsdSkel.Root) and not root_prim.IsPseudoRoot():
        root_prim = root_prim.GetParent()
    data = dict(root_prim.GetCustomDataByKey("dmg") or {}) if root_prim else {}
    try:
        labels = json.loads(data.get("labels", "{}"))
    except ValueError:
        labels = {}
    return Motion(
        skeleton=skeleton,
        local_rotations=lrot.astype(np.float32),
        root_positions=lpos[:, motion_root].astype(np.float32),
        fps=fps,
        name=str(data.get("name") or path.stem),
        labels={str(k): str(v) for k, v in labels.items()},
        source=str(path),
        units=SourceUnits(metres_per_unit=mpu, angles="rad", up=up, format="usd"),
    )


def _motion_root(lpos: NDArray[np.float64], sprim) -> int:
    """Our files say which joint is the motion root; otherwise the first translated joint."""
    attr = sprim.GetAttribute(_USER + "motionRoot")
    if attr and attr.Get() is not None and 0 <= int(attr.Get()) < lpos.shape[1]:
        return int(attr.Get())
    moving = np.flatnonzero(np.ptp(lpos, axis=0).max(axis=-1) > 1e-5)
    return int(moving[0]) if len(moving) else 0


def read_keyframes(path: str | os.PathLike[str]) -> list[int]:
    """Keyframe frame indices recorded by :func:`write_usd` (empty if none)."""
    _, _, Usd, _, UsdSkel, _ = _pxr()
    stage = Usd.Stage.Open(str(path))
    for prim in stage.Traverse():
        if prim.IsA(UsdSkel.Animation):
            v = prim.GetAttribute(_USER + "keyframes").Get()
            if v is not None:
                return [int(k) for k in v]
    return []
