"""Frame-rate conversion with the keys exact: cubic (Catmull-Rom) or slerp/lerp.

Two interpolants (``method``): ``"linear"``, slerp for rotations and lerp for root
positions, the simplest, but piecewise linear: upsampled 4x (30 to 120 fps) its velocity
jumps at every source frame, which shows as acceleration spikes and high-frequency power
(NPSS); and ``"cubic"`` (the default), a Catmull-Rom spline through the source frames on
the root positions and on the sign-aligned quaternion components (renormalized), which
passes through every source frame as well and keeps the velocity continuous.

The time map from input to output frames is piecewise linear through the keys: key frame
``k`` (input index) lands on output frame ``round(k / fps_in * fps_out)`` exactly, and the
frames between two keys are spread evenly between their output frames (a stretch of at
most half an output frame per key gap, so no key moves and none is interpolated). Without
keys, the first and last frames are the keys.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dmg.motion import rotations as rot
from dmg.motion.jit import Kernel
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


METHODS = ("cubic", "linear")


def _catmull_rom_kernel(x: Any, lo: Any, w: Any, w2: Any, w3: Any, out: Any) -> None:
    """:func:`_catmull_rom` on ``x (F, C)`` (F >= 2) into ``out (N, C)``, its products in
    its order; ``w2``, ``w3`` are numpy's ``w**2``, ``w**3`` (the same bits)."""
    F, C = x.shape[0], x.shape[1]
    for n in range(lo.shape[0]):
        i = lo[n]
        t, t2, t3 = w[n], w2[n], w3[n]
        for c in range(C):
            p1 = x[i, c]
            p0 = x[i - 1, c] if i >= 1 else 2.0 * x[0, c] - x[1, c]
            # The padded track's indices clipped as in _catmull_rom's numpy form:
            # p2 = pad[min(lo + 2, F)], p3 = pad[min(lo + 3, F + 1)].
            p2 = x[min(i + 1, F - 1), c]
            p3 = x[i + 2, c] if i + 2 <= F - 1 else 2.0 * x[F - 1, c] - x[F - 2, c]
            out[n, c] = 0.5 * (2.0 * p1 + (p2 - p0) * t
                               + (2.0 * p0 - 5.0 * p1 + 4.0 * p2 - p3) * t2
                               + (3.0 * (p1 - p2) + p3 - p0) * t3)


def _catmull_rom_signature(t: Any) -> Any:
    f1 = t.Array(t.float64, 1, "C", readonly=True)
    return t.none(t.Array(t.float64, 2, "C", readonly=True), t.Array(t.int64, 1, "C",
                  readonly=True), f1, f1, f1, t.Array(t.float64, 2, "C"))


_CATMULL_ROM = Kernel(_catmull_rom_kernel, _catmull_rom_signature)


def _catmull_rom(x: NDArray[np.float64], lo: NDArray[np.int64], w: NDArray[np.float64]
                 ) -> NDArray[np.float64]:
    """Catmull-Rom samples of ``x (F, ...)`` between frames ``lo`` and ``lo + 1`` at ``w``.
    The outer neighbours of the end frames are extrapolated linearly, so the velocity at an
    end is that of its last step (repeating the end frame would halve it: a kink at every
    key where pairs meet). A compiled loop (:data:`_CATMULL_ROM`): a pair's frames are a
    few thousand channels, where numpy's per-call overhead was most of the cost."""
    F = x.shape[0]
    if F < 2:
        return np.broadcast_to(x[lo], (len(lo), *x.shape[1:])).copy()
    flat = np.ascontiguousarray(x, np.float64).reshape(F, -1)
    out = np.empty((len(lo), flat.shape[1]))
    w = np.ascontiguousarray(w, np.float64)
    _CATMULL_ROM(flat, np.ascontiguousarray(lo, np.int64), w, w**2, w**3, out)
    return out.reshape(len(lo), *x.shape[1:])


def resample_arrays(
    lrot: NDArray[np.floating], root: NDArray[np.floating], positions: NDArray[np.float64],
    method: str = "cubic",
) -> tuple[NDArray[np.floating], NDArray[np.floating]]:
    """Local rotations ``(F, J, 4)`` and root ``(F, 3)`` sampled at fractional frames
    ``positions (N,)`` in ``[0, F - 1]`` (``method``, see the module doc); integer positions
    return the input frames bit for bit. Keeps the dtype."""
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    lrot = np.asarray(lrot)
    root = np.asarray(root)
    F = lrot.shape[0]
    pos = np.clip(np.asarray(positions, dtype=np.float64), 0.0, F - 1)
    lo = np.floor(pos).astype(np.int64)
    hi = np.minimum(lo + 1, F - 1)
    w = pos - lo
    if method == "linear":
        q = rot.slerp(lrot[lo], lrot[hi], w[:, None])
        r = root[lo] + (root[hi] - root[lo]) * w[:, None].astype(root.dtype)
    else:
        q = rot.normalize(_catmull_rom(rot.unroll(np.asarray(lrot, np.float64), axis=0), lo, w))
        r = _catmull_rom(np.asarray(root, np.float64), lo, w)
    exact = w == 0.0
    q[exact] = lrot[lo[exact]]
    r[exact] = root[lo[exact]]
    return q.astype(lrot.dtype, copy=False), r.astype(root.dtype, copy=False)


def resample(
    motion: Motion, fps: float, key_frames: Sequence[int] | None = None,
    method: str = "cubic",
) -> tuple[Motion, NDArray[np.int64]]:
    """``motion`` at ``fps`` (1-1000), with ``key_frames`` (input indices, increasing; default
    the first and last frame) exact. Returns the new motion (from the first key to the last)
    and the keys' output frame indices."""
    if not (np.isfinite(fps) and MIN_FPS <= fps <= MAX_FPS):
        raise ValueError(f"fps must be in [{MIN_FPS:g}, {MAX_FPS:g}], got {fps}")
    keys = [0, motion.num_frames - 1] if key_frames is None else list(key_frames)
    out_keys = output_key_frames(keys, motion.fps, fps)
    pos = sample_positions(keys, out_keys)
    lrot, root = resample_arrays(motion.local_rotations, motion.root_positions, pos, method)
    return replace(motion, local_rotations=lrot, root_positions=root, fps=float(fps)), out_keys
