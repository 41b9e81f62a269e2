"""``dmg index clips`` and ``dmg status``: what a database holds, and whether a server is up.

    dmg index clips INDEX [--label KEY=VALUE[,VALUE]] [--json]
    dmg index clips --server HOST:PORT [--label ...] [--json]
    dmg status --server HOST:PORT [--json]

``index clips`` lists the clip names a keys file refers to (``"clip": NAME, "frame": N``, frames
``0 .. frames-1``), with their frame counts and labels, from an index file or from a running
server (``DescribeDatabase``): the same rows either way. ``--json`` prints a list of objects
``{"name", "frames", "duration_s", "labels"}``.

``status`` asks a server's gRPC health service (``dmg.v1.DmgService``) and, when it is SERVING,
its database; exit 0 only when it is SERVING (1 when it is loading, shutting down or
unreachable), so ``dmg status --server HOST:PORT`` is the readiness check of the Quick start.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from typing import Any

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc

from dmg.cli.remote import add_connection_flags, connect
from dmg.cli.synth import parse_labels
from dmg.index import Database, DatabaseError
from dmg.index.labels import matches
from dmg.synthesis import RequestError
from dmg_clients.client import DatabaseInfo, DmgClient, DmgRpcError

#: The service name whose health ``dmg status`` checks.
SERVICE = "dmg.v1.DmgService"


def _rows_of_index(db: Database) -> list[dict[str, Any]]:
    return [
        {"name": name, "frames": int(db.clip_stops[c] - db.clip_starts[c]),
         "duration_s": round(float(db.clip_stops[c] - db.clip_starts[c] - 1) / db.fps, 3),
         "labels": dict(sorted(db.clip_labels[c].items()))}
        for c, name in enumerate(db.clip_names)
    ]


def _rows_of_server(info: DatabaseInfo) -> list[dict[str, Any]]:
    return [
        {"name": c.name, "frames": int(c.frame_count),
         "duration_s": round(float(c.frame_count - 1) / info.fps, 3),
         "labels": dict(sorted(c.labels.items()))}
        for c in info.clips
    ]


def format_clips(rows: Sequence[dict[str, Any]]) -> str:
    """The rows as a table: name, frames, seconds, labels (``key=value`` sorted by key)."""
    width = max([len("NAME"), *(len(r["name"]) for r in rows)])
    lines = [f"{'NAME':<{width}}  {'FRAMES':>6}  {'SECONDS':>7}  LABELS"]
    for r in rows:
        labels = " ".join(f"{k}={v}" for k, v in sorted(r["labels"].items()))
        lines.append(f"{r['name']:<{width}}  {r['frames']:>6d}  {r['duration_s']:>7.2f}  {labels}")
    return "\n".join(lines)


def _fail(cmd: str, message: str, code: int = 2) -> int:
    print(f"dmg {cmd}: error: {message}", file=sys.stderr)
    return code


def _cmd_clips(args: argparse.Namespace) -> int:
    cmd = "index clips"
    if bool(args.index) == bool(args.server):
        return _fail(cmd, "give an INDEX file or --server HOST:PORT (one of them)")
    try:
        select = parse_labels(args.label)
    except RequestError as e:
        return _fail(cmd, str(e))
    if args.server:
        try:
            with connect(args, timeout=30) as client:
                rows = _rows_of_server(client.describe())
        except DmgRpcError as e:
            return _fail(cmd, f"{args.server}: {e.code.name}: {e.details}", 1)
    else:
        try:
            rows = _rows_of_index(Database.load(args.index))
        except DatabaseError as e:
            return _fail(cmd, str(e))
    known = {k for r in rows for k in r["labels"]}
    unknown = sorted(set(select) - known)
    if unknown:
        return _fail(cmd, f"--label: no clip has a label {unknown[0]!r} (keys: "
                     f"{', '.join(sorted(known)) or 'none'})")
    rows = [r for r in rows if matches(r["labels"], select)]
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0
    if not rows:
        print("no clip matches", file=sys.stderr)
        return 0
    print(format_clips(rows))
    total = sum(r["frames"] for r in rows)
    print(f"{len(rows)} clip(s), {total} frames", file=sys.stderr)
    return 0


def add_clips_parser(isub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """``dmg index clips`` (under the ``index`` group)."""
    c = isub.add_parser(
        "clips", help="list the clips (names for keys files, frames, labels)",
        description="The clips of an index file or of a running server: the names a keys file "
        "uses (\"clip\": NAME, \"frame\": 0..FRAMES-1), frame counts and labels.",
    )
    c.add_argument("index", nargs="?", metavar="INDEX", help="index file (or give --server)")
    c.add_argument("--server", metavar="HOST:PORT", help="list the clips a dmg-server serves")
    add_connection_flags(c)
    c.add_argument("--label", action="append", metavar="KEY=VALUE[,VALUE]",
                   help="only clips with these labels, e.g. content=walk,run (repeatable)")
    c.add_argument("--json", action="store_true",
                   help="a JSON list of {name, frames, duration_s, labels}")
    c.set_defaults(func=_cmd_clips)


# --------------------------------------------------------------------------------------------
# dmg status


def _health(client: DmgClient, timeout: float) -> str:
    """The health status name (SERVING, NOT_SERVING, ...) of the service."""
    stub = health_pb2_grpc.HealthStub(client.channel)
    r = stub.Check(health_pb2.HealthCheckRequest(service=SERVICE), timeout=timeout)
    return str(health_pb2.HealthCheckResponse.ServingStatus.Name(r.status))


def _cmd_status(args: argparse.Namespace) -> int:
    out: dict[str, Any] = {"server": args.server}
    with connect(args) as client:
        try:
            out["health"] = _health(client, args.timeout)
        except grpc.RpcError as e:
            code = e.code() if hasattr(e, "code") else grpc.StatusCode.UNKNOWN
            out["health"] = "UNREACHABLE" if code == grpc.StatusCode.UNAVAILABLE else code.name
            out["message"] = (e.details() if hasattr(e, "details") else "") or str(code)
        if out["health"] == "SERVING":
            try:
                info = client.describe(omit_clips=True, timeout=args.timeout)
            except DmgRpcError as e:
                # Health is open to everyone (probes carry no token); the database is not, so
                # a missing or unknown token shows here, not as the server's health.
                out["database_error"], out["message"] = e.code.name, e.details
            else:
                out["database"] = {
                    "clips": info.clip_count, "frames": info.frame_count, "fps": info.fps,
                    "duration_s": round(info.frame_count / info.fps, 1) if info.fps else 0.0,
                    "joints": info.skeleton.num_joints, "labels": info.label_values,
                }
    serving = out["health"] == "SERVING" and "database_error" not in out
    if args.json:
        print(json.dumps(out))
        return 0 if serving else 1
    print(f"health:   {out['health']}")
    if "database" in out:
        d = out["database"]
        print(f"database: {d['clips']} clips, {d['frames']} frames "
              f"({d['duration_s'] / 60:.1f} min), {d['joints']} joints")
        print(f"rate:     {d['fps']:g} fps")
        contents = d["labels"].get("content")
        if contents:
            print(f"content:  {', '.join(contents)}")
    elif "database_error" in out:
        print(f"database: {out['database_error']}")
        print(f"{args.server}: {out['message']}", file=sys.stderr)
    elif out["health"] == "NOT_SERVING":
        print(f"{args.server} is up but not serving yet (loading the database, or shutting "
              f"down); try again when its log says 'ready'", file=sys.stderr)
    else:
        print(f"{args.server}: {out.get('message', 'no answer')}", file=sys.stderr)
    return 0 if serving else 1


def register_cli(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "status", help="is a dmg-server serving? (health, database, frame rate)",
        description="Ask a dmg-server's health service and describe its database. Exit 0 "
        "when it is SERVING, 1 when it is loading, shutting down or unreachable.",
    )
    p.add_argument("--server", required=True, metavar="HOST:PORT", help="e.g. localhost:50051")
    add_connection_flags(p)
    p.add_argument("--timeout", type=float, default=5.0, metavar="SECONDS",
                   help="give up after this long (default 5)")
    p.add_argument("--json", action="store_true", help="one JSON object")
    p.set_defaults(func=_cmd_status)
