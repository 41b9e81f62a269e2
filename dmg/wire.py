"""Conversions between the wire messages (``dmg.v1``) and the library's types.

The edge of the service: everything here is about shapes, ranges and field names of the wire
contract; the library (:mod:`dmg.synthesis.stream`) does the semantic validation. A problem with a
request raises :class:`RequestProblem` carrying the gRPC status code and the offending field
named the way the *wire* spells it (``keyframes[2].frame_ref.clip``), so a client can point at
it.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import grpc
import numpy as np
from numpy.typing import NDArray

from dmg.motion.skeleton import Skeleton
from dmg.v1 import dmg_pb2 as pb

# Limits of a request; beyond them the request is refused before any work is done.
MAX_KEYFRAMES = 10_000
MAX_DURATION_S = 3_600.0
UNIT_TOLERANCE = 1e-3  # |1 - |q|| above this is not a unit quaternion
OPTION_RANGES = {"k": (1, 256), "b": (1, 64), "max_iterations": (1, 200)}


@dataclass
class RequestProblem(Exception):
    """A request the server refuses: ``code`` (a ``grpc.StatusCode``), ``field`` in wire
    spelling, ``problem`` in words."""

    code: grpc.StatusCode
    field: str
    problem: str

    def __str__(self) -> str:
        return f"{self.field}: {self.problem}" if self.field else self.problem


def _invalid(field: str, problem: str) -> RequestProblem:
    return RequestProblem(grpc.StatusCode.INVALID_ARGUMENT, field, problem)


def _not_found(field: str, problem: str) -> RequestProblem:
    return RequestProblem(grpc.StatusCode.NOT_FOUND, field, problem)


# --------------------------------------------------------------------------------------------
# Database description


def skeleton_to_proto(skeleton: Skeleton) -> pb.Skeleton:
    return pb.Skeleton(
        joint_names=list(skeleton.names),
        parent_indices=[int(p) for p in skeleton.parents],
        rest_offsets=np.asarray(skeleton.offsets, np.float64).ravel().tolist(),
        root_joint_index=int(skeleton.root),
        up_axis=pb.UP_AXIS_Y,
        metres_per_unit=1.0,
    )


def skeleton_from_proto(msg: pb.Skeleton) -> Skeleton:
    """A :class:`Skeleton` from its wire form (raises ``ValueError`` on inconsistent shapes)."""
    n = len(msg.joint_names)
    offsets = np.asarray(msg.rest_offsets, dtype=np.float64)
    if offsets.shape != (n * 3,):
        raise ValueError(f"rest_offsets must hold {n} x 3 values, got {offsets.shape[0]}")
    return Skeleton(
        names=tuple(msg.joint_names),
        parents=np.asarray(msg.parent_indices, dtype=np.int32),
        offsets=offsets.reshape(n, 3),
        root=int(msg.root_joint_index),
    )


def describe_database(db: Any, omit_clips: bool = False) -> pb.DescribeDatabaseResponse:
    """The ``DescribeDatabase`` answer for a :class:`dmg.index.database.Database`."""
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
            )
            clip.labels.update(db.clip_labels[c])
    return resp


# --------------------------------------------------------------------------------------------
# Requests


def _finite(values: NDArray[np.floating]) -> bool:
    return bool(np.all(np.isfinite(values)))


def keyframes_from_proto(db: Any, keys: Any) -> list[Any]:
    """``repeated Keyframe`` to a list of :class:`dmg.synthesis.stream.Keyframe`.

    Checks what only the wire form can get wrong: pose oneof unset, flat array lengths,
    NaN/Inf and unit quaternions per joint (named), placement values, the request's span.
    Counts, times, clip names and frame ranges are :func:`dmg.synthesis.stream.validate`'s.
    """
    from dmg.synthesis import ExplicitPose, Keyframe, Placement

    if len(keys) > MAX_KEYFRAMES:  # before converting a huge request
        raise _invalid("keyframes", f"at most {MAX_KEYFRAMES} keyframes, got {len(keys)}")
    j = db.skeleton.num_joints
    out = []
    for i, key in enumerate(keys):
        f = f"keyframes[{i}]"
        t = key.time_s
        kind = key.WhichOneof("pose")
        clip = frame = pose = placement = None
        if kind is None:
            raise _invalid(f"{f}.pose", "set either frame_ref or explicit_pose")
        if kind == "frame_ref":
            clip = key.frame_ref.clip
            frame = int(key.frame_ref.frame)
        else:
            ep = key.explicit_pose
            root = np.asarray(ep.root_position, dtype=np.float64)
            if root.shape != (3,):
                raise _invalid(
                    f"{f}.explicit_pose.root_position",
                    f"expected 3 values (x, y, z metres), got {root.shape[0]}",
                )
            if not _finite(root):
                raise _invalid(f"{f}.explicit_pose.root_position", f"contains NaN or Inf: {root}")
            lrot = np.asarray(ep.local_rotations, dtype=np.float32)
            if lrot.shape != (j * 4,):
                raise _invalid(
                    f"{f}.explicit_pose.local_rotations",
                    f"expected {j} joints x 4 = {j * 4} values (w, x, y, z per joint), "
                    f"got {lrot.shape[0]} values",
                )
            lrot = lrot.reshape(j, 4)
            if not _finite(lrot):
                bad = int(np.flatnonzero(~np.all(np.isfinite(lrot), axis=1))[0])
                raise _invalid(
                    f"{f}.explicit_pose.local_rotations",
                    f"joint {bad} ({db.skeleton.names[bad]}) contains NaN or Inf",
                )
            norms = np.linalg.norm(lrot.astype(np.float64), axis=1)
            off = np.abs(norms - 1.0) > UNIT_TOLERANCE
            if np.any(off):
                bad = int(np.flatnonzero(off)[0])
                raise _invalid(
                    f"{f}.explicit_pose.local_rotations",
                    f"joint {bad} ({db.skeleton.names[bad]}) is not a unit quaternion "
                    f"(norm {norms[bad]:.6g}); {int(off.sum())} of {j} joints are off",
                )
            pose = ExplicitPose(root_position=root, local_rotations=lrot / norms[:, None])
        if key.HasField("placement"):
            p = key.placement
            for name in ("x_m", "z_m", "heading_rad"):
                v = getattr(p, name)
                if not math.isfinite(v):
                    raise _invalid(f"{f}.placement.{name}", f"must be finite, got {v!r}")
            placement = Placement(x_m=p.x_m, z_m=p.z_m, heading_rad=p.heading_rad)
        out.append(Keyframe(time_s=t, clip=clip, frame=frame, pose=pose, placement=placement))
    if len(out) > 1 and out[-1].time_s - out[0].time_s > MAX_DURATION_S:
        raise _invalid(
            f"keyframes[{len(out) - 1}].time_s",
            f"the keyframes span {out[-1].time_s - out[0].time_s:.1f} s, "
            f"at most {MAX_DURATION_S:.0f} s per request",
        )
    return out


def options_from_proto(db: Any, opts: Any) -> Any:
    """``SynthesisOptions`` to :class:`dmg.synthesis.SynthesisOptions` (defaults for unset)."""
    from dmg.synthesis import SynthesisOptions

    kwargs: dict[str, Any] = {}
    for name, (lo, hi) in OPTION_RANGES.items():
        if opts.HasField(name):
            v = getattr(opts, name)
            if not lo <= v <= hi:
                raise _invalid(f"options.{name}", f"must be in {lo}..{hi}, got {v}")
            kwargs[name] = int(v)
    if opts.HasField("seed"):
        kwargs["seed"] = int(opts.seed)
    known = db.label_values()
    labels: dict[str, list[str]] = {}
    for key in sorted(opts.labels):
        values = list(opts.labels[key].values)
        if key not in known:
            raise _invalid(
                f"options.labels[{key}]",
                f"unknown label {key!r}; the database has {', '.join(known) or 'no labels'}",
            )
        if not values:
            raise _invalid(f"options.labels[{key}].values", "list at least one allowed value")
        for v in values:
            if v not in known[key]:
                raise _invalid(
                    f"options.labels[{key}].values",
                    f"unknown {key} {v!r}; known: {', '.join(known[key])}",
                )
        labels[key] = values
    excluded = []
    for i, name in enumerate(opts.exclude_clips):
        try:
            excluded.append(db.clip_index(name))
        except KeyError:
            raise _not_found(f"options.exclude_clips[{i}]", f"no clip named {name!r}") from None
    usable = np.ones(db.num_clips, dtype=bool)
    usable[excluded] = False
    for key, values in labels.items():
        allowed = set(values)
        usable &= np.array([lab.get(key) in allowed for lab in db.clip_labels], dtype=bool)
    if not usable.any():
        raise RequestProblem(
            grpc.StatusCode.FAILED_PRECONDITION,
            "options",
            "the label filters and excluded clips leave no motion to synthesize from",
        )
    if labels:
        kwargs["labels"] = labels
    if excluded:
        kwargs["exclude_clips"] = list(opts.exclude_clips)
    return SynthesisOptions(**kwargs)


# The library names fields after its dataclasses; the wire nests poses differently.
_LIB_TO_WIRE = (
    (re.compile(r"^(keyframes\[\d+\])\.clip\b"), r"\1.frame_ref.clip"),
    (re.compile(r"^(keyframes\[\d+\])\.frame\b"), r"\1.frame_ref.frame"),
    (re.compile(r"^(keyframes\[\d+\])\.pose\.(\w+)"), r"\1.explicit_pose.\2"),
    (re.compile(r"^(keyframes\[\d+\])\.pose\b"), r"\1.explicit_pose"),
    (re.compile(r"^skeleton\b"), "pose_skeleton"),
)


def wire_field(lib_field: str) -> str:
    """A :class:`dmg.synthesis.stream.RequestError` field name spelt as on the wire."""
    for pattern, repl in _LIB_TO_WIRE:
        lib_field, n = pattern.subn(repl, lib_field)
        if n:
            break
    return lib_field


def problem_from_request_error(err: Any) -> RequestProblem:
    """Map a library :class:`~dmg.synthesis.stream.RequestError` to a status code and wire field:
    NOT_FOUND when the library says the referenced clip or frame does not exist."""
    field = wire_field(str(getattr(err, "field", "") or ""))
    problem = str(getattr(err, "problem", "") or err)
    if getattr(err, "not_found", False):
        return _not_found(field, problem)
    return _invalid(field, problem)


def pose_skeleton_from_proto(db: Any, request: Any) -> Skeleton | None:
    """The request's ``pose_skeleton`` (None if unset), checked against the database's
    joint topology."""
    if not request.HasField("pose_skeleton"):
        return None
    try:
        skel = skeleton_from_proto(request.pose_skeleton)
    except ValueError as e:
        raise _invalid("pose_skeleton", str(e)) from None
    if skel.topology_key() != db.skeleton.topology_key():
        raise _invalid(
            "pose_skeleton",
            f"joints and parents must equal the database's ({skel.num_joints} joints given, "
            f"{db.skeleton.num_joints} in the database)",
        )
    if not 0 <= skel.root < skel.num_joints or skel.root != db.skeleton.root:
        raise _invalid(
            "pose_skeleton.root_joint_index",
            f"must be the database's motion root {db.skeleton.root}, got {skel.root}",
        )
    return skel


def stream_skeleton(
    db: Any, keyframes: list[Any], pose_skeleton: Skeleton | None = None
) -> Skeleton:
    """Skeleton of the streamed frames: the first keyframe's (its bone-length variant for a
    database frame, the pose skeleton for an explicit pose)."""
    k0 = keyframes[0]
    if k0.clip is not None:
        c = db.clip_index(k0.clip)
        return db.skeleton_of(int(db.clip_starts[c]) + int(k0.frame or 0))
    return pose_skeleton if pose_skeleton is not None else db.skeleton


# --------------------------------------------------------------------------------------------
# Results


def diagnostics_to_proto(diagnostics: Mapping[str, Any], target: Any) -> None:
    """Fill a ``map<string, DiagnosticValue>`` from a dict of numbers, flags and strings."""
    for key, v in diagnostics.items():
        dv = target[str(key)]
        if isinstance(v, bool | np.bool_):
            dv.bool_value = bool(v)
        elif isinstance(v, int | np.integer):
            dv.int_value = int(v)
        elif isinstance(v, float | np.floating):
            dv.number_value = float(v)
        else:
            dv.string_value = str(v)


def diagnostics_from_proto(diagnostics: Any) -> dict[str, float | int | bool | str]:
    out: dict[str, float | int | bool | str] = {}
    for key, dv in diagnostics.items():
        kind = dv.WhichOneof("kind")
        out[key] = getattr(dv, kind) if kind else ""
    return out


def pair_to_proto(segment: Any, compute_time_s: float) -> pb.PairResult:
    """A :class:`dmg.synthesis.stream.Segment` as a ``PairResult`` (frames flattened row-major)."""
    motion = segment.motion
    lrot = np.ascontiguousarray(motion.local_rotations, dtype=np.float32)
    rpos = np.ascontiguousarray(motion.root_positions, dtype=np.float32)
    msg = pb.PairResult(
        pair_index=int(segment.pair_index),
        start_frame=int(segment.start_frame),
        frame_count=int(lrot.shape[0]),
        joint_count=int(lrot.shape[1]),
        local_rotations=lrot.ravel().tolist(),
        root_positions=rpos.ravel().tolist(),
        connected=bool(segment.connected),
        compute_time_s=float(compute_time_s),
    )
    diagnostics_to_proto(segment.diagnostics or {}, msg.diagnostics)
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
