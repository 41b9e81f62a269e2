"""Quaternion helpers over ``[..., 4]`` arrays, w-first ``(w, x, y, z)``.

Small pure functions in the style of Holden's ``quat.py``: every function takes and returns
arrays whose last axis is the quaternion (or vector) axis and broadcasts over the rest, so
callers loop over joints, never over frames. Angles are radians unless a name says ``_deg``.
The dtype of the input is kept (float32 stays float32).
"""

from __future__ import annotations

import functools
import math
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

# A float array whose dtype follows the input (float32 stays float32, anything else becomes
# float64). Not NDArray[np.floating]: since numpy 2.2 the stubs make float64 a subclass of
# floating[_64Bit] rather than an alias of it, so NDArray[np.floating] is no longer assignable
# to the NDArray[np.float64] the callers hold; "the input's dtype" would take overloads on
# every function (the inputs are ArrayLike).
Array = NDArray[Any]

_AXES = {"x": 0, "y": 1, "z": 2}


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


def from_euler(angles: ArrayLike, order: str) -> Array:
    """Quaternions from Euler angles ``[..., 3]`` in radians.

    ``order`` names the axes in the order the angles are given and the rotations are
    composed as in BVH/ASF: intrinsic, so ``"zxy"`` means ``R = Rz @ Rx @ Ry`` (rotate about z
    first in the parent frame, then about the new x, then the new y). Upper case is accepted.
    """
    angles = _as_float(angles)
    _check_last(angles, 3, "angles")
    order = order.lower()
    if len(order) != 3 or any(c not in _AXES for c in order):
        raise ValueError(f"Euler order must be three of x/y/z, got {order!r}")
    q = None
    for i, c in enumerate(order):
        axis = np.zeros(3, dtype=angles.dtype)
        axis[_AXES[c]] = 1.0
        qi = from_axis_angle(axis, angles[..., i])
        q = qi if q is None else mul(q, qi)
    assert q is not None
    return q


def to_matrix(q: ArrayLike) -> Array:
    """Rotation matrices ``[..., 3, 3]`` (acting on column vectors)."""
    q = _as_float(q)
    _check_last(q, 4, "quaternions")
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - w * z),
            2 * (x * z + w * y),
            2 * (x * y + w * z),
            1 - 2 * (x * x + z * z),
            2 * (y * z - w * x),
            2 * (x * z - w * y),
            2 * (y * z + w * x),
            1 - 2 * (x * x + y * y),
        ],
        axis=-1,
    ).reshape((*q.shape[:-1], 3, 3)).astype(q.dtype, copy=False)


def from_matrix(m: ArrayLike) -> Array:
    """Unit quaternions from rotation matrices ``[..., 3, 3]`` (Shepperd's method, vectorized)."""
    m = _as_float(m)
    if m.shape[-2:] != (3, 3):
        raise ValueError(f"matrices must have shape [..., 3, 3], got {m.shape}")
    m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    cands = np.stack(
        [
            np.stack([1 + m00 + m11 + m22, m21 - m12, m02 - m20, m10 - m01], -1),
            np.stack([m21 - m12, 1 + m00 - m11 - m22, m01 + m10, m02 + m20], -1),
            np.stack([m02 - m20, m01 + m10, 1 - m00 + m11 - m22, m12 + m21], -1),
            np.stack([m10 - m01, m02 + m20, m12 + m21, 1 - m00 - m11 + m22], -1),
        ],
        axis=-2,
    )
    diag = np.stack([m00 + m11 + m22, m00, m11, m22], -1)
    best = np.argmax(diag, axis=-1)
    q = np.take_along_axis(cands, best[..., None, None], axis=-2)[..., 0, :]
    return abs_w(normalize(q)).astype(m.dtype, copy=False)


def to_euler(q: ArrayLike, order: str) -> Array:
    """Euler angles ``[..., 3]`` in radians for the intrinsic ``order`` of :func:`from_euler`."""
    q = _as_float(q)
    _check_last(q, 4, "quaternions")
    dtype = q.dtype
    # float64 and normalized: float32 storage leaves |q| - 1 ~ 3e-8, which near gimbal lock
    # costs 3e-5 rad.
    q = normalize(q.astype(np.float64, copy=False))
    order = order.lower()
    if len(order) != 3 or len(set(order)) != 3 or any(c not in _AXES for c in order):
        raise ValueError(f"Euler order must be a permutation of xyz, got {order!r}")
    i, j, k = (_AXES[c] for c in order)
    m = to_matrix(q)
    # Intrinsic R = Ri(a) Rj(b) Rk(c); parity of the permutation fixes the signs.
    sign = 1.0 if (j - i) % 3 == 1 else -1.0
    b = np.arcsin(np.clip(sign * m[..., i, k], -1.0, 1.0))
    a = np.arctan2(-sign * m[..., j, k], m[..., k, k])
    c = np.arctan2(-sign * m[..., i, j], m[..., i, i])
    # Gimbal lock only where cos(b) is lost in rounding: a wider band (|sin b| > 1 - 1e-9 is
    # still 2.6e-3 degrees from the lock) drops a third angle that real clips do use.
    locked = np.hypot(m[..., i, i], m[..., i, j]) < 1e-12
    if np.any(locked):
        a_locked = np.arctan2(sign * m[..., k, j], m[..., j, j])
        a = np.where(locked, a_locked, a)
        c = np.where(locked, 0.0, c)
    return np.stack([a, b, c], axis=-1).astype(dtype, copy=False)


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
