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

Calls raise :class:`DmgRpcError` (``code``, ``field``, ``details``) instead of bare
``grpc.RpcError``; ``field`` comes from the status's ``google.rpc.BadRequest`` (or, from older
servers, the ``dmg-field`` trailer) and is spelt as in a keys file (``keyframes[2].clip``).
Arrays follow the library's conventions: metres, Y-up, quaternions w-first.
"""

from __future__ import annotations

import time
from collections.abc import AsyncIterator, Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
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

MAX_MESSAGE_BYTES = 64 * 1024 * 1024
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
    """Iterator over the events of one ``Synthesize`` call; :meth:`cancel` ends it early."""

    def __init__(self, call: _StreamingCall) -> None:
        self._call = call
        self.header: StreamHeader | None = None

    def cancel(self) -> None:
        self._call.cancel()

    def __iter__(self) -> Iterator[StreamEvent]:
        try:
            for msg in self._call:
                event = _event(msg, time.time())
                if isinstance(event, StreamHeader):
                    self.header = event
                if event is not None:
                    yield event
        except grpc.RpcError as e:
            raise DmgRpcError.from_rpc_error(e) from None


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


def _channel_options() -> list[tuple[str, int]]:
    return [
        ("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
        ("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
    ]


class DmgClient:
    """Connection to a ``dmg-server``. Use as a context manager (closes the channel)."""

    def __init__(self, target: str, *, timeout: float | None = None) -> None:
        """``target``: ``host:port``. ``timeout``: default deadline of every call, seconds."""
        self.target = target
        self.timeout = timeout
        self.channel = grpc.insecure_channel(target, options=_channel_options())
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
                pb.DescribeDatabaseRequest(omit_clips=omit_clips), timeout=self._timeout(timeout)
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
        return SynthesisStream(self.stub.Synthesize(request, timeout=self._timeout(timeout)))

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
        for ev in self.synthesize(keyframes, options, timeout, skeleton, joint_map):
            events.add(ev)
        return events.result()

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
        chunks: list[bytes] = []
        try:
            for msg in self.stub.ExportUsd(req, timeout=self._timeout(timeout)):
                which = msg.WhichOneof("message")
                if which == "chunk":
                    chunks.append(msg.chunk)
                elif which == "progress" and on_progress is not None:
                    p = msg.progress
                    on_progress(ExportProgress(
                        p.pair_index, p.pair_count, p.connected, p.frame_count,
                        wire.pair_diagnostics_from_proto(p.pair_diagnostics), p.compute_time_s,
                        time.time(),
                    ))
        except grpc.RpcError as e:
            raise DmgRpcError.from_rpc_error(e) from None
        return b"".join(chunks)


def assemble_motion(header: StreamHeader, pairs: Sequence[PairEvent]) -> Motion:
    """The streamed pairs (any order) as one :class:`Motion` on the header's skeleton."""
    ordered = sorted(pairs, key=lambda p: p.pair_index)
    return concatenate([p.segment(header.skeleton, header.fps) for p in ordered])


__all__ = [
    "ClipInfo", "DatabaseInfo", "DmgClient", "DmgRpcError", "ExportProgress", "PairEvent",
    "StreamEvent", "StreamHeader", "StreamSummary", "SynthesisResult", "SynthesisStream",
    "assemble_motion", "keyframe_to_proto", "options_to_proto",
]


class AsyncDmgClient:
    """The same connection for asyncio (``grpc.aio``); use ``async with`` to close it.

    ``await describe()``; ``async for event in synthesize(...)`` yields the events of
    :class:`DmgClient.synthesize` as pairs resolve (leaving the loop early cancels the call,
    and the server stops its work); ``await synthesize_motion(...)`` runs one to the end.
    """

    def __init__(self, target: str, *, timeout: float | None = None) -> None:
        """``target``: ``host:port``. ``timeout``: default deadline of every call, seconds."""
        self.target = target
        self.timeout = timeout
        self.channel = grpc.aio.insecure_channel(target, options=_channel_options())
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
                pb.DescribeDatabaseRequest(omit_clips=omit_clips), timeout=self._timeout(timeout)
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
        call = self.stub.Synthesize(
            _request(keyframes, options, skeleton, joint_map), timeout=self._timeout(timeout)
        )
        try:
            async for msg in call:
                event = _event(msg, time.time())
                if event is not None:
                    yield event
        except grpc.RpcError as e:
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
