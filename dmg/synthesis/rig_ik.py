"""The rig path's leg IK compiled: :func:`dmg.synthesis.refine.two_bone_ik` and
:func:`dmg.synthesis.refine.clean_foot_skate` with their forward kinematics and two-bone
solves as compiled loops (numba, on first use: :class:`dmg.motion.jit.Kernel`), and the
clean-up's per-run steps too: its pin offsets, key toe pins and fades (:func:`pin_offsets`,
:func:`key_toe_pins`, :func:`fade`: the same bits as refine's) and the toe turn
(:func:`turn_to_toe_pins`, within 1e-15).

A pair on a foreign rig is a few tens of frames of two legs. There the numpy versions
cost per call, not per frame: one solve is ~60 array operations on ``(31, 2, 4)`` arrays,
~0.7 ms, against tens of microseconds compiled. The database-rig synthesis keeps refine's
own functions; these are the same computations, within 1e-12 of them (the transcendental
functions come from another library; ``tests/test_any_rig.py`` checks it on real pairs), so
the rig's output matches what the numpy path gives to float32.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from dmg.motion import rotations as rot
from dmg.motion.jit import Kernel
from dmg.motion.roles import JointRoles, leg_length
from dmg.motion.skeleton import Skeleton
from dmg.synthesis import refine
from dmg.synthesis.refine import (
    DROP_REACH,
    FADE_ACCEL_M_S2,
    MAX_FADE_S,
    PIN_SMOOTH_S,
    PIN_SPEED,
    RAMP_FRAMES,
    RELEASE_S,
    SOFT_REACH_FRACTION,
)

log = logging.getLogger(__name__)


def _ik_kernel(gpar: Any, hip: Any, knee: Any, ankle: Any, target: Any, hip_l: Any,
               knee_l: Any, soft: Any, fraction: float, out_hip: Any, out_knee: Any) -> None:
    """:func:`dmg.synthesis.refine.two_bone_ik` on ``(F, L, ...)`` float64 arrays (L legs),
    ``soft (F, L)``; writes ``out_hip``, ``out_knee (F, L, 4)``. The operations are refine's
    in its order (its sums over frames are sequential, as numpy's over a leading axis)."""
    F, L = hip.shape[0], hip.shape[1]

    def qmul(aw: float, ax: float, ay: float, az: float, bw: float, bx: float, by: float,
             bz: float) -> tuple[float, float, float, float]:
        return (aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw)

    def qrot(w: float, x: float, y: float, z: float, vx: float, vy: float, vz: float
             ) -> tuple[float, float, float]:
        tx = 2.0 * (y * vz - z * vy)
        ty = 2.0 * (z * vx - x * vz)
        tz = 2.0 * (x * vy - y * vx)
        return (vx + w * tx + (y * tz - z * ty), vy + w * ty + (z * tx - x * tz),
                vz + w * tz + (x * ty - y * tx))

    def norm3(x: float, y: float, z: float) -> float:
        return np.sqrt(x * x + y * y + z * z)

    def unit(x: float, y: float, z: float) -> tuple[float, float, float]:
        n = max(norm3(x, y, z), 1e-9)
        return x / n, y / n, z / n

    def angle(ux: float, uy: float, uz: float, vx: float, vy: float, vz: float) -> float:
        a = unit(ux, uy, uz)
        b = unit(vx, vy, vz)
        return np.arccos(min(max(a[0] * b[0] + a[1] * b[1] + a[2] * b[2], -1.0), 1.0))

    def knee_angle(d: float, lab: float, lcb: float) -> float:
        c = (lab**2 + lcb**2 - d**2) / (2 * lab * lcb)
        return np.arccos(min(max(c, -1.0), 1.0))

    agr = np.empty((F, 4))
    bgr = np.empty((F, 4))
    for leg in range(L):
        # The knee's hinge axis in the thigh's frame, one per leg (refine._hinge_axes).
        sx = sy = sz = 0.0
        hx = hy = hz = 0.0
        for f in range(F):
            g = gpar[f, leg]
            q = hip_l[f, leg]
            a = qmul(g[0], g[1], g[2], g[3], q[0], q[1], q[2], q[3])
            k = knee_l[f, leg]
            b = qmul(a[0], a[1], a[2], a[3], k[0], k[1], k[2], k[3])
            for c in range(4):
                agr[f, c] = a[c]
                bgr[f, c] = b[c]
            pa, pb, pc = hip[f, leg], knee[f, leg], ankle[f, leg]
            ux, uy, uz = pc[0] - pa[0], pc[1] - pa[1], pc[2] - pa[2]
            vx, vy, vz = pb[0] - pa[0], pb[1] - pa[1], pb[2] - pa[2]
            nx, ny, nz = uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx
            lx, ly, lz = qrot(a[0], -a[1], -a[2], -a[3], nx, ny, nz)
            w = nx * nx + ny * ny + nz * nz
            sx += lx * w
            sy += ly * w
            sz += lz * w
            tx, ty, tz = qrot(a[0], -a[1], -a[2], -a[3], vx, vy, vz)
            hx += tx
            hy += ty
            hz += tz
        hx, hy, hz = hx / F, hy / F, hz / F
        hn = max(norm3(hx, hy, hz), 1e-12)
        hx, hy, hz = hx / hn, hy / hn, hz / hn
        d = sx * hx + sy * hy + sz * hz
        ax, ay, az = sx - hx * d, sy - hy * d, sz - hz * d
        if norm3(ax, ay, az) < 1e-9:
            m = 0
            if abs(hy) < abs(hx):
                m = 1
            if abs(hz) < min(abs(hx), abs(hy)):
                m = 2
            ex = 1.0 if m == 0 else 0.0
            ey = 1.0 if m == 1 else 0.0
            ez = 1.0 if m == 2 else 0.0
            ax, ay, az = hy * ez - hz * ey, hz * ex - hx * ez, hx * ey - hy * ex
        an = norm3(ax, ay, az)
        ax, ay, az = ax / an, ay / an, az / an
        for f in range(F):
            a = agr[f]
            b = bgr[f]
            x0 = qrot(a[0], a[1], a[2], a[3], ax, ay, az)  # the world hinge axis
            pa, pb, pc, pt = hip[f, leg], knee[f, leg], ankle[f, leg], target[f, leg]
            lab = norm3(pb[0] - pa[0], pb[1] - pa[1], pb[2] - pa[2])
            lcb = norm3(pb[0] - pc[0], pb[1] - pc[1], pb[2] - pc[2])
            full = lab + lcb
            k0 = angle(pa[0] - pb[0], pa[1] - pb[1], pa[2] - pb[2],
                       pc[0] - pb[0], pc[1] - pb[1], pc[2] - pb[2])
            h0 = angle(pc[0] - pa[0], pc[1] - pa[1], pc[2] - pa[2],
                       pb[0] - pa[0], pb[1] - pa[1], pb[2] - pa[2])
            lat = max(norm3(pt[0] - pa[0], pt[1] - pa[1], pt[2] - pa[2]), abs(lab - lcb) + 1e-6)
            s = fraction * full  # refine.soft_reach
            start = full - s
            over = max(lat - start, 0.0)
            reach = start + s * (1.0 - np.exp(-over / max(s, 1e-12))) if lat > start else lat
            k1 = knee_angle(reach, lab, lcb)
            wt = soft[f, leg]
            if wt != 1.0:
                k1 = wt * k1 + (1.0 - wt) * knee_angle(min(lat, full), lab, lcb)
            h1 = np.arctan2(lcb * np.sin(k1), lab - lcb * np.cos(k1))
            phi, psi = h1 - h0, k1 - k0
            c, sn = np.cos(0.5 * phi), np.sin(0.5 * phi)
            turn = (c, sn * x0[0], sn * x0[1], sn * x0[2])
            c2, s2 = np.cos(0.5 * psi), np.sin(0.5 * psi)
            bend = qmul(turn[0], turn[1], turn[2], turn[3], c2, s2 * x0[0], s2 * x0[1],
                        s2 * x0[2])
            r_ab = qrot(turn[0], turn[1], turn[2], turn[3],
                        pb[0] - pa[0], pb[1] - pa[1], pb[2] - pa[2])
            r_bc = qrot(bend[0], bend[1], bend[2], bend[3],
                        pc[0] - pb[0], pc[1] - pb[1], pc[2] - pb[2])
            bx = pa[0] + r_ab[0] + r_bc[0] - pa[0]
            by = pa[1] + r_ab[1] + r_bc[1] - pa[1]
            bz = pa[2] + r_ab[2] + r_bc[2] - pa[2]
            tx, ty, tz = pt[0] - pa[0], pt[1] - pa[1], pt[2] - pa[2]
            swing = angle(bx, by, bz, tx, ty, tz)
            x1 = unit(by * tz - bz * ty, bz * tx - bx * tz, bx * ty - by * tx)
            l0 = qrot(a[0], -a[1], -a[2], -a[3], x0[0], x0[1], x0[2])
            l1 = qrot(b[0], -b[1], -b[2], -b[3], x0[0], x0[1], x0[2])
            l2 = qrot(a[0], -a[1], -a[2], -a[3], x1[0], x1[1], x1[2])
            c, sn = np.cos(0.5 * phi), np.sin(0.5 * phi)
            r0 = (c, sn * l0[0], sn * l0[1], sn * l0[2])
            c, sn = np.cos(0.5 * psi), np.sin(0.5 * psi)
            r1 = (c, sn * l1[0], sn * l1[1], sn * l1[2])
            c, sn = np.cos(0.5 * swing), np.sin(0.5 * swing)
            r2 = (c, sn * l2[0], sn * l2[1], sn * l2[2])
            r20 = qmul(r2[0], r2[1], r2[2], r2[3], r0[0], r0[1], r0[2], r0[3])
            q = hip_l[f, leg]
            o = qmul(q[0], q[1], q[2], q[3], r20[0], r20[1], r20[2], r20[3])
            k = knee_l[f, leg]
            p = qmul(k[0], k[1], k[2], k[3], r1[0], r1[1], r1[2], r1[3])
            for c4 in range(4):
                out_hip[f, leg, c4] = o[c4]
                out_knee[f, leg, c4] = p[c4]


def _ik_signature(t: Any) -> Any:
    a3 = t.Array(t.float64, 3, "C", readonly=True)
    return t.none(a3, a3, a3, a3, a3, a3, a3, t.Array(t.float64, 2, "C", readonly=True),
                  t.float64, t.Array(t.float64, 3, "C"), t.Array(t.float64, 3, "C"))


_IK = Kernel(_ik_kernel, _ik_signature)


def _turn_kernel(ankle_g: Any, off: Any, w: Any, toe_tgt: Any, tgt: Any, out: Any) -> None:
    """:func:`dmg.synthesis.refine._turn_to_toe_pins` for one leg: ``out (F, 4)`` (the foot's
    world rotations ``ankle_g`` on entry) turned by ``slerp(1, between(rotate(q, off),
    toe_tgt - tgt), w)`` where ``w (F,) > 0``; refine's operations in its order (``rot``'s
    formulas; the transcendental functions from another library: within 1e-15)."""
    for f in range(ankle_g.shape[0]):
        wt = w[f]
        if not wt > 0.0:
            continue
        qw, qx, qy, qz = ankle_g[f, 0], ankle_g[f, 1], ankle_g[f, 2], ankle_g[f, 3]
        vx, vy, vz = off[0], off[1], off[2]
        tx = 2.0 * (qy * vz - qz * vy)
        ty = 2.0 * (qz * vx - qx * vz)
        tz = 2.0 * (qx * vy - qy * vx)
        ax = vx + qw * tx + (qy * tz - qz * ty)
        ay = vy + qw * ty + (qz * tx - qx * tz)
        az = vz + qw * tz + (qx * ty - qy * tx)
        bx = toe_tgt[f, 0] - tgt[f, 0]
        by = toe_tgt[f, 1] - tgt[f, 1]
        bz = toe_tgt[f, 2] - tgt[f, 2]
        # rot.between
        cx, cy, cz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
        tw = np.sqrt((ax * ax + ay * ay + az * az) * (bx * bx + by * by + bz * bz)) + (
            ax * bx + ay * by + az * bz)
        if np.sqrt(tw * tw + cx * cx + cy * cy + cz * cz) < 1e-9:
            ox, oy, oz = 0.0 * az - ay * 0.0, az * 1.0 - ax * 0.0, ax * 0.0 - ay * 1.0
            if np.sqrt(ox * ox + oy * oy + oz * oz) < 1e-6:
                ox, oy, oz = ay * 0.0 - az * 1.0, az * 0.0 - ax * 0.0, ax * 1.0 - ay * 0.0
            tw, cx, cy, cz = 0.0, ox, oy, oz
        n = max(np.sqrt(tw * tw + cx * cx + cy * cy + cz * cz), 1e-12)
        tw, cx, cy, cz = tw / n, cx / n, cy / n, cz / n
        # rot.slerp(identity, turn, wt)
        dot = tw
        if dot < 0.0:
            tw, cx, cy, cz = -tw, -cx, -cy, -cz
        dot = abs(dot)
        theta = np.arccos(min(max(dot, -1.0), 1.0))
        st = np.sin(theta)
        if st < 1e-6:
            wa, wb = 1.0 - wt, wt
        else:
            wa, wb = np.sin((1.0 - wt) * theta) / st, np.sin(wt * theta) / st
        sw, sx, sy, sz = wa * 1.0 + wb * tw, wa * 0.0 + wb * cx, wa * 0.0 + wb * cy, (
            wa * 0.0 + wb * cz)
        n = max(np.sqrt(sw * sw + sx * sx + sy * sy + sz * sz), 1e-12)
        sw, sx, sy, sz = sw / n, sx / n, sy / n, sz / n
        out[f, 0] = sw * qw - sx * qx - sy * qy - sz * qz
        out[f, 1] = sw * qx + sx * qw + sy * qz - sz * qy
        out[f, 2] = sw * qy - sx * qz + sy * qw + sz * qx
        out[f, 3] = sw * qz + sx * qy - sy * qx + sz * qw


def _turn_signature(t: Any) -> Any:
    ro = {"readonly": True}
    a2 = t.Array(t.float64, 2, "C", **ro)
    return t.none(a2, t.Array(t.float64, 1, "C", **ro), t.Array(t.float64, 1, "C", **ro), a2,
                  a2, t.Array(t.float64, 2, "C"))


_TURN = Kernel(_turn_kernel, _turn_signature)


def turn_to_toe_pins(skel: Skeleton, toes: NDArray[np.int64], ankles: NDArray[np.int64],
                     ankle_g: NDArray[np.float64],
                     pins: list[tuple[NDArray[np.float64], NDArray[np.float64]]],
                     targets: list[NDArray[np.float64]]) -> NDArray[np.float64]:
    """:func:`dmg.synthesis.refine._turn_to_toe_pins` compiled (the same arguments and
    result, within 1e-15): ``(F, 2, 4)``."""
    out = np.array(ankle_g, np.float64, copy=True)
    for leg, ((w, toe_tgt), tgt) in enumerate(zip(pins, targets, strict=True)):
        toe = int(toes[leg])
        if (w > 0).any() and int(skel.parents[toe]) == int(ankles[leg]):
            col = np.ascontiguousarray(out[:, leg])
            _TURN(np.ascontiguousarray(ankle_g[:, leg], np.float64),
                  np.ascontiguousarray(skel.offsets[toe], np.float64),
                  np.ascontiguousarray(w, np.float64),
                  np.ascontiguousarray(toe_tgt, np.float64),
                  np.ascontiguousarray(tgt, np.float64), col)
            out[:, leg] = col
    return out


def _runs(mask: Any) -> Any:
    """``(n, 2)`` int64 [start, stop) runs of True in the bool ``mask (F,)``
    (:func:`dmg.synthesis.refine._intervals`); a helper of the kernels below, compiled into
    each (:class:`dmg.motion.jit.Kernel`'s ``helpers``)."""
    F = mask.shape[0]
    out = np.empty((F // 2 + 1, 2), np.int64)
    n = 0
    f = 0
    while f < F:
        if mask[f]:
            a = f
            while f < F and mask[f]:
                f += 1
            out[n, 0], out[n, 1] = a, f
            n += 1
        else:
            f += 1
    return out[:n]


def _pin_offsets_kernel(ankle: Any, toe: Any, heel_down: Any, toe_only: Any, keys: Any,
                        off: Any) -> None:
    """:func:`dmg.synthesis.refine._pin_offsets` into ``off (F, 3)`` (zeros on entry), its
    operations in its order (only sums, products and one division: the same bits)."""
    F = ankle.shape[0]
    phase = np.zeros(F, np.int64)
    for f in range(F):
        phase[f] = 1 if heel_down[f] else (2 if toe_only[f] else 0)
    found = _runs(phase > 0)
    cuts = np.empty(F + 2, np.int64)
    for r in range(found.shape[0]):
        a, b = found[r, 0], found[r, 1]
        nc = 0
        cuts[nc] = a
        nc += 1
        for f in range(a, b - 1):
            if phase[f + 1] != phase[f]:
                cuts[nc] = f + 1
                nc += 1
        cuts[nc] = b
        nc += 1
        n_in = 0
        first_key = -1
        for i in range(keys.shape[0]):
            if keys[i] >= a and keys[i] < b:
                if n_in == 0:
                    first_key = keys[i]
                n_in += 1
        anchor = first_key if n_in else (a + b - 1) // 2
        first = 0
        for i in range(nc - 1):
            if cuts[i] <= anchor < cuts[i + 1]:
                first = i
                break
        s0, e0 = cuts[first], cuts[first + 1]
        p = ankle if phase[s0] == 1 else toe
        # the keys inside this phase, in the keys' order
        k0 = -1
        k1 = -1
        nks = 0
        for i in range(keys.shape[0]):
            k = keys[i]
            if k >= a and k < b and k >= s0 and k < e0:
                if nks == 0:
                    k0 = k
                k1 = k
                nks += 1
        for f in range(s0, e0):
            for c in range(3):
                if not n_in and c == 1:
                    continue
                if nks >= 2:
                    w = (f - k0) / max(k1 - k0, 1)
                    w = min(max(w, 0.0), 1.0)
                    pin = (1.0 - w) * p[k0, c] + w * p[k1, c]
                else:
                    pin = p[anchor, c]
                off[f, c] = pin - p[f, c]
        for i in range(first + 1, nc - 1):  # forwards: continue the previous frame's offset
            s_, e_ = cuts[i], cuts[i + 1]
            p = ankle if phase[s_] == 1 else toe
            for c in range(3):
                if not n_in and c == 1:
                    continue
                base = p[s_, c] + off[s_ - 1, c]
                for f in range(s_, e_):
                    off[f, c] = base - p[f, c]
        for i in range(first - 1, -1, -1):  # backwards: lead into the next frame's offset
            s_, e_ = cuts[i], cuts[i + 1]
            p = ankle if phase[s_] == 1 else toe
            for c in range(3):
                if not n_in and c == 1:
                    continue
                base = p[e_ - 1, c] + off[e_, c]
                for f in range(s_, e_):
                    off[f, c] = base - p[f, c]


def _pin_offsets_signature(t: Any) -> Any:
    ro = {"readonly": True}
    a2 = t.Array(t.float64, 2, "C", **ro)
    b1 = t.Array(t.bool_, 1, "C", **ro)
    return t.none(a2, a2, b1, b1, t.Array(t.int64, 1, "C", **ro), t.Array(t.float64, 2, "C"))


_PIN_OFFSETS = Kernel(_pin_offsets_kernel, _pin_offsets_signature, (_runs,))


def pin_offsets(ankle: NDArray[np.float64], toe: NDArray[np.float64],
                heel_down: NDArray[np.bool_], toe_only: NDArray[np.bool_],
                keys: NDArray[np.int64]) -> NDArray[np.float64]:
    """:func:`dmg.synthesis.refine._pin_offsets` compiled (the same arguments, result and
    bits): ``(F, 3)`` m."""
    off = np.zeros((ankle.shape[0], 3))
    _PIN_OFFSETS(np.ascontiguousarray(ankle, np.float64), np.ascontiguousarray(toe, np.float64),
                 np.ascontiguousarray(heel_down, np.bool_),
                 np.ascontiguousarray(toe_only, np.bool_),
                 np.ascontiguousarray(keys, np.int64), off)
    return off


def _key_toe_pins_kernel(toe: Any, down: Any, keys: Any, near_key: Any, ramp: int, w: Any,
                         tgt: Any) -> None:
    """:func:`dmg.synthesis.refine._key_toe_pins` into ``w (F,)`` (zeros) and ``tgt (F, 3)``
    (the toe on entry); ``w`` is then multiplied by ``near_key`` (same bits)."""
    F = toe.shape[0]
    found = _runs(down)
    for r in range(found.shape[0]):
        a, b = found[r, 0], found[r, 1]
        inside = np.sort(keys[(keys >= a) & (keys < b)])
        n = inside.shape[0]
        if n == 0:
            continue
        lo, hi = max(a - ramp, 0), min(b + ramp, F)
        for f in range(lo, hi):
            dist = max(max(a - f, f - (b - 1)), 0)
            x = min(max(dist / (ramp + 1.0), 0.0), 1.0)
            ww = 1.0 - x * x * (3.0 - 2.0 * x)
            # searchsorted left / right
            i1 = 0
            while i1 < n and inside[i1] < f:
                i1 += 1
            i0 = 0
            while i0 < n and inside[i0] <= f:
                i0 += 1
            i0 -= 1
            i1 = min(max(i1, 0), n - 1)
            i0 = min(max(i0, 0), n - 1)
            k0, k1 = inside[i0], inside[i1]
            u = (f - k0) / max(k1 - k0, 1) if k1 > k0 else 0.0
            if ww > w[f]:
                w[f] = ww
                for c in range(3):
                    tgt[f, c] = (1.0 - u) * toe[k0, c] + u * toe[k1, c]
    for f in range(F):
        w[f] = w[f] * near_key[f]


def _key_toe_pins_signature(t: Any) -> Any:
    ro = {"readonly": True}
    return t.none(t.Array(t.float64, 2, "C", **ro), t.Array(t.bool_, 1, "C", **ro),
                  t.Array(t.int64, 1, "C", **ro), t.Array(t.float64, 1, "C", **ro), t.int64,
                  t.Array(t.float64, 1, "C"), t.Array(t.float64, 2, "C"))


_KEY_TOE_PINS = Kernel(_key_toe_pins_kernel, _key_toe_pins_signature, (_runs,))


def key_toe_pins(toe: NDArray[np.float64], down: NDArray[np.bool_], keys: NDArray[np.int64],
                 near_key: NDArray[np.float64]
                 ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """:func:`dmg.synthesis.refine._key_toe_pins` compiled (the same arguments, results and
    bits): ``(weight (F,), target (F, 3) m)``."""
    t = np.ascontiguousarray(toe, np.float64)
    w = np.zeros(t.shape[0])
    tgt = t.copy()
    _KEY_TOE_PINS(t, np.ascontiguousarray(down, np.bool_), np.ascontiguousarray(keys, np.int64),
                  np.ascontiguousarray(near_key, np.float64), int(RAMP_FRAMES), w, tgt)
    return w, tgt


def _run_edges(mask: Any) -> Any:
    """``(2 n, 2)`` int64 ``[edge, direction]`` of the ``n`` runs of True in the bool ``mask
    (F,)``, run by run: its first frame (direction -1: outside is before it), then its last
    (+1); a helper of the fade kernel."""
    found = _runs(mask)
    out = np.empty((2 * found.shape[0], 2), np.int64)
    for r in range(found.shape[0]):
        out[2 * r, 0], out[2 * r, 1] = found[r, 0], -1
        out[2 * r + 1, 0], out[2 * r + 1, 1] = found[r, 1] - 1, 1
    return out


def _fade_kernel(off: Any, mask: Any, fps: float, ramp: int, accel: float, max_fade_s: float,
                 tau: float, decay: Any, out: Any) -> None:
    """:func:`dmg.synthesis.refine._fade` of ``off (F, 3)`` into ``out (F, 3)`` (zeros on
    entry), its operations in its order; ``decay (F,)``: numpy's ``exp(-(d - 1) / tau)`` at
    ``d`` frames (so the same bits)."""
    F = off.shape[0]
    edges = _run_edges(mask)
    if edges.shape[0] == 0:
        for f in range(F):
            for c in range(3):
                out[f, c] = off[f, c]
        return
    wsum = np.zeros(F)
    acc = np.zeros((F, 3))
    for e in range(edges.shape[0]):
        edge, direction = edges[e, 0], edges[e, 1]
        o0, o1, o2 = off[edge, 0], off[edge, 1], off[edge, 2]
        size = np.sqrt((o0 * o0 + o1 * o1) + o2 * o2)
        tt = np.sqrt(6.0 * abs(size) / accel)  # refine.fade_frames
        n = int(min(max(np.ceil(tt * fps), ramp), max(ramp, max_fade_s * fps)))
        for f in range(F):
            dist = (f - edge) * direction
            if dist > 0:
                x = min(max(dist / (n + 1.0), 0.0), 1.0)
                w = 1.0 - x * x * (3.0 - 2.0 * x)
            else:
                w = 0.0
            wsum[f] += w
            acc[f, 0] += w * o0
            acc[f, 1] += w * o1
            acc[f, 2] += w * o2
    for f in range(F):
        if mask[f]:
            for c in range(3):
                out[f, c] = off[f, c]
        else:
            d = max(wsum[f], 1.0)
            for c in range(3):
                out[f, c] = acc[f, c] / d
    if tau > 0:
        carry = np.zeros((F, 3))
        for e in range(edges.shape[0]):
            edge, direction = edges[e, 0], edges[e, 1]
            inner = edge - direction
            if not (0 <= inner < F and mask[inner]):  # a run of one frame: no velocity
                continue
            v0 = off[edge, 0] - off[inner, 0]
            v1 = off[edge, 1] - off[inner, 1]
            v2 = off[edge, 2] - off[inner, 2]
            for f in range(F):
                dist = float((f - edge) * direction)
                w = dist * decay[f - edge if direction > 0 else edge - f] if dist > 0 else 0.0
                carry[f, 0] += w * v0
                carry[f, 1] += w * v1
                carry[f, 2] += w * v2
        for f in range(F):
            if not mask[f]:
                for c in range(3):
                    out[f, c] += carry[f, c]


def _fade_signature(t: Any) -> Any:
    return t.none(t.Array(t.float64, 2, "C", readonly=True),
                  t.Array(t.bool_, 1, "C", readonly=True), t.float64, t.int64, t.float64,
                  t.float64, t.float64, t.Array(t.float64, 1, "C", readonly=True),
                  t.Array(t.float64, 2, "C"))


_FADE = Kernel(_fade_kernel, _fade_signature, (_runs, _run_edges))


def fade(off: NDArray[np.float64], mask: NDArray[np.bool_], fps: float) -> NDArray[np.float64]:
    """:func:`dmg.synthesis.refine._fade` compiled (the same arguments, result and bits):
    ``(F, 3)`` m."""
    o = np.ascontiguousarray(off, np.float64)
    out = np.zeros_like(o)
    tau = RELEASE_S * fps
    # The release's decay by numpy, as refine computes it (numba's exp is another library's).
    decay = np.exp(-(np.arange(o.shape[0], dtype=np.float64) - 1.0) / tau) if tau > 0 else (
        np.zeros(o.shape[0]))
    _FADE(o, np.ascontiguousarray(mask, np.bool_), float(fps), int(RAMP_FRAMES),
          float(FADE_ACCEL_M_S2), float(MAX_FADE_S), float(tau), decay, out)
    return out


KERNELS = (_IK, _TURN, _PIN_OFFSETS, _KEY_TOE_PINS, _FADE)


def two_bone_ik(
    grot_parent: NDArray[np.float64],
    hip: NDArray[np.float64],
    knee: NDArray[np.float64],
    ankle: NDArray[np.float64],
    target: NDArray[np.float64],
    hip_lrot: NDArray[np.float64],
    knee_lrot: NDArray[np.float64],
    softness: NDArray[np.float64] | float = 1.0,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """:func:`dmg.synthesis.refine.two_bone_ik` compiled: the same arguments (``(F, ...)``
    one leg or ``(F, L, ...)`` legs, ``softness`` a scalar, ``(F,)`` or ``(F, L)``) and
    results, within 1e-12."""
    one = np.asarray(hip).ndim == 2
    arrs = [np.ascontiguousarray(np.asarray(x, np.float64)[:, None] if one else x, np.float64)
            for x in (grot_parent, hip, knee, ankle, target, hip_lrot, knee_lrot)]
    F, L = arrs[1].shape[:2]
    w = np.asarray(softness, np.float64)
    if one and w.ndim == 1:
        w = w[:, None]
    soft = np.ascontiguousarray(np.broadcast_to(w, (F, L)))
    out_hip, out_knee = np.empty((F, L, 4)), np.empty((F, L, 4))
    _IK(*arrs, soft, float(SOFT_REACH_FRACTION), out_hip, out_knee)
    if one:
        return out_hip[:, 0], out_knee[:, 0]
    return out_hip, out_knee


def clean_foot_skate(
    skel: Skeleton,
    roles: JointRoles,
    lrot: NDArray[np.float64],
    root: NDArray[np.float64],
    contacts: NDArray[np.bool_],
    keys: NDArray[np.int64] | list[int],
    fps: float = 30.0,
) -> tuple[NDArray[np.float64], NDArray[np.float64], tuple[NDArray[np.float64],
                                                           NDArray[np.float64]]]:
    """:func:`dmg.synthesis.refine.clean_foot_skate` with the compiled FK and IK, and the
    result's forward kinematics: ``(lrot (F, J, 4), root (F, 3), (grot, gpos))`` (the
    clearance pass after it needs them). The pins, fades, drops and key weights are
    refine's own functions; the steps between them are refine's in its order, so a change
    there must be made here too (``tests/test_any_rig.py`` compares the two)."""
    keys = np.asarray(keys, dtype=np.int64)
    F = lrot.shape[0]
    lrot = np.array(lrot, dtype=np.float64, copy=True)
    root = np.array(root, dtype=np.float64, copy=True)
    key_lrot, key_root = lrot[keys].copy(), root[keys].copy()
    key_w = refine._key_weights(F, keys)
    grot, gpos = rot.fk_compiled(lrot, skel.local_positions(root), skel.parents)
    legs = (
        (roles.left_upleg, roles.left_knee, roles.left_foot, roles.left_toe, 0, 1),
        (roles.right_upleg, roles.right_knee, roles.right_foot, roles.right_toe, 2, 3),
    )
    targets = []
    toe_pins = []
    near_key = refine._near_keys(F, keys, fps)
    limit = PIN_SPEED * leg_length(skel.offsets, roles)
    for _hip, _knee, ankle, toe, ca, ct in legs:
        heel_down = refine._trim_runs(contacts[:, ca], refine._speed(gpos[:, ankle], fps), limit)
        toe_down = refine._trim_runs(contacts[:, ct], refine._speed(gpos[:, toe], fps), limit)
        toe_only = toe_down & ~heel_down
        off = pin_offsets(gpos[:, ankle], gpos[:, toe], heel_down, toe_only, keys)
        off[:, 1] = np.maximum(off[:, 1], 0.0) * near_key
        mask = heel_down | toe_only
        toe_pins.append(key_toe_pins(gpos[:, toe], toe_down, keys, near_key))
        off = fade(off, mask, fps)
        if PIN_SMOOTH_S > 0:
            smooth = ndimage.gaussian_filter1d(off, sigma=PIN_SMOOTH_S * fps, axis=0,
                                               mode="nearest")
            off = off + (smooth - off) * key_w[:, None]
        off = off * refine._key_weights(F, keys[~mask[keys]])[:, None]
        targets.append(gpos[:, ankle] + off)
    drop = np.zeros(F)
    for (hip, knee, ankle, *_), tgt in zip(legs, targets, strict=True):
        reach = np.maximum(DROP_REACH * (
            np.linalg.norm(skel.offsets[knee]) + np.linalg.norm(skel.offsets[ankle])),
            np.linalg.norm(gpos[:, ankle] - gpos[:, hip], axis=-1))
        d = tgt - gpos[:, hip]
        horiz2 = d[:, 0] ** 2 + d[:, 2] ** 2
        need = np.sqrt(np.maximum(reach**2 - horiz2, 0.0))
        drop = np.maximum(drop, np.maximum(-d[:, 1] - need, 0.0))
    if drop.any():
        drop = ndimage.maximum_filter1d(drop, size=2 * RAMP_FRAMES + 1)
        drop = ndimage.gaussian_filter1d(drop, sigma=RAMP_FRAMES / 2.0) * key_w
        root[:, 1] -= drop
        gpos = rot.fk_compiled(lrot, skel.local_positions(root), skel.parents)[1]
    hips, knees, ankles = (np.array([leg[k] for leg in legs]) for k in range(3))
    parents = skel.parents[hips]
    ankle_g = turn_to_toe_pins(skel, np.array([leg[3] for leg in legs]), ankles,
                                       grot[:, ankles], toe_pins, targets)
    hip_l, knee_l = two_bone_ik(grot[:, parents], gpos[:, hips], gpos[:, knees],
                                gpos[:, ankles], np.stack(targets, axis=1), lrot[:, hips],
                                lrot[:, knees], key_w[:, None])
    lrot[:, hips] = hip_l
    lrot[:, knees] = knee_l
    knee_g = rot.mul(rot.mul(grot[:, parents], hip_l), knee_l)
    lrot[:, ankles] = rot.inv_mul(knee_g, ankle_g)
    lrot[keys], root[keys] = key_lrot, key_root
    return lrot, root, rot.fk_compiled(lrot, skel.local_positions(root), skel.parents)

