"""BVH reader and writer.

The header (a few hundred lines) is parsed token by token; the MOTION block, which is
nearly all of the file, is parsed in one vectorized call. Channels may come in any order on
any joint (the Bandai files carry six on every joint); the rotation order is the order of the
rotation channels (intrinsic, ``Zrotation Xrotation Yrotation`` means ``Rz Rx Ry``).

Converted on read to the ``dmg`` conventions: metres (``metres_per_unit``, guessed from the
skeleton's size when not given), Y-up (``up="Z"`` rotates a Z-up file), w-first quaternions.
"""

from __future__ import annotations

import io
import logging
import os
import re
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dmg.io import numparse
from dmg.io.atomic import atomic_write
from dmg.io.errors import (
    MAX_ANGLE_DEG,
    MotionFormatError,
    check_fps,
    check_metres,
    check_size,
    parse_float,
)
from dmg.motion import rotations as rot
from dmg.motion.jit import Kernel
from dmg.motion.skeleton import Motion, Skeleton, SourceUnits

log = logging.getLogger(__name__)

MAX_DEPTH = 128
_AXIS = {"X": 0, "Y": 1, "Z": 2}
# Z-up -> Y-up: rotate -90 degrees about X, so +Z becomes +Y and +Y becomes -Z.
_Z_TO_Y = rot.from_axis_angle(np.array([1.0, 0.0, 0.0]), np.array(-np.pi / 2))


def _tokens(header: str) -> list[tuple[str, int]]:
    out: list[tuple[str, int]] = []
    for lineno, line in enumerate(header.splitlines(), start=1):
        out.extend((tok, lineno) for tok in line.split())
    return out


def _nice_rate(fps: float) -> float:
    # "Frame Time: 0.0333333" means 30 fps; keep 30.00003 from leaking into every output.
    nice = round(fps)
    return float(nice) if nice > 0 and abs(fps - nice) < 1e-4 * fps else fps


def _guess_metres_per_unit(rest_extent: float) -> float:
    # A human is 1-2.5 m tall: tens to hundreds of units means centimetres.
    return 0.01 if rest_extent > 10.0 else 1.0


_Hierarchy = tuple[
    list[str], list[int], list[list[float]], dict[int, list[float]], list[list[str]]
]
_HIERARCHIES: dict[str, _Hierarchy] = {}


def _parse_hierarchy(path: str, header: str, header_lines: int) -> _Hierarchy:
    """``(names, parents, offsets, end_sites, channels)`` of a BVH header (source units);
    treat the result as read-only, it is shared between files with the same header."""
    toks = _tokens(header)
    if not toks or toks[0][0] != "HIERARCHY":
        raise MotionFormatError(path, toks[0][1] if toks else 1, "file must start with HIERARCHY")
    names: list[str] = []
    parents: list[int] = []
    offsets: list[list[float]] = []
    end_sites: dict[int, list[float]] = {}
    channels: list[list[str]] = []
    stack: list[int] = []  # joint index per open brace; -2 for an End Site
    pending: tuple[str, int] | None = None  # ("joint", parent) or ("end", parent)
    i = 1
    while i < len(toks):
        tok, line = toks[i]
        if tok in ("ROOT", "JOINT"):
            if tok == "ROOT" and (stack or names):
                raise MotionFormatError(path, line, "only one ROOT hierarchy is supported")
            if tok == "JOINT" and not stack:
                raise MotionFormatError(path, line, "JOINT outside of any joint's braces")
            if i + 1 >= len(toks):
                raise MotionFormatError(path, line, f"{tok} without a name")
            name = toks[i + 1][0]
            parent = stack[-1] if stack else -1
            if parent == -2:
                raise MotionFormatError(path, line, "JOINT inside an End Site")
            pending = (name, parent)
            i += 2
        elif tok == "End":
            if i + 1 >= len(toks) or toks[i + 1][0] != "Site":
                raise MotionFormatError(path, line, "expected 'End Site'")
            if not stack or stack[-1] < 0:
                raise MotionFormatError(path, line, "End Site outside of a joint")
            pending = ("\0end", stack[-1])
            i += 2
        elif tok == "{":
            if pending is None:
                raise MotionFormatError(path, line, "'{' without a ROOT, JOINT or End Site")
            if len(stack) >= MAX_DEPTH:
                raise MotionFormatError(path, line, f"nesting deeper than {MAX_DEPTH} levels")
            name, parent = pending
            pending = None
            if name == "\0end":
                stack.append(-2)
                end_sites[parent] = [np.nan] * 3
            else:
                names.append(name)
                parents.append(parent)
                offsets.append([np.nan] * 3)
                channels.append([])
                stack.append(len(names) - 1)
            i += 1
        elif tok == "}":
            if not stack:
                raise MotionFormatError(path, line, "unbalanced braces: '}' without '{'")
            stack.pop()
            i += 1
        elif tok == "OFFSET":
            if not stack:
                raise MotionFormatError(path, line, "OFFSET outside of a joint")
            if i + 3 >= len(toks):
                raise MotionFormatError(path, line, "OFFSET needs three numbers")
            vals = [parse_float(path, toks[i + k][0], toks[i + k][1], "OFFSET") for k in (1, 2, 3)]
            if max(abs(v) for v in vals) > 1e7:  # 10 km in millimetres, the smallest unit
                raise MotionFormatError(path, line, f"OFFSET {vals} is out of range (|x| <= 1e7)")
            if stack[-1] == -2:
                # The End Site's owner is the innermost joint below it on the stack.
                owner = next(s for s in reversed(stack) if s >= 0)
                end_sites[owner] = vals
            else:
                offsets[stack[-1]] = vals
            i += 4
        elif tok == "CHANNELS":
            if not stack or stack[-1] < 0:
                raise MotionFormatError(path, line, "CHANNELS outside of a joint")
            if i + 1 >= len(toks):
                raise MotionFormatError(path, line, "CHANNELS without a count")
            try:
                n = int(toks[i + 1][0])
            except ValueError:
                raise MotionFormatError(
                    path, line, f"CHANNELS count must be an integer, got {toks[i + 1][0]!r}"
                ) from None
            if not 0 <= n <= 6 or i + 2 + n > len(toks):
                raise MotionFormatError(path, line, f"CHANNELS count {n} is invalid")
            chans = [t for t, _ in toks[i + 2 : i + 2 + n]]
            for c in chans:
                if len(c) != 9 or c[0] not in _AXIS or c[1:] not in ("position", "rotation"):
                    raise MotionFormatError(path, line, f"unknown channel {c!r}")
            if len(set(chans)) != len(chans):
                raise MotionFormatError(path, line, f"repeated channel in {chans}")
            channels[stack[-1]] = chans
            i += 2 + n
        else:
            raise MotionFormatError(path, line, f"unexpected token {tok!r} in HIERARCHY")
    if stack:
        raise MotionFormatError(
            path, header_lines + 1, f"unbalanced braces: {len(stack)} '{{' not closed"
        )
    if not names:
        raise MotionFormatError(path, 1, "no joints in HIERARCHY")
    for j, off in enumerate(offsets):
        if np.isnan(off[0]):
            raise MotionFormatError(path, 0, f"joint {names[j]!r} has no OFFSET")
    return names, parents, offsets, end_sites, channels


@dataclass(frozen=True)
class _Plan:
    """Where a header's channels go, worked out once per header (see :func:`_plan_of`)."""

    pos_joints: NDArray[np.intp]  # per position channel: joint, axis, data column
    pos_axes: NDArray[np.intp]
    pos_cols: NDArray[np.intp]
    has_pos: NDArray[np.bool_]  # (J,) joints with any position channel
    orders: list[str]  # (J,) rotation order per joint, padded to three axes
    # Per rotation order: the order, its joints, their columns and the order's axes (3,).
    rot_groups: list[tuple[str, NDArray[np.intp], NDArray[np.intp], NDArray[np.int64]]]
    rot_col: NDArray[np.bool_]  # (width,) rotation channel
    limit: NDArray[np.float64]  # (width,) largest |value| accepted per column
    padded: bool  # some joint has fewer than three rotation channels (column -1 is zero)


_PLANS: dict[tuple[tuple[str, ...], ...], _Plan] = {}


def _plan_of(channels: list[list[str]]) -> _Plan:
    """The channel plan of a header's ``channels`` (cached: a dataset shares a few)."""
    key = tuple(tuple(c) for c in channels)
    hit = _PLANS.get(key)
    if hit is not None:
        return hit
    pos: list[tuple[int, int, int]] = []
    has_pos = np.zeros(len(channels), dtype=bool)
    orders: list[str] = []
    groups: dict[str, tuple[list[int], list[list[int]]]] = {}  # order -> (joints, columns)
    col = 0
    for j, chans in enumerate(channels):
        order = ""
        joint_cols = []
        for c in chans:
            if c.endswith("position"):
                pos.append((j, _AXIS[c[0]], col))
                has_pos[j] = True
            else:
                order += c[0].lower()
                joint_cols.append(col)
            col += 1
        if len(order) < 3:
            # Fewer than three rotation channels: pad with zero angles on the missing axes.
            missing = [a for a in "zyx" if a not in order]
            joint_cols += [-1] * len(missing)
            order += "".join(missing)
        orders.append(order)
        group = groups.setdefault(order, ([], []))
        group[0].append(j)
        group[1].append(joint_cols)
    p = np.array(pos, dtype=np.intp).reshape(-1, 3)
    rot_col = np.array([not c.endswith("position") for chans in channels for c in chans], bool)
    plan = _Plan(
        pos_joints=p[:, 0], pos_axes=p[:, 1], pos_cols=p[:, 2], has_pos=has_pos, orders=orders,
        rot_groups=[(o, np.array(j, np.intp), np.array(c, np.intp),
                     np.array([_AXIS[a] for a in o.upper()], np.int64))
                    for o, (j, c) in groups.items()],
        rot_col=rot_col, limit=np.where(rot_col, MAX_ANGLE_DEG, 1e7),
        padded=any(-1 in jc for _, cols in groups.values() for jc in cols),
    )
    if len(_PLANS) >= 32:
        _PLANS.pop(next(iter(_PLANS)))
    _PLANS[key] = plan
    return plan


def _motion_line(raw: bytes) -> tuple[int, int] | None:
    """``(start, end)`` of the first line that reads ``MOTION`` (spaces or tabs around it,
    a CR before its newline), as ``re.search(rb"^[ \\t]*MOTION[ \\t]*\\r?$", raw,
    re.MULTILINE)`` spans it, or ``None``: found with ``bytes.find`` (the regex tried every
    line start of the header, 30 us a file)."""
    at = raw.find(b"MOTION")
    while at >= 0:
        start = at
        while start > 0 and raw[start - 1] in b" \t":
            start -= 1
        if start == 0 or raw[start - 1] == 10:
            end = at + 6
            while end < len(raw) and raw[end] in b" \t":
                end += 1
            if end < len(raw) and raw[end] == 13:
                end += 1
            if end == len(raw) or raw[end] == 10:
                return start, end
        at = raw.find(b"MOTION", at + 1)
    return None


def read_bvh(
    path: str | os.PathLike[str],
    *,
    metres_per_unit: float | None = None,
    up: str = "Y",
    dtype: type = np.float32,
) -> Motion:
    """Read a BVH file into a :class:`Motion` in metres, Y-up.

    metres_per_unit: the file's length unit in metres (``None``: 0.01 when the rest skeleton
    spans more than 10 units, else 1). up: the file's up axis, ``"Y"`` or ``"Z"``.
    Raises :class:`MotionFormatError` naming the file, line and problem.
    """
    path = os.fspath(path)
    try:
        with open(path, "rb") as f:  # (a Path per file cost more than reading small files)
            raw = f.read()
    except OSError as e:
        raise MotionFormatError(path, 0, f"cannot read: {e.strerror}") from None
    m = _motion_line(raw)
    if m is None:
        raise MotionFormatError(path, 0, "no MOTION section")
    try:
        header = raw[: m[0]].decode("utf-8")
    except UnicodeDecodeError:
        header = raw[: m[0]].decode("latin-1")
    header_lines = header.count("\n")

    # ---- hierarchy -------------------------------------------------------------------------
    # A dataset's files share a few headers (3 distinct among dataset 2's 2,601): parse each
    # once per process. Errors are not cached; they name the file being read.
    key = header
    hit = _HIERARCHIES.get(key)
    if hit is None:
        hit = _parse_hierarchy(path, header, header_lines)
        if len(_HIERARCHIES) >= 32:
            _HIERARCHIES.pop(next(iter(_HIERARCHIES)))
        _HIERARCHIES[key] = hit
    names, parents, offsets, end_sites, channels = hit

    # ---- motion header ---------------------------------------------------------------------
    # The two lines after MOTION, then the body: a view of it (split() made two copies).
    eol = [m[1]]
    for _ in range(3):
        nl = raw.find(b"\n", eol[-1] + (len(eol) > 1))
        eol.append(len(raw) if nl < 0 else nl)
    frames_line = raw[eol[1] + 1 : eol[2]].decode("latin-1").strip() if eol[1] < len(raw) \
        else ""
    time_line = raw[eol[2] + 1 : eol[3]].decode("latin-1").strip() if eol[2] < len(raw) \
        else ""
    body = memoryview(raw)[eol[3] + 1 :]  # no copy for the compiled reader
    motion_line = header_lines + 1
    fm = re.fullmatch(r"Frames:\s*(\S+)", frames_line)
    if fm is None:
        raise MotionFormatError(path, motion_line + 1, f"expected 'Frames: N', got {frames_line!r}")
    try:
        n_frames = int(fm.group(1))
    except ValueError:
        raise MotionFormatError(
            path, motion_line + 1, f"frame count {fm.group(1)!r} is not an integer"
        ) from None
    tm = re.fullmatch(r"Frame\s+Time:\s*(\S+)", time_line)
    if tm is None:
        raise MotionFormatError(
            path, motion_line + 2, f"expected 'Frame Time: T', got {time_line!r}"
        )
    frame_time = parse_float(path, tm.group(1), motion_line + 2, "Frame Time")
    if frame_time <= 0:
        raise MotionFormatError(
            path, motion_line + 2, f"Frame Time must be positive, got {frame_time}"
        )
    # 1 / 5e-324 overflows a float: compare the frame time instead of dividing first.
    fps = 1.0 / frame_time if frame_time > 1e-9 else float("inf")
    check_fps(path, fps, motion_line + 2, f"Frame Time {frame_time:.6g}")
    first_data_line = motion_line + 3
    check_size(path, n_frames, len(names), len(raw), motion_line + 1)

    width = sum(len(c) for c in channels)
    fast = numparse.parse_table(body) if numparse.worth(len(body)) else None
    text = b"" if fast is not None else bytes(body)
    if b"\r" in text or b"\t" in text:
        text = text.replace(b"\r", b" ").replace(b"\t", b" ")
    if fast is not None:
        data = fast
    elif text and not text.isspace():  # (isspace stops at the first number; strip copies)
        try:
            data = np.loadtxt(io.BytesIO(text), dtype=np.float64, ndmin=2, comments=None)
        except ValueError as e:
            msg = str(e)
            rm = re.search(r"row (\d+)", msg)
            cm = re.search(r"changed from (\d+) to (\d+)", msg)
            # loadtxt counts rows from 1 in "columns changed" but from 0 in "could not convert".
            row = int(rm.group(1)) - (1 if cm else 0) if rm else 0
            line = first_data_line + row
            if cm:
                msg = (
                    f"frame has {cm.group(2)} values but earlier frames have {cm.group(1)}"
                    f" (channels need {width})"
                )
            raise MotionFormatError(path, line, f"bad MOTION data: {msg}") from None
    else:
        data = np.zeros((0, width))
    if data.shape[0] != n_frames:
        raise MotionFormatError(
            path, motion_line + 1, f"Frames: says {n_frames} but the file has {data.shape[0]} rows"
        )
    if n_frames == 0:
        raise MotionFormatError(path, motion_line + 1, "no frames")
    if data.shape[1] != width:
        raise MotionFormatError(
            path,
            first_data_line,
            f"{data.shape[1]} values per frame but the CHANNELS declare {width}",
        )
    plan = _plan_of(channels)
    # Any unit: 1e7 is 10 km in millimetres; angles are bounded tighter below.
    limit = plan.limit
    # One pass for the common case (NaN fails the comparison too); the messages after it.
    if not (np.abs(data) <= limit).all():
        bad = ~np.isfinite(data)
        if bad.any():
            r, c = np.argwhere(bad)[0]
            raise MotionFormatError(
                path, first_data_line + int(r), f"non-finite value {data[r, c]} in column {c + 1}"
            )
        r, c = np.argwhere(np.abs(data) > limit)[0]
        what = "angle" if plan.rot_col[c] else "position"
        raise MotionFormatError(
            path, first_data_line + int(r),
            f"{what} {data[r, c]:.6g} in column {c + 1} is out of range (|x| <= {limit[c]:g})",
        )

    # ---- channels -> rotations and translations (loop over joints) -------------------------
    J = len(names)
    parents_arr = np.array(parents, dtype=np.int32)
    # Rotations in float32 when that is what is returned (half the memory traffic; the
    # error, ~1e-7, is float32's own), else float64.
    work = np.float32 if np.dtype(dtype) == np.float32 else np.float64
    lrot = np.empty((n_frames, J, 4), dtype=work)
    off = np.array(offsets, dtype=np.float64)  # (J, 3) source units
    # Per joint translation statistics from the position columns alone: the (F, J, 3)
    # translations are built only where a clip needs them (a chain to bake, below).
    pos = data[:, plan.pos_cols]  # (F, P)
    lo, hi = pos.min(axis=0, initial=np.inf), pos.max(axis=0, initial=-np.inf)
    col_spread = np.zeros((J, 3))
    col_spread[plan.pos_joints, plan.pos_axes] = hi - lo
    static_offsets = off.copy()
    # np.mean's own two steps (its wrapper cost more than the sum of a clip's columns).
    static_offsets[plan.pos_joints, plan.pos_axes] = np.add.reduce(pos, axis=0) / n_frames
    has_pos = plan.has_pos
    orders = plan.orders
    # One Euler conversion per rotation order, over all joints that use it at once.
    padded = np.concatenate([data, np.zeros((n_frames, 1))], axis=1) if plan.padded else data
    compiled = work == np.float32 and _EULER.ready  # the same bits (tests/test_build_kernels)
    for order, joints, cols, axes in plan.rot_groups:
        angles_deg = padded[:, cols]  # (F, joints, 3); -1 picks the zero column
        if compiled:
            half = (angles_deg * (np.pi / 360.0)).astype(np.float32)
            _EULER(np.cos(half), np.sin(half), axes, joints, lrot)
        else:
            lrot[:, joints] = euler_deg_to_quat(angles_deg, order, work)

    # The motion root: the first joint whose translation changes over the clip.
    spread = col_spread.max(axis=-1)  # (J,) source units
    scale = max(1.0, float(np.abs(off).max()), float(np.abs(lo).max(initial=0.0)),
                float(np.abs(hi).max(initial=0.0)))
    moving = np.flatnonzero(has_pos & (spread > 1e-9 * scale))
    root = int(moving[0]) if moving.size else 0
    chain = _single_child_chain(parents_arr, int(moving[-1])) if moving.size > 1 else []
    if chain and set(moving.tolist()) <= set(chain):
        # Several animated translations on a chain of single-child joints above the hips
        # (Bandai's joint_Root carries root motion in some clips): bake the chain into its
        # deepest joint, so there is one motion root and the helpers above it are static.
        root = int(moving[-1])
        lrot, ltrans = _bake_chain(lrot, _translations(data, plan, off), off, chain)
        static_offsets = ltrans.mean(axis=0)
        root_trans = ltrans[:, root]
    else:
        root_trans = _translations(data, plan, off, root)
    static_offsets[root] = off[root]
    others = np.array(sorted(set(moving.tolist()) - {root, *chain}), dtype=np.int64)
    if others.size:
        # Translations that wobble (numerical noise in exported files) are kept as the mean.
        worst = others[np.argmax(spread[others])]
        log.debug(
            "%s: translation of %d joints varies (max %.3g units on %s), using mean",
            path,
            others.size,
            spread[worst],
            names[worst],
        )

    rest_g = static_offsets.copy()  # rest pose: identity rotations, so offsets just add up
    for j in range(1, J):
        rest_g[j] += rest_g[parents_arr[j]]
    extent = float(np.ptp(rest_g, axis=0).max())
    if metres_per_unit is None:
        metres_per_unit = _guess_metres_per_unit(extent)
    s = float(metres_per_unit)
    root_pos = root_trans * s
    static_offsets = static_offsets * s
    check_metres(path, static_offsets, 1, "OFFSET")
    check_metres(path, root_pos, first_data_line, "root position")
    if J > 1 and np.abs(static_offsets[np.arange(J) != root]).max() < 1e-6:  # under 1 um
        raise MotionFormatError(path, 1, "every joint OFFSET is zero (the skeleton has no size)")
    ends = np.full((J, 3), np.nan)
    for j, end in end_sites.items():
        ends[j] = np.array(end) * s

    if up.upper() == "Z":
        # Change of basis on every joint: q' = c q c^-1, v' = c v.
        lrot = rot.mul(rot.mul(_Z_TO_Y, lrot), rot.conj(_Z_TO_Y))
        static_offsets = rot.rotate(_Z_TO_Y, static_offsets)
        ends = rot.rotate(_Z_TO_Y, ends)
        root_pos = rot.rotate(_Z_TO_Y, root_pos)
    elif up.upper() != "Y":
        raise ValueError(f"up must be 'Y' or 'Z', got {up!r}")

    skel = Skeleton(
        names=tuple(names),
        parents=parents_arr,
        offsets=static_offsets,
        root=root,
        end_sites=ends,
        rotation_orders=tuple(orders),
    )
    return Motion(
        skeleton=skel,
        local_rotations=_normalized(lrot).astype(dtype, copy=False),
        root_positions=root_pos.astype(dtype, copy=False),
        fps=_nice_rate(fps),
        name=os.path.splitext(os.path.basename(path))[0],
        source=path,
        units=SourceUnits(metres_per_unit=s, angles="deg", up=up.upper(), format="bvh"),
    )


def _translations(
    data: NDArray[np.float64], plan: _Plan, offsets: NDArray[np.float64], joint: int | None = None
) -> NDArray[np.float64]:
    """Local translations ``(F, J, 3)`` source units from the MOTION ``data (F, width)``:
    the position channels where a joint has them, its OFFSET elsewhere; ``(F, 3)`` of one
    ``joint`` only."""
    F = data.shape[0]
    if joint is None:
        out = np.repeat(offsets[None], F, axis=0)
        out[:, plan.pos_joints, plan.pos_axes] = data[:, plan.pos_cols]
        return out
    one = np.repeat(offsets[joint][None], F, axis=0)
    mine = plan.pos_joints == joint
    one[:, plan.pos_axes[mine]] = data[:, plan.pos_cols[mine]]
    return one


def euler_deg_to_quat(
    angles_deg: NDArray[np.float64], order: str, dtype: type = np.float64
) -> NDArray[Any]:
    """Unit quaternions ``(..., 4)`` of intrinsic Euler angles ``(..., 3)`` degrees in
    ``order`` (``"zxy"``: ``R = Rz Rx Ry``), as :func:`dmg.motion.rotations.from_euler`,
    computed in ``dtype`` (float32: numpy's float32 sine and cosine are ~15x faster than
    its float64 ones here, and float32 is what an index stores).

    The product of the three elementary quaternions written out over contiguous component
    arrays: the reader's hot path, where scipy's general ``from_euler`` cost as much as
    parsing the text (0.22 s of a 1.4 s single-core read of 27k frames)."""
    half: NDArray[Any] = (
        np.moveaxis(np.asarray(angles_deg, np.float64), -1, 0) * (np.pi / 360.0)
    ).astype(dtype)
    c, s = np.cos(half), np.sin(half)  # (3, ...) each
    axes = [_AXIS[a.upper()] for a in order]
    # q = (w, v) starts as the first elementary rotation; multiply by the others in turn.
    w = c[0]
    v = [np.zeros_like(w) for _ in range(3)]
    v[axes[0]] = s[0]
    for k in (1, 2):
        # (w, v) * (cb, sb e_a) = (w cb - sb v_a, cb v + w sb e_a + sb v x e_a)
        a, cb, sb = axes[k], c[k], s[k]
        b1, b2 = (a + 1) % 3, (a + 2) % 3  # v x e_a: +v[b2] on b1, -v[b1] on b2
        nw = w * cb - sb * v[a]
        nv = [vi * cb for vi in v]
        nv[a] += w * sb
        nv[b1] += sb * v[b2]
        nv[b2] -= sb * v[b1]
        w, v = nw, nv
    return np.stack([w, *v], axis=-1)


def _euler_into(c: Any, s: Any, axes: Any, joints: Any, out: Any) -> None:
    """``out[:, joints] =`` :func:`euler_deg_to_quat` from the half angles' cosines and
    sines ``c, s (F, G, 3)`` float32 (numpy's, so their bits) about ``axes (3,)``, into
    ``out (F, J, 4)`` float32: the same float32 operations in the same order, one pass
    (the numpy form was about 30 small array operations per file, 12% of a build's
    per-file time on dataset 2's 130-frame clips). Compiled: :data:`_EULER`."""
    a0 = axes[0]
    v = np.zeros(3, np.float32)
    nv = np.zeros(3, np.float32)
    for f in range(c.shape[0]):
        for g in range(c.shape[1]):
            w = c[f, g, 0]
            v[0] = 0.0
            v[1] = 0.0
            v[2] = 0.0
            v[a0] = s[f, g, 0]
            for k in range(1, 3):
                a = axes[k]
                cb = c[f, g, k]
                sb = s[f, g, k]
                b1 = (a + 1) % 3
                b2 = (a + 2) % 3
                nw = w * cb - sb * v[a]
                for i in range(3):
                    nv[i] = v[i] * cb
                nv[a] = nv[a] + w * sb
                nv[b1] = nv[b1] + sb * v[b2]
                nv[b2] = nv[b2] - sb * v[b1]
                w = nw
                for i in range(3):
                    v[i] = nv[i]
            j = joints[g]
            out[f, j, 0] = w
            out[f, j, 1] = v[0]
            out[f, j, 2] = v[1]
            out[f, j, 3] = v[2]


def _normalize_f32(q: Any, out: Any) -> None:
    """``out =`` :func:`dmg.motion.rotations.normalize` of ``q (F, J, 4)`` float32, in its
    float32 operations and order (square, sum from the first component, square root, the
    1e-12 floor, divide). Compiled: :data:`_NORMALIZE`."""
    eps = np.float32(1e-12)
    for f in range(q.shape[0]):
        for j in range(q.shape[1]):
            n = q[f, j, 0] * q[f, j, 0]
            n = n + q[f, j, 1] * q[f, j, 1]
            n = n + q[f, j, 2] * q[f, j, 2]
            n = n + q[f, j, 3] * q[f, j, 3]
            n = np.sqrt(n)
            if not n >= eps:  # np.maximum: NaN stays NaN
                n = n if n != n else eps
            for i in range(4):
                out[f, j, i] = q[f, j, i] / n


_EULER = Kernel(_euler_into, lambda t: t.none(t.float32[:, :, :], t.float32[:, :, :],
                                               t.int64[:], t.intp[:], t.float32[:, :, :]))
_NORMALIZE = Kernel(_normalize_f32, lambda t: t.none(t.float32[:, :, ::1],
                                                     t.float32[:, :, ::1]))


def _normalized(q: NDArray[Any]) -> NDArray[Any]:
    """:func:`dmg.motion.rotations.normalize` of ``q (F, J, 4)``, compiled for float32
    where the reader's kernels are loaded (:func:`warm`)."""
    if q.dtype == np.float32 and _NORMALIZE.ready and q.ndim == 3:
        q = np.ascontiguousarray(q)
        out = np.empty_like(q)
        _NORMALIZE(q, out)
        return out
    return rot.normalize(q)


def warm() -> None:
    """Compile (or load from numba's cache) the reader's kernels in this process: the MOTION
    text (:mod:`dmg.io.numparse`) and the Euler angles."""
    numparse.warm()
    _EULER.compiled()
    _NORMALIZE.compiled()


def _single_child_chain(parents: NDArray[np.int32], j: int) -> list[int]:
    """``[0, ..., j]`` if every proper ancestor of ``j`` has exactly one child, else ``[]``."""
    chain = [j]
    while parents[chain[-1]] >= 0:
        p = int(parents[chain[-1]])
        if np.count_nonzero(parents == p) != 1:
            return []
        chain.append(p)
    return chain[::-1]


def _bake_chain(
    lrot: NDArray[Any],
    ltrans: NDArray[np.float64],
    rest: NDArray[np.float64],
    chain: list[int],
) -> tuple[NDArray[Any], NDArray[np.float64]]:
    """Move the animation of ``chain[:-1]`` into ``chain[-1]``; the ancestors become static
    (identity rotation, rest offset) and the global transform of every joint is unchanged."""
    lrot = lrot.copy()
    ltrans = ltrans.copy()
    grot = lrot[:, chain[0]]
    gpos = ltrans[:, chain[0]]
    for j in chain[1:]:
        gpos = rot.rotate(grot, ltrans[:, j]) + gpos
        grot = rot.mul(grot, lrot[:, j])
    static = np.zeros(3)
    for a in chain[:-1]:
        lrot[:, a] = rot.identity()
        ltrans[:, a] = rest[a]
        static = static + rest[a]
    lrot[:, chain[-1]] = grot
    ltrans[:, chain[-1]] = gpos - static
    return lrot, ltrans


def _channel_layout(skel: Skeleton) -> list[tuple[bool, str]]:
    """Per joint: (has position channels, rotation order)."""
    orders = skel.rotation_orders or tuple("zyx" for _ in skel.names)
    return [(j == 0 or j == skel.root, orders[j]) for j in range(skel.num_joints)]


def write_bvh(
    path: str | os.PathLike[str],
    motion: Motion,
    *,
    metres_per_unit: float | None = None,
    up: str | None = None,
) -> None:
    """Write ``motion`` as BVH, atomically.

    Units and up axis default to the motion's source (``motion.units``), so a file read and
    written back looks like the original. Position channels go on joint 0 and the motion root;
    rotations use each joint's source order (ZYX when unknown).
    """
    skel = motion.skeleton
    if metres_per_unit is None:
        # Readers of BVH guess cm or m from a human-sized skeleton; other units (ASF's
        # 0.45 in, a USD stage in inches) would not survive that guess, so they are written
        # in centimetres.
        src = motion.units
        keep = src.format == "bvh" or (src.format == "usd" and src.metres_per_unit in (1.0, 0.01))
        metres_per_unit = src.metres_per_unit if keep else 0.01
    s = float(metres_per_unit)
    up = (up or motion.units.up or "Y").upper()
    lrot = np.asarray(motion.local_rotations, dtype=np.float64)
    offsets = skel.offsets.copy()
    ends = np.array(skel.end_sites, dtype=np.float64)
    root_pos = np.asarray(motion.root_positions, dtype=np.float64)
    if up == "Z":
        to_z = rot.conj(_Z_TO_Y)
        lrot = rot.mul(rot.mul(to_z, lrot), rot.conj(to_z))
        offsets = rot.rotate(to_z, offsets)
        ends = rot.rotate(to_z, ends)
        root_pos = rot.rotate(to_z, root_pos)
    offsets /= s
    ends /= s
    root_pos = root_pos / s
    layout = _channel_layout(skel)
    F = motion.num_frames

    lines = ["HIERARCHY"]
    children: list[list[int]] = [[] for _ in skel.names]
    for j, p in enumerate(skel.parents):
        if p >= 0:
            children[p].append(j)

    def emit(j: int, depth: int) -> None:
        pad = "\t" * depth
        kind = "ROOT" if j == 0 else "JOINT"
        lines.append(f"{pad}{kind} {skel.names[j]}")
        lines.append(f"{pad}{{")
        o = offsets[j]
        lines.append(f"{pad}\tOFFSET {o[0]:.6f} {o[1]:.6f} {o[2]:.6f}")
        has_pos, order = layout[j]
        chans = (["Xposition", "Yposition", "Zposition"] if has_pos else []) + [
            f"{a.upper()}rotation" for a in order
        ]
        lines.append(f"{pad}\tCHANNELS {len(chans)} {' '.join(chans)}")
        for c in children[j]:
            emit(c, depth + 1)
        if not children[j] or not np.isnan(ends[j, 0]):
            e = ends[j] if not np.isnan(ends[j, 0]) else np.zeros(3)
            lines.append(f"{pad}\tEnd Site")
            lines.append(f"{pad}\t{{")
            lines.append(f"{pad}\t\tOFFSET {e[0]:.6f} {e[1]:.6f} {e[2]:.6f}")
            lines.append(f"{pad}\t}}")
        lines.append(f"{pad}}}")

    # Iterative emission would be needed only for absurdly deep skeletons; readers cap depth.
    emit(0, 0)
    lines.append("MOTION")
    lines.append(f"Frames: {F}")
    lines.append(f"Frame Time: {1.0 / motion.fps:.8f}")

    # One Euler conversion per rotation order, over all joints that use it at once.
    by_order: dict[str, list[int]] = {}
    for j, (_, order) in enumerate(layout):
        by_order.setdefault(order, []).append(j)
    angles_deg = np.empty((F, skel.num_joints, 3))
    for order, joints in by_order.items():
        angles_deg[:, joints] = rot.to_euler(lrot[:, joints], order, degrees=True)
    cols: list[NDArray[np.float64]] = []
    for j, (has_pos, _) in enumerate(layout):
        if has_pos:
            cols.append(root_pos if j == skel.root else np.broadcast_to(offsets[j], (F, 3)))
        cols.append(angles_deg[:, j])
    data = np.concatenate(cols, axis=1)
    with atomic_write(path, "w", newline="\n") as f:
        f.write("\n".join(lines))
        f.write("\n")
        np.savetxt(f, data, fmt="%.6f", delimiter=" ")
