"""Typed Python client of ``dmg.v1.DmgService``.

    from dmg_clients.client import DmgClient
    from dmg.synthesis import Keyframe, SynthesisOptions

    with DmgClient("localhost:50051") as client:
        info = client.describe()
        keys = [Keyframe(0.0, clip="dataset-1_walk_normal_001", frame=0),
                Keyframe(2.0, clip="dataset-1_walk_normal_001", frame=60)]
        for event in client.synthesize(keys, SynthesisOptions(k=16)):
            ...                      # StreamHeader, then PairEvent per pair, then StreamSummary
        motion = client.synthesize_motion(keys).motion   # the whole result as a dmg Motion
        usd = client.export_usd(keys, fmt="usda")         # file bytes

Secure servers and several replicas (README "Deployment")::

    DmgClient("dmg.studio.svc.cluster.local:50051", tls_ca="ca.pem", token_file="token")
    DmgClient("dns:///dmg.anim.svc.cluster.local:50051", tls_ca="ca.pem")   # every replica
    DmgClient("10.0.0.5:50051,10.0.0.6:50051")                              # several addresses

``tls_ca`` (a CA bundle; ``tls=True`` for the system's roots) turns TLS on, ``client_cert`` /
``client_key`` add a client certificate (mTLS); the token comes from ``token``, else
``token_file``, else the ``DMG_TOKEN`` environment variable, and is sent as
``authorization: Bearer``. The channel balances calls over every address the target names
with gRPC's own ``round_robin`` policy, and its service config (:func:`service_config`) makes
gRPC retry a call refused UNAVAILABLE or RESOURCE_EXHAUSTED (honouring the server's
``grpc-retry-pushback-ms``) on another replica. gRPC retries a server-streaming call only
until its first response arrives; a ``Synthesize`` stream that breaks later with UNAVAILABLE
(its replica died) is resumed by this client: it sends the same request again, checks the
new header against the first and skips the pairs it already delivered. Same request and
seed give the same frames on every replica of the same index, so the caller sees each pair
once and bit-exact; the cost is that the new replica computes the delivered pairs again.

Calls raise :class:`DmgRpcError` (``code``, ``field``, ``details``) instead of bare
``grpc.RpcError``; ``field`` comes from the status's ``google.rpc.BadRequest`` (or, from older
servers, the ``dmg-field`` trailer) and is spelt as in a keys file (``keyframes[2].clip``).
Arrays follow the library's conventions: metres, Y-up, quaternions w-first.
"""

from __future__ import annotations

import ipaddress
import json
import logging
import os
import socket
import time
from collections.abc import AsyncIterator, Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import grpc
import numpy as np
from google.rpc import error_details_pb2
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_status import rpc_status
from numpy.typing import NDArray

from dmg import wire
from dmg.motion.skeleton import Motion, Skeleton
from dmg.synthesis import Keyframe, Segment, SynthesisOptions, concatenate
from dmg.synthesis.diagnostics import PairDiagnostics
from dmg.v1 import dmg_pb2 as pb
from dmg.v1 import dmg_pb2_grpc as pb_grpc
from dmg.wire import keyframe_to_proto, options_to_proto

log = logging.getLogger(__name__)

MAX_MESSAGE_BYTES = 64 * 1024 * 1024
TOKEN_ENV = "DMG_TOKEN"
SERVICE = "dmg.v1.DmgService"
#: Resumes of one broken ``Synthesize`` stream before its UNAVAILABLE reaches the caller.
MAX_RESUMES = 3
KEEPALIVE_S = 10.0  # ping interval and timeout while a call is open (a hung replica)
FIELD_METADATA_KEY = "dmg-field"
_USD_FORMATS = {"usdc": pb.USD_FORMAT_USDC, "usda": pb.USD_FORMAT_USDA}


class DmgRpcError(RuntimeError):
    """A failed call: ``code`` (``grpc.StatusCode``), ``details`` (server message) and, for
    INVALID_ARGUMENT / NOT_FOUND, the offending request ``field`` (e.g. ``keyframes[2].time_s``)."""

    def __init__(self, code: grpc.StatusCode, details: str, field: str = "") -> None:
        super().__init__(f"{code.name}: {details}")
        self.code = code
        self.details = details
        self.field = field

    @classmethod
    def from_rpc_error(cls, err: grpc.RpcError) -> DmgRpcError:
        code = err.code() if hasattr(err, "code") else grpc.StatusCode.UNKNOWN
        details = (err.details() if hasattr(err, "details") else "") or ""
        return cls(code, details, _error_field(err))


def _error_field(err: grpc.RpcError) -> str:
    """The offending field of a failed call: the first ``google.rpc.BadRequest`` field
    violation in the status details, else the ``dmg-field`` trailer (servers before
    BadRequest), else empty."""
    if not hasattr(err, "trailing_metadata"):
        return ""
    try:
        status = rpc_status.from_call(err)  # sync and grpc.aio errors alike
    except ValueError:  # details inconsistent with the status: ignore them
        status = None
    for detail in status.details if status is not None else ():
        if detail.Is(error_details_pb2.BadRequest.DESCRIPTOR):
            bad = error_details_pb2.BadRequest()
            detail.Unpack(bad)
            if bad.field_violations:
                return str(bad.field_violations[0].field)
    for key, value in err.trailing_metadata() or ():
        if key == FIELD_METADATA_KEY:
            return str(value)
    return ""


@dataclass(frozen=True)
class ClipInfo:
    name: str
    global_start_frame: int
    frame_count: int
    labels: dict[str, str]
    bone_length_variant: int
    rig_index: int = 0  # into DatabaseInfo.rigs


@dataclass
class RigInfo:
    """One rig the database's clips were recorded on (``DescribeDatabase``'s ``rigs``):
    ``skeleton`` as recorded, metres, Y-up (keys may be sent on it as ``skeleton=``)."""

    name: str
    joint_count: int
    source: str
    clip_count: int
    skeleton: Skeleton


@dataclass
class DatabaseInfo:
    """What ``DescribeDatabase`` answers. ``skeleton`` is the reference skeleton (metres)."""

    skeleton: Skeleton
    fps: float
    frame_count: int
    clip_count: int
    clips: list[ClipInfo]
    label_values: dict[str, list[str]]
    bone_length_offsets: NDArray[np.float64]  # (S, J, 3) metres
    rigs: list[RigInfo] = field(default_factory=list)

    def clip(self, name: str) -> ClipInfo:
        for c in self.clips:
            if c.name == name:
                return c
        raise KeyError(f"unknown clip {name!r}")


@dataclass
class StreamHeader:
    skeleton: Skeleton
    fps: float
    pair_count: int
    keyframe_count: int
    received_at: float  # time.time() on arrival, seconds


@dataclass
class PairEvent:
    """One resolved keyframe pair: ``local_rotations (F, J, 4)`` w-first, ``root_positions
    (F, 3)`` metres, frames ``start_frame .. start_frame + F - 1`` of the output timeline."""

    pair_index: int
    start_frame: int
    local_rotations: NDArray[np.float32]
    root_positions: NDArray[np.float32]
    connected: bool
    diagnostics: PairDiagnostics
    compute_time_s: float
    received_at: float  # time.time() on arrival, seconds

    @property
    def num_frames(self) -> int:
        return int(self.local_rotations.shape[0])

    def segment(self, skeleton: Skeleton, fps: float) -> Segment:
        """The pair as a library :class:`Segment` (frames on ``skeleton`` at ``fps``)."""
        motion = Motion(
            skeleton=skeleton,
            local_rotations=self.local_rotations,
            root_positions=self.root_positions,
            fps=fps,
            name=f"pair{self.pair_index}",
        )
        return Segment(
            pair_index=self.pair_index,
            start_frame=self.start_frame,
            motion=motion,
            connected=self.connected,
            diagnostics=self.diagnostics,
        )


@dataclass
class StreamSummary:
    pair_count: int
    connected_pair_count: int
    unconnected_pair_indices: list[int]
    frame_count: int
    compute_time_s: float
    queue_time_s: float
    received_at: float


@dataclass
class ExportProgress:
    pair_index: int
    pair_count: int
    connected: bool
    frame_count: int
    diagnostics: PairDiagnostics
    compute_time_s: float
    received_at: float


@dataclass
class SynthesisResult:
    motion: Motion
    pairs: list[PairEvent]
    header: StreamHeader
    summary: StreamSummary | None = None
    resumes: int = 0  # times the stream broke (a replica died) and resumed on another

    @property
    def unconnected(self) -> list[int]:
        return [p.pair_index for p in self.pairs if not p.connected]


StreamEvent = StreamHeader | PairEvent | StreamSummary


# --------------------------------------------------------------------------------------------
# Client


class _StreamingCall(Protocol):
    """What a server-streaming call of ``grpc`` offers (grpc ships no type stubs)."""

    def cancel(self) -> bool: ...

    def __iter__(self) -> Iterator[pb.SynthesizeResponse]: ...


class SynthesisStream:
    """Iterator over the events of one ``Synthesize`` request; :meth:`cancel` ends it early.

    A call that breaks with UNAVAILABLE after it delivered something is resumed (module doc):
    ``resumes`` counts how often."""

    def __init__(
        self, start: Callable[[float | None], _StreamingCall], timeout: float | None = None,
        max_resumes: int = MAX_RESUMES,
    ) -> None:
        self._start = start
        self._state = _Resume(timeout, max_resumes)
        self._call = start(self._state.remaining())
        self.header: StreamHeader | None = None

    @property
    def resumes(self) -> int:
        return self._state.resumes

    def cancel(self) -> None:
        self._state.cancelled = True
        self._call.cancel()

    def __iter__(self) -> Iterator[StreamEvent]:
        st = self._state
        while True:
            got = False
            try:
                for msg in self._call:
                    got = True
                    event = _event(msg, time.time())
                    if event is None or not st.accept(event):
                        continue
                    if isinstance(event, StreamHeader):
                        self.header = event
                    yield event
                return
            except grpc.RpcError as e:
                if not st.may_resume(e, got or st.header is not None):
                    raise DmgRpcError.from_rpc_error(e) from None
            self._call = self._start(st.remaining())


def _event(msg: pb.SynthesizeResponse, now: float) -> StreamEvent | None:
    """One ``SynthesizeResponse`` as a client event (None for a kind this client ignores)."""
    which = msg.WhichOneof("message")
    if which == "header":
        h = msg.header
        return StreamHeader(
            wire.skeleton_from_proto(h.skeleton), h.fps, h.pair_count, h.keyframe_count, now
        )
    if which == "pair":
        p = msg.pair
        lrot, rpos = wire.pair_arrays(p)
        return PairEvent(
            p.pair_index, p.start_frame, lrot, rpos, p.connected,
            wire.pair_diagnostics_from_proto(p.pair_diagnostics), p.compute_time_s, now,
        )
    if which == "summary":
        return _summary(msg.summary, now)
    return None


def _summary(s: pb.SynthesisSummary, now: float) -> StreamSummary:
    return StreamSummary(
        s.pair_count, s.connected_pair_count, list(s.unconnected_pair_indices), s.frame_count,
        s.compute_time_s, s.queue_time_s, now,
    )


def _database_info(r: pb.DescribeDatabaseResponse) -> DatabaseInfo:
    """A ``DescribeDatabaseResponse`` as a :class:`DatabaseInfo`."""
    skeleton = wire.skeleton_from_proto(r.skeleton)
    j = skeleton.num_joints
    variants = np.array(
        [np.asarray(v.rest_offsets, np.float64).reshape(j, 3) for v in r.bone_length_variants]
    ).reshape(-1, j, 3)
    return DatabaseInfo(
        skeleton=skeleton,
        fps=r.fps,
        frame_count=r.frame_count,
        clip_count=r.clip_count,
        clips=[
            ClipInfo(c.name, c.global_start_frame, c.frame_count, dict(c.labels),
                     c.bone_length_variant, c.rig_index)
            for c in r.clips
        ],
        label_values={k: list(v.values) for k, v in r.label_values.items()},
        bone_length_offsets=variants,
        rigs=[
            RigInfo(g.name, g.joint_count, g.source, g.clip_count,
                    wire.skeleton_from_proto(g.skeleton))
            for g in r.rigs
        ],
    )


def _request(
    keyframes: Sequence[Keyframe],
    options: SynthesisOptions | None,
    skeleton: Skeleton | None,
    joint_map: Mapping[str, Any] | None = None,
) -> pb.SynthesizeRequest:
    req = pb.SynthesizeRequest(
        keyframes=[keyframe_to_proto(k) for k in keyframes], options=options_to_proto(options)
    )
    if skeleton is not None:
        req.pose_skeleton.CopyFrom(wire.skeleton_to_proto(skeleton))
    wire.joint_map_to_proto(joint_map or {}, req.joint_map)
    return req


class _Collector:
    """The events of one stream, gathered into a :class:`SynthesisResult`."""

    def __init__(self, on_event: Callable[[StreamEvent], None] | None) -> None:
        self.on_event = on_event
        self.header: StreamHeader | None = None
        self.pairs: list[PairEvent] = []
        self.summary: StreamSummary | None = None

    def add(self, ev: StreamEvent) -> None:
        if self.on_event is not None:
            self.on_event(ev)
        if isinstance(ev, StreamHeader):
            self.header = ev
        elif isinstance(ev, PairEvent):
            self.pairs.append(ev)
        elif isinstance(ev, StreamSummary):
            self.summary = ev

    def result(self) -> SynthesisResult:
        if self.header is None or not self.pairs:
            raise DmgRpcError(grpc.StatusCode.UNKNOWN, "the stream ended without frames")
        return SynthesisResult(
            assemble_motion(self.header, self.pairs), self.pairs, self.header, self.summary
        )


def service_config(max_attempts: int = 5) -> dict[str, Any]:
    """The channel's gRPC service config: ``round_robin`` over every address of the target,
    and a retry policy for UNAVAILABLE (a replica down or draining) and RESOURCE_EXHAUSTED
    (a replica full; it sends ``grpc-retry-pushback-ms``, which gRPC waits instead of the
    backoff). gRPC caps ``max_attempts`` at 5 and retries a call only before it has received
    a response (for a stream: before its first message), within the call's deadline; retry
    throttling stops retries when most calls fail (every replica down or full)."""
    return {
        "loadBalancingConfig": [{"round_robin": {}}],
        "methodConfig": [{
            "name": [{"service": SERVICE}],
            "retryPolicy": {
                "maxAttempts": max_attempts,
                "initialBackoff": "0.1s",
                "maxBackoff": "2s",
                "backoffMultiplier": 2,
                "retryableStatusCodes": ["UNAVAILABLE", "RESOURCE_EXHAUSTED"],
            },
        }],
        "retryThrottling": {"maxTokens": 20, "tokenRatio": 0.2},
    }


def _split_host_port(address: str) -> tuple[str, str]:
    host, sep, port = address.strip().rpartition(":")
    if not sep or not port.isdigit() or not host:
        raise ValueError(f"address {address!r} is not HOST:PORT")
    return (host[1:-1] if host.startswith("[") and host.endswith("]") else host), port


def channel_target(target: str | Sequence[str]) -> tuple[str, str | None]:
    """``(gRPC target, TLS name)`` for ``target``: one ``host:port`` or a gRPC target URI
    (``dns:///name:port``, ``ipv4:...``) as is; several addresses (a sequence, or one string
    with commas) as one ``ipv4:``/``ipv6:`` target that ``round_robin`` spreads calls over.
    Names among several addresses are resolved once, here (use ``dns:///`` for a name whose
    addresses change); the TLS name is then the first name given (the servers' certificates
    must carry it), None when the addresses were given as IP literals or the target is one."""
    items = [target] if isinstance(target, str) else list(target)
    if len(items) == 1 and "," not in items[0]:
        return items[0].strip(), None
    addresses = [a for item in items for a in item.split(",") if a.strip()]
    if not addresses:
        raise ValueError("no server address given")
    v4: list[str] = []
    v6: list[str] = []
    tls_name = None
    for a in addresses:
        host, port = _split_host_port(a)
        try:
            ip = ipaddress.ip_address(host)
            found = {ip.version: str(ip)}
        except ValueError:
            tls_name = tls_name or host
            try:
                infos = socket.getaddrinfo(host, int(port), type=socket.SOCK_STREAM)
            except socket.gaierror as e:
                raise ValueError(f"cannot resolve {host}: {e}") from None
            found = {}
            for info in infos:
                found.setdefault(6 if info[0] == socket.AF_INET6 else 4, str(info[4][0]))
        if 4 in found:
            v4.append(f"{found[4]}:{port}")
        if 6 in found:
            v6.append(f"[{found[6]}]:{port}")
    # One target holds one address family: IPv4 when every server has an IPv4 address.
    if len(v4) == len(addresses):
        return "ipv4:" + ",".join(v4), tls_name
    if len(v6) == len(addresses):
        return "ipv6:" + ",".join(v6), tls_name
    raise ValueError("several addresses must all be IPv4 or all be IPv6")


def load_token(token: str | None = None, token_file: str | os.PathLike[str] | None = None) -> str:
    """The bearer token: ``token``, else the first line of ``token_file``, else the
    ``DMG_TOKEN`` environment variable, else "" (no token)."""
    if token:
        return token.strip()
    if token_file:
        try:
            text = Path(token_file).expanduser().read_text(encoding="utf-8")
        except OSError as e:
            raise ValueError(f"cannot read the token file {token_file}: {e.strerror}") from None
        first = text.strip().splitlines()[0].strip() if text.strip() else ""
        if not first:
            raise ValueError(f"the token file {token_file} is empty")
        return first
    return os.environ.get(TOKEN_ENV, "").strip()


def _read_pem(path: str | os.PathLike[str] | bytes | None, what: str) -> bytes | None:
    if path is None or isinstance(path, bytes):
        return path
    try:
        return Path(path).expanduser().read_bytes()
    except OSError as e:
        raise ValueError(f"cannot read the {what} {path}: {e.strerror}") from None


@dataclass(frozen=True)
class _ChannelSpec:
    """Everything a channel needs, shared by the sync and the asyncio client."""

    target: str
    options: list[tuple[str, Any]]
    credentials: grpc.ChannelCredentials | None
    metadata: tuple[tuple[str, str], ...]

    def open(self, api: Any) -> Any:
        """The channel from ``api``, ``grpc`` or ``grpc.aio`` (the same two functions)."""
        if self.credentials is not None:
            return api.secure_channel(self.target, self.credentials, options=self.options)
        return api.insecure_channel(self.target, options=self.options)


def _channel_spec(
    target: str | Sequence[str], *, tls: bool, tls_ca: Any, client_cert: Any, client_key: Any,
    tls_server_name: str | None, token: str | None, token_file: Any, retries: bool,
    keepalive_s: float,
) -> _ChannelSpec:
    grpc_target, name = channel_target(target)
    options: list[tuple[str, Any]] = [
        ("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
        ("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
        # While a call is open, ping the server every keepalive_s and drop the connection if
        # no answer comes within as long: a hung replica (a lost node, a frozen process)
        # then breaks the stream with UNAVAILABLE, which is resumed elsewhere, instead of
        # the caller waiting for its deadline. Servers accept pings every second.
        ("grpc.keepalive_time_ms", int(keepalive_s * 1000)),
        ("grpc.keepalive_timeout_ms", int(keepalive_s * 1000)),
        ("grpc.http2.max_pings_without_data", 0),
        ("grpc.http2.min_time_between_pings_ms", int(keepalive_s * 1000)),
        # An unanswered ping of any kind ends the transport too (keepalive_timeout_ms alone
        # does not fire once a flow-control ping is outstanding, checked on grpcio 1.86).
        ("grpc.http2.ping_timeout_ms", int(keepalive_s * 1000)),
        ("grpc.enable_retries", 1 if retries else 0),
        ("grpc.service_config", json.dumps(service_config() if retries else {
            "loadBalancingConfig": [{"round_robin": {}}]})),
        # Ours is the config: a DNS TXT record must not replace it.
        ("grpc.service_config_disable_resolution", 1),
    ]
    if bool(client_cert) != bool(client_key):
        raise ValueError("client_cert and client_key go together (mTLS)")
    creds = None
    if tls or tls_ca is not None or client_cert is not None:
        creds = grpc.ssl_channel_credentials(
            root_certificates=_read_pem(tls_ca, "CA bundle"),
            private_key=_read_pem(client_key, "client key"),
            certificate_chain=_read_pem(client_cert, "client certificate"),
        )
        if tls_server_name or name:
            options.append(("grpc.ssl_target_name_override", tls_server_name or name))
    bearer = load_token(token, token_file)
    if bearer and creds is None and not _is_local(grpc_target):
        log.warning("sending a token to %s without TLS: anyone on the way can read it",
                    grpc_target)
    metadata = (("authorization", f"Bearer {bearer}"),) if bearer else ()
    return _ChannelSpec(grpc_target, options, creds, metadata)


def _is_local(target: str) -> bool:
    """Whether the (first) host of a gRPC target is this machine."""
    t = target.split("///")[-1].removeprefix("ipv4:").removeprefix("ipv6:").split(",")[0]
    host = t.rpartition(":")[0].strip("[]") if ":" in t else t
    return host == "localhost" or _loopback_literal(host)


def _loopback_literal(host: str) -> bool:
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class _Resume:
    """The state of one ``Synthesize`` request across its resumed calls: the first header,
    the next pair the caller expects, and the absolute deadline."""

    def __init__(self, timeout: float | None, max_resumes: int) -> None:
        self.deadline = None if timeout is None else time.monotonic() + timeout
        self.header: StreamHeader | None = None
        self.next_pair = 0
        self.resumes = 0
        self.max_resumes = max_resumes
        self.cancelled = False

    def remaining(self) -> float | None:
        return None if self.deadline is None else max(0.0, self.deadline - time.monotonic())

    def may_resume(self, err: grpc.RpcError, got_message: bool) -> bool:
        """Whether to resume after ``err``: the stream had delivered something (gRPC retries
        calls that had not), the replica went away (UNAVAILABLE), time and resumes are left."""
        code = err.code() if hasattr(err, "code") else None
        ok = (got_message and code == grpc.StatusCode.UNAVAILABLE and not self.cancelled
              and self.resumes < self.max_resumes
              and (self.deadline is None or self.remaining() or 0) > 0)
        if ok:
            self.resumes += 1
            log.warning("the stream broke after %d pair(s) (%s); resuming on another replica "
                        "(%d of %d)", self.next_pair, err.details() if hasattr(
                            err, "details") else code, self.resumes, self.max_resumes)
        return ok

    def accept(self, event: StreamEvent) -> bool:
        """Whether ``event`` goes to the caller (not a repeat of what a broken call sent)."""
        if isinstance(event, StreamHeader):
            if self.header is None:
                self.header = event
                return True
            h = self.header
            if (event.pair_count, event.keyframe_count, event.fps,
                    event.skeleton.names) != (h.pair_count, h.keyframe_count, h.fps,
                                              h.skeleton.names):
                raise DmgRpcError(grpc.StatusCode.FAILED_PRECONDITION,
                                  "the replica that resumed the stream serves another database "
                                  "(its header differs); the replicas must serve one index")
            return False
        if isinstance(event, PairEvent):
            if event.pair_index < self.next_pair:
                return False
            self.next_pair = event.pair_index + 1
        return True


class DmgClient:
    """Connection to a ``dmg-server``. Use as a context manager (closes the channel)."""

    def __init__(
        self,
        target: str | Sequence[str],
        *,
        timeout: float | None = None,
        tls: bool = False,
        tls_ca: str | os.PathLike[str] | bytes | None = None,
        client_cert: str | os.PathLike[str] | bytes | None = None,
        client_key: str | os.PathLike[str] | bytes | None = None,
        tls_server_name: str | None = None,
        token: str | None = None,
        token_file: str | os.PathLike[str] | None = None,
        retries: bool = True,
        max_resumes: int = MAX_RESUMES,
        keepalive_s: float = KEEPALIVE_S,
    ) -> None:
        """``target``: ``host:port``, a gRPC target (``dns:///name:port``) or several
        addresses (module doc). ``timeout``: default deadline of every call, seconds (a
        resumed stream keeps the first call's deadline). TLS with ``tls_ca`` (PEM path or
        bytes; ``tls=True``: the system's CAs), mTLS with ``client_cert``/``client_key``,
        ``tls_server_name`` the name to check the server certificate against (default: the
        target's host). Token: ``token``, ``token_file`` or ``$DMG_TOKEN``. ``retries``:
        the retry policy of :func:`service_config`; ``max_resumes``: resumes of a broken
        stream (0: none); ``keepalive_s``: ping interval and timeout while a call is open,
        so a hung replica is noticed within about twice that."""
        self.target = target if isinstance(target, str) else ",".join(target)
        self.timeout = timeout
        self.max_resumes = max_resumes
        spec = _channel_spec(
            target, tls=tls, tls_ca=tls_ca, client_cert=client_cert, client_key=client_key,
            tls_server_name=tls_server_name, token=token, token_file=token_file,
            retries=retries, keepalive_s=keepalive_s,
        )
        self.metadata = spec.metadata
        self.channel = spec.open(grpc)
        self.stub = pb_grpc.DmgServiceStub(self.channel)

    def __enter__(self) -> DmgClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self.channel.close()

    def _timeout(self, timeout: float | None) -> float | None:
        return self.timeout if timeout is None else timeout

    def wait_until_serving(self, timeout: float = 60.0) -> None:
        """Block until the server's health says SERVING (it is loading before that)."""
        stub = health_pb2_grpc.HealthStub(self.channel)
        deadline = time.monotonic() + timeout
        while True:
            try:
                r = stub.Check(health_pb2.HealthCheckRequest(service="dmg.v1.DmgService"),
                               timeout=max(0.1, min(2.0, deadline - time.monotonic())))
                if r.status == health_pb2.HealthCheckResponse.SERVING:
                    return
            except grpc.RpcError:
                pass
            if time.monotonic() >= deadline:
                raise TimeoutError(f"{self.target} not serving after {timeout} s")
            time.sleep(0.1)

    def describe(self, omit_clips: bool = False, timeout: float | None = None) -> DatabaseInfo:
        try:
            r = self.stub.DescribeDatabase(
                pb.DescribeDatabaseRequest(omit_clips=omit_clips), timeout=self._timeout(timeout),
                metadata=self.metadata,
            )
        except grpc.RpcError as e:
            raise DmgRpcError.from_rpc_error(e) from None
        return _database_info(r)

    def synthesize(
        self,
        keyframes: Sequence[Keyframe],
        options: SynthesisOptions | None = None,
        timeout: float | None = None,
        skeleton: Skeleton | None = None,
        joint_map: Mapping[str, Any] | None = None,
    ) -> SynthesisStream:
        """Start a ``Synthesize`` call; iterate the result for events as they arrive.

        ``skeleton``: the rig of explicit-pose keys, any humanoid (default the database's);
        the output is on it. ``joint_map``: role -> joint name of ``skeleton`` (a list for
        ``spine``/``neck``, None for an absent optional role; the joint-map file's
        ``roles``) where the automatic map needs help. The output rate is ``options.fps``
        (default the database's)."""
        return self.synthesize_request(
            _request(keyframes, options, skeleton, joint_map), timeout
        )

    def synthesize_request(
        self, request: pb.SynthesizeRequest, timeout: float | None = None
    ) -> SynthesisStream:
        """``Synthesize`` with a request message built by hand (tests, other front ends)."""

        def start(remaining: float | None) -> _StreamingCall:
            return self.stub.Synthesize(request, timeout=remaining, metadata=self.metadata)

        return SynthesisStream(start, self._timeout(timeout), self.max_resumes)

    def synthesize_motion(
        self,
        keyframes: Sequence[Keyframe],
        options: SynthesisOptions | None = None,
        timeout: float | None = None,
        on_event: Callable[[StreamEvent], None] | None = None,
        skeleton: Skeleton | None = None,
        joint_map: Mapping[str, Any] | None = None,
    ) -> SynthesisResult:
        """Run ``Synthesize`` to the end and assemble the frames into one :class:`Motion`."""
        events = _Collector(on_event)
        stream = self.synthesize(keyframes, options, timeout, skeleton, joint_map)
        for ev in stream:
            events.add(ev)
        result = events.result()
        result.resumes = stream.resumes
        return result

    def export_usd(
        self,
        keyframes: Sequence[Keyframe],
        options: SynthesisOptions | None = None,
        fmt: str = "usdc",
        timeout: float | None = None,
        on_progress: Callable[[ExportProgress], None] | None = None,
        skeleton: Skeleton | None = None,
        joint_map: Mapping[str, Any] | None = None,
    ) -> bytes:
        """Synthesize on the server and return the UsdSkel file (``fmt`` ``usdc``/``usda``)."""
        if fmt not in _USD_FORMATS:
            raise ValueError(f"fmt must be one of {sorted(_USD_FORMATS)}, got {fmt!r}")
        req = pb.ExportUsdRequest(
            keyframes=[keyframe_to_proto(k) for k in keyframes],
            options=options_to_proto(options),
            format=_USD_FORMATS[fmt],
        )
        if skeleton is not None:
            req.pose_skeleton.CopyFrom(wire.skeleton_to_proto(skeleton))
        wire.joint_map_to_proto(joint_map or {}, req.joint_map)
        state = _Resume(self._timeout(timeout), self.max_resumes)
        while True:
            # A broken export is run again from the start (the file comes after every pair);
            # progress of pairs already reported is not repeated.
            chunks: list[bytes] = []
            got = False
            try:
                for msg in self.stub.ExportUsd(req, timeout=state.remaining(),
                                               metadata=self.metadata):
                    got = True
                    which = msg.WhichOneof("message")
                    if which == "chunk":
                        chunks.append(msg.chunk)
                    elif which == "progress" and msg.progress.pair_index >= state.next_pair:
                        p = msg.progress
                        state.next_pair = p.pair_index + 1
                        if on_progress is not None:
                            on_progress(ExportProgress(
                                p.pair_index, p.pair_count, p.connected, p.frame_count,
                                wire.pair_diagnostics_from_proto(p.pair_diagnostics),
                                p.compute_time_s, time.time(),
                            ))
                return b"".join(chunks)
            except grpc.RpcError as e:
                if not state.may_resume(e, got):
                    raise DmgRpcError.from_rpc_error(e) from None


def assemble_motion(header: StreamHeader, pairs: Sequence[PairEvent]) -> Motion:
    """The streamed pairs (any order) as one :class:`Motion` on the header's skeleton."""
    ordered = sorted(pairs, key=lambda p: p.pair_index)
    return concatenate([p.segment(header.skeleton, header.fps) for p in ordered])


__all__ = [
    "ClipInfo", "DatabaseInfo", "DmgClient", "DmgRpcError", "ExportProgress", "PairEvent",
    "StreamEvent", "StreamHeader", "StreamSummary", "SynthesisResult", "SynthesisStream",
    "assemble_motion", "channel_target", "keyframe_to_proto", "load_token", "options_to_proto",
    "service_config",
]


class AsyncDmgClient:
    """The same connection for asyncio (``grpc.aio``); use ``async with`` to close it.

    ``await describe()``; ``async for event in synthesize(...)`` yields the events of
    :class:`DmgClient.synthesize` as pairs resolve (leaving the loop early cancels the call,
    and the server stops its work); ``await synthesize_motion(...)`` runs one to the end.
    """

    def __init__(
        self,
        target: str | Sequence[str],
        *,
        timeout: float | None = None,
        tls: bool = False,
        tls_ca: str | os.PathLike[str] | bytes | None = None,
        client_cert: str | os.PathLike[str] | bytes | None = None,
        client_key: str | os.PathLike[str] | bytes | None = None,
        tls_server_name: str | None = None,
        token: str | None = None,
        token_file: str | os.PathLike[str] | None = None,
        retries: bool = True,
        max_resumes: int = MAX_RESUMES,
        keepalive_s: float = KEEPALIVE_S,
    ) -> None:
        """The arguments of :class:`DmgClient`."""
        self.target = target if isinstance(target, str) else ",".join(target)
        self.timeout = timeout
        self.max_resumes = max_resumes
        spec = _channel_spec(
            target, tls=tls, tls_ca=tls_ca, client_cert=client_cert, client_key=client_key,
            tls_server_name=tls_server_name, token=token, token_file=token_file,
            retries=retries, keepalive_s=keepalive_s,
        )
        self.metadata = spec.metadata
        self.channel = spec.open(grpc.aio)
        self.stub = pb_grpc.DmgServiceStub(self.channel)

    async def __aenter__(self) -> AsyncDmgClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def close(self) -> None:
        await self.channel.close()

    def _timeout(self, timeout: float | None) -> float | None:
        return self.timeout if timeout is None else timeout

    async def describe(
        self, omit_clips: bool = False, timeout: float | None = None
    ) -> DatabaseInfo:
        try:
            r = await self.stub.DescribeDatabase(
                pb.DescribeDatabaseRequest(omit_clips=omit_clips), timeout=self._timeout(timeout),
                metadata=self.metadata,
            )
        except grpc.RpcError as e:
            raise DmgRpcError.from_rpc_error(e) from None
        return _database_info(r)

    async def synthesize(
        self,
        keyframes: Sequence[Keyframe],
        options: SynthesisOptions | None = None,
        timeout: float | None = None,
        skeleton: Skeleton | None = None,
        joint_map: Mapping[str, Any] | None = None,
    ) -> AsyncIterator[StreamEvent]:
        """Events of one ``Synthesize`` call as they arrive (see :meth:`DmgClient.synthesize`)."""
        request = _request(keyframes, options, skeleton, joint_map)
        state = _Resume(self._timeout(timeout), self.max_resumes)
        while True:  # resumed like DmgClient.synthesize (module doc)
            call = self.stub.Synthesize(request, timeout=state.remaining(),
                                        metadata=self.metadata)
            got = False
            try:
                async for msg in call:
                    got = True
                    event = _event(msg, time.time())
                    if event is not None and state.accept(event):
                        yield event
                return
            except grpc.RpcError as e:
                if not state.may_resume(e, got or state.header is not None):
                    raise DmgRpcError.from_rpc_error(e) from None
            finally:
                call.cancel()  # a no-op once the stream has ended

    async def synthesize_motion(
        self,
        keyframes: Sequence[Keyframe],
        options: SynthesisOptions | None = None,
        timeout: float | None = None,
        on_event: Callable[[StreamEvent], None] | None = None,
        skeleton: Skeleton | None = None,
        joint_map: Mapping[str, Any] | None = None,
    ) -> SynthesisResult:
        """Run ``Synthesize`` to the end and assemble the frames into one :class:`Motion`."""
        events = _Collector(on_event)
        async for ev in self.synthesize(keyframes, options, timeout, skeleton, joint_map):
            events.add(ev)
        return events.result()
