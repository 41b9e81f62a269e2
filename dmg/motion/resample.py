"""Frame-rate conversion: slerp for rotations, lerp for root positions, keys exact.

The time map from input to output frames is piecewise linear through the keys: key frame
``k`` (input index) lands on output frame ``round(k / fps_in * fps_out)`` exactly, and the
frames between two keys are spread evenly between their output frames (a stretch of at
most half an output frame per key gap, so no key moves and none is interpolated). Without
keys, the first and last frames are the keys.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

import numpy as np
from numpy.typing import NDArray

from dmg.motion import rotations as rot
from dmg.motion.skeleton import Motion

MIN_FPS = 1.0
MAX_FPS = 1000.0


def output_key_frames(
    key_frames: Sequence[int], fps_in: float, fps_out: float
) -> NDArray[np.int64]:
    """Output frame index of each input key frame: ``round(k / fps_in * fps_out)``, counted
    from the first key (the output starts at the first key). Raises ``ValueError`` if two
    keys would share an output frame."""
    k = np.asarray(key_frames, dtype=np.int64)
    out = np.round((k - k[0]) / fps_in * fps_out).astype(np.int64)
    if np.any(np.diff(out) < 1):
        raise ValueError(f"keys closer than one output frame at {fps_out:g} fps")
    return out


def sample_positions(
    key_frames: Sequence[int] | NDArray[np.int64], out_key_frames: Sequence[int] | NDArray[np.int64]
) -> NDArray[np.float64]:
    """``(N,)`` fractional input frame of every output frame from the first to the last
    output key (the piecewise-linear time map through the keys)."""
    k_in = np.asarray(key_frames, dtype=np.float64)
    k_out = np.asarray(out_key_frames, dtype=np.float64)
    t = np.arange(int(k_out[0]), int(k_out[-1]) + 1, dtype=np.float64)
    return np.interp(t, k_out, k_in)


def resample_arrays(
    lrot: NDArray[np.floating], root: NDArray[np.floating], positions: NDArray[np.float64]
) -> tuple[NDArray[np.floating], NDArray[np.floating]]:
    """Local rotations ``(F, J, 4)`` and root ``(F, 3)`` sampled at fractional frames
    ``positions (N,)`` in ``[0, F - 1]``: slerp and lerp between the two frames around each
    (shortest arc); integer positions return the input frames bit for bit. Keeps the dtype."""
    lrot = np.asarray(lrot)
    root = np.asarray(root)
    F = lrot.shape[0]
    pos = np.clip(np.asarray(positions, dtype=np.float64), 0.0, F - 1)
    lo = np.floor(pos).astype(np.int64)
    hi = np.minimum(lo + 1, F - 1)
    w = pos - lo
    q = rot.slerp(lrot[lo], lrot[hi], w[:, None])
    r = root[lo] + (root[hi] - root[lo]) * w[:, None].astype(root.dtype)
    exact = w == 0.0
    q[exact] = lrot[lo[exact]]
    r[exact] = root[lo[exact]]
    return q.astype(lrot.dtype, copy=False), r.astype(root.dtype, copy=False)


def resample(
    motion: Motion, fps: float, key_frames: Sequence[int] | None = None
) -> tuple[Motion, NDArray[np.int64]]:
    """``motion`` at ``fps`` (1-1000), with ``key_frames`` (input indices, increasing; default
    the first and last frame) exact. Returns the new motion (from the first key to the last)
    and the keys' output frame indices."""
    if not (np.isfinite(fps) and MIN_FPS <= fps <= MAX_FPS):
        raise ValueError(f"fps must be in [{MIN_FPS:g}, {MAX_FPS:g}], got {fps}")
    keys = [0, motion.num_frames - 1] if key_frames is None else list(key_frames)
    out_keys = output_key_frames(keys, motion.fps, fps)
    pos = sample_positions(keys, out_keys)
    lrot, root = resample_arrays(motion.local_rotations, motion.root_positions, pos)
    return replace(motion, local_rotations=lrot, root_positions=root, fps=float(fps)), out_keys
