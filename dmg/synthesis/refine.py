"""Refinement of the intermediate motion: foot-skate cleanup with analytic two-bone IK.

Contacts come from the database's labels carried along the path. While a foot is in
contact its pinned joint (the ankle while the heel is down, else the toe) keeps one
horizontal position; the leg is solved analytically (hip and knee rotations, the ankle's
world rotation kept) and the root is lowered smoothly wherever a target is out of reach.
Offsets fade in and out around contacts and vanish at keyframes, which stay exact.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from dmg.motion import rotations as rot
from dmg.motion import snaps
from dmg.motion.contacts import SPEED_OFF, SPEED_ON
from dmg.motion.curves import smoothstep
from dmg.motion.roles import JointRoles, leg_length
from dmg.motion.skeleton import Skeleton

RAMP_FRAMES = 5
# A planted foot is kept from sinking below its key's height, and its toe on the key's toe
# path, for this long from the key, fading out over as long again (a smoothstep): the time a
# splice's decaying offset moves it (blend.SPLICE_FRAMES database frames at 30 fps), and no
# further (clean_foot_skate).
KEY_HOLD_S = 10.0 / 30.0
# A pin's offset fades in before its contact run and out after it over at least RAMP_FRAMES
# and, for a large offset, long enough that the fade adds at most FADE_ACCEL_M_S2 to the
# foot's acceleration (a smoothstep over T seconds peaks at 6 d / T^2): a 10 cm offset
# dropped in 5 frames at 30 fps adds ~22 m/s^2 at the ankle and more at a near-straight knee
# (a snap), over 10 frames ~5. At most MAX_FADE_S.
FADE_ACCEL_M_S2 = 5.0
MAX_FADE_S = 0.5
# Leg lengths per second: the ends of a contact run where the foot moves faster are not pinned
# (between the contact detection's entry and exit speeds, 0.55 and 1.05). The heel of a
# database contact run often lifts at up to ~0.8 leg/s while still labelled down; pinned
# there, the ankle is held back by centimetres that the leg, stretched behind, lets go at
# toe-off. 0.75 (was 0.8) after the transition blending: held-out 2 s 22 -> 20 snap frames,
# MPJPE 4.049 -> 4.047 cm, foot skate 4.555 -> 4.553 (0.7: 20, 4.045, 4.567).
PIN_SPEED = 0.75
assert SPEED_ON < PIN_SPEED < SPEED_OFF
# A pin's offset may be smoothed over this time (Gaussian sigma, s; 0 = off). Where a pin
# lets go, its offset's velocity steps from the foot's (held still) to the fade's (zero
# slope): up to PIN_SPEED leg lengths per second in one frame, which an ankle takes but a
# knee near full reach turns into a bent-to-straight snap. Smoothing spreads the step over
# a few frames, at the price of slide at the run's ends: alone, on the held-out 2-s protocol,
# 0.025 s halves the snap frames (78 -> 38) but costs 0.11 cm/s of foot skate (4.62 -> 4.73);
# 0.05 s costs 0.30. After RELEASE_S (below) has taken most of the step out of the release,
# 0.015 s (nearly a 3-tap filter at 30 fps) removes more without costing skate (README).
PIN_SMOOTH_S = 0.015
# Where a pin lets go, its offset keeps the velocity it had inside the run for a moment,
# decaying over this time constant (s): the offset outside the run is the usual fade plus
# ``v * d * exp(-(d - 1) / tau)`` (d frames from the run, v its last step per frame), so
# the first frame out moves by the run's last step. The foot leaves its pin accelerating
# from rest instead of jumping to the path's speed in one frame; held back a little longer,
# it also slides less.
RELEASE_S = 0.1
# The root is lowered where a pinned ankle's target lies beyond this fraction of the leg or
# beyond the leg's own extension, whichever is more (a leg always reaches its own ankle).
# Lower values keep the legs further from full reach, where the knee angle changes fastest:
# 0.99 and 0.98 remove a few more knee snaps at toe-off (held-out 2 s: 47 -> 42 -> 40 before
# the transition blending) but lower the hips more (MPJPE +0.005 / +0.019 cm).
DROP_REACH = 0.995


def _intervals(mask: NDArray[np.bool_]) -> list[tuple[int, int]]:
    """[start, stop) runs of True."""
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist(), strict=True))


def _trim_runs(mask: NDArray[np.bool_], speed: NDArray[np.float64], limit: float
               ) -> NDArray[np.bool_]:
    """``mask`` with each run's leading and trailing frames dropped while ``speed`` there is
    above ``limit``: a contact run of the database (hysteresis: it ends only above the loose
    speed) holds on into the push-off, while the foot already moves at up to ~0.9 m/s; pinned
    there, the foot is held back by ~10 cm that must then be let go within a few frames, and
    the leg, stretched to full reach behind the body, straightens at the knee (a snap)."""
    out = mask.copy()
    for a, b in _intervals(mask):
        while a < b and speed[b - 1] > limit:
            b -= 1
            out[b] = False
        while a < b and speed[a] > limit:
            out[a] = False
            a += 1
    return out


def _pin_offsets(
    ankle: NDArray[np.float64],
    toe: NDArray[np.float64],
    heel_down: NDArray[np.bool_],
    toe_only: NDArray[np.bool_],
    keys: NDArray[np.int64],
) -> NDArray[np.float64]:
    """Offsets ``(F, 3)`` m moving the ankle so that the foot stays planted during
    each contact run: the ankle's position held while the heel is down, the toe's while only
    the toe is (the ankle keeps its world rotation, so the toe's offset is the ankle's).

    A run's phases chain without a jump: where the heel lifts, the toe is pinned where the
    pinned foot put it, and the other way round. One phase of each run is the anchor, pinned
    at a keyframe inside it (so the key is untouched; between two keys the pin moves
    linearly from one to the other), otherwise at the run's middle frame (half of the drift
    goes each way); the others follow from it, forwards and backwards.

    A run that holds a key has the vertical offset to the key's pin as well (the caller keeps
    only its lifting part near the key): the key's foot is the real one, while the path's
    leaving it need not be (a splice's local offsets, decaying over frames, do not cancel in
    world space as they do at the key: a standing clip's toe sank 8 mm within 3 frames of
    its first key, a snap against a standing label's 2 mm kink). Runs between keys get no
    vertical offset (only their horizontal drift is skate).
    """
    off = np.zeros_like(ankle)
    phase = np.where(heel_down, 1, np.where(toe_only, 2, 0))
    for a, b in _intervals(phase > 0):
        cuts = [a, *(a + 1 + np.flatnonzero(np.diff(phase[a:b]))).tolist(), b]
        subs = list(zip(cuts[:-1], cuts[1:], strict=True))
        inside = keys[(keys >= a) & (keys < b)]
        anchor_frame = int(inside[0]) if inside.size else (a + b - 1) // 2
        first = next(i for i, (s, e) in enumerate(subs) if s <= anchor_frame < e)
        ax = [0, 1, 2] if inside.size else [0, 2]

        def pos(s: int) -> NDArray[np.float64]:
            return ankle if phase[s] == 1 else toe

        s0, e0 = subs[first]
        p = pos(s0)
        ks = inside[(inside >= s0) & (inside < e0)]
        if ks.size >= 2:  # pinned at both keys, moving linearly between them
            k0, k1 = int(ks[0]), int(ks[-1])
            w = np.clip((np.arange(s0, e0) - k0) / max(k1 - k0, 1), 0.0, 1.0)[:, None]
            pin = (1.0 - w) * p[k0] + w * p[k1]
        else:
            pin = np.broadcast_to(p[anchor_frame], (e0 - s0, 3))
        off[s0:e0, ax] = pin[:, ax] - p[s0:e0, ax]
        for s, e in subs[first + 1 :]:  # forwards: continue the previous frame's offset
            p = pos(s)
            off[s:e, ax] = p[s, ax] + off[s - 1, ax] - p[s:e, ax]
        for s, e in reversed(subs[:first]):  # backwards: lead into the next frame's offset
            p = pos(s)
            off[s:e, ax] = p[e - 1, ax] + off[e, ax] - p[s:e, ax]
    return off


def _key_toe_pins(toe: NDArray[np.float64], down: NDArray[np.bool_], keys: NDArray[np.int64],
                  near_key: NDArray[np.float64]
                  ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Where a toe in contact (``down (F,)``) holds its keys' position: ``(weight (F,),
    target (F, 3) m)``. On each run of ``down`` that holds a key the target is the toe
    ``toe (F, 3)`` of the run's keys, moving linearly between them (as :func:`_pin_offsets`
    moves a pin) and the nearest key's outside them; the weight is 1 there and fades to 0
    over ``RAMP_FRAMES`` past the run's ends, times ``near_key (F,)`` (:func:`_near_keys`).
    Runs without a key get weight 0."""
    F = down.shape[0]
    w = np.zeros(F)
    tgt = toe.copy()
    t = np.arange(F)
    for a, b in _intervals(down):
        inside = np.sort(keys[(keys >= a) & (keys < b)])
        if not inside.size:
            continue
        lo, hi = max(a - RAMP_FRAMES, 0), min(b + RAMP_FRAMES, F)
        span = t[lo:hi]
        dist = np.maximum(np.maximum(a - span, span - (b - 1)), 0)
        ww = 1.0 - smoothstep(dist / (RAMP_FRAMES + 1.0))
        i1 = np.clip(np.searchsorted(inside, span), 0, inside.size - 1)
        i0 = np.clip(np.searchsorted(inside, span, side="right") - 1, 0, inside.size - 1)
        k0, k1 = inside[i0], inside[i1]
        u = np.where(k1 > k0, (span - k0) / np.maximum(k1 - k0, 1), 0.0)[:, None]
        take = ww > w[lo:hi]
        w[lo:hi] = np.where(take, ww, w[lo:hi])
        tgt[lo:hi] = np.where(take[:, None], (1.0 - u) * toe[k0] + u * toe[k1], tgt[lo:hi])
    return w * near_key, tgt


def _near_keys(num_frames: int, keys: NDArray[np.int64], fps: float) -> NDArray[np.float64]:
    """``(F,)`` 1 within :data:`KEY_HOLD_S` of a key, falling smoothly to 0 at twice that
    (frames at ``fps``)."""
    if not keys.size:
        return np.zeros(num_frames)
    hold = KEY_HOLD_S * fps
    dist = np.min(np.abs(np.arange(num_frames)[:, None] - keys[None, :]), axis=1)
    return 1.0 - smoothstep(np.clip((dist - hold) / (hold + 1.0), 0.0, 1.0))


def _turn_to_toe_pins(skel: Skeleton, toes: NDArray[np.int64], ankles: NDArray[np.int64],
                      ankle_g: NDArray[np.float64],
                      pins: list[tuple[NDArray[np.float64], NDArray[np.float64]]],
                      targets: list[NDArray[np.float64]]) -> NDArray[np.float64]:
    """The feet's world rotations ``ankle_g (F, 2, 4)`` turned, by each leg's weight, about
    their ankle targets ``targets[leg] (F, 3)`` m so the toe points at its pin
    (:func:`_key_toe_pins`; a toe that is not the ankle's child is left alone). Near a key a
    planted toe thus stays on its key's toe path: a splice's decaying offsets turn the
    path's foot, and with the ankle pinned the toe swings about it (a kink of a few mm, a
    snap against a standing label's thresholds)."""
    out = np.array(ankle_g, np.float64, copy=True)
    for leg, ((w, toe_tgt), tgt) in enumerate(zip(pins, targets, strict=True)):
        toe = int(toes[leg])
        on = np.flatnonzero(w > 0)
        if on.size and int(skel.parents[toe]) == int(ankles[leg]):
            d_now = rot.rotate(out[on, leg], skel.offsets[toe])
            turn = rot.between(d_now, toe_tgt[on] - tgt[on])
            ident = np.broadcast_to(np.array([1.0, 0.0, 0.0, 0.0]), turn.shape)
            out[on, leg] = rot.mul(rot.slerp(ident, turn, w[on]), out[on, leg])
    return out


def _speed(p: NDArray[np.float64], fps: float) -> NDArray[np.float64]:
    """Horizontal speed ``(F,)`` m/s of positions ``p (F, 3)`` m, central differences."""
    v = np.zeros(p.shape[0])
    if p.shape[0] > 1:
        step = np.linalg.norm(np.diff(p[:, [0, 2]], axis=0), axis=-1) * fps
        v[1:-1] = 0.5 * (step[1:] + step[:-1])
        v[0], v[-1] = step[0], step[-1]
    return v


def fade_frames(offset_m: float, fps: float) -> int:
    """Frames over which an offset of ``offset_m`` metres fades (see FADE_ACCEL_M_S2)."""
    # Scalars: math, not numpy (called per contact run's edge, numpy's overhead dominated).
    t = math.sqrt(6.0 * abs(offset_m) / FADE_ACCEL_M_S2)
    return int(min(max(math.ceil(t * fps), RAMP_FRAMES), max(RAMP_FRAMES, MAX_FADE_S * fps)))


def _fade(off: NDArray[np.float64], mask: NDArray[np.bool_], fps: float) -> NDArray[np.float64]:
    """Offsets ``(F, 3)`` of the contact runs (``mask``) extended beyond them: each run's
    first and last offset fade smoothly to zero over :func:`fade_frames` frames before and
    after it. Between two runs whose fades overlap the two are mixed with weights that sum
    to at most 1, so the correction never exceeds the larger of the two. Each run's end also
    carries its last step outwards (:data:`RELEASE_S`)."""
    F = off.shape[0]
    runs = _intervals(mask)
    if not runs:
        return off
    out = np.where(mask[:, None], off, 0.0)
    wsum = np.zeros(F)
    acc = np.zeros_like(off)
    t = np.arange(F, dtype=np.float64)
    for a, b in runs:
        for edge, direction in ((a, -1), (b - 1, 1)):
            n = fade_frames(float(np.linalg.norm(off[edge])), fps)
            dist = (t - edge) * direction  # frames away from the run, on its outer side
            w = np.where(dist > 0, 1.0 - smoothstep(dist / (n + 1.0)), 0.0)
            wsum += w
            acc += w[:, None] * off[edge][None]
    gap = ~mask
    out[gap] = acc[gap] / np.maximum(wsum[gap], 1.0)[:, None]
    if RELEASE_S > 0:
        tau = RELEASE_S * fps
        carry = np.zeros_like(off)
        for a, b in runs:
            for edge, direction in ((a, -1), (b - 1, 1)):
                inner = edge - direction
                if not (a <= inner < b):
                    continue
                v = off[edge] - off[inner]  # m per frame, outward
                dist = (t - edge) * direction
                # The first frame out moves by the run's last step (continuous velocity).
                w = np.where(dist > 0, dist * np.exp(-(dist - 1.0) / tau), 0.0)
                carry += w[:, None] * v[None]
        out[gap] += carry[gap]
    return out


def _key_weights(num_frames: int, keys: NDArray[np.int64]) -> NDArray[np.float64]:
    """``(F,)`` 0 at each key rising smoothly to 1 over ``RAMP_FRAMES``: nothing may move at a
    key, so corrections ramp in around it. Smooth (zero slope at the key) because the pairs
    on either side of a key are refined apart: linear ramps would leave each side its own
    slope there, a velocity step at every key between pairs."""
    if not keys.size:
        return np.ones(num_frames)
    dist = np.min(np.abs(np.arange(num_frames)[:, None] - keys[None, :]), axis=1)
    return smoothstep(np.clip(dist / float(RAMP_FRAMES), 0.0, 1.0))


# Soft reach (after Andy Dill's "soft IK"): a chain asked to reach beyond this fraction of
# its full length gets there along an exponential that only tends to the full length. The
# knee angle of an exact two-bone solve goes as the square root of the missing length, so
# its speed is unbounded as the leg straightens: a target moving 1 mm near full reach turns
# the knee by degrees in one frame (the bent-to-straight snap). Softened, the knee turns at
# most ~0.1 rad per cm of target motion; the price is an ankle up to SOFT_REACH_FRACTION / e
# of the leg (3 mm for an adult) short of a target at or beyond full reach. 0.01 (was 0.005,
# now that keys are solved exactly and the soft reach ramps in beside them): held-out 2-s
# foot skate 4.60 -> 4.56 cm/s with the transition blending, snap frames unchanged.
SOFT_REACH_FRACTION = 0.01


def soft_reach(
    d: NDArray[np.float64], length: NDArray[np.float64] | float,
    fraction: float = SOFT_REACH_FRACTION,
) -> NDArray[np.float64]:
    """Distances ``d`` (m) a chain of full ``length`` (m) is asked to span, softened: ``d``
    itself up to ``(1 - fraction) * length``, then ``length - s * exp(-(d - (length - s)) / s)``
    with ``s = fraction * length``, smooth (C1) at the start and always short of
    ``length``."""
    s = fraction * np.asarray(length, np.float64)
    start = np.asarray(length, np.float64) - s
    over = np.maximum(d - start, 0.0)
    return np.where(d > start, start + s * (1.0 - np.exp(-over / np.maximum(s, 1e-12))), d)


def _knee_angle(d: NDArray[np.float64], lab: NDArray[np.float64], lcb: NDArray[np.float64]
                ) -> NDArray[np.float64]:
    """Interior knee angle (rad, pi = straight) of a chain of bones ``lab``, ``lcb`` whose
    ends are ``d`` apart (law of cosines)."""
    return np.arccos(np.clip((lab**2 + lcb**2 - d**2) / (2 * lab * lcb), -1.0, 1.0))


def _hinge_axes(
    a_gr: NDArray[np.float64], a: NDArray[np.float64], b: NDArray[np.float64],
    c: NDArray[np.float64],
) -> NDArray[np.float64]:
    """World bend axes ``(F, 3)`` (or ``(F, L, 3)`` for L legs at once) of a knee: the
    bend-plane normal ``(c - a) x (b - a)`` averaged in the thigh's frame over the frames
    (weighted by its squared length, so the bent frames decide), then carried by the thigh.
    A knee is a hinge fixed in the thigh, so the axis is the same there every frame;
    measured per frame it is noise on a nearly straight leg, and an IK that bends a straight
    knee about noise swings the knee from side to side each frame. A leg straight
    throughout bends about the thigh's axis most perpendicular to the thigh bone."""
    n = np.cross(c - a, b - a)
    local = rot.inv_rotate(a_gr, n)
    w = np.sum(n * n, axis=-1, keepdims=True)
    sums = np.sum(local * w, axis=0)
    thighs = np.mean(rot.inv_rotate(a_gr, b - a), axis=0)
    axes = np.empty_like(sums)
    for i in np.ndindex(sums.shape[:-1]):  # per leg of a batch ``(F, L, 3)``: a few
        axis, thigh = sums[i].copy(), thighs[i].copy()
        thigh /= max(float(np.linalg.norm(thigh)), 1e-12)
        axis -= thigh * float(axis @ thigh)  # a hinge is perpendicular to its bone
        if np.linalg.norm(axis) < 1e-9:
            e = np.eye(3)[int(np.argmin(np.abs(thigh)))]
            axis = np.cross(thigh, e)
        axes[i] = axis / np.linalg.norm(axis)
    return rot.rotate(a_gr, np.broadcast_to(axes, a.shape))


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
    """New local rotations ``(F, 4)`` of hip and knee putting the ankle on ``target (F, 3)``
    (or as near as :func:`soft_reach` allows). Also batched over legs: ``(F, L, ...)``
    inputs give ``(F, L, 4)``, each leg exactly as alone.

    Analytic, after Holden's two-joint IK: bend the knee in its hinge plane
    (:func:`_hinge_axes`), then swing the hip so the chain points at the target. The knee
    bends by the change of the soft-reach solution between the leg's own extension and the
    target's, so a frame whose target is its own ankle keeps its pose exactly, and the knee
    angle is a smooth function of the target (no bent-to-straight snap at full reach).

    softness: ``(F,)`` / ``(F, L)`` or a scalar in [0, 1], how much of the soft reach is used
    (the knee angle is blended between the soft and the exact solution). A leg in the soft
    zone is bent a little even when its target is its own ankle; at 0 the exact solution
    keeps it as it is. The foot clean-up passes its key ramps, so a key (whose pose is
    restored exactly) and the frames beside it are solved alike.
    """
    a, b, c, t = hip, knee, ankle, target
    lab = np.linalg.norm(b - a, axis=-1)
    lcb = np.linalg.norm(b - c, axis=-1)
    full = lab + lcb

    def nrm(v: NDArray[np.float64]) -> NDArray[np.float64]:
        return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-9)

    def angle(u: NDArray[np.float64], v: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.arccos(np.clip(np.sum(nrm(u) * nrm(v), axis=-1), -1.0, 1.0))

    a_gr = rot.mul(grot_parent, hip_lrot)
    b_gr = rot.mul(a_gr, knee_lrot)
    axis0 = _hinge_axes(a_gr, a, b, c)
    # Signed angles in the hinge plane: the bend measured about the hinge axis, so a knee
    # bent the anatomical way is below pi and the fix-up rotations turn the right way.
    ba_bc_0 = angle(a - b, c - b)
    ac_ab_0 = angle(c - a, b - a)
    lat = np.maximum(np.linalg.norm(t - a, axis=-1), np.abs(lab - lcb) + 1e-6)
    ba_bc_1 = _knee_angle(soft_reach(lat, full), lab, lcb)
    if not np.all(np.equal(softness, 1.0)):
        w = np.asarray(softness, np.float64)
        ba_bc_1 = w * ba_bc_1 + (1.0 - w) * _knee_angle(np.minimum(lat, full), lab, lcb)
    # The hip angle of the bent chain, by its geometry (smooth through a straight leg,
    # unlike the law of cosines on the chain length).
    ac_ab_1 = np.arctan2(lcb * np.sin(ba_bc_1), lab - lcb * np.cos(ba_bc_1))
    phi, psi = ac_ab_1 - ac_ab_0, ba_bc_1 - ba_bc_0
    # Where the bend puts the ankle (the hinge axis is not exactly normal to this frame's
    # chain, so it leaves the hip-ankle line): the swing is measured from there.
    turn_hip = rot.from_axis_angle(axis0, phi)
    bent = a + rot.rotate(turn_hip, b - a) + rot.rotate(
        rot.mul(turn_hip, rot.from_axis_angle(axis0, psi)), c - b)
    ac_at_0 = angle(bent - a, t - a)
    axis1 = nrm(np.cross(bent - a, t - a))
    r0 = rot.from_axis_angle(rot.inv_rotate(a_gr, axis0), phi)
    r1 = rot.from_axis_angle(rot.inv_rotate(b_gr, axis0), psi)
    r2 = rot.from_axis_angle(rot.inv_rotate(a_gr, axis1), ac_at_0)
    # Bend first, then swing onto the target: in the hip's local frame the swing r2 must be
    # the outer factor.
    return rot.mul(hip_lrot, rot.mul(r2, r0)), rot.mul(knee_lrot, r1)


def _positions(grot: NDArray[np.float64], lpos: NDArray[np.float64], parents: NDArray[np.integer]
               ) -> NDArray[np.float64]:
    """``(F, J, 3)`` m: the global positions of :func:`dmg.motion.rotations.fk` bit for bit,
    given its global rotations ``grot (F, J, 4)`` (unchanged by a new root translation)."""
    gpos = np.array(lpos, np.float64, copy=True)
    for idx, par in rot.hierarchy_levels(tuple(int(p) for p in parents)):
        gpos[:, idx] = rot.rotate(grot[:, par], lpos[:, idx]) + gpos[:, par]
    return gpos


def clean_foot_skate(
    skel: Skeleton,
    roles: JointRoles,
    lrot: NDArray[np.float64],
    root: NDArray[np.float64],
    contacts: NDArray[np.bool_],
    keys: NDArray[np.int64] | list[int],
    fps: float = 30.0,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Pin feet during contacts; returns new ``(lrot (F, J, 4), root (F, 3))``.

    contacts: ``(F, 4)`` left ankle, left toe, right ankle, right toe. keys: frame indices
    that must not change. fps: frame rate (pins fade over times, not frame counts).
    """
    keys = np.asarray(keys, dtype=np.int64)
    F = lrot.shape[0]
    lrot = np.array(lrot, dtype=np.float64, copy=True)
    root = np.array(root, dtype=np.float64, copy=True)
    key_lrot, key_root = lrot[keys].copy(), root[keys].copy()
    key_w = _key_weights(F, keys)
    grot, gpos = rot.fk(lrot, skel.local_positions(root), skel.parents)
    legs = (
        (roles.left_upleg, roles.left_knee, roles.left_foot, roles.left_toe, 0, 1),
        (roles.right_upleg, roles.right_knee, roles.right_foot, roles.right_toe, 2, 3),
    )
    targets = []
    toe_pins = []
    near_key = _near_keys(F, keys, fps)
    # Pins hold only while the foot is slower than PIN_SPEED (see _trim_runs).
    limit = PIN_SPEED * leg_length(skel.offsets, roles)
    for _hip, _knee, ankle, toe, ca, ct in legs:
        heel_down = _trim_runs(contacts[:, ca], _speed(gpos[:, ankle], fps), limit)
        toe_only = _trim_runs(contacts[:, ct], _speed(gpos[:, toe], fps), limit) & ~heel_down
        off = _pin_offsets(gpos[:, ankle], gpos[:, toe], heel_down, toe_only, keys)
        # Height, near keys only: a foot that sinks below its key's is lifted back (it
        # would go into the floor the key stands on); one that rises from it keeps the
        # path's motion (a heel lifting).
        off[:, 1] = np.maximum(off[:, 1], 0.0) * near_key
        mask = heel_down | toe_only
        toe_pins.append(_key_toe_pins(gpos[:, toe], _trim_runs(
            contacts[:, ct], _speed(gpos[:, toe], fps), limit), keys, near_key))
        # A key inside a contact run is that run's pin, so its offset is zero already and
        # the foot stays planted right up to the key. Only keys outside the runs need the
        # correction ramped out (else a fade reaching them would move them).
        off = _fade(off, mask, fps)
        if PIN_SMOOTH_S > 0:  # not at keys: a key inside a run keeps its pin exactly
            smooth = ndimage.gaussian_filter1d(off, sigma=PIN_SMOOTH_S * fps, axis=0,
                                               mode="nearest")
            off = off + (smooth - off) * key_w[:, None]
        off = off * _key_weights(F, keys[~mask[keys]])[:, None]
        targets.append(gpos[:, ankle] + off)
    # Lower the root where a target is out of the leg's reach (smoothly, never at keys). A leg
    # reaches its own ankle whatever its extension: a straight standing leg with its target
    # on its ankle needs no drop (dropped by millimetres, the exact solve bends a straight
    # knee by degrees, and at a key, where nothing may move, it snaps back straight).
    drop = np.zeros(F)
    for (hip, knee, ankle, *_), tgt in zip(legs, targets, strict=True):
        reach = np.maximum(DROP_REACH * (
            np.linalg.norm(skel.offsets[knee]) + np.linalg.norm(skel.offsets[ankle])),
            np.linalg.norm(gpos[:, ankle] - gpos[:, hip], axis=-1))
        d = tgt - gpos[:, hip]
        horiz2 = d[:, 0] ** 2 + d[:, 2] ** 2
        need = np.sqrt(np.maximum(reach**2 - horiz2, 0.0))  # largest allowed vertical span
        drop = np.maximum(drop, np.maximum(-d[:, 1] - need, 0.0))
    if drop.any():
        drop = ndimage.maximum_filter1d(drop, size=2 * RAMP_FRAMES + 1)
        drop = ndimage.gaussian_filter1d(drop, sigma=RAMP_FRAMES / 2.0) * key_w
        root[:, 1] -= drop
        # A root translation leaves the global rotations as they were: positions only.
        gpos = _positions(grot, skel.local_positions(root), skel.parents)
    # Both legs in one batch (the solve is per frame and leg; numpy's per-call overhead is
    # most of its cost on a pair's frames). The legs' chains are disjoint, so each solve
    # sees the pose the other leg's leaves.
    hips, knees, ankles = (np.array([leg[k] for leg in legs]) for k in range(3))
    parents = skel.parents[hips]
    ankle_g = _turn_to_toe_pins(skel, np.array([leg[3] for leg in legs]), ankles,
                                grot[:, ankles], toe_pins, targets)
    hip_l, knee_l = two_bone_ik(
        grot[:, parents],
        gpos[:, hips],
        gpos[:, knees],
        gpos[:, ankles],
        np.stack(targets, axis=1),
        lrot[:, hips],
        lrot[:, knees],
        key_w[:, None],  # exact solves at keys, soft ones from RAMP_FRAMES away
    )
    lrot[:, hips] = hip_l
    lrot[:, knees] = knee_l
    # Keep the ankle's world orientation, so the foot stays flat on the floor.
    knee_g = rot.mul(rot.mul(grot[:, parents], hip_l), knee_l)
    lrot[:, ankles] = rot.inv_mul(knee_g, ankle_g)
    # Offsets are zero at keys, but the IK's clamps leave ~1e-7 rad; keys must be bit-exact.
    lrot[keys], root[keys] = key_lrot, key_root
    return lrot, root


# --------------------------------------------------------------------------------------------
# De-spiking: what a mocap clean-up tool does to a glitch. The database's clips have frames
# that snap by themselves (a planted foot jumping for a frame, a knee flicking straight), and
# a path copies them; splices and the foot IK add a few of their own. After the path is
# assembled, frames where a joint's acceleration exceeds a margin under its label's snap
# threshold are smoothed locally, on the rotations that move that joint (README "Snaps").

# Frames are smoothed until every joint's acceleration is below this fraction of its snap
# threshold: the pipeline knows only the database's thresholds, while ``dmg eval`` measures
# against the ground truth's (topped up with the database's), which differ by label and clip.
DESPIKE_MARGIN = 0.85
# Rounds of detection and smoothing: each round widens the window (a glitch over several
# frames needs a wider one than a single displaced frame). The cost is one FK per round, and
# a pair without a spike pays only the first detection.
DESPIKE_ROUNDS = 8
# Rounds dropped in a row (each made the spikes worse) after which the pass gives up.
DESPIKE_STALL = 2
# Gaussian sigma of the first round, in strides (frames at 30 fps, 4 frames at 120); it grows
# by this much every second round. The window around a spike is 2.5 sigma + 1 stride each side.
DESPIKE_SIGMA_FRAMES = 1.0
# Weights ramp from 0 at a key to 1 over this many strides (a smoothstep): keys never move,
# and at 30 fps the frame beside one is smoothed fully (2 gave the same held-out snaps on
# an earlier version of the pass).
DESPIKE_KEY_FRAMES = 1


def _despike_chains(parents: NDArray[np.integer], root: int, acc: NDArray[np.float64],
                    limit: NDArray[np.float64]) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """What to smooth for each spike: ``(rot_mask (F, J), root_mask (F,))``, the world
    rotations and the frames of the root translation, from the accelerations ``acc (F, J)``
    m/s^2 and their limits ``limit (J,)``; ``root`` is the joint that carries the root
    translation (:attr:`Skeleton.root`).

    A joint's position is moved by its ancestors' rotations and the root translation. The
    spike of joint ``j`` comes from the rotations between it and its lowest ancestor ``a``
    that is under its own limit (the anchor; the root translation as well when every
    ancestor is over, up to the root joint). The whole subtree of ``a`` is smoothed (``a``
    included), not only that chain: smoothing all world rotations below a joint alike
    smooths the positions there alike (to first order), so what they cancel stays
    cancelled. A foot below a snapping knee keeps its path (a planted one stays planted)
    instead of being swung by a smoothed thigh while the IK's knee still counters the old
    one, and a chest and arms that hold steady over jerking hips stay steady. (Measured
    against ``j``'s limit instead of each ancestor's own, a standing clip's toe, whose limit
    is a few m/s^2, would smooth the whole leg.) Joints above the root joint (Bandai's
    ``joint_Root`` at the world origin) are never smoothed: turning them would swing the
    whole body about the origin."""
    F, J = acc.shape
    rmask = np.zeros((F, J), bool)
    tmask = np.zeros(F, bool)
    below = np.eye(J, dtype=bool)  # below[j, c]: c is j or one of its descendants
    for c in range(1, J):
        below[:, c] |= below[:, int(parents[c])]
    for t, j in zip(*np.nonzero(acc > limit[None]), strict=True):
        a = int(j)
        while a != root and parents[a] >= 0:
            a = int(parents[a])
            if acc[t, a] <= limit[a]:
                break
        if a == root and acc[t, a] > limit[a]:
            tmask[t] = True
        rmask[t] |= below[a]
    return rmask, tmask


def _bump(mask: NDArray[np.bool_], half: int) -> NDArray[np.float64]:
    """``mask (F, ...)`` spread over time: 1 at each True frame, falling smoothly to 0
    ``half + 1`` frames away (the largest of overlapping bumps)."""
    out = mask.astype(np.float64)
    for d in range(1, half + 1):
        w = 1.0 - float(smoothstep(np.array(d / (half + 1.0))))
        out[d:] = np.maximum(out[d:], w * mask[:-d])
        out[:-d] = np.maximum(out[:-d], w * mask[d:])
    return out


def _update_rotations(parents: NDArray[np.int64], chain: NDArray[np.bool_],
                      js: NDArray[np.int64], target: NDArray[np.float64],
                      grot: NDArray[np.float64], lrot: NDArray[np.float64]) -> None:
    """One round's world-rotation update, in place on ``lrot (F, J, 4)``: each smoothed joint
    ``js[k]`` takes the world rotation ``target[:, k]``, its local one from its parent's new
    world rotation; the joints below it that are not smoothed (``chain (J,)`` False) keep
    their local rotations and follow their parent. ``grot (F, J, 4)``: the world rotations
    before the round (not changed)."""
    new_g = grot.copy()
    moved = np.zeros(len(parents), bool)
    for k, j in enumerate(js.tolist()):
        p = int(parents[j])
        new_g[:, j] = target[:, k]
        lrot[:, j] = target[:, k] if p < 0 else rot.inv_mul(new_g[:, p], target[:, k])
        moved[j] = True
        for c in range(j + 1, len(parents)):  # descendants follow their parent
            pc = int(parents[c])
            if moved[pc] and not chain[c]:
                new_g[:, c] = rot.mul(new_g[:, pc], lrot[:, c])
                moved[c] = True


@dataclass(frozen=True)
class DespikeSteps:
    """The per-round steps of :func:`remove_snaps`, so that one rounds loop serves numpy's
    steps (:data:`NUMPY_STEPS`, the default) and the rig path's compiled ones
    (:data:`dmg.synthesis.rig_despike.COMPILED_STEPS`, the same bits)."""

    accelerations: Callable[[NDArray[np.float64], float], NDArray[np.float64]]
    """:func:`dmg.motion.snaps.joint_accelerations`: ``gpos (F, J, 3)`` m, fps -> ``(F, J)``
    m/s^2."""
    chains: Callable[[NDArray[np.int64], int, NDArray[np.float64], NDArray[np.float64]],
                     tuple[NDArray[np.bool_], NDArray[np.bool_]]]
    """:func:`_despike_chains`."""
    bump: Callable[[NDArray[np.bool_], int], NDArray[np.float64]]
    """:func:`_bump`."""
    unroll: Callable[[NDArray[np.float64]], NDArray[np.float64]]
    """:func:`dmg.motion.rotations.unroll` along the first axis of ``(F, n, 4)``."""
    normalize: Callable[[NDArray[np.float64]], NDArray[np.float64]]
    """:func:`dmg.motion.rotations.normalize`."""
    update: Callable[[NDArray[np.int64], NDArray[np.bool_], NDArray[np.int64],
                      NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]], None]
    """:func:`_update_rotations`."""


NUMPY_STEPS = DespikeSteps(
    accelerations=snaps.joint_accelerations,
    chains=_despike_chains,
    bump=_bump,
    unroll=lambda q: rot.unroll(q, axis=0),
    normalize=rot.normalize,
    update=_update_rotations,
)


def remove_snaps(
    skel: Skeleton,
    lrot: NDArray[np.float64],
    root: NDArray[np.float64],
    thresholds: NDArray[np.floating],
    keys: NDArray[np.int64] | list[int],
    fps: float = 30.0,
    margin: float | None = None,
    steps: DespikeSteps = NUMPY_STEPS,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Smooth the frames where some joint accelerates beyond ``margin`` (default
    :data:`DESPIKE_MARGIN`) times its snap threshold; returns new ``(lrot (F, J, 4), root
    (F, 3))`` (the inputs themselves when nothing snaps).

    thresholds: ``(J,)`` m/s^2, :func:`dmg.motion.snaps.joint_thresholds` of real motion of
    the labels (per joint of ``skel``, at its own scale). keys: frames that must not change
    (bit for bit). Each round finds the joints over the margin
    (:func:`dmg.motion.snaps.joint_accelerations`), what moves them (:func:`_despike_chains`:
    the world rotations of a subtree, and the root translation where the root spikes), and
    blends those towards a Gaussian-smoothed copy (world rotations as unrolled quaternions,
    per component, renormalized), fully at the spike and fading out over a few frames. The
    windows widen round by round (at most :data:`DESPIKE_ROUNDS`); each round is judged by
    the total excess over the limits, one that adds to it is dropped, and after
    :data:`DESPIKE_STALL` dropped rounds in a row the best result so far is returned.
    ``steps``: how each round's steps are computed (:class:`DespikeSteps`; the results are
    the same bits with either).
    """
    keys = np.asarray(keys, np.int64)
    F = lrot.shape[0]
    margin = DESPIKE_MARGIN if margin is None else margin
    thr = np.maximum(np.asarray(thresholds, np.float64) * margin, 1e-9)
    s = snaps.stride(fps)
    # Near keys: nothing at a key, less beside it (see DESPIKE_KEY_FRAMES).
    if keys.size:
        dist = np.min(np.abs(np.arange(F)[:, None] - keys[None, :]), axis=1)
        key_w = smoothstep(np.clip(dist / float(DESPIKE_KEY_FRAMES * s), 0.0, 1.0))
    else:
        key_w = np.ones(F)
    parents = np.ascontiguousarray(skel.parents, np.int64)
    # The spikes' total excess: per frame, how far its worst joint is over its limit (in
    # limits), summed. The best result so far is kept.
    best = np.inf
    dropped = 0
    out_l, out_r = cand_l, cand_r = lrot, root
    for r in range(DESPIKE_ROUNDS + 1):
        cand_g, gpos = rot.fk_compiled(cand_l, skel.local_positions(cand_r), parents)
        cand_acc = steps.accelerations(gpos, fps)
        excess = np.maximum(cand_acc / thr[None] - 1.0, 0.0).max(axis=1, initial=0.0)
        now = float(excess.sum())
        # A round that adds to the excess (a glitch right beside a key, which may not move)
        # is dropped, and the next, wider, window starts again from the best; after
        # DESPIKE_STALL dropped rounds in a row wider windows are not tried (they rarely
        # help then, and each costs an FK).
        if now < best:
            best, out_l, out_r, grot, acc = now, cand_l, cand_r, cand_g, cand_acc
            dropped = 0
        elif r:
            dropped += 1
        if best <= 0.0 or r == DESPIKE_ROUNDS or dropped >= DESPIKE_STALL:
            break
        cand_l = np.array(out_l, np.float64, copy=True)
        cand_r = np.array(out_r, np.float64, copy=True)
        rmask, tmask = steps.chains(parents, int(skel.root), acc, thr)
        # The second difference at t spans t - s .. t + s: all of them may carry the glitch.
        sigma = s * DESPIKE_SIGMA_FRAMES * (1 + r // 2)
        half = int(math.ceil(2.5 * sigma)) + s
        wr = steps.bump(rmask, half) * key_w[:, None]
        chain = wr.max(axis=0) > 0
        if chain.any():
            # World rotations are smoothed, not local ones: a planted foot or a steady hand
            # is the sum of its ancestors' motions cancelling (the foot IK turns the knee
            # against the hips); smoothing one local rotation alone breaks that and moves
            # the joint more than the glitch did. Each smoothed joint takes its new world
            # rotation; the joints below it that are not smoothed keep their local ones.
            js = np.flatnonzero(chain)
            gq = steps.unroll(grot[:, js])
            smooth = ndimage.gaussian_filter1d(gq, sigma=sigma, axis=0, mode="nearest")
            target = steps.normalize(gq + wr[:, js, None] * (smooth - gq))
            steps.update(parents, chain, js, target, grot, cand_l)
        if tmask.any():
            wt = steps.bump(tmask, half) * key_w
            smooth = ndimage.gaussian_filter1d(cand_r, sigma=sigma, axis=0, mode="nearest")
            cand_r = cand_r + wt[:, None] * (smooth - cand_r)
    if out_l is not lrot:
        out_l[keys], out_r[keys] = lrot[keys], root[keys]
    return out_l, out_r
