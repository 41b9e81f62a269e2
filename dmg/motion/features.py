"""The pose feature F_E^15 and the heading frame it is expressed in.

F_E^15 (Krueger et al. SCA 2010): positions of both hands, both feet and the head, in the
root's heading frame: the hips' horizontal position and yaw removed, height kept (every clip
shares the floor). Positions are divided by the leg length (hip-to-knee plus knee-to-ankle),
so skeletons of different size land in one space: a feature of 1.0 is one leg length.

The heading is derived from the hip line (left minus right upper-leg joint), not from the
hips joint's rotation, because rest poses differ between conventions (Bandai's bones point
along +X, CMU's along their own axes) while "left is left" holds for all of them.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TypeVar

import numpy as np
from numpy.typing import NDArray

from dmg.motion import rotations as rot
from dmg.motion.roles import JointRoles

FEATURE_DIM = 15

_Float = TypeVar("_Float", bound=np.floating)


def heading_angles(gpos: NDArray[np.floating], roles: JointRoles) -> NDArray[np.floating]:
    """Heading (yaw about +Y, radians; 0 = facing +Z) from global positions ``[..., J, 3]``."""
    across = gpos[..., roles.left_upleg, :] - gpos[..., roles.right_upleg, :]
    # Facing +Z, the character's left is +X (right-handed, Y-up): forward = left x up.
    fwd_x = -across[..., 2]
    fwd_z = across[..., 0]
    return np.arctan2(fwd_x, fwd_z)


def root_frames(
    gpos: NDArray[np.floating], roles: JointRoles
) -> tuple[NDArray[np.floating], NDArray[np.floating]]:
    """Ground-plane root frame per pose: position ``[..., 3]`` (y = 0) and yaw ``[...]`` rad."""
    origin = np.array(gpos[..., roles.hips, :], copy=True)
    origin[..., 1] = 0.0
    return origin, heading_angles(gpos, roles)


def to_root_frame(
    points: NDArray[np.floating], origin: NDArray[np.floating], yaw: NDArray[np.floating]
) -> NDArray[np.floating]:
    """Express ``points [..., P, 3]`` in the frame at ``origin [..., 3]`` turned by ``yaw``."""
    q = rot.from_yaw(-np.asarray(yaw))[..., None, :]
    return rot.rotate(q, points - origin[..., None, :])


def features(
    gpos: NDArray[np.floating], roles: JointRoles, leg_length_m: float
) -> NDArray[np.float32]:
    """F_E^15 ``[..., 15]`` float32 from global joint positions ``[..., J, 3]`` metres."""
    gpos = np.asarray(gpos)
    if gpos.ndim < 2 or gpos.shape[-1] != 3:
        raise ValueError(f"global positions must have shape [..., J, 3], got {gpos.shape}")
    origin, yaw = root_frames(gpos, roles)
    pts = gpos[..., list(roles.feature_joints), :]
    local = to_root_frame(pts, origin, yaw) / leg_length_m
    return local.reshape((*gpos.shape[:-2], FEATURE_DIM)).astype(np.float32)


def features_of_clips(
    gpos: NDArray[np.floating], roles: JointRoles, leg_lengths_m: Sequence[float],
    lengths: Sequence[int],
) -> NDArray[np.float32]:
    """:func:`features` of consecutive clips at once: ``gpos (F, J, 3)`` metres holds clips
    of ``lengths`` frames (summing to F), each with its leg length in ``leg_lengths_m``;
    returns ``(F, 15)`` float32, each clip's rows the bits :func:`features` gives for it
    alone.

    Only the division by the leg length is done clip by clip (with the same float operand);
    the heading frames and rotations, elementwise over poses, run once over all of them: a
    build's per-clip calls cost more than their arithmetic (dataset 2's clips average 130
    frames; one pass per chunk took 6-9 % off its read workers' CPU time)."""
    gpos = np.asarray(gpos)
    if gpos.ndim != 3 or gpos.shape[-1] != 3:
        raise ValueError(f"global positions must have shape (F, J, 3), got {gpos.shape}")
    if len(leg_lengths_m) != len(lengths) or sum(lengths) != gpos.shape[0]:
        raise ValueError(f"{len(lengths)} clips of {sum(lengths)} frames and "
                         f"{len(leg_lengths_m)} leg lengths for {gpos.shape[0]} frames")
    origin, yaw = root_frames(gpos, roles)
    local = to_root_frame(gpos[:, list(roles.feature_joints), :], origin, yaw)
    out = np.empty((gpos.shape[0], FEATURE_DIM), np.float32)
    at = 0
    for n, leg in zip(lengths, leg_lengths_m, strict=True):
        out[at : at + n] = (local[at : at + n] / leg).reshape(n, FEATURE_DIM)
        at += n
    return out


def world_feature_points(gpos: NDArray[_Float], roles: JointRoles) -> NDArray[_Float]:
    """Hands, feet and head in world space ``[..., 5, 3]`` metres (what D_node compares)."""
    return np.asarray(gpos)[..., list(roles.feature_joints), :]
