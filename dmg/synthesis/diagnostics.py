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
    # Taken from a server's pair cache (dmg_server), not computed by this call: the frames are
    # bit-identical to a computed pair's, the other fields those of the call that computed it.
    cached: bool = False

    @property
    def best_effort(self) -> bool:
        """The pair could not be connected within the budget: its frames are a fallback."""
        return not self.connected

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready: every field plus ``best_effort``; ``clips_used`` as a list."""
        d = dataclasses.asdict(self)
        d["clips_used"] = list(self.clips_used)
        d["best_effort"] = self.best_effort
        return d
