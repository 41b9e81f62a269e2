"""Ground contacts per frame: foot height and speed with hysteresis.

A joint is in contact when it is low (near its clip's floor level) and slow; it enters
contact below the tight thresholds and leaves above the loose ones, so noise near a
threshold does not flicker. Hysteresis is sequential by nature; here it is vectorized by
carrying the last decisive frame forward (``maximum.accumulate`` over frame indices).
Thresholds scale with the leg length so children and giants are treated alike.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dmg.motion.jit import Kernel

# Fractions of the leg length (~0.85 m for an adult): 2.5 cm / 5 cm of height above the
# joint's floor level, 0.45 m/s / 0.9 m/s of speed.
HEIGHT_ON = 0.03
HEIGHT_OFF = 0.06
SPEED_ON = 0.55
SPEED_OFF = 1.05


# Percentile of a joint's height over a clip taken as its floor level (see floor_levels).
FLOOR_PERCENTILE = 2.0
# Height scale of the foot-skate weight: a foot 2 cm above its floor counts fully as planted
# at 0 cm and not at all from 2 cm up.
SKATE_H_M = 0.02


def floor_levels(heights: NDArray[np.floating]) -> NDArray[np.float64]:
    """Floor level in metres per column of ``heights (F, ...)`` metres (e.g. ``(F, C)`` foot
    joint heights gives ``(C,)``): the :data:`FLOOR_PERCENTILE` (2nd) percentile over frames.

    The one floor level of the project: contact detection (so the contacts stored in every
    index), the foot-skate metric of the evaluation and the previews' ground all use it.
    A low percentile rather than the minimum, because mocap feet dip below the floor for a
    frame or two (marker noise, solver pops); the 2nd rather than the 1st because a 1-2 s
    evaluation window has only 30-60 frames, where the 1st percentile is nearly the single
    lowest frame. It is also the level the stored contacts were detected with: changing it
    would change every index's contacts and so the synthesis output.
    """
    h = np.asarray(heights, np.float64)
    F = h.shape[0]
    if F < 2:  # (np.percentile raises on no frames too)
        return np.percentile(h, FLOOR_PERCENTILE, axis=0)
    # np.percentile's "linear" method written out (its own steps, so the same bits): the
    # two order statistics around (F - 1) q by one partition, then its lerp. Its per-call
    # cost was most of contact detection over a build's thousands of clips.
    at = (F - 1) * (FLOOR_PERCENTILE / 100)
    lo = int(np.floor(at))
    g = at - lo
    part = np.partition(h, (lo, lo + 1), axis=0)
    a, b = part[lo], part[lo + 1]
    diff = b - a
    out = b - diff * (1 - g) if g >= 0.5 else a + diff * g
    out = np.where(np.isnan(h).any(axis=0), np.nan, out)  # as np.percentile: NaN in, NaN out
    return out[()] if out.ndim == 0 else out  # a scalar for one column, as np.percentile


def detect_contacts(
    gpos: NDArray[np.floating],
    fps: float,
    joints: tuple[int, ...] | list[int],
    leg_length_m: float = 0.85,
    floor_m: NDArray[np.floating] | None = None,
) -> NDArray[np.bool_]:
    """Contact flags ``(F, C) bool`` for ``joints`` (C of them) of one clip.

    gpos: ``(F, J, 3)`` metres, Y-up. floor_m: ``(C,)`` floor height per joint (default: the
    clip's own :func:`floor_levels`, so a clip recorded on a raised stage still works).
    """
    gpos = np.asarray(gpos)
    if gpos.ndim != 3 or gpos.shape[-1] != 3:
        raise ValueError(f"global positions must have shape (F, J, 3), got {gpos.shape}")
    p = np.asarray(gpos[:, list(joints)], np.float64)  # (F, C, 3)
    F = p.shape[0]
    floor = floor_levels(p[..., 1]) if floor_m is None else np.asarray(floor_m)
    s = leg_length_m
    if F > 1 and _KERNEL.ready:  # the same flags, compiled (index builds: see warm)
        out = np.empty(p.shape[:2], np.bool_)
        _KERNEL(np.ascontiguousarray(p), np.array(np.broadcast_to(floor, p.shape[1:2]), np.float64),
                float(fps), HEIGHT_ON * s, HEIGHT_OFF * s, SPEED_ON * s, SPEED_OFF * s, out)
        return out
    h = p[..., 1] - floor
    v = np.zeros_like(h)
    if F > 1:
        step = np.linalg.norm(np.diff(p, axis=0), axis=-1) * fps
        # Central difference where possible: speed at frame t uses t-1 and t+1.
        v[1:-1] = 0.5 * (step[1:] + step[:-1])
        v[0], v[-1] = step[0], step[-1]
    on = (h < HEIGHT_ON * s) & (v < SPEED_ON * s)
    off = (h > HEIGHT_OFF * s) | (v > SPEED_OFF * s)
    decisive = on | off
    idx = np.where(decisive, np.arange(F)[:, None], -1)
    idx = np.maximum.accumulate(idx, axis=0)
    state = np.where(idx >= 0, np.take_along_axis(on, np.maximum(idx, 0), axis=0), False)
    # Drop one-frame blips either way: a closing (kept where already on) then an opening
    # along time with a 3-frame window and off beyond the clip, as scipy.ndimage's
    # binary_closing / binary_opening (border 0) compute them, without their per-call cost
    # (four calls were a third of this function over a build's thousands of clips).
    state = _erode3(_dilate3(state)) | state
    return _dilate3(_erode3(state))


def _contacts_kernel(p: Any, floor: Any, fps: float, h_on: float, h_off: float, v_on: float,
                     v_off: float, out: Any) -> None:
    """:func:`detect_contacts`' flags ``out (F, C) bool`` (F >= 2) from ``p (F, C, 3)``
    float64 metres and ``floor (C,)``, thresholds already scaled by the leg length: numpy's
    steps one frame at a time, in its order of operations (the same bits; a build's
    thousands of clips spent 10 % of their time in numpy's per-call overhead here)."""
    F, C = p.shape[0], p.shape[1]
    step = np.empty(F - 1)
    raw = np.empty(F, np.bool_)
    tmp = np.empty(F, np.bool_)
    for c in range(C):
        for t in range(F - 1):
            dx = p[t + 1, c, 0] - p[t, c, 0]
            dy = p[t + 1, c, 1] - p[t, c, 1]
            dz = p[t + 1, c, 2] - p[t, c, 2]
            # np.linalg.norm's add.reduce: the first term plus the pairwise sum of the rest.
            step[t] = math.sqrt(dx * dx + (dy * dy + dz * dz)) * fps
        last = False
        for t in range(F):
            h = p[t, c, 1] - floor[c]
            if t == 0:
                v = step[0]
            elif t == F - 1:
                v = step[F - 2]
            else:
                v = 0.5 * (step[t] + step[t - 1])
            on = h < h_on and v < v_on
            if on or h > h_off or v > v_off:
                last = on
            raw[t] = last
        # erode(dilate(raw)) | raw, then dilate(erode(.)) (see _dilate3 and _erode3),
        # through ``tmp`` and the output column.
        o = out[:, c]
        for t in range(F):  # dilate raw -> tmp
            tmp[t] = raw[t] or (t > 0 and raw[t - 1]) or (t + 1 < F and raw[t + 1])
        for t in range(F):  # erode tmp, or raw -> o
            o[t] = (0 < t < F - 1 and tmp[t] and tmp[t - 1] and tmp[t + 1]) or raw[t]
        for t in range(F):  # erode o -> tmp
            tmp[t] = 0 < t < F - 1 and o[t] and o[t - 1] and o[t + 1]
        for t in range(F):  # dilate tmp -> o
            o[t] = tmp[t] or (t > 0 and tmp[t - 1]) or (t + 1 < F and tmp[t + 1])


_KERNEL = Kernel(_contacts_kernel, lambda t: t.none(
    t.Array(t.float64, 3, "C"), t.Array(t.float64, 1, "C"), t.float64, t.float64, t.float64,
    t.float64, t.float64, t.Array(t.bool_, 2, "C")))


def warm() -> None:
    """Compile (or load from numba's cache) the contacts kernel in this process: from then
    on :func:`detect_contacts` uses it."""
    _KERNEL.compiled()


def _dilate3(x: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """``x (F, ...)`` on where it or a neighbouring frame is on."""
    out = x.copy()
    out[1:] |= x[:-1]
    out[:-1] |= x[1:]
    return out


def _erode3(x: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """``x (F, ...)`` on where it and both neighbouring frames are on (off at the ends)."""
    out = x.copy()
    out[1:] &= x[:-1]
    out[:-1] &= x[1:]
    out[0] = out[-1] = False
    return out


def contact_changes(contacts: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """``(F,)`` True at frames where any contact flag differs from the previous frame."""
    c = np.asarray(contacts)
    out = np.zeros(c.shape[0], dtype=bool)
    out[1:] = np.any(c[1:] != c[:-1], axis=-1)
    return out


def foot_skate_cm_s(
    gpos: NDArray[np.floating],
    fps: float,
    joints: list[int] | tuple[int, ...],
    floor_m: NDArray[np.floating] | None = None,
) -> float:
    """Mean height-weighted horizontal foot speed in cm/s.

    Weight ``clamp(2 - 2**(h/H), 0, 1)`` with ``h`` the height above the joint's floor level
    (``floor_m``, by default the motion's own :func:`floor_levels`) and ``H`` = 2 cm.
    """
    p = np.asarray(gpos, np.float64)[:, list(joints)]
    if p.shape[0] < 2:
        return 0.0
    floor = floor_levels(p[..., 1]) if floor_m is None else np.asarray(floor_m)
    h = 0.5 * (p[1:, :, 1] + p[:-1, :, 1]) - floor
    w = np.clip(2.0 - np.power(2.0, h / SKATE_H_M), 0.0, 1.0)
    v = np.linalg.norm(p[1:, :, [0, 2]] - p[:-1, :, [0, 2]], axis=-1) * fps
    return float(np.mean(w * v) * 100.0)
