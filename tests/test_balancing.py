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

import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
from pki import make_pki

from dmg import synthesis
from dmg.index import Database
from dmg_clients.client import DmgClient, SynthesisResult
from dmg_server import auth

REPO = Path(__file__).resolve().parents[1]
CALLS = 24
CONCURRENCY = 6
CALL_LINE = re.compile(r"call /dmg\.v1\.DmgService/Synthesize by ")


class Replica:
    """One ``dmg-server`` process; its stderr is read into ``lines`` by a thread."""

    def __init__(self, args: list[str]) -> None:
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(
            [str(REPO), str(REPO / "server"), str(REPO / "clients"), str(REPO / "proto")])}
        self.proc = subprocess.Popen([sys.executable, "-m", "dmg_server.main", *args],
                                     cwd=REPO, stderr=subprocess.PIPE, text=True, env=env)
        self.lines: list[str] = []
        self.ready = threading.Event()
        self.port = 0
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            self.lines.append(line)
            m = re.search(r"ready: .* on \S+:(\d+)", line)
            if m:
                self.port = int(m.group(1))
                self.ready.set()

    def calls(self) -> int:
        return sum(bool(CALL_LINE.search(ln)) for ln in list(self.lines))

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._reader.join(timeout=5)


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
    opts = synthesis.SynthesisOptions(max_iterations=6, seed=3)
    with DmgClient(f"localhost:{reps[0].port}", tls_ca=pki.ca, token=token, timeout=60) as one:
        want = one.synthesize_motion(keys, opts).motion  # the undisturbed frames
    base = [r.calls() for r in reps]

    victim = reps[1]
    finished = 0
    lock = threading.Lock()
    killed_at: list[int] = []
    resumes: list[int] = []

    with DmgClient(target, tls_ca=pki.ca, token=token, timeout=120) as client:

        def one_call(_i: int) -> SynthesisResult:
            nonlocal finished
            result = client.synthesize_motion(keys, opts)
            resumes.append(result.resumes)
            with lock:
                finished += 1
                if finished == CALLS // 2 and not killed_at:
                    # Halfway, with calls in flight on every replica: kill one, no drain.
                    victim.proc.send_signal(signal.SIGKILL)
                    killed_at.append(victim.calls() - base[1])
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
