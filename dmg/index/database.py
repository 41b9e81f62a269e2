"""The indexed motion database: :class:`Database`, the one public class of :mod:`dmg.index`.

Built from any mix of BVH and ASF/AMC files and folders (searched recursively), or from
motions in memory. It is the store (:mod:`dmg.index.store`: one array per attribute, frames
first, and clip lookups) with a kNN index over its features (:mod:`dmg.index.knn`); it is
built by :mod:`dmg.index.build`, persists to one file of raw aligned arrays that
:meth:`Database.load` memory-maps, and is cached by source content
(:mod:`dmg.index.fileformat`). Clip labels and label filters: :mod:`dmg.index.labels`.
"""

from __future__ import annotations

import contextlib
import ctypes
import hashlib
import logging
import os
import sys
import time
from collections.abc import Iterable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dmg.index import build as _build
from dmg.index.build import SOURCE_SUFFIXES, find_sources
from dmg.index.errors import DatabaseError
from dmg.index.fileformat import (
    INDEX_MAGIC,
    INDEX_VERSION,
    cached_index_path,
    read_index,
    source_key,
    write_index,
)
from dmg.index.knn import TREE_ARRAYS, FeatureIndex, tree_arrays, tree_meta, tree_problem
from dmg.index.labels import clip_labels
from dmg.index.rigs import unify
from dmg.index.store import STORE_ARRAYS, ClipStore, check_store
from dmg.motion.roles import leg_length
from dmg.motion.skeleton import Motion

__all__ = [
    "INDEX_MAGIC",
    "INDEX_VERSION",
    "SOURCE_SUFFIXES",
    "Database",
    "DatabaseError",
    "clip_labels",
    "find_sources",
    "leg_length",
    "source_key",
]

log = logging.getLogger(__name__)

# Bad files named in the error when no file of a build is usable.
MAX_SKIPPED_LISTED = 20


class Database(ClipStore):
    """The indexed store. Build with :meth:`build`, persist with :meth:`save`, reopen with
    :meth:`load` (or :meth:`open`: cached by source content). Query with :meth:`knn`.

    ``arrays``: the store's arrays (:data:`dmg.index.store.STORE_ARRAYS`) and optionally
    ``kd_order``; ``meta``: the JSON side (see :mod:`dmg.index.store`).
    """

    # Arrays of the index file, in file order.
    _ARRAYS = (*STORE_ARRAYS, "kd_order")

    def __init__(self, arrays: Mapping[str, NDArray[Any]], meta: dict[str, Any]) -> None:
        super().__init__(arrays, meta)
        # Source files a build left out, each with its problem (see :meth:`build`).
        self.skipped: list[_build.Skipped] = []
        stored = None
        if all(k in arrays for k in TREE_ARRAYS) and meta.get("kd_tree") == tree_meta():
            stored = {k: arrays[k] for k in TREE_ARRAYS}
        self._knn = FeatureIndex(self, arrays.get("kd_order"), stored)

    # ---- kNN -------------------------------------------------------------------------------
    @property
    def kd_order(self) -> NDArray[np.int64] | None:
        """Frames in the leaf order of the unfiltered kd-tree (computed on first use/save)."""
        return self._knn.kd_order

    def prepare(self, labels: Mapping[str, Sequence[str]] | None = None) -> None:
        """Build the kd-tree for ``labels`` now rather than on the first query."""
        self._knn.tree(labels)

    def knn(
        self,
        query: NDArray[np.floating],
        k: int,
        *,
        labels: Mapping[str, Sequence[str]] | None = None,
        min_remaining: int = 0,
        allowed: NDArray[np.bool_] | None = None,
        eps: float = 0.0,
    ) -> tuple[NDArray[np.int64], NDArray[np.float32]]:
        """The ``k`` database frames nearest to feature(s) ``query [..., 15]``.

        Returns ``(frames [..., k] int64, distances [..., k] float32)`` ranked nearest first;
        where fewer than ``k`` frames qualify, the rest is ``-1`` / ``inf``.
        labels: restrict to clips matching ``{key: [values]}``. min_remaining: skip frames
        with fewer than this many frames after them in their clip (a following segment is
        needed), or with a negative value, fewer than ``-min_remaining`` before them.
        allowed: ``(F,) bool`` extra frame mask (e.g. excluding a held-out clip).
        eps: 0 for the exact neighbours; above, approximate ones: the i-th returned is within
        ``1 + eps`` times the true i-th neighbour's distance (``cKDTree.query``'s ``eps``).
        """
        return self._knn.query(
            query, k, labels=labels, min_remaining=min_remaining, allowed=allowed, eps=eps
        )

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
        """Read every motion file under ``paths`` and index it (parallel over files).

        A file that cannot be indexed (malformed, numbers out of range, joints that map to
        no roles) is skipped with a warning: the good files of a large folder are indexed,
        and :attr:`skipped` (also ``meta["skipped_sources"]``) lists the others with their
        problems. Raises :class:`DatabaseError` naming them when no file is usable, and for
        files that are usable but do not fit together (skeleton, frame rate).
        """
        t0 = time.perf_counter()
        with _build.small_pages():
            parts, meta, skipped = _build_parts(paths, progress, workers, role_overrides)
            db = cls({k: np.concatenate(v) for k, v in parts.items()}, meta)
        db.skipped = skipped
        db.meta["build_time_s"] = round(time.perf_counter() - t0, 3)
        return db

    @classmethod
    def build_file(
        cls,
        output: str | os.PathLike[str],
        paths: Iterable[str | os.PathLike[str]],
        *,
        progress: bool = True,
        workers: int | None = None,
        role_overrides: dict[str, str] | None = None,
    ) -> Database:
        """:meth:`build` and :meth:`save` in one, returning the saved index loaded: the
        clips' arrays go to the file as parts, never concatenated in memory (half the peak
        memory of build + save, and one copy fewer)."""
        t0 = time.perf_counter()
        with _build.small_pages():
            parts, meta, skipped = _build_parts(paths, progress, workers, role_overrides)
            meta["build_time_s"] = round(time.perf_counter() - t0, 3)
            write_parts(output, parts, meta)
            del parts
        # No CRC pass over what was just written (0.1-0.2 s for dataset 2; the page cache
        # holds it): the structural checks still run.
        db = cls.load(output, verify=False)
        db.skipped = skipped
        return db

    @classmethod
    def from_motions(
        cls, motions: Sequence[Motion], role_overrides: dict[str, str] | None = None
    ) -> Database:
        """Index motions already in memory (tests, USD sources, augmented data); motions on
        several rigs are retargeted onto one (:mod:`dmg.index.rigs`)."""
        clips = _build.clips_from_motions(motions, role_overrides)
        clips, off_rig, rig_meta = unify(clips, role_overrides)
        if off_rig:
            raise DatabaseError(off_rig[0].problem)
        arrays, meta = _build.assemble(clips, role_overrides)
        return cls(arrays, {**meta, **rig_meta})

    @classmethod
    def add(
        cls,
        index: str | os.PathLike[str],
        paths: Iterable[str | os.PathLike[str]],
        *,
        progress: bool = True,
        workers: int | None = None,
    ) -> Database:
        """Add the motion files under ``paths`` to the index file ``index``, rewritten
        atomically, and return it loaded.

        Only the new files are parsed and analysed (with the index's joint roles); the old
        clips' arrays are streamed from the memory map into the new file, and the kd-tree
        order is recomputed over all frames (the PCA basis is fitted at load, so it is the
        basis a build of every clip would get). The arrays equal those of a build of the old
        sources followed by the new ones. A clip name already in the index is an error, as
        is a file that does not fit (skeleton, root, frame rate); unreadable files are
        skipped with a warning, as in :meth:`build`.
        """
        with _build.small_pages():
            return cls._add(index, paths, progress=progress, workers=workers)

    @classmethod
    def _add(
        cls,
        index: str | os.PathLike[str],
        paths: Iterable[str | os.PathLike[str]],
        *,
        progress: bool,
        workers: int | None,
    ) -> Database:
        t0 = time.perf_counter()
        old = cls.load(index)
        paths = list(paths)
        files = find_sources(paths)
        if not files:
            raise DatabaseError(f"no .bvh or .amc files under {', '.join(map(str, paths))}")
        clips, skipped = _build.ingest(
            files, progress=progress, workers=workers, role_overrides=_build.store_roles(old)
        )
        if not clips:
            listed = "; ".join(s.problem for s in skipped[:MAX_SKIPPED_LISTED])
            raise DatabaseError(f"no usable motion file among {len(files)}: {listed}")
        for s in skipped:
            log.warning("skipped %s", s.problem)
        parts, meta = _build.extend_parts(old, clips)
        for k in ("source_key", "source_paths", "skipped_sources", "build_time_s",
                  "canonical_rig", "retarget_time_s"):
            if k in old.meta:
                meta[k] = old.meta[k]
        if old.meta.get("rigs"):
            # New clips are on the index's own skeleton (extend_parts checked): its
            # canonical rig (dmg.index.rigs), whose count grows.
            rigs = [dict(r) for r in old.meta["rigs"]]
            canon = next((i for i, r in enumerate(rigs)
                          if r["name"] == old.meta.get("canonical_rig")), 0)
            rigs[canon]["clip_count"] = int(rigs[canon]["clip_count"]) + len(clips)
            meta["rigs"] = rigs
            meta["clip_rigs"] = [*old.meta["clip_rigs"], *([canon] * len(clips))]
        # Not the key of any build: an extended index is never mistaken for a cached one.
        meta["source_key"] = hashlib.sha256(
            f"{old.meta.get('source_key')}+{source_key(files)}".encode()
        ).hexdigest()
        meta["source_paths"] = [*old.meta.get("source_paths", []),
                                *(str(Path(p).resolve()) for p in paths)]
        meta["skipped_sources"] = [*old.meta.get("skipped_sources", []),
                                   *({"source": s.source, "problem": s.problem}
                                     for s in skipped)]
        meta["added"] = [*old.meta.get("added", []), {
            "clips": len(clips), "frames": int(sum(c.lrot.shape[0] for c in clips)),
            "time_s": round(time.perf_counter() - t0, 3)}]
        write_parts(index, parts, meta)
        del old, parts  # the old memory map, before the new file is mapped
        db = cls.load(index, verify=False)  # just written (see build_file)
        db.skipped = skipped
        return db

    # ---- persistence -----------------------------------------------------------------------
    def save(self, path: str | os.PathLike[str]) -> None:
        """Write the index file atomically (see :mod:`dmg.index.fileformat`), with the
        unfiltered kd-tree, so that a load maps the tree instead of building it."""
        meta = dict(self.meta)
        meta["skeleton"] = {**meta["skeleton"], "end_sites": self.skeleton.end_sites}
        tree = write_parts(path, {name: [getattr(self, name)] for name in STORE_ARRAYS}, meta)
        if self._knn.kd_order is None:  # as if prepared: a filtered tree needs no new order
            self._knn.kd_order = tree["kd_order"]

    @classmethod
    def load(
        cls, path: str | os.PathLike[str], *, mmap: bool = True, verify: bool = True
    ) -> Database:
        """Open an index file written by :meth:`save` (memory-mapped, read-only, by default).

        The file verifies itself: header checksum and structural invariants always, each
        array's CRC-32 with ``verify`` (default; 0.03 s for the 290 MB dataset-2 index).
        Anything wrong raises :class:`DatabaseError` naming the file and the problem.
        """
        arrays, meta = read_index(path, cls._ARRAYS, mmap=mmap, verify=verify,
                                  writable=TREE_ARRAYS)
        problem = check_store(arrays, meta)
        if not problem and all(k in arrays for k in TREE_ARRAYS):
            problem = tree_problem(arrays, int(arrays["features"].shape[0]))
        if problem:
            raise DatabaseError(f"{path}: corrupt index ({problem})")
        try:
            db = cls(arrays, meta)
        except (KeyError, TypeError, ValueError, IndexError) as e:
            raise DatabaseError(f"{path}: corrupt index ({type(e).__name__}: {e})") from None
        _trim_heap()
        return db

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
        cached = cached_index_path(key, cache_dir)
        if cached.is_file():
            try:
                db = cls.load(cached)
                if db.meta.get("source_key") == key:
                    log.info("loaded cached index %s", cached)
                    return db
            except DatabaseError as e:
                log.warning("rebuilding: %s", e)
        return cls.build_file(cached, paths, progress=progress)


def write_parts(
    path: str | os.PathLike[str], parts: Mapping[str, Sequence[NDArray[Any]]],
    meta: Mapping[str, Any],
) -> dict[str, NDArray[Any]]:
    """Write a store given as array parts (:func:`dmg.index.build.assemble_parts`) as an
    index file, atomically, with the unfiltered kd-tree over its features
    (:func:`dmg.index.knn.tree_arrays`: the one step that holds all frames' features).
    Returns the tree's arrays."""
    with ThreadPoolExecutor(max_workers=1) as pool:
        tree_job = pool.submit(tree_arrays, np.concatenate(parts["features"]))
        # The store is checksummed and written meanwhile: zlib, file writes, BLAS and
        # scipy's tree build all release the GIL, so the two run on two cores.
        write_index(path, {k: parts[k] for k in STORE_ARRAYS}, {**meta, "kd_tree": tree_meta()},
                    tail=tree_job.result, tail_names=("kd_order", *TREE_ARRAYS))
        return tree_job.result()


def _build_parts(
    paths: Iterable[str | os.PathLike[str]],
    progress: bool,
    workers: int | None,
    role_overrides: dict[str, str] | None,
) -> tuple[dict[str, list[NDArray[Any]]], dict[str, Any], list[_build.Skipped]]:
    """The store of the files under ``paths`` as array parts, its meta, and the skipped
    files (see :meth:`Database.build`)."""
    paths = list(paths)
    with _build.worker_pool(workers) as pool:  # ready by the time the files are found
        files = find_sources(paths)
        if not files:
            raise DatabaseError(f"no .bvh or .amc files under {', '.join(map(str, paths))}")
        with ThreadPoolExecutor(max_workers=1) as keying:
            # Reading the files' heads and tails waits on the OS, not the GIL: meanwhile.
            key_job = keying.submit(source_key, files)
            clips, skipped = _build.ingest(
                files, progress=progress, workers=workers, role_overrides=role_overrides,
                pool=pool)
            key = key_job.result()
    if not clips:
        listed = "; ".join(s.problem for s in skipped[:MAX_SKIPPED_LISTED])
        more = len(skipped) - MAX_SKIPPED_LISTED
        raise DatabaseError(
            f"no usable motion file among {len(files)}: {listed}"
            + (f"; and {more} more" if more > 0 else "")
        )
    # Clips of several rigs: all onto one (dmg.index.rigs).
    clips, off_rig, rig_meta = unify(clips, role_overrides)
    skipped = [*skipped, *off_rig]
    if not clips:
        raise DatabaseError("no usable motion file: " + "; ".join(
            s.problem for s in skipped[:MAX_SKIPPED_LISTED]))
    for s in skipped:
        log.warning("skipped %s", s.problem)
    parts, meta = _build.assemble_parts(clips, role_overrides)
    meta.update(rig_meta)
    meta["skipped_sources"] = [{"source": s.source, "problem": s.problem} for s in skipped]
    meta["source_key"] = key
    meta["source_paths"] = [str(Path(p).resolve()) for p in paths]
    return parts, meta, skipped


def _trim_heap() -> None:
    """Give the heap's free memory back to the OS (glibc ``malloc_trim``): the load-time
    checks' temporaries of a big index otherwise stay resident in every server worker
    (glibc raises its mmap threshold after large frees, so they come from the heap)."""
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL(None).malloc_trim(0)
