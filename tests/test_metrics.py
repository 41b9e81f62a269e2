"""Metrics and call logs of a real server: the Prometheus endpoint scraped over HTTP after real
calls, the INFO line per call, the JSON log format and the ``--otel`` switch."""

from __future__ import annotations

import json
import logging
import subprocess
import sys
import time
import urllib.request
from dataclasses import replace
from pathlib import Path

import grpc
import pytest
from prometheus_client.parser import text_string_to_metric_families

from dmg.index import Database
from dmg.synthesis import Keyframe, SynthesisOptions
from dmg_clients.client import DmgClient, DmgRpcError, PairEvent
from dmg_server.metrics import CallRecord, JsonFormatter
from dmg_server.service import _running_server

REPO = Path(__file__).resolve().parents[1]


def _keys(db: Database, n: int, shift: int = 0) -> list[Keyframe]:
    c = max(range(db.num_clips), key=lambda i: db.clip_stops[i] - db.clip_starts[i])
    frames = int(db.clip_stops[c] - db.clip_starts[c])
    step = round(float(db.fps))
    return [Keyframe(time_s=float(i), clip=db.clip_names[c],
                     frame=(i * step + shift) % (frames - 1)) for i in range(n)]


def _scrape(port: int) -> dict[tuple[str, tuple[tuple[str, str], ...]], float]:
    """Every sample of ``/metrics``: {(name, sorted labels): value}."""
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5) as r:
        assert r.status == 200
        text = r.read().decode()
    out = {}
    for fam in text_string_to_metric_families(text):
        for s in fam.samples:
            out[(s.name, tuple(sorted(s.labels.items())))] = s.value
    return out


def _value(samples, name: str, **labels: str) -> float:
    return samples.get((name, tuple(sorted(labels.items()))), 0.0)


@pytest.fixture(scope="module")
def server(small_index: Path):
    with _running_server(small_index, workers=1, cache_mb=16, metrics_port=0) as rs:
        yield rs


def _calls(caplog: pytest.LogCaptureFixture) -> list[logging.LogRecord]:
    return [r for r in caplog.records if r.name == "dmg.calls"]


def test_metrics_move_with_real_calls(server, db: Database) -> None:
    port = server.metrics_port
    assert port
    before = _scrape(port)
    keys = _keys(db, 4)
    with DmgClient(f"127.0.0.1:{server.port}") as client:
        client.describe(omit_clips=True)
        pairs = [ev for ev in client.synthesize(keys, SynthesisOptions(seed=2))
                 if isinstance(ev, PairEvent)]
        assert len(pairs) == 3
        list(client.synthesize(keys, SynthesisOptions(seed=2)))  # all three from the cache
        with pytest.raises(DmgRpcError) as e:
            list(client.synthesize(keys, SynthesisOptions(k=0)))
        assert e.value.code == grpc.StatusCode.INVALID_ARGUMENT
    after = _scrape(port)

    def moved(name: str, **labels: str) -> float:
        return _value(after, name, **labels) - _value(before, name, **labels)

    assert moved("dmg_calls_total", method="Synthesize", code="OK") == 2
    assert moved("dmg_calls_total", method="Synthesize", code="INVALID_ARGUMENT") == 1
    assert moved("dmg_calls_total", method="DescribeDatabase", code="OK") == 1
    assert moved("dmg_pair_seconds_count") == 3  # computed pairs only
    assert moved("dmg_pair_seconds_sum") > 0
    assert moved("dmg_first_pair_seconds_count") == 2
    assert moved("dmg_queue_seconds_count") == 1  # the cached call used no worker
    assert moved("dmg_call_seconds_count", method="Synthesize") == 3
    assert moved("dmg_cache_hits_total") == 3 and moved("dmg_cache_misses_total") == 3
    assert _value(after, "dmg_cache_entries") >= 3 and _value(after, "dmg_cache_bytes") > 0
    assert _value(after, "dmg_database_frames") == db.num_frames
    assert _value(after, "dmg_database_clips") == db.num_clips
    assert _value(after, "dmg_database_fps") == pytest.approx(float(db.fps))
    assert _value(after, "dmg_workers") == 2  # one regular + one express
    assert _value(after, "dmg_in_flight") == 0
    assert _value(after, "dmg_index_info", version="3") == 1
    for name in ("dmg_rejected_total", "dmg_worker_restarts_total", "dmg_workers_busy"):
        assert (name, ()) in after
    # Buckets are cumulative and end in +Inf = count.
    assert _value(after, "dmg_pair_seconds_bucket", le="+Inf") == _value(
        after, "dmg_pair_seconds_count")


def test_one_info_line_per_call_with_its_fields(server, db: Database, caplog) -> None:
    caplog.set_level(logging.INFO, logger="dmg.calls")
    keys = _keys(db, 5, shift=5)
    with DmgClient(f"127.0.0.1:{server.port}") as client:
        list(client.synthesize(keys, SynthesisOptions(seed=4)))
        edited = list(keys)
        edited[4] = replace(keys[4], frame=int(keys[4].frame or 0) + 3)
        list(client.synthesize(edited, SynthesisOptions(seed=4)))
        with pytest.raises(DmgRpcError):
            list(client.synthesize(keys[:1], SynthesisOptions()))
        # A call the client cancels after its first pair.
        stream = client.synthesize(_keys(db, 8, shift=2),
                                   SynthesisOptions(max_iterations=200, k=64, b=16))
        for ev in stream:
            if isinstance(ev, PairEvent):
                stream.cancel()
                break
    deadline = time.monotonic() + 5
    while len(_calls(caplog)) < 4 and time.monotonic() < deadline:
        time.sleep(0.02)  # the cancelled call logs when the server notices
    recs = _calls(caplog)
    assert len(recs) == 4, [r.getMessage() for r in recs]
    ok, edit, bad, cancelled = (r.call for r in recs)  # type: ignore[attr-defined]
    assert ok["method"] == "Synthesize" and ok["status"] == "OK"
    assert ok["peer"].startswith(("ipv4:127.0.0.1:", "ipv6:"))
    assert (ok["keys"], ok["pairs"], ok["cached"]) == (5, 4, 0)
    assert 0 <= ok["connected"] <= 4
    assert ok["ms"] > 0 and 0 < ok["first_pair_ms"] <= ok["ms"] and ok["queue_ms"] >= 0
    assert (edit["pairs"], edit["cached"]) == (4, 3)  # the last key moved: one pair computed
    assert bad["status"] == "INVALID_ARGUMENT" and bad["keys"] == -1
    assert cancelled["status"] == "CANCELLED"
    line = recs[0].getMessage()
    assert line.startswith("call method=Synthesize status=OK peer=")
    for field in ("caller=-", "keys=5", "pairs=4", "cached=0", " ms="):
        assert field in line


def test_export_usd_logs_and_counts_its_pairs(server, db: Database, caplog) -> None:
    """ExportUsd streams progress, not pairs, but its pairs are pairs: the call line counts
    the connected ones and the per-pair latency histogram sees each."""
    caplog.set_level(logging.INFO, logger="dmg.calls")
    before = _scrape(server.metrics_port)
    progress: list = []
    with DmgClient(f"127.0.0.1:{server.port}") as client:
        usd = client.export_usd(_keys(db, 4, shift=7), SynthesisOptions(seed=2),
                                on_progress=progress.append)
    after = _scrape(server.metrics_port)
    assert usd and len(progress) == 3
    (rec,) = [r.call for r in _calls(caplog)]  # type: ignore[attr-defined]
    assert (rec["method"], rec["status"], rec["keys"], rec["pairs"]) == ("ExportUsd", "OK", 4, 3)
    assert rec["connected"] == sum(p.connected for p in progress) >= 1
    assert rec["first_pair_ms"] == -1.0  # time to first pair is a Synthesize figure
    assert (_value(after, "dmg_pair_seconds_count") - _value(before, "dmg_pair_seconds_count")
            == 3)
    assert _value(after, "dmg_first_pair_seconds_count") == _value(
        before, "dmg_first_pair_seconds_count")


def test_json_log_format() -> None:
    rec = CallRecord(method="Synthesize", peer="ipv4:127.0.0.1:1", status="OK", keys=3,
                     pairs=2, connected=2)
    record = logging.LogRecord("dmg.calls", logging.INFO, __file__, 1, rec.line(), None, None)
    record.call = rec.fields()
    out = json.loads(JsonFormatter().format(record))
    assert out["level"] == "INFO" and out["logger"] == "dmg.calls"
    assert (out["method"], out["status"], out["keys"], out["pairs"], out["connected"]) == (
        "Synthesize", "OK", 3, 2, 2)
    assert out["message"].startswith("call method=Synthesize")
    assert out["time"].endswith("Z")


_BLOCK_OTEL = """
import sys
class _NoOtel:
    def find_spec(self, name, path=None, target=None):
        if name == "opentelemetry" or name.startswith("opentelemetry."):
            raise ImportError(f"No module named {name!r} (blocked by the test)")
        return None
sys.meta_path.insert(0, _NoOtel())
from dmg_server.main import main
sys.exit(main(sys.argv[1:]))
"""


def test_otel_without_the_packages_is_a_clear_error(small_index: Path) -> None:
    r = subprocess.run(
        [sys.executable, "-c", _BLOCK_OTEL, "--index", str(small_index), "--port", "0",
         "--host", "127.0.0.1", "--otel"],
        capture_output=True, text=True, timeout=60, cwd=REPO,
    )
    assert r.returncode == 2
    assert "--otel needs OpenTelemetry: pip install" in r.stderr
    assert "Traceback" not in r.stderr


_TRACED = """
import sys
from opentelemetry import trace
from opentelemetry.sdk.trace import TracerProvider
from opentelemetry.sdk.trace.export import SimpleSpanProcessor
from opentelemetry.sdk.trace.export.in_memory_span_exporter import InMemorySpanExporter
from dmg.synthesis import Keyframe
from dmg_clients.client import DmgClient
from dmg_server.limits import Limits
from dmg_server.metrics import enable_otel
from dmg_server.service import _running_server

exporter = InMemorySpanExporter()
provider = TracerProvider()
provider.add_span_processor(SimpleSpanProcessor(exporter))
trace.set_tracer_provider(provider)
enable_otel()
one = Limits(express_workers=0)
with _running_server(sys.argv[1], workers=1, limits=one) as rs, \\
        DmgClient(f"127.0.0.1:{rs.port}") as c:
    info = c.describe(omit_clips=False)
    clip = max(info.clips, key=lambda k: k.frame_count)
    keys = [Keyframe(0.0, clip=clip.name, frame=0), Keyframe(1.0, clip=clip.name, frame=30)]
    list(c.synthesize(keys))
print(sorted({s.name for s in exporter.get_finished_spans()}))
"""


def test_otel_traces_the_calls(small_index: Path) -> None:
    pytest.importorskip("opentelemetry.instrumentation.grpc")
    pytest.importorskip("opentelemetry.sdk")
    r = subprocess.run([sys.executable, "-c", _TRACED, str(small_index)], capture_output=True,
                       text=True, timeout=120, cwd=REPO)
    assert r.returncode == 0, r.stderr[-2000:]
    names = r.stdout.strip().splitlines()[-1]
    assert "/dmg.v1.DmgService/Synthesize" in names and "DescribeDatabase" in names
