"""``dmg-server``: serve a motion database over gRPC (``dmg.v1.DmgService``).

    dmg-server                         # the bandai-namco-1 dataset (fetched first if absent)
    dmg-server --data bandai-namco-2   # any registered dataset (see `dmg datasets list`)
    dmg-server --data /path/to/bvh/    # a folder of .bvh/.amc files
    dmg-server --index db.dmgidx       # an index file written by Database.save

Datasets are indexed once; the index is cached by content (``Database.open``), so the second
start only memory-maps it. The server listens at once with health NOT_SERVING (and calls
answering UNAVAILABLE), loads, starts ``--workers`` synthesis processes, then reports SERVING
and logs ``ready``. SIGTERM or SIGINT: health goes NOT_SERVING and new calls get UNAVAILABLE
while the port still answers (so probes see the drain), in-flight streams get ``--grace``
seconds to finish, then the process exits 0. A port that is taken (on any address ``--host``
names) is an error message and exit status 2, never a traceback or a half-bound server.

Security (README "Deployment"): the server listens on 127.0.0.1 unless ``--host`` says
otherwise; a non-loopback address needs TLS (``--tls-cert``/``--tls-key``, ``--tls-client-ca``
to require client certificates) or ``--insecure``, which logs a warning at every start.
``--tokens FILE`` requires ``authorization: Bearer TOKEN`` on every call but health;
``dmg-server tokens add NAME --tokens FILE`` issues a token (:mod:`dmg_server.auth`).

Limits (README "Limits"): ``--max-call-s``, ``--idle-timeout-s``, ``--stall-s``,
``--max-frames``, ``--max-call-mb``, ``--max-per-peer``, ``--max-heavy``, ``--heavy-budget``,
``--kill-after-s``, ``--express-workers``, ``--express-budget``, ``--express-frames``,
``--max-express``, ``--bulk-nice``, ``--recycle-mb``, ``--queue-wait-s``, ``--max-queued``.
"""

from __future__ import annotations

import argparse
import ipaddress
import logging
import os
import signal
import socket
import sys
import tempfile
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from types import FrameType
from typing import Any

import grpc
from grpc_health.v1 import health_pb2_grpc

from dmg import __version__
from dmg.index import Database
from dmg.io import datasets
from dmg_server import auth
from dmg_server.limits import Limits
from dmg_server.metrics import configure_logging, enable_otel
from dmg_server.service import DEFAULT_CACHE_MB, start_server

log = logging.getLogger("dmg.server")

DEFAULT_DATASET = "bandai-namco-1"


def index_path_of(db: Database) -> str:
    """The index file behind a memory-mapped database, so workers can map the same file;
    a database held in memory is saved to a temporary index first."""
    name = getattr(db.features, "filename", None)
    if name:
        return str(name)
    fd, tmp = tempfile.mkstemp(prefix="dmg-server-", suffix=".dmgidx")
    os.close(fd)
    db.save(tmp)
    return tmp


def open_database(index: str | None, data: str | None) -> tuple[Database, str]:
    """``(database, index file path)`` for the command-line choice."""
    if index:
        return Database.load(index), str(index)
    name = data or DEFAULT_DATASET
    folder = Path(name)
    if not folder.is_dir():
        log.info("locating dataset %s", name)
        folder = datasets.fetch(name)
    log.info("opening %s (indexed once, then cached)", folder)
    db = Database.open([folder])
    return db, index_path_of(db)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="dmg-server", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--version", action="version", version=f"dmg-server {__version__}")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--index", help="index file (.dmgidx) to serve")
    src.add_argument(
        "--data",
        help=f"registered dataset name or a folder of motion files (default {DEFAULT_DATASET})",
    )
    p.add_argument("--port", type=int, default=50051, help="port (default 50051; 0 = any free)")
    add_security_flags(p)
    p.add_argument(
        "--workers", type=int, default=os.cpu_count() or 1,
        help="synthesis worker processes (default: one per core)",
    )
    p.add_argument(
        "--max-concurrent", type=int, default=None,
        help="synthesis calls in flight at once; beyond it RESOURCE_EXHAUSTED (default 2x workers)",
    )
    p.add_argument(
        "--grace", type=float, default=10.0,
        help="seconds in-flight streams get to finish on SIGTERM (default 10)",
    )
    d = Limits()
    lim = p.add_argument_group("limits (README \"Limits\")")
    lim.add_argument("--max-call-s", type=float, default=d.max_call_s,
                     help="longest a call may run, then DEADLINE_EXCEEDED "
                          f"(default {d.max_call_s:g})")
    lim.add_argument("--idle-timeout-s", type=float, default=d.idle_timeout_s,
                     help="longest a client may leave a response message untaken, then "
                          f"DEADLINE_EXCEEDED (default {d.idle_timeout_s:g})")
    lim.add_argument("--stall-s", type=float, default=d.stall_s,
                     help="a call whose client left a message untaken this long gives its slot "
                          f"and worker to waiting calls (default {d.stall_s:g})")
    lim.add_argument("--max-frames", type=int, default=d.max_frames,
                     help=f"frames per call: key span x fps (default {d.max_frames})")
    lim.add_argument("--max-call-mb", type=float, default=d.max_call_mb,
                     help="memory per call, estimated up front and watched "
                          f"(default {d.max_call_mb:g})")
    lim.add_argument("--max-per-peer", type=int, default=0,
                     help="calls in flight per client connection "
                          "(default --max-concurrent minus 1)")
    lim.add_argument("--max-heavy", type=int, default=0,
                     help="calls over --heavy-budget at once (default half the workers)")
    lim.add_argument("--heavy-budget", type=int, default=d.heavy_budget,
                     help="search budget pairs x k x b x max_iterations above which a call is "
                          f"heavy (default {d.heavy_budget})")
    lim.add_argument("--kill-after-s", type=float, default=d.kill_after_s,
                     help="a cancelled job still running this long gets its worker killed "
                          f"(default {d.kill_after_s:g})")
    lim.add_argument("--express-workers", type=int, default=d.express_workers,
                     help="worker processes on top of --workers reserved for express calls "
                          f"(cheap Synthesize calls; default {d.express_workers})")
    lim.add_argument("--express-budget", type=int, default=d.express_budget,
                     help="search budget up to which a Synthesize call is express "
                          f"(default {d.express_budget})")
    lim.add_argument("--express-frames", type=int, default=d.express_frames,
                     help=f"frames up to which a Synthesize call is express "
                          f"(default {d.express_frames})")
    lim.add_argument("--max-express", type=int, default=0,
                     help="express calls admitted beyond --max-concurrent "
                          "(default twice --express-workers)")
    lim.add_argument("--bulk-nice", type=int, default=d.bulk_nice,
                     help="nice increment of the regular workers, so express work and the "
                          f"server process come first on a busy machine (default {d.bulk_nice})")
    lim.add_argument("--queue-wait-s", type=float, default=d.queue_wait_s,
                     help="longest a call waits for a slot, in arrival order, before "
                          f"RESOURCE_EXHAUSTED; 0 refuse at once (default {d.queue_wait_s:g})")
    lim.add_argument("--max-queued", type=int, default=0,
                     help="calls waiting for a slot at once (default 4x --max-concurrent)")
    lim.add_argument("--recycle-mb", type=float, default=d.recycle_mb,
                     help="a worker keeping this much private memory over its start after a "
                          f"job is replaced by a fresh one; 0 never (default {d.recycle_mb:g})")
    p.add_argument("--log-level", default="INFO", help="DEBUG, INFO, WARNING (default INFO)")
    obs = p.add_argument_group("observability and cache (README \"Observability\")")
    obs.add_argument("--metrics-port", type=int, default=None,
                     help="serve Prometheus metrics at http://HOST:PORT/metrics, HOST the "
                          "--host address (default: off)")
    obs.add_argument("--log-format", choices=("text", "json"), default="text",
                     help="log lines as text or as one JSON object each (default text)")
    obs.add_argument("--otel", action="store_true",
                     help="trace calls with OpenTelemetry (needs opentelemetry-sdk and "
                          "opentelemetry-instrumentation-grpc; configure with OTEL_* variables)")
    obs.add_argument("--cache-mb", type=float, default=DEFAULT_CACHE_MB,
                     help="bound of the pair cache, MiB; 0 turns it off "
                          f"(default {DEFAULT_CACHE_MB:g})")
    return p


def add_security_flags(p: argparse.ArgumentParser) -> None:
    """Binding, TLS and tokens (README "Deployment")."""
    sec = p.add_argument_group("security (README \"Deployment\")")
    sec.add_argument("--host", default="127.0.0.1",
                     help="address to bind (default 127.0.0.1, this machine only; '[::]' or "
                          "'0.0.0.0' for every interface needs TLS or --insecure)")
    sec.add_argument("--tls-cert", metavar="PEM", help="server certificate chain (TLS)")
    sec.add_argument("--tls-key", metavar="PEM", help="private key of --tls-cert")
    sec.add_argument("--tls-client-ca", metavar="PEM",
                     help="CA bundle of client certificates; given, every client must present "
                          "one it signed (mTLS)")
    sec.add_argument("--tokens", metavar="FILE",
                     help="token file (hashes and names; 'dmg-server tokens add NAME --tokens "
                          "FILE'): calls need 'authorization: Bearer TOKEN', health excepted")
    sec.add_argument("--insecure", action="store_true",
                     help="allow plaintext on a non-loopback --host (a warning at every start)")
    sec.add_argument("--health-port", type=int, default=0,
                     help="also serve the gRPC health service alone, in plaintext without "
                          "tokens, on this port of --host: for probes that speak neither TLS "
                          "nor tokens (Kubernetes' grpc probe); 0 none (default)")
    sec.add_argument("--max-connection-age-s", type=float, default=0.0,
                     help="close client connections after this long (calls in flight finish), "
                          "so clients balancing over a DNS name re-resolve it and find replicas "
                          "an autoscaler added; 0 never (default)")


class SecurityError(ValueError):
    """The security flags do not make a safe (or complete) configuration."""


def is_loopback(host: str) -> bool:
    """Whether every address ``host`` names is a loopback address (False when it names none)."""
    bare = host[1:-1] if host.startswith("[") and host.endswith("]") else host
    try:
        infos = socket.getaddrinfo(bare, None, type=socket.SOCK_STREAM)
    except (socket.gaierror, UnicodeError):
        return False
    addrs = {str(i[4][0]).split("%")[0] for i in infos}
    return bool(addrs) and all(ipaddress.ip_address(a).is_loopback for a in addrs)


def _read(path: str, flag: str) -> bytes:
    try:
        return Path(path).read_bytes()
    except OSError as e:
        raise SecurityError(f"{flag} {path}: {e.strerror}") from None


def server_security(
    args: argparse.Namespace,
) -> tuple[grpc.ServerCredentials | None, list[grpc.ServerInterceptor], list[tuple[str, Any]]]:
    """``(credentials, interceptors, server options)`` for the security flags; refuses (with
    :class:`SecurityError`) plaintext on a non-loopback address without ``--insecure``."""
    if bool(args.tls_cert) != bool(args.tls_key):
        raise SecurityError("--tls-cert and --tls-key go together")
    if args.tls_client_ca and not args.tls_cert:
        raise SecurityError("--tls-client-ca (mTLS) needs --tls-cert and --tls-key")
    creds = None
    if args.tls_cert:
        ca = _read(args.tls_client_ca, "--tls-client-ca") if args.tls_client_ca else None
        creds = grpc.ssl_server_credentials(
            [(_read(args.tls_key, "--tls-key"), _read(args.tls_cert, "--tls-cert"))],
            root_certificates=ca, require_client_auth=ca is not None,
        )
    local = is_loopback(args.host)
    if creds is None and not local and not args.insecure:
        raise SecurityError(
            f"refusing to serve plaintext on {args.host}, which is reachable from other "
            "machines: give --tls-cert and --tls-key (and --tokens), or --insecure to serve "
            "plaintext anyway on a network you trust"
        )
    interceptors: list[grpc.ServerInterceptor] = []
    if args.tokens:
        try:
            interceptors.append(auth.TokenInterceptor(auth.TokenStore(args.tokens)))
        except auth.TokenFileError as e:
            raise SecurityError(str(e)) from None
    if args.insecure and creds is None:
        log.warning("--insecure: serving plaintext on %s; anyone on the network can read the "
                    "traffic%s", args.host,
                    " and the tokens" if args.tokens else " and call the server (no --tokens)")
    elif creds is not None and not args.tokens and not args.tls_client_ca and not local:
        log.warning("TLS without --tokens or --tls-client-ca: anyone who reaches %s can call it",
                    args.host)
    log.info("security: %s, %s", (
        "TLS, client certificates required" if args.tls_client_ca else
        "TLS" if creds is not None else "plaintext"),
        f"{len(interceptors[0].store)} token(s) in {args.tokens}" if interceptors else "no tokens")
    options: list[tuple[str, Any]] = []
    if args.max_connection_age_s > 0:
        # The grace is the longest a call may run, so an aged connection never cuts one off.
        options += [("grpc.max_connection_age_ms", int(args.max_connection_age_s * 1000)),
                    ("grpc.max_connection_age_grace_ms", int((args.max_call_s + 1) * 1000))]
    return creds, interceptors, options


def start_health_server(health: Any, host: str, port: int) -> grpc.Server:
    """A second listener with only the health service (the state ``health`` holds, so it
    drains with the main port). It carries no data, so plaintext on any address is fine."""
    server = grpc.server(ThreadPoolExecutor(max_workers=4, thread_name_prefix="dmg-health"))
    health_pb2_grpc.add_HealthServicer_to_server(health, server)
    try:
        got = server.add_insecure_port(f"{host}:{port}")
    except RuntimeError:
        got = 0
    if got == 0:
        server.stop(None)
        raise OSError(f"cannot listen on {host}:{port} (--health-port): the address is in use "
                      "or not available")
    server.start()
    log.info("health (plaintext, no token) on %s:%d", host, got)
    return server


def limits_of(args: argparse.Namespace) -> Limits:
    return Limits(
        max_concurrent=args.max_concurrent or 0, max_per_peer=args.max_per_peer,
        max_heavy=args.max_heavy, heavy_budget=args.heavy_budget, max_call_s=args.max_call_s,
        idle_timeout_s=args.idle_timeout_s, stall_s=args.stall_s, max_frames=args.max_frames,
        max_call_mb=args.max_call_mb, kill_after_s=args.kill_after_s,
        express_workers=args.express_workers, express_budget=args.express_budget,
        express_frames=args.express_frames, max_express=args.max_express,
        bulk_nice=args.bulk_nice, recycle_mb=args.recycle_mb,
        queue_wait_s=args.queue_wait_s, max_queued=args.max_queued,
    )


def install_signal_handlers(stop: threading.Event) -> None:
    """SIGTERM and SIGINT set ``stop`` in this process only. A process forked from this one
    (a library's process pool) inherits the handlers; there they restore the default action
    and re-raise, so the child dies as it should instead of "draining" a server it is not."""
    owner = os.getpid()

    def on_signal(signum: int, _frame: FrameType | None) -> None:
        if os.getpid() != owner:
            signal.signal(signum, signal.SIG_DFL)
            os.kill(os.getpid(), signum)
            return
        log.info("received %s: draining", signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["tokens"]:
        return auth.main(argv[1:])
    args = build_parser().parse_args(argv)
    configure_logging(args.log_level, args.log_format)
    if args.otel:
        try:
            enable_otel()
        except RuntimeError as e:
            log.error("%s", e)
            return 2
    stop = threading.Event()
    install_signal_handlers(stop)
    try:
        creds, interceptors, options = server_security(args)
    except SecurityError as e:
        log.error("%s", e)
        return 2
    try:
        rs = start_server(
            args.port, host=args.host, workers=max(1, args.workers), limits=limits_of(args),
            credentials=creds, interceptors=interceptors, options=options,
            cache_mb=args.cache_mb, metrics_port=args.metrics_port,
        )
    except OSError as e:
        log.error("%s", e)
        return 2
    probes = None
    try:
        if args.health_port:
            probes = start_health_server(rs.health, args.host, args.health_port)
    except OSError as e:
        log.error("%s", e)
        rs.stop(grace=0)
        return 2
    try:
        db, index_path = open_database(args.index, args.data)
        rs.load(index_path, db)
    except Exception as e:  # noqa: BLE001 - report and exit non-zero, never a traceback wall
        log.error("cannot load the database: %s", e)
        rs.stop(grace=0)
        if probes is not None:
            probes.stop(None)
        return 1
    log.info(
        "ready: dmg.v1.DmgService on %s:%d (%d workers, at most %d concurrent synthesis calls)",
        args.host, rs.port, rs.workers, rs.servicer.max_concurrent,
    )
    while not stop.wait(1.0):
        pass
    rs.stop(grace=args.grace)
    if probes is not None:
        probes.stop(None)
    log.info("stopped")
    return 0


if __name__ == "__main__":
    sys.exit(main())
