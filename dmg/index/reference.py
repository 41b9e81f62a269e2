"""What real motion of a label does, measured once per database: the per-joint snap
thresholds of :mod:`dmg.motion.snaps` for the clips of each content label.

"Real motion" is the database's own clips of the label. Thresholds are computed the first
time a label is asked for, or for every label at load by :func:`prepare` (a server worker
does, so its first pair does not pay), on an evenly spaced sample of at most
:data:`SAMPLE_FRAMES` of the label's frames (each measured with its own neighbours, never
across a clip boundary), and cached per database and label for the life of the
:class:`~dmg.index.store.ClipStore` object. Sampling reads ~3 x 20,000 rows of the
memory-mapped ``global_positions``, instead of paging in all of them.
"""

from __future__ import annotations

import threading
import weakref
from collections.abc import Iterable

import numpy as np
from numpy.typing import NDArray

from dmg.index.store import ClipStore
from dmg.motion import snaps

# At most this many frames per label are measured: the 99.9th percentile of 20,000 samples
# rests on the 20 largest.
SAMPLE_FRAMES = 20_000
# A 99.9th percentile from fewer frames rests on fewer than 10 of them and is biased low (the
# largest of 3,000 frames is not the tail of the label): reference sets smaller than this
# are topped up from the database's clips of the label (:func:`label_accelerations`).
MIN_REFERENCE_FRAMES = 10_000
LABEL_KEY = "content"  # the label whose clips are "real motion of the same label"

_cache: weakref.WeakKeyDictionary[ClipStore, dict[str | None, NDArray[np.float64]]] = (
    weakref.WeakKeyDictionary()
)
_lock = threading.Lock()


def _label_clips(db: ClipStore, value: str | None) -> NDArray[np.bool_]:
    """``(C,) bool`` clips whose :data:`LABEL_KEY` is ``value`` (all clips for None)."""
    if value is None:
        return np.ones(db.num_clips, bool)
    return np.array([lab.get(LABEL_KEY) == value for lab in db.clip_labels], bool)


def _sample(db: ClipStore, clips: NDArray[np.bool_], frames: int) -> NDArray[np.float32]:
    """Accelerations ``(N, J) float32`` m/s^2 of at most ``frames`` frames of ``clips``: evenly
    spaced over the frames that have ``stride`` neighbours in their own clip on both sides
    (only the chosen clips' ranges are enumerated, and only the sampled rows are read)."""
    s = snaps.stride(db.fps)
    idx = np.flatnonzero(clips)
    lo = np.asarray(db.clip_starts)[idx] + s
    hi = np.asarray(db.clip_stops)[idx] - s
    keep = hi > lo
    lo, hi = lo[keep], hi[keep]
    if lo.size == 0:
        raise ValueError("no clip of the label is long enough for an acceleration")
    sizes = hi - lo
    total = int(sizes.sum())
    # The k-th candidate frame, k in [0, total): clip c = searchsorted over cumulative sizes.
    k = np.linspace(0, total - 1, min(total, frames)).astype(np.int64)
    ends = np.cumsum(sizes)
    c = np.searchsorted(ends, k, side="right")
    centres = lo[c] + (k - (ends[c] - sizes[c]))
    g = db.global_positions
    p0 = np.asarray(g[centres - s], np.float32)
    p1 = np.asarray(g[centres], np.float32)
    p2 = np.asarray(g[centres + s], np.float32)
    acc: NDArray[np.float32] = np.linalg.norm(p2 - 2.0 * p1 + p0, axis=-1)
    acc *= np.float32((db.fps / s) ** 2)
    return acc


def label_accelerations(db: ClipStore, value: str | None,
                        frames: int = SAMPLE_FRAMES) -> NDArray[np.float32]:
    """Accelerations ``(N <= frames, J) float32`` m/s^2 of an evenly spaced sample of the
    frames of the clips whose content label is ``value`` (``(0, J)`` when no clip has it).
    Not cached: what :func:`label_thresholds` measures, for pooling with other real motion
    of the label (``dmg eval`` tops up a small ground truth with it)."""
    clips = _label_clips(db, value)
    if not clips.any() or frames <= 0:
        return np.zeros((0, db.global_positions.shape[1]), np.float32)
    return _sample(db, clips, frames)


def label_thresholds(db: ClipStore, value: str | None) -> NDArray[np.float64]:
    """Per-joint snap thresholds ``(J,)`` m/s^2 of the clips whose content label is
    ``value`` (None or a label no clip has: every clip of the database). Cached."""
    with _lock:
        per_db = _cache.setdefault(db, {})
        if value in per_db:
            return per_db[value]
    clips = _label_clips(db, value)
    if not clips.any():
        return label_thresholds(db, None)
    thr = snaps.thresholds_from_accelerations(_sample(db, clips, SAMPLE_FRAMES))
    thr.setflags(write=False)
    with _lock:
        _cache.setdefault(db, {})[value] = thr
    return thr


def prepare(db: ClipStore) -> None:
    """Measure now the thresholds of every content label of ``db`` (and of all clips), so
    the first pair of a label does not pay for it (50-300 ms per label, most of it paging
    in the sampled rows): a server worker or an evaluation calls this at load."""
    for value in [None, *db.label_values().get(LABEL_KEY, [])]:
        label_thresholds(db, value)


def clip_thresholds(db: ClipStore, clips: Iterable[int]) -> NDArray[np.float64]:
    """Snap thresholds ``(J,)`` m/s^2 for motion made of these database clips: per joint the
    largest threshold of their content labels (a walk that turns into a run may accelerate
    as a run does). No clip (a path of keys alone): every clip of the database."""
    values = sorted({db.clip_labels[int(c)].get(LABEL_KEY) or "" for c in clips})
    if not values:
        return label_thresholds(db, None)
    return np.max([label_thresholds(db, v or None) for v in values], axis=0)
