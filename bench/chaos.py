"""Chaos benchmark of the gRPC service (issue 13): hostile clients mixed with normal calls.

    python bench/chaos.py                           # dataset 1, 30 s of chaos
    python bench/chaos.py --duration 10 --baseline 5
    python bench/chaos.py --index db.dmgidx --server-arg=--max-call-s=20

Bounded and loopback only: it starts a ``dmg-server`` subprocess on 127.0.0.1 (default
limits unless ``--server-arg`` says otherwise), then

1. baseline: one normal client alone (3 keys 1 s apart, default options), ``--baseline`` s;
2. chaos, ``--duration`` s: the same normal client, plus 4 non-readers (ExportUsd USDA of 72 s
   that they never read, each on its own connection, restarting when the server ends it),
   2 maximum-option clients (k=256, b=64, max_iterations=200, two keys 60 s apart, no
   deadline), a slow reader (2 messages/s), a canceller (cancels after the first pair), a
   deadline client (0.3 s), and an oversize client (20 KB clip names, 2-hour spans, 10,001
   keys);
3. after: hostile clients stop, ``--settle`` s pass, the normal client runs alone again.

Prints the machine; normal-call latency p50/p99 unloaded and under chaos, their ratio
(target p99 <= 3x) and success rate (target >= 99%); the status codes each client kind got;
server memory (VmRSS of the server and its workers) over time (target: back within 10% of
the baseline after); health as probes saw it; the time from a cancel or deadline to the end of
the worker's job, from the server's log (target <= 50 ms); worker kills and restarts.
"""

from __future__ import annotations

import argparse
import os
import re
import statistics
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # `bench._machine` when run as `python bench/chaos.py`

from bench._machine import print_machine  # noqa: E402
from dmg.index import Database  # noqa: E402
from dmg.synthesis import Keyframe  # noqa: E402
from dmg.v1 import dmg_pb2 as pb  # noqa: E402
from dmg.v1 import dmg_pb2_grpc as pb_grpc  # noqa: E402
from dmg_clients.client import keyframe_to_proto  # noqa: E402
from dmg_server.main import open_database  # noqa: E402
from dmg_server.process import ServerProcess  # noqa: E402

OWN_CONNECTION = [("grpc.use_local_subchannel_pool", 1)]
NON_READER = [*OWN_CONNECTION, ("grpc.http2.bdp_probe", 0)]


def _pct(values: list[float], q: float) -> float:
    if not values:
        return float("nan")
    s = sorted(values)
    return s[min(len(s) - 1, int(round(q / 100 * (len(s) - 1))))]


def _keys(db: Database, n: int, gap_s: float) -> list[pb.Keyframe]:
    walk = [i for i, lab in enumerate(db.clip_labels) if lab.get("content") == "walk"]
    c = max(walk or range(db.num_clips), key=lambda i: db.clip_stops[i] - db.clip_starts[i])
    frames = int(db.clip_stops[c] - db.clip_starts[c])
    step = max(1, int(round(gap_s * db.fps)))
    return [keyframe_to_proto(Keyframe(time_s=i * gap_s, clip=db.clip_names[c],
                                       frame=(i * step) % (frames - 1))) for i in range(n)]


def _rss_kb(pid: int) -> int:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except OSError:
        pass
    return 0


def _tree(pid: int) -> list[int]:
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        try:
            with open(f"/proc/{p}/task/{p}/children") as f:
                todo.extend(int(x) for x in f.read().split())
        except OSError:
            pass
    return out


def tree_rss_mb(pid: int) -> float:
    return sum(_rss_kb(p) for p in _tree(pid)) / 1024


def _anon_kb(pid: int) -> int:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("RssAnon:"):
                    return int(line.split()[1])
    except OSError:
        pass
    return 0


def rss_breakdown(pid: int) -> str:
    """VmRSS (of it private, RssAnon) per process of the tree, the server first, in MB."""
    return " + ".join(f"{_rss_kb(p) / 1024:.0f} ({_anon_kb(p) / 1024:.0f})" for p in _tree(pid))


class Server(ServerProcess):
    """The server under test (:class:`dmg_server.process.ServerProcess`), ready on return."""

    def __init__(self, index: str, workers: int, extra: list[str]) -> None:
        super().__init__(["--index", index, "--host", "127.0.0.1", "--port", "0",
                          "--workers", str(workers), "--cache-mb", "0", *extra])
        if not self.wait_ready(600) or not self.port:
            raise SystemExit("server did not start:\n" + "".join(self.lines[-20:]))


class Chaos:
    def __init__(self, target: str, db: Database) -> None:
        self.target = target
        self.normal_req = pb.SynthesizeRequest(keyframes=_keys(db, 3, 1.0))
        self.export_req = pb.ExportUsdRequest(keyframes=_keys(db, 21, 3.6),
                                              format=pb.USD_FORMAT_USDA)
        self.max_req = pb.SynthesizeRequest(
            keyframes=_keys(db, 2, 60.0),
            options=pb.SynthesisOptions(k=256, b=64, max_iterations=200))
        self.slow_req = pb.SynthesizeRequest(keyframes=_keys(db, 21, 1.0))
        self.long_req = pb.SynthesizeRequest(keyframes=_keys(db, 30, 1.0))
        big = "x" * 20_000
        self.oversize = [
            pb.SynthesizeRequest(keyframes=[
                keyframe_to_proto(Keyframe(time_s=0.0, clip=big, frame=0)),
                keyframe_to_proto(Keyframe(time_s=1.0, clip=big, frame=0))]),
            pb.SynthesizeRequest(keyframes=_keys(db, 2, 7200.0)[:1] + _keys(db, 2, 59.0)[1:]),
            pb.SynthesizeRequest(keyframes=_keys(db, 121, 59.0)),
            pb.SynthesizeRequest(keyframes=_keys(db, 10_001, 0.1)),
        ]
        self.stop = threading.Event()
        self.hostile = threading.Event()
        self.codes: dict[str, Counter[str]] = {}
        self.lock = threading.Lock()

    def count(self, kind: str, code: grpc.StatusCode | str) -> None:
        name = code if isinstance(code, str) else code.name
        with self.lock:
            self.codes.setdefault(kind, Counter())[name] += 1

    def stub(self, options: list | None = None) -> tuple[grpc.Channel, pb_grpc.DmgServiceStub]:
        ch = grpc.insecure_channel(self.target, options=options or OWN_CONNECTION)
        return ch, pb_grpc.DmgServiceStub(ch)

    # ---- clients -----------------------------------------------------------------------------
    def normal(self, until: Callable[[], bool], out: list[float], kind: str) -> None:
        ch, stub = self.stub()
        while not until():
            t0 = time.perf_counter()
            try:
                for _ in stub.Synthesize(self.normal_req, timeout=30):
                    pass
                out.append(time.perf_counter() - t0)
                self.count(kind, "OK")
            except grpc.RpcError as e:
                self.count(kind, e.code())
        ch.close()

    def non_reader(self) -> None:
        while not self.hostile.is_set():
            ch, stub = self.stub(NON_READER)
            call = stub.ExportUsd(self.export_req)
            done = threading.Event()
            call.add_done_callback(lambda _c, d=done: d.set())
            while not done.wait(0.1) and not self.hostile.is_set():
                pass
            self.count("non-reader", call.code() if done.is_set() else "left")
            call.cancel()
            ch.close()

    def max_options(self) -> None:
        ch, stub = self.stub()
        while not self.hostile.is_set():
            call = stub.Synthesize(self.max_req)
            try:
                for _ in call:
                    if self.hostile.is_set():
                        call.cancel()
                self.count("max-options", "OK")
            except grpc.RpcError as e:
                self.count("max-options", e.code())
                if e.code() == grpc.StatusCode.RESOURCE_EXHAUSTED:
                    self.hostile.wait(0.2)
        ch.close()

    def slow_reader(self) -> None:
        ch, stub = self.stub()
        while not self.hostile.is_set():
            try:
                for _ in stub.Synthesize(self.slow_req):
                    if self.hostile.wait(0.5):
                        break
                self.count("slow-reader", "OK")
            except grpc.RpcError as e:
                self.count("slow-reader", e.code())
        ch.close()

    def canceller(self) -> None:
        ch, stub = self.stub()
        while not self.hostile.is_set():
            call = stub.Synthesize(self.long_req)
            try:
                next(call)
                next(call)
                call.cancel()
                self.count("canceller", "CANCELLED")
            except grpc.RpcError as e:
                self.count("canceller", e.code())
            self.hostile.wait(0.3)
        ch.close()

    def deadline(self) -> None:
        ch, stub = self.stub()
        while not self.hostile.is_set():
            try:
                for _ in stub.Synthesize(self.long_req, timeout=0.3):
                    pass
                self.count("deadline", "OK")
            except grpc.RpcError as e:
                self.count("deadline", e.code())
            self.hostile.wait(0.3)
        ch.close()

    def oversize_client(self) -> None:
        ch, stub = self.stub()
        i = 0
        while not self.hostile.is_set():
            try:
                for _ in stub.Synthesize(self.oversize[i % len(self.oversize)], timeout=10):
                    pass
                self.count("oversize", "OK")
            except grpc.RpcError as e:
                self.count("oversize", e.code())
            i += 1
            self.hostile.wait(0.2)
        ch.close()


def sample(server: Server, target: str, stop: threading.Event, out: list) -> None:
    ch = grpc.insecure_channel(target, options=OWN_CONNECTION)
    health = health_pb2_grpc.HealthStub(ch)
    t0 = time.perf_counter()
    while not stop.wait(0.5):
        try:
            st = health_pb2.HealthCheckResponse.ServingStatus.Name(
                health.Check(health_pb2.HealthCheckRequest(), timeout=1.0).status)
        except grpc.RpcError as e:
            st = e.code().name
        out.append((time.perf_counter() - t0, tree_rss_mb(server.proc.pid), st))
    ch.close()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--index", help="index file (default: the bandai-namco-1 dataset's)")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 2)
    ap.add_argument("--baseline", type=float, default=10.0, help="seconds unloaded")
    ap.add_argument("--duration", type=float, default=30.0, help="seconds of chaos")
    ap.add_argument("--settle", type=float, default=5.0, help="seconds before 'after'")
    ap.add_argument("--log", help="also write the server's log to this file")
    ap.add_argument("--server-arg", action="append", default=[],
                    help="extra dmg-server argument (repeatable), e.g. --server-arg=--stall-s=2")
    args = ap.parse_args()
    print_machine()
    db, index = open_database(args.index, None)
    server = Server(index, args.workers, args.server_arg)
    target = f"127.0.0.1:{server.port}"
    print(f"server: pid {server.proc.pid}, {args.workers} workers, {db.num_frames} frames, "
          f"args {args.server_arg or 'defaults'}")
    chaos = Chaos(target, db)
    samples: list[tuple[float, float, str]] = []
    stop_sampling = threading.Event()
    threading.Thread(target=sample, args=(server, target, stop_sampling, samples),
                     daemon=True).start()
    try:
        # warm-up, then the unloaded baseline
        warm: list[float] = []
        n_end = time.perf_counter() + 2.0
        chaos.normal(lambda: time.perf_counter() > n_end, warm, "warm-up")
        rss_base = tree_rss_mb(server.proc.pid)
        split_base = rss_breakdown(server.proc.pid)
        base: list[float] = []
        t_end = time.perf_counter() + args.baseline
        chaos.normal(lambda: time.perf_counter() > t_end, base, "normal (unloaded)")
        t_chaos = len(samples)
        hostile = [chaos.non_reader] * 4 + [chaos.max_options] * 2 + [
            chaos.slow_reader, chaos.canceller, chaos.deadline, chaos.oversize_client]
        threads = [threading.Thread(target=f, daemon=True) for f in hostile]
        for t in threads:
            t.start()
        time.sleep(1.0)  # let them take their slots first
        loaded: list[float] = []
        t_end = time.perf_counter() + args.duration
        chaos.normal(lambda: time.perf_counter() > t_end, loaded, "normal (chaos)")
        chaos.hostile.set()
        t_after = len(samples)
        for t in threads:
            t.join(60)
        time.sleep(args.settle)
        rss_after = tree_rss_mb(server.proc.pid)
        split_after = rss_breakdown(server.proc.pid)
        after: list[float] = []
        t_end = time.perf_counter() + min(args.baseline, 5.0)
        chaos.normal(lambda: time.perf_counter() > t_end, after, "normal (after)")
    finally:
        stop_sampling.set()
        server.stop()
    if args.log:
        Path(args.log).write_text("".join(server.lines))

    b99, l99 = _pct(base, 99), _pct(loaded, 99)
    ok = chaos.codes.get("normal (chaos)", Counter())
    total = sum(ok.values())
    print("\nnormal calls (Synthesize, 3 keys 1 s apart, default options, one client):")
    for name, v in (("unloaded", base), ("chaos", loaded), ("after", after)):
        print(f"  {name:9s} n={len(v):4d}  p50 {1000 * _pct(v, 50):7.1f} ms  "
              f"p99 {1000 * _pct(v, 99):7.1f} ms")
    print(f"  p99 chaos / unloaded: {l99 / b99:.2f}x (target <= 3x)")
    print(f"  success under chaos: {ok['OK']}/{total} = {100 * ok['OK'] / max(1, total):.1f}% "
          "(target >= 99%)")
    print("\nstatus codes by client:")
    for kind, c in chaos.codes.items():
        print(f"  {kind:18s} " + ", ".join(f"{k} {n}" for k, n in c.most_common()))
    rss = [s[1] for s in samples]
    peak = max(rss[t_chaos:t_after] or [float("nan")])
    print(f"\nserver memory (VmRSS, server + workers): baseline {rss_base:.0f} MB, peak under "
          f"chaos {peak:.0f} MB, after {rss_after:.0f} MB "
          f"({100 * (rss_after / rss_base - 1):+.1f}%, target within 10%)")
    print(f"  per process (server + workers, MB): baseline {split_base}; after {split_after}")
    step = max(1, len(samples) // 16)
    print("  timeline (s, MB, health): " + "; ".join(
        f"{t:.0f} {m:.0f} {h}" for t, m, h in samples[::step]))
    health = Counter(s[2] for s in samples[t_chaos:t_after])
    print(f"  health under chaos: {dict(health)}")
    lat = [float(m.group(1)) for line in server.lines
           if (m := re.search(r"stopped ([\d.]+) ms after its cancel", line))]
    if lat:
        print(f"\ncancel/deadline -> job end (server log, n={len(lat)}): p50 {_pct(lat, 50):.1f} "
              f"ms, p99 {_pct(lat, 99):.1f} ms, max {max(lat):.1f} ms "
              f"({sum(v <= 50 for v in lat)}/{len(lat)} within 50 ms)")
    kills = Counter(m.group(1) for line in server.lines
                    if (m := re.search(r"(still runs|uses \d+ MiB)", line)))
    ended = Counter(m.group(1) for line in server.lines
                    if (m := re.search(r"ending a call from \S+ \((\w+)\)", line)))
    restarts = sum("starting a new one" in line for line in server.lines)
    recycled = sum("recycling it" in line for line in server.lines)
    print(f"calls ended by the server: {dict(ended)}; worker kills: "
          f"{dict(kills) or 0}; restarts {restarts}; workers recycled for memory {recycled}")
    if loaded:
        print(f"  (mean normal latency under chaos {1000 * statistics.fmean(loaded):.0f} ms)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
