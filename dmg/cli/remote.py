"""The remote source of ``dmg synth --server HOST:PORT``: segments streamed by a ``dmg-server``.

:mod:`dmg.cli.synth` owns the command (arguments, keys, options, output, messages); this module
only runs the request on the server, through :class:`dmg_clients.client.DmgClient`:

- :func:`remote_segments`: the ``Synthesize`` stream as library :class:`~dmg.synthesis.Segment` s
  (for ``.bvh`` output, or whenever the frames are needed here);
- :func:`remote_export`: the UsdSkel file written by the server (``ExportUsd``);
- :func:`refusal`: a failed call as the message and exit code ``dmg synth`` reports (2 when the
  server refused the request, 1 for anything else, e.g. the server is unreachable).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any

import grpc

from dmg.motion.skeleton import Skeleton
from dmg.synthesis import Keyframe, Segment, SynthesisOptions
from dmg_clients.client import (
    DmgClient,
    DmgRpcError,
    ExportProgress,
    PairEvent,
    StreamEvent,
    StreamHeader,
)

log = logging.getLogger(__name__)

_REFUSED = {
    grpc.StatusCode.INVALID_ARGUMENT, grpc.StatusCode.NOT_FOUND,
    grpc.StatusCode.FAILED_PRECONDITION, grpc.StatusCode.OUT_OF_RANGE,
}


def remote_segments(
    client: DmgClient,
    keyframes: Sequence[Keyframe],
    options: SynthesisOptions,
    skeleton: Skeleton | None,
    on_event: Callable[[StreamEvent], None],
    joint_map: Mapping[str, Any] | None = None,
) -> Iterator[Segment]:
    """One segment per streamed pair, in pair order; every stream event goes to ``on_event``
    first (header, pairs, summary). ``joint_map``: role overrides of ``skeleton``."""
    header: StreamHeader | None = None
    for ev in client.synthesize(keyframes, options, skeleton=skeleton, joint_map=joint_map):
        on_event(ev)
        if isinstance(ev, PairEvent):
            if header is None:  # the server always sends the header first
                raise DmgRpcError(grpc.StatusCode.INTERNAL, "a pair arrived before the header")
            yield ev.segment(header.skeleton, header.fps)
        elif isinstance(ev, StreamHeader):
            header = ev


def remote_export(
    client: DmgClient,
    keyframes: Sequence[Keyframe],
    options: SynthesisOptions,
    skeleton: Skeleton | None,
    fmt: str,
    on_progress: Callable[[ExportProgress], None],
    joint_map: Mapping[str, Any] | None = None,
) -> bytes:
    """The UsdSkel file (``fmt`` "usda" or "usdc") the server writes for the request."""
    return client.export_usd(keyframes, options, fmt=fmt, on_progress=on_progress,
                             skeleton=skeleton, joint_map=joint_map)


def refusal(server: str, e: DmgRpcError) -> tuple[str, int]:
    """``(message, exit code)`` of a failed call."""
    if e.code in _REFUSED:
        # The server's details already start with the field ("keyframes[1].time_s: ..."):
        # name it once.
        named = not e.field or e.details.startswith(f"{e.field}:")
        return f"server refused the request: {e.details if named else f'{e.field}: {e.details}'}", 2
    return f"{server}: {e.code.name}: {e.details}", 1
