"""Acclaim ASF/AMC reader (the format of the CMU and HDM05 mocap databases).

ASF describes a *bone*-based skeleton in world coordinates at rest: each bone has a unit
``direction`` and a ``length`` (so it runs from its parent's end to ``start + dir * len``),
and an ``axis`` (Euler angles + order) giving the orientation ``C`` of the bone's local frame
in world space. AMC gives, per frame, each bone's dof values: rotations about the axes of
that local frame, applied in the order the ``dof`` line lists them, about fixed axes (so
``dof rx ry rz`` means ``M = Rz Ry Rx`` on column vectors; this matches ``axis ... XYZ``,
which also means ``C = Rz Ry Rx``, and the CMU/Acclaim documentation of ``order``).

The Acclaim model moves bone ``i`` (parent ``p``) by

    W_i = W_p C_p^-1 C_i M_i            (world orientation of the bone's axis frame)

Writing ``G_i = W_i C_i^-1`` (the rotation that takes the bone from its rest pose, expressed
in world axes) this becomes ``G_i = G_p (C_i M_i C_i^-1)``, which is exactly our FK with

    local rotation   L_i = C_i M_i C_i^-1
    rest offset      o_i = direction_p * length_p     (world axes = parent's rest frame)

**Choice of joint frames:** every joint's local frame is the world frame at rest (rest pose
= identity rotations, like BVH and the Bandai data). Why: rest offsets are then the ASF
vectors as written, ``Skeleton.rest_global_positions()`` is the ASF rest pose, and poses of
different datasets compare without per-joint frame corrections. The price is that ``L_i`` is
no longer the AMC Euler triple when ``C_i`` is not identity (we keep the ASF order in
``rotation_orders`` anyway; it is exact for bones whose axis is zero, e.g. the spine).

Joints: ``root`` plus one joint per bone, located at the bone's *start* (the hip joint is
``lfemur``, the knee ``ltibia``...), in depth-first order of ``:hierarchy``. Each leaf joint
gets an End Site at its own ``direction * length``. The root's dofs come in the order of
``order`` (rotations about fixed world axes, ``M``); its pre-set ``orientation`` ``O`` (Euler
order ``axis``) offsets the whole motion, so its rotation is ``O M``, and its translation is
``position`` plus the TX/TY/TZ dofs (not rotated by ``O``). The spec leaves the pre-sets
ambiguous (the CMU/Vicon notes say BodyBuilder writes zeros for that reason), and CMU and
HDM05 files use zero, so this reading does not affect them.

Units: lengths are ``inches * length`` (``:units length 0.45`` in CMU, so
metres = value / 0.45 * 0.0254, the CMU FAQ convention), angles in ``:units angle`` for the
ASF and ``:DEGREES``/``:RADIANS`` (default: the ASF unit) for the AMC. CMU is Y-up.
AMC files carry no frame rate: CMU records at 120 fps (``fps=`` overrides).

Translation dofs on non-root bones and the ``l`` (stretch) dof are parsed and ignored with
a warning: a :class:`Skeleton` has static offsets.
"""

from __future__ import annotations

import logging
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from dmg.io.errors import (
    MAX_ANGLE_DEG,
    MotionFormatError,
    check_metres,
    check_size,
    parse_float,
    read_text,
)
from dmg.motion import rotations as rot
from dmg.motion.skeleton import Motion, Skeleton, SourceUnits

log = logging.getLogger(__name__)

CMU_FPS = 120.0
INCH = 0.0254
_AXIS = {"x": 0, "y": 1, "z": 2}
_DOFS = ("rx", "ry", "rz", "tx", "ty", "tz", "l")
# Tokens the Acclaim spec treats as whitespace.
_WS = str.maketrans({"(": " ", ")": " ", ",": " "})


@dataclass(frozen=True, eq=False)
class AsfModel:
    """The parsed ASF with what the AMC conversion needs besides the :class:`Skeleton`.

    Per joint ``j`` (joint 0 is ``root``): ``axes[j]`` the quaternion ``C`` of its axis frame
    (w-first; for the root, its pre-set ``orientation``), ``dofs[j]`` the dof names in AMC
    order (``rx``...``l``). ``angle_scale``: radians per ASF angle unit.
    ``metres_per_unit``: ASF length unit in metres. ``root_position``: ``(3,)`` metres, the
    ``:root position`` pre-set.
    """

    skeleton: Skeleton
    axes: NDArray[np.float64]
    dofs: tuple[tuple[str, ...], ...]
    angle_scale: float
    metres_per_unit: float
    root_position: NDArray[np.float64]
    path: str


# ---- small helpers -----------------------------------------------------------------------


def _floats(path: str, toks: list[str], n: int, line: int, what: str) -> list[float]:
    if len(toks) < n:
        raise MotionFormatError(path, line, f"{what} needs {n} numbers, got {len(toks)}")
    return [parse_float(path, t, line, what) for t in toks[:n]]


def _euler_fixed(angles_rad: NDArray[np.float64], order: str) -> NDArray[np.float64]:
    """Quaternion for Acclaim Euler angles: ``angles_rad [..., 3]`` about x, y, z (in that
    slot order), applied about fixed axes in ``order`` (``"xyz"``: x first, so R = Rz Ry Rx)."""
    idx = [_AXIS[c] for c in order]
    return rot.from_euler(angles_rad[..., idx], order, extrinsic=True)


def _rotation_order(dofs: tuple[str, ...]) -> str:
    """Intrinsic Euler order (for writers) that reproduces ``M`` for these rotation dofs."""
    listed = [d[1] for d in dofs if d[0] == "r"]
    order = "".join(reversed(listed))
    return order + "".join(a for a in "zyx" if a not in order)


def _lines(path: str) -> list[tuple[int, list[str]]]:
    """Non-empty lines as (1-based line number, tokens), comments and ``(),`` removed."""
    text = read_text(path)
    out = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        toks = line.split("#", 1)[0].translate(_WS).split()
        if toks:
            out.append((lineno, toks))
    return out


# ---- ASF -----------------------------------------------------------------------------------


@dataclass
class _Bone:
    name: str
    line: int
    direction: list[float] | None = None
    length: float | None = None
    axis: tuple[list[float], str] = ([0.0, 0.0, 0.0], "xyz")
    dofs: tuple[str, ...] = ()


def _parse_order(path: str, tok: str, line: int) -> str:
    order = tok.lower()
    if len(order) != 3 or sorted(order) != ["x", "y", "z"]:
        raise MotionFormatError(path, line, f"axis order must be a permutation of XYZ, got {tok!r}")
    return order


def _parse_dofs(path: str, toks: list[str], line: int, allowed: tuple[str, ...]) -> tuple[str, ...]:
    dofs = tuple(t.lower() for t in toks)
    for d in dofs:
        if d not in allowed:
            raise MotionFormatError(path, line, f"unknown dof {d!r} (expected {' '.join(allowed)})")
    if len(set(dofs)) != len(dofs):
        raise MotionFormatError(path, line, f"repeated dof in {' '.join(toks)}")
    return dofs


def parse_asf(
    path: str | os.PathLike[str], *, metres_per_unit: float | None = None
) -> AsfModel:
    """Parse an ASF file into an :class:`AsfModel` (skeleton + axis frames + dof layout).

    metres_per_unit: override the length unit (default ``0.0254 / :units length``).
    Raises :class:`MotionFormatError` naming the file, line and problem.
    """
    path = os.fspath(path)
    lines = _lines(path)
    length_mult = 1.0
    angle_scale = np.pi / 180.0  # Acclaim default is degrees in practice (CMU, HDM05)
    root_order: tuple[str, ...] = ("tx", "ty", "tz", "rx", "ry", "rz")
    root_axis = "xyz"
    root_pos = [0.0, 0.0, 0.0]
    root_orient = [0.0, 0.0, 0.0]
    bones: dict[str, _Bone] = {}
    have_bonedata = False
    hierarchy: list[tuple[int, str, list[str]]] = []
    have_hierarchy = False
    section = ""
    bone: _Bone | None = None
    bone_begin = 0
    orient_line = 0
    for line, toks in lines:
        key = toks[0].lower()
        if key.startswith(":"):
            if bone is not None:
                raise MotionFormatError(path, bone_begin, "bone 'begin' without 'end'")
            section = key
            if key == ":bonedata":
                have_bonedata = True
            elif key == ":hierarchy":
                have_hierarchy = True
            elif key not in (":version", ":name", ":units", ":documentation", ":root"):
                log.debug("%s:%d: skipping unknown section %s", path, line, toks[0])
            continue
        args = toks[1:]
        if section == ":units":
            if key == "length":
                length_mult = _floats(path, args, 1, line, "units length")[0]
                if not 1e-6 <= length_mult <= 1e6:
                    raise MotionFormatError(
                        path,
                        line,
                        f"units length must be > 0 and in [1e-6, 1e6], got {length_mult:.6g}",
                    )
            elif key == "angle":
                unit = args[0].lower() if args else ""
                if unit not in ("deg", "rad"):
                    raise MotionFormatError(
                        path, line, f"units angle must be deg or rad, got {unit!r}"
                    )
                angle_scale = np.pi / 180.0 if unit == "deg" else 1.0
        elif section == ":root":
            if key == "order":
                root_order = _parse_dofs(path, args, line, _DOFS[:6])
            elif key == "axis":
                if not args:
                    raise MotionFormatError(path, line, "root axis needs an order such as XYZ")
                root_axis = _parse_order(path, args[0], line)
            elif key == "position":
                root_pos = _floats(path, args, 3, line, "root position")
                if max(abs(x) for x in root_pos) > 1e7:
                    raise MotionFormatError(
                        path, line, "root position is out of range (|x| <= 1e7)"
                    )
            elif key == "orientation":
                root_orient = _floats(path, args, 3, line, "root orientation")
                if max(abs(x) for x in root_orient) > MAX_ANGLE_DEG:
                    raise MotionFormatError(path, line, "root orientation is out of range")
                orient_line = line
        elif section == ":bonedata":
            if key == "begin":
                if bone is not None:
                    raise MotionFormatError(path, line, "'begin' inside a bone (missing 'end')")
                bone = _Bone(name="", line=line)
                bone_begin = line
            elif key == "end":
                if bone is None:
                    raise MotionFormatError(path, line, "'end' without 'begin'")
                if not bone.name:
                    raise MotionFormatError(path, bone_begin, "bone without a name")
                if bone.direction is None or bone.length is None:
                    raise MotionFormatError(
                        path, bone_begin, f"bone {bone.name!r} needs a direction and a length"
                    )
                if bone.name.lower() == "root" or bone.name in bones:
                    raise MotionFormatError(path, bone.line, f"bone name {bone.name!r} used twice")
                bones[bone.name] = bone
                bone = None
            elif bone is None:
                raise MotionFormatError(path, line, f"{toks[0]!r} outside of a begin/end block")
            elif key == "name":
                if not args:
                    raise MotionFormatError(path, line, "name needs a value")
                bone.name = args[0]
                bone.line = line
            elif key == "direction":
                bone.direction = _floats(path, args, 3, line, "direction")
                if max(abs(x) for x in bone.direction) > 1e6:
                    raise MotionFormatError(path, line, "direction is out of range (|x| <= 1e6)")
            elif key == "length":
                bone.length = _floats(path, args, 1, line, "length")[0]
                if not 0 <= bone.length <= 1e7:
                    raise MotionFormatError(
                        path, line, f"length must be >= 0 and <= 1e7, got {bone.length:.6g}"
                    )
            elif key == "axis":
                vals = _floats(path, args, 3, line, "axis")
                if max(abs(x) for x in vals) > MAX_ANGLE_DEG:
                    raise MotionFormatError(path, line, "axis angle is out of range")
                order = _parse_order(path, args[3], line) if len(args) > 3 else "xyz"
                bone.axis = (vals, order)
            elif key == "dof":
                bone.dofs = _parse_dofs(path, args, line, _DOFS)
            # id, limits (and their continuation lines), bodymass, cofmass: not needed.
        elif section == ":hierarchy":
            if key in ("begin", "end"):
                continue
            hierarchy.append((line, toks[0], args))
    if bone is not None:
        raise MotionFormatError(path, bone_begin, "bone 'begin' without 'end'")
    if not have_bonedata:
        raise MotionFormatError(path, 0, "no :bonedata section")
    if not have_hierarchy:
        raise MotionFormatError(path, 0, "no :hierarchy section")

    # ---- hierarchy -> topological joint order (depth-first from root) -----------------------
    children: dict[str, list[str]] = {"root": []}
    parent_of: dict[str, str] = {}
    for line, parent, kids in hierarchy:
        if parent != "root" and parent not in bones:
            raise MotionFormatError(path, line, f"hierarchy names unknown bone {parent!r}")
        for kid in kids:
            if kid not in bones:
                what = "root cannot be a child" if kid == "root" else f"unknown bone {kid!r}"
                raise MotionFormatError(path, line, f"hierarchy: {what}")
            if kid in parent_of or kid == parent:
                raise MotionFormatError(
                    path,
                    line,
                    f"bone {kid!r} given a second parent {parent!r}"
                    f" (was {parent_of.get(kid, kid)!r}): a cycle or a repeated bone in :hierarchy",
                )
            parent_of[kid] = parent
            children.setdefault(parent, []).append(kid)
    names: list[str] = []
    parents: list[int] = []
    stack: list[tuple[str, int]] = [("root", -1)]
    while stack:
        name, p = stack.pop()
        names.append(name)
        parents.append(p)
        me = len(names) - 1
        # Reversed so that the first-listed child is visited first (file order).
        stack.extend((c, me) for c in reversed(children.get(name, [])))
    reached = set(names)  # a set: a list here made a long chain of bones quadratic
    unreached = [b for b in bones if b not in reached]
    if unreached:
        first = bones[unreached[0]]
        raise MotionFormatError(
            path,
            first.line,
            f"bones not connected to root by :hierarchy (missing, or in a cycle): "
            f"{', '.join(unreached)}",
        )

    # ---- offsets, axes, dofs ----------------------------------------------------------------
    s = float(metres_per_unit) if metres_per_unit is not None else INCH / length_mult
    J = len(names)
    vec = np.zeros((J, 3))  # each bone's direction * length, metres
    axes = rot.identity((J,))
    dofs: list[tuple[str, ...]] = [root_order]
    axes[0] = _euler_fixed(np.array(root_orient) * angle_scale, root_axis)
    for j in range(1, J):
        b = bones[names[j]]
        assert b.direction is not None and b.length is not None
        vec[j] = np.array(b.direction) * b.length * s
        vals, order = b.axis
        axes[j] = _euler_fixed(np.array(vals) * angle_scale, order)
        dofs.append(b.dofs)
    parents_arr = np.array(parents, dtype=np.int32)
    offsets = np.zeros((J, 3))
    offsets[0] = np.array(root_pos) * s
    offsets[1:] = vec[parents_arr[1:]]  # the root has no length: its children start at it
    check_metres(path, offsets, 0, "bone offsets (direction * length)")
    if J > 1 and max(np.abs(offsets[1:]).max(), np.abs(vec).max()) < 1e-6:  # under 1 um
        raise MotionFormatError(path, 0, "every bone length is zero (the skeleton has no size)")
    is_leaf = np.ones(J, dtype=bool)
    is_leaf[parents_arr[1:]] = False
    end_sites = np.where(is_leaf[:, None], vec, np.nan)
    if orient_line and np.any(root_orient):
        log.debug("%s:%d: non-zero root orientation", path, orient_line)
    skel = Skeleton(
        names=tuple(names),
        parents=parents_arr,
        offsets=offsets,
        root=0,
        end_sites=end_sites,
        rotation_orders=tuple(_rotation_order(d) for d in dofs),
    )
    extent = float(np.ptp(skel.rest_global_positions(), axis=0).max())
    if not 0.5 < extent < 3.0:
        log.warning(
            "%s: rest skeleton spans %.2f m with %.4g m per unit; pass metres_per_unit= if the"
            " ASF length unit is not inches * :units length",
            path, extent, s,
        )
    return AsfModel(
        skeleton=skel,
        axes=axes,
        dofs=tuple(dofs),
        angle_scale=float(angle_scale),
        metres_per_unit=s,
        root_position=np.array(root_pos) * s,
        path=path,
    )


def read_asf(path: str | os.PathLike[str], *, metres_per_unit: float | None = None) -> Skeleton:
    """Read an ASF skeleton as a joint-based :class:`Skeleton` (metres, Y-up, rest = identity).

    Joints are ``root`` and one per bone at the bone's start, depth-first; see the module
    docstring for the conversion. Raises :class:`MotionFormatError`.
    """
    return parse_asf(path, metres_per_unit=metres_per_unit).skeleton


# ---- AMC -----------------------------------------------------------------------------------


def find_asf(amc_path: str | os.PathLike[str]) -> Path:
    """The ASF for an AMC: the only ``.asf`` in its folder, or ``<subject>.asf`` where the
    subject is the AMC name up to the first ``_`` (``02_01.amc`` -> ``02.asf``)."""
    amc = Path(amc_path)
    folder = amc.parent
    cands = (
        sorted(p for p in folder.iterdir() if p.suffix.lower() == ".asf")
        if folder.is_dir()
        else []
    )
    if len(cands) == 1:
        return cands[0]
    subject = amc.stem.split("_")[0].lower()
    named = [p for p in cands if p.stem.lower() == subject]
    if len(named) == 1:
        return named[0]
    found = ", ".join(p.name for p in cands) or "none"
    raise MotionFormatError(
        amc, 0, f"cannot tell which .asf goes with this file (found: {found}); pass asf="
    )


_FRAME_RE = re.compile(r"^[ \t]*[0-9]+[ \t]*\r?$", re.MULTILINE)


def _split_header(path: str, text: str, asf_angle_scale: float) -> tuple[int, str, float]:
    """(number of header lines, body text, radians per AMC angle unit)."""
    m = _FRAME_RE.search(text)
    head = text[: m.start()] if m else text
    scale = asf_angle_scale
    for lineno, line in enumerate(head.splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        if s.startswith(":"):
            kw = s.split()[0].upper()
            if kw == ":DEGREES":
                scale = np.pi / 180.0
            elif kw == ":RADIANS":
                scale = 1.0
            continue
        raise MotionFormatError(path, lineno, f"expected a frame number before {s.split()[0]!r}")
    if m is None:
        raise MotionFormatError(path, 0, "no frames (no line with a frame number)")
    return head.count("\n"), text[m.start() :], scale


def _parse_fast(
    body: str, ndof: dict[str, int]
) -> tuple[NDArray[np.float64], dict[str, NDArray[np.float64]]] | None:
    """Bulk parse when every frame lists the same bones in the same order.

    Returns (frame numbers (F,), {bone: (F, ndof) values}) or ``None`` when the layout is
    not uniform or anything is off; the slow path then parses (and reports) precisely.
    """
    if "#" in body or ":" in body:
        return None
    toks = body.split()
    # Layout of the first frame: frame number, then (name, ndof values) per bone.
    layout: list[tuple[str, int]] = []
    pos = 1
    while pos < len(toks) and toks[pos] in ndof:
        layout.append((toks[pos], pos))
        pos += 1 + ndof[toks[pos]]
    K = pos
    if not layout or K > len(toks) or len(toks) % K:
        return None
    names_seen = [n for n, _ in layout]
    if len(set(names_seen)) != len(names_seen):
        return None
    arr = np.array(toks, dtype=object).reshape(-1, K)
    name_cols = [c for _, c in layout]
    if name_cols and not np.all(arr[:, name_cols] == np.array(names_seen, dtype=object)):
        return None
    value_cols = np.setdiff1d(np.arange(K), name_cols)  # includes column 0, the frame number
    try:
        vals = arr[:, value_cols].astype(np.float64)
    except (ValueError, TypeError):
        return None
    if not np.all(np.isfinite(vals)) or np.any(vals[:, 0] != np.round(vals[:, 0])):
        return None
    full = np.zeros((arr.shape[0], K))
    full[:, value_cols] = vals
    out = {n: full[:, c + 1 : c + 1 + ndof[n]] for n, c in layout}
    return full[:, 0], out


def _parse_slow(
    path: str, body: str, first_line: int, ndof: dict[str, int]
) -> tuple[NDArray[np.float64], dict[str, NDArray[np.float64]]]:
    """Line-by-line parse: bones may be missing in a frame (they keep zero dofs)."""
    frames: list[int] = []
    rows: dict[str, tuple[list[int], list[list[float]]]] = {n: ([], []) for n in ndof}
    in_frame: set[str] = set()
    for i, line in enumerate(body.splitlines()):
        lineno = first_line + i
        toks = line.split("#", 1)[0].split()
        if not toks:
            continue
        head = toks[0]
        if head.startswith(":"):
            continue
        if len(toks) == 1 and head.isascii() and head.isdigit():  # "²".isdigit() is True
            if frames and not in_frame:
                # Without this a file of frame numbers alone (7 bytes a frame) became
                # gigabytes of zero dofs.
                raise MotionFormatError(path, lineno, f"frame {frames[-1]} has no bone data")
            frames.append(int(head))
            in_frame = set()
            continue
        if head not in ndof:
            raise MotionFormatError(path, lineno, f"unknown bone {head!r} (not in the ASF)")
        if not frames:
            raise MotionFormatError(path, lineno, f"bone {head!r} before the first frame number")
        if head in in_frame:
            raise MotionFormatError(
                path, lineno, f"bone {head!r} given twice in frame {frames[-1]}"
            )
        n = ndof[head]
        if len(toks) - 1 != n:
            raise MotionFormatError(
                path, lineno, f"bone {head!r} has {len(toks) - 1} values, its dofs need {n}"
            )
        vals = [parse_float(path, t, lineno, f"bone {head!r}") for t in toks[1:]]
        in_frame.add(head)
        rows[head][0].append(len(frames) - 1)
        rows[head][1].append(vals)
    if frames and not in_frame:
        raise MotionFormatError(path, first_line, f"frame {frames[-1]} has no bone data")
    F = len(frames)
    out: dict[str, NDArray[np.float64]] = {}
    missing = []
    for name, (idx, bone_vals) in rows.items():
        a = np.zeros((F, ndof[name]))
        if idx:
            a[np.array(idx)] = np.array(bone_vals, dtype=np.float64).reshape(len(idx), ndof[name])
        if len(idx) < F and ndof[name]:
            missing.append(name)
        out[name] = a
    if missing:
        log.info("%s: bones missing in some frames keep zero dofs: %s", path, ", ".join(missing))
    return np.array(frames, dtype=np.float64), out


def _dof_rotation(values: NDArray[np.float64], dofs: tuple[str, ...], scale: float
                  ) -> NDArray[np.float64]:
    """``M`` for one bone over all frames: ``values (F, len(dofs))`` in AMC angle units,
    rotations applied about fixed axes in the listed order (``rx ry rz`` -> Rz Ry Rx)."""
    cols = [k for k, d in enumerate(dofs) if d[0] == "r"]
    if not cols:
        return rot.identity((values.shape[0],))
    order = "".join(dofs[k][1] for k in cols)
    # Fewer than three rotation dofs: the missing axes get zero angles (identity), last.
    missing = "".join(a for a in "xyz" if a not in order)
    angles = np.zeros((values.shape[0], 3))
    angles[:, : len(cols)] = values[:, cols] * scale
    return rot.from_euler(angles, order + missing, extrinsic=True)


def read_amc(
    path: str | os.PathLike[str],
    asf: str | os.PathLike[str] | AsfModel | None = None,
    dtype: type = np.float32,
    *,
    fps: float = CMU_FPS,
    metres_per_unit: float | None = None,
) -> Motion:
    """Read an AMC motion (with its ASF skeleton) into a :class:`Motion` in metres, Y-up.

    asf: the skeleton file (path or a parsed :class:`AsfModel`); ``None`` finds it next to
    the AMC (:func:`find_asf`). fps: AMC files carry no rate; CMU is 120. metres_per_unit:
    override the ASF length unit. Raises :class:`MotionFormatError` naming file and line.
    """
    path = os.fspath(path)
    if isinstance(asf, AsfModel):
        model = asf
    else:
        asf_path = asf if asf is not None else find_asf(path)
        model = parse_asf(asf_path, metres_per_unit=metres_per_unit)
    if not (np.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be a positive number, got {fps}")
    skel = model.skeleton
    text = read_text(path)
    n_header, body, angle_scale = _split_header(path, text, model.angle_scale)
    ndof = {n: len(d) for n, d in zip(skel.names, model.dofs, strict=True)}
    parsed = _parse_fast(body, ndof)
    if parsed is None:
        log.debug("%s: frames are not uniform, parsing line by line", path)
        parsed = _parse_slow(path, body, n_header + 1, ndof)
    frame_numbers, values = parsed
    F = frame_numbers.shape[0]
    if F == 0:
        raise MotionFormatError(path, 0, "no frames")
    steps = np.diff(frame_numbers)
    if steps.size and not np.all(steps == 1):
        log.warning("%s: frame numbers are not consecutive (%d gaps or repeats)",
                    path, int(np.count_nonzero(steps != 1)))

    check_size(path, F, skel.num_joints, len(text), n_header + 1)
    for name, dofs in zip(skel.names, model.dofs, strict=True):
        v = values.get(name)
        if v is None or not v.size:
            continue
        limit = np.array([MAX_ANGLE_DEG if d[0] == "r" else 1e7 for d in dofs])
        big = np.abs(v) > limit
        if big.any():
            r, c = np.argwhere(big)[0]
            raise MotionFormatError(
                path, 0, f"frame {int(frame_numbers[r])}: bone {name!r} {dofs[c]} value "
                f"{v[r, c]:.6g} is out of range (|x| <= {limit[c]:g})",
            )

    # ---- dofs -> local rotations and root translation (loop over joints) -------------------
    J = skel.num_joints
    lrot = np.empty((F, J, 4))
    ignored = []
    root_pos = np.broadcast_to(model.root_position, (F, 3)).copy()
    for j, (name, dofs) in enumerate(zip(skel.names, model.dofs, strict=True)):
        v = values.get(name)
        if v is None or not dofs:
            lrot[:, j] = model.axes[j] if j == 0 else rot.identity()
            continue
        m = _dof_rotation(v, dofs, angle_scale)
        c = model.axes[j]
        if j == 0:
            lrot[:, j] = rot.mul(c, m)  # the root's O M: the pre-set offsets the motion
        else:
            lrot[:, j] = rot.mul(rot.mul(c, m), rot.conj(c))  # L = C M C^-1
        for k, d in enumerate(dofs):
            if d[0] == "t" and j == 0:
                root_pos[:, _AXIS[d[1]]] += v[:, k] * model.metres_per_unit
            elif d[0] != "r" and np.any(v[:, k]):
                ignored.append(f"{name}.{d}")
    if ignored:
        log.warning("%s: ignoring translation/stretch dofs (static skeleton): %s",
                    path, ", ".join(ignored))
    check_metres(path, root_pos, 0, "root position")
    return Motion(
        skeleton=skel,
        local_rotations=rot.normalize(lrot).astype(dtype),
        root_positions=root_pos.astype(dtype),
        fps=float(fps),
        name=Path(path).stem,
        source=path,
        units=SourceUnits(
            metres_per_unit=model.metres_per_unit,
            angles="deg" if angle_scale != 1.0 else "rad",
            up="Y",
            format="asf/amc",
        ),
    )
