"""The remote source of ``dmg synth --server HOST:PORT``: segments streamed by a ``dmg-server``.

:mod:`dmg.cli.synth` owns the command (arguments, keys, options, output, messages); this module
only runs the request on the server, through :class:`dmg_clients.client.DmgClient`:

- :func:`remote_segments`: the ``Synthesize`` stream as library :class:`~dmg.synthesis.Segment` s
  (for ``.bvh`` output, or whenever the frames are needed here);
- :func:`remote_export`: the UsdSkel file written by the server (``ExportUsd``);
- :func:`refusal`: a failed call as the message and exit code ``dmg synth`` reports (2 when the
  server refused the request, 1 for anything else, e.g. the server is unreachable);
- :func:`add_connection_flags` / :func:`connect`: the flags every ``--server`` command shares
  (``--tls-ca``, ``--client-cert``/``--client-key``, ``--token-file`` or ``$DMG_TOKEN``) and the
  client they make. ``--server`` takes ``HOST:PORT``, ``dns:///NAME:PORT`` (every address of
  the name, e.g. a Kubernetes headless service) or several addresses with commas; calls are
  balanced over them and a broken stream resumes on another replica (:mod:`dmg_clients.client`).
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any

import grpc

from dmg.motion.skeleton import Skeleton
from dmg.synthesis import Keyframe, Segment, SynthesisOptions
from dmg_clients.client import (
    TOKEN_ENV,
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


def add_connection_flags(p: argparse.ArgumentParser) -> None:
    """TLS and token flags of a command with ``--server``."""
    g = p.add_argument_group("server connection (with --server; README \"Deployment\")")
    g.add_argument("--tls-ca", metavar="PEM",
                   help="CA bundle that signed the server's certificate: connect with TLS")
    g.add_argument("--tls", action="store_true",
                   help="connect with TLS, trusting the system's CAs (implied by --tls-ca)")
    g.add_argument("--client-cert", metavar="PEM", help="client certificate (mTLS)")
    g.add_argument("--client-key", metavar="PEM", help="private key of --client-cert")
    g.add_argument("--tls-server-name", metavar="NAME",
                   help="name to check the server certificate against (default the host)")
    g.add_argument("--token-file", metavar="FILE",
                   help=f"file holding the bearer token (default ${TOKEN_ENV})")


def connect(args: argparse.Namespace, timeout: float | None = None) -> DmgClient:
    """The client of ``args.server`` with the connection flags; a flag naming a file that
    cannot be read ends the command (exit 2) with a message naming it."""
    try:
        return DmgClient(
            args.server, timeout=timeout, tls=getattr(args, "tls", False),
            tls_ca=getattr(args, "tls_ca", None), client_cert=getattr(args, "client_cert", None),
            client_key=getattr(args, "client_key", None),
            tls_server_name=getattr(args, "tls_server_name", None),
            token_file=getattr(args, "token_file", None),
        )
    except ValueError as e:
        print(f"dmg: {e}", file=sys.stderr)
        raise SystemExit(2) from None
