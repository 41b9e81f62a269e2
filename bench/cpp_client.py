"""Benchmark of the C++ client (``clients/cpp/build/dmg_cpp``) against the Python client.

    cmake -S clients/cpp -B clients/cpp/build && cmake --build clients/cpp/build -j2
    python bench/cpp_client.py                               # dataset 1 (cached index)
    python bench/cpp_client.py --index db.dmgidx --keys 16 --repeats 5

Both clients run the same keys file against the same loopback server in the same run,
alternating (C++, Python, C++, ...), so drift of a shared machine hits both alike.

Prints:
1. the machine;
2. that the two clients received the same frames (max |difference| over rotations and root
   positions; the target is 0);
3. live server: per call, the client's wall time from the header to the summary minus the
   server's own time (``summary.compute_time_s + queue_time_s``; the server sends the header
   before it queues the job), divided by the pairs: what each client adds per pair on top of
   the server, medians over the repeats, and C++ minus Python (target <= 1 ms per pair);
   and the time to the header (connection set-up, request, admission) apart;
4. replay: the live stream recorded once and served again back to back by a small gRPC
   server in a subprocess, so the clients' own per-pair cost (transport, decode, copy into
   the frame buffer or numpy arrays) is measured without the synthesis in between: (time of
   the last pair - time of the header) / pairs for each client, and the difference.

The C++ timings are the CLI's own ``elapsed_s`` (steady clock from just before the call);
the Python ones are taken around ``DmgClient.synthesize`` in this process, the client's
usual work per message (arrays out of the message) included.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import statistics
import subprocess
import sys
import tempfile
import time
from concurrent import futures
from pathlib import Path
from typing import Any

import grpc
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # `bench._machine` when run as `python bench/cpp_client.py`

from bench._machine import print_machine  # noqa: E402
from dmg.index import Database  # noqa: E402
from dmg.synthesis import Keyframe, SynthesisOptions  # noqa: E402
from dmg.synthesis.keys import keyframes_to_json, load_keys  # noqa: E402
from dmg.v1 import dmg_pb2 as pb  # noqa: E402
from dmg.v1 import dmg_pb2_grpc as pb_grpc  # noqa: E402
from dmg_clients.client import (  # noqa: E402
    DmgClient,
    PairEvent,
    StreamHeader,
    StreamSummary,
    keyframe_to_proto,
    options_to_proto,
)
from dmg_server.main import index_path_of, open_database  # noqa: E402
from dmg_server.service import _running_server  # noqa: E402

CLI = REPO / "clients" / "cpp" / "build" / "dmg_cpp"


def _keys_file(db: Database, n: int, gap_s: float, path: Path) -> Path:
    """``n`` keys ``gap_s`` apart through the longest walk clip of ``db``."""
    best = max((i for i, lab in enumerate(db.clip_labels) if lab.get("content") == "walk"),
               key=lambda i: db.clip_stops[i] - db.clip_starts[i])
    name, frames = db.clip_names[best], int(db.clip_stops[best] - db.clip_starts[best])
    step = int(round(gap_s * db.fps))
    keys = [Keyframe(i * gap_s, clip=name, frame=(i * step) % (frames - 1)) for i in range(n)]
    path.write_text(json.dumps(keyframes_to_json(keys, SynthesisOptions(seed=1))))
    return path


def run_cpp(target: str, keys: Path, frames_out: Path | None = None) -> dict[str, Any]:
    """One C++ call: per-message elapsed times (s) and the summary."""
    cmd = [str(CLI), "--server", target, "--keys", str(keys)]
    if frames_out is not None:
        cmd += ["--frames-out", str(frames_out)]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    if r.returncode != 0:
        raise RuntimeError(f"dmg_cpp failed: {r.stderr.strip()}")
    lines = [json.loads(x) for x in r.stdout.splitlines() if x.strip()]
    return {
        "header_s": lines[0]["elapsed_s"],
        "pairs_s": [x["elapsed_s"] for x in lines if x["type"] == "pair"],
        "end_s": lines[-1]["elapsed_s"],
        "summary": lines[-1],
        "frames": lines[-1]["frame_count"],
        "joints": lines[0]["joints"],
    }


def run_python(target: str, keys: Path) -> dict[str, Any]:
    """One Python call, timed like the C++ CLI (from just before the call)."""
    kf, options = load_keys(keys)
    pairs: list[float] = []
    header_s = end_s = 0.0
    summary: dict[str, Any] = {}
    events: list[PairEvent] = []
    with DmgClient(target) as client:
        t0 = time.perf_counter()
        for ev in client.synthesize(kf, options):
            now = time.perf_counter() - t0
            if isinstance(ev, StreamHeader):
                header_s = now
            elif isinstance(ev, PairEvent):
                pairs.append(now)
                events.append(ev)
            elif isinstance(ev, StreamSummary):
                end_s = now
                summary = {"compute_time_s": ev.compute_time_s, "queue_time_s": ev.queue_time_s}
    return {"header_s": header_s, "pairs_s": pairs, "end_s": end_s, "summary": summary,
            "events": events}


def _overhead_per_pair_ms(run: dict[str, Any]) -> float:
    """(header to summary on the client - the server's queue + compute time) / pairs, ms. The
    server sends the header before it queues the job, so connection set-up is left out."""
    s = run["summary"]
    server_s = s["compute_time_s"] + s["queue_time_s"]
    return 1e3 * (run["end_s"] - run["header_s"] - server_s) / len(run["pairs_s"])


def _stream_per_pair_ms(run: dict[str, Any]) -> float:
    p = run["pairs_s"]
    return 1e3 * (p[-1] - run["header_s"]) / len(p)


class _Replay(pb_grpc.DmgServiceServicer):
    def __init__(self, messages: list[bytes]) -> None:
        self.messages = [pb.SynthesizeResponse.FromString(m) for m in messages]

    def Synthesize(self, request, context):  # type: ignore[no-untyped-def]  # noqa: N802
        yield from self.messages


def _serve_replay(messages: list[bytes], port_queue: Any) -> None:
    """Subprocess: a gRPC server answering every Synthesize with the recorded messages."""
    srv = grpc.server(futures.ThreadPoolExecutor(max_workers=2), options=[
        ("grpc.max_send_message_length", 64 << 20)])
    pb_grpc.add_DmgServiceServicer_to_server(_Replay(messages), srv)
    port_queue.put(srv.add_insecure_port("127.0.0.1:0"))
    srv.start()
    srv.wait_for_termination()


def _record(target: str, keys: Path) -> list[bytes]:
    """The live stream's messages, serialized, for the replay server."""
    kf, options = load_keys(keys)
    with DmgClient(target) as client:
        req = pb.SynthesizeRequest(keyframes=[keyframe_to_proto(k) for k in kf],
                                   options=options_to_proto(options))
        return [m.SerializeToString() for m in client.stub.Synthesize(req)]


def _ms(values: list[float]) -> str:
    return f"{statistics.median(values):7.3f} ms (min {min(values):.3f}, max {max(values):.3f})"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--index", type=Path, help="index file (default: dataset 1, cached)")
    p.add_argument("--data", default="bandai-namco-1", help="dataset name or folder")
    p.add_argument("--keys", type=int, default=16, help="keyframes per request (default 16)")
    p.add_argument("--gap", type=float, default=1.0, help="seconds between keys (default 1)")
    p.add_argument("--repeats", type=int, default=5, help="calls per client, live (default 5)")
    p.add_argument("--replays", type=int, default=20, help="calls per client, replay")
    p.add_argument("--workers", type=int, default=2)
    args = p.parse_args(argv)
    if not CLI.is_file():
        print(f"{CLI} not built: cmake -S clients/cpp -B clients/cpp/build && "
              "cmake --build clients/cpp/build -j2", file=sys.stderr)
        return 2

    print_machine()
    print(f"  grpcio:  {grpc.__version__}")
    if args.index:
        db, index = Database.load(args.index), args.index
    else:
        db, index = open_database(None, args.data)
        index = Path(index_path_of(db)) if not isinstance(index, Path) else index
    tmp = Path(tempfile.mkdtemp(prefix="dmg-cpp-bench-"))
    keys = _keys_file(db, args.keys, args.gap, tmp / "keys.json")
    print(f"request: {args.keys} keys {args.gap} s apart ({args.keys - 1} pairs), "
          f"{db.num_frames} database frames, {args.workers} workers")

    with _running_server(index, workers=args.workers) as rs:
        target = f"127.0.0.1:{rs.port}"
        # 2. Same frames.
        frames = tmp / "frames.f32"
        cpp = run_cpp(target, keys, frames)
        py = run_python(target, keys)
        f, j = cpp["frames"], cpp["joints"]
        raw = np.fromfile(frames, dtype="<f4")
        lrot, rpos = raw[: f * j * 4].reshape(f, j, 4), raw[f * j * 4:].reshape(f, 3)
        py_lrot = np.concatenate([e.local_rotations for e in py["events"]])
        py_rpos = np.concatenate([e.root_positions for e in py["events"]])
        diff = max(float(np.max(np.abs(lrot - py_lrot))), float(np.max(np.abs(rpos - py_rpos))))
        print(f"frames: {f} x {j} joints; max |C++ - Python| = {diff:g} (target 0)")

        # 3. Live server, alternating.
        live: dict[str, list[float]] = {"C++": [], "Python": []}
        first: dict[str, list[float]] = {"C++": [], "Python": []}
        for r in range(args.repeats):
            for name, run in (("C++", run_cpp), ("Python", run_python)):
                res = run(target, keys)
                live[name].append(_overhead_per_pair_ms(res))
                first[name].append(1e3 * res["header_s"])
            print(f"  live {r + 1}/{args.repeats}: C++ {live['C++'][-1]:.3f} ms/pair, "
                  f"Python {live['Python'][-1]:.3f} ms/pair", flush=True)
        print("live server, client wall - server time, per pair:")
        for name, v in live.items():
            print(f"  {name:7s} {_ms(v)}")
        d_live = [c - q for c, q in zip(live["C++"], live["Python"], strict=True)]
        print(f"  C++ - Python: {_ms(d_live)} (target <= 1 ms)")
        print("time to the header (new channel: connect, request, admission):")
        for name, v in first.items():
            print(f"  {name:7s} {_ms(v)}")
        messages = _record(target, keys)

    # 4. Replay.
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    proc = ctx.Process(target=_serve_replay, args=(messages, q), daemon=True)
    proc.start()
    try:
        replay_target = f"127.0.0.1:{q.get(timeout=60)}"
        rep: dict[str, list[float]] = {"C++": [], "Python": []}
        for _ in range(args.replays):
            rep["C++"].append(_stream_per_pair_ms(run_cpp(replay_target, keys)))
            rep["Python"].append(_stream_per_pair_ms(run_python(replay_target, keys)))
        size = sum(len(m) for m in messages[1:-1]) / (len(messages) - 2)
        print(f"replay ({len(messages) - 2} recorded pairs, {size / 1024:.0f} KiB per pair "
              f"message), header to last pair, per pair:")
        for name, v in rep.items():
            print(f"  {name:7s} {_ms(v)}")
        d_rep = [c - q for c, q in zip(rep["C++"], rep["Python"], strict=True)]
        print(f"  C++ - Python: {_ms(d_rep)} (target <= 1 ms)")
    finally:
        proc.terminate()
        proc.join(5)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
