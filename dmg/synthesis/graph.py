"""The dynamic motion graph of one keyframe pair: two trees of aligned motion segments.

Nodes are single frames (a database frame placed in the world by a rigid alignment); an edge
is the motion segment that leads to a node. ``T_out`` grows forward from key ``k_i``, ``T_in``
backward from ``k_i+1``. Nodes are appended in creation order, and a node's parent is always
older, so creation order *is* a topological order: the shortest path to every node is
settled the moment it is created (CLRS 24.2, DAG shortest paths) and the best path through a
connection is a constant-time sum.

Alignments map database coordinates to the world: ``p_world = R_y(theta) p_db + shift``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray


def _extended(cache: NDArray[Any], items: list[Any], tail: tuple[int, ...],
              dtype: type) -> NDArray[Any]:
    """``cache`` (rows for the first items of an append-only list) with the rows of the
    items added since stacked on: ``(len(items), *tail)``."""
    if cache.shape[0] >= len(items):
        return cache
    new: NDArray[Any] = np.asarray(items[cache.shape[0]:], dtype).reshape(-1, *tail)
    return new if cache.shape[0] == 0 else np.concatenate([cache, new])


@dataclass
class Tree:
    """Struct-of-lists store of one tree (the trees are small: hundreds of nodes).

    Per node: db ``frame`` (-1 for the key), alignment ``theta`` (rad) and ``shift`` (3,) m,
    ``time`` in frames from the tree's key (forward for T_out, backward for T_in), ``parent``
    (-1 for the key), ``cost`` of the best (only) path from the key, world feature ``points``
    (5, 3) m, and the edge ``seg_start``/``seg_stop`` (db frames, inclusive/exclusive) plus
    the db frame ``anchor`` that was matched to the parent's pose, and the world ``yaw`` (rad)
    the node's root heads to (the search steers the trees to meet heading the same way) and
    its ``root`` on the ground (x, z) m.
    """

    forward: bool
    frame: list[int] = field(default_factory=list)
    theta: list[float] = field(default_factory=list)
    shift: list[NDArray[np.float64]] = field(default_factory=list)
    time: list[int] = field(default_factory=list)
    parent: list[int] = field(default_factory=list)
    cost: list[float] = field(default_factory=list)
    points: list[NDArray[np.float64]] = field(default_factory=list)
    seg_start: list[int] = field(default_factory=list)
    seg_stop: list[int] = field(default_factory=list)
    anchor: list[int] = field(default_factory=list)
    expanded: list[bool] = field(default_factory=list)
    yaw: list[float] = field(default_factory=list)
    root: list[NDArray[np.float64]] = field(default_factory=list)
    _points_cache: NDArray[np.float64] = field(
        default_factory=lambda: np.zeros((0, 15)), repr=False
    )
    _time_cache: NDArray[np.int64] = field(
        default_factory=lambda: np.zeros(0, np.int64), repr=False
    )
    _yaw_cache: NDArray[np.float64] = field(
        default_factory=lambda: np.zeros(0), repr=False
    )
    _root_cache: NDArray[np.float64] = field(
        default_factory=lambda: np.zeros((0, 2)), repr=False
    )

    def __len__(self) -> int:
        return len(self.frame)

    def add(
        self,
        *,
        frame: int,
        theta: float,
        shift: NDArray[np.float64],
        time: int,
        parent: int,
        cost: float,
        points: NDArray[np.float64],
        seg_start: int = -1,
        seg_stop: int = -1,
        anchor: int = -1,
        yaw: float = 0.0,
        root: NDArray[np.float64] | None = None,
    ) -> int:
        self.frame.append(frame)
        self.theta.append(theta)
        self.shift.append(shift)
        self.time.append(time)
        self.parent.append(parent)
        self.cost.append(cost)
        self.points.append(points)
        self.seg_start.append(seg_start)
        self.seg_stop.append(seg_stop)
        self.anchor.append(anchor)
        self.expanded.append(False)
        self.yaw.append(yaw)
        self.root.append(np.zeros(2) if root is None else np.asarray(root, np.float64))
        return len(self.frame) - 1

    def points_array(
        self, nodes: list[int] | NDArray[np.int64] | None = None
    ) -> NDArray[np.float64]:
        """``(n, 15)`` world points of ``nodes`` (all by default). Nodes are append-only, so
        the whole array is kept and only new nodes are stacked (the search asks every
        iteration: restacking thousands of nodes each time was its largest cost)."""
        self._points_cache = _extended(self._points_cache, self.points, (15,), np.float64)
        cache = self._points_cache
        return cache if nodes is None else cache[np.asarray(nodes, np.int64)]

    def time_array(self) -> NDArray[np.int64]:
        """``(n,)`` node times (frames from the tree's key), kept like :meth:`points_array`."""
        self._time_cache = _extended(self._time_cache, self.time, (), np.int64)
        return self._time_cache

    def yaw_array(self) -> NDArray[np.float64]:
        """``(n,)`` node yaws (rad), kept like :meth:`points_array`."""
        self._yaw_cache = _extended(self._yaw_cache, self.yaw, (), np.float64)
        return self._yaw_cache

    def root_array(self) -> NDArray[np.float64]:
        """``(n, 2)`` node roots on the ground (x, z) m, kept like :meth:`points_array`."""
        self._root_cache = _extended(self._root_cache, self.root, (2,), np.float64)
        return self._root_cache

    def chain(self, node: int) -> list[int]:
        """Nodes from ``node`` back to the key (excluded), nearest first."""
        out = []
        while node > 0:
            out.append(node)
            node = self.parent[node]
        return out


@dataclass(frozen=True)
class Connection:
    """A blend from T_out's edge into T_in's edge.

    out_node/in_node: the edges (by their end node) that connect. out_frame/in_frame: db
    frames where the blend window starts in each segment. window: blend length in frames.
    time_out: frames from k_i to the window start on the out side; time_in: frames from the
    window start to k_i+1 on the in side. distance: mean world-space point distance (m) over
    the window. cost: full path cost (see :func:`path_cost`).
    """

    out_node: int
    in_node: int
    out_frame: int
    in_frame: int
    window: int
    time_out: int
    time_in: int
    distance: float
    cost: float

    @property
    def duration(self) -> int:
        """Frames of the whole path from k_i to k_i+1."""
        return self.time_out + self.time_in


def path_cost(
    out_cost: Any,
    in_cost: Any,
    blend_distance_m: Any,
    duration: Any,
    target: int,
    duration_weight: float,
) -> Any:
    """Transitions on both sides + the blend's distance + deviation from the requested gap.

    The duration term is relative (a 20% warp costs the same for short and long gaps) and in
    metres-equivalent via ``duration_weight``.
    """
    return (
        out_cost
        + in_cost
        + blend_distance_m
        + duration_weight * np.abs(duration - target) / max(target, 1)
    )
