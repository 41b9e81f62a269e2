"""Quaternion helpers over ``[..., 4]`` arrays, w-first ``(w, x, y, z)``.

Small pure functions in the style of Holden's ``quat.py``: every function takes and returns
arrays whose last axis is the quaternion (or vector) axis and broadcasts over the rest, so
callers loop over joints, never over frames. Angles are radians unless a name says ``_deg``
(or ``degrees=True`` is passed). The dtype of the input is kept (float32 stays float32).

Euler angles and matrices are converted by scipy's ``Rotation`` (``from_euler``, ``as_euler``,
``from_matrix``, ``as_matrix``); it stores quaternions x-y-z-w, so ``scalar_first=True`` is
used on the way in and out and nothing scalar-last escapes this module.
"""

from __future__ import annotations

import functools
import math
import warnings
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from dmg.motion.jit import Kernel

# A float array whose dtype follows the input (float32 stays float32, anything else becomes
# float64). Not NDArray[np.floating]: since numpy 2.2 the stubs make float64 a subclass of
# floating[_64Bit] rather than an alias of it, so NDArray[np.floating] is no longer assignable
# to the NDArray[np.float64] the callers hold; "the input's dtype" would take overloads on
# every function (the inputs are ArrayLike).
Array = NDArray[Any]

def _as_float(a: ArrayLike) -> Array:
    arr = np.asarray(a)
    if arr.dtype.kind != "f":
        arr = arr.astype(np.float64)
    return arr


def _cross(a: Array, b: Array) -> Array:
    # np.cross moves axes around; on small per-joint arrays its overhead dominates.
    # Written into one preallocated array: np.stack's own overhead is most of the cost here.
    ax, ay, az = a[..., 0], a[..., 1], a[..., 2]
    bx, by, bz = b[..., 0], b[..., 1], b[..., 2]
    out = np.empty(np.broadcast_shapes(a.shape, b.shape), dtype=np.result_type(a, b))
    out[..., 0] = ay * bz - az * by
    out[..., 1] = az * bx - ax * bz
    out[..., 2] = ax * by - ay * bx
    return out


def _check_last(a: Array, n: int, what: str) -> None:
    if a.shape[-1:] != (n,):
        raise ValueError(f"{what} must have shape [..., {n}], got {a.shape}")


def identity(shape: tuple[int, ...] = (), dtype: type = np.float64) -> Array:
    """Identity quaternions of shape ``shape + (4,)``."""
    q: Array = np.zeros((*shape, 4), dtype=dtype)
    q[..., 0] = 1.0
    return q


def normalize(q: ArrayLike, eps: float = 1e-12) -> Array:
    q = _as_float(q)
    return q / np.maximum(np.linalg.norm(q, axis=-1, keepdims=True), eps)


def conj(q: ArrayLike) -> Array:
    """Conjugate; the inverse of a unit quaternion."""
    q = _as_float(q)
    return q * np.array([1, -1, -1, -1], dtype=q.dtype)


inv = conj


def mul(a: ArrayLike, b: ArrayLike) -> Array:
    """Hamilton product ``a * b`` (apply ``b`` first, then ``a``)."""
    a = _as_float(a)
    b = _as_float(b)
    _check_last(a, 4, "quaternions")
    _check_last(b, 4, "quaternions")
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    out = np.empty(np.broadcast_shapes(a.shape, b.shape), dtype=np.result_type(a, b))
    out[..., 0] = aw * bw - ax * bx - ay * by - az * bz
    out[..., 1] = aw * bx + ax * bw + ay * bz - az * by
    out[..., 2] = aw * by - ax * bz + ay * bw + az * bx
    out[..., 3] = aw * bz + ax * by - ay * bx + az * bw
    return out


def inv_mul(a: ArrayLike, b: ArrayLike) -> Array:
    """``inv(a) * b``."""
    return mul(conj(a), b)


def mul_inv(a: ArrayLike, b: ArrayLike) -> Array:
    """``a * inv(b)``."""
    return mul(a, conj(b))


def rotate(q: ArrayLike, v: ArrayLike) -> Array:
    """Rotate vectors ``v [..., 3]`` by unit quaternions ``q [..., 4]``."""
    q = _as_float(q)
    v = _as_float(v)
    _check_last(q, 4, "quaternions")
    _check_last(v, 3, "vectors")
    w = q[..., :1]
    u = q[..., 1:]
    # v' = v + 2w (u x v) + 2 u x (u x v): two cross products, no matrix.
    t = 2.0 * _cross(u, v)
    return v + w * t + _cross(u, t)


def inv_rotate(q: ArrayLike, v: ArrayLike) -> Array:
    return rotate(conj(q), v)


def from_axis_angle(axis: ArrayLike, angle: ArrayLike) -> Array:
    """Quaternion from unit ``axis [..., 3]`` and ``angle [...]`` in radians."""
    axis = _as_float(axis)
    angle = _as_float(angle)
    half = 0.5 * angle[..., None]
    return np.concatenate([np.cos(half), np.sin(half) * axis], axis=-1)


def to_axis_angle(q: ArrayLike) -> tuple[Array, Array]:
    """Unit axis ``[..., 3]`` and angle ``[...]`` (radians, in [0, pi])."""
    q = abs_w(normalize(q))
    s = np.linalg.norm(q[..., 1:], axis=-1)
    angle = 2.0 * np.arctan2(s, q[..., 0])
    axis = np.where(s[..., None] > 1e-12, q[..., 1:] / np.maximum(s, 1e-12)[..., None], 0.0)
    axis[..., 0] = np.where(s > 1e-12, axis[..., 0], 1.0)
    return axis, angle


def exp(v: ArrayLike) -> Array:
    """Quaternion exponential of half-rotation vectors ``v [..., 3]`` (``|v|`` = angle/2)."""
    v = _as_float(v)
    half = np.linalg.norm(v, axis=-1, keepdims=True)
    sinc = np.where(half > 1e-8, np.sin(half) / np.maximum(half, 1e-8), 1.0)
    return np.concatenate([np.cos(half), sinc * v], axis=-1)


def log(q: ArrayLike) -> Array:
    """Inverse of :func:`exp` for unit quaternions (shortest arc)."""
    q = abs_w(_as_float(q))
    s = np.linalg.norm(q[..., 1:], axis=-1, keepdims=True)
    half = np.arctan2(s, np.clip(q[..., :1], -1.0, 1.0))
    scale = np.where(s > 1e-8, half / np.maximum(s, 1e-8), 1.0)
    return scale * q[..., 1:]


def to_scaled_angle_axis(q: ArrayLike) -> Array:
    """Rotation vector ``[..., 3]`` (axis * angle in radians)."""
    return 2.0 * log(q)


def from_scaled_angle_axis(v: ArrayLike) -> Array:
    return exp(0.5 * _as_float(v))


def abs_w(q: ArrayLike) -> Array:
    """The same rotation with a non-negative real part (``q`` and ``-q`` are one rotation)."""
    q = _as_float(q)
    return np.where(q[..., :1] < 0.0, -q, q)


def unroll(q: ArrayLike, axis: int = 0) -> Array:
    """Flip signs along ``axis`` (time) so that consecutive quaternions lie in one hemisphere.

    Needed before any linear filtering or interpolation of rotation tracks.
    """
    q = np.array(_as_float(q), copy=True)
    _check_last(q, 4, "quaternions")
    q = np.moveaxis(q, axis, 0)
    if q.shape[0] > 1:
        dots = np.sum(q[1:] * q[:-1], axis=-1)
        flips = np.cumprod(np.where(dots < 0.0, -1.0, 1.0), axis=0)
        q[1:] *= flips[..., None]
    return np.moveaxis(q, 0, axis)


def slerp(a: ArrayLike, b: ArrayLike, t: ArrayLike) -> Array:
    """Shortest-arc spherical interpolation; ``t [...]`` broadcasts against ``a, b [..., 4]``."""
    a = _as_float(a)
    b = _as_float(b)
    _check_last(a, 4, "quaternions")
    _check_last(b, 4, "quaternions")
    t = _as_float(t).astype(np.result_type(a, b), copy=False)[..., None]
    dot = np.sum(a * b, axis=-1, keepdims=True)
    b = np.where(dot < 0.0, -b, b)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin_theta = np.sin(theta)
    small = sin_theta < 1e-6
    safe = np.where(small, 1.0, sin_theta)
    wa = np.where(small, 1.0 - t, np.sin((1.0 - t) * theta) / safe)
    wb = np.where(small, t, np.sin(t * theta) / safe)
    return normalize(wa * a + wb * b)


def between(a: ArrayLike, b: ArrayLike) -> Array:
    """Shortest rotation taking unit-ish direction ``a [..., 3]`` onto ``b [..., 3]``."""
    a = _as_float(a)
    b = _as_float(b)
    c = np.cross(a, b)
    w = np.sqrt(np.sum(a * a, axis=-1) * np.sum(b * b, axis=-1)) + np.sum(a * b, axis=-1)
    q = np.concatenate([w[..., None], c], axis=-1)
    # Opposite vectors: pick any axis orthogonal to a.
    degenerate = np.linalg.norm(q, axis=-1) < 1e-9
    if np.any(degenerate):
        ortho = np.cross(a, np.array([1.0, 0.0, 0.0]))
        ortho = np.where(
            np.linalg.norm(ortho, axis=-1, keepdims=True) < 1e-6,
            np.cross(a, np.array([0.0, 1.0, 0.0])),
            ortho,
        )
        q = np.where(
            degenerate[..., None], np.concatenate([np.zeros_like(w)[..., None], ortho], -1), q
        )
    return normalize(q)


def _check_order(order: str) -> str:
    low = order.lower()
    if len(low) != 3 or sorted(low) != ["x", "y", "z"]:
        raise ValueError(f"Euler order must be a permutation of xyz, got {order!r}")
    return low


def _scipy_order(order: str, extrinsic: bool) -> str:
    # scipy spells intrinsic sequences in upper case, extrinsic (fixed axes) in lower case.
    low = _check_order(order)
    return low if extrinsic else low.upper()


def _from_wxyz(q: Array) -> Rotation:
    """w-first quaternions ``[..., 4]`` -> a flat scipy ``Rotation`` (normalized in float64 by
    scipy). Flat: ``as_euler`` and ``as_matrix`` are faster on (N, 4) than on N-D batches."""
    return Rotation.from_quat(q.reshape(-1, 4).astype(np.float64, copy=False), scalar_first=True)


def from_euler(
    angles: ArrayLike, order: str, *, extrinsic: bool = False, degrees: bool = False
) -> Array:
    """Quaternions from Euler angles ``[..., 3]`` (radians, or degrees with ``degrees``).

    ``order`` names the axes in the order the angles are given. Intrinsic by default, as in
    BVH: ``"zxy"`` means ``R = Rz @ Rx @ Ry`` (rotate about z first in the parent frame, then
    about the new x, then the new y); upper case is accepted and means the same. With
    ``extrinsic`` the rotations are about fixed axes in the listed order (Acclaim's ``axis
    XYZ`` and ``dof rx ry rz``: ``R = Rz @ Ry @ Rx``). scipy's ``Rotation.from_euler`` does
    the work; the result keeps the input's dtype.
    """
    angles = _as_float(angles)
    _check_last(angles, 3, "angles")
    # The batch shape is passed as is: scipy 1.17 takes N-D batches, and its from_euler is 4x
    # slower on the same angles flattened to (N, 3) (a per-rotation path), so no reshape here.
    r = Rotation.from_euler(
        _scipy_order(order, extrinsic), angles.astype(np.float64, copy=False), degrees=degrees
    )
    return r.as_quat(scalar_first=True).astype(angles.dtype, copy=False)


def to_euler(q: ArrayLike, order: str, *, degrees: bool = False) -> Array:
    """Euler angles ``[..., 3]`` (radians, or degrees with ``degrees``) for the intrinsic
    ``order`` of :func:`from_euler`; the middle angle is in ``[-90, 90]`` degrees.

    scipy's ``as_euler`` works on the quaternion directly (no matrix), so it stays exact near
    gimbal lock and for slightly non-unit float32 input (normalized in float64 first). At the
    lock itself the third angle is set to zero and the first carries the whole rotation; that
    is what a BVH writer wants, so scipy's warning about it is silenced here.
    """
    q = _as_float(q)
    _check_last(q, 4, "quaternions")
    seq = _scipy_order(order, extrinsic=False)
    # catch_warnings swaps the process-wide filters (until Python 3.14): a thread warning
    # meanwhile might be hidden, an acceptable cost for not flooding logs from every writer.
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Gimbal lock detected", category=UserWarning)
        angles = _from_wxyz(q).as_euler(seq, degrees=degrees)
    return angles.reshape((*q.shape[:-1], 3)).astype(q.dtype, copy=False)


def to_matrix(q: ArrayLike) -> Array:
    """Rotation matrices ``[..., 3, 3]`` (acting on column vectors) of unit quaternions."""
    q = _as_float(q)
    _check_last(q, 4, "quaternions")
    m = _from_wxyz(q).as_matrix()
    return m.reshape((*q.shape[:-1], 3, 3)).astype(q.dtype, copy=False)


def from_matrix(m: ArrayLike) -> Array:
    """Unit quaternions with ``w >= 0`` from rotation matrices ``[..., 3, 3]`` (scipy's
    ``Rotation.from_matrix``, which also takes the nearest rotation of a slightly
    non-orthogonal matrix)."""
    m = _as_float(m)
    if m.shape[-2:] != (3, 3):
        raise ValueError(f"matrices must have shape [..., 3, 3], got {m.shape}")
    r = Rotation.from_matrix(m.reshape(-1, 3, 3).astype(np.float64, copy=False))
    q = r.as_quat(scalar_first=True).reshape((*m.shape[:-2], 4))
    return abs_w(q).astype(m.dtype, copy=False)


def yaw(q: ArrayLike, up: int = 1) -> Array:
    """The rotation about the ``up`` axis closest to ``q`` (swing-twist twist part)."""
    q = _as_float(q)
    t = np.zeros_like(q)
    t[..., 0] = q[..., 0]
    t[..., 1 + up] = q[..., 1 + up]
    return abs_w(normalize(t))


def from_yaw(angle: ArrayLike, up: int = 1) -> Array:
    """Rotation about the ``up`` axis (Y by default) by ``angle`` radians."""
    angle = _as_float(angle)
    axis = np.zeros(3, dtype=angle.dtype)
    axis[up] = 1.0
    return from_axis_angle(axis, angle)


@functools.lru_cache(maxsize=64)
def hierarchy_levels(parents: tuple[int, ...]) -> list[tuple[NDArray[np.int64], NDArray[np.int64]]]:
    """``[(joints, their parents)]``, one depth of the hierarchy each, from depth 1 down: a
    parents-first pass over joints (FK) runs one vectorized step per depth. Cached per
    hierarchy (``parents`` as a tuple)."""
    depth: list[int] = []
    for j, p in enumerate(parents):
        if p >= j:
            raise ValueError(f"parents must precede their children: joint {j} has parent {p}")
        depth.append(0 if p < 0 else depth[p] + 1)
    d, par = np.asarray(depth), np.asarray(parents)
    return [(np.flatnonzero(d == k), par[d == k]) for k in range(1, int(d.max(initial=0)) + 1)]


def fk(
    local_rotations: ArrayLike,
    local_positions: ArrayLike,
    parents: ArrayLike,
) -> tuple[Array, Array]:
    """Forward kinematics: global rotations ``[..., J, 4]`` and positions ``[..., J, 3]``.

    ``parents[j] < j`` (topological order, -1 for the root); loops over joints only.
    ``local_positions`` broadcasts against ``local_rotations`` (pass ``(J, 3)`` offsets with a
    per-frame root written in, or a full ``(F, J, 3)`` array).
    """
    lrot = _as_float(local_rotations)
    lpos = _as_float(local_positions)
    parents = np.asarray(parents)
    shape = np.broadcast_shapes(lrot.shape[:-1], lpos.shape[:-1])
    grot = np.empty((*shape, 4), dtype=np.result_type(lrot, lpos))
    gpos = np.empty((*shape, 3), dtype=grot.dtype)
    lrot = np.broadcast_to(lrot, (*shape, 4))
    lpos = np.broadcast_to(lpos, (*shape, 3))
    # Small batches (a synthesized pair) are bound by numpy's per-call overhead: one step per
    # depth of the hierarchy, all joints of that depth at once (a 22-joint body is ~9 deep,
    # 35% faster at 61 frames). Large ones (index builds) are bound by memory, where the
    # copies that gathering a level makes cost more than they save: one joint per step.
    grouped = math.prod(shape[:-1]) <= 4096
    for idx, par in _steps(tuple(int(p) for p in parents), grouped):
        if par is None:
            grot[..., idx, :] = lrot[..., idx, :]
            gpos[..., idx, :] = lpos[..., idx, :]
        else:
            gp = grot[..., par, :]
            gpos[..., idx, :] = rotate(gp, lpos[..., idx, :]) + gpos[..., par, :]
            grot[..., idx, :] = mul(gp, lrot[..., idx, :])
    return grot, gpos


@functools.lru_cache(maxsize=64)
def _steps(parents: tuple[int, ...], grouped: bool) -> list[tuple[Any, Any]]:
    """FK steps, parents before children: ``[(joint(s), their parent(s) or None)]``; one
    joint (int) per step, or with ``grouped`` all joints of one depth (index arrays).
    Checks the topological order ``fk`` relies on."""
    depth: list[int] = []
    for j, p in enumerate(parents):
        if p >= j:
            raise ValueError(f"parents must precede their children: joint {j} has parent {p}")
        depth.append(0 if p < 0 else depth[p] + 1)
    if not grouped:
        return [(j, None if p < 0 else p) for j, p in enumerate(parents)]
    d = np.asarray(depth)
    par = np.asarray(parents)
    out: list[tuple[Any, Any]] = []
    for level in range(int(d.max()) + 1 if d.size else 0):
        idx = np.flatnonzero(d == level)
        roots = par[idx] < 0
        if roots.any():  # a forest: roots sit at level 0 only
            out.append((idx[roots], None))
            idx = idx[~roots]
            if not idx.size:
                continue
        out.append((idx, par[idx]))
    return out


def ik_local(global_rotations: ArrayLike, parents: ArrayLike) -> Array:
    """Local rotations from global rotations ``[..., J, 4]`` (inverse of the FK rotation pass)."""
    grot = _as_float(global_rotations)
    parents = np.asarray(parents)
    lrot = np.array(grot, copy=True)
    for j, p in enumerate(parents):
        if p >= 0:
            lrot[..., j, :] = inv_mul(grot[..., p, :], grot[..., j, :])
    return lrot


def _fk_kernel(lrot: Any, lpos: Any, parents: Any, grot: Any, gpos: Any) -> None:
    """:func:`fk` as a loop over frames and joints: ``grot (F, J, 4)``, ``gpos (F, J, 3)``
    from ``lrot (F, J, 4)``, ``lpos (F, J, 3)`` float64. The products and sums are
    :func:`mul` and :func:`rotate` written out in their order (no fused multiply-add), so the
    bits are :func:`fk`'s."""
    F, J = lrot.shape[0], lrot.shape[1]
    for f in range(F):
        for j in range(J):
            p = parents[j]
            if p < 0:
                for c in range(4):
                    grot[f, j, c] = lrot[f, j, c]
                for c in range(3):
                    gpos[f, j, c] = lpos[f, j, c]
                continue
            w, x, y, z = grot[f, p, 0], grot[f, p, 1], grot[f, p, 2], grot[f, p, 3]
            vx, vy, vz = lpos[f, j, 0], lpos[f, j, 1], lpos[f, j, 2]
            tx = 2.0 * (y * vz - z * vy)
            ty = 2.0 * (z * vx - x * vz)
            tz = 2.0 * (x * vy - y * vx)
            gpos[f, j, 0] = vx + w * tx + (y * tz - z * ty) + gpos[f, p, 0]
            gpos[f, j, 1] = vy + w * ty + (z * tx - x * tz) + gpos[f, p, 1]
            gpos[f, j, 2] = vz + w * tz + (x * ty - y * tx) + gpos[f, p, 2]
            bw, bx, by, bz = lrot[f, j, 0], lrot[f, j, 1], lrot[f, j, 2], lrot[f, j, 3]
            grot[f, j, 0] = w * bw - x * bx - y * by - z * bz
            grot[f, j, 1] = w * bx + x * bw + y * bz - z * by
            grot[f, j, 2] = w * by - x * bz + y * bw + z * bx
            grot[f, j, 3] = w * bz + x * by - y * bx + z * bw


def _fk_signature(t: Any) -> Any:
    ro = {"readonly": True}
    return t.none(t.Array(t.float64, 3, "C", **ro), t.Array(t.float64, 3, "C", **ro),
                  t.Array(t.int64, 1, "C", **ro), t.Array(t.float64, 3, "C"),
                  t.Array(t.float64, 3, "C"))


_FK = Kernel(_fk_kernel, _fk_signature)


def fk_compiled(
    local_rotations: ArrayLike, local_positions: ArrayLike, parents: ArrayLike,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """:func:`fk` bit for bit on float64 ``[..., J, 4]`` rotations (other float dtypes are
    computed in float64), by a compiled loop (:data:`_FK`, numba on first use): a pair's
    frames (tens of joints, ~100 frames) cost numpy's per-call overhead, ~0.5 ms per FK,
    against tens of microseconds here. ``local_positions`` broadcasts as in :func:`fk`."""
    lrot = np.asarray(local_rotations, np.float64)
    lpos = np.asarray(local_positions, np.float64)
    shape = np.broadcast_shapes(lrot.shape[:-1], lpos.shape[:-1])
    _check_last(lrot, 4, "quaternions")
    _check_last(lpos, 3, "vectors")
    par = np.ascontiguousarray(parents, np.int64)
    if np.any(par >= np.arange(par.size)):
        _steps(tuple(int(p) for p in par), False)  # raises: parents must precede children
    flat = (math.prod(shape[:-1]), shape[-1])
    lr = np.ascontiguousarray(np.broadcast_to(lrot, (*shape, 4)).reshape(*flat, 4))
    lp = np.ascontiguousarray(np.broadcast_to(lpos, (*shape, 3)).reshape(*flat, 3))
    grot = np.empty((*flat, 4))
    gpos = np.empty((*flat, 3))
    _FK(lr, lp, par, grot, gpos)
    return grot.reshape(*shape, 4), gpos.reshape(*shape, 3)


def _slerp_track_kernel(a: Any, b: Any, t: Any, out: Any) -> None:
    """:func:`slerp` of ``a``, ``b (J, 4)`` at every ``t (F,)`` into ``out (F, J, 4)``, its
    operations in its order."""
    for j in range(a.shape[0]):
        aw, ax, ay, az = a[j, 0], a[j, 1], a[j, 2], a[j, 3]
        bw, bx, by, bz = b[j, 0], b[j, 1], b[j, 2], b[j, 3]
        dot = aw * bw + ax * bx + ay * by + az * bz
        if dot < 0.0:
            bw, bx, by, bz = -bw, -bx, -by, -bz
        dot = abs(dot)
        theta = np.arccos(min(max(dot, -1.0), 1.0))
        st = np.sin(theta)
        small = st < 1e-6
        for f in range(t.shape[0]):
            s = t[f]
            if small:
                wa, wb = 1.0 - s, s
            else:
                wa, wb = np.sin((1.0 - s) * theta) / st, np.sin(s * theta) / st
            qw, qx = wa * aw + wb * bw, wa * ax + wb * bx
            qy, qz = wa * ay + wb * by, wa * az + wb * bz
            n = max(np.sqrt(qw * qw + qx * qx + qy * qy + qz * qz), 1e-12)
            out[f, j, 0], out[f, j, 1], out[f, j, 2], out[f, j, 3] = qw / n, qx / n, qy / n, qz / n


def _slerp_track_signature(t: Any) -> Any:
    q = t.Array(t.float64, 2, "C", readonly=True)
    return t.none(q, q, t.Array(t.float64, 1, "C", readonly=True), t.Array(t.float64, 3, "C"))


_SLERP_TRACK = Kernel(_slerp_track_kernel, _slerp_track_signature)


def slerp_track(a: ArrayLike, b: ArrayLike, t: ArrayLike) -> NDArray[np.float64]:
    """``(F, J, 4)``: ``slerp(a[None], b[None], t[:, None])`` of ``a``, ``b (J, 4)`` at the
    weights ``t (F,)`` (a track from one pose to another), by a compiled loop (the
    transcendental functions from another library than numpy's: within 1e-15)."""
    qa = np.ascontiguousarray(a, np.float64)
    qb = np.ascontiguousarray(b, np.float64)
    _check_last(qa, 4, "quaternions")
    if qa.ndim != 2 or qb.shape != qa.shape:
        raise ValueError(f"a and b must both have shape (J, 4), got {qa.shape} and {qb.shape}")
    w = np.ascontiguousarray(t, np.float64).reshape(-1)
    out = np.empty((w.size, qa.shape[0], 4))
    _SLERP_TRACK(qa, qb, w, out)
    return out


def _unroll_kernel(q: Any, out: Any) -> None:
    """:func:`unroll` along the first axis of ``q (F, J, 4)`` into ``out``: the same dots
    (summed in numpy's order for 4 terms) and sign flips, so the same bits."""
    F, J = q.shape[0], q.shape[1]
    for j in range(J):
        sign = 1.0
        for c in range(4):
            out[0, j, c] = q[0, j, c]
        for f in range(1, F):
            dot = q[f, j, 0] * q[f - 1, j, 0] + q[f, j, 1] * q[f - 1, j, 1]
            dot = dot + q[f, j, 2] * q[f - 1, j, 2]
            dot = dot + q[f, j, 3] * q[f - 1, j, 3]
            if dot < 0.0:
                sign = -sign
            for c in range(4):
                out[f, j, c] = q[f, j, c] * sign


def _normalize_kernel(q: Any, eps: float, out: Any) -> None:
    """:func:`normalize` of ``q (N, 4)`` into ``out``, numpy's operations in its order."""
    for i in range(q.shape[0]):
        n = np.sqrt(((q[i, 0] * q[i, 0] + q[i, 1] * q[i, 1]) + q[i, 2] * q[i, 2])
                    + q[i, 3] * q[i, 3])
        n = max(n, eps)
        for c in range(4):
            out[i, c] = q[i, c] / n


_UNROLL = Kernel(_unroll_kernel, lambda t: t.none(t.Array(t.float64, 3, "C", readonly=True),
                                                  t.Array(t.float64, 3, "C")))
_NORMALIZE = Kernel(_normalize_kernel, lambda t: t.none(
    t.Array(t.float64, 2, "C", readonly=True), t.float64, t.Array(t.float64, 2, "C")))


def unroll_track(q: ArrayLike) -> NDArray[np.float64]:
    """:func:`unroll` along the first axis of float64 ``q (F, J, 4)`` (a pose track), the same
    bits, by a compiled loop (:data:`_UNROLL`): numpy's version costs ~0.1 ms per call on a
    pair's ~120 frames of ~30 joints, most of it per-call overhead."""
    a = np.ascontiguousarray(q, np.float64)
    if a.ndim != 3 or a.shape[-1] != 4:
        raise ValueError(f"q must have shape (F, J, 4), got {a.shape}")
    out = np.empty_like(a)
    _UNROLL(a, out)
    return out


def normalize_compiled(q: ArrayLike, eps: float = 1e-12) -> NDArray[np.float64]:
    """:func:`normalize` of float64 quaternions ``q [..., 4]``, the same bits, by a compiled
    loop (:data:`_NORMALIZE`)."""
    a = np.ascontiguousarray(q, np.float64)
    _check_last(a, 4, "quaternions")
    out = np.empty_like(a)
    _NORMALIZE(a.reshape(-1, 4), float(eps), out.reshape(-1, 4))
    return out
