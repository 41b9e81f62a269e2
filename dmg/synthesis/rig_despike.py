"""The rig path's de-spiking compiled: :func:`dmg.synthesis.refine.remove_snaps` with its
per-joint loops as compiled loops (numba, on first use: :class:`dmg.motion.jit.Kernel`).

A pair on a foreign rig at 120 fps is ~130 frames of ~30 joints. There refine's pass
costs per call, not per frame: a round that smooths a subtree updates each of its joints'
world and local rotations with a few numpy products on ``(F, 4)`` slices (~30 joints, a few
microseconds each), spreads its masks by one numpy maximum per frame of the window, and
walks each spike's ancestors in Python; a quarter of the cross-rig pairs need rounds, and
they were most of the rig path's de-spiking cost. The steps here are refine's in its order,
with the same products and sums (no fused multiply-add), so the results are the same bits
(``tests/test_any_rig.py`` compares the two on real pairs, and fails if refine's pass
changes without this one).
"""

from __future__ import annotations

import logging
import math
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from dmg.motion import rotations as rot
from dmg.motion import snaps
from dmg.motion.curves import smoothstep
from dmg.motion.jit import Kernel
from dmg.motion.skeleton import Skeleton
from dmg.synthesis.refine import (
    DESPIKE_KEY_FRAMES,
    DESPIKE_MARGIN,
    DESPIKE_ROUNDS,
    DESPIKE_SIGMA_FRAMES,
    DESPIKE_STALL,
)

log = logging.getLogger(__name__)


def _acc_kernel(p: Any, s: int, scale: float, out: Any) -> None:
    """:func:`dmg.motion.snaps.joint_accelerations` of ``p (F, J, 3)`` into ``out (F, J)``
    (zeroed by the caller): ``|p[t+s] - 2 p[t] + p[t-s]| * scale``, numpy's operations in
    its order."""
    F, J = p.shape[0], p.shape[1]
    for t in range(s, F - s):
        for j in range(J):
            dx = (p[t + s, j, 0] - 2.0 * p[t, j, 0]) + p[t - s, j, 0]
            dy = (p[t + s, j, 1] - 2.0 * p[t, j, 1]) + p[t - s, j, 1]
            dz = (p[t + s, j, 2] - 2.0 * p[t, j, 2]) + p[t - s, j, 2]
            out[t, j] = np.sqrt(dx * dx + dy * dy + dz * dz) * scale


def _acc_signature(t: Any) -> Any:
    return t.none(t.Array(t.float64, 3, "C", readonly=True), t.int64, t.float64,
                  t.Array(t.float64, 2, "C"))


_ACC = Kernel(_acc_kernel, _acc_signature)


def joint_accelerations(gpos: NDArray[np.float64], fps: float) -> NDArray[np.float64]:
    """:func:`dmg.motion.snaps.joint_accelerations` of float64 ``gpos (F, J, 3)`` m, the
    same bits (m/s^2, ``(F, J)``)."""
    s = snaps.stride(fps)
    p = np.ascontiguousarray(gpos, np.float64)
    out = np.zeros(p.shape[:2], np.float64)
    if p.shape[0] > 2 * s:
        _ACC(p, s, float((fps / s) ** 2), out)
    return out


def _chains_kernel(parents: Any, root: int, acc: Any, limit: Any, rmask: Any,
                   tmask: Any) -> None:
    """:func:`dmg.synthesis.refine._despike_chains` into ``rmask (F, J)``, ``tmask (F,)``
    (False on entry); a parent index of -1 reads the last joint, as numpy's indexing does
    there."""
    F, J = acc.shape
    below = np.zeros((J, J), np.bool_)
    for j in range(J):
        below[j, j] = True
    for c in range(1, J):
        p = parents[c]
        if p < 0:
            p += J
        for r in range(J):
            below[r, c] = below[r, c] or below[r, p]
    for t in range(F):
        for j in range(J):
            if not acc[t, j] > limit[j]:
                continue
            a = j
            while a != root and parents[a] >= 0:
                a = parents[a]
                if acc[t, a] <= limit[a]:
                    break
            if a == root and acc[t, a] > limit[a]:
                tmask[t] = True
            for c in range(J):
                if below[a, c]:
                    rmask[t, c] = True


def _chains_signature(t: Any) -> Any:
    ro = {"readonly": True}
    return t.none(t.Array(t.int64, 1, "C", **ro), t.int64,
                  t.Array(t.float64, 2, "C", **ro), t.Array(t.float64, 1, "C", **ro),
                  t.Array(t.bool_, 2, "C"), t.Array(t.bool_, 1, "C"))


_CHAINS = Kernel(_chains_kernel, _chains_signature)


def _bump_kernel(mask: Any, w: Any, out: Any) -> None:
    """:func:`dmg.synthesis.refine._bump` of ``mask (F, C)`` with the weights ``w (half,)``
    (``w[d - 1]`` at ``d`` frames) into ``out (F, C)`` (the mask as floats on entry)."""
    F, C = mask.shape
    for d in range(1, w.shape[0] + 1):
        wd = w[d - 1]
        for t in range(d, F):
            for c in range(C):
                v = wd if mask[t - d, c] else 0.0
                if v > out[t, c]:
                    out[t, c] = v
        for t in range(F - d):
            for c in range(C):
                v = wd if mask[t + d, c] else 0.0
                if v > out[t, c]:
                    out[t, c] = v


def _bump_signature(t: Any) -> Any:
    return t.none(t.Array(t.bool_, 2, "C", readonly=True),
                  t.Array(t.float64, 1, "C", readonly=True), t.Array(t.float64, 2, "C"))


_BUMP = Kernel(_bump_kernel, _bump_signature)


def _bump(mask: NDArray[np.bool_], half: int) -> NDArray[np.float64]:
    """:func:`dmg.synthesis.refine._bump` of ``mask (F, C)`` (2-D), the same bits."""
    w = np.array([1.0 - float(smoothstep(np.array(d / (half + 1.0))))
                  for d in range(1, half + 1)], np.float64)
    m = np.ascontiguousarray(mask, np.bool_)
    out = m.astype(np.float64)
    _BUMP(m, w, out)
    return out


def _update_kernel(parents: Any, chain: Any, js: Any, target: Any, grot: Any,
                   cand: Any) -> None:
    """refine.remove_snaps' world-rotation update: each smoothed joint ``js[k]`` takes the
    world rotation ``target[:, k]``, its local one in ``cand (F, J, 4)`` from its parent's new
    world rotation; the joints below it that are not smoothed (``chain`` False) keep their
    local rotations. ``grot (F, J, 4)`` is updated in place (refine's ``new_g``); a parent
    of -1 reads the last joint, as numpy's indexing does there."""
    F, J = grot.shape[0], grot.shape[1]
    moved = np.zeros(J, np.bool_)
    for k in range(js.shape[0]):
        j = js[k]
        p = parents[j]
        for f in range(F):
            bw, bx, by, bz = target[f, k, 0], target[f, k, 1], target[f, k, 2], target[f, k, 3]
            grot[f, j, 0], grot[f, j, 1], grot[f, j, 2], grot[f, j, 3] = bw, bx, by, bz
            if p < 0:
                cand[f, j, 0], cand[f, j, 1], cand[f, j, 2], cand[f, j, 3] = bw, bx, by, bz
            else:  # rot.inv_mul: mul(conj(a), b)
                w, x, y, z = grot[f, p, 0], -grot[f, p, 1], -grot[f, p, 2], -grot[f, p, 3]
                cand[f, j, 0] = w * bw - x * bx - y * by - z * bz
                cand[f, j, 1] = w * bx + x * bw + y * bz - z * by
                cand[f, j, 2] = w * by - x * bz + y * bw + z * bx
                cand[f, j, 3] = w * bz + x * by - y * bx + z * bw
        moved[j] = True
        for c in range(j + 1, J):
            pc = parents[c]
            if pc < 0:
                pc += J
            if moved[pc] and not chain[c]:
                for f in range(F):
                    w, x, y, z = grot[f, pc, 0], grot[f, pc, 1], grot[f, pc, 2], grot[f, pc, 3]
                    bw, bx, by, bz = cand[f, c, 0], cand[f, c, 1], cand[f, c, 2], cand[f, c, 3]
                    grot[f, c, 0] = w * bw - x * bx - y * by - z * bz
                    grot[f, c, 1] = w * bx + x * bw + y * bz - z * by
                    grot[f, c, 2] = w * by - x * bz + y * bw + z * bx
                    grot[f, c, 3] = w * bz + x * by - y * bx + z * bw
                moved[c] = True


def _update_signature(t: Any) -> Any:
    ro = {"readonly": True}
    return t.none(t.Array(t.int64, 1, "C", **ro), t.Array(t.bool_, 1, "C", **ro),
                  t.Array(t.int64, 1, "C", **ro), t.Array(t.float64, 3, "C", **ro),
                  t.Array(t.float64, 3, "C"), t.Array(t.float64, 3, "C"))


_UPDATE = Kernel(_update_kernel, _update_signature)

KERNELS = (_ACC, _CHAINS, _BUMP, _UPDATE)


def remove_snaps(
    skel: Skeleton,
    lrot: NDArray[np.float64],
    root: NDArray[np.float64],
    thresholds: NDArray[np.floating],
    keys: NDArray[np.int64] | list[int],
    fps: float = 30.0,
    margin: float | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """:func:`dmg.synthesis.refine.remove_snaps` (the same arguments, results and bits) with
    its accelerations, spike chains, masks and world-rotation updates compiled. float64
    ``lrot (F, J, 4)``, ``root (F, 3)`` m; returns the inputs themselves when nothing
    snaps."""
    keys = np.asarray(keys, np.int64)
    F = lrot.shape[0]
    margin = DESPIKE_MARGIN if margin is None else margin
    thr = np.maximum(np.asarray(thresholds, np.float64) * margin, 1e-9)
    s = snaps.stride(fps)
    if keys.size:
        dist = np.min(np.abs(np.arange(F)[:, None] - keys[None, :]), axis=1)
        key_w = smoothstep(np.clip(dist / float(DESPIKE_KEY_FRAMES * s), 0.0, 1.0))
    else:
        key_w = np.ones(F)
    parents = np.ascontiguousarray(skel.parents, np.int64)
    J = parents.size
    best = np.inf
    dropped = 0
    out_l, out_r = cand_l, cand_r = lrot, root
    for r in range(DESPIKE_ROUNDS + 1):
        cand_g, gpos = rot.fk_compiled(cand_l, skel.local_positions(cand_r), parents)
        cand_acc = joint_accelerations(gpos, fps)
        excess = np.maximum(cand_acc / thr[None] - 1.0, 0.0).max(axis=1, initial=0.0)
        now = float(excess.sum())
        if now < best:
            best, out_l, out_r, grot, acc = now, cand_l, cand_r, cand_g, cand_acc
            dropped = 0
        elif r:
            dropped += 1
        if best <= 0.0 or r == DESPIKE_ROUNDS or dropped >= DESPIKE_STALL:
            break
        cand_l = np.array(out_l, np.float64, copy=True)
        cand_r = np.array(out_r, np.float64, copy=True)
        rmask = np.zeros((F, J), bool)
        tmask = np.zeros(F, bool)
        _CHAINS(parents, int(skel.root), acc, thr, rmask, tmask)
        sigma = s * DESPIKE_SIGMA_FRAMES * (1 + r // 2)
        half = int(math.ceil(2.5 * sigma)) + s
        wr = _bump(rmask, half) * key_w[:, None]
        chain = wr.max(axis=0) > 0
        if chain.any():
            js = np.flatnonzero(chain)
            gq = rot.unroll_track(grot[:, js])
            smooth = ndimage.gaussian_filter1d(gq, sigma=sigma, axis=0, mode="nearest")
            target = rot.normalize_compiled(gq + wr[:, js, None] * (smooth - gq))
            new_g = np.array(grot, np.float64, order="C", copy=True)
            _UPDATE(parents, chain, js.astype(np.int64), target, new_g, cand_l)
        if tmask.any():
            wt = _bump(tmask[:, None], half)[:, 0] * key_w
            smooth = ndimage.gaussian_filter1d(cand_r, sigma=sigma, axis=0, mode="nearest")
            cand_r = cand_r + wt[:, None] * (smooth - cand_r)
    if out_l is not lrot:
        out_l[keys], out_r[keys] = lrot[keys], root[keys]
    return out_l, out_r


__all__ = ["joint_accelerations", "remove_snaps"]
