"""Warm from the first call: every worker runs a real synthesis before health says SERVING,
and a replacement worker does too before it takes a job (real server, small index)."""

from __future__ import annotations

import os
import signal
import threading
import time
from pathlib import Path

import grpc
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from dmg.index import Database
from dmg.synthesis import SynthesisOptions, synthesize
from dmg.synthesis.request import validate
from dmg_clients.client import DmgClient
from dmg_server.limits import Limits
from dmg_server.service import start_server
from dmg_server.workers import RECYCLE_IDLE_S, warmup_keys

SERVING = health_pb2.HealthCheckResponse.SERVING


def test_warmup_keys_are_a_valid_request(db: Database) -> None:
    keys = warmup_keys(db)
    assert len(keys) == 3
    validate(db, keys, SynthesisOptions())
    assert len(list(synthesize(db, keys))) == 2


def test_health_says_serving_only_after_every_worker_warmed_up(small_index: Path) -> None:
    rs = start_server(0, host="127.0.0.1", workers=2)
    seen: list[tuple[float, int]] = []
    loaded = threading.Event()
    try:
        loader = threading.Thread(target=lambda: (rs.load(small_index), loaded.set()),
                                  daemon=True)
        with grpc.insecure_channel(f"127.0.0.1:{rs.port}") as ch:
            stub = health_pb2_grpc.HealthStub(ch)
            loader.start()
            t_end = time.monotonic() + 120
            while time.monotonic() < t_end:
                status = stub.Check(health_pb2.HealthCheckRequest(service=""), timeout=5).status
                seen.append((time.monotonic(), status))
                if status == SERVING:
                    break
                time.sleep(0.005)
        loader.join(60)
        assert loaded.is_set()
        statuses = [s for _, s in seen]
        assert statuses[0] != SERVING and statuses[-1] == SERVING
        t_serving = seen[-1][0]
        assert rs.pool is not None
        for w in rs.pool.workers:  # two regular workers and one express worker
            assert w.warmup_ms > 0, f"worker {w.slot} did not warm up"
            assert w.ready_at is not None and w.ready_at <= t_serving
        assert len(rs.pool.workers) == 3

        # A worker that dies is replaced by one that warms up before it is handed a job.
        old = rs.pool.workers[0]
        assert old.pid is not None
        os.kill(old.pid, signal.SIGKILL)
        t_end = time.monotonic() + 60
        while time.monotonic() < t_end and (rs.pool.workers[0] is old
                                            or not rs.pool.workers[0].ready.is_set()):
            time.sleep(0.02)
        new = rs.pool.workers[0]
        assert new is not old and new.ready.is_set() and new.warmup_ms > 0
    finally:
        rs.stop(grace=0.5)


@pytest.mark.slow
def test_a_new_pod_does_not_recycle_its_workers_after_their_first_calls(
    small_index: Path, db: Database, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """In a new container numba's cache is empty: each worker compiles the rig kernels while
    it warms up (about 110 MiB of LLVM heap it keeps). That is the process's, not a job's:
    with the default --recycle-mb every worker must still serve its first calls without
    being replaced (slow: about 15 s of compiling). (An ExportUsd call loads USD's libraries,
    about 85 MiB: that worker is recycled once idle, to give them back.)"""
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "numba"))  # spawned workers read it
    rs = start_server(0, host="127.0.0.1", workers=1, limits=Limits(express_workers=0))
    try:
        rs.load(small_index)
        assert rs.pool is not None
        (w,) = rs.pool.workers
        first = w.pid
        assert any((tmp_path / "numba").rglob("*.nbi")), "the warm-up compiled nothing"
        keys = warmup_keys(db)
        with DmgClient(f"127.0.0.1:{rs.port}", timeout=60) as c:
            for i in range(3):
                c.synthesize_motion(keys, SynthesisOptions(seed=i, bypass_cache=True))
        time.sleep(RECYCLE_IDLE_S + 1.0)  # an idle worker is looked at after this long
        with DmgClient(f"127.0.0.1:{rs.port}", timeout=60) as c:
            c.synthesize_motion(keys, SynthesisOptions(seed=5, bypass_cache=True))
        stats = rs.pool.stats()
        assert (stats["recycled"], stats["restarts"]) == (0, 0), stats
        assert rs.pool.workers[0].pid == first
    finally:
        rs.stop(grace=0.5)
