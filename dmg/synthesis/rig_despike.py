"""The rig path's de-spiking compiled: :func:`dmg.synthesis.refine.remove_snaps` with its
per-joint loops as compiled loops (numba, on first use: :class:`dmg.motion.jit.Kernel`).

A pair on a foreign rig at 120 fps is ~130 frames of ~30 joints. There refine's pass
costs per call, not per frame: a round that smooths a subtree updates each of its joints'
world and local rotations with a few numpy products on ``(F, 4)`` slices (~30 joints, a few
microseconds each), spreads its masks by one numpy maximum per frame of the window, and
walks each spike's ancestors in Python; a quarter of the cross-rig pairs need rounds, and
they were most of the rig path's de-spiking cost. refine's rounds loop runs here with the
steps compiled (:data:`COMPILED_STEPS`, a :class:`dmg.synthesis.refine.DespikeSteps`): each
is refine's numpy step in its order, with the same products and sums (no fused
multiply-add), so the results are the same bits (``tests/test_any_rig.py`` compares the two
on real pairs, and fails if one of refine's steps changes without its compiled one).
"""

from __future__ import annotations

import functools
import logging
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dmg.motion import rotations as rot
from dmg.motion import snaps
from dmg.motion.curves import smoothstep
from dmg.motion.jit import Kernel
from dmg.synthesis import refine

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
    """:func:`dmg.synthesis.refine._bump` of ``mask (F, ...)``, the same bits."""
    w = np.array([1.0 - float(smoothstep(np.array(d / (half + 1.0))))
                  for d in range(1, half + 1)], np.float64)
    m = np.ascontiguousarray(mask, np.bool_).reshape(mask.shape[0], -1)
    out = m.astype(np.float64)
    _BUMP(m, w, out)
    return out.reshape(mask.shape)


def _chains(parents: NDArray[np.int64], root: int, acc: NDArray[np.float64],
            limit: NDArray[np.float64]) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """:func:`dmg.synthesis.refine._despike_chains` (the same arguments and results)."""
    rmask = np.zeros(acc.shape, bool)
    tmask = np.zeros(acc.shape[0], bool)
    _CHAINS(np.ascontiguousarray(parents, np.int64), int(root),
            np.ascontiguousarray(acc, np.float64), np.ascontiguousarray(limit, np.float64),
            rmask, tmask)
    return rmask, tmask


def _update_kernel(parents: Any, chain: Any, js: Any, target: Any, grot: Any,
                   cand: Any) -> None:
    """:func:`dmg.synthesis.refine._update_rotations`: each smoothed joint ``js[k]`` takes the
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


def _update(parents: NDArray[np.int64], chain: NDArray[np.bool_], js: NDArray[np.int64],
            target: NDArray[np.float64], grot: NDArray[np.float64],
            lrot: NDArray[np.float64]) -> None:
    """:func:`dmg.synthesis.refine._update_rotations` (the same arguments; ``lrot`` float64,
    C-ordered, updated in place)."""
    new_g = np.array(grot, np.float64, order="C", copy=True)
    _UPDATE(np.ascontiguousarray(parents, np.int64), np.ascontiguousarray(chain, np.bool_),
            np.ascontiguousarray(js, np.int64), np.ascontiguousarray(target, np.float64),
            new_g, lrot)


# refine's de-spiking steps compiled, for refine's rounds loop (:func:`remove_snaps`).
COMPILED_STEPS = refine.DespikeSteps(
    accelerations=joint_accelerations,
    chains=_chains,
    bump=_bump,
    unroll=rot.unroll_track,
    normalize=rot.normalize_compiled,
    update=_update,
)


# refine.remove_snaps with COMPILED_STEPS: the same arguments, results and bits (float64
# ``lrot (F, J, 4)``, ``root (F, 3)`` m; the inputs themselves when nothing snaps).
remove_snaps = functools.partial(refine.remove_snaps, steps=COMPILED_STEPS)


__all__ = ["COMPILED_STEPS", "joint_accelerations", "remove_snaps"]
