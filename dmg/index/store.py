"""The store: every attribute of every database frame as one array, frames first, and the
clip lookups over them.

Arrays (F frames, J joints, C clips, S skeleton variants):
- ``local_rotations (F, J, 4) float32`` w-first; ``root_positions (F, 3) float32`` metres
- ``global_positions (F, J, 3) float32`` metres (world, Y-up)
- ``features (F, 15) float32`` F_E^15 in leg lengths (see :mod:`dmg.motion.features`)
- ``contacts (F, 4) bool`` left ankle, left toe, right ankle, right toe
- ``clip_starts, clip_stops (C,) int64``; ``clip_ids (F,) int32``; ``skeleton_ids (F,) int16``
- ``offsets (S, J, 3) float64`` metres; ``leg_lengths (S,) float64`` metres

``meta`` is the JSON side: fps, clip names/sources/labels, the skeleton topology, the joint
roles and where the data came from. The arrays may be memory-mapped (read-only).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dmg.index import labels as lab
from dmg.index.rigs import Rig, check_rigs, rigs_of_store
from dmg.motion.roles import JointRoles
from dmg.motion.skeleton import Motion, Skeleton

# The per-frame and per-clip arrays of a store, in file order (the index file also holds
# the kNN index's ``kd_order``).
STORE_ARRAYS = (
    "local_rotations",
    "root_positions",
    "global_positions",
    "features",
    "contacts",
    "clip_starts",
    "clip_stops",
    "clip_ids",
    "skeleton_ids",
    "offsets",
    "leg_lengths",
)


_BLOCK = 1 << 20  # frames per block of the load-time checks


def all_finite(a: NDArray[Any]) -> bool:
    """Whether every value of ``a`` is finite, checked in blocks of frames (a 10 M-frame
    array's whole-array mask would be 150 MB of temporaries that stay in the heap)."""
    return all(bool(np.isfinite(a[i : i + _BLOCK]).all()) for i in range(0, a.shape[0], _BLOCK))


def check_store(arrays: Mapping[str, NDArray[Any]], meta: Mapping[str, Any]) -> str:
    """The first broken structural invariant of a store's ``(arrays, meta)`` in words, or
    ``""``: what every lookup relies on (shapes agree, clips tile the frames in order,
    ids in range, a valid skeleton, finite numbers where the search reads them).
    Vectorized: a few milliseconds for the 310k frames of dataset 2."""
    try:
        return _check_store(arrays, meta)
    except (KeyError, TypeError, ValueError, AttributeError, IndexError) as e:
        return f"malformed metadata ({type(e).__name__}: {e})"


def _check_store(arrays: Mapping[str, NDArray[Any]], meta: Mapping[str, Any]) -> str:
    sk = meta["skeleton"]
    names, parents = list(sk["names"]), [int(p) for p in sk["parents"]]
    J = len(names)
    if J == 0 or len(parents) != J:
        return f"skeleton has {J} names and {len(parents)} parents"
    par = np.asarray(parents)
    if par[0] != -1 or np.any(par[1:] < 0) or np.any(par[1:] >= np.arange(1, J)):
        return "skeleton parents are not a tree in topological order"
    if not 0 <= int(sk["root"]) < J:
        return f"skeleton root {sk['root']} is not a joint"
    if np.asarray(sk["end_sites"], dtype=np.float64).shape != (J, 3):
        return "skeleton end_sites do not have one row per joint"
    fps = float(meta["fps"])
    if not (np.isfinite(fps) and 1.0 <= fps <= 1000.0):
        return f"fps {fps} is not in [1, 1000]"
    F = int(arrays["features"].shape[0])
    if F == 0:
        return "no frames"
    shapes = {
        "local_rotations": (F, J, 4),
        "root_positions": (F, 3),
        "global_positions": (F, J, 3),
        "features": (F, 15),
        "contacts": (F, 4),
        "clip_ids": (F,),
        "skeleton_ids": (F,),
    }
    if "kd_order" in arrays:
        shapes["kd_order"] = (F,)
    for name, shape in shapes.items():
        if tuple(arrays[name].shape) != shape:
            return f"{name} has shape {tuple(arrays[name].shape)}, expected {shape}"
    C = len(meta["clip_names"])
    if C == 0 or len(meta["clip_sources"]) != C or len(meta["clip_labels"]) != C:
        return "clip names, sources and labels disagree in number"
    starts, stops = np.asarray(arrays["clip_starts"]), np.asarray(arrays["clip_stops"])
    if starts.shape != (C,) or stops.shape != (C,):
        return f"clip_starts/clip_stops do not have {C} entries"
    if starts[0] != 0 or stops[-1] != F or np.any(stops <= starts) or np.any(
        starts[1:] != stops[:-1]
    ):
        return "clip_starts/clip_stops do not tile the frames in order"
    ids = arrays["clip_ids"]
    for a in range(0, F, _BLOCK):  # in blocks: no frame-sized temporaries in every worker
        b = min(F, a + _BLOCK)
        c0 = int(np.searchsorted(stops, a, side="right"))  # first clip ending after a
        c1 = int(np.searchsorted(starts, b, side="left"))  # clips starting before b
        overlap = np.minimum(stops[c0:c1], b) - np.maximum(starts[c0:c1], a)
        if not np.array_equal(np.asarray(ids[a:b]), np.repeat(np.arange(c0, c1), overlap)):
            return "clip_ids disagree with clip_starts/clip_stops"
    S = int(arrays["offsets"].shape[0])
    if S == 0 or tuple(arrays["offsets"].shape) != (S, J, 3):
        return f"offsets have shape {tuple(arrays['offsets'].shape)}, expected (S, {J}, 3)"
    if tuple(arrays["leg_lengths"].shape) != (S,):
        return f"leg_lengths do not have {S} entries"
    sid = np.asarray(arrays["skeleton_ids"])
    if sid.min() < 0 or sid.max() >= S:
        return "skeleton_ids out of range"
    legs = np.asarray(arrays["leg_lengths"])
    if not (np.all(np.isfinite(legs)) and np.all(legs > 0)):
        return "leg_lengths are not finite and positive"
    if not np.all(np.isfinite(np.asarray(arrays["offsets"]))):
        return "offsets are not finite"
    for name in ("features", "root_positions"):
        if not all_finite(arrays[name]):
            return f"{name} contain NaN or Inf"
    if "kd_order" in arrays:
        kd = np.asarray(arrays["kd_order"])
        if kd.min() < 0 or kd.max() >= F:
            return "kd_order out of range"
    roles = dict(meta["roles"])
    JointRoles(**roles)  # every role present, no unknown one
    bad = [k for k, v in roles.items() if not 0 <= int(v) < J]
    if bad:
        return f"roles {', '.join(bad)} are not joints"
    return check_rigs(meta, C)


def _as_list(x: Any) -> list[Any]:
    return x if isinstance(x, list) else list(x)


class ClipStore:
    """The arrays (one per attribute, see the module doc), ``meta``, and clip lookups."""

    def __init__(self, arrays: Mapping[str, NDArray[Any]], meta: dict[str, Any]) -> None:
        self.local_rotations: NDArray[np.float32] = arrays["local_rotations"]
        self.root_positions: NDArray[np.float32] = arrays["root_positions"]
        self.global_positions: NDArray[np.float32] = arrays["global_positions"]
        self.features: NDArray[np.float32] = arrays["features"]
        self.contacts: NDArray[np.bool_] = arrays["contacts"]
        self.clip_starts: NDArray[np.int64] = arrays["clip_starts"]
        self.clip_stops: NDArray[np.int64] = arrays["clip_stops"]
        self.clip_ids: NDArray[np.int32] = arrays["clip_ids"]
        self.skeleton_ids: NDArray[np.int16] = arrays["skeleton_ids"]
        self.offsets: NDArray[np.float64] = arrays["offsets"]
        self.leg_lengths: NDArray[np.float64] = arrays["leg_lengths"]
        self.meta = meta
        self.fps: float = float(meta["fps"])
        # The meta's own lists, not copies: at 75k clips (10 M frames) a copy of the names,
        # sources and labels is ~100 MB in every server worker.
        self.clip_names: list[str] = _as_list(meta["clip_names"])
        self.clip_sources: list[str] = _as_list(meta["clip_sources"])
        self.clip_labels: list[dict[str, str]] = _as_list(meta["clip_labels"])
        sk = meta["skeleton"]
        self.skeleton = Skeleton(
            names=tuple(sk["names"]),
            parents=np.array(sk["parents"], dtype=np.int32),
            offsets=self.offsets[0],
            root=int(sk["root"]),
            end_sites=np.array(sk["end_sites"], dtype=np.float64),
            rotation_orders=tuple(sk["rotation_orders"]) if sk.get("rotation_orders") else None,
        )
        self.roles = JointRoles(**meta["roles"])
        # The rigs the clips were recorded on (dmg.index.rigs); all are stored on `skeleton`.
        self.rigs: list[Rig]
        self.clip_rigs: NDArray[np.int32]
        self.rigs, self.clip_rigs = rigs_of_store(
            meta, self.skeleton, len(self.clip_names), self.clip_sources[0]
        )
        self._name_to_clip = {n: i for i, n in enumerate(self.clip_names)}
        self._label_values: dict[str, list[str]] | None = None

    # ---- facts -----------------------------------------------------------------------------
    @property
    def frames_to_end(self) -> NDArray[np.int64]:
        """Frames left in the clip after each frame (0 at a clip's last frame): (F,) int64,
        computed on each access, not kept (80 MB a worker would hold at 10 M frames);
        :meth:`frames_left` gives it for some frames."""
        return self.frames_left(np.arange(self.num_frames, dtype=np.int64))

    def frames_left(self, f: NDArray[np.integer]) -> NDArray[np.int64]:
        """Frames left in the clip after each db frame of ``f`` (any shape; int64)."""
        f = np.asarray(f, np.int64)
        return np.asarray(self.clip_stops, np.int64)[np.asarray(self.clip_ids)[f]] - 1 - f

    @property
    def num_frames(self) -> int:
        return int(self.features.shape[0])

    @property
    def num_clips(self) -> int:
        return len(self.clip_names)

    @property
    def num_joints(self) -> int:
        return self.skeleton.num_joints

    @property
    def duration_s(self) -> float:
        return self.num_frames / self.fps

    def summary(self) -> dict[str, Any]:
        return {
            "clips": self.num_clips,
            "frames": self.num_frames,
            "fps": self.fps,
            "joints": self.num_joints,
            "duration_s": round(self.duration_s, 3),
            "skeleton_variants": int(self.offsets.shape[0]),
            "labels": self.label_values(),
            "joint_names": list(self.skeleton.names),
            "source_key": self.meta.get("source_key"),
            "build_time_s": self.meta.get("build_time_s"),
            "source_units": self.meta.get("source_units"),
            "rigs": [
                {"name": r.name, "joints": r.skeleton.num_joints, "source": r.source,
                 "clips": r.clip_count}
                for r in self.rigs
            ],
        }

    # ---- clips -----------------------------------------------------------------------------
    def has_clip(self, name: str) -> bool:
        """Whether a clip of this name (file stem, or ``folder/stem``) is in the store."""
        return name in self._name_to_clip

    def clip_index(self, name: str) -> int:
        """Clip index by name (file stem); ``KeyError`` naming the clip if unknown."""
        try:
            return self._name_to_clip[name]
        except KeyError:
            raise KeyError(f"unknown clip {name!r}") from None

    def skeleton_of(self, frame: int) -> Skeleton:
        """The bone-length variant that a database frame was recorded with."""
        return self.skeleton.with_offsets(self.offsets[int(self.skeleton_ids[frame])])

    def clip_motion(self, clip: int) -> Motion:
        a, b = int(self.clip_starts[clip]), int(self.clip_stops[clip])
        return Motion(
            skeleton=self.skeleton_of(a),
            local_rotations=np.asarray(self.local_rotations[a:b]),
            root_positions=np.asarray(self.root_positions[a:b]),
            fps=self.fps,
            name=self.clip_names[clip],
            labels=self.clip_labels[clip],
            source=self.clip_sources[clip],
        )

    # ---- labels ----------------------------------------------------------------------------
    def label_values(self) -> dict[str, list[str]]:
        """Every label key with its sorted distinct values."""
        if self._label_values is None:  # every request validates against it: compute once
            self._label_values = lab.label_values(self.clip_labels)
        return {k: list(v) for k, v in self._label_values.items()}

    def label_mask(self, labels: Mapping[str, Sequence[str]] | None) -> NDArray[np.bool_] | None:
        """Frames whose clip matches every ``{key: [allowed values]}``; None if no filter."""
        if not labels:
            return None
        ok = lab.clip_mask(self.clip_labels, self.label_values(), labels)
        return ok[self.clip_ids]
