"""k nearest database frames in feature space: a kd-tree over the PCA basis of the features,
one tree per label filter, with frame masks (frames left in the clip, caller's mask) applied
by over-fetching.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import scipy
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from dmg.index import labels as lab
from dmg.index.store import ClipStore, all_finite
from dmg.motion.features import FEATURE_DIM

# Leaves of 64: the search's queries (104 neighbours, eps 0.2) took 0.230 ms at 64 against
# 0.255 at 32 on dataset 2 and 0.83 against 0.92 ms at 10 M frames, where half the nodes are
# also 36 MiB less per server worker (scipy copies the node buffer). Below 32, 15-d queries
# spend their time walking nodes (124 µs at 8 vs 88 µs at 32, k=64, dataset 2).
LEAF_SIZE = 64
# Frames sampled to fit the PCA basis (every n-th frame so that about this many remain).
PCA_SAMPLE = 50000

_Tree = tuple[cKDTree, NDArray[np.int64] | None]


def pca_basis(
    features: NDArray[np.floating],
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``(mean (15,), eigenvectors (15, 15))`` float64 of features ``(F, 15)``, strongest
    direction first, fitted on every n-th frame (about :data:`PCA_SAMPLE` of them). Fitted
    at load, never stored: an index extended by ``dmg index add`` gets the basis a build of
    all its clips would."""
    sample = np.asarray(features[:: max(1, features.shape[0] // PCA_SAMPLE)], np.float64)
    mean = sample.mean(axis=0)
    if sample.shape[0] > 1 and np.all(np.isfinite(sample)):
        _, vecs = np.linalg.eigh(np.cov((sample - mean).T))
        vecs = vecs[:, ::-1].copy()
    else:  # one frame (no covariance): the identity basis
        vecs = np.eye(sample.shape[1])
    return mean, vecs


def leaf_ordered_tree(pts: NDArray[np.float64]) -> tuple[cKDTree, NDArray[np.int64]]:
    """A kd-tree over ``pts (N, D)`` whose points are stored in its own leaf order, and that
    order (tree point i is ``pts[order[i]]``; see :meth:`FeatureIndex.tree`).

    One build: the tree's nodes address its points only through ``indices``, so the same
    nodes over the points permuted into leaf order, with ``indices`` the identity, are a
    valid tree of those points (building a second tree over them cost as much again)."""
    first = cKDTree(pts, leafsize=LEAF_SIZE, balanced_tree=False)
    order = first.indices.astype(np.int64)
    state = list(first.__getstate__())
    state[1] = np.ascontiguousarray(np.asarray(pts, np.float64)[order])  # data
    state[7] = np.arange(order.size, dtype=np.intp)  # indices
    tree = cKDTree.__new__(cKDTree)
    tree.__setstate__(tuple(state))
    return tree, order


# The unfiltered tree as stored in the index file, so that every server worker maps one
# copy instead of building its own (at 10 M frames a tree holds 1.2 GB of float64 points):
# the PCA basis, the points in leaf order (the tree's own data) and scipy's node buffer.
TREE_ARRAYS = ("kd_points", "kd_indices", "kd_nodes", "kd_bounds", "pca_mean", "pca_vecs")
# scipy's ckdtreenode: split_dim, children, split, start_idx, end_idx, less*, greater*,
# _less, _greater (pointers are rebuilt from _less/_greater when the tree is unpickled).
_NODE = np.dtype([("split_dim", "<i8"), ("children", "<i8"), ("split", "<f8"),
                  ("start_idx", "<i8"), ("end_idx", "<i8"), ("less", "<u8"),
                  ("greater", "<u8"), ("_less", "<i8"), ("_greater", "<i8")])


def tree_meta() -> dict[str, object]:
    """What a stored tree depends on beyond its arrays: it is used only when these match."""
    return {"scipy": scipy.__version__, "leafsize": LEAF_SIZE, "node_bytes": _NODE.itemsize}


def tree_arrays(features: NDArray[np.floating]) -> dict[str, NDArray[Any]]:
    """``kd_order`` and the :data:`TREE_ARRAYS` of the unfiltered tree over ``features
    (F, 15)``: what :meth:`FeatureIndex.tree` would build, to be stored in the index file.
    Peak memory about two float64 copies of the features (240 B a frame)."""
    mean, vecs = pca_basis(features)
    pts = np.empty((features.shape[0], vecs.shape[1]))
    # In blocks of 1k frames, into pts: the temporaries (128 KB) are reused from the heap,
    # where whole-array ones (40 MB each for dataset 2) were fresh pages, each faulted in
    # and zeroed (most of the projection's time in a build's new process). And a block's
    # 1024 x 15 x 15 multiply-adds stay under OpenBLAS's threshold for threading a product
    # (65536 x 4), so it runs on this thread alone: with blocks of 8k, OpenBLAS's second
    # thread spun between blocks on the core that the store's writer needs (a build's save
    # took 0.47 s against 0.37, the same run). The same bits.
    step = 1 << 10
    for a in range(0, features.shape[0], step):
        np.matmul(np.asarray(features[a : a + step], np.float64) - mean, vecs,
                  out=pts[a : a + step])
    # One tree, its arrays taken as stored (what leaf_ordered_tree makes, without building
    # the second tree object): the nodes address their points only through ``indices``, so
    # over the points in leaf order with the identity as indices they are the same tree.
    # The copy of the points that __getstate__ makes receives them in leaf order: no fresh
    # 120 B/frame array (a build's fresh pages were most of this step's time).
    state = cKDTree(pts, leafsize=LEAF_SIZE, balanced_tree=False).__getstate__()
    order = np.asarray(state[7], np.int64)
    points = np.asarray(state[1], np.float64)
    np.take(pts, order, axis=0, out=points, mode="clip")  # (mode="raise" buffers)
    del pts
    return {
        "kd_order": order,
        "kd_points": points,
        "kd_indices": np.arange(order.size, dtype=np.int64),
        "kd_nodes": np.asarray(state[0]).view(np.uint8),
        "kd_bounds": np.stack([np.asarray(state[5]), np.asarray(state[6])]),  # maxes, mins
        "pca_mean": mean,
        "pca_vecs": vecs,
    }


def tree_problem(arrays: Mapping[str, NDArray[Any]], num_frames: int) -> str:
    """Why stored tree arrays cannot be used (wrong shapes, node indices out of range, a
    child before its parent), or ``""``. Checked at load: scipy follows the nodes without
    bounds checks, so a crafted file must not reach it."""
    F, D = num_frames, FEATURE_DIM
    want = {"kd_points": ((F, D), "f8"), "kd_indices": ((F,), "i8"), "kd_bounds": ((2, D), "f8"),
            "pca_mean": ((D,), "f8"), "pca_vecs": ((D, D), "f8")}
    for name, (shape, dt) in want.items():
        a = arrays[name]
        if tuple(a.shape) != shape or a.dtype != np.dtype(dt):
            return f"{name} is {a.dtype} {tuple(a.shape)}, expected {dt} {shape}"
    raw = arrays["kd_nodes"]
    if raw.dtype != np.uint8 or raw.ndim != 1 or raw.size == 0 or raw.size % _NODE.itemsize:
        return f"kd_nodes is not a whole number of {_NODE.itemsize}-byte nodes"
    nodes = np.asarray(raw).view(_NODE)
    n = nodes.size
    own = np.arange(n)
    inner = nodes["split_dim"] != -1
    if np.any((nodes["start_idx"] < 0) | (nodes["end_idx"] > F)
              | (nodes["start_idx"] > nodes["end_idx"])):
        return "kd_nodes index ranges outside the points"
    if np.any(inner & ((nodes["split_dim"] < 0) | (nodes["split_dim"] >= D))):
        return "kd_nodes split dimension out of range"
    for side in ("_less", "_greater"):
        c = nodes[side][inner]
        if np.any((c <= own[inner]) | (c >= n)):
            return f"kd_nodes {side[1:]} children out of order or range"
    kd = np.asarray(arrays["kd_indices"])
    if kd.min() < 0 or kd.max() >= F:
        return "kd_indices out of range"
    if not (all_finite(arrays["kd_points"]) and all_finite(arrays["pca_vecs"])):
        return "kd_points or pca_vecs are not finite"
    return ""


def _stored_tree(stored: Mapping[str, NDArray[Any]]) -> cKDTree:
    """The tree over the stored arrays, sharing their memory (no copy when they are
    writable copy-on-write maps, as :func:`dmg.index.fileformat.read_index` gives them)."""
    pts = stored["kd_points"]
    tree = cKDTree.__new__(cKDTree)
    tree.__setstate__((
        np.asarray(stored["kd_nodes"]).view("S1"), pts, pts.shape[0], pts.shape[1], LEAF_SIZE,
        np.array(stored["kd_bounds"][0]), np.array(stored["kd_bounds"][1]),
        stored["kd_indices"], None, None,
    ))
    return tree


class FeatureIndex:
    """The kNN index over a store's ``features``; trees are built on first use per filter.

    ``kd_order``: frames in the leaf order of the unfiltered kd-tree, saved with the index so
    a warm start builds one tree instead of two (computed on first use if not given).
    """

    def __init__(
        self,
        store: ClipStore,
        kd_order: NDArray[np.int64] | None = None,
        stored: Mapping[str, NDArray[Any]] | None = None,
    ) -> None:
        self.store = store
        self.kd_order = kd_order
        self._trees: dict[lab.FilterKey, _Tree] = {}
        self._pca: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None
        # The stored unfiltered tree (:data:`TREE_ARRAYS`), checked by the loader.
        self._stored = stored if stored is not None and kd_order is not None else None
        if self._stored is not None:
            self._pca = (np.asarray(self._stored["pca_mean"]),
                         np.asarray(self._stored["pca_vecs"]))

    def tree(self, labels: Mapping[str, Sequence[str]] | None) -> _Tree:
        """The tree of the frames matching ``labels`` and ``frames``, the database frame of
        each tree point (point i is frame ``frames[i]``)."""
        key = lab.filter_key(labels)
        hit = self._trees.get(key)
        if hit is None and key is None and self._stored is not None:
            assert self.kd_order is not None
            hit = (_stored_tree(self._stored), self.kd_order)
            self._trees[key] = hit
        if hit is None:
            store = self.store
            mask = store.label_mask(labels)
            ids = None if mask is None else np.flatnonzero(mask)
            data = store.features if ids is None else store.features[ids]
            if data.shape[0] == 0:
                raise KeyError(f"no frames match labels {labels}")
            # The tree lives in the PCA basis of the features: a rotation, so distances are
            # unchanged, but the splits follow the directions the poses actually vary along,
            # which prunes far better than the raw hand/foot/head axes.
            pts = self.to_pca(data)
            # Built over the points in a kd-tree's own leaf order: the same splits, but each
            # leaf's points lie side by side in memory, so a query scans contiguous rows
            # instead of gathering from all over 40 MB (35-45% faster at k=64). The order of
            # the unfiltered tree is saved in the index, so a warm start builds one tree.
            order = self.kd_order if ids is None else None
            if order is None or order.shape != (pts.shape[0],):
                tree, order = leaf_ordered_tree(pts)
                if ids is None:
                    self.kd_order = order
            else:
                tree = cKDTree(pts[order], leafsize=LEAF_SIZE, balanced_tree=False)
            hit = (tree, order if ids is None else ids[order])
            self._trees[key] = hit
        return hit

    def to_pca(self, x: NDArray[np.floating]) -> NDArray[np.float64]:
        """Features ``[..., 15]`` in the PCA basis (fitted once on a sample of the store)."""
        if self._pca is None:
            self._pca = pca_basis(self.store.features)
        mean, vecs = self._pca
        return (np.asarray(x, np.float64) - mean) @ vecs

    def query(
        self,
        query: NDArray[np.floating],
        k: int,
        *,
        labels: Mapping[str, Sequence[str]] | None = None,
        min_remaining: int = 0,
        allowed: NDArray[np.bool_] | None = None,
        eps: float = 0.0,
    ) -> tuple[NDArray[np.int64], NDArray[np.float32]]:
        """See :meth:`dmg.index.Database.knn`."""
        q = np.asarray(query, dtype=np.float32)
        if q.shape[-1:] != (FEATURE_DIM,):
            raise ValueError(f"query must have shape [..., {FEATURE_DIM}], got {q.shape}")
        if not np.all(np.isfinite(q)):
            raise ValueError("query contains NaN or Inf")
        if k < 1:
            raise ValueError(f"k must be at least 1, got {k}")
        num_frames = self.store.num_frames
        if allowed is not None:
            allowed = np.asarray(allowed)
            if allowed.shape != (num_frames,) or allowed.dtype != np.bool_:
                raise ValueError(
                    f"allowed must be a bool mask of shape ({num_frames},), "
                    f"got {allowed.dtype} {allowed.shape}"
                )
        tree, ids = self.tree(labels)
        n = tree.n
        batch = self.to_pca(q.reshape(-1, FEATURE_DIM))
        ok = None if min_remaining == 0 and allowed is None else FrameFilter(
            self.store, min_remaining, allowed)
        if ok is None:  # every frame qualifies: one query, no filtering
            fetch = min(n, k)
            d, i = tree.query(batch, k=fetch, eps=eps)
            d = d.reshape(-1, fetch)
            i = i.reshape(-1, fetch)
            frames = i if ids is None else ids[i]
            out_f = np.full((batch.shape[0], k), -1, dtype=np.int64)
            out_d = np.full((batch.shape[0], k), np.inf, dtype=np.float32)
            out_f[:, :fetch] = frames
            out_d[:, :fetch] = d
        else:
            out_f, out_d = filtered_query(tree, ids, batch, k, ok, eps)
        shape = q.shape[:-1] + (k,)
        return out_f.reshape(shape), out_d.reshape(shape)


class FrameFilter:
    """Which of some frames qualify: at least ``min_remaining`` frames after them in their
    clip (before them if negative; 0: any) and ``allowed`` ((F,) bool, or None: all).
    Evaluated on the frames a query returns, not kept as (F,) masks: at 10 M frames each
    min_remaining value's mask was 10 MB per worker, and ``allowed`` combined with it cost
    a 10 MB ``&`` per query."""

    def __init__(
        self, store: ClipStore, min_remaining: int, allowed: NDArray[np.bool_] | None
    ) -> None:
        self.store = store
        self.min_remaining = int(min_remaining)
        self.allowed = allowed

    def __call__(self, frames: NDArray[np.int64]) -> NDArray[np.bool_]:
        """``frames`` (any shape, valid db frames) -> bool of the same shape."""
        s, m = self.store, self.min_remaining
        if m > 0:
            ok = s.frames_left(frames) >= m
        elif m < 0:
            ok = frames - np.asarray(s.clip_starts)[np.asarray(s.clip_ids)[frames]] >= -m
        else:
            ok = np.ones(np.shape(frames), bool)
        if self.allowed is not None:
            ok &= self.allowed[frames]
        return ok


def filtered_query(
    tree: cKDTree,
    ids: NDArray[np.int64] | None,
    batch: NDArray[np.float64],
    k: int,
    ok: FrameFilter,
    eps: float = 0.0,
) -> tuple[NDArray[np.int64], NDArray[np.float32]]:
    """k nearest frames passing ``ok`` (approximate for ``eps`` > 0, see
    :meth:`dmg.index.Database.knn`): fetch a few more than k, and fetch again (4x deeper)
    for the rows whose neighbourhood was mostly excluded."""
    n = tree.n
    out_f = np.full((batch.shape[0], k), -1, dtype=np.int64)
    out_d = np.full((batch.shape[0], k), np.inf, dtype=np.float32)
    todo = np.arange(batch.shape[0])
    fetch = min(n, 2 * k + 8)
    while todo.size:
        d, i = tree.query(batch[todo], k=fetch, eps=eps)
        d = d.reshape(todo.size, fetch)
        i = i.reshape(todo.size, fetch)
        valid = i < n
        frames = np.where(valid, i, 0)
        if ids is not None:
            frames = ids[frames]
        valid &= ok(frames)
        enough = (valid.sum(axis=1) >= k) | (fetch >= n)
        for row in np.flatnonzero(enough):  # loops over query rows, not frames
            sel = np.flatnonzero(valid[row])[:k]
            out_f[todo[row], : sel.size] = frames[row, sel]
            out_d[todo[row], : sel.size] = d[row, sel]
        todo = todo[~enough]
        fetch = min(n, fetch * 4)
    return out_f, out_d
