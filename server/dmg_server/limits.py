"""Resource bounds of the server, per call and per server, and the admission that applies them.

:class:`Limits` holds every bound (``dmg-server`` flags set them; README "Limits" and the proto
comments document them). :class:`Admission` tracks the admitted calls (:class:`Call`):

- at most ``max_concurrent`` synthesis calls at once, at most ``max_per_peer`` of them from
  one peer (a gRPC peer is one client connection, ``context.peer()``), at most ``max_heavy``
  of them with a search budget over ``heavy_budget``, so one client or a few maximum-option
  calls cannot take every slot; beyond, RESOURCE_EXHAUSTED;
- a call whose client has not taken the message the server handed to gRPC for ``stall_s``
  is *stalled*: it gives its slot (and its worker) to a call that needs one, ending with
  RESOURCE_EXHAUSTED; with nobody waiting it may stay stalled up to ``idle_timeout_s``, then
  it ends with DEADLINE_EXCEEDED;
- a call running longer than ``max_call_s`` ends with DEADLINE_EXCEEDED, whatever the
  client's deadline.

:meth:`Admission.tick`, run every few milliseconds by the server's watchdog thread, applies
the time limits. Ending a call from the watchdog cancels its job and the gRPC call itself
(with the status code and message), so it works while the stream is blocked in a send.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import grpc

if TYPE_CHECKING:
    from dmg_server.workers import Job

log = logging.getLogger(__name__)

DEFAULT_COST = 16 * 4 * 12  # k * b * max_iterations of the default options


@dataclass(frozen=True)
class Limits:
    """Every bound the server applies. Times in seconds, sizes in MiB."""

    max_concurrent: int = 0
    """Synthesis calls admitted at once; 0: twice the workers."""
    max_per_peer: int = 0
    """Of those, calls from one peer (client connection); 0: all but one of
    ``max_concurrent``, so one connection never takes every slot."""
    max_heavy: int = 0
    """Calls at once whose search budget exceeds ``heavy_budget``; 0: half the workers."""
    heavy_budget: int = 64 * DEFAULT_COST
    """Search budget (pairs x k x b x max_iterations) above which a call is heavy."""
    max_call_s: float = 300.0
    """Longest a call may run, queueing included; then DEADLINE_EXCEEDED."""
    idle_timeout_s: float = 30.0
    """Longest the client may leave a response message untaken; then DEADLINE_EXCEEDED."""
    stall_s: float = 1.0
    """A call whose client left a message untaken this long yields its slot to waiting
    calls (it ends with RESOURCE_EXHAUSTED)."""
    max_frames: int = 36_000
    """Frames one call may synthesize: its span (last key time - first) x the database fps."""
    max_call_mb: float = 1024.0
    """Memory one call may take: refused up front by an estimate from its frames, and its
    worker is killed (RESOURCE_EXHAUSTED) if its private memory grows by more."""
    kill_after_s: float = 2.0
    """A cancelled job still running this long after its cancel gets its worker killed."""

    def resolved(self, workers: int) -> Limits:
        """These limits with the 0 ("derived") entries filled in for ``workers`` workers."""
        mc = max(1, int(self.max_concurrent))
        return Limits(
            max_concurrent=mc,
            max_per_peer=int(self.max_per_peer) or max(1, mc - 1),
            max_heavy=int(self.max_heavy) or max(1, workers // 2),
            heavy_budget=self.heavy_budget,
            max_call_s=self.max_call_s,
            idle_timeout_s=self.idle_timeout_s,
            stall_s=self.stall_s,
            max_frames=self.max_frames,
            max_call_mb=self.max_call_mb,
            kill_after_s=self.kill_after_s,
        )


class Refused(Exception):  # noqa: N818 - a refusal, not an error of the server
    """Admission said no: end the call with ``code`` and ``message``."""

    def __init__(self, code: grpc.StatusCode, message: str) -> None:
        super().__init__(message)
        self.code = code
        self.message = message


@dataclass(eq=False)
class Call:
    """One admitted synthesis call."""

    peer: str
    end_rpc: Callable[[grpc.StatusCode, str], None]
    """Ends the gRPC call with a status, from any thread (the stream may be blocked)."""
    started: float = field(default_factory=time.monotonic)
    heavy: bool = False
    waiting_since: float | None = None
    """Set while a response message is with gRPC and the client has not taken it."""
    ended: tuple[grpc.StatusCode, str] | None = None
    """Set when the server ended the call (limits): the stream aborts with it."""
    job: Job | None = None
    released: bool = False

    def stalled_for(self, now: float) -> float:
        return 0.0 if self.waiting_since is None else now - self.waiting_since


class Admission:
    """The admitted calls and the limits that apply to them (thread-safe)."""

    def __init__(self, limits: Limits) -> None:
        self.limits = limits
        self._lock = threading.RLock()
        self._calls: list[Call] = []
        self.draining = False
        self.rejected = 0
        self.ended: dict[str, int] = {}  # calls the server ended, by reason

    # ---- admission -------------------------------------------------------------------------
    def admit(self, peer: str, end_rpc: Callable[[grpc.StatusCode, str], None]) -> Call:
        """A new call from ``peer``, or :class:`Refused`. A stalled call makes room."""
        lim = self.limits
        now = time.monotonic()
        with self._lock:
            if self.draining:
                raise Refused(grpc.StatusCode.UNAVAILABLE, "the server is shutting down")
            mine = [c for c in self._calls if c.peer == peer]
            if len(mine) >= lim.max_per_peer and not self._evict(mine, now):
                self.rejected += 1
                raise Refused(
                    grpc.StatusCode.RESOURCE_EXHAUSTED,
                    f"this connection already has {len(mine)} synthesis calls in flight, the "
                    f"most the server admits per client; retry later",
                )
            if len(self._calls) >= lim.max_concurrent and not self._evict(self._calls, now):
                self.rejected += 1
                raise Refused(
                    grpc.StatusCode.RESOURCE_EXHAUSTED,
                    f"the server runs at most {lim.max_concurrent} synthesis calls at once; "
                    "retry later",
                )
            call = Call(peer=peer, end_rpc=end_rpc)
            self._calls.append(call)
            return call

    def classify(self, call: Call, budget: int) -> None:
        """Mark ``call`` heavy if its search budget exceeds the limit; :class:`Refused` when
        the heavy calls already take their share."""
        lim = self.limits
        if budget <= lim.heavy_budget:
            return
        with self._lock:
            heavy = sum(c.heavy for c in self._calls)
            if heavy >= lim.max_heavy:
                self.rejected += 1
                raise Refused(
                    grpc.StatusCode.RESOURCE_EXHAUSTED,
                    f"the server runs at most {lim.max_heavy} calls with a search budget over "
                    f"{lim.heavy_budget} (pairs x k x b x max_iterations) at once, and this one "
                    f"has {budget}; retry later or use smaller options",
                )
            call.heavy = True

    def release(self, call: Call) -> None:
        """The call no longer holds a slot (idempotent)."""
        with self._lock:
            if not call.released:
                call.released = True
                self._calls.remove(call)

    def in_flight(self) -> int:
        with self._lock:
            return len(self._calls)

    def _evict(self, candidates: list[Call], now: float) -> bool:
        # The longest-stalled candidate gives up its slot to the caller; True if one did.
        stalled = [c for c in candidates if c.stalled_for(now) >= self.limits.stall_s]
        if not stalled:
            return False
        victim = max(stalled, key=lambda c: c.stalled_for(now))
        self.end(victim, grpc.StatusCode.RESOURCE_EXHAUSTED,
                 f"the client took no message for {self.limits.stall_s:g} s while other calls "
                 "waited; its slot went to them", "stalled")
        return True

    # ---- ending calls ------------------------------------------------------------------------
    def end(self, call: Call, code: grpc.StatusCode, message: str, reason: str) -> None:
        """End ``call`` from the server side: release its slot, stop its job, end the RPC."""
        with self._lock:
            if call.ended is not None:
                return
            call.ended = (code, message)
            self.ended[reason] = self.ended.get(reason, 0) + 1
            self.release(call)
        log.info("ending a call from %s (%s): %s", call.peer, reason, message)
        if call.job is not None:
            call.job.cancel()
        call.end_rpc(code, message)

    def tick(self, workers_wanted: bool) -> None:
        """Apply the time limits once; ``workers_wanted``: some call waits for a worker."""
        lim = self.limits
        now = time.monotonic()
        with self._lock:
            calls = list(self._calls)
        for c in calls:
            stalled = c.stalled_for(now)
            if now - c.started > lim.max_call_s:
                self.end(c, grpc.StatusCode.DEADLINE_EXCEEDED,
                         f"the call ran past the server's limit of {lim.max_call_s:g} s",
                         "max_call_s")
            elif stalled > lim.idle_timeout_s:
                self.end(c, grpc.StatusCode.DEADLINE_EXCEEDED,
                         f"the client took no message for {lim.idle_timeout_s:g} s "
                         "(the server's idle limit)", "idle")
            elif (workers_wanted and stalled >= lim.stall_s and c.job is not None
                  and not c.job.done.is_set()):
                # It holds a paused worker that a waiting call could use.
                self.end(c, grpc.StatusCode.RESOURCE_EXHAUSTED,
                         f"the client took no message for {lim.stall_s:g} s while other "
                         "calls waited; its worker went to them", "stalled")
                workers_wanted = False  # one at a time: the freed worker may be enough
