"""The gRPC servicer (thin: conversions in :mod:`dmg.wire`, work in :mod:`dmg`) and a
server factory that tests, benchmarks and :mod:`dmg_server.main` share.

Request flow of ``Synthesize``: admission per connection (``max_per_peer``) ->
:func:`dmg.wire.parse_request` (wire checks, then :func:`dmg.synthesis.request.validate`) in
this process (bad requests never take a worker; their status carries a
``google.rpc.BadRequest`` naming the field) -> size checks and a server slot (``max_concurrent``,
``max_heavy``, or for a cheap call an express slot; else RESOURCE_EXHAUSTED,
:mod:`dmg_server.limits`) -> header sent at once -> the job
runs on a worker process (:mod:`dmg_server.workers`) whose serialized messages are forwarded as
they arrive -> summary.
``context.add_callback`` cancels the job when the call ends early (client cancel, deadline,
shutdown), so the worker stops within one search iteration.

Message size limits: 64 MiB for sent and received messages (``MAX_MESSAGE_BYTES``); a pair
of 10 s at 30 fps on 21 joints is ~0.1 MiB, USD chunks are 1 MiB.
"""

from __future__ import annotations

import bisect
import contextlib
import functools
import importlib.util
import logging
import socket
import threading
import time
import uuid
from collections.abc import Callable, Iterator, Sequence
from concurrent import futures
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, NoReturn

import grpc
from google.protobuf import any_pb2
from google.rpc import error_details_pb2, status_pb2
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection
from grpc_status import rpc_status

from dmg import wire
from dmg.index import Database
from dmg.synthesis.cache import CachedPair, PairCache, pair_keys
from dmg.v1 import dmg_pb2 as pb
from dmg.wire import ParsedRequest, RequestProblem
from dmg_server.limits import Admission, Call, Limits, Refused
from dmg_server.metrics import CallRecord, ServerMetrics
from dmg_server.workers import (
    Done,
    ExportJob,
    Failed,
    JobSpec,
    JobSummary,
    Streamed,
    SynthesizeJob,
    WorkerCrashed,
    WorkerPool,
    trim_memory,
    warmup_keys,
)

log = logging.getLogger(__name__)

SERVICE_NAME = pb.DESCRIPTOR.services_by_name["DmgService"].full_name  # "dmg.v1.DmgService"
MAX_MESSAGE_BYTES = 64 * 1024 * 1024
FIELD_METADATA_KEY = "dmg-field"  # the field in trailing metadata, for clients before BadRequest
_USD_FORMATS = {pb.USD_FORMAT_UNSPECIFIED: "usdc", pb.USD_FORMAT_USDC: "usdc",
                pb.USD_FORMAT_USDA: "usda"}

DEFAULT_CACHE_MB = 128.0  # pair cache bound (dmg-server --cache-mb): ~5,000 pairs of 2 s
WATCHDOG_S = 0.01  # how often time limits and worker backstops are checked
TRIM_EVERY_S = 1.0  # at most this often the parent's heap is trimmed after large calls
# Rough peak bytes per joint and frame of one call in its worker (segments, the concatenated
# motion, the serialized messages; for USD also the stage and the file), for the up-front
# per-call memory check. Measured on the Bandai skeleton; see bench/chaos.py.
BYTES_PER_JOINT_FRAME = {"": 400, "usdc": 800, "usda": 2000}

Response = pb.SynthesizeResponse | pb.ExportUsdResponse | bytes


MAX_ECHO_CHARS = 200  # longest user text a status message, a detail or the trailer repeats


def bounded(text: str, limit: int = MAX_ECHO_CHARS) -> str:
    """``text`` cut to ``limit`` characters. Error messages echo request fields (clip names,
    labels); unbounded, a 20 KB name overflows gRPC's metadata limit and the status turns
    into RESOURCE_EXHAUSTED instead of the real one."""
    if len(text) <= limit:
        return text
    return f"{text[: limit - 24]}... ({len(text)} characters)"


def _ascii_header(text: str) -> str:
    # Metadata values must be printable ASCII; a field name built from user text may not be.
    return bounded(text).encode("ascii", "backslashreplace").decode("ascii")


def rich_status(p: RequestProblem) -> status_pb2.Status:
    """``p`` as a ``google.rpc.Status``; a problem with a field carries a
    ``google.rpc.BadRequest`` naming it (the standard way clients find the field). Echoed
    text is bounded (:func:`bounded`)."""
    status = status_pb2.Status(code=p.code.value[0], message=bounded(str(p), 2 * MAX_ECHO_CHARS))
    if p.field:
        detail = any_pb2.Any()
        detail.Pack(
            error_details_pb2.BadRequest(
                field_violations=[
                    error_details_pb2.BadRequest.FieldViolation(
                        field=bounded(p.field), description=bounded(p.problem)
                    )
                ]
            )
        )
        status.details.append(detail)
    return status


def _abort(context: grpc.ServicerContext, p: RequestProblem) -> NoReturn:
    status = rpc_status.to_status(rich_status(p))
    trailing = tuple(status.trailing_metadata)
    if p.field:
        trailing += ((FIELD_METADATA_KEY, _ascii_header(p.field)),)
    # Not abort_with_status: it would replace the trailing metadata and drop `dmg-field`.
    context.set_trailing_metadata(trailing)
    context.abort(status.code, status.details)
    raise AssertionError("context.abort returned")  # grpc raises; keeps the type checker honest


def _abort_code(context: grpc.ServicerContext, code: grpc.StatusCode, message: str) -> NoReturn:
    context.abort(code, bounded(message, 2 * MAX_ECHO_CHARS))
    raise AssertionError("context.abort returned")


MIN_CLIENT_PING_MS = 1000  # keepalive pings accepted this often (see start_server)
RETRY_PUSHBACK_MS = 250  # when a refused client may retry (gRPC retry pushback); see _refuse


def _refuse(context: grpc.ServicerContext, r: Refused) -> NoReturn:
    """End a call admission refused. RESOURCE_EXHAUSTED carries ``grpc-retry-pushback-ms``,
    so a client whose service config retries it (``dmg_clients``) waits that long, on
    another replica when it balances over several, instead of its own backoff."""
    if r.code == grpc.StatusCode.RESOURCE_EXHAUSTED:
        context.set_trailing_metadata((("grpc-retry-pushback-ms", str(RETRY_PUSHBACK_MS)),))
    _abort_code(context, r.code, r.message)


def _end_rpc(context: grpc.ServicerContext) -> Callable[[grpc.StatusCode, str], None]:
    """A function that ends the call with a status from any thread, also while its stream is
    blocked in a send to a client that stopped reading (``context.abort`` only works from
    the handler's own thread)."""
    rpc_call = getattr(getattr(context, "_rpc_event", None), "call", None)

    def end(code: grpc.StatusCode, message: str) -> None:
        try:
            # grpcio's server context has no public cancel-with-status; the core call has.
            rpc_call.cancel(code.value[0], message)  # type: ignore[union-attr]
        except Exception:  # noqa: BLE001 - another grpcio: a plain cancel (CANCELLED)
            context.cancel()

    return end


def _internal(context: grpc.ServicerContext, what: str) -> NoReturn:
    # Details of an unexpected failure go to the log, never to the caller; the reference
    # ties the two together.
    ref = uuid.uuid4().hex[:12]
    log.exception("%s failed (ref %s)", what, ref)
    _abort_code(context, grpc.StatusCode.INTERNAL, f"internal error (ref {ref})")


def _guarded(what: str, fn: Callable[..., Iterator[Response]]) -> Callable[..., Iterator[Response]]:
    """``fn`` (a streaming handler) with unexpected exceptions turned into a clean INTERNAL
    (grpcio would answer UNKNOWN with the exception's text)."""

    @functools.wraps(fn)
    def handler(request: Any, context: grpc.ServicerContext) -> Iterator[Response]:
        try:
            yield from fn(request, context)
        except Exception:
            if context.code() is not None:
                raise  # an abort of ours, already carrying its status
            _internal(context, what)

    return handler


class DmgServicer:
    """Implements ``dmg.v1.DmgService`` over a loaded database and a worker pool.

    ``db`` and ``pool`` are set by :meth:`attach` once loading finishes; until then every call
    answers UNAVAILABLE (and health says NOT_SERVING). ``limits`` (:mod:`dmg_server.limits`)
    bound every call; a watchdog thread applies the time limits and the pool's backstops.
    ``cache_mb``: the pair cache's bound (0: off); ``metrics`` counts and logs every call.
    """

    def __init__(self, limits: Limits, cache_mb: float = 0.0) -> None:
        self.db: Database | None = None
        self.pool: WorkerPool | None = None
        self.limits = limits
        self.admission = Admission(limits)
        self.cache = PairCache(int(max(0.0, cache_mb) * 2**20))
        self.metrics = ServerMetrics(self)
        self._describe: dict[bool, pb.DescribeDatabaseResponse] = {}
        self._stop = threading.Event()
        self._watchdog = threading.Thread(target=self._watch, name="dmg-watchdog", daemon=True)
        self._watchdog.start()

    @property
    def max_concurrent(self) -> int:
        return self.limits.max_concurrent

    @property
    def rejected(self) -> int:
        return self.admission.rejected

    def attach(self, db: Database, pool: WorkerPool) -> None:
        self._describe = {
            omit: wire.describe_database(db, omit_clips=omit) for omit in (False, True)
        }
        self.db, self.pool = db, pool

    def warm_up(self, db: Database) -> None:
        """Run this process's part of a call once (the wire conversion and checks, the
        header) on the workers' warm-up keys, so the first real call finds those code paths
        warm too."""
        try:
            request = pb.SynthesizeRequest(
                keyframes=[wire.keyframe_to_proto(k) for k in warmup_keys(db)]
            )
            parsed = wire.parse_request(db, request)
            check_size(db, parsed, "", self.limits)
            self._header(db, parsed).SerializeToString()
        except Exception:  # noqa: BLE001 - only the first call's speed depends on it
            log.exception("warm-up of the server process failed")

    def drain(self) -> None:
        """Refuse new calls (UNAVAILABLE); calls in flight go on."""
        self.admission.draining = True

    def close(self) -> None:
        self._stop.set()

    def _watch(self) -> None:
        last_trim = 0.0
        while not self._stop.wait(WATCHDOG_S):
            try:
                pool = self.pool
                self.admission.tick(workers_wanted=pool is not None and pool.waiting > 0)
                if pool is not None:
                    pool.supervise()
                now = time.monotonic()
                if self.admission.trim_wanted and now - last_trim >= TRIM_EVERY_S:
                    # Large calls ended: hand the freed buffers back to the OS (glibc keeps
                    # them otherwise). No gc pass: that would hold the GIL from the streams.
                    self.admission.trim_wanted = False
                    last_trim = now
                    trim_memory(collect=False)
            except Exception:  # noqa: BLE001 - the watchdog must outlive any one failure
                log.exception("watchdog tick failed")

    def _ready(self, context: grpc.ServicerContext) -> tuple[Database, WorkerPool]:
        if self.admission.draining:
            _abort_code(context, grpc.StatusCode.UNAVAILABLE, "the server is shutting down")
        if self.db is None or self.pool is None:
            _abort_code(context, grpc.StatusCode.UNAVAILABLE, "the database is still loading")
        return self.db, self.pool

    # ---- RPCs ------------------------------------------------------------------------------
    def DescribeDatabase(
        self, request: pb.DescribeDatabaseRequest, context: grpc.ServicerContext
    ) -> pb.DescribeDatabaseResponse:
        with self.metrics.call("DescribeDatabase", context):
            self._ready(context)
            return self._describe[bool(request.omit_clips)]

    def Synthesize(
        self, request: pb.SynthesizeRequest, context: grpc.ServicerContext
    ) -> Iterator[Response]:
        with self.metrics.call("Synthesize", context) as rec:
            yield from self._stream(request, context, "", rec)

    def ExportUsd(
        self, request: pb.ExportUsdRequest, context: grpc.ServicerContext
    ) -> Iterator[Response]:
        with self.metrics.call("ExportUsd", context) as rec:
            self._ready(context)
            if importlib.util.find_spec("pxr") is None:
                _abort_code(context, grpc.StatusCode.UNIMPLEMENTED,
                            "USD export is not available: the usd-core package (pxr) is missing")
            fmt = _USD_FORMATS.get(request.format)
            if fmt is None:
                _abort(context, wire.invalid("format", f"unknown UsdFormat {request.format}"))
            yield from self._stream(request, context, fmt, rec)

    # ---- streaming -------------------------------------------------------------------------
    def _stream(
        self,
        request: pb.SynthesizeRequest | pb.ExportUsdRequest,
        context: grpc.ServicerContext,
        fmt: str,
        rec: CallRecord,
    ) -> Iterator[Response]:
        # A generator, so that everything it takes is given back in its `finally`: grpc runs it
        # on first `next()` and closes it when the call ends. `fmt` is set for ExportUsd only.
        db, pool = self._ready(context)
        rec.expired = lambda: (context.time_remaining() or 1.0) <= 0
        try:
            call = self.admission.admit(context.peer(), _end_rpc(context))
        except Refused as r:
            _refuse(context, r)
        rec.ended = lambda: call.ended[0] if call.ended is not None else None
        # Released also when grpc ends the call without closing this generator soon.
        context.add_callback(lambda: self.admission.release(call))
        try:
            try:
                parsed = wire.parse_request(db, request)
                budget, frames = check_size(db, parsed, fmt, self.limits)
            except RequestProblem as p:
                _abort(context, p)
            rec.keys, rec.pairs = len(parsed.keyframes), len(parsed.keyframes) - 1
            cached = self._lookup(db, parsed) if not fmt else None
            if cached is not None and cached.hits:
                # Only the pairs to compute weigh on the worker (and on the express lane).
                budget = budget * len(cached.missing) // max(1, rec.pairs)
            lim = self.limits
            express = not fmt and budget <= lim.express_budget and frames <= lim.express_frames
            try:
                self.admission.classify(call, budget, express, is_active=context.is_active)
            except Refused as r:
                _refuse(context, r)
            spec: JobSpec
            if isinstance(request, pb.ExportUsdRequest):
                spec = ExportJob(parsed.keyframes, parsed.options, parsed.skeleton, fmt,
                                 parsed.joint_map)
            else:
                spec = SynthesizeJob(
                    parsed.keyframes, parsed.options, parsed.skeleton, parsed.joint_map,
                    pairs=cached.missing if cached is not None and cached.hits else None,
                    cache=cached is not None,
                )
                yield from _hand_over(context, call,
                                      pb.SynthesizeResponse(header=self._header(db, parsed)))
            if cached is not None and not cached.missing:
                yield from self._serve_cached(context, call, spec, cached, rec)
            else:
                yield from self._run(context, call, pool, spec, rec, cached)
        finally:
            self.admission.release(call)

    # ---- pair cache ------------------------------------------------------------------------
    def _lookup(self, db: Database, parsed: ParsedRequest) -> _CacheLookup | None:
        """The request's pairs in the cache; None when the cache is off or bypassed."""
        n_pairs = len(parsed.keyframes) - 1
        if not self.cache.enabled:
            return None
        if parsed.options.bypass_cache:
            self.cache.count_bypassed(n_pairs)
            return None
        keys = pair_keys(db, parsed.keyframes, parsed.options, parsed.skeleton, parsed.joint_map)
        hits: dict[int, CachedPair] = {}
        for i, key in enumerate(keys):
            hit = self.cache.get(key)
            if hit is not None:
                hits[i] = hit
        return _CacheLookup(keys, hits, tuple(i for i in range(n_pairs) if i not in hits))

    def _serve_cached(
        self, context: grpc.ServicerContext, call: Call, spec: JobSpec, cached: _CacheLookup,
        rec: CallRecord,
    ) -> Iterator[Response]:
        """Every pair is cached: stream them and the summary without a worker."""
        yield from self._cached_until(context, call, cached, len(cached.keys), rec)
        summary = JobSummary(pair_count=0, unconnected=(), frame_count=0, compute_time_s=0.0,
                             stopped=False)
        yield from _hand_over(context, call, _summary(spec, cached.merged(summary), 0.0))

    def _cached_until(
        self, context: grpc.ServicerContext, call: Call, cached: _CacheLookup, stop: int,
        rec: CallRecord,
    ) -> Iterator[Response]:
        """Stream the cached pairs before pair ``stop`` not streamed yet, in pair order."""
        while cached.next_hit < stop:
            i = cached.next_hit
            cached.next_hit += 1
            hit = cached.hits.get(i)
            if hit is None:
                continue
            rec.cached += 1
            rec.connected += int(hit.connected)
            self.metrics.first_pair(rec)
            yield from _hand_over(context, call, hit.data)

    @staticmethod
    def _header(db: Database, parsed: ParsedRequest) -> pb.SynthesisHeader:
        # The output rig and rate (#15): the pose skeleton's, at options.fps when set.
        skeleton = wire.stream_skeleton(db, parsed.keyframes, parsed.skeleton, parsed.options)
        return pb.SynthesisHeader(
            skeleton=wire.skeleton_to_proto(skeleton),
            fps=wire.output_fps(db, parsed.options),
            pair_count=len(parsed.keyframes) - 1,
            keyframe_count=len(parsed.keyframes),
        )

    def _run(
        self, context: grpc.ServicerContext, call: Call, pool: WorkerPool, spec: JobSpec,
        rec: CallRecord, cached: _CacheLookup | None = None,
    ) -> Iterator[Response]:
        job = None
        try:
            job = pool.submit(
                spec, is_active=lambda: context.is_active() and call.ended is None,
                express=call.express,
            )
            if job is None:
                _check_ended(context, call)
                return  # the caller went away while queued
            self.metrics.queued(rec)
            call.job = job
            context.add_callback(job.cancel)
            if call.ended is not None:
                job.cancel()
            if cached is not None:  # the cached pairs before the first one to compute
                yield from self._cached_until(context, call, cached, cached.missing[0], rec)
            for ev in job.events(stop=lambda: call.ended is not None):
                if isinstance(ev, Streamed):
                    if ev.pair_index >= 0:
                        self._computed_pair(ev, rec, cached)
                        if isinstance(spec, SynthesizeJob):  # ExportUsd streams progress
                            self.metrics.first_pair(rec)
                    yield from _hand_over(context, call, ev.data)  # serialized by the worker
                    if cached is not None and ev.pair_index >= 0:
                        nxt = cached.next_missing(ev.pair_index)
                        yield from self._cached_until(context, call, cached, nxt, rec)
                elif isinstance(ev, Failed):
                    _abort(context, RequestProblem(grpc.StatusCode[ev.code], ev.field, ev.problem))
                elif isinstance(ev, Done):
                    if ev.summary.stopped:
                        break
                    summary = ev.summary if cached is None else cached.merged(ev.summary)
                    yield from _hand_over(context, call,
                                          _summary(spec, summary, job.queue_time_s))
            _check_ended(context, call)
        except WorkerCrashed as e:
            if job is not None and job.cancel_time is not None and e.code == "INTERNAL":
                # Killed after its cancel (kill_after_s): the call was already over.
                log.info("cancelled job %d ended with its worker: %s", job.id, e)
                _check_ended(context, call)
                return
            log.error("%s", e)
            if e.code == "RESOURCE_EXHAUSTED":
                _abort_code(context, grpc.StatusCode.RESOURCE_EXHAUSTED,
                            f"the call used more than the server's per-call memory limit of "
                            f"{self.limits.max_call_mb:g} MiB")
            _check_ended(context, call)
            _internal(context, "synthesis")
        finally:
            if job is not None:
                job.cancel()  # no-op if it ended; stops the worker if the stream was abandoned


    def _computed_pair(self, ev: Streamed, rec: CallRecord, cached: _CacheLookup | None) -> None:
        rec.connected += int(ev.connected)
        self.metrics.pair_seconds.observe(ev.compute_s)
        if cached is not None and ev.cached is not None:
            self.cache.put(cached.keys[ev.pair_index],
                           CachedPair(ev.cached, ev.connected, ev.frames))


@dataclass
class _CacheLookup:
    """A request's pairs in the pair cache: ``keys`` per pair, the ``hits`` by pair index and
    the pairs to compute (``missing``, ascending); ``next_hit`` the first pair index not yet
    streamed from the cache."""

    keys: list[bytes]
    hits: dict[int, CachedPair]
    missing: tuple[int, ...]
    next_hit: int = 0

    def next_missing(self, after: int) -> int:
        """The first pair to compute after pair ``after`` (the pair count if none)."""
        j = bisect.bisect_right(self.missing, after)
        return self.missing[j] if j < len(self.missing) else len(self.keys)

    def merged(self, s: JobSummary) -> JobSummary:
        """The job's summary with the cached pairs counted in."""
        hits = self.hits.values()
        unconnected = set(s.unconnected) | {i for i, h in self.hits.items() if not h.connected}
        return replace(
            s, pair_count=s.pair_count + len(self.hits), unconnected=tuple(sorted(unconnected)),
            frame_count=s.frame_count + sum(h.frames for h in hits),
        )


def _hand_over(context: grpc.ServicerContext, call: Call, msg: Response) -> Iterator[Response]:
    # grpc resumes this generator only once it has sent the previous message into the
    # transport's flow-control window, i.e. once the client has made room for it: the time
    # between yield and resume is how long the client leaves a message untaken (idle / stall).
    call.waiting_since = time.monotonic()
    if isinstance(msg, bytes):
        call.bytes_out += len(msg)
    try:
        yield msg
    finally:
        call.waiting_since = None
    _check_ended(context, call)


def _check_ended(context: grpc.ServicerContext, call: Call) -> None:
    if call.ended is not None:
        _abort_code(context, *call.ended)


def check_size(
    db: Database, parsed: ParsedRequest, fmt: str, limits: Limits
) -> tuple[int, int]:
    """Refuse a request over the per-call frame or memory limit (INVALID_ARGUMENT naming
    ``keyframes``: the same request would never fit); its search budget and frames."""
    keys = parsed.keyframes
    span_s = float(keys[-1].time_s - keys[0].time_s) if keys else 0.0
    # Frames at the output rate (options.fps, #15), on the database rig or the keys' (more
    # joints costs more per frame): whichever is larger.
    fps = max(float(db.fps), wire.output_fps(db, parsed.options))
    frames = int(span_s * fps) + 1
    if frames > limits.max_frames:
        raise wire.invalid(
            "keyframes",
            f"the keys span {span_s:.1f} s = {frames} frames at {fps:g} fps; the "
            f"server synthesizes at most {limits.max_frames} frames per call",
        )
    per_frame = BYTES_PER_JOINT_FRAME.get(fmt, BYTES_PER_JOINT_FRAME[""])
    joints = max(db.skeleton.num_joints,
                 parsed.skeleton.num_joints if parsed.skeleton is not None else 0)
    estimate = frames * joints * per_frame
    if estimate > limits.max_call_mb * 2**20:
        raise wire.invalid(
            "keyframes",
            f"{frames} frames{' as ' + fmt if fmt else ''} need about {estimate / 2**20:.0f} "
            f"MiB; the server's per-call memory limit is {limits.max_call_mb:g} MiB",
        )
    o = parsed.options
    return max(1, len(keys) - 1) * int(o.k) * int(o.b) * int(o.max_iterations), frames


def _summary(spec: JobSpec, s: JobSummary, queue_time_s: float) -> Response:
    summary = pb.SynthesisSummary(
        pair_count=s.pair_count,
        connected_pair_count=s.pair_count - len(s.unconnected),
        unconnected_pair_indices=list(s.unconnected),
        frame_count=s.frame_count,
        compute_time_s=s.compute_time_s,
        queue_time_s=queue_time_s,
    )
    if isinstance(spec, SynthesizeJob):
        return pb.SynthesizeResponse(summary=summary)
    return pb.ExportUsdResponse(
        summary=pb.ExportSummary(
            synthesis=summary,
            byte_count=s.byte_count,
            format=pb.USD_FORMAT_USDA if spec.fmt == "usda" else pb.USD_FORMAT_USDC,
        )
    )


def _serialize_response(msg: Response) -> bytes:
    # Workers send pre-serialized messages; the servicer's own messages are protobufs.
    return msg if isinstance(msg, bytes) else msg.SerializeToString()


def _handlers(servicer: DmgServicer) -> grpc.GenericRpcHandler:
    unary = grpc.unary_unary_rpc_method_handler
    stream = grpc.unary_stream_rpc_method_handler
    return grpc.method_handlers_generic_handler(
        SERVICE_NAME,
        {
            "DescribeDatabase": unary(
                servicer.DescribeDatabase,
                request_deserializer=pb.DescribeDatabaseRequest.FromString,
                response_serializer=pb.DescribeDatabaseResponse.SerializeToString,
            ),
            "Synthesize": stream(
                _guarded("Synthesize", servicer.Synthesize),
                request_deserializer=pb.SynthesizeRequest.FromString,
                response_serializer=_serialize_response,
            ),
            "ExportUsd": stream(
                _guarded("ExportUsd", servicer.ExportUsd),
                request_deserializer=pb.ExportUsdRequest.FromString,
                response_serializer=_serialize_response,
            ),
        },
    )


@dataclass
class RunningServer:
    """A started server: ``port`` it listens on, its ``servicer``, ``health`` servicer, and
    (after :meth:`load`) its worker ``pool``."""

    server: grpc.Server
    port: int
    servicer: DmgServicer
    health: health.HealthServicer
    workers: int
    pool: WorkerPool | None = None
    metrics_port: int | None = None

    def load(self, index_path: str | Path, db: Database | None = None, *,
             warm: bool = True) -> None:
        """Open the index (in this process and in every worker), let every worker run a
        warm-up synthesis (``warm``; off only to measure what it saves, bench/warm.py), then
        report SERVING."""
        t0 = time.perf_counter()
        db = db if db is not None else Database.load(index_path)
        lim = self.servicer.limits
        self.pool = WorkerPool(
            str(index_path), self.workers, kill_after_s=lim.kill_after_s,
            max_job_bytes=int(lim.max_call_mb * 2**20), express=lim.express_workers,
            bulk_nice=lim.bulk_nice,
            recycle_bytes=int(lim.recycle_mb * 2**20) if lim.recycle_mb > 0 else None,
            warm=warm,
        )
        if not self.pool.wait_ready(timeout=600):
            raise RuntimeError("workers did not start within 600 s")
        self.servicer.attach(db, self.pool)
        if warm:
            self.servicer.warm_up(db)
        for name in ("", SERVICE_NAME):
            self.health.set(name, health_pb2.HealthCheckResponse.SERVING)
        log.info(
            "serving %d clips / %d frames on port %d with %d workers (ready in %.2f s)",
            db.num_clips, db.num_frames, self.port, self.workers, time.perf_counter() - t0,
        )

    def stop(self, grace: float | None = 5.0) -> None:
        """Drain, then stop: health goes NOT_SERVING and new calls get UNAVAILABLE while the
        listener stays open (probes see the drain instead of a refused connection); in-flight
        calls get up to ``grace`` s to finish; then the listener closes, what is left is
        cancelled, and the workers stop."""
        self.health.enter_graceful_shutdown()
        self.servicer.drain()
        t_end = time.monotonic() + (grace or 0.0)
        while self.servicer.admission.in_flight() and time.monotonic() < t_end:
            time.sleep(0.02)
        self.server.stop(max(0.0, t_end - time.monotonic())).wait()
        self.servicer.close()
        self.servicer.metrics.close()
        if self.pool is not None:
            self.pool.close()


def _bind(
    server: grpc.Server, host: str, port: int,
    credentials: grpc.ServerCredentials | None = None,
) -> int:
    """Listen on ``host:port`` on every address the host names, or raise :class:`OSError`.

    grpcio binds a name such as ``localhost`` to whichever of its addresses are free and
    reports success if any is: beside a server on 127.0.0.1:port it would take [::1]:port
    alone and "start". So a name is resolved here and each address bound explicitly, all or
    nothing. grpcio raises RuntimeError (not OSError) when a bind fails."""
    bare = host[1:-1] if host.startswith("[") and host.endswith("]") else host
    try:
        socket.inet_pton(socket.AF_INET6 if ":" in bare else socket.AF_INET, bare)
        addresses = [host]  # an address literal (or a wildcard): one bind
    except OSError:
        try:
            infos = socket.getaddrinfo(bare, None, type=socket.SOCK_STREAM)
        except socket.gaierror as e:
            raise OSError(f"cannot listen on {host}:{port}: {e}") from None
        seen = dict.fromkeys(
            f"[{i[4][0]}]" if i[0] == socket.AF_INET6 else str(i[4][0]) for i in infos
        )
        addresses = list(seen)
    bound = port
    for addr in addresses:
        try:
            got = (server.add_secure_port(f"{addr}:{bound}", credentials) if credentials
                   else server.add_insecure_port(f"{addr}:{bound}"))
        except RuntimeError:
            got = 0
        if got == 0:
            raise OSError(
                f"cannot listen on {addr}:{bound}"
                + (f" (for {host})" if addr != host else "")
                + ": the address is in use or not available"
            )
        bound = got  # port 0: the other addresses take the port the first one got
    return bound


def start_server(
    port: int = 0,
    *,
    host: str = "[::]",
    workers: int = 2,
    max_concurrent: int | None = None,
    threads: int | None = None,
    limits: Limits | None = None,
    credentials: grpc.ServerCredentials | None = None,
    interceptors: Sequence[grpc.ServerInterceptor] = (),
    options: Sequence[tuple[str, Any]] = (),
    cache_mb: float = 0.0,
    metrics_port: int | None = None,
) -> RunningServer:
    """Start listening (health NOT_SERVING, calls UNAVAILABLE) before anything is loaded;
    call :meth:`RunningServer.load` next. ``port=0`` picks a free port. ``limits`` bound the
    calls (:class:`dmg_server.limits.Limits`); ``max_concurrent`` overrides its entry.
    ``credentials``: TLS (plaintext without); ``interceptors`` (token auth, :mod:`dmg_server.auth`)
    and extra grpc server ``options`` (e.g. ``grpc.max_connection_age_ms``).
    ``cache_mb``: the pair cache's bound in MiB (0, the default here: off; ``dmg-server``
    turns it on with ``DEFAULT_CACHE_MB``, so tests and benchmarks that repeat a request
    measure its computation unless they ask for the cache). ``metrics_port``: serve Prometheus
    metrics over HTTP on ``host`` at that port (0: any free one; None: not served; the port
    is :attr:`RunningServer.metrics_port`)."""
    limits = limits or Limits(max_concurrent=0)
    mc = max_concurrent or limits.max_concurrent or 2 * workers
    limits = replace(limits, max_concurrent=mc).resolved(workers)
    # Enough threads for every admitted stream plus headroom for health checks, describe calls
    # and for answering RESOURCE_EXHAUSTED. Beyond `threads` active calls of any kind, grpc
    # itself answers RESOURCE_EXHAUSTED (maximum_concurrent_rpcs) instead of queueing forever.
    threads = threads or limits.max_concurrent + limits.max_express + limits.max_queued + 32
    server = grpc.server(
        futures.ThreadPoolExecutor(max_workers=threads, thread_name_prefix="dmg-rpc"),
        options=[
            ("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
            ("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
            ("grpc.so_reuseport", 0),
            # Clients ping during long searches to notice a hung replica (dmg_clients: every
            # 10 s); without this a ping while no data flows counts as abuse after 5 minutes'
            # default and the connection is closed.
            ("grpc.http2.min_ping_interval_without_data_ms", MIN_CLIENT_PING_MS),
            *options,
        ],
        maximum_concurrent_rpcs=threads,
        interceptors=tuple(interceptors),
    )
    try:
        bound = _bind(server, host, port, credentials)
    except OSError:
        server.stop(None)
        raise
    servicer = DmgServicer(limits, cache_mb)
    bound_metrics = None
    if metrics_port is not None:
        try:
            bound_metrics = servicer.metrics.serve(metrics_port, host)
        except OSError as e:
            server.stop(None)
            raise OSError(f"cannot serve metrics on {host}:{metrics_port}: {e}") from None
    server.add_generic_rpc_handlers((_handlers(servicer),))
    health_servicer = health.HealthServicer(experimental_non_blocking=True)
    for name in ("", SERVICE_NAME):
        health_servicer.set(name, health_pb2.HealthCheckResponse.NOT_SERVING)
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    reflection.enable_server_reflection(
        (SERVICE_NAME, health.SERVICE_NAME, reflection.SERVICE_NAME), server
    )
    server.start()
    log.info("listening on %s:%d (not serving until the database is loaded)", host, bound)
    return RunningServer(server, bound, servicer, health_servicer, workers,
                         metrics_port=bound_metrics)


@contextlib.contextmanager
def _running_server(
    index_path: str | Path,
    port: int = 0,
    *,
    workers: int = 2,
    max_concurrent: int | None = None,
    limits: Limits | None = None,
    cache_mb: float = 0.0,
    metrics_port: int | None = None,
) -> Iterator[RunningServer]:
    """A loaded server on ``127.0.0.1:port`` for the duration of the block (tests, benches)."""
    rs = start_server(port, host="127.0.0.1", workers=workers, max_concurrent=max_concurrent,
                      limits=limits, cache_mb=cache_mb, metrics_port=metrics_port)
    try:
        rs.load(index_path)
        yield rs
    finally:
        rs.stop(grace=1.0)


running_server = _running_server
