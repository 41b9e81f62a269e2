"""Turning a chosen graph path into frames: aligned pieces, splice offsets, the connection
blend, and the time warp.

Poses here are ``(lrot (n, J, 4), root (n, 3))`` with the root rotation and position in the
world (the search places every piece). At every splice the next piece starts from a database
frame that only resembles the previous one; the difference is spread over the following
frames as a decaying offset (a displacement map), forwards on the T_out side and backwards
on the T_in side, so the keys at both ends stay exact and nothing pops.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from dmg.motion import rotations as rot
from dmg.motion.curves import smoothstep

SPLICE_FRAMES = 10  # frames over which a splice offset decays to zero
# Frames over which a splice cross-fades from the previous piece's own continuation in its
# clip into the next piece (transition blending: the velocity turns over these frames).
# Longer removes more snaps but strays further from the chosen path (held-out 2 s on main
# 32f1071: 3 frames 47 -> 30 snap frames with NPSS, MPJPE and foot skate no worse; 5 frames
# 22 with MPJPE +0.006 cm; 10 frames 23 with MPJPE +0.011 cm and skate +0.026 cm/s). After
# the merge (the guided search): 3 frames 30 snap frames, NPSS 0.1835, MPJPE 3.81 cm, skate
# 4.45 cm/s, scenes 64; 5 frames 22, 0.1823, 3.82, 4.46, scenes 41 (the guard: 0.212,
# 4.14, 4.49); 10 frames 23, 0.1803, 3.83, 4.50, scenes 42.
TRANSITION_FRAMES = 5
# At a connection the cross-fade of the matched window also takes up to this many frames of
# each side's own continuation (held-out 2-s protocol on e4fba59: 5 frames gave 2 fewer
# than 3, for +0.008 cm MPJPE and +0.045 cm/s foot skate).
CONNECT_EXTRA_FRAMES = 3

# Frames on each side of a connection over which half of the two trees' residual difference
# is spread. The matched windows are short (often 1-2 frames), and a cross-fade that short
# turns the residual (up to ~12 cm of root, degrees of every joint) into a one-frame jump:
# ramped in over 15 frames (0.5 s at 30 fps) the same 12 cm adds ~1.5 m/s^2.
CONNECT_SPREAD_FRAMES = 15


@dataclass
class Piece:
    """Frames of one aligned piece plus the pose it was matched against (``anchor``)."""

    lrot: NDArray[np.float64]  # (n, J, 4)
    root: NDArray[np.float64]  # (n, 3)
    contacts: NDArray[np.bool_]  # (n, 4)
    frames: NDArray[np.int64]  # (n,) db frames, -1 for keys
    anchor_lrot: NDArray[np.float64] | None = None  # (J, 4)
    anchor_root: NDArray[np.float64] | None = None  # (3,)
    # The database frames that continue the piece on the side the next piece is spliced to
    # (after its last frame for a T_out piece, before its first for a T_in one; time order),
    # placed like it: (L, J, 4), (L, 3), L <= TRANSITION_FRAMES, fewer at a clip's end.
    follow_lrot: NDArray[np.float64] | None = None
    follow_root: NDArray[np.float64] | None = None

    def __len__(self) -> int:
        return int(self.lrot.shape[0])


def join_pieces(pieces: list[Piece], num_joints: int) -> Piece:
    """The pieces' frames end to end, as one piece without an anchor (an empty chain, when a
    key itself is the closest node, gives zero frames of ``num_joints`` joints)."""
    if not pieces:
        return Piece(
            lrot=np.zeros((0, num_joints, 4)),
            root=np.zeros((0, 3)),
            contacts=np.zeros((0, 4), bool),
            frames=np.zeros(0, np.int64),
        )
    return Piece(
        lrot=np.concatenate([p.lrot for p in pieces]),
        root=np.concatenate([p.root for p in pieces]),
        contacts=np.concatenate([p.contacts for p in pieces]),
        frames=np.concatenate([p.frames for p in pieces]),
    )


def decay(n: int, length: int = SPLICE_FRAMES) -> NDArray[np.float64]:
    """Weights ``(n,)`` from ~1 down to 0 over ``length`` frames, smooth at both ends."""
    return 1.0 - smoothstep(np.arange(1, n + 1) / (length + 1))


def pose_offset(
    to_lrot: NDArray[np.float64],
    to_root: NDArray[np.float64],
    from_lrot: NDArray[np.float64],
    from_root: NDArray[np.float64],
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Offset taking pose ``from`` onto pose ``to``: rotation vectors (J, 3), root (3,) m."""
    dq = rot.abs_w(rot.mul(to_lrot, rot.conj(from_lrot)))
    return rot.to_scaled_angle_axis(dq), np.asarray(to_root) - np.asarray(from_root)


def apply_offset(
    piece_lrot: NDArray[np.float64],
    piece_root: NDArray[np.float64],
    drot: NDArray[np.float64],
    droot: NDArray[np.float64],
    weights: NDArray[np.float64],
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Add ``weights[t]`` of an offset to every frame (left-multiplied rotations)."""
    w = weights[:, None, None]
    q = rot.from_scaled_angle_axis(w * drot[None])
    return rot.mul(q, piece_lrot), piece_root + weights[:, None] * droot[None]


def _splice(pieces: list[Piece], first_lrot: NDArray[np.float64],
            first_root: NDArray[np.float64], backward: bool) -> None:
    """:func:`splice_forward`, or on time-reversed frames :func:`splice_backward`."""
    def rev(a: NDArray[np.float64] | None) -> NDArray[np.float64] | None:
        return None if a is None else (a[::-1] if backward else a)

    prev_lrot, prev_root = first_lrot, first_root
    cont: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None
    for p in (reversed(pieces) if backward else pieces):
        if len(p) == 0:
            continue
        assert p.anchor_lrot is not None and p.anchor_root is not None
        lrot, root = rev(p.lrot), rev(p.root)
        assert lrot is not None and root is not None
        raw_lrot, raw_root = lrot[-1], root[-1]
        drot, droot = pose_offset(prev_lrot, prev_root, p.anchor_lrot, p.anchor_root)
        lrot, root = apply_offset(lrot, root, drot, droot, decay(len(p)))
        if cont is not None:
            # Transition blending: matched on pose only, the piece's first steps are the
            # database's, not those the motion arrives with (a velocity step at the splice:
            # a one-frame snap). Cross-fade from the previous piece's own continuation in its
            # clip into this piece, so the velocity turns from one to the other over frames.
            n = min(len(p), cont[0].shape[0])
            if n:
                w = smoothstep((np.arange(n) + 1.0) / (n + 1.0))
                lrot[:n] = rot.slerp(cont[0][:n], lrot[:n], w[:, None])
                root[:n] = cont[1][:n] + w[:, None] * (root[:n] - cont[1][:n])
        cont = None
        f_lrot, f_root = rev(p.follow_lrot), rev(p.follow_root)
        if f_lrot is not None and f_root is not None and f_lrot.shape[0]:
            # The continuation carries the offset the piece ends with.
            e_rot, e_root = pose_offset(lrot[-1], root[-1], raw_lrot, raw_root)
            cont = apply_offset(f_lrot, f_root, e_rot, e_root, np.ones(f_lrot.shape[0]))
        prev_lrot, prev_root = lrot[-1], root[-1]
        p.lrot, p.root = (lrot[::-1].copy(), root[::-1].copy()) if backward else (lrot, root)


def splice_forward(
    pieces: list[Piece], first_lrot: NDArray[np.float64], first_root: NDArray[np.float64]
) -> None:
    """Fix each piece's start to continue the (already fixed) frame before it, in place: the
    pose offset decays over :data:`SPLICE_FRAMES`; where the piece before has
    ``follow`` frames, the piece's first frames are cross-faded from them (the velocity
    turns from the previous piece's to this one's over frames, not in one)."""
    _splice(pieces, first_lrot, first_root, backward=False)


def splice_backward(
    pieces: list[Piece], last_lrot: NDArray[np.float64], last_root: NDArray[np.float64]
) -> None:
    """Mirror of :func:`splice_forward`: pieces are in time order, fixed from the end."""
    _splice(pieces, last_lrot, last_root, backward=True)


def ramp_up(n: int, tail: int, length: int) -> NDArray[np.float64]:
    """Weights ``(n,)``: 1 on the last ``tail`` frames, rising smoothly from 0 over the
    ``length`` frames before them, 0 before that (a displacement map's envelope)."""
    k = np.arange(n, dtype=np.float64)
    x = (k - (n - tail - length) + 1.0) / (length + 1.0)
    return smoothstep(np.clip(x, 0.0, 1.0))


def spread_connection(o: Piece, i: Piece, window: int,
                      length: int = CONNECT_SPREAD_FRAMES) -> None:
    """Meet at a connection, in place: ``o`` (the T_out side, its last ``window`` frames
    matched with the first ``window`` of the T_in side ``i``) takes a share of the offset
    from its window's middle frame onto ``i``'s, ramped in over up to ``length`` frames
    before the window; ``i`` takes the rest the other way, ramped out after it. The shares
    are in proportion to those ramps' lengths (halves when both sides have ``length``
    frames to spare). The cross-fade of the window then blends two nearly equal poses. Neither ramp
    reaches the keys (they lie outside ``o`` and ``i``)."""
    w = window
    if w < 1 or length < 1 or len(o) < w or len(i) < w:
        return
    j = w // 2
    drot, droot = pose_offset(i.lrot[j], i.root[j], o.lrot[len(o) - w + j],
                              o.root[len(o) - w + j])
    lo = min(length, len(o) - w)
    li = min(length, len(i) - w)
    if lo + li == 0:
        return
    # Shares by the room each side has to ramp in: a side that ends at its key after the
    # window (a connection at a tree's root) cannot take any without a jump at that key.
    share = lo / (lo + li)
    o.lrot, o.root = apply_offset(o.lrot, o.root, share * drot, share * droot,
                                  ramp_up(len(o), w, lo))
    i.lrot, i.root = apply_offset(i.lrot, i.root, (share - 1.0) * drot, (share - 1.0) * droot,
                                  ramp_up(len(i), w, li)[::-1].copy())


def blend_window(
    a_lrot: NDArray[np.float64],
    a_root: NDArray[np.float64],
    b_lrot: NDArray[np.float64],
    b_root: NDArray[np.float64],
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Cross-fade two aligned windows of equal length: root linearly, rotations by slerp."""
    n = a_lrot.shape[0]
    t = (np.arange(n) + 1.0) / (n + 1.0)
    alpha = smoothstep(t)
    lrot = rot.slerp(a_lrot, b_lrot, alpha[:, None])
    root = a_root + alpha[:, None] * (b_root - a_root)
    return lrot, root


def blend_connection(
    o: Piece, i: Piece, window: int,
    o_after: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None,
    i_before: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None,
    extra: int = CONNECT_EXTRA_FRAMES,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The frames of ``o`` then ``i`` joined at a connection, ``(len(o) + len(i) - window,
    J, 4)`` and ``(..., 3)``: ``o``'s last ``window`` frames, matched with ``i``'s first,
    cross-faded (:func:`blend_window`). The matched window is often 1-2 frames, and a
    cross-fade that short turns the two sides' velocity difference (a walk meeting a run)
    into a one-frame snap; with ``o_after`` (the database frames after ``o``'s end, placed
    like it) and ``i_before`` (those before ``i``'s start) the fade also takes up to
    ``extra`` frames on either side, each side played on in its own clip."""
    w = window
    m = min(extra, len(o) - w, len(i) - w)
    if o_after is None or i_before is None:
        m = 0
    else:
        m = max(0, min(m, o_after[0].shape[0], i_before[0].shape[0]))
    o_lrot, o_root = o.lrot[len(o) - w - m :], o.root[len(o) - w - m :]
    i_lrot, i_root = i.lrot[: w + m], i.root[: w + m]
    if m:
        assert o_after is not None and i_before is not None
        o_lrot = np.concatenate([o_lrot, o_after[0][:m]])
        o_root = np.concatenate([o_root, o_after[1][:m]])
        i_lrot = np.concatenate([i_before[0][-m:], i_lrot])
        i_root = np.concatenate([i_before[1][-m:], i_root])
    b_lrot, b_root = blend_window(o_lrot, o_root, i_lrot, i_root)
    lrot = np.concatenate([o.lrot[: len(o) - w - m], b_lrot, i.lrot[w + m :]])
    root = np.concatenate([o.root[: len(o) - w - m], b_root, i.root[w + m :]])
    return lrot, root


def time_warp(
    lrot: NDArray[np.float64],
    root: NDArray[np.float64],
    n_out: int,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Resample ``(M, ...)`` frames to ``n_out`` frames, first and last exactly kept.

    Uniform warp (the path's duration scaled to the requested one), so speed changes by one
    constant factor and no acceleration is introduced. Returns also the source positions
    ``(n_out,)`` (fractional frame indices).
    """
    m = lrot.shape[0]
    if m == n_out:
        return lrot, root, np.arange(m, dtype=np.float64)
    src = np.linspace(0.0, m - 1.0, n_out)
    i0 = np.floor(src).astype(np.int64)
    i1 = np.minimum(i0 + 1, m - 1)
    t = src - i0
    lrot_w = rot.slerp(lrot[i0], lrot[i1], np.broadcast_to(t[:, None], (n_out, lrot.shape[1])))
    root_w = root[i0] + t[:, None] * (root[i1] - root[i0])
    # Exact ends (slerp renormalizes; keep the keys bit-identical).
    lrot_w[0], lrot_w[-1] = lrot[0], lrot[-1]
    root_w[0], root_w[-1] = root[0], root[-1]
    return lrot_w, root_w, src


def meet_key_velocities(
    lrot: NDArray[np.float64],
    root: NDArray[np.float64],
    v_a: tuple[NDArray[np.float64], NDArray[np.float64]] | None,
    v_b: tuple[NDArray[np.float64], NDArray[np.float64]] | None,
    length: int = SPLICE_FRAMES,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """A pair's frames ``lrot (n + 1, J, 4)``, ``root (n + 1, 3)`` (key a to key b, both
    unchanged) made to leave key a with step ``v_a`` and arrive at key b with step ``v_b``.

    A step is ``(rotation vectors (J, 3) per frame, left-multiplied; root (3,) m per frame)``,
    None leaves that end as it is. Both pairs that share a key meet the same step there, so
    the key is no velocity discontinuity, and neither pair needs the other's frames.
    The difference ``D`` of the wanted and the present first step is added as the
    displacement map ``h(t) D``, ``h(t) = t (1 - t/N)^2 / (1 - 1/N)^2`` over
    ``N = min(length, n - 1)`` frames: zero at the key (keys stay exact), exactly 1 on the
    frame next to it (that step becomes ``v``), zero with zero slope from ``N`` on, so the
    other end's last two frames are untouched and the two maps do not disturb each other.
    """
    n = lrot.shape[0] - 1
    big_n = min(length, n - 1)
    if big_n < 2:
        return lrot, root
    t = np.arange(n + 1, dtype=np.float64)
    h = np.where(t <= big_n, t * (1.0 - t / big_n) ** 2, 0.0) / (1.0 - 1.0 / big_n) ** 2
    if v_a is not None:
        s_rot, s_root = pose_offset(lrot[1], root[1], lrot[0], root[0])
        lrot, root = apply_offset(lrot, root, v_a[0] - s_rot, v_a[1] - s_root, h)
    if v_b is not None:
        # Backwards from key b the wanted step is -v_b (frame n-1 = exp(-w) frame n).
        s_rot, s_root = pose_offset(lrot[-2], root[-2], lrot[-1], root[-1])
        hb = h[::-1].copy()
        lrot, root = apply_offset(lrot, root, -v_b[0] - s_rot, -v_b[1] - s_root, hb)
    return lrot, root
