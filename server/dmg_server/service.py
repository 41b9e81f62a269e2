"""The gRPC servicer (thin: conversions in :mod:`dmg.wire`, work in :mod:`dmg`) and a
server factory that tests, benchmarks and :mod:`dmg_server.main` share.

Request flow of ``Synthesize``: admission (``max_concurrent`` in-flight synthesis calls, else
RESOURCE_EXHAUSTED) -> wire checks + :func:`dmg.synthesis.stream.validate` in this process (bad
requests never take a worker) -> header sent at once -> the job runs on a worker process
(:mod:`dmg_server.workers`) whose serialized messages are forwarded as they arrive -> summary.
``context.add_callback`` cancels the job when the call ends early (client cancel, deadline,
shutdown), so the worker stops within one search iteration.

Message size limits: 64 MiB for sent and received messages (``MAX_MESSAGE_BYTES``); a pair
of 10 s at 30 fps on 21 joints is ~0.1 MiB, USD chunks are 1 MiB.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Iterator
from concurrent import futures
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from dmg import wire as convert
from dmg.v1 import dmg_pb2 as pb
from dmg.wire import RequestProblem
from dmg_server.workers import WorkerCrashed, WorkerPool

log = logging.getLogger(__name__)

SERVICE_NAME = pb.DESCRIPTOR.services_by_name["DmgService"].full_name  # "dmg.v1.DmgService"
MAX_MESSAGE_BYTES = 64 * 1024 * 1024
FIELD_METADATA_KEY = "dmg-field"
_USD_FORMATS = {pb.USD_FORMAT_UNSPECIFIED: "usdc", pb.USD_FORMAT_USDC: "usdc",
                pb.USD_FORMAT_USDA: "usda"}


def _abort(context: grpc.ServicerContext, p: RequestProblem) -> None:
    if p.field:
        context.set_trailing_metadata(((FIELD_METADATA_KEY, p.field),))
    context.abort(p.code, str(p))


class DmgServicer:
    """Implements ``dmg.v1.DmgService`` over a loaded database and a worker pool.

    ``db`` and ``pool`` are set by :meth:`attach` once loading finishes; until then every call
    answers UNAVAILABLE (and health says NOT_SERVING).
    """

    def __init__(self, max_concurrent: int) -> None:
        self.db: Any = None
        self.pool: WorkerPool | None = None
        self.max_concurrent = max(1, int(max_concurrent))
        self._slots = threading.BoundedSemaphore(self.max_concurrent)
        self._describe: dict[bool, pb.DescribeDatabaseResponse] = {}
        self.rejected = 0

    def attach(self, db: Any, pool: WorkerPool) -> None:
        self._describe = {
            omit: convert.describe_database(db, omit_clips=omit) for omit in (False, True)
        }
        self.db, self.pool = db, pool

    def _require_ready(self, context: grpc.ServicerContext) -> None:
        if self.db is None or self.pool is None:
            context.abort(grpc.StatusCode.UNAVAILABLE, "the database is still loading")

    # ---- RPCs ------------------------------------------------------------------------------
    def DescribeDatabase(self, request: Any, context: grpc.ServicerContext) -> Any:
        self._require_ready(context)
        return self._describe[bool(request.omit_clips)]

    def Synthesize(self, request: Any, context: grpc.ServicerContext) -> Iterator[Any]:
        yield from self._stream(request, context, "synthesize", "")

    def ExportUsd(self, request: Any, context: grpc.ServicerContext) -> Iterator[Any]:
        self._require_ready(context)
        try:
            from dmg.io.usd import export_usd_bytes  # noqa: F401 - availability check
        except ImportError as e:
            context.abort(grpc.StatusCode.UNIMPLEMENTED, f"USD export is not available: {e}")
        fmt = _USD_FORMATS.get(request.format)
        if fmt is None:
            _abort(context, convert._invalid("format", f"unknown UsdFormat {request.format}"))
        yield from self._stream(request, context, "export", fmt)

    # ---- streaming -------------------------------------------------------------------------
    def _parse(self, request: Any) -> tuple[list[Any], Any, Any]:
        from dmg.synthesis import RequestError, validate

        keyframes = convert.keyframes_from_proto(self.db, request.keyframes)
        options = convert.options_from_proto(self.db, request.options)
        skeleton = convert.pose_skeleton_from_proto(self.db, request)
        try:
            validate(self.db, keyframes, options)
        except RequestError as e:
            raise convert.problem_from_request_error(e) from None
        return keyframes, options, skeleton

    def _stream(
        self, request: Any, context: grpc.ServicerContext, kind: str, fmt: str
    ) -> Iterator[Any]:
        # A generator, so that everything it takes is given back in its `finally`: grpc runs it
        # on first `next()` and closes it when the call ends.
        self._require_ready(context)
        if not self._slots.acquire(blocking=False):
            self.rejected += 1
            context.abort(
                grpc.StatusCode.RESOURCE_EXHAUSTED,
                f"the server runs at most {self.max_concurrent} synthesis calls at once; "
                "retry later",
            )
        try:
            try:
                keyframes, options, skeleton = self._parse(request)
            except RequestProblem as p:
                _abort(context, p)
            yield from self._run(context, kind, fmt, keyframes, options, skeleton)
        finally:
            self._slots.release()

    def _run(
        self,
        context: grpc.ServicerContext,
        kind: str,
        fmt: str,
        keyframes: list[Any],
        options: Any,
        skeleton: Any,
    ) -> Iterator[Any]:
        assert self.pool is not None
        job = None
        try:
            pair_count = len(keyframes) - 1
            if kind == "synthesize":
                header = pb.SynthesisHeader(
                    skeleton=convert.skeleton_to_proto(
                        convert.stream_skeleton(self.db, keyframes, skeleton)
                    ),
                    fps=float(self.db.fps),
                    pair_count=pair_count,
                    keyframe_count=len(keyframes),
                )
                yield pb.SynthesizeResponse(header=header)
            job = self.pool.submit(
                kind, keyframes, options, fmt, skeleton, is_active=context.is_active
            )
            if job is None:
                return  # the caller went away while queued
            context.add_callback(job.cancel)
            for ev in job.events():
                if ev[0] == "msg":
                    yield ev[1]  # already serialized by the worker
                elif ev[0] == "error":
                    _, code, field, problem = ev
                    _abort(context, RequestProblem(grpc.StatusCode[code], field, problem))
                elif ev[0] == "end":
                    info = ev[1]
                    if info.get("stopped"):
                        return
                    summary = pb.SynthesisSummary(
                        pair_count=info["pair_count"],
                        connected_pair_count=info["pair_count"] - len(info["unconnected"]),
                        unconnected_pair_indices=info["unconnected"],
                        frame_count=info["frame_count"],
                        compute_time_s=info["compute_time_s"],
                        queue_time_s=job.queue_time_s,
                    )
                    if kind == "synthesize":
                        yield pb.SynthesizeResponse(summary=summary)
                    else:
                        yield pb.ExportUsdResponse(
                            summary=pb.ExportSummary(
                                synthesis=summary,
                                byte_count=info.get("byte_count", 0),
                                format=pb.USD_FORMAT_USDA if fmt == "usda" else pb.USD_FORMAT_USDC,
                            )
                        )
        except WorkerCrashed as e:
            log.error("%s", e)
            context.abort(grpc.StatusCode.INTERNAL, f"synthesis failed: {e}")
        finally:
            if job is not None:
                job.cancel()  # no-op if it ended; stops the worker if the stream was abandoned


def _serialize_response(msg: Any) -> bytes:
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

    def load(self, index_path: str | Path, db: Any = None) -> None:
        """Open the index (in this process and in every worker), then report SERVING."""
        from dmg.index import Database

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
    index_path: str | Path, port: int = 0, **kwargs: Any
) -> Iterator[RunningServer]:
    """A loaded server on ``127.0.0.1:port`` for the duration of the block (tests, benches)."""
    rs = start_server(port, host="127.0.0.1", **kwargs)
    try:
        rs.load(index_path)
        yield rs
    finally:
        rs.stop(grace=1.0)


running_server = _running_server
