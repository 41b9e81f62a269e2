"""The indexed motion database: one array per attribute, frames first.

Built from any mix of BVH and ASF/AMC files and folders (searched recursively). Clips must
share one joint topology; bone-length variants of it (several actors) are kept as rows of
``offsets`` with a per-frame ``skeleton_ids``. The arrays persist to a single index file of
raw, aligned arrays behind a JSON header, which :meth:`Database.load` memory-maps: a server
restart reads no text and copies nothing until a page is touched.

Arrays (F frames, J joints, C clips, S skeleton variants):
- ``local_rotations (F, J, 4) float32`` w-first; ``root_positions (F, 3) float32`` metres
- ``global_positions (F, J, 3) float32`` metres (world, Y-up)
- ``features (F, 15) float32`` F_E^15 in leg lengths (see :mod:`dmg.motion.features`)
- ``contacts (F, 4) bool`` left ankle, left toe, right ankle, right toe
- ``clip_starts, clip_stops (C,) int64``; ``clip_ids (F,) int32``; ``skeleton_ids (F,) int16``
- ``offsets (S, J, 3) float64`` metres; ``leg_lengths (S,) float64`` metres
"""

from __future__ import annotations

import functools
import hashlib
import json
import logging
import os
import re
import time
from collections.abc import Iterable, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from dmg.io import load_motion
from dmg.io.atomic import atomic_write
from dmg.motion import features as feat
from dmg.motion import rotations as rot
from dmg.motion.contacts import detect_contacts
from dmg.motion.roles import JointRoles
from dmg.motion.skeleton import Motion, Skeleton

log = logging.getLogger(__name__)

INDEX_MAGIC = b"DMGIDX01"
INDEX_VERSION = 2
_ALIGN = 64
SOURCE_SUFFIXES = (".bvh", ".amc")


class DatabaseError(ValueError):
    """The database cannot be built or loaded (mixed skeletons, no files, corrupt index)."""


# --------------------------------------------------------------------------------------------
# Sources and labels


def find_sources(paths: Iterable[str | os.PathLike[str]]) -> list[Path]:
    """Motion files among ``paths`` (files, or folders searched recursively), sorted, unique."""
    out: set[Path] = set()
    for p in paths:
        p = Path(p)
        if p.is_dir():
            out.update(f for f in p.rglob("*") if f.suffix.lower() in SOURCE_SUFFIXES)
        elif p.is_file():
            if p.suffix.lower() not in SOURCE_SUFFIXES:
                raise DatabaseError(f"{p}: not a motion file (expected .bvh or .amc)")
            out.add(p)
        else:
            raise DatabaseError(f"{p}: no such file or folder")
    return sorted(f.resolve() for f in out)


_BANDAI_PREFIX = re.compile(r"^dataset-\d+_")


def _labels_file(path: Path) -> list[str]:
    return [_BANDAI_PREFIX.sub("", x.strip()) for x in path.read_text().splitlines()]


def _bandai_cfg(path: Path) -> tuple[list[str], list[str]] | None:
    for d in path.parents:
        c, s = d / "cfg" / "content_label.txt", d / "cfg" / "style_label.txt"
        if c.is_file() and s.is_file():
            return _labels_file(c), _labels_file(s)
        if d == d.parent:
            break
    return None


def clip_labels(path: Path, cfg_cache: dict[Path, Any] | None = None) -> dict[str, str]:
    """Labels of a clip from the Bandai ``.json`` + ``cfg/`` labels, or its file/folder names.

    Bandai: ``dataset-N_{content}_{style}_{take}.bvh`` with ``{"content": i, "style": j}``
    beside it. Elsewhere: ``folder`` (parent folder name) and ``name`` (file stem).
    """
    labels = {"folder": path.parent.name}
    js = path.with_suffix(".json")
    if js.is_file():
        try:
            idx = json.loads(js.read_text())
            key = path.parent
            if cfg_cache is not None and key in cfg_cache:
                cfg = cfg_cache[key]
            else:
                cfg = _bandai_cfg(path)
                if cfg_cache is not None:
                    cfg_cache[key] = cfg
            if cfg is not None:
                labels["content"] = cfg[0][int(idx["content"])]
                labels["style"] = cfg[1][int(idx["style"])]
        except (ValueError, KeyError, IndexError, TypeError) as e:
            log.warning("%s: ignoring unreadable labels (%s)", js, e)
    if "content" not in labels:
        m = re.match(r"^dataset-\d+_([^_]+)_([^_]+)_\d+$", path.stem)
        if m:
            labels["content"], labels["style"] = m.group(1), m.group(2)
    return labels


def source_key(files: Sequence[Path]) -> str:
    """Cache key from the sources' content: size plus the first and last 4 KiB of each file.

    Reading whole files would cost more than loading the index; the head holds the skeleton
    and frame count, the tail the last frames, the size everything in between.
    """
    h = hashlib.sha256(f"v{INDEX_VERSION}".encode())
    for f in files:
        size = f.stat().st_size
        h.update(f"{f.name}\0{size}\0".encode())
        with open(f, "rb") as fh:
            h.update(fh.read(4096))
            if size > 8192:
                fh.seek(-4096, os.SEEK_END)
            h.update(fh.read(4096))
    return h.hexdigest()


# --------------------------------------------------------------------------------------------
# Per-clip processing (runs in worker processes)


@dataclass
class _Clip:
    name: str
    source: str
    labels: dict[str, str]
    fps: float
    skeleton: Skeleton
    lrot: NDArray[np.float32]
    rpos: NDArray[np.float32]
    gpos: NDArray[np.float32]
    units: Any = None
    features: NDArray[np.float32] | None = None
    contacts: NDArray[np.bool_] | None = None


def leg_length(offsets: NDArray[np.float64], roles: JointRoles) -> float:
    """Mean of both legs' hip-to-ankle bone lengths in metres: the unit of the features."""
    return float(
        0.5
        * (
            np.linalg.norm(offsets[roles.left_knee])
            + np.linalg.norm(offsets[roles.left_foot])
            + np.linalg.norm(offsets[roles.right_knee])
            + np.linalg.norm(offsets[roles.right_foot])
        )
    )


def _analyse(
    c: _Clip, role_overrides: dict[str, str] | None, roles: JointRoles | None = None
) -> _Clip:
    """Features and contacts of one clip (in the worker, so the parent only concatenates).
    ``roles``: the clip's joint roles if already found for its topology."""
    roles = roles or JointRoles.from_skeleton(c.skeleton, role_overrides)
    leg = leg_length(c.skeleton.offsets, roles)
    c.features = feat.features(c.gpos, roles, leg)
    c.contacts = detect_contacts(c.gpos, c.fps, roles.contact_joints, leg_length_m=leg)
    return c


def _read_clips(paths: list[str], role_overrides: dict[str, str] | None = None) -> list[_Clip]:
    """Read a chunk of files and run FK once over all of their frames (FK loops over
    joints, so one call over many clips costs about as much as one call over one)."""
    motions = [load_motion(p) for p in paths]
    by_topo: dict[Any, list[int]] = {}
    for i, m in enumerate(motions):
        by_topo.setdefault((m.skeleton.topology_key(), m.skeleton.root), []).append(i)
    gpos_of: dict[int, NDArray[np.float32]] = {}
    for idx in by_topo.values():
        lrot = np.concatenate([motions[i].local_rotations for i in idx])
        lpos = np.concatenate([motions[i].local_positions() for i in idx])
        _, g = rot.fk(lrot, lpos, motions[idx[0]].skeleton.parents)
        cuts = np.cumsum([motions[i].num_frames for i in idx])[:-1]
        for i, gi in zip(idx, np.split(g.astype(np.float32), cuts), strict=True):
            gpos_of[i] = gi
    cfg_cache: dict[Path, Any] = {}
    # Roles by name matching cost more than a clip's features: once per topology.
    roles_of: dict[Any, JointRoles] = {}
    for idx in by_topo.values():
        r = JointRoles.from_skeleton(motions[idx[0]].skeleton, role_overrides)
        for i in idx:
            roles_of[i] = r
    return [
        _analyse(
            _Clip(
                name=m.name,
                source=p,
                labels=clip_labels(Path(p), cfg_cache),
                fps=m.fps,
                skeleton=m.skeleton,
                lrot=np.asarray(m.local_rotations, dtype=np.float32),
                rpos=np.asarray(m.root_positions, dtype=np.float32),
                gpos=gpos_of[i],
                units=m.units,
            ),
            role_overrides,
            roles_of[i],
        )
        for i, (p, m) in enumerate(zip(paths, motions, strict=True))
    ]


# --------------------------------------------------------------------------------------------


class Database:
    """The indexed store. Build with :meth:`build`, persist with :meth:`save`, reopen with
    :meth:`load`. Query with :meth:`knn`."""

    def __init__(self, arrays: dict[str, NDArray[Any]], meta: dict[str, Any]) -> None:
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
        # Frames in the leaf order of the unfiltered kd-tree (computed on first use or save).
        self.kd_order: NDArray[np.int64] | None = arrays.get("kd_order")
        self.meta = meta
        self.fps: float = float(meta["fps"])
        self.clip_names: list[str] = list(meta["clip_names"])
        self.clip_sources: list[str] = list(meta["clip_sources"])
        self.clip_labels: list[dict[str, str]] = [dict(x) for x in meta["clip_labels"]]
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
        self._name_to_clip = {n: i for i, n in enumerate(self.clip_names)}
        self._trees: dict[Any, tuple[cKDTree, NDArray[np.int64] | None]] = {}
        self._pca: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None
        self._remaining_masks: dict[int, NDArray[np.bool_]] = {}
        self._label_values: dict[str, list[str]] | None = None
        # Frames left in the clip after each frame (0 at a clip's last frame).
        self.frames_to_end = self.clip_stops[self.clip_ids] - 1 - np.arange(self.num_frames)

    # ---- facts -----------------------------------------------------------------------------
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

    def label_values(self) -> dict[str, list[str]]:
        """Every label key with its sorted distinct values."""
        if self._label_values is None:  # every request validates against it: compute once
            out: dict[str, set[str]] = {}
            for lab in self.clip_labels:
                for k, v in lab.items():
                    out.setdefault(k, set()).add(v)
            self._label_values = {k: sorted(v) for k, v in sorted(out.items())}
        return {k: list(v) for k, v in self._label_values.items()}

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
        }

    # ---- kNN -------------------------------------------------------------------------------
    def label_mask(self, labels: Mapping[str, Sequence[str]] | None) -> NDArray[np.bool_] | None:
        """Frames whose clip matches every ``{key: [allowed values]}``; None if no filter."""
        if not labels:
            return None
        known = self.label_values()
        ok = np.ones(self.num_clips, dtype=bool)
        for key, values in labels.items():
            if key not in known:
                raise KeyError(f"unknown label {key!r}; labels: {', '.join(known)}")
            bad = [v for v in values if v not in known[key]]
            if bad:
                raise KeyError(f"unknown value(s) {bad} for label {key!r}")
            allowed = set(values)
            ok &= np.array([lab.get(key) in allowed for lab in self.clip_labels])
        return ok[self.clip_ids]

    def _tree(
        self, labels: Mapping[str, Sequence[str]] | None
    ) -> tuple[cKDTree, NDArray[np.int64] | None]:
        key = (
            None if not labels else tuple(sorted((k, tuple(sorted(v))) for k, v in labels.items()))
        )
        hit = self._trees.get(key)
        if hit is None:
            mask = self.label_mask(labels)
            ids = None if mask is None else np.flatnonzero(mask)
            data = self.features if ids is None else self.features[ids]
            if data.shape[0] == 0:
                raise KeyError(f"no frames match labels {labels}")
            # The tree lives in the PCA basis of the features: a rotation, so distances are
            # unchanged, but the splits follow the directions the poses actually vary along,
            # which prunes far better than the raw hand/foot/head axes.
            # Leaves of 32: below that, 15-d queries spend their time walking nodes rather
            # than scanning points (measured 124 µs at 8 vs 88 µs at 32, k=64, dataset 2).
            pts = self._to_pca(data)
            # Built over the points in a kd-tree's own leaf order: the same splits, but each
            # leaf's points lie side by side in memory, so a query scans contiguous rows
            # instead of gathering from all over 40 MB (35-45% faster at k=64). The order of
            # the unfiltered tree is saved in the index, so a warm start builds one tree.
            order = self.kd_order if ids is None else None
            if order is None or order.shape != (pts.shape[0],):
                order = cKDTree(pts, leafsize=32, balanced_tree=False).indices.astype(np.int64)
                if ids is None:
                    self.kd_order = order
            tree = cKDTree(pts[order], leafsize=32, balanced_tree=False)
            hit = (tree, order if ids is None else ids[order])
            self._trees[key] = hit
        return hit

    def _to_pca(self, x: NDArray[np.floating]) -> NDArray[np.float64]:
        if self._pca is None:
            sample = np.asarray(self.features[:: max(1, self.num_frames // 50000)], np.float64)
            mean = sample.mean(axis=0)
            _, vecs = np.linalg.eigh(np.cov((sample - mean).T))
            self._pca = (mean, vecs[:, ::-1].copy())
        mean, vecs = self._pca
        return (np.asarray(x, np.float64) - mean) @ vecs

    def prepare(self, labels: Mapping[str, Sequence[str]] | None = None) -> None:
        """Build the kd-tree for ``labels`` now rather than on the first query."""
        self._tree(labels)

    def knn(
        self,
        query: NDArray[np.floating],
        k: int,
        *,
        labels: Mapping[str, Sequence[str]] | None = None,
        min_remaining: int = 0,
        allowed: NDArray[np.bool_] | None = None,
    ) -> tuple[NDArray[np.int64], NDArray[np.float32]]:
        """The ``k`` database frames nearest to feature(s) ``query [..., 15]``.

        Returns ``(frames [..., k] int64, distances [..., k] float32)`` ranked nearest first;
        where fewer than ``k`` frames qualify, the rest is ``-1`` / ``inf``.
        labels: restrict to clips matching ``{key: [values]}``. min_remaining: skip frames
        with fewer than this many frames after them in their clip (a following segment is
        needed), or with a negative value, fewer than ``-min_remaining`` before them.
        allowed: ``(F,) bool`` extra frame mask (e.g. excluding a held-out clip).
        """
        q = np.asarray(query, dtype=np.float32)
        if q.shape[-1:] != (feat.FEATURE_DIM,):
            raise ValueError(f"query must have shape [..., {feat.FEATURE_DIM}], got {q.shape}")
        if not np.all(np.isfinite(q)):
            raise ValueError("query contains NaN or Inf")
        if k < 1:
            raise ValueError(f"k must be at least 1, got {k}")
        if allowed is not None:
            allowed = np.asarray(allowed)
            if allowed.shape != (self.num_frames,) or allowed.dtype != np.bool_:
                raise ValueError(
                    f"allowed must be a bool mask of shape ({self.num_frames},), "
                    f"got {allowed.dtype} {allowed.shape}"
                )
        tree, ids = self._tree(labels)
        n = tree.n
        batch = self._to_pca(q.reshape(-1, feat.FEATURE_DIM))
        ok = self._remaining_mask(min_remaining)
        if allowed is not None:
            ok = allowed if ok is None else ok & allowed
        if ok is None:  # every frame qualifies: one query, no filtering
            fetch = min(n, k)
            d, i = tree.query(batch, k=fetch)
            d = d.reshape(-1, fetch)
            i = i.reshape(-1, fetch)
            frames = i if ids is None else ids[i]
            out_f = np.full((batch.shape[0], k), -1, dtype=np.int64)
            out_d = np.full((batch.shape[0], k), np.inf, dtype=np.float32)
            out_f[:, :fetch] = frames
            out_d[:, :fetch] = d
        else:
            out_f, out_d = self._filtered_query(tree, ids, batch, k, ok)
        shape = q.shape[:-1] + (k,)
        return out_f.reshape(shape), out_d.reshape(shape)

    def _remaining_mask(self, min_remaining: int) -> NDArray[np.bool_] | None:
        """Frames with at least ``min_remaining`` frames after them (before them if negative),
        cached: the search asks for the same few values on every query."""
        if min_remaining == 0:
            return None
        hit = self._remaining_masks.get(min_remaining)
        if hit is None:
            if min_remaining > 0:
                hit = self.frames_to_end >= min_remaining
            else:
                since = np.arange(self.num_frames) - self.clip_starts[self.clip_ids]
                hit = since >= -min_remaining
            self._remaining_masks[min_remaining] = hit
        return hit

    @staticmethod
    def _filtered_query(
        tree: cKDTree,
        ids: NDArray[np.int64] | None,
        batch: NDArray[np.float64],
        k: int,
        ok: NDArray[np.bool_],
    ) -> tuple[NDArray[np.int64], NDArray[np.float32]]:
        """k nearest frames passing ``ok``: fetch a few more than k, and fetch again (4x
        deeper) for the rows whose neighbourhood was mostly excluded."""
        n = tree.n
        out_f = np.full((batch.shape[0], k), -1, dtype=np.int64)
        out_d = np.full((batch.shape[0], k), np.inf, dtype=np.float32)
        todo = np.arange(batch.shape[0])
        fetch = min(n, 2 * k + 8)
        while todo.size:
            d, i = tree.query(batch[todo], k=fetch)
            d = d.reshape(todo.size, fetch)
            i = i.reshape(todo.size, fetch)
            valid = i < n
            frames = np.where(valid, i, 0)
            if ids is not None:
                frames = ids[frames]
            valid &= ok[frames]
            enough = (valid.sum(axis=1) >= k) | (fetch >= n)
            for row in np.flatnonzero(enough):  # loops over query rows, not frames
                sel = np.flatnonzero(valid[row])[:k]
                out_f[todo[row], : sel.size] = frames[row, sel]
                out_d[todo[row], : sel.size] = d[row, sel]
            todo = todo[~enough]
            fetch = min(n, fetch * 4)
        return out_f, out_d

    # ---- build -----------------------------------------------------------------------------
    @classmethod
    def build(
        cls,
        paths: Iterable[str | os.PathLike[str]],
        *,
        progress: bool = True,
        workers: int | None = None,
        role_overrides: dict[str, str] | None = None,
    ) -> Database:
        """Read every motion file under ``paths`` and index it (parallel over files)."""
        t0 = time.perf_counter()
        files = find_sources(paths)
        if not files:
            raise DatabaseError(f"no .bvh or .amc files under {', '.join(map(str, paths))}")
        key = source_key(files)
        workers = workers or min(len(files), os.cpu_count() or 1)
        clips: list[_Clip] = []
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=len(files), unit="file", desc="indexing", dynamic_ncols=True)
        names = [str(f) for f in files]
        chunk = max(1, min(64, len(names) // (4 * workers) or 1))
        chunks = [names[i : i + chunk] for i in range(0, len(names), chunk)]
        try:
            if workers > 1 and len(chunks) > 1:
                with ProcessPoolExecutor(max_workers=workers) as ex:
                    work = functools.partial(_read_clips, role_overrides=role_overrides)
                    for part in ex.map(work, chunks):
                        clips.extend(part)
                        if bar is not None:
                            bar.update(len(part))
            else:
                for c in chunks:
                    clips.extend(_read_clips(c, role_overrides))
                    if bar is not None:
                        bar.update(len(c))
        finally:
            if bar is not None:
                bar.close()
        db = cls._from_clips(clips, role_overrides=role_overrides)
        db.meta["source_key"] = key
        db.meta["source_paths"] = [str(Path(p).resolve()) for p in paths]
        db.meta["build_time_s"] = round(time.perf_counter() - t0, 3)
        return db

    @classmethod
    def from_motions(
        cls, motions: Sequence[Motion], role_overrides: dict[str, str] | None = None
    ) -> Database:
        """Index motions already in memory (tests, USD sources, augmented data)."""
        clips = []
        for m in motions:
            _, gpos = m.fk()
            clip = _Clip(
                m.name,
                m.source,
                dict(m.labels),
                m.fps,
                m.skeleton,
                np.asarray(m.local_rotations, np.float32),
                np.asarray(m.root_positions, np.float32),
                gpos.astype(np.float32),
                m.units,
            )
            clips.append(_analyse(clip, role_overrides))
        return cls._from_clips(clips, role_overrides=role_overrides)

    @classmethod
    def _from_clips(
        cls, clips: list[_Clip], role_overrides: dict[str, str] | None = None
    ) -> Database:
        if not clips:
            raise DatabaseError("no clips to index")
        ref = clips[0].skeleton
        topo = ref.topology_key()
        for c in clips[1:]:
            if c.skeleton.topology_key() != topo:
                raise DatabaseError(
                    f"{c.source}: joint topology differs from {clips[0].source} "
                    f"({c.skeleton.num_joints} vs {ref.num_joints} joints); "
                    "build one index per skeleton"
                )
            if c.skeleton.root != ref.root:
                raise DatabaseError(f"{c.source}: motion root differs from {clips[0].source}")
        fps = clips[0].fps
        for c in clips:
            if abs(c.fps - fps) > 1e-3 * fps:
                raise DatabaseError(
                    f"{c.source}: {c.fps:.4g} fps, but the database is {fps:.4g} fps"
                )
        names = [c.name for c in clips]
        if len(set(names)) != len(names):
            # Same stem in different folders: qualify with the folder name.
            names = [f"{Path(c.source).parent.name}/{c.name}" for c in clips]
        roles = JointRoles.from_skeleton(ref, role_overrides)

        # Bone-length variants: offsets except the root's (its rest translation is unused,
        # the animated root_positions replace it) rounded to 0.1 mm.
        variant_keys: dict[bytes, int] = {}
        variant_offsets: list[NDArray[np.float64]] = []
        clip_variant = np.empty(len(clips), dtype=np.int16)
        for i, c in enumerate(clips):
            off = c.skeleton.offsets.copy()
            off[ref.root] = 0.0
            k = np.round(off, 4).tobytes()
            if k not in variant_keys:
                variant_keys[k] = len(variant_offsets)
                variant_offsets.append(c.skeleton.offsets)
            clip_variant[i] = variant_keys[k]
        offsets = np.stack(variant_offsets)
        legs = np.array([leg_length(o, roles) for o in offsets])

        lengths = np.array([c.lrot.shape[0] for c in clips], dtype=np.int64)
        stops = np.cumsum(lengths)
        starts = stops - lengths
        clip_ids = np.repeat(np.arange(len(clips), dtype=np.int32), lengths)
        skel_ids = np.repeat(clip_variant, lengths)
        arrays = {
            "local_rotations": np.concatenate([c.lrot for c in clips]),
            "root_positions": np.concatenate([c.rpos for c in clips]),
            "global_positions": np.concatenate([c.gpos for c in clips]),
            "features": np.concatenate([c.features for c in clips]),
            "contacts": np.concatenate([c.contacts for c in clips]),
            "clip_starts": starts,
            "clip_stops": stops,
            "clip_ids": clip_ids,
            "skeleton_ids": skel_ids,
            "offsets": offsets,
            "leg_lengths": legs,
        }
        units = clips[0].units
        ref_ends = ref.end_sites
        assert ref_ends is not None  # Skeleton.__post_init__ fills None with NaN
        meta = {
            "version": INDEX_VERSION,
            "fps": fps,
            "clip_names": names,
            "clip_sources": [c.source for c in clips],
            "clip_labels": [c.labels for c in clips],
            "skeleton": {
                "names": list(ref.names),
                "parents": [int(p) for p in ref.parents],
                "root": ref.root,
                "end_sites": np.nan_to_num(ref_ends, nan=np.nan).tolist(),
                "rotation_orders": list(ref.rotation_orders) if ref.rotation_orders else None,
            },
            "roles": roles.as_dict(),
            "source_units": None
            if units is None
            else {
                "metres_per_unit": units.metres_per_unit,
                "angles": units.angles,
                "up": units.up,
                "format": units.format,
            },
        }
        return cls(arrays, meta)

    # ---- persistence -----------------------------------------------------------------------
    _ARRAYS = (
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
        "kd_order",
    )

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write the index file atomically: magic, header length, JSON header, aligned arrays."""
        if self.kd_order is None:
            self.prepare()  # computes kd_order, and the tree is ready for queries too
        entries = []
        offset = 0
        arrays = []
        for name in self._ARRAYS:
            a = np.ascontiguousarray(getattr(self, name))
            offset = (offset + _ALIGN - 1) // _ALIGN * _ALIGN
            entries.append(
                {"name": name, "dtype": a.dtype.str, "shape": list(a.shape), "offset": offset}
            )
            arrays.append((offset, a))
            offset += a.nbytes
        meta = dict(self.meta)
        meta["skeleton"] = dict(meta["skeleton"])
        ends = self.skeleton.end_sites
        assert ends is not None  # Skeleton.__post_init__ fills None with NaN
        meta["skeleton"]["end_sites"] = [
            [None if np.isnan(x) else x for x in row] for row in ends.tolist()
        ]
        header = json.dumps({"arrays": entries, "meta": meta}).encode()
        base = len(INDEX_MAGIC) + 8 + len(header)
        base = (base + _ALIGN - 1) // _ALIGN * _ALIGN
        with atomic_write(path, "wb") as f:
            f.write(INDEX_MAGIC)
            f.write(len(header).to_bytes(8, "little"))
            f.write(header)
            f.write(b"\0" * (base - len(INDEX_MAGIC) - 8 - len(header)))
            pos = 0
            for off, a in arrays:
                f.write(b"\0" * (off - pos))
                # a.data is memoryview(a); numpy's stubs give ndarray no __buffer__ before
                # Python 3.12, so memoryview(a) itself does not type-check.
                f.write(a.data.cast("B"))
                pos = off + a.nbytes

    @classmethod
    def load(cls, path: str | os.PathLike[str], *, mmap: bool = True) -> Database:
        """Open an index file written by :meth:`save` (memory-mapped, read-only, by default)."""
        path = Path(path)
        try:
            size = path.stat().st_size
            with open(path, "rb") as f:
                magic = f.read(len(INDEX_MAGIC))
                if magic != INDEX_MAGIC:
                    raise DatabaseError(f"{path}: not a dmg index file (bad magic {magic!r})")
                raw_n = f.read(8)
                n = int.from_bytes(raw_n, "little")
                if len(raw_n) < 8 or len(INDEX_MAGIC) + 8 + n > size:
                    raise DatabaseError(
                        f"{path}: corrupt index header (length {n} but the file is {size} bytes)"
                    )
                header = json.loads(f.read(n))
        except OSError as e:
            raise DatabaseError(f"{path}: cannot read index: {e.strerror}") from None
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise DatabaseError(f"{path}: corrupt index header ({e})") from None
        try:
            base = (len(INDEX_MAGIC) + 8 + n + _ALIGN - 1) // _ALIGN * _ALIGN
            return cls._from_header(path, header, base, size, mmap)
        except DatabaseError:
            raise
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            # Valid JSON of the wrong structure: the file is not one we wrote.
            raise DatabaseError(
                f"{path}: corrupt index header ({type(e).__name__}: {e})"
            ) from None

    @classmethod
    def _from_header(
        cls, path: Path, header: dict[str, Any], base: int, size: int, mmap: bool
    ) -> Database:
        """The database described by a parsed ``header`` whose arrays start at ``base``."""
        meta = header["meta"]
        if meta.get("version") != INDEX_VERSION:
            raise DatabaseError(
                f"{path}: index version {meta.get('version')}, expected {INDEX_VERSION}"
            )
        arrays: dict[str, NDArray[Any]] = {}  # np.memmap, or in-memory arrays without mmap
        for e in header["arrays"]:
            dt = np.dtype(e["dtype"])
            shape = tuple(e["shape"])
            nbytes = int(np.prod(shape)) * dt.itemsize
            if base + e["offset"] + nbytes > size:
                raise DatabaseError(f"{path}: truncated index (array {e['name']})")
            if mmap:
                arrays[e["name"]] = np.memmap(
                    path, dtype=dt, mode="r", offset=base + e["offset"], shape=shape
                )
            else:
                with open(path, "rb") as f:
                    f.seek(base + e["offset"])
                    arrays[e["name"]] = np.frombuffer(f.read(nbytes), dtype=dt).reshape(shape)
        missing = [a for a in cls._ARRAYS if a not in arrays]
        if missing:
            raise DatabaseError(f"{path}: corrupt index (missing arrays {', '.join(missing)})")
        meta["skeleton"]["end_sites"] = [
            [np.nan if x is None else x for x in row] for row in meta["skeleton"]["end_sites"]
        ]
        return cls(arrays, meta)

    @classmethod
    def open(
        cls,
        paths: Iterable[str | os.PathLike[str]],
        cache_dir: str | os.PathLike[str] | None = None,
        *,
        progress: bool = True,
    ) -> Database:
        """Load the cached index for these sources, or build and cache it (keyed by content)."""
        paths = list(paths)
        files = find_sources(paths)
        if not files:
            raise DatabaseError(f"no .bvh or .amc files under {', '.join(map(str, paths))}")
        key = source_key(files)
        if cache_dir is None:
            from platformdirs import user_cache_dir

            cache_dir = Path(os.environ.get("DMG_CACHE", user_cache_dir("dmg"))) / "index"
        cached = Path(cache_dir) / f"{key[:24]}.dmgidx"
        if cached.is_file():
            try:
                db = cls.load(cached)
                if db.meta.get("source_key") == key:
                    log.info("loaded cached index %s", cached)
                    return db
            except DatabaseError as e:
                log.warning("rebuilding: %s", e)
        db = cls.build(paths, progress=progress)
        db.save(cached)
        return cls.load(cached)
