"""Snaps: frames where a joint accelerates far harder than real motion of that kind ever does.

A snap frame is one where some joint's acceleration exceeds :data:`SNAP_FACTOR` (1.5) times
the :data:`SNAP_PERCENTILE` (99.9th) percentile of that joint's acceleration over real motion
of the same label. A mean or a 99th percentile over a whole motion hides a one-frame knee
that goes from bent to straight, or a root that jumps 3 cm at a splice; a per-joint
threshold from real motion does not.

Pure functions over arrays:
- :func:`joint_accelerations`: ``(F, J)`` acceleration magnitudes (m/s^2) from global
  positions, by central second differences;
- :func:`joint_thresholds`: ``(J,)`` per-joint thresholds from reference motions;
- :func:`find_snaps`: the snap frames of a motion (indices, the worst joint of each, and how
  far over its threshold it went).

Frame rates. Accelerations are in m/s^2 whatever the rate, but a finite difference over one
frame sees different things at 24 and at 120 fps: mocap jitter of a few millimetres is
amplified by ``fps^2`` (25 times more at 120 fps than at 24), while a 24 fps difference
smooths peaks a 120 fps one resolves. So differences are taken over a time step close to
``1 / REFERENCE_FPS`` (30 fps, the rate of the Bandai data): a stride of
``s = max(1, round(fps / 30))`` frames, ``a(t) = (p(t+s) - 2 p(t) + p(t-s)) / (s / fps)^2``.
A 120 fps motion is then measured with a 1/30 s step (stride 4) and compares with its own
thresholds or with 30 fps references; 24-45 fps motions use stride 1 (steps of 1/24 to
1/45 s). A single displaced frame still shows at any rate: it moves the difference centred
on it by its full displacement over ``(s / fps)^2``. The first and last ``s`` frames have no
central difference; their acceleration is reported as 0 (never a snap).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

SNAP_FACTOR = 1.5  # a snap exceeds this multiple of real motion's percentile
SNAP_PERCENTILE = 99.9  # percentile of real motion's per-joint acceleration
REFERENCE_FPS = 30.0  # differences are taken over a time step near 1 / REFERENCE_FPS s
# Thresholds never go below this (m/s^2): a joint that real motion never moves (Bandai's
# ``joint_Root`` stays at the origin; a standing clip's feet) would otherwise call float
# rounding a snap. 1 m/s^2 is a 1 mm kink over one 30 fps frame, far below what an eye sees.
MIN_THRESHOLD_M_S2 = 1.0


def stride(fps: float) -> int:
    """Frames between the samples of a second difference at ``fps`` (see module doc)."""
    if not (np.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be positive, got {fps}")
    return max(1, int(round(fps / REFERENCE_FPS)))


def joint_accelerations(gpos: NDArray[np.floating], fps: float) -> NDArray[np.float64]:
    """Acceleration magnitude ``(F, J) float64`` in m/s^2 of every joint at every frame.

    gpos: ``(F, J, 3)`` global positions, metres. Central second differences over
    :func:`stride` frames; 0 at the first and last ``stride(fps)`` frames.
    """
    p = np.asarray(gpos)
    if p.ndim != 3 or p.shape[-1] != 3:
        raise ValueError(f"global positions must have shape (F, J, 3), got {p.shape}")
    s = stride(fps)
    out = np.zeros(p.shape[:2], np.float64)
    if p.shape[0] > 2 * s:
        p = p.astype(np.float64, copy=False)
        d2 = p[2 * s :] - 2.0 * p[s:-s] + p[: -2 * s]
        out[s:-s] = np.linalg.norm(d2, axis=-1) * (fps / s) ** 2
    return out


def _valid(acc: NDArray[np.float64], fps: float) -> NDArray[np.float64]:
    """The frames of :func:`joint_accelerations` that have a central difference."""
    s = stride(fps)
    return acc[s:-s] if acc.shape[0] > 2 * s else acc[:0]


def joint_thresholds(
    references: Iterable[tuple[NDArray[np.floating], float]],
    factor: float = SNAP_FACTOR,
    percentile: float = SNAP_PERCENTILE,
) -> NDArray[np.float64]:
    """Per-joint snap thresholds ``(J,)`` m/s^2: ``factor`` times the ``percentile`` of each
    joint's acceleration over all frames of the reference motions, at least
    :data:`MIN_THRESHOLD_M_S2`.

    references: ``(gpos (F, J, 3) metres, fps)`` per real motion (each clip on its own, so no
    difference straddles two clips). Raises ``ValueError`` if none has a measurable frame.
    """
    parts = [_valid(joint_accelerations(g, fps), fps) for g, fps in references]
    parts = [a for a in parts if a.shape[0]]
    if not parts:
        raise ValueError("no reference motion with enough frames for an acceleration")
    return thresholds_from_accelerations(np.concatenate(parts), factor, percentile)


def thresholds_from_accelerations(
    acc: NDArray[np.floating], factor: float = SNAP_FACTOR, percentile: float = SNAP_PERCENTILE
) -> NDArray[np.float64]:
    """As :func:`joint_thresholds`, from accelerations ``(N, J)`` m/s^2 already measured
    (e.g. a sample of a database's frames); raises ``ValueError`` when ``N`` is 0."""
    a = np.asarray(acc, np.float64)
    if a.ndim != 2 or a.shape[0] == 0:
        raise ValueError(f"accelerations must have shape (N > 0, J), got {a.shape}")
    thr: NDArray[np.float64] = factor * np.percentile(a, percentile, axis=0)
    return np.maximum(thr, MIN_THRESHOLD_M_S2)


@dataclass(frozen=True)
class Snaps:
    """The snap frames of one motion.

    frames: ``(N,) int64`` frame indices, increasing. joints: ``(N,) int64`` the joint that
    is furthest over its threshold at each of them. ratios: ``(N,) float64`` that joint's
    acceleration over its threshold (> 1). ``worst_joint`` / ``worst_ratio``: the joint and
    ratio of the worst frame (-1 and 0.0 when there is none).
    """

    frames: NDArray[np.int64]
    joints: NDArray[np.int64]
    ratios: NDArray[np.float64]

    @property
    def count(self) -> int:
        return int(self.frames.size)

    @property
    def worst_joint(self) -> int:
        return int(self.joints[np.argmax(self.ratios)]) if self.count else -1

    @property
    def worst_ratio(self) -> float:
        return float(self.ratios.max()) if self.count else 0.0


def find_snaps(
    gpos: NDArray[np.floating], fps: float, thresholds: NDArray[np.floating]
) -> Snaps:
    """The snap frames of a motion ``gpos (F, J, 3)`` metres at ``fps``: frames where some
    joint's :func:`joint_accelerations` exceed its entry of ``thresholds (J,)`` m/s^2."""
    thr = np.asarray(thresholds, np.float64)
    acc = joint_accelerations(gpos, fps)
    if thr.shape != (acc.shape[1],):
        raise ValueError(f"thresholds must have shape ({acc.shape[1]},), got {thr.shape}")
    ratio = acc / np.maximum(thr, 1e-9)[None]
    worst = np.argmax(ratio, axis=1) if ratio.size else np.zeros(acc.shape[0], np.int64)
    r = ratio[np.arange(acc.shape[0]), worst] if ratio.size else np.zeros(acc.shape[0])
    frames = np.flatnonzero(r > 1.0)
    return Snaps(frames=frames.astype(np.int64), joints=worst[frames].astype(np.int64),
                 ratios=r[frames].astype(np.float64))
