"""Refinement of the intermediate motion: foot-skate cleanup with analytic two-bone IK.

Contacts come from the database's labels carried along the path. While a foot is in
contact its pinned joint (the ankle while the heel is down, else the toe) keeps one
horizontal position; the leg is solved analytically (hip and knee rotations, the ankle's
world rotation kept) and the root is lowered smoothly wherever a target is out of reach.
Offsets fade in and out around contacts and vanish at keyframes, which stay exact.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from dmg import rotations as rot
from dmg.roles import JointRoles
from dmg.skeleton import Skeleton

RAMP_FRAMES = 5


def _intervals(mask: NDArray[np.bool_]) -> list[tuple[int, int]]:
    """[start, stop) runs of True."""
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist(), strict=True))


def _pin_offsets(
    pos: NDArray[np.float64], contact: NDArray[np.bool_], keys: NDArray[np.int64]
) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Horizontal offsets ``(F, 3)`` pinning ``pos`` during each contact run, and the mask.

    The pin is the joint's position at a keyframe inside the run (so the key is untouched),
    otherwise at the run's middle frame (half of the drift goes each way).
    """
    off = np.zeros_like(pos)
    for a, b in _intervals(contact):
        inside = keys[(keys >= a) & (keys < b)]
        ref = int(inside[0]) if inside.size else (a + b - 1) // 2
        off[a:b, [0, 2]] = pos[ref, [0, 2]] - pos[a:b, [0, 2]]
    return off, contact


def _fade(off: NDArray[np.float64], mask: NDArray[np.bool_], ramp: int) -> NDArray[np.float64]:
    """Extend offsets beyond their runs with a linear fade over ``ramp`` frames."""
    if not mask.any():
        return off
    dist, (nearest,) = ndimage.distance_transform_edt(~mask, return_indices=True)
    w = np.clip(1.0 - dist / (ramp + 1.0), 0.0, 1.0)
    return off[nearest] * w[:, None]


def _key_weights(num_frames: int, keys: NDArray[np.int64]) -> NDArray[np.float64]:
    """``(F,)`` 0 at each key rising linearly to 1 over ``RAMP_FRAMES``: nothing may move at a
    key, so corrections ramp in around it."""
    if not keys.size:
        return np.ones(num_frames)
    dist = np.min(np.abs(np.arange(num_frames)[:, None] - keys[None, :]), axis=1)
    return np.clip(dist / float(RAMP_FRAMES), 0.0, 1.0)


def two_bone_ik(
    grot_parent: NDArray[np.float64],
    hip: NDArray[np.float64],
    knee: NDArray[np.float64],
    ankle: NDArray[np.float64],
    target: NDArray[np.float64],
    hip_lrot: NDArray[np.float64],
    knee_lrot: NDArray[np.float64],
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """New local rotations ``(F, 4)`` of hip and knee putting the ankle on ``target (F, 3)``.

    Analytic (law of cosines), after Holden's two-joint IK: bend the knee to the needed
    angle in the current bend plane, then swing the hip so the chain points at the target.
    """
    eps = 1e-6
    a, b, c, t = hip, knee, ankle, target
    lab = np.linalg.norm(b - a, axis=-1)
    lcb = np.linalg.norm(b - c, axis=-1)
    lat = np.clip(np.linalg.norm(t - a, axis=-1), np.abs(lab - lcb) + eps, lab + lcb - eps)

    def nrm(v: NDArray[np.float64]) -> NDArray[np.float64]:
        return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-9)

    def angle(u: NDArray[np.float64], v: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.arccos(np.clip(np.sum(nrm(u) * nrm(v), axis=-1), -1.0, 1.0))

    ac_ab_0 = angle(c - a, b - a)
    ba_bc_0 = angle(a - b, c - b)
    ac_at_0 = angle(c - a, t - a)
    ac_ab_1 = np.arccos(np.clip((lcb**2 - lab**2 - lat**2) / (-2 * lab * lat), -1.0, 1.0))
    ba_bc_1 = np.arccos(np.clip((lat**2 - lab**2 - lcb**2) / (-2 * lab * lcb), -1.0, 1.0))
    axis0 = nrm(np.cross(c - a, b - a))
    axis1 = nrm(np.cross(c - a, t - a))
    a_gr = rot.mul(grot_parent, hip_lrot)
    b_gr = rot.mul(a_gr, knee_lrot)
    r0 = rot.from_axis_angle(rot.inv_rotate(a_gr, axis0), ac_ab_1 - ac_ab_0)
    r1 = rot.from_axis_angle(rot.inv_rotate(b_gr, axis0), ba_bc_1 - ba_bc_0)
    r2 = rot.from_axis_angle(rot.inv_rotate(a_gr, axis1), ac_at_0)
    # Bend first (r0, r1 were measured on the current chain), then swing onto the target:
    # in the hip's local frame the swing r2 must be the outer factor.
    return rot.mul(hip_lrot, rot.mul(r2, r0)), rot.mul(knee_lrot, r1)


def local_positions(skel: Skeleton, root: NDArray[np.float64]) -> NDArray[np.float64]:
    lpos = np.repeat(skel.offsets[None], root.shape[0], axis=0)
    lpos[:, skel.root] = root
    return lpos


def clean_foot_skate(
    skel: Skeleton,
    roles: JointRoles,
    lrot: NDArray[np.float64],
    root: NDArray[np.float64],
    contacts: NDArray[np.bool_],
    keys: NDArray[np.int64] | list[int],
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Pin feet during contacts; returns new ``(lrot (F, J, 4), root (F, 3))``.

    contacts: ``(F, 4)`` left ankle, left toe, right ankle, right toe. keys: frame indices
    that must not change.
    """
    keys = np.asarray(keys, dtype=np.int64)
    F = lrot.shape[0]
    lrot = np.array(lrot, dtype=np.float64, copy=True)
    root = np.array(root, dtype=np.float64, copy=True)
    key_lrot, key_root = lrot[keys].copy(), root[keys].copy()
    key_w = _key_weights(F, keys)
    grot, gpos = rot.fk(lrot, local_positions(skel, root), skel.parents)
    legs = (
        (roles.left_upleg, roles.left_knee, roles.left_foot, roles.left_toe, 0, 1),
        (roles.right_upleg, roles.right_knee, roles.right_foot, roles.right_toe, 2, 3),
    )
    targets = []
    for _hip, _knee, ankle, toe, ca, ct in legs:
        heel_down = contacts[:, ca]
        toe_only = contacts[:, ct] & ~heel_down
        off_a, _ = _pin_offsets(gpos[:, ankle], heel_down, keys)
        off_t, _ = _pin_offsets(gpos[:, toe], toe_only, keys)
        mask = heel_down | toe_only
        off = np.where(heel_down[:, None], off_a, off_t)
        # A key inside a contact run is that run's pin, so its offset is zero already and
        # the foot stays planted right up to the key. Only keys outside the runs need the
        # correction ramped out (else a fade reaching them would move them).
        off = _fade(off, mask, RAMP_FRAMES) * _key_weights(F, keys[~mask[keys]])[:, None]
        targets.append(gpos[:, ankle] + off)
    # Lower the root where a target is out of the leg's reach (smoothly, never at keys).
    drop = np.zeros(F)
    for (hip, knee, ankle, *_), tgt in zip(legs, targets, strict=True):
        reach = 0.995 * (np.linalg.norm(skel.offsets[knee]) + np.linalg.norm(skel.offsets[ankle]))
        d = tgt - gpos[:, hip]
        horiz2 = d[:, 0] ** 2 + d[:, 2] ** 2
        need = np.sqrt(np.maximum(reach**2 - horiz2, 0.0))  # largest allowed vertical span
        drop = np.maximum(drop, np.maximum(-d[:, 1] - need, 0.0))
    if drop.any():
        drop = ndimage.maximum_filter1d(drop, size=2 * RAMP_FRAMES + 1)
        drop = ndimage.gaussian_filter1d(drop, sigma=RAMP_FRAMES / 2.0) * key_w
        root[:, 1] -= drop
        grot, gpos = rot.fk(lrot, local_positions(skel, root), skel.parents)
    for (hip, knee, ankle, *_), tgt in zip(legs, targets, strict=True):
        parent = skel.parents[hip]
        ankle_g = grot[:, ankle].copy()
        hip_l, knee_l = two_bone_ik(
            grot[:, parent],
            gpos[:, hip],
            gpos[:, knee],
            gpos[:, ankle],
            tgt,
            lrot[:, hip],
            lrot[:, knee],
        )
        lrot[:, hip] = hip_l
        lrot[:, knee] = knee_l
        # Keep the ankle's world orientation, so the foot stays flat on the floor.
        knee_g = rot.mul(rot.mul(grot[:, parent], hip_l), knee_l)
        lrot[:, ankle] = rot.inv_mul(knee_g, ankle_g)
    # Offsets are zero at keys, but the IK's clamps leave ~1e-7 rad; keys must be bit-exact.
    lrot[keys], root[keys] = key_lrot, key_root
    return lrot, root
