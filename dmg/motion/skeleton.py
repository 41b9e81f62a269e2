"""Skeleton topology and the in-memory motion clip.

Conventions (everywhere inside ``dmg``): metres, Y-up, right-handed, seconds, quaternions
w-first. Readers convert to these at the edge and record what the source used in
:class:`SourceUnits` so writers can convert back.

A skeleton's joints are in topological order (``parents[j] < j``, ``-1`` for joint 0). The
*motion root* (``Skeleton.root``) is the joint whose translation is animated: joint 0 for
most files, but e.g. the Bandai BVH files have a static ``joint_Root`` above an animated
``Hips``. Joints above the motion root are static; every other joint's translation is its
rest offset.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

from dmg.motion import rotations as rot


@dataclass(frozen=True)
class SourceUnits:
    """What the source file used, so writers can convert back.

    ``metres_per_unit``: source length unit in metres (BVH in cm: 0.01; CMU ASF: 0.0254/0.45).
    ``angles``: ``"deg"`` or ``"rad"``. ``up``: ``"Y"`` or ``"Z"`` (the source's up axis).
    """

    metres_per_unit: float = 1.0
    angles: str = "deg"
    up: str = "Y"
    format: str = ""


@dataclass(frozen=True, eq=False)
class Skeleton:
    """Joint names, parents and rest offsets.

    names: ``J`` joint names. parents: ``(J,) int32``, ``parents[j] < j``, ``-1`` for joint 0.
    offsets: ``(J, 3) float64`` metres, each joint's rest translation in its parent's frame.
    root: index of the motion root (the joint with animated translation).
    end_sites: ``(J, 3) float64`` metres, the BVH ``End Site`` offset of each joint, NaN where
    the joint has none (kept so written files look like the source).
    rotation_orders: per-joint Euler order used by the source (e.g. ``"zxy"``), for writers.
    """

    names: tuple[str, ...]
    parents: NDArray[np.int32]
    offsets: NDArray[np.float64]
    root: int = 0
    end_sites: NDArray[np.float64] | None = None
    rotation_orders: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        parents = np.asarray(self.parents, dtype=np.int32)
        offsets = np.asarray(self.offsets, dtype=np.float64)
        n = len(self.names)
        if parents.shape != (n,):
            raise ValueError(f"parents must have shape ({n},), got {parents.shape}")
        if offsets.shape != (n, 3):
            raise ValueError(f"offsets must have shape ({n}, 3), got {offsets.shape}")
        if (
            n == 0
            or parents[0] != -1
            or np.any(parents[1:] >= np.arange(1, n))
            or np.any(parents[1:] < 0)
        ):
            raise ValueError("joints must be in topological order with a single root at 0")
        if not np.all(np.isfinite(offsets)):
            raise ValueError("offsets contain NaN or Inf")
        if not 0 <= self.root < n:
            raise ValueError(f"root index {self.root} out of range for {n} joints")
        object.__setattr__(self, "parents", parents)
        object.__setattr__(self, "offsets", offsets)
        if self.end_sites is None:
            object.__setattr__(self, "end_sites", np.full((n, 3), np.nan))
        else:
            object.__setattr__(self, "end_sites", np.asarray(self.end_sites, dtype=np.float64))

    @property
    def num_joints(self) -> int:
        return len(self.names)

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"no joint named {name!r}; joints: {', '.join(self.names)}") from None

    def children(self, j: int) -> list[int]:
        return [int(c) for c in np.flatnonzero(self.parents == j)]

    def topology_key(self) -> tuple[tuple[str, ...], tuple[int, ...]]:
        """Identifies the joint topology (names and parents), independent of bone lengths."""
        return self.names, tuple(int(p) for p in self.parents)

    def with_offsets(self, offsets: NDArray[np.float64]) -> Skeleton:
        return replace(self, offsets=np.asarray(offsets, dtype=np.float64))

    def rest_global_positions(self) -> NDArray[np.float64]:
        """``(J, 3)`` metres: joint positions in the rest pose (identity rotations)."""
        _, gpos = rot.fk(rot.identity((self.num_joints,)), self.offsets, self.parents)
        return gpos

    def local_positions(self, root_positions: NDArray[np.floating]) -> NDArray[np.float64]:
        """``(..., J, 3)`` metres: the rest offsets with ``root_positions (..., 3)`` written
        in as the root's translation (the one place a pose's local positions are made)."""
        root = np.asarray(root_positions, dtype=np.float64)
        if root.shape[-1:] != (3,):
            raise ValueError(f"root_positions must have shape (..., 3), got {root.shape}")
        lpos = np.broadcast_to(self.offsets, (*root.shape[:-1], self.num_joints, 3)).copy()
        lpos[..., self.root, :] = root
        return lpos


@dataclass(eq=False)
class Motion:
    """One clip: a skeleton and per-frame arrays.

    local_rotations: ``(F, J, 4)`` float, w-first, each joint relative to its parent.
    root_positions: ``(F, 3)`` float metres, translation of ``skeleton.root`` in its parent's
    frame (equal to the world position when the root has no parent or static identity parents).
    fps: frames per second. name: clip name (file stem). labels: e.g. ``{"content": "walk"}``.
    source: the file it was read from ('' if synthesized). units: what the source used.
    """

    skeleton: Skeleton
    local_rotations: NDArray[np.floating]
    root_positions: NDArray[np.floating]
    fps: float
    name: str = ""
    labels: dict[str, str] = field(default_factory=dict)
    source: str = ""
    units: SourceUnits = field(default_factory=SourceUnits)

    def __post_init__(self) -> None:
        j = self.skeleton.num_joints
        lrot = np.asarray(self.local_rotations)
        rpos = np.asarray(self.root_positions)
        if lrot.ndim != 3 or lrot.shape[1:] != (j, 4):
            raise ValueError(f"local_rotations must have shape (F, {j}, 4), got {lrot.shape}")
        if rpos.shape != (lrot.shape[0], 3):
            raise ValueError(
                f"root_positions must have shape ({lrot.shape[0]}, 3), got {rpos.shape}"
            )
        if not (np.isfinite(self.fps) and self.fps > 0):
            raise ValueError(f"fps must be a positive number, got {self.fps}")
        self.local_rotations = lrot
        self.root_positions = rpos

    @property
    def num_frames(self) -> int:
        return int(self.local_rotations.shape[0])

    @property
    def duration_s(self) -> float:
        """Duration in seconds from the first to the last frame."""
        return max(self.num_frames - 1, 0) / self.fps

    def local_positions(self) -> NDArray[np.floating]:
        """``(F, J, 3)`` metres: rest offsets with the root translation written in."""
        return self.skeleton.local_positions(self.root_positions)

    def fk(self) -> tuple[NDArray[np.floating], NDArray[np.floating]]:
        """Global rotations ``(F, J, 4)`` and global positions ``(F, J, 3)`` metres."""
        return rot.fk(self.local_rotations, self.local_positions(), self.skeleton.parents)

    def global_positions(self) -> NDArray[np.floating]:
        return self.fk()[1]

    def slice(self, start: int, stop: int) -> Motion:
        return replace(
            self,
            local_rotations=self.local_rotations[start:stop],
            root_positions=self.root_positions[start:stop],
        )
