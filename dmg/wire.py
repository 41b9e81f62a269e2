"""Conversions between the wire messages (``dmg.v1``) and the library's types.

The edge of the service: protobuf in, :mod:`dmg.synthesis.request` types out (and back for
results). Only what the wire form alone can get wrong is checked here (pose oneof unset, flat
array lengths, NaN/Inf before reshaping, oversize before converting, a pose skeleton's array
shapes, joint-map entries of the wrong arity); every semantic check is
:func:`dmg.synthesis.request.validate`'s (a pose skeleton of any humanoid topology is mapped
onto the roles there). A refused request raises :class:`RequestProblem` with the gRPC status
code and the field in the *keys-file spelling* (``keyframes[2].clip``,
``keyframes[1].pose.local_rotations_wxyz``, ``options.k``, ``options.fps``), the same name a
local run reports; the keys' skeleton and its joint map are the wire's ``pose_skeleton`` and
``joint_map`` (``joint_map[hand_l]``), the fields a wire client set.
"""

from __future__ import annotations

from collections.abc import Mapping, MutableMapping, Sequence
from dataclasses import dataclass
from typing import Any

import grpc
import numpy as np
from numpy.typing import NDArray

from dmg.index import Database
from dmg.motion.rigmap import CHAIN_ROLES, REQUIRED_ROLES, ROLES
from dmg.motion.skeleton import Skeleton
from dmg.synthesis import Segment
from dmg.synthesis.diagnostics import PairDiagnostics
from dmg.synthesis.request import (
    MAX_KEYS,
    OPTION_RANGES,
    ExplicitPose,
    Keyframe,
    Placement,
    RequestError,
    SynthesisOptions,
    validate,
)
from dmg.synthesis.rig import needs_rig
from dmg.v1 import dmg_pb2 as pb

DiagnosticScalar = float | int | bool | str
# Joints of a pose skeleton: any rig is mapped onto the roles by loops over its joints, so a
# bound keeps a hostile skeleton from pinning a worker (production rigs with fingers, twist
# and face joints have a few hundred).
MAX_POSE_JOINTS = 2048


@dataclass(frozen=True)
class RequestProblem(Exception):
    """A request the server refuses: ``code`` (a ``grpc.StatusCode``), ``field`` in keys-file
    spelling (empty when no single field is at fault), ``problem`` in words."""

    code: grpc.StatusCode
    field: str
    problem: str

    def __str__(self) -> str:
        return f"{self.field}: {self.problem}" if self.field else self.problem


def invalid(field: str, problem: str) -> RequestProblem:
    """An INVALID_ARGUMENT problem with ``field``."""
    return RequestProblem(grpc.StatusCode.INVALID_ARGUMENT, field, problem)


def problem_from_request_error(err: RequestError) -> RequestProblem:
    """A library :class:`RequestError` as a problem: NOT_FOUND when the referenced clip or
    frame does not exist, else INVALID_ARGUMENT; the field name is the library's as it is."""
    code = grpc.StatusCode.NOT_FOUND if err.not_found else grpc.StatusCode.INVALID_ARGUMENT
    return RequestProblem(code, err.field, err.problem)


# --------------------------------------------------------------------------------------------
# Database description


def skeleton_to_proto(skeleton: Skeleton) -> pb.Skeleton:
    """A :class:`Skeleton` on the wire, with its source rotation orders and end sites (so a
    BVH written from streamed frames has the source's channels, as one written locally)."""
    ends = skeleton.end_sites
    has_ends = ends is not None and bool(np.isfinite(ends).any())
    return pb.Skeleton(
        joint_names=list(skeleton.names),
        parent_indices=[int(p) for p in skeleton.parents],
        rest_offsets=np.asarray(skeleton.offsets, np.float64).ravel().tolist(),
        root_joint_index=int(skeleton.root),
        up_axis=pb.UP_AXIS_Y,
        metres_per_unit=1.0,
        rotation_orders=list(skeleton.rotation_orders or ()),
        end_sites=np.asarray(ends, np.float64).ravel().tolist() if has_ends else [],
    )


_EULER_ORDERS = frozenset(("xyz", "xzy", "yxz", "yzx", "zxy", "zyx"))


def skeleton_from_proto(msg: pb.Skeleton) -> Skeleton:
    """A :class:`Skeleton` from its wire form (raises ``ValueError`` on inconsistent shapes)."""
    n = len(msg.joint_names)
    offsets = np.asarray(msg.rest_offsets, dtype=np.float64)
    if offsets.shape != (n * 3,):
        raise ValueError(f"rest_offsets must hold {n} x 3 values, got {offsets.shape[0]}")
    orders = tuple(str(o).lower() for o in msg.rotation_orders)
    if orders and (len(orders) != n or not set(orders) <= _EULER_ORDERS):
        raise ValueError(
            f"rotation_orders must be empty or {n} Euler orders such as 'zxy', got "
            f"{len(orders)} values"
        )
    ends = np.asarray(msg.end_sites, dtype=np.float64)
    if ends.size and ends.shape != (n * 3,):
        raise ValueError(f"end_sites must be empty or hold {n} x 3 values, got {ends.shape[0]}")
    return Skeleton(
        names=tuple(msg.joint_names),
        parents=np.asarray(msg.parent_indices, dtype=np.int32),
        offsets=offsets.reshape(n, 3),
        root=int(msg.root_joint_index),
        end_sites=ends.reshape(n, 3) if ends.size else None,
        rotation_orders=orders or None,
    )


def describe_database(db: Database, omit_clips: bool = False) -> pb.DescribeDatabaseResponse:
    """The ``DescribeDatabase`` answer for ``db``."""
    resp = pb.DescribeDatabaseResponse(
        skeleton=skeleton_to_proto(db.skeleton),
        fps=float(db.fps),
        frame_count=int(db.num_frames),
        clip_count=int(db.num_clips),
    )
    for key, values in db.label_values().items():
        resp.label_values[key].values.extend(values)
    for s in range(np.asarray(db.offsets).shape[0]):
        resp.bone_length_variants.add(
            index=s, rest_offsets=np.asarray(db.offsets[s], np.float64).ravel().tolist()
        )
    for r in db.rigs:
        resp.rigs.add(
            name=r.name,
            joint_count=r.skeleton.num_joints,
            source=r.source,
            clip_count=r.clip_count,
            skeleton=skeleton_to_proto(r.skeleton),
        )
    if not omit_clips:
        starts = np.asarray(db.clip_starts)
        stops = np.asarray(db.clip_stops)
        variants = np.asarray(db.skeleton_ids)[starts] if len(starts) else starts
        for c, name in enumerate(db.clip_names):
            clip = resp.clips.add(
                name=name,
                global_start_frame=int(starts[c]),
                frame_count=int(stops[c] - starts[c]),
                bone_length_variant=int(variants[c]),
                rig_index=int(db.clip_rigs[c]),
            )
            clip.labels.update(db.clip_labels[c])
    return resp


# --------------------------------------------------------------------------------------------
# Requests


@dataclass(frozen=True)
class ParsedRequest:
    """A ``SynthesizeRequest`` / ``ExportUsdRequest`` as library types, validated."""

    keyframes: list[Keyframe]
    options: SynthesisOptions
    skeleton: Skeleton | None  # of the explicit poses; None: the database's
    joint_map: dict[str, Any] | None = None  # role overrides of `skeleton`


def _flat(values: Sequence[float], n: int, field: str, what: str) -> NDArray[np.float64]:
    """``values`` as float64 after checking the flat length and, before any reshape, that
    every value is finite."""
    with np.errstate(invalid="ignore"):  # a repeated field's NaN: refused just below
        a = np.asarray(values, dtype=np.float64)
    if a.shape != (n,):
        raise invalid(field, f"expected {what} = {n} values, got {a.shape[0]}")
    if not np.all(np.isfinite(a)):
        bad = int(np.flatnonzero(~np.isfinite(a))[0])
        raise invalid(field, f"contains NaN or Inf (flat value {bad})")
    return a


def keyframe_from_proto(key: pb.Keyframe, i: int, num_joints: int) -> Keyframe:
    """One wire keyframe (index ``i`` of the request) as a :class:`Keyframe`."""
    f = f"keyframes[{i}]"
    placement = None
    if key.HasField("placement"):
        p = key.placement
        placement = Placement(x_m=p.x_m, z_m=p.z_m, heading_rad=p.heading_rad)
    kind = key.WhichOneof("pose")
    if kind is None:
        raise invalid(f, "give either a database frame (frame_ref) or an explicit_pose")
    if kind == "frame_ref":
        return Keyframe(
            time_s=key.time_s,
            clip=key.frame_ref.clip,
            frame=int(key.frame_ref.frame),
            placement=placement,
        )
    ep = key.explicit_pose
    root = _flat(ep.root_position, 3, f"{f}.pose.root_position_m", "x, y, z metres")
    lrot = _flat(
        ep.local_rotations,
        num_joints * 4,
        f"{f}.pose.local_rotations_wxyz",
        f"{num_joints} joints x 4 (w, x, y, z per joint)",
    )
    pose = ExplicitPose(root_position=root, local_rotations=lrot.reshape(num_joints, 4))
    return Keyframe(time_s=key.time_s, pose=pose, placement=placement)


def keyframes_from_proto(
    db: Database, keys: Sequence[pb.Keyframe], skeleton: Skeleton | None = None
) -> list[Keyframe]:
    """``repeated Keyframe`` as :class:`Keyframe` s (see the module doc for what is checked);
    explicit poses have the joints of ``skeleton`` (default the database's)."""
    if len(keys) > MAX_KEYS:  # before converting a huge request
        raise invalid("keyframes", f"at most {MAX_KEYS} keyframes, got {len(keys)}")
    j = db.num_joints if skeleton is None else skeleton.num_joints
    return [keyframe_from_proto(key, i, j) for i, key in enumerate(keys)]


def options_from_proto(opts: pb.SynthesisOptions) -> SynthesisOptions:
    """``SynthesisOptions`` as :class:`dmg.synthesis.SynthesisOptions`; unset fields keep the
    library's defaults."""
    out = SynthesisOptions()
    for name in OPTION_RANGES:  # the integer search options
        if opts.HasField(name):
            setattr(out, name, int(getattr(opts, name)))
    if opts.HasField("seed"):
        out.seed = int(opts.seed)
    if opts.HasField("budget_ms"):
        out.budget_ms = float(opts.budget_ms)  # range checked by validate
    for key in sorted(opts.labels):
        values = list(opts.labels[key].values)
        if not values:
            raise invalid(f"options.labels[{key}]", "list at least one allowed value")
        out.labels[key] = values
    out.exclude_clips = list(opts.exclude_clips)
    if opts.HasField("fps"):
        out.fps = float(opts.fps)  # range checked by validate (options.fps)
    out.bypass_cache = bool(opts.bypass_cache)
    return out


def pose_skeleton_from_proto(db: Database, msg: pb.Skeleton) -> Skeleton:
    """The request's pose skeleton: any topology (validate maps it onto the roles); one with
    the database's joints and parents must also have its motion root."""
    if len(msg.joint_names) > MAX_POSE_JOINTS:  # before converting anything
        raise invalid("pose_skeleton", f"at most {MAX_POSE_JOINTS} joints, got "
                      f"{len(msg.joint_names)}")
    try:
        skel = skeleton_from_proto(msg)
    except ValueError as e:
        raise invalid("pose_skeleton", str(e)) from None
    if skel.topology_key() == db.skeleton.topology_key() and skel.root != db.skeleton.root:
        raise invalid(
            "pose_skeleton", f"the motion root must be the database's joint "
            f"{db.skeleton.root}, got {skel.root}"
        )
    return skel


def joint_map_from_proto(msg: Mapping[str, pb.RoleJoints]) -> dict[str, Any]:
    """A wire joint map as the overrides :func:`dmg.motion.rigmap.find_joint_map` takes: a
    list of names for the chain roles, one name (or None: absent) for the others."""
    out: dict[str, Any] = {}
    for role in sorted(msg):
        f = f"joint_map[{role}]"
        if role not in ROLES:
            raise invalid(f, f"unknown role; roles: {', '.join(ROLES)}")
        joints = [str(j) for j in msg[role].joints]
        if role in CHAIN_ROLES:
            out[role] = joints
        elif len(joints) > 1:
            raise invalid(f, f"takes one joint name, got {len(joints)}")
        elif not joints and role in REQUIRED_ROLES:
            raise invalid(f, "is required: give its joint")
        else:
            out[role] = joints[0] if joints else None
    return out


def joint_map_to_proto(
    overrides: Mapping[str, Any], target: MutableMapping[str, pb.RoleJoints]
) -> None:
    """Overrides (role -> name, list of names, or None) into a wire ``joint_map``."""
    for role, v in overrides.items():
        names = [] if v is None else [v] if isinstance(v, str) else list(v)
        target[role].joints.extend(str(n) for n in names)


def _wire_field(field: str) -> str:
    """A library field name as the wire client set it: the keys' ``skeleton`` is the
    request's ``pose_skeleton``."""
    if field == "skeleton" or field.startswith("skeleton."):
        return "pose_" + field
    return field


def _check_usable(db: Database, options: SynthesisOptions) -> None:
    """FAILED_PRECONDITION when the label filters and excluded clips leave no clip (after
    :func:`validate`, so every name is known)."""
    usable = np.ones(db.num_clips, dtype=bool)
    usable[[db.clip_index(name) for name in options.exclude_clips]] = False
    for key, values in options.labels.items():
        allowed = set(values)
        usable &= np.array([lab.get(key) in allowed for lab in db.clip_labels], dtype=bool)
    if not usable.any():
        raise RequestProblem(
            grpc.StatusCode.FAILED_PRECONDITION,
            "options",
            "the label filters and excluded clips leave no motion to synthesize from",
        )


def parse_request(
    db: Database, request: pb.SynthesizeRequest | pb.ExportUsdRequest
) -> ParsedRequest:
    """A request as library types, checked by the wire rules and then by :func:`validate`;
    raises :class:`RequestProblem`."""
    skeleton = (
        pose_skeleton_from_proto(db, request.pose_skeleton)
        if request.HasField("pose_skeleton")
        else None
    )
    keyframes = keyframes_from_proto(db, request.keyframes, skeleton)
    options = options_from_proto(request.options)
    joint_map = joint_map_from_proto(request.joint_map) or None
    if joint_map is not None and skeleton is None:
        raise invalid("joint_map", "a joint map needs the pose_skeleton it maps")
    try:
        validate(db, keyframes, options, skeleton=skeleton, joint_map=joint_map)
    except RequestError as e:
        p = problem_from_request_error(e)
        raise RequestProblem(p.code, _wire_field(p.field), p.problem) from None
    _check_usable(db, options)
    return ParsedRequest(keyframes, options, skeleton, joint_map)


def output_fps(db: Database, options: SynthesisOptions) -> float:
    """Frames per second of the output: ``options.fps``, else the database's."""
    return float(db.fps if options.fps is None else options.fps)


def stream_skeleton(
    db: Database,
    keyframes: Sequence[Keyframe],
    pose_skeleton: Skeleton | None = None,
    options: SynthesisOptions | None = None,
) -> Skeleton:
    """Skeleton of the streamed frames, as :func:`dmg.synthesis.synthesize` gives them: the
    keys' rig for a foreign pose skeleton or another output rate (the pose skeleton, else the
    database's reference), otherwise the first keyframe's (its bone-length variant for a
    database frame, the pose skeleton for an explicit pose)."""
    if needs_rig(db, pose_skeleton, options or SynthesisOptions()):
        return pose_skeleton if pose_skeleton is not None else db.skeleton
    k0 = keyframes[0]
    if k0.clip is not None:
        c = db.clip_index(k0.clip)
        return db.skeleton_of(int(db.clip_starts[c]) + int(k0.frame or 0))
    return pose_skeleton if pose_skeleton is not None else db.skeleton


def keyframe_to_proto(key: Keyframe) -> pb.Keyframe:
    """A :class:`Keyframe` on the wire (rotations as float32, the wire's precision)."""
    msg = pb.Keyframe(time_s=float(key.time_s))
    if key.pose is not None:
        msg.explicit_pose.root_position.extend(
            np.asarray(key.pose.root_position, np.float64).ravel().tolist()
        )
        msg.explicit_pose.local_rotations.extend(
            np.asarray(key.pose.local_rotations, np.float32).ravel().tolist()
        )
    elif key.clip is not None:
        msg.frame_ref.clip = str(key.clip)
        msg.frame_ref.frame = int(key.frame or 0)
    if key.placement is not None:
        msg.placement.x_m = float(key.placement.x_m)
        msg.placement.z_m = float(key.placement.z_m)
        msg.placement.heading_rad = float(key.placement.heading_rad)
    return msg


def options_to_proto(options: SynthesisOptions | None) -> pb.SynthesisOptions:
    """:class:`SynthesisOptions` on the wire (None: the server's defaults)."""
    msg = pb.SynthesisOptions()
    if options is None:
        return msg
    msg.k, msg.b, msg.max_iterations = int(options.k), int(options.b), int(options.max_iterations)
    msg.seed = int(options.seed)
    if options.budget_ms is not None:
        msg.budget_ms = float(options.budget_ms)
    for key, values in options.labels.items():
        msg.labels[key].values.extend(values)
    msg.exclude_clips.extend(options.exclude_clips)
    if options.fps is not None:
        msg.fps = float(options.fps)
    msg.bypass_cache = bool(options.bypass_cache)
    return msg


# --------------------------------------------------------------------------------------------
# Results


def pair_diagnostics_to_proto(d: PairDiagnostics) -> pb.PairDiagnostics:
    return pb.PairDiagnostics(
        pair_index=int(d.pair_index),
        connected=bool(d.connected),
        iterations=int(d.iterations),
        out_tree_nodes=int(d.out_tree_nodes),
        in_tree_nodes=int(d.in_tree_nodes),
        connections_found=int(d.connections_found),
        path_cost=float(d.path_cost),
        path_frames=int(d.path_frames),
        frames=int(d.frames),
        time_warp=float(d.time_warp),
        foot_skate_cm_s=float(d.foot_skate_cm_s),
        key_error_m=float(d.key_error_m),
        search_ms=float(d.search_ms),
        ms=float(d.ms),
        blend_distance_m=float(d.blend_distance_m),
        clips_used=list(d.clips_used),
        stop_reason=d.stop_reason,
        budget_ms=float(d.budget_ms),
        reason=d.reason,
        snap_frames=int(d.snap_frames),
        snap_joint=d.snap_joint,
        snap_ratio=float(d.snap_ratio),
        snap_at=[int(f) for f in d.snap_at],
        cached=bool(d.cached),
    )


def pair_diagnostics_from_proto(msg: pb.PairDiagnostics) -> PairDiagnostics:
    return PairDiagnostics(
        pair_index=msg.pair_index,
        connected=msg.connected,
        iterations=msg.iterations,
        out_tree_nodes=msg.out_tree_nodes,
        in_tree_nodes=msg.in_tree_nodes,
        connections_found=msg.connections_found,
        path_cost=msg.path_cost,
        path_frames=msg.path_frames,
        frames=msg.frames,
        time_warp=msg.time_warp,
        foot_skate_cm_s=msg.foot_skate_cm_s,
        key_error_m=msg.key_error_m,
        search_ms=msg.search_ms,
        ms=msg.ms,
        blend_distance_m=msg.blend_distance_m,
        clips_used=tuple(msg.clips_used),
        stop_reason=msg.stop_reason,
        budget_ms=msg.budget_ms,
        reason=msg.reason,
        snap_frames=msg.snap_frames,
        snap_joint=msg.snap_joint,
        snap_ratio=msg.snap_ratio,
        snap_at=tuple(msg.snap_at),
        cached=msg.cached,
    )


def _legacy_diagnostics(
    d: PairDiagnostics, target: MutableMapping[str, pb.DiagnosticValue]
) -> None:
    """Fill the deprecated ``map<string, DiagnosticValue>`` with the scalar fields (and
    ``best_effort``), as old clients read them."""
    for key, v in d.as_dict().items():
        if isinstance(v, list):  # clips_used, snap_at: only in the typed message
            continue
        dv = target[key]
        if isinstance(v, bool):
            dv.bool_value = v
        elif isinstance(v, int):
            dv.int_value = v
        elif isinstance(v, float):
            dv.number_value = v
        else:
            dv.string_value = str(v)


def legacy_diagnostics_from_proto(
    diagnostics: Mapping[str, pb.DiagnosticValue],
) -> dict[str, DiagnosticScalar]:
    """The deprecated map as a dict (for tests of what old clients see)."""
    out: dict[str, DiagnosticScalar] = {}
    for key, dv in diagnostics.items():
        kind = dv.WhichOneof("kind")
        out[key] = getattr(dv, kind) if kind else ""
    return out


def pair_to_proto(segment: Segment, compute_time_s: float) -> pb.PairResult:
    """A :class:`Segment` as a ``PairResult`` (frames flattened row-major, float32)."""
    d = segment.diagnostics
    lrot = np.ascontiguousarray(segment.motion.local_rotations, dtype=np.float32)
    rpos = np.ascontiguousarray(segment.motion.root_positions, dtype=np.float32)
    msg = pb.PairResult(
        pair_index=int(segment.pair_index),
        start_frame=int(segment.start_frame),
        frame_count=int(lrot.shape[0]),
        joint_count=int(lrot.shape[1]),
        local_rotations=lrot.ravel().tolist(),
        root_positions=rpos.ravel().tolist(),
        connected=bool(segment.connected),
        compute_time_s=float(compute_time_s),
        pair_diagnostics=pair_diagnostics_to_proto(d),
    )
    _legacy_diagnostics(d, msg.diagnostics)
    return msg


def export_progress_to_proto(
    segment: Segment, pair_count: int, compute_time_s: float
) -> pb.ExportProgress:
    """A resolved pair of an export as an ``ExportProgress`` (no frames)."""
    d = segment.diagnostics
    msg = pb.ExportProgress(
        pair_index=int(segment.pair_index),
        pair_count=int(pair_count),
        connected=bool(segment.connected),
        frame_count=int(segment.motion.num_frames),
        compute_time_s=float(compute_time_s),
        pair_diagnostics=pair_diagnostics_to_proto(d),
    )
    _legacy_diagnostics(d, msg.diagnostics)
    return msg


def pair_arrays(msg: pb.PairResult) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """``(F, J, 4)`` local rotations and ``(F, 3)`` root positions of a ``PairResult``."""
    f, j = msg.frame_count, msg.joint_count
    lrot = np.asarray(msg.local_rotations, dtype=np.float32)
    rpos = np.asarray(msg.root_positions, dtype=np.float32)
    if lrot.shape != (f * j * 4,) or rpos.shape != (f * 3,):
        raise ValueError(
            f"pair {msg.pair_index}: expected {f}x{j}x4 rotations and {f}x3 positions, got "
            f"{lrot.shape[0]} and {rpos.shape[0]} values"
        )
    return lrot.reshape(f, j, 4), rpos.reshape(f, 3)
