"""What the server tells its operators: Prometheus metrics, one log line per call, and an
optional OpenTelemetry tracing hook.

- :class:`ServerMetrics` holds the metrics of one server (its own registry, so several
  servers in one process, as in the tests, do not share counters). Counters and histograms
  are updated as calls run; gauges that mirror state (calls in flight, workers, cache size,
  database facts) are read when Prometheus scrapes (:class:`_LiveCollector`), so nothing
  polls. :meth:`ServerMetrics.serve` exposes them over HTTP (``dmg-server --metrics-port``).
- :meth:`ServerMetrics.call` wraps one RPC: it yields a :class:`CallRecord` the handler
  fills in (keys, pairs, connected, cached), and when the call ends, however it ends, counts
  it by method and status code and logs one line at INFO on the ``dmg.calls`` logger::

      call method=Synthesize status=OK peer=ipv4:127.0.0.1:50312 caller=- keys=10 pairs=9
      connected=9 cached=7 queue_ms=0.4 first_pair_ms=2.1 ms=85.3

  With ``--log-format json`` (:class:`JsonFormatter`) every log line is one JSON object and a
  call line carries these fields as keys.
- The caller's name: the token's name (:func:`dmg_server.auth.caller`, set by the token
  interceptor for the call), ``-`` without ``--tokens``.
- :func:`enable_otel` instruments the gRPC server with OpenTelemetry (``--otel``). The
  packages are imported only then, so tracing costs nothing when off.

Metric names (all prefixed ``dmg_``) are listed in the README ("Observability").
"""

from __future__ import annotations

import contextlib
import json
import logging
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, Any

import grpc
from prometheus_client import CollectorRegistry, Counter, Histogram, start_http_server
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric
from prometheus_client.registry import Collector

from dmg.index.fileformat import INDEX_VERSION
from dmg_server import auth

if TYPE_CHECKING:
    from dmg_server.service import DmgServicer

log = logging.getLogger(__name__)
call_log = logging.getLogger("dmg.calls")

# Seconds; from a cached pair (~0.1 ms) to a maximum-option search (tens of seconds).
LATENCY_BUCKETS_S = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0,
                     10.0, 30.0, 60.0, 300.0)


@dataclass
class CallRecord:
    """One call as logged and counted. Times in milliseconds; ``status`` a
    ``grpc.StatusCode`` name. The handler fills in what it learns; -1 / "" = not known
    (e.g. the request was refused before it was parsed)."""

    method: str
    peer: str
    caller: str = ""
    status: str = ""
    keys: int = -1
    pairs: int = -1
    connected: int = 0
    cached: int = 0
    queue_ms: float = -1.0
    first_pair_ms: float = -1.0
    ms: float = 0.0
    t0: float = field(default_factory=time.perf_counter, repr=False)
    # Set by the handler: the status a limit ended the call with, if one did.
    ended: Callable[[], grpc.StatusCode | None] = field(default=lambda: None, repr=False)
    # Set by the handler: True once the call's deadline has passed.
    expired: Callable[[], bool] = field(default=lambda: False, repr=False)

    def fields(self) -> dict[str, Any]:
        """The logged fields, in log order."""
        d = asdict(self)
        for k in ("t0", "ended", "expired"):
            d.pop(k, None)
        d["caller"] = self.caller or "-"
        order = ("method", "status", "peer", "caller", "keys", "pairs", "connected", "cached",
                 "queue_ms", "first_pair_ms", "ms")
        return {k: d[k] for k in order}

    def line(self) -> str:
        parts = []
        for k, v in self.fields().items():
            parts.append(f"{k}={v:.1f}" if isinstance(v, float) else f"{k}={v}")
        return "call " + " ".join(parts)


def _code_of(context: grpc.ServicerContext) -> grpc.StatusCode | None:
    try:
        code = context.code()
    except Exception:  # noqa: BLE001 - an older grpcio without ServicerContext.code()
        return None
    return code if isinstance(code, grpc.StatusCode) else None


class ServerMetrics:
    """The metrics of one server (see the module doc). ``servicer`` is read at scrape time."""

    def __init__(self, servicer: DmgServicer) -> None:
        self.registry = CollectorRegistry(auto_describe=True)
        r = self.registry
        self.calls = Counter("dmg_calls", "RPCs that ended, by method and gRPC status code",
                             ["method", "code"], registry=r)
        self.pair_seconds = Histogram(
            "dmg_pair_seconds", "Compute time of a synthesized (not cached) keyframe pair, s",
            buckets=LATENCY_BUCKETS_S, registry=r)
        self.queue_seconds = Histogram(
            "dmg_queue_seconds", "Time from a call's arrival until a worker started its job "
            "(admission wait + worker wait), s", buckets=LATENCY_BUCKETS_S, registry=r)
        self.first_pair_seconds = Histogram(
            "dmg_first_pair_seconds", "Time from a Synthesize call's arrival to its first pair "
            "handed to gRPC, s", buckets=LATENCY_BUCKETS_S, registry=r)
        self.call_seconds = Histogram(
            "dmg_call_seconds", "Duration of a call, by method, s", ["method"],
            buckets=LATENCY_BUCKETS_S, registry=r)
        r.register(_LiveCollector(servicer))
        self._http: Any = None

    @contextlib.contextmanager
    def call(self, method: str, context: grpc.ServicerContext) -> Iterator[CallRecord]:
        """Track one RPC (module doc). Works around generator handlers: a stream that the
        client cancels, or a limit ends, closes the generator (GeneratorExit)."""
        rec = CallRecord(method=method, peer=context.peer(), caller=auth.caller())
        try:
            yield rec
        except GeneratorExit:
            ended = rec.ended()
            rec.status = (ended.name if ended is not None else
                          "DEADLINE_EXCEEDED" if rec.expired() else "CANCELLED")
            raise
        except BaseException:
            code = _code_of(context)
            rec.status = code.name if code is not None else "INTERNAL"
            raise
        else:
            code = _code_of(context)
            if code is not None:
                rec.status = code.name
            elif not context.is_active():  # the client left; the handler stopped quietly
                ended = rec.ended()
                rec.status = (ended.name if ended is not None else
                              "DEADLINE_EXCEEDED" if rec.expired() else "CANCELLED")
            else:
                rec.status = "OK"
        finally:
            self.finish(rec)

    def finish(self, rec: CallRecord) -> None:
        rec.ms = 1000 * (time.perf_counter() - rec.t0)
        self.calls.labels(rec.method, rec.status or "UNKNOWN").inc()
        self.call_seconds.labels(rec.method).observe(rec.ms / 1000)
        call_log.info(rec.line(), extra={"call": rec.fields()})

    def first_pair(self, rec: CallRecord) -> None:
        """The call handed its first pair to gRPC now."""
        if rec.first_pair_ms < 0:
            rec.first_pair_ms = 1000 * (time.perf_counter() - rec.t0)
            self.first_pair_seconds.observe(rec.first_pair_ms / 1000)

    def queued(self, rec: CallRecord) -> None:
        """A worker started the call's job now."""
        rec.queue_ms = 1000 * (time.perf_counter() - rec.t0)
        self.queue_seconds.observe(rec.queue_ms / 1000)

    def serve(self, port: int, host: str = "127.0.0.1") -> int:
        """Expose the metrics at ``http://host:port/metrics``; the port bound."""
        host = host[1:-1] if host.startswith("[") and host.endswith("]") else host
        host = "::" if host in ("", "::", "[::]") else host
        server, _thread = start_http_server(port, addr=host, registry=self.registry)
        self._http = server
        bound = int(server.server_address[1])
        log.info("metrics on http://%s:%d/metrics", host, bound)
        return bound

    def close(self) -> None:
        if self._http is not None:
            self._http.shutdown()
            self._http.server_close()
            self._http = None


class _LiveCollector(Collector):
    """Gauges and counters kept by the server's parts, read at scrape time."""

    def __init__(self, servicer: DmgServicer) -> None:
        self.servicer = servicer

    def collect(self) -> Iterable[Metric]:
        s = self.servicer
        adm = s.admission
        yield _gauge("dmg_in_flight", "Synthesis and export calls admitted and not ended",
                     adm.in_flight())
        yield _counter("dmg_rejected", "Calls refused by admission (RESOURCE_EXHAUSTED)",
                       adm.rejected)
        c = s.cache.stats()
        yield _counter("dmg_cache_hits", "Keyframe pairs served from the pair cache", c.hits)
        yield _counter("dmg_cache_misses", "Keyframe pairs looked up and not in the cache",
                       c.misses)
        yield _counter("dmg_cache_bypassed", "Keyframe pairs of calls that bypassed the cache",
                       c.bypassed)
        yield _counter("dmg_cache_evictions", "Pairs evicted from the cache (LRU)", c.evictions)
        yield _gauge("dmg_cache_entries", "Pairs in the cache", c.entries)
        yield _gauge("dmg_cache_bytes", "Bytes held by the cache", c.bytes)
        yield _gauge("dmg_cache_max_bytes", "Bound of the cache, bytes (0: off)", c.max_bytes)
        pool = s.pool
        if pool is not None:
            st = pool.stats()
            yield _gauge("dmg_workers", "Worker processes (regular + express)",
                         st["workers"] + st["express"])
            yield _gauge("dmg_workers_busy", "Workers running a job", st["busy"])
            yield _gauge("dmg_workers_waiting", "Calls waiting for a worker", st["waiting"])
            yield _counter("dmg_worker_restarts", "Workers that died and were replaced",
                           st["restarts"])
            yield _counter("dmg_worker_recycled", "Workers replaced for their memory",
                           st["recycled"])
            yield _counter("dmg_worker_killed", "Workers killed by a backstop (a cancel "
                           "ignored, or the per-call memory limit)",
                           st["killed_overdue"] + st["killed_memory"])
            yield _counter("dmg_jobs", "Jobs the workers finished", st["jobs_done"])
        db = s.db
        if db is not None:
            yield _gauge("dmg_database_frames", "Frames in the loaded database", db.num_frames)
            yield _gauge("dmg_database_clips", "Clips in the loaded database", db.num_clips)
            yield _gauge("dmg_database_fps", "Frame rate of the database (= output rate)",
                         float(db.fps))
            yield _gauge("dmg_database_joints", "Joints of the database skeleton",
                         db.num_joints)
            info = GaugeMetricFamily("dmg_index_info", "The index file format version",
                                     labels=["version"])
            info.add_metric([str(INDEX_VERSION)], 1.0)
            yield info


def _gauge(name: str, doc: str, value: float) -> GaugeMetricFamily:
    return GaugeMetricFamily(name, doc, value=float(value))


def _counter(name: str, doc: str, value: float) -> CounterMetricFamily:
    return CounterMetricFamily(name, doc, value=float(value))


class JsonFormatter(logging.Formatter):
    """One JSON object per record: ``time`` (ISO 8601, UTC), ``level``, ``logger``,
    ``message``, the call's fields for a call line (:class:`CallRecord`) and ``exception``."""

    def format(self, record: logging.LogRecord) -> str:
        out: dict[str, Any] = {
            "time": time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(record.created))
            + f".{int(record.msecs):03d}Z",
            "level": record.levelname,
            "logger": record.name,
            "message": record.getMessage(),
        }
        call = getattr(record, "call", None)
        if isinstance(call, dict):
            out.update(call)
        if record.exc_info:
            out["exception"] = self.formatException(record.exc_info)
        return json.dumps(out, default=str)


def configure_logging(level: str = "INFO", fmt: str = "text") -> None:
    """The server's logging: ``fmt`` "text" (one line, human) or "json" (:class:`JsonFormatter`)."""
    handler = logging.StreamHandler()
    if fmt == "json":
        handler.setFormatter(JsonFormatter())
    else:
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(getattr(logging, str(level).upper(), logging.INFO))


_otel_lock = threading.Lock()


def enable_otel() -> None:
    """Trace every gRPC call with OpenTelemetry (the global instrumentor; configure the
    exporter with the standard ``OTEL_*`` environment variables and the SDK). Raises
    :class:`RuntimeError` naming the packages to install when they are missing. Call before
    the server is created."""
    with _otel_lock:
        try:
            from opentelemetry.instrumentation.grpc import (  # noqa: PLC0415 - only when asked
                GrpcInstrumentorServer,
            )
        except ImportError as e:
            raise RuntimeError(
                "--otel needs OpenTelemetry: pip install opentelemetry-sdk "
                f"opentelemetry-instrumentation-grpc ({e})"
            ) from None
        GrpcInstrumentorServer().instrument()
