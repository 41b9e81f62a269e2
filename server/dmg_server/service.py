"""The gRPC servicer (thin: conversions in :mod:`dmg.wire`, work in :mod:`dmg`) and a
server factory that tests, benchmarks and :mod:`dmg_server.main` share.

Request flow of ``Synthesize``: admission (``max_concurrent`` in-flight synthesis calls, else
RESOURCE_EXHAUSTED) -> :func:`dmg.wire.parse_request` (wire checks, then
:func:`dmg.synthesis.request.validate`) in this process (bad requests never take a worker; their
status carries a ``google.rpc.BadRequest`` naming the field) -> header sent at once -> the job
runs on a worker process (:mod:`dmg_server.workers`) whose serialized messages are forwarded as
they arrive -> summary.
``context.add_callback`` cancels the job when the call ends early (client cancel, deadline,
shutdown), so the worker stops within one search iteration.

Message size limits: 64 MiB for sent and received messages (``MAX_MESSAGE_BYTES``); a pair
of 10 s at 30 fps on 21 joints is ~0.1 MiB, USD chunks are 1 MiB.
"""

from __future__ import annotations

import contextlib
import importlib.util
import logging
import threading
import time
from collections.abc import Iterator
from concurrent import futures
from dataclasses import dataclass
from pathlib import Path
from typing import NoReturn

import grpc
from google.protobuf import any_pb2
from google.rpc import error_details_pb2, status_pb2
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection
from grpc_status import rpc_status

from dmg import wire
from dmg.index import Database
from dmg.v1 import dmg_pb2 as pb
from dmg.wire import ParsedRequest, RequestProblem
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
)

log = logging.getLogger(__name__)

SERVICE_NAME = pb.DESCRIPTOR.services_by_name["DmgService"].full_name  # "dmg.v1.DmgService"
MAX_MESSAGE_BYTES = 64 * 1024 * 1024
FIELD_METADATA_KEY = "dmg-field"  # the field in trailing metadata, for clients before BadRequest
_USD_FORMATS = {pb.USD_FORMAT_UNSPECIFIED: "usdc", pb.USD_FORMAT_USDC: "usdc",
                pb.USD_FORMAT_USDA: "usda"}

Response = pb.SynthesizeResponse | pb.ExportUsdResponse | bytes


def rich_status(p: RequestProblem) -> status_pb2.Status:
    """``p`` as a ``google.rpc.Status``; a problem with a field carries a
    ``google.rpc.BadRequest`` naming it (the standard way clients find the field)."""
    status = status_pb2.Status(code=p.code.value[0], message=str(p))
    if p.field:
        detail = any_pb2.Any()
        detail.Pack(
            error_details_pb2.BadRequest(
                field_violations=[
                    error_details_pb2.BadRequest.FieldViolation(
                        field=p.field, description=p.problem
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
        trailing += ((FIELD_METADATA_KEY, p.field),)
    # Not abort_with_status: it would replace the trailing metadata and drop `dmg-field`.
    context.set_trailing_metadata(trailing)
    context.abort(status.code, status.details)
    raise AssertionError("context.abort returned")  # grpc raises; keeps the type checker honest


def _abort_code(context: grpc.ServicerContext, code: grpc.StatusCode, message: str) -> NoReturn:
    context.abort(code, message)
    raise AssertionError("context.abort returned")


class DmgServicer:
    """Implements ``dmg.v1.DmgService`` over a loaded database and a worker pool.

    ``db`` and ``pool`` are set by :meth:`attach` once loading finishes; until then every call
    answers UNAVAILABLE (and health says NOT_SERVING).
    """

    def __init__(self, max_concurrent: int) -> None:
        self.db: Database | None = None
        self.pool: WorkerPool | None = None
        self.max_concurrent = max(1, int(max_concurrent))
        self._slots = threading.BoundedSemaphore(self.max_concurrent)
        self._describe: dict[bool, pb.DescribeDatabaseResponse] = {}
        self.rejected = 0

    def attach(self, db: Database, pool: WorkerPool) -> None:
        self._describe = {
            omit: wire.describe_database(db, omit_clips=omit) for omit in (False, True)
        }
        self.db, self.pool = db, pool

    def _ready(self, context: grpc.ServicerContext) -> tuple[Database, WorkerPool]:
        if self.db is None or self.pool is None:
            _abort_code(context, grpc.StatusCode.UNAVAILABLE, "the database is still loading")
        return self.db, self.pool

    # ---- RPCs ------------------------------------------------------------------------------
    def DescribeDatabase(
        self, request: pb.DescribeDatabaseRequest, context: grpc.ServicerContext
    ) -> pb.DescribeDatabaseResponse:
        self._ready(context)
        return self._describe[bool(request.omit_clips)]

    def Synthesize(
        self, request: pb.SynthesizeRequest, context: grpc.ServicerContext
    ) -> Iterator[Response]:
        yield from self._stream(request, context, "")

    def ExportUsd(
        self, request: pb.ExportUsdRequest, context: grpc.ServicerContext
    ) -> Iterator[Response]:
        self._ready(context)
        if importlib.util.find_spec("pxr") is None:
            _abort_code(context, grpc.StatusCode.UNIMPLEMENTED,
                        "USD export is not available: the usd-core package (pxr) is missing")
        fmt = _USD_FORMATS.get(request.format)
        if fmt is None:
            _abort(context, wire.invalid("format", f"unknown UsdFormat {request.format}"))
        yield from self._stream(request, context, fmt)

    # ---- streaming -------------------------------------------------------------------------
    def _stream(
        self,
        request: pb.SynthesizeRequest | pb.ExportUsdRequest,
        context: grpc.ServicerContext,
        fmt: str,
    ) -> Iterator[Response]:
        # A generator, so that everything it takes is given back in its `finally`: grpc runs it
        # on first `next()` and closes it when the call ends. `fmt` is set for ExportUsd only.
        db, pool = self._ready(context)
        if not self._slots.acquire(blocking=False):
            self.rejected += 1
            _abort_code(
                context,
                grpc.StatusCode.RESOURCE_EXHAUSTED,
                f"the server runs at most {self.max_concurrent} synthesis calls at once; "
                "retry later",
            )
        try:
            try:
                parsed = wire.parse_request(db, request)
            except RequestProblem as p:
                _abort(context, p)
            spec: JobSpec
            if isinstance(request, pb.ExportUsdRequest):
                spec = ExportJob(parsed.keyframes, parsed.options, parsed.skeleton, fmt)
            else:
                spec = SynthesizeJob(parsed.keyframes, parsed.options, parsed.skeleton)
                yield pb.SynthesizeResponse(header=self._header(db, parsed))
            yield from self._run(context, pool, spec)
        finally:
            self._slots.release()

    @staticmethod
    def _header(db: Database, parsed: ParsedRequest) -> pb.SynthesisHeader:
        skeleton = wire.stream_skeleton(db, parsed.keyframes, parsed.skeleton)
        return pb.SynthesisHeader(
            skeleton=wire.skeleton_to_proto(skeleton),
            fps=float(db.fps),
            pair_count=len(parsed.keyframes) - 1,
            keyframe_count=len(parsed.keyframes),
        )

    def _run(
        self, context: grpc.ServicerContext, pool: WorkerPool, spec: JobSpec
    ) -> Iterator[Response]:
        job = None
        try:
            job = pool.submit(spec, is_active=context.is_active)
            if job is None:
                return  # the caller went away while queued
            context.add_callback(job.cancel)
            for ev in job.events():
                if isinstance(ev, Streamed):
                    yield ev.data  # already serialized by the worker
                elif isinstance(ev, Failed):
                    _abort(context, RequestProblem(grpc.StatusCode[ev.code], ev.field, ev.problem))
                elif isinstance(ev, Done):
                    if ev.summary.stopped:
                        return
                    yield _summary(spec, ev.summary, job.queue_time_s)
        except WorkerCrashed as e:
            log.error("%s", e)
            _abort_code(context, grpc.StatusCode.INTERNAL, f"synthesis failed: {e}")
        finally:
            if job is not None:
                job.cancel()  # no-op if it ended; stops the worker if the stream was abandoned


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
                servicer.Synthesize,
                request_deserializer=pb.SynthesizeRequest.FromString,
                response_serializer=_serialize_response,
            ),
            "ExportUsd": stream(
                servicer.ExportUsd,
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

    def load(self, index_path: str | Path, db: Database | None = None) -> None:
        """Open the index (in this process and in every worker), then report SERVING."""
        t0 = time.perf_counter()
        db = db if db is not None else Database.load(index_path)
        self.pool = WorkerPool(str(index_path), self.workers)
        if not self.pool.wait_ready(timeout=600):
            raise RuntimeError("workers did not start within 600 s")
        self.servicer.attach(db, self.pool)
        for name in ("", SERVICE_NAME):
            self.health.set(name, health_pb2.HealthCheckResponse.SERVING)
        log.info(
            "serving %d clips / %d frames on port %d with %d workers (ready in %.2f s)",
            db.num_clips, db.num_frames, self.port, self.workers, time.perf_counter() - t0,
        )

    def stop(self, grace: float | None = 5.0) -> None:
        """Stop accepting calls, let in-flight streams finish within ``grace`` s, stop workers."""
        self.health.enter_graceful_shutdown()
        self.server.stop(grace).wait()
        if self.pool is not None:
            self.pool.close()


def start_server(
    port: int = 0,
    *,
    host: str = "[::]",
    workers: int = 2,
    max_concurrent: int | None = None,
    threads: int | None = None,
) -> RunningServer:
    """Start listening (health NOT_SERVING, calls UNAVAILABLE) before anything is loaded;
    call :meth:`RunningServer.load` next. ``port=0`` picks a free port."""
    max_concurrent = max_concurrent or 2 * workers
    servicer = DmgServicer(max_concurrent)
    # Enough threads for every admitted stream plus headroom for health checks, describe calls
    # and for answering RESOURCE_EXHAUSTED. Beyond `threads` active calls of any kind, grpc
    # itself answers RESOURCE_EXHAUSTED (maximum_concurrent_rpcs) instead of queueing forever.
    threads = threads or max_concurrent + 32
    server = grpc.server(
        futures.ThreadPoolExecutor(max_workers=threads, thread_name_prefix="dmg-rpc"),
        options=[
            ("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
            ("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
            ("grpc.so_reuseport", 0),
        ],
        maximum_concurrent_rpcs=threads,
    )
    server.add_generic_rpc_handlers((_handlers(servicer),))
    health_servicer = health.HealthServicer(experimental_non_blocking=True)
    for name in ("", SERVICE_NAME):
        health_servicer.set(name, health_pb2.HealthCheckResponse.NOT_SERVING)
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    reflection.enable_server_reflection(
        (SERVICE_NAME, health.SERVICE_NAME, reflection.SERVICE_NAME), server
    )
    bound = server.add_insecure_port(f"{host}:{port}")
    if bound == 0:
        raise OSError(f"cannot listen on {host}:{port}")
    server.start()
    log.info("listening on %s:%d (not serving until the database is loaded)", host, bound)
    return RunningServer(server, bound, servicer, health_servicer, workers)


@contextlib.contextmanager
def _running_server(
    index_path: str | Path,
    port: int = 0,
    *,
    workers: int = 2,
    max_concurrent: int | None = None,
) -> Iterator[RunningServer]:
    """A loaded server on ``127.0.0.1:port`` for the duration of the block (tests, benches)."""
    rs = start_server(port, host="127.0.0.1", workers=workers, max_concurrent=max_concurrent)
    try:
        rs.load(index_path)
        yield rs
    finally:
        rs.stop(grace=1.0)


running_server = _running_server
