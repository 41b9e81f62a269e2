"""What one pair's synthesis reports: a typed record, the same locally, in JSON and on the wire
(``dmg.v1.PairDiagnostics``)."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True)
class PairDiagnostics:
    """Per-pair diagnostics of :func:`dmg.synthesis.synthesize`.

    Counts are integers; ``_m`` metres, ``_ms`` milliseconds, ``_cm_s`` cm/s. ``frames`` is the
    pair's span on the output timeline, key to key, both keys counted (``round(gap * fps) + 1``);
    ``path_frames`` the database frames along the chosen path before the time warp.
    """

    pair_index: int
    connected: bool
    iterations: int
    out_tree_nodes: int
    in_tree_nodes: int
    connections_found: int
    path_cost: float  # NaN when not connected
    path_frames: int
    frames: int
    time_warp: float  # path frames / output frames (1 = recorded speed)
    foot_skate_cm_s: float
    key_error_m: float
    search_ms: float
    ms: float
    blend_distance_m: float = math.nan
    clips_used: tuple[str, ...] = field(default_factory=tuple)
    # Why the search ended (dmg.synthesis.search.STOP_*): "connected", "max_iterations",
    # "node_limit" (the per-call node cap, from the memory budget, ended it: best effort) or
    # "cancelled".
    stop_reason: str = ""
    # The wall-clock budget the pair's search had, ms (options.budget_ms, or sized to the gap;
    # 0 in records made without one).
    budget_ms: float = 0.0
    # Why the pair is best effort or plays off its recorded speed, in words (what was
    # impossible: keys farther apart than the database's fastest motion, a label filter that
    # leaves no such motion, a budget too small); empty for a pair connected at 0.8-1.25x.
    reason: str = ""
    # Snaps (dmg.motion.snaps): frames where some joint accelerates beyond 1.5x the 99.9th
    # percentile of that joint over the database's clips of the labels the path used. Counted
    # on the frames whose acceleration this pair settles: from its first key (measured with
    # the previous pair's frames) to the frame before its last key, so the counts of all
    # pairs add up to the whole output's. snap_at: those frames on the output timeline;
    # snap_joint / snap_ratio: the joint and acceleration / threshold of the worst one.
    snap_frames: int = 0
    snap_joint: str = ""
    snap_ratio: float = 0.0
    snap_at: tuple[int, ...] = field(default_factory=tuple)
    # Taken from a server's pair cache (dmg_server), not computed by this call: the frames are
    # bit-identical to a computed pair's, the other fields those of the call that computed it.
    cached: bool = False

    @property
    def best_effort(self) -> bool:
        """The pair could not be connected within the budget: its frames are a fallback."""
        return not self.connected

    @property
    def warp_flag(self) -> str:
        """``""`` when the pair plays at 0.8-1.25x its recorded speed, else ``"slow 0.52x"``
        (path shorter than the gap, stretched) or ``"fast 1.60x"``."""
        return warp_flag(self.time_warp)

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready: every field plus ``best_effort`` and ``warp_flag``; ``clips_used`` and
        ``snap_at`` as lists."""
        d = dataclasses.asdict(self)
        d["clips_used"] = list(self.clips_used)
        d["snap_at"] = list(self.snap_at)
        d["best_effort"] = self.best_effort
        d["warp_flag"] = self.warp_flag
        return d


WARP_RANGE = (0.8, 1.25)  # time warps played at natural speed (recorded speed x 0.8-1.25)


def warp_flag(time_warp: float) -> str:
    """See :attr:`PairDiagnostics.warp_flag`."""
    if not math.isfinite(time_warp) or WARP_RANGE[0] <= time_warp <= WARP_RANGE[1]:
        return ""
    return f"{'slow' if time_warp < WARP_RANGE[0] else 'fast'} {time_warp:.2f}x"
