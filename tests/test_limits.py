"""Issue 13, the server's half: every limit and fault reproduced against a real server on
loopback (in-process ``_running_server`` with real worker processes, or ``python -m
dmg_server.main``), with small limits so each test is quick. Assertions are about behaviour
(status codes, who is admitted, what the pool did), never about wall-clock durations; the
timings are in ``bench/chaos.py``.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import grpc
import pytest
from google.rpc import error_details_pb2
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_status import rpc_status
from test_server import REPO, _keys, _wait

from dmg.index import Database
from dmg.index.build import _pool_context
from dmg.synthesis import Keyframe, SynthesisOptions
from dmg.v1 import dmg_pb2 as pb
from dmg.v1 import dmg_pb2_grpc as pb_grpc
from dmg_clients.client import keyframe_to_proto
from dmg_server import service, workers
from dmg_server.limits import Limits
from dmg_server.main import install_signal_handlers
from dmg_server.service import FIELD_METADATA_KEY, MAX_ECHO_CHARS, _running_server, start_server

# A client that never reads: no BDP probing and a 16 KiB stream window, so the server's sends
# block after a few pairs (a default channel would take a few MB first; same behaviour, later).
NON_READER = [("grpc.http2.bdp_probe", 0), ("grpc.http2.lookahead_bytes", 16384)]


@contextmanager
def _server(index: Path, workers: int = 1, **limits: Any) -> Iterator[service.RunningServer]:
    with _running_server(index, workers=workers, limits=Limits(**limits)) as rs:
        yield rs


@contextmanager
def _stub(rs: service.RunningServer, options: list | None = None) -> Iterator[Any]:
    # Its own connection (channels to one target share one by default): its own gRPC peer.
    opts = [("grpc.use_local_subchannel_pool", 1), *(options or [])]
    ch = grpc.insecure_channel(f"127.0.0.1:{rs.port}", options=opts)
    try:
        yield pb_grpc.DmgServiceStub(ch)
    finally:
        ch.close()


def _request(db: Database, n: int, **opts: int) -> pb.SynthesizeRequest:
    return pb.SynthesizeRequest(
        keyframes=[keyframe_to_proto(k) for k in _keys(db, n)],
        options=pb.SynthesisOptions(**opts),
    )


def _stalled(rs: service.RunningServer) -> bool:
    """Some admitted call has a message the client has not taken."""
    return any(c.waiting_since is not None for c in rs.servicer.admission._calls)


def _code(call: Any) -> grpc.StatusCode:
    try:
        for _ in call:
            pass
    except grpc.RpcError as e:
        return e.code()
    return grpc.StatusCode.OK


# --------------------------------------------------------------------------------------------
# Defect 1: non-readers and slow readers; idle and call time limits


def test_a_non_reader_pauses_its_job_instead_of_buffering(small_index: Path, db: Database) -> None:
    # 40 pairs at max_iterations=1 take well under a second unpaused. With flow control the
    # worker stops in its next send once the client's window is full: the job is still on the
    # worker, the parent holds at most one message for it, and reading resumes the stream.
    with _server(small_index, idle_timeout_s=60) as rs, _stub(rs, NON_READER) as stub:
        call = stub.Synthesize(_request(db, 41, max_iterations=1))
        # Stalled on a pair: the header goes out (and may wait, on a loaded machine) before
        # the call has a job at all.
        assert _wait(lambda: _stalled(rs) and rs.servicer.admission._calls[0].job is not None,
                     20)
        job = rs.servicer.admission._calls[0].job
        assert job is not None
        time.sleep(0.5)  # ample time to finish 40 pairs if nothing held the worker back
        assert not job.done.is_set() and rs.pool.stats()["busy"] == 1
        assert job.events_q.qsize() <= 1
        got = list(call)
        assert len(got) == 1 + 40 + 1  # header, every pair, summary: nothing was dropped
        assert got[-1].HasField("summary") and got[-1].summary.pair_count == 40


def test_a_non_reader_is_ended_by_the_idle_limit(small_index: Path, db: Database) -> None:
    with _server(small_index, idle_timeout_s=0.3, max_concurrent=1) as rs:
        with _stub(rs, NON_READER) as stub:
            call = stub.Synthesize(_request(db, 41, max_iterations=1))
            assert _wait(lambda: rs.servicer.admission.ended.get("idle", 0) == 1, 20)
            assert _code(call) == grpc.StatusCode.DEADLINE_EXCEEDED
        assert _wait(lambda: rs.pool.stats()["busy"] == 0, 10)  # the worker is free again
        with _stub(rs) as stub:  # and the only slot: a new call is admitted and completes
            assert _code(stub.Synthesize(_request(db, 3, max_iterations=2))) == grpc.StatusCode.OK


def test_a_stalled_stream_gives_its_slot_to_a_new_call(small_index: Path, db: Database) -> None:
    # One slot, held by a client that stopped reading: the next call gets it instead of
    # RESOURCE_EXHAUSTED, and the stalled call ends with RESOURCE_EXHAUSTED.
    # No express worker: the cheap call needs the regular slot (see the express tests below).
    with _server(small_index, max_concurrent=1, stall_s=0.05, idle_timeout_s=60,
                 express_workers=0) as rs:
        with _stub(rs, NON_READER) as hog, _stub(rs) as other:
            stalled = hog.Synthesize(_request(db, 41, max_iterations=1))
            assert _wait(lambda: _stalled(rs), 20)
            time.sleep(0.1)  # past stall_s
            assert _code(other.Synthesize(_request(db, 3, max_iterations=2))) == \
                grpc.StatusCode.OK
            assert _code(stalled) == grpc.StatusCode.RESOURCE_EXHAUSTED
        assert rs.servicer.admission.ended.get("stalled") == 1


def test_a_stalled_stream_gives_its_worker_to_a_waiting_call(
    small_index: Path, db: Database
) -> None:
    # One worker, paused by a non-reader; a second admitted call waits for it. The watchdog
    # ends the stalled call so the waiting one runs.
    with _server(small_index, workers=1, max_concurrent=2, stall_s=0.05,
                 idle_timeout_s=60, express_workers=0) as rs:
        with _stub(rs, NON_READER) as hog, _stub(rs) as other:
            stalled = hog.Synthesize(_request(db, 41, max_iterations=1))
            assert _wait(lambda: _stalled(rs) and rs.pool.stats()["busy"] == 1, 20)
            assert _code(other.Synthesize(_request(db, 3, max_iterations=2))) == \
                grpc.StatusCode.OK
            assert _code(stalled) == grpc.StatusCode.RESOURCE_EXHAUSTED


def test_the_server_limits_call_duration(small_index: Path, db: Database) -> None:
    # No client deadline at all: the server's own limit ends the call and frees the worker.
    with _server(small_index, max_call_s=0.3) as rs, _stub(rs) as stub:
        call = stub.Synthesize(_request(db, 60, max_iterations=12))
        with pytest.raises(grpc.RpcError) as e:
            for _ in call:
                pass
        assert e.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
        assert "0.3 s" in e.value.details()
        assert _wait(lambda: rs.pool.stats()["busy"] == 0, 10)
        assert rs.servicer.admission.in_flight() == 0


def test_a_cancel_the_job_ignores_gets_its_worker_killed(small_index: Path, db: Database) -> None:
    # A job that cannot see its cancel (its worker is SIGSTOPped, as if stuck inside one long
    # search iteration) gets its worker killed after kill_after_s and replaced.
    with _server(small_index, kill_after_s=0.0) as rs, _stub(rs) as stub:
        call = stub.Synthesize(_request(db, 60, max_iterations=12))
        next(call)  # header
        next(call)  # pair 0: the job runs
        (busy,) = [w for w in rs.pool.workers if w.job is not None]
        assert busy.pid is not None
        os.kill(busy.pid, signal.SIGSTOP)
        call.cancel()
        assert _wait(lambda: rs.pool.stats()["restarts"] >= 1, 20)
        assert rs.pool.stats()["killed_overdue"] == 1
        assert rs.pool.wait_ready(timeout=60)
        assert _code(stub.Synthesize(_request(db, 3, max_iterations=2))) == grpc.StatusCode.OK


# --------------------------------------------------------------------------------------------
# Defect 2 (server side) and Deliver 2: admission and per-call limits


def test_one_connection_cannot_take_every_slot(small_index: Path, db: Database) -> None:
    with _server(small_index, workers=2, max_concurrent=3, max_per_peer=1) as rs:
        with _stub(rs) as a, _stub(rs) as b:
            first = a.Synthesize(_request(db, 60, max_iterations=12))
            next(first)  # admitted
            assert _code(a.Synthesize(_request(db, 3))) == grpc.StatusCode.RESOURCE_EXHAUSTED
            assert _code(b.Synthesize(_request(db, 3, max_iterations=2))) == grpc.StatusCode.OK
            first.cancel()


def test_heavy_calls_leave_room_for_normal_calls(small_index: Path, db: Database) -> None:
    # Two maximum-option calls without deadlines: the second is refused at once (heavy share
    # taken), and a normal call still runs on the other worker.
    with _server(small_index, workers=2, max_concurrent=4, max_heavy=1, kill_after_s=0.2) as rs:
        with _stub(rs) as a, _stub(rs) as b, _stub(rs) as c:
            heavy = {"k": 256, "b": 64, "max_iterations": 200}
            # 40 pairs: with the search's node cap a maximum-option pair ends within about a
            # second, so a call that stays heavy for the whole test needs many of them.
            first = a.Synthesize(_request(db, 41, **heavy))
            next(first)
            with pytest.raises(grpc.RpcError) as e:
                list(b.Synthesize(_request(db, 3, **heavy)))
            assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
            assert "search budget" in e.value.details()
            assert _code(c.Synthesize(_request(db, 3, max_iterations=2))) == grpc.StatusCode.OK
            first.cancel()


HEAVY = {"k": 256, "b": 64, "max_iterations": 200}


def test_a_cheap_call_is_served_while_non_readers_and_a_heavy_call_hold_the_slots(
    small_index: Path, db: Database
) -> None:
    # Every regular slot is taken (a maximum-option call on the only regular worker, two
    # non-readers queued behind it), nobody has stalled long enough to be evicted: a further
    # long call is refused, but a cheap call takes an express slot and runs on the express
    # worker, and none of the others is ended for it.
    with _server(small_index, workers=1, max_concurrent=3, max_per_peer=1, stall_s=60,
                 idle_timeout_s=60, kill_after_s=0.2) as rs:
        with (_stub(rs) as a, _stub(rs, NON_READER) as b, _stub(rs, NON_READER) as c,
              _stub(rs) as d, _stub(rs) as e):
            heavy = a.Synthesize(_request(db, 41, **HEAVY))  # 40 capped pairs: long enough
            next(heavy)  # admitted, running
            hogs = [s.Synthesize(_request(db, 41, max_iterations=1)) for s in (b, c)]
            assert _wait(lambda: rs.servicer.admission.in_flight() == 3, 20)
            assert _wait(lambda: rs.pool.stats()["waiting"] >= 1, 20)
            assert _code(d.Synthesize(_request(db, 41, max_iterations=1))) == \
                grpc.StatusCode.RESOURCE_EXHAUSTED
            for _ in range(3):
                assert _code(e.Synthesize(_request(db, 3))) == grpc.StatusCode.OK
            assert rs.servicer.admission.in_flight() == 3  # the others are still in flight
            assert not rs.servicer.admission.ended
            heavy.cancel()
            for h in hogs:
                h.cancel()


def test_a_call_waits_for_a_slot_in_arrival_order(small_index: Path, db: Database) -> None:
    # One regular slot, taken; two calls wait for it (queue_wait_s far longer than the test):
    # when it frees, the older one gets it, and the younger one after that. With no waiting
    # allowed, the same call is refused at once.
    with _server(small_index, max_concurrent=1, max_per_peer=1, express_workers=0,
                 queue_wait_s=120) as rs:
        with _stub(rs) as a, _stub(rs) as b, _stub(rs) as c:
            first = a.Synthesize(_request(db, 60, max_iterations=12))
            next(first)
            older = b.Synthesize(_request(db, 3, max_iterations=2))
            assert _wait(lambda: len(rs.servicer.admission._queue) == 1, 20)
            younger = c.Synthesize(_request(db, 3, max_iterations=2))
            assert _wait(lambda: len(rs.servicer.admission._queue) == 2, 20)
            assert rs.servicer.admission._queue[0].peer != rs.servicer.admission._queue[1].peer
            head = rs.servicer.admission._queue[0]
            first.cancel()
            assert _code(older) == grpc.StatusCode.OK
            assert head.slot == "regular"
            assert _code(younger) == grpc.StatusCode.OK
    with _server(small_index, max_concurrent=1, express_workers=0, queue_wait_s=0) as rs:
        with _stub(rs) as a, _stub(rs) as b:
            first = a.Synthesize(_request(db, 60, max_iterations=12))
            next(first)
            assert _code(b.Synthesize(_request(db, 3, max_iterations=2))) == \
                grpc.StatusCode.RESOURCE_EXHAUSTED
            first.cancel()


def test_heavy_and_long_calls_never_take_the_express_worker(
    small_index: Path, db: Database
) -> None:
    # A long call waits for the busy regular worker instead of taking the idle express one.
    with _server(small_index, workers=1, max_concurrent=4, kill_after_s=0.2) as rs:
        with _stub(rs) as a, _stub(rs) as b, _stub(rs) as c:
            heavy = a.Synthesize(_request(db, 41, **HEAVY))  # 40 capped pairs: long enough
            next(heavy)
            long = b.Synthesize(_request(db, 60, max_iterations=12))
            next(long)  # header: admitted
            assert _wait(lambda: rs.pool.stats()["waiting"] == 1, 20)
            (express,) = [w for w in rs.pool.workers if w.express]
            assert express.job is None and rs.pool.stats()["express"] == 1
            assert _code(c.Synthesize(_request(db, 3))) == grpc.StatusCode.OK
            heavy.cancel()  # the long call gets the regular worker and completes
            assert _code(long) == grpc.StatusCode.OK


def test_a_worker_that_kept_memory_after_its_job_is_recycled(
    small_index: Path, db: Database
) -> None:
    # Any growth is "too much" here: the worker is replaced after its job (not counted as a
    # restart), and the next call runs on the fresh one.
    with _server(small_index, express_workers=0, recycle_mb=0.001) as rs, _stub(rs) as stub:
        (w,) = rs.pool.workers
        first = w.pid
        assert _code(stub.Synthesize(_request(db, 11))) == grpc.StatusCode.OK
        assert _wait(lambda: rs.pool.workers[0].pid != first, 20)
        assert rs.pool.wait_ready(timeout=60)
        assert rs.pool.stats()["recycled"] == 1 and rs.pool.stats()["restarts"] == 0
        assert _code(stub.Synthesize(_request(db, 3))) == grpc.StatusCode.OK


@pytest.mark.parametrize(
    ("limits", "fmt"),
    [({"max_frames": 100}, ""), ({"max_call_mb": 0.01}, ""), ({"max_call_mb": 0.5}, "usda")],
)
def test_oversize_calls_are_refused_up_front(small_index, db, limits, fmt) -> None:
    # 10 s of keys = 301 frames at 30 fps: over 100 frames, and over the memory estimate.
    with _server(small_index, **limits) as rs, _stub(rs) as stub:
        req = _request(db, 11)
        if fmt:
            call = stub.ExportUsd(pb.ExportUsdRequest(keyframes=req.keyframes,
                                                      format=pb.USD_FORMAT_USDA))
        else:
            call = stub.Synthesize(req)
        with pytest.raises(grpc.RpcError) as e:
            list(call)
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert dict(e.value.trailing_metadata())[FIELD_METADATA_KEY] == "keyframes"
        assert rs.pool.stats()["jobs_done"] == 0  # no worker was used


def test_a_job_over_the_memory_limit_is_stopped(small_index: Path, db: Database) -> None:
    # The up-front estimate passes (2 keys 1 s apart), but the search at maximum options grows
    # the worker's private memory past 1 MiB: the worker is killed, the call gets
    # RESOURCE_EXHAUSTED and the pool replaces the worker.
    with _server(small_index, max_call_mb=1.0) as rs, _stub(rs) as stub:
        call = stub.Synthesize(_request(db, 2, k=256, b=64, max_iterations=200))
        with pytest.raises(grpc.RpcError) as e:
            list(call)
        assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        assert "memory" in e.value.details()
        assert rs.pool.stats()["killed_memory"] == 1
        assert rs.pool.wait_ready(timeout=60)


# --------------------------------------------------------------------------------------------
# Defect 11: errors neither leak nor echo at length


def test_a_huge_clip_name_is_not_found_not_resource_exhausted(
    small_index: Path, db: Database
) -> None:
    with _server(small_index) as rs, _stub(rs) as stub:
        name = "x" * 20_000
        req = pb.SynthesizeRequest(keyframes=[
            keyframe_to_proto(Keyframe(time_s=0.0, clip=name, frame=0)),
            keyframe_to_proto(Keyframe(time_s=1.0, clip=name, frame=1)),
        ])
        with pytest.raises(grpc.RpcError) as e:
            list(stub.Synthesize(req))
        assert e.value.code() == grpc.StatusCode.NOT_FOUND
        assert len(e.value.details()) <= 2 * MAX_ECHO_CHARS
        status = rpc_status.from_call(e.value)
        assert status is not None
        bad = error_details_pb2.BadRequest()
        status.details[0].Unpack(bad)
        assert len(bad.field_violations[0].description) <= MAX_ECHO_CHARS


def test_internal_errors_carry_no_exception_text(
    small_index: Path, db: Database, monkeypatch: pytest.MonkeyPatch
) -> None:
    def broken(*_a: object, **_k: object) -> None:
        raise ValueError("secret detail /etc/passwd")

    with _server(small_index) as rs, _stub(rs) as stub:
        monkeypatch.setattr(service.wire, "parse_request", broken)
        with pytest.raises(grpc.RpcError) as e:
            list(stub.Synthesize(_request(db, 3)))
        assert e.value.code() == grpc.StatusCode.INTERNAL
        assert re.fullmatch(r"internal error \(ref \w+\)", e.value.details())


def test_a_failing_job_reports_internal_without_its_exception(
    db: Database, monkeypatch: pytest.MonkeyPatch
) -> None:
    # The worker side, run in this process: the exception's class and message stay in the log.
    def broken(*_a: object, **_k: object) -> Iterator[Any]:
        raise RuntimeError("query contains NaN or Inf")
        yield  # a generator, like synthesize

    sent: list[Any] = []

    class Conn:
        def send(self, msg: Any) -> None:
            sent.append(msg)

    monkeypatch.setattr(workers, "synthesize", broken)
    spec = workers.SynthesizeJob(_keys(db, 2), SynthesisOptions(), None)
    workers._run_job(db, Conn(), workers.StartJob(7, spec), threading.Event())  # type: ignore[arg-type]
    (failed,) = sent
    assert isinstance(failed, workers.Failed) and failed.code == "INTERNAL"
    assert "NaN" not in failed.problem and "RuntimeError" not in failed.problem
    assert failed.problem.startswith("internal error (ref ")


# --------------------------------------------------------------------------------------------
# Defect 8: port clash; defect 10: visible drain; defect 3 (server part): signal handlers


def _server_cmd(index: Path, *args: str) -> list[str]:
    return [sys.executable, "-m", "dmg_server.main", "--index", str(index), "--workers", "1",
            *args]


@pytest.mark.parametrize("host", ["127.0.0.1", "localhost"])
def test_a_taken_port_is_a_clean_error(small_index: Path, host: str) -> None:
    first = start_server(0, host="127.0.0.1", workers=1)
    try:
        proc = subprocess.run(
            _server_cmd(small_index, "--host", host, "--port", str(first.port)),
            cwd=REPO, capture_output=True, text=True, timeout=60,
        )
        assert proc.returncode == 2, proc.stderr
        assert "Traceback" not in proc.stderr
        assert "cannot listen" in proc.stderr and "ready:" not in proc.stderr
        with pytest.raises(OSError):
            start_server(first.port, host=host, workers=1)
    finally:
        first.stop(grace=0)


def test_sigterm_drain_is_visible_to_probes(small_index: Path, db: Database) -> None:
    proc = subprocess.Popen(
        _server_cmd(small_index, "--port", "0", "--host", "127.0.0.1", "--grace", "30"),
        cwd=REPO, stderr=subprocess.PIPE, text=True,
    )
    try:
        port = None
        assert proc.stderr is not None
        for line in proc.stderr:
            m = re.search(r"ready: .* on \S+:(\d+)", line)
            if m:
                port = int(m.group(1))
                break
        assert port, "server never logged ready"
        threading.Thread(target=proc.stderr.read, daemon=True).start()
        target = f"127.0.0.1:{port}"
        # A small window, so the in-flight call cannot finish into transport buffers while
        # the test is not reading: it stays in flight until the test reads it below.
        with grpc.insecure_channel(target, options=NON_READER) as ch:
            stream = pb_grpc.DmgServiceStub(ch).Synthesize(_request(db, 30, max_iterations=12))
            next(stream)
            next(stream)  # in flight
            proc.send_signal(signal.SIGTERM)

            def probe() -> int:
                with grpc.insecure_channel(target) as other:  # a new connection, like a probe
                    return health_pb2_grpc.HealthStub(other).Check(
                        health_pb2.HealthCheckRequest(service=""), timeout=2.0).status

            # The listener still answers during the grace period, and says NOT_SERVING.
            assert _wait(lambda: probe() == health_pb2.HealthCheckResponse.NOT_SERVING, 10, 0.05)
            with grpc.insecure_channel(target) as other:
                late = pb_grpc.DmgServiceStub(other).Synthesize(_request(db, 3))
                assert _code(late) == grpc.StatusCode.UNAVAILABLE
            rest = list(stream)  # the in-flight stream completes
            assert rest[-1].HasField("summary") and rest[-1].summary.pair_count == 29
        assert proc.wait(timeout=30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def _kill_self() -> int:
    os.kill(os.getpid(), signal.SIGTERM)
    time.sleep(10)  # a child that ran the server's handler instead would get here
    return os.getpid()


def test_children_do_not_run_the_servers_signal_handler() -> None:
    saved = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)
    stop = threading.Event()
    try:
        install_signal_handlers(stop)
        # A forked child inherits the handler; it must still die of SIGTERM.
        child = mp.get_context("fork").Process(target=_kill_self)
        child.start()
        child.join(20)
        assert child.exitcode == -signal.SIGTERM
        # The index build's process pool (`dmg-server --data DIR`) starts from a fork server,
        # which never had the handler: the child dies and the pool reports it.
        with ProcessPoolExecutor(1, mp_context=_pool_context()) as ex:
            with pytest.raises(BrokenProcessPool):
                ex.submit(_kill_self).result(timeout=60)
        assert not stop.is_set()  # and the parent never saw a signal
    finally:
        signal.signal(signal.SIGTERM, saved[0])
        signal.signal(signal.SIGINT, saved[1])


def test_bind_resolves_names_to_every_address() -> None:
    # What `_bind` binds for a name: each address getaddrinfo gives, all or nothing.
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        taken = s.getsockname()[1]
        with pytest.raises(OSError, match="cannot listen"):
            start_server(taken, host="localhost", workers=1)


