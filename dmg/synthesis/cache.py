"""Content keys of keyframe pairs and a byte-bounded LRU cache of resolved pairs.

Interactive editing re-sends a request with one key moved: of ten keys, only the two pairs
that touch the moved key change. A server keeps the pairs it resolved (:class:`PairCache`)
under :func:`pair_keys`, and computes only the pairs it does not hold
(``synthesize(..., pairs=...)``).

What a pair's frames depend on (:mod:`dmg.synthesis.stream`), hence its key:

- its two keys' content: a database frame by its position in the index, an explicit pose by
  the exact bytes of its root position and rotations, each with its placement;
- its span on the output timeline: the two keys' frame numbers counted from the first key
  (``round((t - t0) * fps)``, which gives its gap and its first output frame);
- its index: the per-pair random generator is seeded by ``[seed, index]``, and pair 0
  carries key 0 while the others start one frame after their first key (so inserting a key
  recomputes the pairs after it; moving one recomputes its two pairs);
- the output skeleton (the first key's bone-length variant, or the pose skeleton) and the
  skeleton of explicit-pose keys, by content;
- every option except ``bypass_cache`` (new options are included without a change here),
  and the database's frame rate;
- keys on another rig or output at another rate (:mod:`dmg.synthesis.rig`): also the joint
  map and the pair's span at the output rate. The rig transfer measures the keys' rig on
  that rig and the pair's own two keys (hinges, hand twists, ground height), so these pairs
  are cached one by one as well.

The database itself is not in the key: a cache belongs to one loaded database (a server's).
"""

from __future__ import annotations

import dataclasses
import hashlib
import threading
from collections import OrderedDict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from dmg.index import Database
from dmg.motion.skeleton import Skeleton
from dmg.synthesis.request import Keyframe, SynthesisOptions
from dmg.synthesis.rig import needs_rig

# Bytes an entry costs beyond its payload (key, bookkeeping); counted against the bound so a
# cache of many small pairs stays within it too.
ENTRY_OVERHEAD_BYTES = 200


def _array_bytes(a: Any) -> bytes:
    x = np.ascontiguousarray(np.asarray(a, dtype=np.float64))
    return repr(x.shape).encode() + x.tobytes()


def _skeleton_bytes(s: Skeleton | None) -> bytes:
    if s is None:
        return b"-"
    return (repr(tuple(s.names)).encode() + np.asarray(s.parents, np.int64).tobytes()
            + _array_bytes(s.offsets))


def _key_bytes(db: Database, k: Keyframe) -> bytes:
    if k.clip is not None:
        f = int(db.clip_starts[db.clip_index(k.clip)]) + int(k.frame or 0)
        what = b"frame:%d" % f
    else:
        assert k.pose is not None
        what = b"pose:" + _array_bytes(k.pose.root_position) + _array_bytes(
            k.pose.local_rotations
        )
    p = k.placement
    where = b"-" if p is None else repr((float(p.x_m), float(p.z_m),
                                         float(p.heading_rad))).encode()
    return what + b"@" + where


def _options_bytes(options: SynthesisOptions) -> bytes:
    fields = {f.name: getattr(options, f.name) for f in dataclasses.fields(options)
              if f.name != "bypass_cache"}
    return repr(sorted(fields.items())).encode()


def pair_keys(
    db: Database,
    keyframes: Sequence[Keyframe],
    options: SynthesisOptions,
    skeleton: Skeleton | None = None,
    joint_map: Mapping[str, Any] | None = None,
) -> list[bytes]:
    """One 32-byte content key per pair of a validated request (see the module doc).

    A request on another rig or at another rate (:func:`dmg.synthesis.rig.needs_rig`) is
    keyed per pair too: its transfer is measured on the rig and the pair's own two keys.
    Its keys add the joint map and the pair's span on the output timeline at the output
    rate (the database-rate span fixes the core's pair, the output-rate one its frames)."""
    times = np.array([k.time_s for k in keyframes], dtype=np.float64)
    key_frames = np.round((times - times[0]) * db.fps).astype(np.int64)
    rig = needs_rig(db, skeleton, options)
    out_frames = key_frames
    if rig and options.fps is not None:
        out_frames = np.round((times - times[0]) * float(options.fps)).astype(np.int64)
    k0 = keyframes[0]
    if k0.clip is not None:
        f0 = int(db.clip_starts[db.clip_index(k0.clip)]) + int(k0.frame or 0)
        out_skel = _skeleton_bytes(db.skeleton_of(f0))
    else:
        out_skel = _skeleton_bytes(skeleton if skeleton is not None else db.skeleton)
    common = b"|".join([
        repr(float(db.fps)).encode(), _options_bytes(options), out_skel,
        _skeleton_bytes(skeleton),
    ])
    key_parts = [_key_bytes(db, k) for k in keyframes]
    if rig:
        common += b"|rig|" + repr(sorted((joint_map or {}).items())).encode()
    out = []
    for i in range(len(keyframes) - 1):
        h = hashlib.blake2b(common, digest_size=32)
        h.update(b"|pair:%d:%d:%d|" % (i, key_frames[i], key_frames[i + 1]))
        if rig:
            h.update(b"out:%d:%d|" % (out_frames[i], out_frames[i + 1]))
        h.update(key_parts[i])
        h.update(b"|")
        h.update(key_parts[i + 1])
        out.append(h.digest())
    return out


@dataclass(frozen=True)
class CachedPair:
    """A resolved pair as a server streams it: ``data`` its serialized response message,
    ``connected`` and ``frames`` (frames it adds to the output) for the call's summary."""

    data: bytes
    connected: bool
    frames: int


@dataclass(frozen=True)
class CacheStats:
    """Counts since the cache was made (pairs), and its current size."""

    hits: int
    misses: int
    bypassed: int
    evictions: int
    entries: int
    bytes: int
    max_bytes: int


class PairCache:
    """Least-recently-used pairs, at most ``max_bytes`` of payload plus
    ``ENTRY_OVERHEAD_BYTES`` per entry; thread-safe. A pair larger than the bound is not kept.
    ``max_bytes`` 0: the cache keeps nothing (every lookup a miss)."""

    def __init__(self, max_bytes: int) -> None:
        self.max_bytes = max(0, int(max_bytes))
        self._entries: OrderedDict[bytes, CachedPair] = OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()
        self.hits = self.misses = self.bypassed = self.evictions = 0

    @property
    def enabled(self) -> bool:
        return self.max_bytes > 0

    @staticmethod
    def _cost(v: CachedPair) -> int:
        return len(v.data) + ENTRY_OVERHEAD_BYTES

    def get(self, key: bytes) -> CachedPair | None:
        """The pair under ``key`` (now the most recently used), or None; counted."""
        with self._lock:
            v = self._entries.get(key)
            if v is None:
                self.misses += 1
                return None
            self._entries.move_to_end(key)
            self.hits += 1
            return v

    def count_bypassed(self, pairs: int) -> None:
        """Count ``pairs`` computed without a lookup (the request's ``bypass_cache``)."""
        with self._lock:
            self.bypassed += pairs

    def put(self, key: bytes, value: CachedPair) -> None:
        """Keep ``value``, evicting the least recently used pairs beyond the bound."""
        cost = self._cost(value)
        if cost > self.max_bytes:
            return
        with self._lock:
            old = self._entries.pop(key, None)
            if old is not None:
                self._bytes -= self._cost(old)
            self._entries[key] = value
            self._bytes += cost
            while self._bytes > self.max_bytes:
                _, gone = self._entries.popitem(last=False)
                self._bytes -= self._cost(gone)
                self.evictions += 1

    def __len__(self) -> int:
        return len(self._entries)

    def stats(self) -> CacheStats:
        with self._lock:
            return CacheStats(self.hits, self.misses, self.bypassed, self.evictions,
                              len(self._entries), self._bytes, self.max_bytes)
