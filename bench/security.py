"""What security and replicas cost, and what a dying replica does to callers.

1. **TLS + token overhead.** Three ``dmg-server`` subprocesses over the same index: two
   plaintext (A and B; their difference is the noise floor between server processes) and
   one with TLS and ``--tokens``; the same Synthesize calls rotate between them, one at a
   time (so machine noise hits all alike). Per call: wall time per pair and time to the
   first pair; per side: medians, and the ratio secure / plaintext (target <= 1.05).
   ``DescribeDatabase`` (one large message) shows the transport's own share.
   1b. Because two identical server processes differ by more than 5 % on this shared
   machine, the cost itself is measured apart: a recorded real stream replayed from one
   process over plaintext and over TLS + token (the real interceptor), read by DmgClient;
   the extra milliseconds per pair, as a share of part 1's per-pair latency.
2. **Killing one of three replicas.** Three TLS + token servers, ONE client over all three
   (``round_robin``), ``--calls`` calls ``--concurrency`` at a time; halfway, one server gets
   SIGKILL. Reported: failed calls (target 0), streams resumed, calls per server (each
   server's per-call log line), and call latency before and after the kill.

Loopback only, bounded by ``--calls``. Certificates are made at start (tests/pki.py).

    python bench/security.py [--index /tmp/split3/d2_train.dmgidx] [--calls 40]
"""

from __future__ import annotations

import argparse
import re
import signal
import statistics
import sys
import tempfile
import threading
import time
from collections.abc import Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import grpc
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # `bench._machine` when run as `python bench/security.py`
sys.path.insert(0, str(REPO / "tests"))  # the test PKI helper

from pki import make_pki  # noqa: E402

from bench._machine import print_machine  # noqa: E402
from dmg.synthesis import Keyframe, SynthesisOptions  # noqa: E402
from dmg.v1 import dmg_pb2 as pb  # noqa: E402
from dmg.wire import keyframe_to_proto, options_to_proto  # noqa: E402
from dmg_clients.client import DmgClient, DmgRpcError, PairEvent  # noqa: E402
from dmg_server import auth  # noqa: E402
from dmg_server.process import ServerProcess  # noqa: E402

CALL_LINE = re.compile(r"call /dmg\.v1\.DmgService/Synthesize by ")


class Server(ServerProcess):
    """A ``dmg-server`` subprocess on 127.0.0.1 (:class:`dmg_server.process.ServerProcess`)."""

    def __init__(self, args: Sequence[str]) -> None:
        super().__init__(["--host", "127.0.0.1", "--port", "0", *args])

    def wait(self) -> None:
        if not self.wait_ready(300):
            raise SystemExit("a server never got ready:\n" + "".join(self.lines[-20:]))

    def calls(self) -> int:
        return self.count(CALL_LINE)


def _keys(client: DmgClient, pairs: int, gap_s: float) -> list[Keyframe]:
    info = client.describe()
    clip = max(info.clips, key=lambda c: c.frame_count)
    step = int(round(gap_s * info.fps))
    return [Keyframe(gap_s * i, clip=clip.name, frame=(i * step) % (clip.frame_count - 1))
            for i in range(pairs + 1)]


def _timed_call(client: DmgClient, keys: list[Keyframe], seed: int) -> tuple[float, float, int]:
    """``(wall s, time to first pair s, resumes)`` of one Synthesize call."""
    t0 = time.perf_counter()
    first = None
    stream = client.synthesize(keys, SynthesisOptions(seed=seed))
    for ev in stream:
        if first is None and isinstance(ev, PairEvent):
            first = time.perf_counter() - t0
    return time.perf_counter() - t0, first or float("nan"), stream.resumes


def _pct(xs: list[float], q: float) -> float:
    return float(np.percentile(xs, q)) if xs else float("nan")


def overhead(args: argparse.Namespace, pki, tokens: Path, token: str) -> float:  # type: ignore[no-untyped-def]
    """Part 1; returns the plaintext per-pair median (s), after part 1b ran on its server."""
    print("\n== 1. TLS + token against plaintext, same index, calls alternating ==")
    print("  two plaintext servers (A, B: their difference is the noise floor between two "
          "server processes) and one TLS + token server")
    base = ["--index", args.index, "--workers", "1", "--express-workers", "0",
            "--log-level", "INFO"]
    servers = {
        "plaintext A": Server(base),
        "plaintext B": Server(base),
        "TLS+token": Server([*base, "--tls-cert", str(pki.server_cert), "--tls-key",
                             str(pki.server_key), "--tokens", str(tokens)]),
    }
    clients: dict[str, DmgClient] = {}
    try:
        for srv in servers.values():
            srv.wait()
        for name, srv in servers.items():
            clients[name] = (
                DmgClient(f"localhost:{srv.port}", tls_ca=pki.ca, token=token, timeout=300)
                if name == "TLS+token" else DmgClient(f"127.0.0.1:{srv.port}", timeout=300))
        names = list(servers)
        keys = _keys(clients[names[0]], args.pairs, 2.0)
        for c in clients.values():  # warm every side: first calls pay one-off costs
            for s in range(2):
                _timed_call(c, keys, s)
        per_pair: dict[str, list[float]] = {n: [] for n in names}
        first: dict[str, list[float]] = {n: [] for n in names}
        describe: dict[str, list[float]] = {n: [] for n in names}
        n = max(4, args.calls // 2)
        for i in range(n):
            for name in names[i % 3:] + names[: i % 3]:  # every side first as often
                c = clients[name]
                wall, ttfp, _ = _timed_call(c, keys, i)  # same seed, same work, each side
                per_pair[name].append(wall / args.pairs)
                first[name].append(ttfp)
                t0 = time.perf_counter()
                c.describe()
                describe[name].append(time.perf_counter() - t0)
            if (i + 1) % max(1, n // 5) == 0:
                print(f"  {i + 1}/{n} rounds", flush=True)
        print(f"\n  {n} calls per side, {args.pairs} pairs of 2 s each (default options, seed = "
              "round)")
        print(f"  {'':12} {'per pair ms (median)':>22} {'first pair ms':>15} "
              f"{'describe ms':>12}")
        for name in names:
            print(f"  {name:12} {1000 * statistics.median(per_pair[name]):22.1f} "
                  f"{1000 * statistics.median(first[name]):15.1f} "
                  f"{1000 * statistics.median(describe[name]):12.2f}")
        plain = per_pair["plaintext A"] + per_pair["plaintext B"]
        ratio = statistics.median(per_pair["TLS+token"]) / statistics.median(plain)
        floor = (statistics.median(per_pair["plaintext B"])
                 / statistics.median(per_pair["plaintext A"]))
        print(f"  per-pair ratio TLS+token / plaintext (A and B pooled): {ratio:.3f} "
              f"(target <= 1.05); noise floor plaintext B / A: {floor:.3f}")
        dplain = describe["plaintext A"] + describe["plaintext B"]
        dr = statistics.median(describe["TLS+token"]) / statistics.median(dplain)
        print(f"  DescribeDatabase (one message, the transport alone): ratio {dr:.2f}")
        args._plain_port = servers["plaintext A"].port
        transport(args, pki, tokens, token, statistics.median(plain))
        return statistics.median(plain)
    finally:
        for c in clients.values():
            c.close()
        for srv in servers.values():
            srv.stop()


def transport(args: argparse.Namespace, pki, tokens: Path, token: str,  # type: ignore[no-untyped-def]
              per_pair_s: float) -> None:
    print("\n== 1b. what TLS + token add per pair, without the synthesis noise ==")
    print("  one process serves a recorded Synthesize stream (the real header, pair and summary "
          "messages of a dataset call) over plaintext and over TLS + token (the real "
          "interceptor); DmgClient reads it, parsing every pair, rotating sides")
    with DmgClient(f"127.0.0.1:{args._plain_port}", timeout=300) as c:
        keys = _keys(c, args.pairs, 2.0)
        req = _request_of(keys)
        call = c.stub.Synthesize(req, timeout=300)
        recorded = [m.SerializeToString() for m in call]
    pair_bytes = [len(b) for b in recorded[1:-1]]

    def replay(_request: bytes, _context: grpc.ServicerContext) -> Iterator[bytes]:
        yield from recorded

    def server(creds: grpc.ServerCredentials | None,
               interceptors: list[grpc.ServerInterceptor]) -> tuple[grpc.Server, int]:
        srv = grpc.server(ThreadPoolExecutor(4), interceptors=interceptors)
        srv.add_generic_rpc_handlers((grpc.method_handlers_generic_handler(
            "dmg.v1.DmgService", {"Synthesize": grpc.unary_stream_rpc_method_handler(
                replay, response_serializer=lambda b: b)}),))
        port = (srv.add_secure_port("127.0.0.1:0", creds) if creds
                else srv.add_insecure_port("127.0.0.1:0"))
        srv.start()
        return srv, port

    creds = grpc.ssl_server_credentials([(pki.server_key.read_bytes(),
                                          pki.server_cert.read_bytes())])
    plain, pport = server(None, [])
    secure, sport = server(creds, [auth.TokenInterceptor(auth.TokenStore(tokens))])
    try:
        with DmgClient(f"127.0.0.1:{pport}", timeout=60) as pc, \
                DmgClient(f"localhost:{sport}", tls_ca=pki.ca, token=token, timeout=60) as sc:
            sides = {"plaintext": pc, "TLS+token": sc}
            times: dict[str, list[float]] = {n: [] for n in sides}
            for c in sides.values():  # connect and warm
                for _ in range(5):
                    list(c.synthesize_request(req))
            reps = 400
            for i in range(reps):
                for name in (list(sides) if i % 2 else list(sides)[::-1]):
                    t0 = time.perf_counter()
                    list(sides[name].synthesize_request(req))
                    times[name].append((time.perf_counter() - t0) / args.pairs)
        med = {n: statistics.median(v) for n, v in times.items()}
        extra = med["TLS+token"] - med["plaintext"]
        print(f"  {reps} replays per side of {args.pairs} pairs "
              f"({statistics.mean(pair_bytes) / 1024:.0f} KiB per pair message)")
        for n, v in med.items():
            print(f"  {n:12} {1000 * v:8.3f} ms per pair (median; the transport and the "
                  "client's parsing, no synthesis)")
        share = 100 * extra / per_pair_s
        print(f"  TLS + token add {1000 * extra:.3f} ms per pair = {share:.2f} % of the "
              f"plaintext per-pair latency of part 1 ({1000 * per_pair_s:.1f} ms); target <= 5 %")
    finally:
        plain.stop(None)
        secure.stop(None)


def _request_of(keys: list[Keyframe]) -> pb.SynthesizeRequest:
    return pb.SynthesizeRequest(keyframes=[keyframe_to_proto(k) for k in keys],
                                options=options_to_proto(SynthesisOptions(seed=1)))


def kill_one(args: argparse.Namespace, pki, tokens: Path, token: str) -> None:  # type: ignore[no-untyped-def]
    print("\n== 2. three replicas behind one client, one killed (SIGKILL) halfway ==")
    flags = ["--index", args.index, "--workers", "1", "--express-workers", "0",
             "--max-concurrent", "6", "--max-per-peer", "6", "--log-level", "DEBUG",
             "--tls-cert", str(pki.server_cert), "--tls-key", str(pki.server_key),
             "--tokens", str(tokens)]
    reps = [Server(flags) for _ in range(3)]
    try:
        for r in reps:
            r.wait()
        base = [r.calls() for r in reps]
        target = ",".join(f"localhost:{r.port}" for r in reps)
        victim = reps[1]
        lock = threading.Lock()
        done = 0
        kill_time: list[float] = []
        results: list[tuple[float, float, float, int]] = []  # (end, wall, first, resumes)
        failures: list[str] = []
        with DmgClient(target, tls_ca=pki.ca, token=token, timeout=300) as client:
            keys = _keys(client, args.pairs, 2.0)

            def one(i: int) -> None:
                nonlocal done
                try:
                    wall, ttfp, resumes = _timed_call(client, keys, i)
                except DmgRpcError as e:
                    with lock:
                        failures.append(f"{e.code.name}: {e.details}")
                    return
                with lock:
                    results.append((time.monotonic(), wall, ttfp, resumes))
                    done += 1
                    if done == args.calls // 2 and not kill_time:
                        victim.proc.send_signal(signal.SIGKILL)
                        kill_time.append(time.monotonic())
                        print(f"  killed replica 2 (pid {victim.proc.pid}) after {done} calls",
                              flush=True)

            t0 = time.monotonic()
            with ThreadPoolExecutor(args.concurrency) as ex:
                list(ex.map(one, range(args.calls)))
            elapsed = time.monotonic() - t0
        per = [r.calls() - b for r, b in zip(reps, base, strict=True)]
        k = kill_time[0] if kill_time else float("inf")
        before = [w for end, w, _, _ in results if end <= k]
        after = [w for end, w, _, _ in results if end > k]
        resumed = [w for _, w, _, n in results if n]
        print(f"\n  {args.calls} calls of {args.pairs} pairs, {args.concurrency} at a time, "
              f"in {elapsed:.1f} s")
        print(f"  failed calls: {len(failures)} (target 0){'; ' if failures else ''}"
              f"{'; '.join(failures[:3])}")
        print(f"  streams resumed on another replica: {sum(n for *_, n in results)} "
              f"(in {len(resumed)} calls)")
        print(f"  Synthesize calls per server (a resumed call counts where it ran): {per}")
        print(f"  call wall time s: before the kill p50 {_pct(before, 50):.2f} p95 "
              f"{_pct(before, 95):.2f}; after p50 {_pct(after, 50):.2f} p95 {_pct(after, 95):.2f}"
              f"; resumed calls max {max(resumed) if resumed else float('nan'):.2f}")
    finally:
        for r in reps:
            r.stop()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--index", default="/tmp/split3/d2_train.dmgidx")
    ap.add_argument("--calls", type=int, default=40, help="calls per part (default 40)")
    ap.add_argument("--pairs", type=int, default=4, help="pairs per call (default 4)")
    ap.add_argument("--concurrency", type=int, default=6)
    args = ap.parse_args()
    print_machine()
    print(f"index: {args.index}")
    with tempfile.TemporaryDirectory(prefix="dmg-bench-security-") as tmp:
        pki = make_pki(Path(tmp))
        tokens = Path(tmp) / "tokens.txt"
        token = auth.add_token(tokens, "bench")
        overhead(args, pki, tokens, token)
        kill_one(args, pki, tokens, token)
    return 0


if __name__ == "__main__":
    sys.exit(main())
