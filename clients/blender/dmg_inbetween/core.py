"""The add-on's core, without any UI: armature <-> wire conversion, the request, the stream
and the writes into the action. The operator (``__init__.py``) and the tests call this.

Conventions. The wire is metres, Y-up, quaternions w-first, each joint's local rotation
relative to its parent with every joint's rest frame aligned to the world axes (BVH style:
identity rotations are the rest pose, offsets are rest positions). A Blender armature has a
rest rotation per bone (``bone.matrix_local``) and poses each bone relative to it
(``pose_bone.matrix_basis``), Z-up, in scene units times the object's scale. For bone ``j``
with rest rotation ``R_j`` (armature space), the object's rotation ``M`` and the change of
basis ``C`` (Blender Z-up -> wire Y-up), ``A_j = C M R_j`` maps one to the other::

    wire local rotation  q_j = A_j  B_j  A_j^-1        (B_j: the bone's basis rotation)
    basis rotation       B_j = A_j^-1 q_j A_j

(derivation: the bone's armature-space delta from rest is ``G_j R_j^-1``, and between a
parent and its child it reduces to ``R_j B_j R_j^-1``). Offsets are rest-head differences
mapped by ``C M`` and scaled to metres; the motion root's position is its posed head in its
parent's frame. Bones are assumed to inherit rotation and to carry no constraints.

Everything here runs on Blender's main thread except :meth:`InbetweenJob._read`, the
background thread that only reads the gRPC stream into a queue.
"""

from __future__ import annotations

import collections
import hashlib
import json
import logging
import queue
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import bpy
import grpc
import numpy as np
from grpc_health.v1 import health_pb2, health_pb2_grpc
from mathutils import Quaternion

from ._vendor import dmg_pb2 as pb
from ._vendor import dmg_pb2_grpc as pb_grpc

log = logging.getLogger(__name__)

SERVICE_NAME = "dmg.v1.DmgService"
MAX_MESSAGE_BYTES = 64 * 1024 * 1024
FIELD_METADATA_KEY = "dmg-field"
# Blender Z-up -> wire Y-up: -90 degrees about X, (x, y, z) -> (x, z, -y).
C_ZUP_TO_YUP = np.array([np.sqrt(0.5), -np.sqrt(0.5), 0.0, 0.0])
ACTION_FINGERPRINTS = "dmg_inbetween_pairs"  # action custom property: last run's pairs
# A pair is shown as bad when the server says so (not connected) or its time warp is this far
# from 1 (the search accepts 1/1.45 .. 1.45 when connected, up to 2 in the last pass).
WARP_BAD = 1.45


class AddonError(RuntimeError):
    """An error the user caused or can fix; shown in the status bar and reports as is."""


# --------------------------------------------------------------------------------------------
# Quaternions, w-first, broadcasting over leading axes


def qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a b`` of ``(..., 4)`` w-first quaternions."""
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], axis=-1)


def qconj(q: np.ndarray) -> np.ndarray:
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def qrotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Vectors ``v (..., 3)`` rotated by unit quaternions ``q (..., 4)``."""
    qv = np.concatenate([np.zeros(v.shape[:-1] + (1,)), v], axis=-1)
    return qmul(qmul(q, qv), qconj(q))[..., 1:]


def qslerp(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Slerp between ``(..., 4)`` quaternions, ``t (...)`` in [0, 1], shortest arc."""
    dot = np.sum(a * b, axis=-1, keepdims=True)
    b = np.where(dot < 0.0, -b, b)
    dot = np.clip(np.abs(dot), -1.0, 1.0)
    theta = np.arccos(dot)
    s = np.sin(theta)
    t = t[..., None]
    small = s < 1e-6
    wa = np.where(small, 1.0 - t, np.sin((1.0 - t) * theta) / np.where(small, 1.0, s))
    wb = np.where(small, t, np.sin(t * theta) / np.where(small, 1.0, s))
    out = wa * a + wb * b
    return out / np.linalg.norm(out, axis=-1, keepdims=True)


# --------------------------------------------------------------------------------------------
# The armature as a wire skeleton


@dataclass
class Rig:
    """An armature's joints in wire order and the maps between its bones and the wire.

    ``names``/``parents`` (J,) in topological order; ``root`` the motion root (the bone whose
    location is animated); ``a`` (J, 4) the per-bone map ``A_j = C M R_j``; ``rest_rot`` (J, 4)
    the bones' rest rotations ``R_j`` (armature space); ``heads`` (J, 3) rest heads (armature
    units); ``offsets_m`` (J, 3) wire rest offsets (metres, Y-up); ``unit_m`` metres per
    armature unit (object scale x scene unit scale); ``obj_rot`` (4,) and ``obj_loc_m`` (3,)
    the object's world rotation and location (metres, Y-up)."""

    obj_name: str
    names: list[str]
    parents: np.ndarray
    root: int
    rotation_modes: list[str]
    rest_rot: np.ndarray
    heads: np.ndarray
    a: np.ndarray
    offsets_m: np.ndarray
    unit_m: float
    obj_rot: np.ndarray
    obj_loc_m: np.ndarray

    @property
    def num_joints(self) -> int:
        return len(self.names)

    def skeleton_proto(self) -> pb.Skeleton:
        return pb.Skeleton(
            joint_names=self.names,
            parent_indices=[int(p) for p in self.parents],
            rest_offsets=self.offsets_m.ravel().tolist(),
            root_joint_index=self.root,
            up_axis=pb.UP_AXIS_Y,
            metres_per_unit=1.0,
        )


def _topological_bones(arm: bpy.types.Armature) -> list[bpy.types.Bone]:
    """Bones parents-first: depth-first from the top bones, children in the armature's own
    order (a BVH import keeps the file's joint order this way)."""
    index = {b.name: i for i, b in enumerate(arm.bones)}
    out: list[bpy.types.Bone] = []
    stack = sorted((b for b in arm.bones if b.parent is None), key=lambda b: -index[b.name])
    while stack:
        b = stack.pop()
        out.append(b)
        stack.extend(sorted(b.children, key=lambda c: -index[c.name]))
    return out


def _object_transform(obj: bpy.types.Object) -> tuple[np.ndarray, float, np.ndarray]:
    """The object's world rotation (4,), uniform scale and location (3,), Blender axes."""
    loc, rot, scale = obj.matrix_world.decompose()
    s = np.array(scale, dtype=np.float64)
    if np.ptp(s) > 1e-6 * max(1.0, float(np.abs(s).max())):
        raise AddonError(f"{obj.name}: the armature's scale must be uniform, got "
                         f"{tuple(round(float(x), 6) for x in s)} (apply the scale first)")
    if s[0] <= 0:
        raise AddonError(f"{obj.name}: the armature's scale must be positive")
    return np.array(rot, dtype=np.float64), float(s[0]), np.array(loc, dtype=np.float64)


def rig_from_armature(obj: bpy.types.Object, root: int | None = None) -> Rig:
    """The armature ``obj`` as wire joints. ``root``: motion-root joint index (default: the
    first bone, parents first, whose location is keyed with changing values; else joint 0)."""
    if obj is None or obj.type != "ARMATURE":
        raise AddonError("select an armature (the active object is "
                         f"{'nothing' if obj is None else obj.type.lower()})")
    bones = _topological_bones(obj.data)
    if not bones:
        raise AddonError(f"{obj.name}: the armature has no bones")
    names = [b.name for b in bones]
    index = {n: i for i, n in enumerate(names)}
    parents = np.array([index[b.parent.name] if b.parent else -1 for b in bones], np.int32)
    if (parents[1:] < 0).any():
        extra = [names[i] for i in np.flatnonzero(parents < 0) if i > 0]
        raise AddonError(f"{obj.name}: the armature must have one top bone, it has "
                         f"{1 + len(extra)} ({', '.join([names[0], *extra][:5])})")
    rest_rot = np.array([b.matrix_local.to_quaternion() for b in bones], np.float64)
    heads = np.array([b.head_local for b in bones], np.float64)
    obj_rot, obj_scale, obj_loc = _object_transform(obj)
    unit_m = obj_scale * float(bpy.context.scene.unit_settings.scale_length or 1.0)
    cm = qmul(C_ZUP_TO_YUP, obj_rot)
    a = qmul(cm[None], rest_rot)
    d = heads.copy()
    d[1:] -= heads[parents[1:]]
    offsets = qrotate(np.broadcast_to(cm, (len(bones), 4)), d) * unit_m
    obj_loc_m = qrotate(C_ZUP_TO_YUP, obj_loc) * float(
        bpy.context.scene.unit_settings.scale_length or 1.0)
    offsets[0] += obj_loc_m
    modes = [obj.pose.bones[n].rotation_mode for n in names]
    if root is None:
        root = _animated_root(obj, names)
    return Rig(obj.name, names, parents, int(root), modes, rest_rot, heads, a, offsets,
               unit_m, obj_rot, obj_loc_m)


def _animated_root(obj: bpy.types.Object, names: Sequence[str]) -> int:
    curves = fcurve_map(obj)
    for j, n in enumerate(names):
        for i in range(3):
            fc = curves.get((bone_path(n, "location"), i))
            if fc is None or len(fc.keyframe_points) < 2:
                continue
            co = np.empty(2 * len(fc.keyframe_points), np.float32)
            fc.keyframe_points.foreach_get("co", co)
            if np.ptp(co[1::2]) > 1e-6:
                return j
    return 0


# --------------------------------------------------------------------------------------------
# Actions and F-curves (Blender 4.2-4.3 action.fcurves; 4.4+ slotted actions)


def bone_path(name: str, prop: str) -> str:
    return f'pose.bones["{bpy.utils.escape_identifier(name)}"].{prop}'


def _channelbag(obj: bpy.types.Object, create: bool = False) -> Any:
    ad = obj.animation_data
    action = ad.action if ad is not None else None
    if action is None:
        raise AddonError(f"{obj.name}: the armature has no action; key some poses first")
    if not hasattr(ad, "action_slot"):  # Blender before 4.4: the action holds the curves
        return action
    from bpy_extras import anim_utils  # Blender's own helper module (not project code)

    slot = ad.action_slot
    if slot is None:
        raise AddonError(f"{obj.name}: the action has no slot for this armature")
    if create:
        return anim_utils.action_ensure_channelbag_for_slot(action, slot)
    bag = anim_utils.action_get_channelbag_for_slot(action, slot)
    if bag is None:
        raise AddonError(f"{obj.name}: the action has no animation for this armature")
    return bag


def fcurve_map(obj: bpy.types.Object) -> dict[tuple[str, int], bpy.types.FCurve]:
    """The armature's F-curves by ``(data_path, array_index)``."""
    return {(fc.data_path, fc.array_index): fc for fc in _channelbag(obj).fcurves}


def _enum_value(struct: Any, prop: str, item: str) -> int:
    return int(struct.bl_rna.properties[prop].enum_items[item].value)


GENERATED = _enum_value(bpy.types.Keyframe, "type", "GENERATED")


def _rotation_channels(mode: str) -> tuple[str, int]:
    if mode == "QUATERNION":
        return "rotation_quaternion", 4
    if mode == "AXIS_ANGLE":
        return "rotation_axis_angle", 4
    return "rotation_euler", 3


def key_frames(obj: bpy.types.Object, rig: Rig, selected_only: bool = False) -> list[float]:
    """The animator's keyed frames on the rig's bones, sorted: every frame with a keyframe
    that is not GENERATED (ours) on a rotation or location channel; with ``selected_only``,
    only selected keyframes count."""
    frames: set[float] = set()
    for (path, _), fc in fcurve_map(obj).items():
        if not path.startswith("pose.bones[") or not path.endswith(
            ("rotation_quaternion", "rotation_euler", "rotation_axis_angle", "location")
        ):
            continue
        n = len(fc.keyframe_points)
        if n == 0:
            continue
        co = np.empty(2 * n, np.float32)
        types = np.empty(n, np.int32)
        sel = np.empty(n, bool)
        fc.keyframe_points.foreach_get("co", co)
        fc.keyframe_points.foreach_get("type", types)
        fc.keyframe_points.foreach_get("select_control_point", sel)
        keep = types != GENERATED
        if selected_only:
            keep &= sel
        frames.update(float(f) for f in co[0::2][keep])
    return sorted(frames)


def _channel_values(obj: bpy.types.Object, curves: dict, name: str, prop: str, n: int,
                    frames: Sequence[float]) -> np.ndarray:
    """``(len(frames), n)`` values of a bone property at ``frames``: its F-curves where keyed
    (exact at keys), else the pose bone's current value."""
    current = np.array(getattr(obj.pose.bones[name], prop), np.float64)
    out = np.repeat(current[None], len(frames), axis=0)
    for i in range(n):
        fc = curves.get((bone_path(name, prop), i))
        if fc is not None:
            out[:, i] = [fc.evaluate(f) for f in frames]
    return out


def basis_rotations(obj: bpy.types.Object, rig: Rig, frames: Sequence[float]) -> np.ndarray:
    """``(F, J, 4)`` bones' basis rotations (w-first quaternions) at ``frames``."""
    curves = fcurve_map(obj)
    out = np.empty((len(frames), rig.num_joints, 4))
    for j, name in enumerate(rig.names):
        mode = rig.rotation_modes[j]
        prop, n = _rotation_channels(mode)
        vals = _channel_values(obj, curves, name, prop, n, frames)
        if mode == "QUATERNION":
            out[:, j] = vals / np.linalg.norm(vals, axis=-1, keepdims=True)
        elif mode == "AXIS_ANGLE":
            out[:, j] = [Quaternion(v[1:], v[0]) for v in vals]
        else:
            out[:, j] = euler_to_quaternions(vals, mode)
    return out


def euler_to_quaternions(angles: np.ndarray, order: str) -> np.ndarray:
    """Euler angles ``(..., 3)`` radians in Blender's ``order`` (``"ZXY"``: X applied last,
    i.e. R = R_Y R_X R_Z) as unit quaternions ``(..., 4)``, in float64 (``mathutils`` works
    in float32, about 1e-6 off for large angles)."""
    out = np.zeros(angles.shape[:-1] + (4,))
    out[..., 0] = 1.0
    for axis in order:  # the first letter is applied first
        a = "XYZ".index(axis)
        half = angles[..., a] / 2
        q = np.zeros_like(out)
        q[..., 0] = np.cos(half)
        q[..., 1 + a] = np.sin(half)
        out = qmul(q, out)
    return out


def root_locations(obj: bpy.types.Object, rig: Rig, frames: Sequence[float]) -> np.ndarray:
    """``(F, 3)`` the motion root bone's basis location at ``frames`` (armature units)."""
    return _channel_values(obj, fcurve_map(obj), rig.names[rig.root], "location", 3, frames)


def wire_pose(rig: Rig, basis: np.ndarray, root_loc: np.ndarray) -> tuple[np.ndarray,
                                                                            np.ndarray]:
    """Basis rotations ``(F, J, 4)`` and root locations ``(F, 3)`` as wire local rotations
    ``(F, J, 4)`` and root positions ``(F, 3)`` (metres, Y-up, in the root's parent frame)."""
    a = rig.a[None]
    lrot = qmul(qmul(a, basis), qconj(a))
    r = rig.root
    local = rig.heads[r] + qrotate(np.broadcast_to(rig.rest_rot[r], root_loc.shape[:-1] + (4,)),
                                   root_loc)
    if rig.parents[r] >= 0:
        local = local - rig.heads[rig.parents[r]]
    cm = qmul(C_ZUP_TO_YUP, rig.obj_rot)
    pos = qrotate(np.broadcast_to(cm, local.shape[:-1] + (4,)), local) * rig.unit_m
    if rig.parents[r] < 0:
        pos = pos + rig.obj_loc_m
    return lrot, pos


def basis_pose(rig: Rig, lrot: np.ndarray, root_pos: np.ndarray) -> tuple[np.ndarray,
                                                                          np.ndarray]:
    """The inverse of :func:`wire_pose`: wire rotations ``(F, J, 4)`` and root positions
    ``(F, 3)`` metres as basis rotations ``(F, J, 4)`` and root locations ``(F, 3)``."""
    a = rig.a[None]
    basis = qmul(qmul(qconj(a), lrot), a)
    r = rig.root
    pos = root_pos - (rig.obj_loc_m if rig.parents[r] < 0 else 0.0)
    cm_inv = qconj(qmul(C_ZUP_TO_YUP, rig.obj_rot))
    local = qrotate(np.broadcast_to(cm_inv, pos.shape[:-1] + (4,)), pos) / rig.unit_m
    if rig.parents[r] >= 0:
        local = local + rig.heads[rig.parents[r]]
    loc = qrotate(np.broadcast_to(qconj(rig.rest_rot[r]), local.shape[:-1] + (4,)),
                  local - rig.heads[r])
    return basis, loc


# --------------------------------------------------------------------------------------------
# The request


@dataclass
class Settings:
    """What the panel (or a script) sets: server, search options, keys, security."""

    server: str = "localhost:50051"
    k: int = 16
    b: int = 4
    max_iterations: int = 12
    seed: int = 0
    labels: dict[str, list[str]] = field(default_factory=dict)
    selected_only: bool = False
    ca_file: str = ""
    token: str = ""
    timeout_s: float = 300.0


@dataclass
class Plan:
    """One in-between: the rig, the keys (scene frames), the request and, per pair, a
    fingerprint of everything that decides its frames."""

    rig: Rig
    frames: list[float]
    scene_fps: float
    request: pb.SynthesizeRequest
    key_rotations: np.ndarray  # (K, J, 4) wire
    key_positions: np.ndarray  # (K, 3) metres
    fingerprints: list[str]

    @property
    def pair_count(self) -> int:
        return len(self.frames) - 1


def scene_fps(scene: bpy.types.Scene) -> float:
    return float(scene.render.fps) / float(scene.render.fps_base)


def options_proto(s: Settings) -> pb.SynthesisOptions:
    opts = pb.SynthesisOptions(k=s.k, b=s.b, max_iterations=s.max_iterations, seed=s.seed)
    for key in sorted(s.labels):
        if s.labels[key]:
            opts.labels[key].values.extend(sorted(s.labels[key]))
    return opts


def plan(obj: bpy.types.Object, settings: Settings, scene: bpy.types.Scene | None = None,
         rig: Rig | None = None) -> Plan:
    """The request for the active armature's keys; raises :class:`AddonError` when there is
    nothing to in-between."""
    scene = scene or bpy.context.scene
    rig = rig or rig_from_armature(obj)
    frames = key_frames(obj, rig, settings.selected_only)
    if len(frames) < 2:
        what = "selected keyframes" if settings.selected_only else "keyed frames"
        raise AddonError(f"{obj.name}: in-betweening needs at least 2 {what}, found "
                         f"{len(frames)}")
    fps = scene_fps(scene)
    basis = basis_rotations(obj, rig, frames)
    lrot, pos = wire_pose(rig, basis, root_locations(obj, rig, frames))
    lrot32 = lrot.astype(np.float32)
    req = pb.SynthesizeRequest(options=options_proto(settings))
    req.options.fps = fps  # frames come back at the scene's rate, keys on frames
    req.pose_skeleton.CopyFrom(rig.skeleton_proto())
    for f, q, p in zip(frames, lrot32, pos, strict=True):
        key = req.keyframes.add()
        key.time_s = (f - frames[0]) / fps
        key.explicit_pose.root_position.extend(p.tolist())
        key.explicit_pose.local_rotations.extend(q.ravel().tolist())
    common = req.options.SerializeToString(deterministic=True) + \
        req.pose_skeleton.SerializeToString(deterministic=True) + repr(fps).encode()
    prints = []
    for i in range(len(frames) - 1):
        h = hashlib.sha256(common)
        for key in (req.keyframes[i], req.keyframes[i + 1]):
            h.update(key.explicit_pose.SerializeToString(deterministic=True))
        h.update(repr(frames[i + 1] - frames[i]).encode())
        prints.append(h.hexdigest()[:32])
    return Plan(rig, frames, fps, req, lrot32.astype(np.float64), pos, prints)


# --------------------------------------------------------------------------------------------
# Connection


def channel(settings: Settings) -> grpc.Channel:
    options = [("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
               ("grpc.max_receive_message_length", MAX_MESSAGE_BYTES)]
    if settings.ca_file:
        try:
            with open(bpy.path.abspath(settings.ca_file), "rb") as fh:
                ca = fh.read()
        except OSError as e:
            raise AddonError(f"CA file {settings.ca_file}: {e.strerror}") from None
        return grpc.secure_channel(settings.server, grpc.ssl_channel_credentials(ca), options)
    return grpc.insecure_channel(settings.server, options)


def metadata(settings: Settings) -> list[tuple[str, str]]:
    return [("authorization", f"Bearer {settings.token}")] if settings.token else []


def rpc_message(err: grpc.RpcError) -> str:
    """A failed call in one line: status, the server's message and the field it names."""
    code = err.code() if hasattr(err, "code") else None
    details = (err.details() if hasattr(err, "details") else "") or ""
    fld = ""
    for key, value in (err.trailing_metadata() if hasattr(err, "trailing_metadata") else None
                       ) or ():
        if key == FIELD_METADATA_KEY:
            fld = str(value)
    if code == grpc.StatusCode.UNAVAILABLE and ("connect" in details.lower()
                                                or "unavailable" in details.lower()):
        return f"server unreachable ({details})"
    name = code.name if code is not None else "ERROR"
    return f"{name}: {details}" + (f" [{fld}]" if fld and fld not in details else "")


def health(settings: Settings, timeout_s: float = 1.0) -> str:
    """The server's health for the service: ``SERVING``, ``NOT_SERVING``, ...,
    ``UNREACHABLE`` (nothing answers, or TLS fails), or the status of a refusal
    (``UNAUTHENTICATED``, ``PERMISSION_DENIED``)."""
    try:
        with channel(settings) as ch:
            r = health_pb2_grpc.HealthStub(ch).Check(
                health_pb2.HealthCheckRequest(service=SERVICE_NAME), timeout=timeout_s,
                metadata=metadata(settings))
        return str(health_pb2.HealthCheckResponse.ServingStatus.Name(r.status))
    except grpc.RpcError as e:
        code = e.code() if hasattr(e, "code") else None
        if code in (grpc.StatusCode.UNAUTHENTICATED, grpc.StatusCode.PERMISSION_DENIED):
            return str(code.name)
        return "UNREACHABLE"
    except (AddonError, ValueError):
        return "UNREACHABLE"


def describe(settings: Settings, timeout_s: float = 10.0) -> pb.DescribeDatabaseResponse:
    try:
        with channel(settings) as ch:
            return pb_grpc.DmgServiceStub(ch).DescribeDatabase(
                pb.DescribeDatabaseRequest(omit_clips=True), timeout=timeout_s,
                metadata=metadata(settings))
    except grpc.RpcError as e:
        raise AddonError(rpc_message(e)) from None


# --------------------------------------------------------------------------------------------
# Writing frames


def _frames_between(plan_: Plan, i: int) -> np.ndarray:
    """Scene frames strictly between keys ``i`` and ``i + 1`` (integers)."""
    a, b = plan_.frames[i], plan_.frames[i + 1]
    return np.arange(np.floor(a) + 1, np.ceil(b), dtype=np.float64)


def pair_frames_on_scene(plan_: Plan, pair: pb.PairResult, header_fps: float
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A pair's streamed frames at the scene frames strictly between its keys: ``(frames
    (N,), local rotations (N, J, 4), root positions (N, 3))``. Same rate: the streamed frames
    one to one; another rate: slerp/lerp between streamed frames (the pair's start key, which
    the previous pair holds, taken from the request)."""
    i = pair.pair_index
    j = plan_.rig.num_joints
    lrot = np.asarray(pair.local_rotations, np.float64).reshape(-1, j, 4)
    pos = np.asarray(pair.root_positions, np.float64).reshape(-1, 3)
    if i > 0:  # prepend the start key, so stream frame start_frame - 1 is row 0
        lrot = np.concatenate([plan_.key_rotations[i][None], lrot])
        pos = np.concatenate([plan_.key_positions[i][None], pos])
        first = pair.start_frame - 1
    else:
        first = pair.start_frame
    frames = _frames_between(plan_, i)
    # Stream index of each scene frame (the stream's frame 0 is the first key).
    u = (frames - plan_.frames[0]) * header_fps / plan_.scene_fps - first
    if abs(header_fps - plan_.scene_fps) <= 1e-4 * header_fps:
        idx = np.clip(np.rint(u).astype(np.int64), 0, len(lrot) - 1)
        return frames, lrot[idx], pos[idx]
    u = np.clip(u, 0.0, len(lrot) - 1.0)
    lo = np.floor(u).astype(np.int64)
    hi = np.minimum(lo + 1, len(lrot) - 1)
    t = u - lo
    rot = qslerp(lrot[lo], lrot[hi], np.broadcast_to(t[:, None], (len(t), j)))
    return frames, rot, pos[lo] + (pos[hi] - pos[lo]) * t[:, None]


# Blender's Euler orders: (i, j, k) axes and parity (BLI_math_rotation's rotOrders).
_EULER_ORDERS = {"XYZ": ((0, 1, 2), False), "XZY": ((0, 2, 1), True),
                 "YXZ": ((1, 0, 2), True), "YZX": ((1, 2, 0), False),
                 "ZXY": ((2, 0, 1), False), "ZYX": ((2, 1, 0), True)}


def _euler_pair(q: np.ndarray, order: str) -> tuple[np.ndarray, np.ndarray]:
    """The two Euler solutions ``(..., 3)`` radians of unit quaternions ``q (..., 4)`` in
    Blender's ``order``, as ``mathutils`` computes them (``mat3_normalized_to_eulo2``).
    Normalized first, as ``mathutils`` does: near gimbal lock the outer angles amplify the
    matrix's error by 1 / cos(middle angle), and float32 wire quaternions are off unit by
    ~1e-7."""
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    # Blender's matrices are column-major: m[c][r] is row r, column c.
    m = np.empty(q.shape[:-1] + (3, 3))
    m[..., 0, 0] = 1 - 2 * (y * y + z * z)
    m[..., 0, 1] = 2 * (x * y + w * z)
    m[..., 0, 2] = 2 * (x * z - w * y)
    m[..., 1, 0] = 2 * (x * y - w * z)
    m[..., 1, 1] = 1 - 2 * (x * x + z * z)
    m[..., 1, 2] = 2 * (y * z + w * x)
    m[..., 2, 0] = 2 * (x * z + w * y)
    m[..., 2, 1] = 2 * (y * z - w * x)
    m[..., 2, 2] = 1 - 2 * (x * x + y * y)
    (i, j, k), parity = _EULER_ORDERS[order]
    cy = np.hypot(m[..., i, i], m[..., i, j])
    e1 = np.empty(q.shape[:-1] + (3,))
    e2 = np.empty_like(e1)
    e1[..., i] = np.arctan2(m[..., j, k], m[..., k, k])
    e1[..., j] = np.arctan2(-m[..., i, k], cy)
    e1[..., k] = np.arctan2(m[..., i, j], m[..., i, i])
    e2[..., i] = np.arctan2(-m[..., j, k], -m[..., k, k])
    e2[..., j] = np.arctan2(-m[..., i, k], -cy)
    e2[..., k] = np.arctan2(-m[..., i, j], -m[..., i, i])
    lock = cy <= 16 * np.finfo(np.float32).eps  # gimbal lock: one solution
    if lock.any():
        e1[lock, i] = np.arctan2(-m[..., k, j], m[..., j, j])[lock]
        e1[lock, k] = 0.0
        e2[lock] = e1[lock]
    return (-e1, -e2) if parity else (e1, e2)


def _compatible(e: np.ndarray, old: np.ndarray) -> np.ndarray:
    """Blender's ``compatible_eul`` (4.x): ``e (..., 3)`` moved by whole turns next to
    ``old`` (broadcast against ``e``)."""
    d = e - old
    turns = np.where(np.abs(d) > np.pi, np.sign(d) * np.floor(np.abs(d) / (2 * np.pi) + 0.5),
                     0.0)
    e = e - turns * (2 * np.pi)
    d = e - old
    big = np.abs(d) > np.pi
    small = np.abs(d) < np.pi / 2
    # One axis over 180 degrees while the other two are under 90: one more turn on it.
    one = big & np.roll(small, 1, axis=-1) & np.roll(small, 2, axis=-1)
    return e - np.where(one, np.sign(d) * 2 * np.pi, 0.0)


def euler_values(q: np.ndarray, order: str, start: np.ndarray) -> np.ndarray:
    """Quaternions ``(N, J, 4)`` as Euler angles ``(N, J, 3)`` radians in ``order``, each
    frame compatible with the previous one (from ``start (J, 3)``), as ``mathutils``'
    ``to_euler(order, compat)`` does frame by frame; the loop runs over frames, each step
    over both solutions of all joints."""
    both = np.stack(_euler_pair(q, order), axis=1)  # (N, 2, J, 3)
    out = np.empty((len(q),) + both.shape[2:])
    prev = start
    for n in range(len(q)):
        ab = _compatible(both[n], prev)
        dist = np.abs(ab - prev).sum(-1)  # (2, J)
        prev = np.where((dist[0] > dist[1])[:, None], ab[1], ab[0])
        out[n] = prev
    return out


def rotation_values(modes: Sequence[str], basis: np.ndarray, start: np.ndarray
                    ) -> list[np.ndarray]:
    """Basis quaternions ``(N, J, 4)`` as each bone's F-curve values ``(N, n)`` in its
    rotation mode, continuous from the key's basis ``start (J, 4)`` (quaternions in the
    previous one's hemisphere, Euler angles compatible with the previous frame)."""
    out: list[np.ndarray] = [np.empty(0)] * len(modes)
    groups: dict[str, list[int]] = {}
    for j, mode in enumerate(modes):
        groups.setdefault(mode, []).append(j)
    for mode, joints in groups.items():
        q = basis[:, joints]
        s = start[joints]
        if mode in ("QUATERNION", "AXIS_ANGLE"):
            q = q.copy()
            prev = s
            for n in range(len(q)):  # sign continuity, frame by frame over all joints
                flip = np.sum(q[n] * prev, axis=-1) < 0
                q[n, flip] *= -1
                prev = q[n]
            if mode == "QUATERNION":
                vals = q
            else:  # angle, axis
                angle = 2 * np.arccos(np.clip(q[..., 0], -1.0, 1.0))
                sin = np.sqrt(np.maximum(1 - q[..., 0] ** 2, 0.0))
                axis = np.where(sin[..., None] > 1e-8, q[..., 1:] / np.maximum(
                    sin[..., None], 1e-8), np.array([0.0, 1.0, 0.0]))
                vals = np.concatenate([angle[..., None], axis], -1)
        else:
            start_e = np.array([Quaternion(x).to_euler(mode) for x in s])
            vals = euler_values(q, mode, start_e)
        for c, j in enumerate(joints):
            out[j] = vals[:, c]
    return out


def _inside(kf: np.ndarray, spans: Sequence[tuple[float, float]]) -> np.ndarray:
    out = np.zeros(len(kf), bool)
    for a, b in spans:
        out |= (kf > a) & (kf < b)
    return out


def _write_curve(fc: bpy.types.FCurve, frames: np.ndarray, values: np.ndarray,
                 spans: Sequence[tuple[float, float]], end_frames: np.ndarray,
                 end_values: np.ndarray) -> int:
    """Write ``values`` at ``frames`` into ``fc`` as GENERATED keys, leaving every other key
    alone: GENERATED keys in the open ``spans`` are overwritten in place (same frame), added
    or removed; frames holding an animator's key are skipped. ``end_frames``/``end_values``:
    the spans' keys, written (GENERATED) only where the curve has no key of the animator's
    there, so a curve the add-on adds (a channel the animator never keyed) keeps the key
    poses. Returns keys written.

    Whole-array ``foreach_get``/``foreach_set`` calls (about 15 us each) rather than one call
    per key (about 20 us each): a pair is ~70 curves x ~60 keys."""
    kps = fc.keyframe_points
    n = len(kps)
    co = np.empty(2 * n, np.float32)
    types = np.empty(n, np.int32)
    if n:
        kps.foreach_get("co", co)
        kps.foreach_get("type", types)
    kf = co[0::2]
    f32 = frames.astype(np.float32)
    inside = _inside(kf, spans)
    hit = np.zeros(len(f32), bool)
    if inside.any():  # a re-run, or animator keys between the keys (selected-keys mode)
        ours = inside & (types == GENERATED)
        theirs = kf[inside & ~ours]
        if len(theirs):  # never write over an animator's key
            keep = ~np.isin(f32, theirs)
            f32, values, hit = f32[keep], values[keep], hit[keep]
        stale = np.flatnonzero(ours & ~np.isin(kf, f32))
        if len(stale):  # rare: a key moved in time; highest index first keeps indices valid
            for i in stale[::-1]:
                kps.remove(kps[int(i)], fast=True)
            n = len(kps)
            co = np.empty(2 * n, np.float32)
            types = np.empty(n, np.int32)
            kps.foreach_get("co", co)
            kps.foreach_get("type", types)
            kf = co[0::2]
            ours = _inside(kf, spans) & (types == GENERATED)
        idx_ours = np.flatnonzero(ours)  # sorted by frame, as the curve is
        if len(idx_ours):
            pos = np.minimum(np.searchsorted(kf[idx_ours], f32), len(idx_ours) - 1)
            hit = kf[idx_ours[pos]] == f32
            co[2 * idx_ours[pos[hit]] + 1] = values[hit]  # overwrite our keys in place
    add = ~hit
    add_f, add_v = f32[add], values[add]
    e32, first = np.unique(end_frames.astype(np.float32), return_index=True)
    end_values = end_values[first]  # a key ends one pair and starts the next
    at = np.searchsorted(kf, e32)
    found = at < len(kf)
    found[found] = kf[at[found]] == e32[found]
    mine = np.zeros(len(e32), bool)
    mine[found] = types[at[found]] == GENERATED
    co[2 * at[mine] + 1] = end_values[mine]  # our own key at a key frame: the key's value
    add_f = np.concatenate([add_f, e32[~found]])
    add_v = np.concatenate([add_v, end_values[~found]])
    n_add = len(add_f)
    if n_add:
        kps.add(n_add)
        new = np.empty(2 * n_add, np.float32)
        new[0::2] = add_f
        new[1::2] = add_v
        kps.foreach_set("co", np.concatenate([co, new]))
        kps.foreach_set("type", np.concatenate([types, np.full(n_add, GENERATED, np.int32)]))
        # The new keys stay selected, as add() (and Blender's own baking) leaves them: the
        # animator sees what was generated; their own keys keep their selection.
    elif len(f32) or mine.any():
        kps.foreach_set("co", co)
    fc.update()  # sorts the added keys into place, recomputes auto handles
    return len(f32)


def pairs_writer(obj: bpy.types.Object, plan_: Plan, pairs: Sequence[pb.PairResult],
                 header_fps: float) -> Iterator[int]:
    """Write streamed pairs into the armature's action (GENERATED keys strictly between each
    pair's keys, the animator's keys untouched), one bone per iteration so the main thread
    can stop between bones; yields the keys written for each bone. Pairs that arrived
    together are written in one pass over the curves (a curve costs about the same for one
    pair or several). Yields 0 after converting each pair, then the keys written per bone."""
    rig = plan_.rig
    parts = []
    for pair in pairs:
        frames, lrot, pos = pair_frames_on_scene(plan_, pair, header_fps)
        if not len(frames):
            continue
        basis, loc = basis_pose(rig, lrot, pos)
        i = pair.pair_index
        start, _ = basis_pose(rig, plan_.key_rotations[i][None], plan_.key_positions[i][None])
        values = rotation_values(rig.rotation_modes, basis, start[0])
        ends, end_loc = basis_pose(rig, plan_.key_rotations[i:i + 2], plan_.key_positions[i:i + 2])
        end_values = rotation_values(rig.rotation_modes, ends, ends[0])
        parts.append((frames, values, loc, (plan_.frames[i], plan_.frames[i + 1]), end_values,
                      end_loc))
        yield 0  # a pair's conversion done: the step may stop here too
    if not parts:
        return
    frames = np.concatenate([p[0] for p in parts])
    loc = np.concatenate([p[2] for p in parts])
    spans = [p[3] for p in parts]
    end_frames = np.array([f for p in parts for f in p[3]])
    end_loc = np.concatenate([p[5] for p in parts])
    bag = _channelbag(obj, create=True)
    curves = {(fc.data_path, fc.array_index): fc for fc in bag.fcurves}
    for j, name in enumerate(rig.names):
        mode = rig.rotation_modes[j]
        prop, n = _rotation_channels(mode)
        values = np.concatenate([p[1][j] for p in parts])
        end_values = np.concatenate([p[4][j] for p in parts])
        channels: list[tuple[str, int, np.ndarray, np.ndarray]] = [
            (prop, c, values[:, c], end_values[:, c]) for c in range(n)]
        if j == rig.root:
            channels += [("location", c, loc[:, c], end_loc[:, c]) for c in range(3)]
        written = 0
        for p, c, v, ev in channels:
            path = bone_path(name, p)
            fc = curves.get((path, c))
            if fc is None:
                fc = bag.fcurves.new(path, index=c, group_name=name)
                curves[(path, c)] = fc
            written += _write_curve(fc, frames, v, spans, end_frames, ev)
        yield written


# --------------------------------------------------------------------------------------------
# The job: stream on a background thread, write on the main thread


@dataclass
class PairReport:
    """What the panel shows for one pair (whatever the server sends)."""

    index: int
    connected: bool
    time_warp: float
    foot_skate_cm_s: float
    ms: float
    stop_reason: str
    written: bool
    extra: dict[str, str]

    @property
    def bad(self) -> bool:
        w = self.time_warp
        snaps = self.extra.get("snap_frames") or self.extra.get("snaps") or "0"
        return (not self.connected or not (1 / WARP_BAD <= w <= WARP_BAD)
                or snaps not in ("0", "", "0.0"))


_SHOWN = {"pair_index", "connected", "time_warp", "foot_skate_cm_s", "ms", "stop_reason"}


def pair_report(pair: pb.PairResult, written: bool) -> PairReport:
    d = pair.pair_diagnostics
    extra = {f.name: (f"{v:.3g}" if isinstance(v, float) else str(v))
             for f, v in d.ListFields() if f.name not in _SHOWN and f.name != "clips_used"}
    return PairReport(d.pair_index, pair.connected, d.time_warp, d.foot_skate_cm_s, d.ms,
                      d.stop_reason, written, extra)


class InbetweenJob:
    """One in-between run: :meth:`start` sends the request and reads the stream on a
    background thread; :meth:`step` (main thread: the modal operator's timer, or a loop)
    writes the pairs that arrived, within a time budget; :meth:`cancel` cancels the call on
    the server. Pairs whose fingerprint equals the last run's (stored on the action) and
    whose frames are in the action are not rewritten."""

    def __init__(self, obj: bpy.types.Object, settings: Settings, plan_: Plan) -> None:
        self.obj = obj
        self.settings = settings
        self.plan = plan_
        self.events: queue.Queue[tuple[str, Any]] = queue.Queue()
        self.header_fps = 0.0
        self.reports: list[PairReport] = []
        self.written_pairs: list[int] = []
        self.error = ""
        self.cancelled = False
        self.done = False
        self.summary: pb.SynthesisSummary | None = None
        self.longest_step_s = 0.0
        self.t_start = 0.0
        self.t_done = 0.0
        self._call: Any = None
        self._channel: grpc.Channel | None = None
        self._thread: threading.Thread | None = None
        self._writing: tuple[list[pb.PairResult], Iterator[int]] | None = None
        self._inbox: collections.deque[tuple[str, Any]] = collections.deque()
        self._previous = self._previous_fingerprints()

    def _previous_fingerprints(self) -> dict[str, Any]:
        action = self.obj.animation_data.action
        try:
            return dict(json.loads(action.get(ACTION_FINGERPRINTS, "{}")))
        except (TypeError, ValueError):
            return {}

    def start(self) -> None:
        self.t_start = time.perf_counter()
        self._channel = channel(self.settings)
        stub = pb_grpc.DmgServiceStub(self._channel)
        self._call = stub.Synthesize(self.plan.request, timeout=self.settings.timeout_s,
                                     metadata=metadata(self.settings))
        self._thread = threading.Thread(target=self._read, name="dmg-stream", daemon=True)
        self._thread.start()

    def _read(self) -> None:  # background thread: no bpy here
        try:
            for msg in self._call:
                self.events.put(("msg", msg))
            self.events.put(("end", None))
        except grpc.RpcError as e:
            if e.code() == grpc.StatusCode.CANCELLED and self.cancelled:
                self.events.put(("end", None))
            else:
                self.events.put(("error", rpc_message(e)))
        except Exception as e:  # noqa: BLE001 - shown to the user, never a traceback
            self.events.put(("error", f"{type(e).__name__}: {e}"))

    def cancel(self) -> None:
        """Cancel the call (the server stops the job); pairs written so far stay."""
        self.cancelled = True
        if self._call is not None:
            self._call.cancel()

    def _pull(self, wait_s: float) -> None:
        """Move what the stream thread queued into the inbox (waiting ``wait_s`` for it)."""
        try:
            if wait_s > 0 and not self._inbox:
                self._inbox.append(self.events.get(timeout=wait_s))
            while True:
                self._inbox.append(self.events.get_nowait())
        except queue.Empty:
            pass

    def _next_pair(self) -> pb.PairResult | None:
        if self._inbox and self._inbox[0][0] == "msg" and \
                self._inbox[0][1].WhichOneof("message") == "pair":
            return self._inbox.popleft()[1].pair
        return None

    def step(self, budget_s: float = 0.03, wait_s: float = 0.0) -> bool:
        """Handle what arrived for about ``budget_s`` at most: pairs are written bone by bone
        and continued at the next step when the budget runs out. ``wait_s``: block that long
        for an event when there is nothing to do. Returns :attr:`done`."""
        t0 = time.perf_counter()
        first = True
        try:
            while not self.done:
                if self._writing is not None:
                    pairs, writer = self._writing
                    if next(writer, None) is None:
                        self._writing = None
                        for pair in pairs:
                            self.written_pairs.append(pair.pair_index)
                            self.reports.append(pair_report(pair, True))
                else:
                    self._pull(wait_s if first else 0.0)
                    first = False
                    batch = []
                    while (pair := self._next_pair()) is not None:
                        if self._needs_write(pair):
                            batch.append(pair)
                        else:
                            self.reports.append(pair_report(pair, False))
                    if batch:
                        self._writing = (batch, pairs_writer(self.obj, self.plan, batch,
                                                             self.header_fps))
                    elif self._inbox:
                        self._handle(*self._inbox.popleft())
                    else:
                        break
                if time.perf_counter() - t0 >= budget_s:
                    break
        finally:
            self.longest_step_s = max(self.longest_step_s, time.perf_counter() - t0)
        return self.done

    def _handle(self, kind: str, value: Any) -> None:
        if kind == "error":
            self.error = value
            self._finish()
        elif kind == "end":
            self._finish()
        else:
            which = value.WhichOneof("message")
            if which == "header":
                self.header_fps = value.header.fps
                if value.header.pair_count != self.plan.pair_count:
                    self.error = (f"the server answered {value.header.pair_count} pairs for "
                                  f"{self.plan.pair_count}")
                    self.cancel()
                    self._finish()
            elif which == "summary":
                self.summary = value.summary

    def _needs_write(self, pair: pb.PairResult) -> bool:
        """False when the pair's fingerprint equals the last run's and its frames are still
        in the action (the re-run after editing one key rewrites only that key's pairs)."""
        i = pair.pair_index
        same = self._previous.get(str(i)) == [self.plan.fingerprints[i], self.plan.frames[i],
                                              self.plan.frames[i + 1]]
        return not same or not self._pair_present(i)

    def _pair_present(self, i: int) -> bool:
        """Whether the pair's in-between frames are still in the action (not deleted)."""
        frames = _frames_between(self.plan, i)
        if not len(frames):
            return True
        curves = fcurve_map(self.obj)
        prop, _ = _rotation_channels(self.plan.rig.rotation_modes[self.plan.rig.root])
        fc = curves.get((bone_path(self.plan.rig.names[self.plan.rig.root], prop), 0))
        if fc is None:
            return False
        n = len(fc.keyframe_points)
        co = np.empty(2 * n, np.float32)
        fc.keyframe_points.foreach_get("co", co)
        return bool(np.isin(frames.astype(np.float32), co[0::2]).all())

    def _finish(self) -> None:
        if self.done:
            return
        self.done = True
        self.t_done = time.perf_counter()
        if self._channel is not None:
            self._channel.close()
        if not self.error and not self.cancelled:
            action = self.obj.animation_data.action
            action[ACTION_FINGERPRINTS] = json.dumps({
                str(i): [fp, self.plan.frames[i], self.plan.frames[i + 1]]
                for i, fp in enumerate(self.plan.fingerprints)})
        self.obj.update_tag(refresh={"TIME"})

    def run(self, on_step: Callable[[InbetweenJob], None] | None = None) -> None:
        """Run to the end on the calling (main) thread: scripts and the operator's execute."""
        self.start()
        while not self.step(budget_s=0.05, wait_s=0.05):
            if on_step is not None:
                on_step(self)

    def message(self) -> str:
        """One line for the status bar."""
        n = self.plan.pair_count
        conn = sum(r.connected for r in self.reports)
        what = (f"{len(self.reports)}/{n} pairs, {conn} connected, "
                f"{len(self.written_pairs)} written")
        if self.error:
            return f"In-between failed: {self.error} ({what})"
        if self.cancelled:
            return f"In-between cancelled ({what})"
        return f"In-between done: {what} in {self.t_done - self.t_start:.2f} s"
