"""Soak benchmark (issue 12): many clients for minutes against one server, bounded.

    python bench/soak.py                                        # 16 clients, 10 minutes, dataset 2
    python bench/soak.py --minutes 1 --clients 8                # a quick check
    python bench/soak.py --index /tmp/split3/d1.dmgidx --plot /tmp/soak.png

Loopback only: it starts a ``dmg-server`` subprocess on 127.0.0.1 (``--workers``, the pair
cache at ``--cache-mb``, metrics on a free port) and runs ``--clients`` client threads, each
on its own connection, for ``--minutes``. Each client loops: think (uniform 0 to
``--think-s`` s), then one call, drawn at random:

- ``normal`` (70 %): one of a fixed set of ``--requests`` requests (3 to 6 walk keys 1 s
  apart, each screened once with the library, so a crash of the engine on odd keys is not
  counted here), half of the time with one key moved to one of 3 other frames (cache misses
  on the edited pairs, hits on the rest); expected OK;
- ``invalid`` (15 %): k = 0, an unknown clip, a frame past the clip's end, one key only, or
  decreasing times; expected INVALID_ARGUMENT or NOT_FOUND, the code each case must give;
- ``cancelled`` (15 %): a 6-key request bypassing the cache, cancelled after its first pair
  or after 0-300 ms; expected CANCELLED (or OK when it finished first).

RESOURCE_EXHAUSTED (the server's documented backpressure when every slot and the queue are
taken) is counted apart; the client backs off 0.2 s. Every other code is unexpected.

A sampler records, every ``--sample-s`` s: health (``grpc.health.v1``), and the memory of the
server and its workers: the sum of VmRSS and the sum of PSS (the memory-mapped index is
shared: PSS splits it among the processes instead of counting it once per process).

Prints the machine, calls by kind and status code, unexpected codes (target 0), normal-call
latency p50/p99 in the first and the last fifth of the run, memory after warm-up (the first
fifth, at least 60 s when the run is long enough): the median over a window of a tenth of
the run right after it against the median over the last tenth (target: within 5 %), and the
largest sample, health (target: SERVING at every sample), the server's own counters from its
metrics endpoint, and with ``--plot`` a picture of memory and call rate over time.
"""

from __future__ import annotations

import argparse
import os
import random
import re
import statistics
import sys
import threading
import time
import urllib.request
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench._machine import print_machine  # noqa: E402
from bench.chaos import OWN_CONNECTION, Server, _tree, tree_rss_mb  # noqa: E402
from dmg.index import Database  # noqa: E402
from dmg.synthesis import Keyframe, SynthesisOptions, synthesize  # noqa: E402
from dmg.v1 import dmg_pb2 as pb  # noqa: E402
from dmg.v1 import dmg_pb2_grpc as pb_grpc  # noqa: E402
from dmg.wire import keyframe_to_proto, options_to_proto  # noqa: E402

DEFAULT_INDEX = "/tmp/split3/d2_train.dmgidx"
EXPECTED = {
    "normal": {"OK"},
    "invalid": {"INVALID_ARGUMENT", "NOT_FOUND"},
    "cancelled": {"CANCELLED", "OK"},
}
BACKPRESSURE = "RESOURCE_EXHAUSTED"


def pss_mb(pid: int) -> float:
    """Proportional set size of one process, MB (shared pages split among their users)."""
    try:
        with open(f"/proc/{pid}/smaps_rollup") as f:
            for line in f:
                if line.startswith("Pss:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


def walk_keys(db: Database, n: int, rng: random.Random) -> list[Keyframe]:
    clips = [i for i, lab in enumerate(db.clip_labels) if lab.get("content") == "walk"]
    clips = clips or list(range(db.num_clips))
    out = []
    for i in range(n):
        c = rng.choice(clips)
        frames = int(db.clip_stops[c] - db.clip_starts[c])
        out.append(Keyframe(time_s=float(i), clip=db.clip_names[c], frame=rng.randrange(frames)))
    return out


@dataclass
class Normal:
    """A screened request and, per key, 3 other frames it may be moved to."""

    keys: list[Keyframe]
    seed: int
    alternatives: list[list[int]]


def build_requests(db: Database, n: int, rng: random.Random) -> list[Normal]:
    out: list[Normal] = []
    tries = 0
    while len(out) < n and tries < 20 * n:
        tries += 1
        keys = walk_keys(db, rng.randint(3, 6), rng)
        seed = rng.randrange(2**31)
        alts = []
        for k in keys:
            c = db.clip_index(k.clip or "")
            frames = int(db.clip_stops[c] - db.clip_starts[c])
            alts.append([rng.randrange(frames) for _ in range(3)])
        try:
            for _ in synthesize(db, keys, SynthesisOptions(seed=seed)):
                pass
        except Exception:  # noqa: BLE001 - a request the engine fails on is left out
            continue
        out.append(Normal(keys, seed, alts))
    print(f"  {len(out)} normal requests ({tries - len(out)} left out: the library raised)")
    return out


class Soak:
    def __init__(self, target: str, db: Database, args: argparse.Namespace) -> None:
        self.target = target
        self.args = args
        self.db = db
        rng = random.Random(args.seed)
        print("screening requests with the library...")
        self.normals = build_requests(db, args.requests, rng)
        long_keys = walk_keys(db, 6, rng)
        self.cancel_req = pb.SynthesizeRequest(
            keyframes=[keyframe_to_proto(k) for k in long_keys],
            options=pb.SynthesisOptions(bypass_cache=True, max_iterations=40))
        ok = self.normals[0].keys
        c0 = db.clip_index(ok[0].clip or "")
        n0 = int(db.clip_stops[c0] - db.clip_starts[c0])

        def req(keys: list[Keyframe], **opts: int) -> pb.SynthesizeRequest:
            return pb.SynthesizeRequest(keyframes=[keyframe_to_proto(k) for k in keys],
                                        options=pb.SynthesisOptions(**opts))

        unknown = [Keyframe(0.0, clip="no-such-clip", frame=0), *ok[1:]]
        past_end = [Keyframe(0.0, clip=ok[0].clip, frame=n0 + 5), *ok[1:]]
        backwards = [Keyframe(1.0, clip=ok[0].clip, frame=0), Keyframe(0.5, clip=ok[0].clip,
                                                                        frame=1)]
        self.invalid_requests = [
            (req(ok, k=0), "INVALID_ARGUMENT"),
            (req(unknown), "NOT_FOUND"),
            (req(past_end), "NOT_FOUND"),
            (req(ok[:1]), "INVALID_ARGUMENT"),
            (req(backwards), "INVALID_ARGUMENT"),
        ]
        self.codes: dict[str, Counter[str]] = {k: Counter() for k in EXPECTED}
        self.wrong_invalid = 0  # an invalid call refused with another code than its own
        self.latency: list[tuple[float, float]] = []  # (t since start, s) of normal calls
        self.lock = threading.Lock()
        self.stop = threading.Event()
        self.t0 = time.perf_counter()

    def count(self, kind: str, code: str) -> None:
        with self.lock:
            self.codes[kind][code] += 1

    def client(self, i: int) -> None:
        rng = random.Random(self.args.seed * 1000 + i)
        ch = grpc.insecure_channel(self.target, options=OWN_CONNECTION)
        stub = pb_grpc.DmgServiceStub(ch)
        while not self.stop.wait(rng.uniform(0, self.args.think_s)):
            r = rng.random()
            kind = "normal" if r < 0.70 else "invalid" if r < 0.85 else "cancelled"
            try:
                code = getattr(self, kind)(stub, rng)
            except grpc.RpcError as e:
                code = e.code().name
            except Exception as e:  # noqa: BLE001 - counted (unexpected), the client goes on
                code = f"client error {type(e).__name__}"
            self.count(kind, code)
            if code == BACKPRESSURE:
                self.stop.wait(0.2)
        ch.close()

    def normal(self, stub: pb_grpc.DmgServiceStub, rng: random.Random) -> str:
        n = rng.choice(self.normals)
        keys = list(n.keys)
        if rng.random() < 0.5:
            j = rng.randrange(len(keys))
            k = keys[j]
            keys[j] = Keyframe(k.time_s, clip=k.clip, frame=rng.choice(n.alternatives[j]))
        request = pb.SynthesizeRequest(keyframes=[keyframe_to_proto(k) for k in keys],
                                       options=options_to_proto(SynthesisOptions(seed=n.seed)))
        t = time.perf_counter()
        for _ in stub.Synthesize(request, timeout=60):
            pass
        with self.lock:
            self.latency.append((t - self.t0, time.perf_counter() - t))
        return "OK"

    def invalid(self, stub: pb_grpc.DmgServiceStub, rng: random.Random) -> str:
        request, want = rng.choice(self.invalid_requests)
        try:
            for _ in stub.Synthesize(request, timeout=30):
                pass
        except grpc.RpcError as e:
            got = e.code().name
            if got in EXPECTED["invalid"] and got != want:
                with self.lock:
                    self.wrong_invalid += 1
            raise
        return "OK"  # unexpected: an invalid request was served

    def cancelled(self, stub: pb_grpc.DmgServiceStub, rng: random.Random) -> str:
        call = stub.Synthesize(self.cancel_req, timeout=60)
        if rng.random() < 0.5:
            for msg in call:
                if msg.HasField("pair"):
                    break
            else:
                return "OK"
        else:
            time.sleep(rng.uniform(0, 0.3))
        call.cancel()
        try:
            for _ in call:
                pass
        except grpc.RpcError as e:
            return e.code().name
        return "OK"


def sampler(server: Server, target: str, stop: threading.Event, t0: float, every_s: float,
            out: list[tuple[float, float, float, int, str]]) -> None:
    ch = grpc.insecure_channel(target, options=OWN_CONNECTION)
    health = health_pb2_grpc.HealthStub(ch)
    while not stop.wait(every_s):
        try:
            st = health_pb2.HealthCheckResponse.ServingStatus.Name(
                health.Check(health_pb2.HealthCheckRequest(), timeout=2.0).status)
        except grpc.RpcError as e:
            st = e.code().name
        pids = _tree(server.proc.pid)
        out.append((time.perf_counter() - t0, tree_rss_mb(server.proc.pid),
                    sum(pss_mb(p) for p in pids), len(pids), st))
    ch.close()


def scrape(port: int) -> dict[str, float]:
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5) as r:
        text = r.read().decode()
    out: dict[str, float] = {}
    for line in text.splitlines():
        if line and not line.startswith("#"):
            name, _, value = line.rpartition(" ")
            out[name] = float(value)
    return out


def _pct(values: list[float], q: float) -> float:
    if not values:
        return float("nan")
    s = sorted(values)
    return s[min(len(s) - 1, int(round(q / 100 * (len(s) - 1))))]


def plot(path: str, samples: list, latency: list, warm_s: float, title: str) -> None:
    import matplotlib.pyplot as plt  # noqa: PLC0415 - only with --plot

    t = [s[0] / 60 for s in samples]
    fig, (a, b) = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    a.plot(t, [s[1] for s in samples], label="sum of VmRSS (server + workers)")
    a.plot(t, [s[2] for s in samples], label="sum of PSS")
    a.axvline(warm_s / 60, color="grey", ls="--", label="end of warm-up")
    a.set_ylabel("MB")
    a.set_ylim(bottom=0)
    a.legend(loc="lower left", fontsize="small")
    a.set_title(title)
    lt = [x[0] / 60 for x in latency]
    b.plot(lt, [1000 * x[1] for x in latency], ".", ms=2, alpha=0.5)
    b.set_yscale("log")
    b.set_ylabel("normal call, ms")
    b.set_xlabel("minutes")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    print(f"picture: {path}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--index", default=DEFAULT_INDEX)
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--clients", type=int, default=16)
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 2)
    ap.add_argument("--cache-mb", type=float, default=16.0,
                    help="server pair cache (default 16: it fills during warm-up)")
    ap.add_argument("--think-s", type=float, default=2.0,
                    help="longest pause of a client between calls (default 2)")
    ap.add_argument("--requests", type=int, default=24, help="normal requests (default 24)")
    ap.add_argument("--sample-s", type=float, default=2.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--plot", help="write a PNG of memory and latency over time here")
    ap.add_argument("--server-arg", action="append", default=[],
                    help="extra dmg-server argument (repeat)")
    args = ap.parse_args()
    print_machine()
    db = Database.load(args.index)
    print(f"index: {args.index}: {db.num_clips} clips, {db.num_frames} frames")
    server = Server(args.index, args.workers, ["--cache-mb", str(args.cache_mb),
                                               "--metrics-port", "0", *args.server_arg])
    target = f"127.0.0.1:{server.port}"
    mport = next((int(m.group(1)) for line in server.lines
                  if (m := re.search(r"metrics on http://\S+:(\d+)/metrics", line))), 0)
    print(f"server pid {server.proc.pid} on {target} ({args.workers} workers + express), "
          f"cache {args.cache_mb:g} MiB, {args.clients} clients for {args.minutes:g} min")
    soak = Soak(target, db, args)
    samples: list[tuple[float, float, float, int, str]] = []
    stop_sampler = threading.Event()
    soak.t0 = time.perf_counter()
    st = threading.Thread(target=sampler, args=(server, target, stop_sampler, soak.t0,
                                                args.sample_s, samples), daemon=True)
    st.start()
    clients = [threading.Thread(target=soak.client, args=(i,), daemon=True)
               for i in range(args.clients)]
    for c in clients:
        c.start()
    total_s = 60 * args.minutes
    try:
        while (el := time.perf_counter() - soak.t0) < total_s:
            time.sleep(min(30.0, total_s - el))
            with soak.lock:
                done = sum(sum(c.values()) for c in soak.codes.values())
            last = samples[-1] if samples else (0, 0, 0, 0, "-")
            print(f"  {el / 60:5.1f} min: {done} calls, memory RSS {last[1]:.0f} MB / PSS "
                  f"{last[2]:.0f} MB, health {last[4]}", flush=True)
    finally:
        soak.stop.set()
        for c in clients:
            c.join(90)
        stop_sampler.set()
        st.join(10)
        counters = scrape(mport) if mport else {}
        server.stop()

    print("\ncalls by kind and status code:")
    unexpected = 0
    for kind, codes in soak.codes.items():
        bad = {c: n for c, n in codes.items() if c not in EXPECTED[kind] and c != BACKPRESSURE}
        unexpected += sum(bad.values())
        cells = ", ".join(f"{c} {n}" for c, n in codes.most_common())
        print(f"  {kind:>9}: {cells}" + (f"   UNEXPECTED: {bad}" if bad else ""))
    backpressure = sum(c[BACKPRESSURE] for c in soak.codes.values())
    total = sum(sum(c.values()) for c in soak.codes.values())
    print(f"  {total} calls in {total_s / 60:.1f} min ({total / total_s:.1f}/s); unexpected "
          f"status codes: {unexpected + soak.wrong_invalid} (target 0; of them invalid calls "
          f"refused with another code than their own: {soak.wrong_invalid}); "
          f"{BACKPRESSURE} (backpressure, retried): {backpressure}")
    fifth = total_s / 5
    early = [d for t, d in soak.latency if t < fifth]
    late = [d for t, d in soak.latency if t >= total_s - fifth]
    print(f"normal calls: p50 {1000 * _pct(early, 50):.0f} / p99 {1000 * _pct(early, 99):.0f} ms "
          f"in the first fifth, p50 {1000 * _pct(late, 50):.0f} / p99 {1000 * _pct(late, 99):.0f}"
          f" ms in the last")
    warm_s = max(fifth, min(60.0, total_s / 2))
    # Memory swings with the jobs running at a sample (tens of MB per worker): compare the
    # median of a window just after warm-up with the median of the last window (each a tenth
    # of the run), and show the largest sample.
    window = max(3 * args.sample_s, total_s / 10)
    ref = [s for s in samples if warm_s <= s[0] < warm_s + window]
    after = [s for s in samples if s[0] >= warm_s]
    end = [s for s in samples if s[0] >= total_s - window]
    if ref and end:
        for col, name in ((1, "sum of VmRSS"), (2, "sum of PSS")):
            r0 = statistics.median(s[col] for s in ref)
            r1 = statistics.median(s[col] for s in end)
            mx = max(s[col] for s in after)
            print(f"memory, {name}: median {r0:.0f} MB after warm-up ({warm_s:.0f} s + "
                  f"{window:.0f} s), {r1:.0f} MB over the last {window:.0f} s "
                  f"({100 * (r1 / r0 - 1):+.1f} %; target within 5 %), largest sample "
                  f"{mx:.0f} MB ({100 * (mx / r0 - 1):+.1f} %)")
    health = Counter(s[4] for s in samples)
    print(f"health at {len(samples)} samples: {dict(health)}"
          f" ({'SERVING throughout' if set(health) == {'SERVING'} else 'NOT always SERVING'})")
    procs = Counter(s[3] for s in samples)
    print(f"processes (server + workers) per sample: {dict(procs)}")
    if counters:
        keys = ("dmg_worker_restarts_total", "dmg_worker_recycled_total",
                "dmg_worker_killed_total", "dmg_rejected_total", "dmg_cache_hits_total",
                "dmg_cache_misses_total", "dmg_cache_bypassed_total", "dmg_cache_evictions_total",
                "dmg_cache_bytes", "dmg_jobs_total")
        print("server counters: " + ", ".join(f"{k.removeprefix('dmg_')} {counters.get(k, 0):g}"
                                             for k in keys))
        by_code = {k: v for k, v in counters.items() if k.startswith("dmg_calls_total{")}
        print("server calls: " + ", ".join(f"{k[len('dmg_calls_total'):]} {v:g}"
                                           for k, v in sorted(by_code.items())))
    if args.plot:
        plot(args.plot, samples, soak.latency, warm_s,
             f"soak: {args.clients} clients, {args.minutes:g} min, {Path(args.index).name}")
    return 0 if unexpected + soak.wrong_invalid == 0 and set(health) == {"SERVING"} else 1


if __name__ == "__main__":
    sys.exit(main())
