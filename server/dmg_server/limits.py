"""Resource bounds of the server, per call and per server, and the admission that applies them.

:class:`Limits` holds every bound (``dmg-server`` flags set them; README "Limits" and the proto
comments document them). :class:`Admission` tracks the admitted calls (:class:`Call`):

- at most ``max_concurrent`` synthesis calls at once, at most ``max_per_peer`` of them from
  one peer (a gRPC peer is one client connection, ``context.peer()``), at most ``max_heavy``
  of them with a search budget over ``heavy_budget``, so one client or a few maximum-option
  calls cannot take every slot; beyond, RESOURCE_EXHAUSTED;
- express calls (cheap Synthesize calls, ``express_budget`` / ``express_frames``) may also
  take one of ``max_express`` extra slots, and run on reserved express workers, so hostile
  or long calls filling ``max_concurrent`` never refuse or delay them;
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
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import grpc

if TYPE_CHECKING:
    from dmg_server.workers import Job

log = logging.getLogger(__name__)

DEFAULT_COST = 16 * 4 * 12  # k * b * max_iterations of the default options
LARGE_CALL_BYTES = 1 << 20  # a call that sent more: the server trims its heap after it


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
    express_workers: int = 1
    """Worker processes on top of ``--workers`` reserved for express calls (a Synthesize
    call within ``express_budget`` and ``express_frames``), so cheap calls never queue behind
    exports or maximum-option searches."""
    express_budget: int = 4 * DEFAULT_COST
    """Search budget (pairs x k x b x max_iterations) up to which a Synthesize call is
    express (4 pairs at the default options)."""
    express_frames: int = 900
    """Frames (key span x fps) up to which a Synthesize call is express (30 s at 30 fps)."""
    max_express: int = 0
    """Express calls admitted beyond ``max_concurrent`` when its slots are taken; 0: twice
    the express workers."""
    bulk_nice: int = 10
    """Nice increment of the regular workers, so the express workers and the gRPC process
    get the CPU first when the machine is busy (no effect on an idle machine)."""
    queue_wait_s: float = 2.0
    """Longest a call waits for a server slot (``max_concurrent`` or ``max_heavy``) before
    RESOURCE_EXHAUSTED; waiting calls get slots in arrival order. 0: refuse at once."""
    max_queued: int = 0
    """Calls waiting for a slot at once; beyond, refused at once. 0: four times
    ``max_concurrent``."""
    recycle_mb: float = 64.0
    """A worker whose private memory stays this far over its start-up level after a job is
    replaced by a fresh process, so memory comes back after large calls; 0: never."""

    def resolved(self, workers: int) -> Limits:
        """These limits with the 0 ("derived") entries filled in for ``workers`` workers."""
        mc = max(1, int(self.max_concurrent))
        ew = max(0, int(self.express_workers))
        return replace(
            self,
            max_concurrent=mc,
            max_per_peer=int(self.max_per_peer) or max(1, mc - 1),
            max_heavy=int(self.max_heavy) or max(1, workers // 2),
            express_workers=ew,
            max_express=int(self.max_express) or 2 * ew,
            max_queued=int(self.max_queued) or 4 * mc,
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
    """Holds one of the ``max_heavy`` slots."""
    wants_heavy: bool = False
    express: bool = False
    slot: str = ""
    """"regular" (``max_concurrent``) or "express" (``max_express``) once classified."""
    waiting_since: float | None = None
    """Set while a response message is with gRPC and the client has not taken it."""
    ended: tuple[grpc.StatusCode, str] | None = None
    """Set when the server ended the call (limits): the stream aborts with it."""
    job: Job | None = None
    released: bool = False
    bytes_out: int = 0
    """Bytes of response messages handed to gRPC (what the server buffered for it)."""

    def stalled_for(self, now: float) -> float:
        return 0.0 if self.waiting_since is None else now - self.waiting_since


class Admission:
    """The admitted calls and the limits that apply to them (thread-safe)."""

    def __init__(self, limits: Limits) -> None:
        self.limits = limits
        self._lock = threading.RLock()
        self._freed = threading.Condition(self._lock)  # notified when a slot is released
        self._queue: list[Call] = []  # calls waiting for a slot, oldest first
        self._calls: list[Call] = []
        self.draining = False
        self.rejected = 0
        self.ended: dict[str, int] = {}  # calls the server ended, by reason
        self.trim_wanted = False  # a large call ended: the watchdog gives memory back

    # ---- admission -------------------------------------------------------------------------
    def admit(self, peer: str, end_rpc: Callable[[grpc.StatusCode, str], None]) -> Call:
        """A new call from ``peer``, or :class:`Refused` (per-connection limit; a stalled call
        of the same connection makes room). Its server slot is taken by :meth:`classify`."""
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
            call = Call(peer=peer, end_rpc=end_rpc)
            self._calls.append(call)
            return call

    def classify(
        self, call: Call, budget: int, express: bool = False,
        is_active: Callable[[], bool] = lambda: True,
    ) -> None:
        """Give ``call`` its slot, knowing its search budget and whether it is express, or
        :class:`Refused`: heavy calls (budget over ``heavy_budget``) take at most
        ``max_heavy`` slots; any call takes one of ``max_concurrent`` (a stalled call makes
        room), and an express call, when those are taken, one of ``max_express``. Without a
        slot the call waits up to ``queue_wait_s`` (in arrival order, at most ``max_queued``
        calls; while ``is_active()``), then is refused."""
        lim = self.limits
        deadline = time.monotonic() + lim.queue_wait_s
        call.express = express
        heavy = call.wants_heavy = budget > lim.heavy_budget
        with self._lock:
            queued = False
            try:
                while True:
                    refusal = self._take_slot(call, heavy, budget, first=not self._ahead(call))
                    if refusal is None:
                        return
                    now = time.monotonic()
                    if (now >= deadline or call.ended is not None or not is_active()
                            or (not queued and len(self._queue) >= lim.max_queued)):
                        self.rejected += 1
                        raise Refused(grpc.StatusCode.RESOURCE_EXHAUSTED, refusal)
                    if not queued:
                        queued = True
                        self._queue.append(call)
                    self._freed.wait(min(0.05, deadline - now))
            finally:
                if queued:
                    self._queue.remove(call)
                    self._freed.notify_all()

    def _ahead(self, call: Call) -> bool:
        # Under the lock: an older call waits for a regular slot (`call` does not jump it);
        # heavy calls waiting for a heavy slot hold nobody up.
        ahead = self._queue[: self._queue.index(call)] if call in self._queue else self._queue
        heavy_full = sum(c.heavy for c in self._calls) >= self.limits.max_heavy
        return any(not (c.wants_heavy and heavy_full) for c in ahead)

    def _take_slot(self, call: Call, heavy: bool, budget: int, first: bool) -> str | None:
        # Under the lock: the slot for `call`, or why there is none.
        lim = self.limits
        now = time.monotonic()
        if heavy and sum(c.heavy for c in self._calls) >= lim.max_heavy:
            return (f"the server runs at most {lim.max_heavy} calls with a search budget "
                    f"over {lim.heavy_budget} (pairs x k x b x max_iterations) at once, "
                    f"and this one has {budget}; retry later or use smaller options")
        slotted = [c for c in self._calls if c.slot == "regular"]
        if first and len(slotted) < lim.max_concurrent:
            call.slot = "regular"
        elif (call.express
              and sum(c.slot == "express" for c in self._calls) < lim.max_express):
            call.slot = "express"  # no need to end a stalled call for a cheap one
        elif first and self._evict(slotted, now):
            call.slot = "regular"
        else:
            return (f"the server runs at most {lim.max_concurrent} synthesis calls at once; "
                    "retry later")
        call.heavy = heavy
        return None

    def release(self, call: Call) -> None:
        """The call no longer holds a slot (idempotent)."""
        with self._lock:
            if not call.released:
                call.released = True
                self._calls.remove(call)
                if call.bytes_out > LARGE_CALL_BYTES:
                    self.trim_wanted = True
                self._freed.notify_all()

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
