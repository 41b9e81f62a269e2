"""Benchmark of the gRPC service: overhead over in-process synthesis, concurrency, memory.

    python bench/server.py                          # dataset 1, 60 s at 16 clients
    python bench/server.py --duration 10 --short 5  # a quicker run
    python bench/server.py --index db.dmgidx --clients 1,2,4,16

Prints:
1. the machine (CPU model, cores, Python, numpy, grpc versions);
2. time to first pair and per-pair latency, in-process (``dmg.synthesis.stream.synthesize`` in this
   process) vs over gRPC (a loopback server started here), and their ratio (target <= 1.10);
3. cancellation: time from the server noticing the cancel to the worker's job ending; and
   deadlines: time from the start of a call with a 0.5 s deadline to the client seeing
   DEADLINE_EXCEEDED, and the worker's stop latency;
4. throughput (requests/s, pairs/s; ``x1`` is the ratio to one client, to compare with the
   "machine parallelism" line: what N processes of pure Python get from this machine),
   request latency p50/p99 and errors by status code with 1, 2, 4, 16 concurrent clients
   against a ``dmg-server`` subprocess (``--duration`` seconds for 16 clients, ``--short``
   for the others; a client that gets RESOURCE_EXHAUSTED backs off (50 ms doubling to 0.8 s,
   jittered, reset on success) and retries,
   counted apart from errors);
5. the server's peak memory (VmHWM of the parent and each worker, and their summed PSS, since
   the memory-mapped index is shared).
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import random
import re
import statistics
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import grpc
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # `bench._machine` when run as `python bench/server.py`

from bench._machine import print_machine  # noqa: E402
from dmg.index import Database  # noqa: E402
from dmg.synthesis import Keyframe, SynthesisOptions, synthesize  # noqa: E402
from dmg.v1 import dmg_pb2 as pb  # noqa: E402
from dmg.v1 import dmg_pb2_grpc as pb_grpc  # noqa: E402
from dmg_clients.client import (  # noqa: E402
    DmgClient,
    DmgRpcError,
    PairEvent,
    keyframe_to_proto,
    options_to_proto,
)
from dmg_server.main import index_path_of, open_database  # noqa: E402
from dmg_server.service import _running_server  # noqa: E402

BACKOFF_S, BACKOFF_MAX_S = 0.05, 0.8  # RESOURCE_EXHAUSTED retry delay: first, largest
DEADLINE_S = 0.5  # deadline of the "deadline" phase, seconds


def _spin(n: int) -> float:
    t = time.perf_counter()
    x = 0
    for i in range(n):
        x += i
    return time.perf_counter() - t


def machine_parallelism(procs: int) -> float:
    """Speed-up of ``procs`` processes running pure-Python work at once over one process: what
    the machine really gives (a VM's vCPUs may share a core). Throughput ratios of the
    concurrency table cannot exceed it."""
    n = 5_000_000
    one = _spin(n)
    with mp.get_context("spawn").Pool(procs) as pool:
        pool.map(_spin, [1000] * procs)  # start-up
        t = time.perf_counter()
        pool.map(_spin, [n] * procs)
        many = time.perf_counter() - t
    return procs * one / many


def _pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


def make_keys(db, n_keys: int, gap_s: float, seed: int = 0) -> list:
    """``n_keys`` keys ``gap_s`` apart, hopping between walk clips (a realistic request)."""
    rng = np.random.default_rng(seed)
    clips = [i for i, lab in enumerate(db.clip_labels) if lab.get("content") == "walk"] or list(
        range(db.num_clips)
    )
    keys = []
    for i in range(n_keys):
        c = int(rng.choice(clips))
        n = int(db.clip_stops[c] - db.clip_starts[c])
        frame = int(rng.integers(0, n))
        keys.append(Keyframe(time_s=i * gap_s, clip=db.clip_names[c], frame=frame))
    return keys


def screened_requests(db, n: int, args, first_seed: int = 0) -> list[list]:
    """``n`` random requests that the library synthesizes without raising (a request that
    crashes the engine would show up as INTERNAL over gRPC and say nothing about the server)."""
    out, seed, failures = [], first_seed, Counter()
    while len(out) < n and seed < first_seed + 20 * n:
        keys = make_keys(db, args.keys, args.gap, seed=seed)
        try:
            for _ in synthesize(db, keys, SynthesisOptions(seed=0)):
                pass
            out.append(keys)
        except Exception as e:  # noqa: BLE001 - counted and reported
            failures[f"{type(e).__name__}: {str(e)[:60]}"] += 1
        seed += 1
    for msg, count in failures.items():
        print(f"  note: {count} random request(s) skipped, the library raised {msg}")
    return out


def inprocess_run(db, keys, options) -> tuple[float, list[float]]:
    t0 = time.perf_counter()
    t_last, first, per_pair = t0, None, []
    for _seg in synthesize(db, keys, options):
        now = time.perf_counter()
        first = now - t0 if first is None else first
        per_pair.append(now - t_last)
        t_last = now
    return float(first), per_pair


def grpc_run(client, keys, options) -> tuple[float, list[float]]:
    t0 = time.perf_counter()
    t_last, first, per_pair = t0, None, []
    for ev in client.synthesize(keys, options):
        if isinstance(ev, PairEvent):
            now = time.perf_counter()
            first = now - t0 if first is None else first
            per_pair.append(now - t_last)
            t_last = now
    return float(first), per_pair


def bench_overhead(db, index: Path, args) -> None:
    print(f"\n== gRPC overhead ({args.repeats} requests of {args.keys - 1} pairs, "
          f"{args.gap} s gaps, 1 worker, one request at a time)")
    requests = screened_requests(db, args.repeats, args)
    options = SynthesisOptions(seed=0)
    inproc_first, inproc_pair, rpc_first, rpc_pair = [], [], [], []
    db.prepare()
    inprocess_run(db, requests[0], options)  # warm caches
    with _running_server(index, workers=1) as rs, DmgClient(f"127.0.0.1:{rs.port}") as client:
        grpc_run(client, requests[0], options)
        # Interleave so that drifts of the machine hit both sides alike.
        for keys in requests:
            f, p = inprocess_run(db, keys, options)
            inproc_first.append(f)
            inproc_pair += p
            f, p = grpc_run(client, keys, options)
            rpc_first.append(f)
            rpc_pair += p

        print(f"{'':24s}{'in-process':>12s}{'gRPC':>12s}{'ratio':>8s}")
        for name, a, b in (("time to first pair ms", inproc_first, rpc_first),
                           ("per-pair latency ms", inproc_pair, rpc_pair)):
            ma, mb = statistics.mean(a) * 1e3, statistics.mean(b) * 1e3
            print(f"{name:24s}{ma:12.1f}{mb:12.1f}{mb / ma:8.3f}")
        total_a, total_b = sum(inproc_pair), sum(rpc_pair)
        print(f"{'total s':24s}{total_a:12.2f}{total_b:12.2f}{total_b / total_a:8.3f}")

        print(f"\n== cancellation ({args.cancels} cancels of a long request)")
        long_keys = make_keys(db, 60, args.gap, seed=99)
        for _ in range(args.cancels):
            stream = client.synthesize(long_keys, SynthesisOptions(seed=0))
            it = iter(stream)
            next(it)
            next(it)
            stream.cancel()
            try:
                for _ev in it:
                    pass
            except Exception:  # noqa: BLE001 - CANCELLED is expected
                pass
            n = len(rs.pool.stats()["stop_latencies_s"])
            t_end = time.monotonic() + 5
            while len(rs.pool.stats()["stop_latencies_s"]) < n + 1 and time.monotonic() < t_end:
                time.sleep(0.005)
        lat = [x * 1e3 for x in rs.pool.stats()["stop_latencies_s"]]
        print(f"stop latency ms: mean {statistics.mean(lat):.1f}, max {max(lat):.1f} "
              f"(n={len(lat)}; target < 100)")

        print(f"\n== deadline ({args.cancels} calls of a long request with a "
              f"{DEADLINE_S:.1f} s deadline)")
        ends, stops = [], []
        for _ in range(args.cancels):
            n = len(rs.pool.stats()["stop_latencies_s"])
            t0 = time.perf_counter()
            try:
                for _ev in client.synthesize(long_keys, SynthesisOptions(seed=0),
                                             timeout=DEADLINE_S):
                    pass
            except DmgRpcError as e:
                if e.code != grpc.StatusCode.DEADLINE_EXCEEDED:
                    raise
            ends.append(time.perf_counter() - t0)
            t_end = time.monotonic() + 5
            while len(rs.pool.stats()["stop_latencies_s"]) < n + 1 and time.monotonic() < t_end:
                time.sleep(0.005)
            stops.append(rs.pool.stats()["stop_latencies_s"][-1])
        print(f"call start to DEADLINE_EXCEEDED s: mean {statistics.mean(ends):.3f}, "
              f"max {max(ends):.3f} (deadline {DEADLINE_S:.1f}); worker stop latency ms: "
              f"mean {statistics.mean(stops) * 1e3:.1f}, max {max(stops) * 1e3:.1f}")


def _server_memory(pid: int) -> tuple[dict[int, int], int]:
    """VmHWM (peak RSS, kB) per process of the server tree and their summed PSS (kB)."""
    pids = [pid]
    try:
        out = subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True).stdout
        pids += [int(x) for x in out.split()]
    except OSError:
        pass
    hwm, pss = {}, 0
    for p in pids:
        try:
            m = re.search(r"VmHWM:\s+(\d+)", Path(f"/proc/{p}/status").read_text())
            hwm[p] = int(m.group(1)) if m else 0
            m = re.search(r"^Pss:\s+(\d+)", Path(f"/proc/{p}/smaps_rollup").read_text(), re.M)
            pss += int(m.group(1)) if m else 0
        except OSError:
            continue
    return hwm, pss


def bench_concurrency(db, index: Path, args) -> None:
    cmd = [sys.executable, "-m", "dmg_server.main", "--index", str(index), "--port", "0",
           "--host", "127.0.0.1", "--workers", str(args.workers), "--log-level", "INFO",
           "--cache-mb", "0"]  # repeated requests: measure their computation, not the cache
    if args.max_concurrent:
        cmd += ["--max-concurrent", str(args.max_concurrent)]
    proc = subprocess.Popen(cmd, cwd=REPO, stderr=subprocess.PIPE,
                            text=True)
    port = None
    for line in proc.stderr:
        m = re.search(r"ready: .* on \S+:(\d+).*at most (\d+) concurrent", line)
        if m:
            port, limit = int(m.group(1)), int(m.group(2))
            break
    if port is None:
        raise SystemExit("server did not start")
    threading.Thread(target=proc.stderr.read, daemon=True).start()
    print(f"\n== concurrency against a dmg-server subprocess ({args.workers} workers, "
          f"max {limit} concurrent calls; requests of {args.keys - 1} pairs)")
    print(f"{'clients':>8s}{'secs':>6s}{'req/s':>8s}{'pairs/s':>9s}{'x1':>6s}{'p50 s':>8s}"
          f"{'p99 s':>8s}{'refused':>9s}  errors")
    requests = [
        pb.SynthesizeRequest(keyframes=[keyframe_to_proto(k) for k in keys],
                             options=options_to_proto(SynthesisOptions(seed=0)))
        for keys in screened_requests(db, 24, args, first_seed=1000)
    ]
    base = None
    try:
        for n_clients in args.clients:
            duration = args.duration if n_clients >= 16 else args.short
            lock = threading.Lock()
            latencies: list[float] = []
            pairs = [0]
            errors: Counter[str] = Counter()
            refused = [0]
            t_stop = time.monotonic() + duration

            def worker(i: int, lock=lock, latencies=latencies, pairs=pairs, errors=errors,
                       refused=refused, t_stop=t_stop) -> None:
                rng = random.Random(i)
                backoff = BACKOFF_S
                with grpc.insecure_channel(f"127.0.0.1:{port}") as ch:
                    stub = pb_grpc.DmgServiceStub(ch)
                    j = i
                    while time.monotonic() < t_stop:
                        req = requests[j % len(requests)]
                        j += 1
                        t0 = time.perf_counter()
                        try:
                            n = sum(1 for m in stub.Synthesize(req, timeout=120)
                                    if m.WhichOneof("message") == "pair")
                        except grpc.RpcError as e:
                            if e.code() == grpc.StatusCode.RESOURCE_EXHAUSTED:
                                with lock:
                                    refused[0] += 1
                                # Exponential backoff with jitter, as gRPC's retry policy
                                # does: a fixed 50 ms retry loop on 2 cores spends the CPU
                                # the workers need on refusals.
                                time.sleep(backoff * rng.uniform(0.5, 1.0))
                                backoff = min(backoff * 2.0, BACKOFF_MAX_S)
                            else:
                                with lock:
                                    errors[e.code().name] += 1
                            continue
                        backoff = BACKOFF_S
                        with lock:
                            latencies.append(time.perf_counter() - t0)
                            pairs[0] += n

            t0 = time.monotonic()
            threads = [threading.Thread(target=worker, args=(i,)) for i in range(n_clients)]
            for t in threads:
                t.start()
            for t in threads:
                t.join()
            secs = time.monotonic() - t0
            rps, pps = len(latencies) / secs, pairs[0] / secs
            base = base or pps
            err = ", ".join(f"{k} {v}" for k, v in errors.items()) or "0"
            print(f"{n_clients:8d}{secs:6.0f}{rps:8.2f}{pps:9.2f}{pps / base:6.2f}"
                  f"{_pct(latencies, 50):8.2f}{_pct(latencies, 99):8.2f}{refused[0]:9d}  {err}")
        hwm, pss = _server_memory(proc.pid)
        print("\n== server memory: peak RSS (VmHWM) per process: "
              + ", ".join(f"pid {p}: {v / 1024:.0f} MiB" for p, v in hwm.items())
              + f"; summed PSS now {pss / 1024:.0f} MiB")
    finally:
        proc.terminate()
        try:
            code = proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()
            code = proc.wait()
        print(f"server exit code after SIGTERM: {code}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--index", type=Path, help="index file (default: dataset 1, cached)")
    p.add_argument("--data", default="bandai-namco-1", help="dataset name or folder")
    p.add_argument("--keys", type=int, default=5, help="keyframes per request (default 5)")
    p.add_argument("--gap", type=float, default=2.0, help="seconds between keys (default 2)")
    p.add_argument("--repeats", type=int, default=10, help="requests in the overhead phase")
    p.add_argument("--cancels", type=int, default=10)
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    p.add_argument("--max-concurrent", type=int, default=None,
                   help="server admission limit (default: the server's, 2x workers)")
    p.add_argument("--clients", default="1,2,4,16", help="concurrency levels (default 1,2,4,16)")
    p.add_argument("--duration", type=float, default=60.0, help="seconds at 16+ clients")
    p.add_argument("--short", type=float, default=20.0, help="seconds at fewer clients")
    p.add_argument("--skip-overhead", action="store_true")
    args = p.parse_args(argv)
    args.clients = [int(x) for x in args.clients.split(",") if x.strip()]

    print_machine()
    print(f"  grpcio:  {grpc.__version__}")
    if args.workers > 1:
        print(f"machine parallelism: {args.workers} processes of pure-Python work run "
              f"{machine_parallelism(args.workers):.2f}x as fast as one")
    if args.index:
        db, index = Database.load(args.index), args.index
    else:
        db, index = open_database(None, args.data)
        index = Path(index_path_of(db)) if not isinstance(index, Path) else index
    print(f"database: {db.num_clips} clips, {db.num_frames} frames, {db.fps:.0f} fps ({index})")
    if not args.skip_overhead:
        bench_overhead(db, Path(index), args)
    bench_concurrency(db, Path(index), args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
