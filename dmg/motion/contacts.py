"""Ground contacts per frame: foot height and speed with hysteresis.

A joint is in contact when it is low (near its clip's floor level) and slow; it enters
contact below the tight thresholds and leaves above the loose ones, so noise near a
threshold does not flicker. Hysteresis is sequential by nature; here it is vectorized by
carrying the last decisive frame forward (``maximum.accumulate`` over frame indices).
Thresholds scale with the leg length so children and giants are treated alike.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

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
    gpos = np.asarray(gpos, dtype=np.float64)
    if gpos.ndim != 3 or gpos.shape[-1] != 3:
        raise ValueError(f"global positions must have shape (F, J, 3), got {gpos.shape}")
    p = gpos[:, list(joints)]  # (F, C, 3)
    F = p.shape[0]
    h = p[..., 1]
    floor = floor_levels(h) if floor_m is None else np.asarray(floor_m)
    h = h - floor
    v = np.zeros_like(h)
    if F > 1:
        step = np.linalg.norm(np.diff(p, axis=0), axis=-1) * fps
        # Central difference where possible: speed at frame t uses t-1 and t+1.
        v[1:-1] = 0.5 * (step[1:] + step[:-1])
        v[0], v[-1] = step[0], step[-1]
    s = leg_length_m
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
