"""Client-side balancing over three replicas, one of which dies under load.

Three ``dmg-server`` processes on loopback serve the same small index behind TLS and tokens
(as a studio would run them); ONE :class:`DmgClient` targets all three
(``localhost:P1,localhost:P2,localhost:P3``: gRPC's ``round_robin`` over them). A bounded load
of Synthesize calls runs a few at a time; once half of them have finished, one server is
killed with SIGKILL (no drain: its streams break mid-way). Every call must still complete,
with exactly the frames an undisturbed call gets (a broken stream is resumed on another
replica and the pairs it had delivered are skipped), and the calls must have spread over the
servers (counted from each server's own per-call log line).
"""

from __future__ import annotations

import re
import signal
import threading
import time
from collections import Counter
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import grpc
import numpy as np
import pytest
from pki import make_pki

from dmg import synthesis
from dmg.index import Database
from dmg_clients.client import (
    DmgClient,
    DmgRpcError,
    StreamHeader,
    SynthesisResult,
    _Resume,
    channel_target,
    load_token,
    service_config,
)
from dmg_server import auth
from dmg_server.process import ServerProcess

REPO = Path(__file__).resolve().parents[1]
CALLS = 24
CONCURRENCY = 6
CALL_LINE = re.compile(r"call /dmg\.v1\.DmgService/Synthesize by ")
END_LINE = re.compile(r"ended /dmg\.v1\.DmgService/Synthesize by ")
DESCRIBE_LINE = re.compile(r"call /dmg\.v1\.DmgService/DescribeDatabase by ")


class Replica(ServerProcess):
    """One ``dmg-server`` process (:class:`dmg_server.process.ServerProcess`)."""

    def calls(self, line: re.Pattern[str] = CALL_LINE) -> int:
        return self.count(line)

    def in_flight(self) -> int:
        """Synthesize calls started and not ended, by this server's own log."""
        return self.calls() - self.calls(END_LINE)


@pytest.fixture(scope="module")
def replicas(small_index: Path, tmp_path_factory: pytest.TempPathFactory
             ) -> Iterator[tuple[list[Replica], object, str]]:
    folder = tmp_path_factory.mktemp("replicas")
    pki = make_pki(folder)
    token = auth.add_token(folder / "tokens.txt", "editor")
    args = ["--index", str(small_index), "--host", "127.0.0.1", "--port", "0",
            "--workers", "1", "--express-workers", "0", "--max-concurrent", "6",
            "--max-per-peer", "6", "--grace", "2", "--log-level", "DEBUG",
            "--tls-cert", str(pki.server_cert), "--tls-key", str(pki.server_key),
            "--tokens", str(folder / "tokens.txt")]
    reps = [Replica(args) for _ in range(3)]
    try:
        for r in reps:
            assert r.ready.wait(120), "a replica never logged ready:\n" + "".join(r.lines[-20:])
        yield reps, pki, token
    finally:
        for r in reps:
            r.stop()


def _all_connected(client: DmgClient, reps: list[Replica]) -> None:
    """Describe calls until every replica answered one: round_robin then has them all in its
    rotation (it starts with whichever connection is ready first)."""
    base = [r.calls(DESCRIBE_LINE) for r in reps]
    t_end = time.monotonic() + 30
    while any(r.calls(DESCRIBE_LINE) == b for r, b in zip(reps, base, strict=True)):
        assert time.monotonic() < t_end, "a replica never joined the client's rotation"
        client.describe(omit_clips=True)
        time.sleep(0.02)


def _keys(db: Database) -> list[synthesis.Keyframe]:
    """Five keys 1 s apart through the longest walk clip: four pairs per call."""
    best = max(range(db.num_clips), key=lambda c: db.clip_stops[c] - db.clip_starts[c])
    n = int(db.clip_stops[best] - db.clip_starts[best])
    return [synthesis.Keyframe(float(i), clip=db.clip_names[best], frame=(i * 30) % (n - 1))
            for i in range(5)]


def test_one_client_spreads_calls_and_rides_out_a_killed_replica(replicas, db) -> None:
    reps, pki, token = replicas
    target = ",".join(f"localhost:{r.port}" for r in reps)
    keys = _keys(db)
    # bypass_cache: every call computes (the pair cache answered repeats in microseconds, so
    # under load the kill sometimes found no stream in flight to resume).
    opts = synthesis.SynthesisOptions(max_iterations=6, seed=3, bypass_cache=True)
    with DmgClient(f"localhost:{reps[0].port}", tls_ca=pki.ca, token=token, timeout=60) as one:
        want = one.synthesize_motion(keys, opts).motion  # the undisturbed frames
    base = [r.calls() for r in reps]

    victim = reps[1]
    finished = 0
    lock = threading.Lock()
    killed_at: list[int] = []
    resumes: list[int] = []

    with DmgClient(target, tls_ca=pki.ca, token=token, timeout=120) as client:
        _all_connected(client, reps)

        def one_call(_i: int) -> SynthesisResult:
            nonlocal finished
            result = client.synthesize_motion(keys, opts)
            resumes.append(result.resumes)
            with lock:
                finished += 1
                halfway = finished == CALLS // 2 and not killed_at
                if halfway:
                    killed_at.append(-1)
            if halfway:
                # Halfway, at a moment the victim has a call in flight for a while (its own
                # log says so): kill it, no drain.
                t_end = time.monotonic() + 10.0
                while time.monotonic() < t_end:
                    if victim.in_flight() > 0:
                        time.sleep(0.05)  # its header (sent at once) and maybe a pair out
                        if victim.in_flight() > 0:
                            break
                    time.sleep(0.005)
                victim.proc.send_signal(signal.SIGKILL)
                killed_at[0] = victim.calls() - base[1]
            return result

        t0 = time.monotonic()
        with ThreadPoolExecutor(CONCURRENCY) as ex:
            results = list(ex.map(one_call, range(CALLS)))  # any failed call raises here
        elapsed = time.monotonic() - t0
        # Unary calls after the kill go to the survivors too.
        for _ in range(6):
            assert client.describe(omit_clips=True).frame_count == db.num_frames

    assert killed_at and victim.proc.wait(timeout=10) == -signal.SIGKILL
    assert len(results) == CALLS
    for res in results:  # every call, resumed or not: the undisturbed frames, bit for bit
        np.testing.assert_array_equal(res.motion.local_rotations, want.local_rotations)
        np.testing.assert_array_equal(res.motion.root_positions, want.root_positions)
        assert [p.pair_index for p in res.pairs] == [0, 1, 2, 3]
    per_server = Counter({i: r.calls() - base[i] for i, r in enumerate(reps)})
    print(f"\n{CALLS} calls in {elapsed:.1f} s; calls per server (resumed calls counted where "
          f"they ran): {dict(per_server)}; the killed one had {killed_at[0]} when it died; "
          f"streams resumed: {sum(resumes)}")
    # Round robin: before the kill every replica took its share.
    assert all(per_server[i] >= CALLS // 6 for i in range(3)), per_server
    assert killed_at[0] >= 2
    # After the kill the survivors served the rest (and whatever was resumed).
    assert per_server[0] + per_server[2] >= CALLS - killed_at[0]
    assert sum(resumes) >= 1, "no stream was in flight on the killed replica"


def test_a_hung_replica_is_noticed_by_keepalive_and_its_stream_resumed(replicas, db) -> None:
    """A replica that stops answering without closing its connections (a lost node, a
    frozen process: here SIGSTOP) breaks its streams within about twice the keepalive, and
    they resume on a live replica: no call waits for its deadline."""
    reps, pki, token = replicas
    live, hung = reps[0], reps[2]
    keys = _keys(db) + [synthesis.Keyframe(float(t), clip=_keys(db)[0].clip, frame=30 * (t - 5))
                        for t in range(5, 9)]
    opts = synthesis.SynthesisOptions(max_iterations=6, seed=5)
    with DmgClient(f"localhost:{live.port}", tls_ca=pki.ca, token=token, timeout=60) as one:
        want = one.synthesize_motion(keys, opts).motion
    before = hung.calls()
    paused = threading.Event()
    arrived = threading.Semaphore(0)
    target = [f"localhost:{live.port}", f"localhost:{hung.port}"]
    with DmgClient(target, tls_ca=pki.ca, token=token, timeout=60, keepalive_s=1.0) as client:
        _all_connected(client, [live, hung])
        seen: set[int] = set()

        def call(i: int) -> SynthesisResult:
            def on_event(ev: object) -> None:
                if i not in seen and type(ev).__name__ == "PairEvent":
                    seen.add(i)
                    arrived.release()
                    paused.wait(30)  # stop reading until the replica is frozen

            return client.synthesize_motion(keys, opts, on_event=on_event)

        with ThreadPoolExecutor(2) as ex:
            futs = [ex.submit(call, i) for i in range(2)]
            for _ in range(2):
                assert arrived.acquire(timeout=60), "a call never got its first pair"
            assert hung.calls() > before, "no call went to the replica about to hang"
            hung.proc.send_signal(signal.SIGSTOP)
            t0 = time.monotonic()
            try:
                paused.set()
                results = [f.result(timeout=60) for f in futs]
                waited = time.monotonic() - t0
            finally:
                hung.proc.send_signal(signal.SIGCONT)
    for res in results:
        np.testing.assert_array_equal(res.motion.local_rotations, want.local_rotations)
        np.testing.assert_array_equal(res.motion.root_positions, want.root_positions)
    assert sum(r.resumes for r in results) >= 1
    print(f"\nfrozen replica noticed and its stream finished elsewhere {waited:.1f} s after the "
          "freeze (keepalive 1 s)")
    assert waited < 20


# --------------------------------------------------------------------------------------------
# The client's pieces: targets, service config, tokens, the resume's header check


def test_several_addresses_become_one_round_robin_target() -> None:
    assert channel_target("localhost:50051") == ("localhost:50051", None)
    assert channel_target("dns:///dmg.anim.svc.cluster.local:50051") == (
        "dns:///dmg.anim.svc.cluster.local:50051", None)
    assert channel_target("10.0.0.5:1,10.0.0.6:2") == ("ipv4:10.0.0.5:1,10.0.0.6:2", None)
    assert channel_target(["[::1]:1", "[::1]:2"]) == ("ipv6:[::1]:1,[::1]:2", None)
    # Names are resolved once; TLS checks the servers' certificates against the first name.
    target, name = channel_target("localhost:7001,127.0.0.1:7002")
    assert target == "ipv4:127.0.0.1:7001,127.0.0.1:7002" and name == "localhost"
    with pytest.raises(ValueError, match="HOST:PORT"):
        channel_target("localhost:7001,localhost")
    with pytest.raises(ValueError, match="all be IPv4 or all be IPv6"):
        channel_target("127.0.0.1:1,[::1]:2")


def test_service_config_balances_and_retries_what_it_should() -> None:
    cfg = service_config()
    assert cfg["loadBalancingConfig"] == [{"round_robin": {}}]
    (method,) = cfg["methodConfig"]
    assert method["name"] == [{"service": "dmg.v1.DmgService"}]
    assert set(method["retryPolicy"]["retryableStatusCodes"]) == {"UNAVAILABLE",
                                                                 "RESOURCE_EXHAUSTED"}
    assert 2 <= method["retryPolicy"]["maxAttempts"] <= 5  # gRPC caps attempts at 5


def test_token_comes_from_argument_then_file_then_environment(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("DMG_TOKEN", "from-env")
    f = tmp_path / "token"
    f.write_text("\n  from-file  \nsecond line ignored\n")
    assert load_token("given", f) == "given"
    assert load_token(None, f) == "from-file"
    assert load_token() == "from-env"
    monkeypatch.delenv("DMG_TOKEN")
    assert load_token() == ""
    (tmp_path / "empty").write_text("\n")
    with pytest.raises(ValueError, match="empty"):
        load_token(None, tmp_path / "empty")


def test_a_resume_on_another_database_is_refused(db) -> None:
    """The replica that resumes a stream must serve the same database: its header is
    checked against the first one's, and repeated pairs are dropped."""
    state = _Resume(timeout=None, max_resumes=3)
    first = StreamHeader(db.skeleton, 30.0, 4, 5, 0.0)
    assert state.accept(first)
    assert not state.accept(StreamHeader(db.skeleton, 30.0, 4, 5, 1.0))  # same: dropped
    with pytest.raises(DmgRpcError) as e:
        state.accept(StreamHeader(db.skeleton, 120.0, 4, 5, 1.0))
    assert e.value.code == grpc.StatusCode.FAILED_PRECONDITION
