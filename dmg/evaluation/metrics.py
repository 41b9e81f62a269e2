"""Motion quality metrics of the evaluation protocol (:mod:`dmg.evaluation.protocol` states
the protocol: which frames are measured, against what).

All take global positions ``(F, J, 3)`` metres and/or global rotations ``(F, J, 4)`` w-first:
- position error: :func:`l2p_cm` (L2 norm over all joints per frame, LaFAN1's L2P) and
  :func:`mpjpe_cm` (mean per-joint error), centimetres;
- rotation error: :func:`l2q` (L2 norm of sign-aligned global quaternions, LaFAN1's L2Q);
- spectrum: :func:`npss` (Gopalakrishnan et al. 2019);
- foot skate: :func:`foot_skate_cm_s`, horizontal foot speed weighted by nearness to the floor
  level of :func:`dmg.motion.contacts.floor_levels`;
- smoothness: :func:`acceleration_p99` (compared against ground truth's by the protocol);
- snaps: :func:`snaps_against`, the frames where a joint accelerates beyond 1.5x the 99.9th
  percentile of that joint in real motion (:mod:`dmg.motion.snaps`);
- keys: :func:`max_key_error_m`, how far the output is from the poses it was keyed with.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from dmg.motion import rotations as rot
from dmg.motion import snaps


def l2p_cm(a: NDArray[np.floating], b: NDArray[np.floating]) -> float:
    """Mean over frames of the L2 norm of the global position difference (all joints), cm."""
    d = np.asarray(a, np.float64) - np.asarray(b, np.float64)
    return float(np.mean(np.linalg.norm(d.reshape(d.shape[0], -1), axis=-1)) * 100.0)


def mpjpe_cm(a: NDArray[np.floating], b: NDArray[np.floating]) -> float:
    """Mean per-joint position error, cm."""
    return float(np.mean(np.linalg.norm(np.asarray(a) - np.asarray(b), axis=-1)) * 100.0)


def l2q(a: NDArray[np.floating], b: NDArray[np.floating]) -> float:
    """Mean over frames of the L2 norm of sign-aligned global quaternion differences."""
    a = rot.abs_w(np.asarray(a, np.float64))
    b = rot.abs_w(np.asarray(b, np.float64))
    sign = np.where(np.sum(a * b, axis=-1, keepdims=True) < 0.0, -1.0, 1.0)
    d = a - sign * b
    return float(np.mean(np.linalg.norm(d.reshape(d.shape[0], -1), axis=-1)))


def npss(gt_q: NDArray[np.floating], pred_q: NDArray[np.floating]) -> float:
    """Normalized power spectrum similarity (Gopalakrishnan et al. 2019, as in LaFAN1).

    Inputs ``(F, J, 4)`` global quaternions of one sequence (or ``(B, F, J, 4)``). The power
    spectrum of every quaternion channel over time is normalized to a distribution; NPSS is
    the earth mover's distance between them, averaged weighted by the ground truth's power.
    """
    gt = np.asarray(gt_q, np.float64)
    pr = np.asarray(pred_q, np.float64)
    if gt.ndim == 3:
        gt, pr = gt[None], pr[None]
    gt = rot.unroll(gt.reshape(gt.shape[0], gt.shape[1], -1, 4), axis=1).reshape(
        gt.shape[0], gt.shape[1], -1
    )
    pr = rot.unroll(pr.reshape(pr.shape[0], pr.shape[1], -1, 4), axis=1).reshape(
        pr.shape[0], pr.shape[1], -1
    )
    gt_f = np.abs(np.fft.fft(gt, axis=1)) ** 2
    pr_f = np.abs(np.fft.fft(pr, axis=1)) ** 2
    gt_tot = gt_f.sum(axis=1, keepdims=True)
    pr_tot = pr_f.sum(axis=1, keepdims=True)
    gt_n = gt_f / np.maximum(gt_tot, 1e-12)
    pr_n = pr_f / np.maximum(pr_tot, 1e-12)
    emd = np.linalg.norm(np.cumsum(gt_n, axis=1) - np.cumsum(pr_n, axis=1), ord=1, axis=1)
    w = gt_tot[:, 0, :]
    return float(np.sum(emd * w) / max(np.sum(w), 1e-12))


def acceleration_p99(gpos: NDArray[np.floating], fps: float) -> float:
    """99th percentile of joint acceleration magnitude, m/s^2."""
    p = np.asarray(gpos, np.float64)
    if p.shape[0] < 3:
        return 0.0
    acc = (p[2:] - 2 * p[1:-1] + p[:-2]) * fps * fps
    return float(np.percentile(np.linalg.norm(acc, axis=-1), 99.0))


def snaps_against(
    gpos: NDArray[np.floating], reference_gpos: NDArray[np.floating], fps: float
) -> snaps.Snaps:
    """Snap frames of ``gpos (F, J, 3)`` metres, thresholds from the real motion
    ``reference_gpos (F', J, 3)`` (ground truth), both at ``fps``."""
    return snaps.find_snaps(gpos, fps, snaps.joint_thresholds([(reference_gpos, fps)]))


def max_key_error_m(gpos: NDArray[np.floating], key_gpos: NDArray[np.floating]) -> float:
    """Largest joint position error over keyframes, metres: ``(K, J, 3)`` both."""
    return float(np.max(np.linalg.norm(np.asarray(gpos) - np.asarray(key_gpos), axis=-1)))
