"""The request model: keyframes, options, their defaults and limits, validated once.

Every entry point (the keys file, :mod:`dmg.wire`, the CLI, the Python client) builds these
dataclasses and calls :func:`validate`; nothing else knows the defaults or the ranges. Field
names in :class:`RequestError` follow the keys-file spelling (``keyframes[2].clip``,
``options.k``), so a local run and a server name the same field the same way.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dmg.index import Database
from dmg.motion.resample import MAX_FPS, MIN_FPS
from dmg.motion.rigmap import RigMapError, find_joint_map
from dmg.motion.roles import leg_length
from dmg.motion.skeleton import Skeleton

# Limits of a request, refused before any work is done.
MAX_KEYS = 10_000
MAX_GAP_S = 60.0
MAX_POSITION_M = 1e4  # positions and bone offsets: within 10 km
MIN_LEG_M = 1e-3  # a pose skeleton's leg (features are in leg lengths): at least 1 mm
SEED_RANGE = (0, 2**63 - 1)  # the wire's int64, non-negative (numpy seeds are)
# Inclusive ranges of the integer search options (defaults on SynthesisOptions).
OPTION_RANGES: dict[str, tuple[int, int]] = {
    "k": (1, 256),
    "b": (1, 64),
    "max_iterations": (1, 200),
}
# Wall-clock budget of one pair's search, ms: the range of options.budget_ms, and the
# default sized to the gap (a floor, plus a share per second of gap).
BUDGET_MS_RANGE = (1.0, 600_000.0)
BUDGET_FLOOR_MS = 400.0
BUDGET_MS_PER_S = 200.0
# max_iterations counts iterations per this many seconds of gap.
ITERATIONS_PER_S = 1.0


def default_budget_ms(gap_s: float) -> float:
    """The default wall-clock budget (ms) of a pair whose keys are ``gap_s`` apart: long gaps
    need deeper trees, so the budget grows with the gap (400 ms + 200 ms per second)."""
    return BUDGET_FLOOR_MS + BUDGET_MS_PER_S * float(gap_s)


def iteration_cap(max_iterations: int, gap_s: float) -> int:
    """Iterations a pair ``gap_s`` long may run: ``max_iterations`` per second of gap (at
    least ``max_iterations``), so longer gaps may grow deeper trees. The wall-clock budget
    usually ends an unconnected search first; a connected one stops on its own."""
    return int(max_iterations * max(1.0, np.ceil(float(gap_s) / ITERATIONS_PER_S)))


@dataclass
class Placement:
    """Where a key stands: ground-plane position (m, Y-up world) and heading (rad about +Y,
    0 = facing +Z)."""

    x_m: float
    z_m: float
    heading_rad: float


@dataclass
class ExplicitPose:
    """A pose on the database's skeleton: root position (3,) m, local rotations (J, 4) w-first
    unit quaternions (root rotation in the world)."""

    root_position: NDArray[np.floating]
    local_rotations: NDArray[np.floating]


@dataclass
class Keyframe:
    """A key: time in seconds and a pose, either a database frame (``clip`` name + ``frame``
    index within the clip) or an explicit ``pose``; ``placement`` optionally moves it."""

    time_s: float
    clip: str | None = None
    frame: int | None = None
    pose: ExplicitPose | None = None
    placement: Placement | None = None


@dataclass
class SynthesisOptions:
    """k: neighbours per expanded node (1-256). b: nodes expanded per tree and iteration
    (1-64). max_iterations: iteration cap per second of gap (1-200; a 10-s pair may run
    10x as many, :func:`iteration_cap`); ranges in ``OPTION_RANGES``, and these defaults are
    the only ones (keys files, wire and CLI take theirs from here). budget_ms: wall-clock budget of
    each pair's search in milliseconds (``BUDGET_MS_RANGE``; None: sized to the gap,
    :func:`default_budget_ms`): the trees grow until they connect, the budget or the
    iteration cap is spent, or the node cap is reached.
    labels: restrict the search to clips with these label values, e.g.
    ``{"content": ["walk"]}``. seed: tie-breaking; the same request and seed give identical
    frames. exclude_clips: clips not to use. bypass_cache: compute every pair even where a
    server holds it in its pair cache (the frames are the same either way; for timing)."""

    k: int = 16
    b: int = 4
    max_iterations: int = 12
    budget_ms: float | None = None
    labels: dict[str, list[str]] = field(default_factory=dict)
    seed: int = 0
    exclude_clips: list[str] = field(default_factory=list)
    fps: float | None = None
    bypass_cache: bool = False


class RequestError(ValueError):
    """A request is invalid; ``field`` names the offending field (e.g. ``keyframes[2].time_s``)."""

    def __init__(self, field: str, problem: str, *, not_found: bool = False) -> None:
        self.field = field
        self.problem = problem
        self.not_found = not_found
        super().__init__(f"{field}: {problem}")


# --------------------------------------------------------------------------------------------
# Validation


def validate(
    db: Database,
    keyframes: Sequence[Keyframe],
    options: SynthesisOptions,
    *,
    skeleton: Skeleton | None = None,
    joint_map: Mapping[str, Any] | None = None,
) -> None:
    """Raise :class:`RequestError` naming the first invalid field (keys-file spelling).

    skeleton: the skeleton of explicit-pose keys, if not the database's: the database's
    joint topology, or any humanoid one that maps onto the roles (with ``joint_map``, role
    overrides, if given; :mod:`dmg.motion.rigmap`).
    """
    if len(keyframes) < 2:
        raise RequestError("keyframes", f"need at least 2 keyframes, got {len(keyframes)}")
    if len(keyframes) > MAX_KEYS:
        raise RequestError("keyframes", f"at most {MAX_KEYS} keyframes, got {len(keyframes)}")
    for name, (lo, hi) in OPTION_RANGES.items():
        v = getattr(options, name)
        if not isinstance(v, (int, np.integer)) or not lo <= v <= hi:
            raise RequestError(f"options.{name}", f"must be an integer in [{lo}, {hi}], got {v}")
    budget = options.budget_ms
    if budget is not None:
        blo, bhi = BUDGET_MS_RANGE
        if (isinstance(budget, bool) or not isinstance(budget, (int, float, np.integer,
                                                               np.floating))
                or not np.isfinite(budget) or not blo <= budget <= bhi):
            raise RequestError(
                "options.budget_ms", f"must be a number in [{blo:g}, {bhi:g}] ms, got {budget}"
            )
    seed = options.seed
    lo, hi = SEED_RANGE
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not lo <= seed <= hi:
        raise RequestError("options.seed", f"must be an integer in [0, 2**63 - 1], got {seed}")
    known = db.label_values()
    for key, values in options.labels.items():
        if key not in known:
            raise RequestError(
                f"options.labels[{key}]", f"unknown label; labels: {', '.join(known)}"
            )
        for value in values:
            if value not in known[key]:
                raise RequestError(f"options.labels[{key}]", f"unknown value {value!r}")
    for i, clip in enumerate(options.exclude_clips):
        if clip not in db.clip_names:
            raise RequestError(
                f"options.exclude_clips[{i}]", f"unknown clip {clip!r}", not_found=True
            )
    fps = options.fps
    if fps is not None and (
        isinstance(fps, bool) or not isinstance(fps, (int, float, np.floating))
        or not np.isfinite(fps) or not MIN_FPS <= fps <= MAX_FPS
    ):
        raise RequestError(
            "options.fps", f"must be a frame rate in [{MIN_FPS:g}, {MAX_FPS:g}], got {fps}"
        )
    if skeleton is not None:
        check_skeleton(db, skeleton, joint_map)
    J = db.num_joints if skeleton is None else skeleton.num_joints
    prev = -np.inf
    for i, k in enumerate(keyframes):
        f = f"keyframes[{i}]"
        t = k.time_s
        if not np.isfinite(t):
            raise RequestError(f"{f}.time_s", f"must be finite, got {t}")
        if t <= prev:
            raise RequestError(f"{f}.time_s", f"times must increase: {t} after {prev}")
        if i and round((t - prev) * db.fps) < 1:
            raise RequestError(
                f"{f}.time_s", f"less than one frame ({1 / db.fps:.4f} s) after the previous key"
            )
        if i and fps is not None and round((t - prev) * fps) < 1:
            raise RequestError(
                f"{f}.time_s", f"less than one output frame ({1 / fps:.4f} s) after the "
                "previous key"
            )
        if i and t - prev > MAX_GAP_S:
            raise RequestError(f"{f}.time_s", f"gap of {t - prev:.1f} s exceeds {MAX_GAP_S:.0f} s")
        prev = t
        if (k.clip is None) == (k.pose is None):
            raise RequestError(f, "give either a database frame (clip + frame) or a pose")
        if k.clip is not None:
            if k.clip not in db.clip_names:
                raise RequestError(f"{f}.clip", f"unknown clip {k.clip!r}", not_found=True)
            c = db.clip_index(k.clip)
            n = int(db.clip_stops[c] - db.clip_starts[c])
            if k.frame is None or not 0 <= int(k.frame) < n:
                raise RequestError(
                    f"{f}.frame",
                    f"frame {k.frame} out of range [0, {n}) for clip {k.clip!r}",
                    not_found=True,
                )
        else:
            assert k.pose is not None
            r = np.asarray(k.pose.local_rotations, dtype=np.float64)
            p = np.asarray(k.pose.root_position, dtype=np.float64)
            rf, pf = f"{f}.pose.local_rotations_wxyz", f"{f}.pose.root_position_m"
            if r.shape != (J, 4):
                raise RequestError(rf, f"expected shape ({J}, 4), got {r.shape}")
            if p.shape != (3,):
                raise RequestError(pf, f"expected shape (3,), got {p.shape}")
            if not np.all(np.isfinite(p)):
                raise RequestError(pf, "contains NaN or Inf")
            if np.abs(p).max() > MAX_POSITION_M:
                raise RequestError(pf, "farther than 10 km from the origin")
            if not np.all(np.isfinite(r)):
                raise RequestError(rf, "contains NaN or Inf")
            bad = np.flatnonzero(np.abs(np.linalg.norm(r, axis=-1) - 1.0) > 1e-3)
            if bad.size:
                raise RequestError(f"{rf}[{int(bad[0])}]", "not a unit quaternion")
        if k.placement is not None:
            pl = k.placement
            for name in ("x_m", "z_m", "heading_rad"):
                v = getattr(pl, name)
                if not np.isfinite(v):
                    raise RequestError(f"{f}.placement.{name}", f"must be finite, got {v}")
            for name in ("x_m", "z_m"):
                if abs(getattr(pl, name)) > 1e4:
                    raise RequestError(
                        f"{f}.placement.{name}", "farther than 10 km from the origin"
                    )




def check_skeleton(
    db: Database, skeleton: Skeleton, joint_map: Mapping[str, Any] | None = None
) -> None:
    """:class:`RequestError` (field ``skeleton``, or ``joint_map`` for bad overrides) unless
    the explicit poses' skeleton has the database's joint topology or maps onto the humanoid
    roles, and sensible bone offsets: finite, within 10 km, and legs of at least 1 mm (the
    search measures poses in leg lengths)."""
    roles = db.roles
    if skeleton.topology_key() != db.skeleton.topology_key():
        try:
            roles = find_joint_map(skeleton, joint_map).joint_roles()
        except RigMapError as e:
            raise RequestError("joint_map" if joint_map else "skeleton", str(e)) from None
    elif joint_map:
        check_own_rig_map(skeleton, joint_map)
    off = np.asarray(skeleton.offsets, dtype=np.float64)
    if not np.all(np.isfinite(off)):
        raise RequestError("skeleton", "rest offsets contain NaN or Inf")
    if off.size and np.abs(off).max() > MAX_POSITION_M:
        raise RequestError("skeleton", "rest offsets longer than 10 km")
    leg = leg_length(off, roles)
    if not leg >= MIN_LEG_M:
        raise RequestError(
            "skeleton", f"rest offsets give a leg of {leg:.3g} m (at least 1 mm needed)"
        )


def check_own_rig_map(skeleton: Skeleton, joint_map: Mapping[str, Any]) -> None:
    """:class:`RequestError` (field ``joint_map``) unless the overrides sent with a skeleton of
    the database's own topology name joints it has and agree with the roles the database
    already gives them: that rig is searched and blended with the database's own roles, so
    a different map could not be honoured and is refused rather than ignored."""
    try:
        own = find_joint_map(skeleton).as_names(skeleton)
        sent = find_joint_map(skeleton, joint_map).as_names(skeleton)
    except RigMapError as e:
        raise RequestError("joint_map", str(e)) from None
    differ = [r for r in joint_map if sent.get(r) != own.get(r)]
    if differ:
        raise RequestError(
            "joint_map",
            "the skeleton has the database's own topology, whose roles are fixed; "
            + "; ".join(f"{r} is {own.get(r)!r} there, not {sent.get(r)!r}" for r in differ),
        )


def allowed_frames(db: Database, options: SynthesisOptions) -> NDArray[np.bool_] | None:
    """``(N,)`` bool: the database frames a request may use, its ``exclude_clips`` out
    (None: all of them)."""
    if not options.exclude_clips:
        return None
    allowed = np.ones(db.num_frames, dtype=bool)
    for name in options.exclude_clips:
        c = db.clip_index(name)
        allowed[int(db.clip_starts[c]) : int(db.clip_stops[c])] = False
    return allowed
