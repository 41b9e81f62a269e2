"""The gRPC service against a real server on a loopback port, over a real small index.

The index is built once per session from a few Bandai dataset-1 walk/run clips; servers run
in-process (``dmg_server.service._running_server``) with real worker processes, except the
SIGTERM test, which runs ``python -m dmg_server.main`` as a subprocess.
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import replace
from pathlib import Path

import grpc
import numpy as np
import pytest
from google.rpc import error_details_pb2
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha.proto_reflection_descriptor_database import (
    ProtoReflectionDescriptorDatabase,
)
from grpc_status import rpc_status

from dmg import synthesis, wire
from dmg.cli import main as dmg_main
from dmg.index import Database
from dmg.io import read_bvh
from dmg.synthesis.diagnostics import PairDiagnostics
from dmg.synthesis.keys import keyframes_to_json
from dmg.v1 import dmg_pb2 as pb
from dmg.v1 import dmg_pb2_grpc as pb_grpc
from dmg_clients.client import (
    AsyncDmgClient,
    DmgClient,
    DmgRpcError,
    PairEvent,
    StreamHeader,
    StreamSummary,
    keyframe_to_proto,
)
from dmg_server.limits import Limits
from dmg_server.service import (
    FIELD_METADATA_KEY,
    SERVICE_NAME,
    _running_server,
    rich_status,
    start_server,
)

REPO = Path(__file__).resolve().parents[1]


def _shared_data() -> Path:
    env = os.environ.get("DMG_SHARED_DATA")
    return Path(env) if env else Path(__file__).resolve().parents[2] / "shared" / "data"


BANDAI1 = _shared_data() / "bandai-namco-1" / "data"


@pytest.fixture(scope="module")
def server(small_index: Path):
    # One client connection may take every slot here (the per-peer limit has its own tests).
    with _running_server(small_index, workers=2, max_concurrent=3,
                         limits=Limits(max_per_peer=3)) as rs:
        yield rs


@pytest.fixture()
def client(server):
    with DmgClient(f"127.0.0.1:{server.port}") as c:
        yield c


def _walk_clip(db: Database) -> tuple[str, int]:
    """The longest walk clip: (name, frame count)."""
    best = max(
        (i for i, lab in enumerate(db.clip_labels) if lab.get("content") == "walk"),
        key=lambda i: db.clip_stops[i] - db.clip_starts[i],
    )
    return db.clip_names[best], int(db.clip_stops[best] - db.clip_starts[best])


def _keys(db: Database, n: int, gap_s: float = 1.0) -> list:
    """``n`` keyframes ``gap_s`` apart, alternating through the walk clip's frames."""
    name, frames = _walk_clip(db)
    step = int(round(gap_s * db.fps))
    out = []
    for i in range(n):
        f = (i * step) % (frames - 1)
        out.append(synthesis.Keyframe(time_s=i * gap_s, clip=name, frame=f))
    return out


def _request(db: Database, n: int = 3, **opts) -> pb.SynthesizeRequest:
    return pb.SynthesizeRequest(
        keyframes=[keyframe_to_proto(k) for k in _keys(db, n)],
        options=pb.SynthesisOptions(**opts),
    )


def _wait(pred, timeout: float = 5.0, step: float = 0.01) -> bool:
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if pred():
            return True
        time.sleep(step)
    return bool(pred())


def _idle(server) -> bool:
    return server.pool.stats()["busy"] == 0


# --------------------------------------------------------------------------------------------
# Describe, streaming


def test_describe_database(client: DmgClient, db: Database) -> None:
    info = client.describe()
    assert info.skeleton.names == db.skeleton.names
    np.testing.assert_array_equal(info.skeleton.parents, db.skeleton.parents)
    np.testing.assert_allclose(info.skeleton.offsets, db.skeleton.offsets)
    assert info.skeleton.root == db.skeleton.root
    assert info.fps == pytest.approx(db.fps)
    assert info.frame_count == db.num_frames
    assert [c.name for c in info.clips] == db.clip_names
    assert [c.labels for c in info.clips] == db.clip_labels
    assert sum(c.frame_count for c in info.clips) == db.num_frames
    assert info.label_values == db.label_values()
    assert info.bone_length_offsets.shape == db.offsets.shape
    slim = client.describe(omit_clips=True)
    assert slim.clips == [] and slim.clip_count == db.num_clips


def test_stream_order_and_frames_match_in_process_synthesis(
    client: DmgClient, db: Database
) -> None:
    keys = _keys(db, 4)
    options = synthesis.SynthesisOptions(k=8, b=2, max_iterations=6, seed=3)
    events = list(client.synthesize(keys, options))
    assert isinstance(events[0], StreamHeader) and isinstance(events[-1], StreamSummary)
    pairs = events[1:-1]
    assert all(isinstance(p, PairEvent) for p in pairs)
    assert [p.pair_index for p in pairs] == [0, 1, 2]
    assert events[0].pair_count == 3 and events[0].skeleton.names == db.skeleton.names
    # The pairs tile the timeline: each starts where the previous one ended.
    starts = np.cumsum([0] + [p.num_frames for p in pairs[:-1]])
    assert [p.start_frame for p in pairs] == starts.tolist()
    assert events[-1].frame_count == sum(p.num_frames for p in pairs)
    assert events[-1].pair_count == 3
    assert events[-1].unconnected_pair_indices == [p.pair_index for p in pairs if not p.connected]
    # The wire carries exactly what the library computes (float32 on the wire).
    local = list(synthesis.synthesize(db, keys, options))
    assert len(local) == len(pairs)
    for seg, p in zip(local, pairs, strict=True):
        assert seg.start_frame == p.start_frame and seg.connected == p.connected
        np.testing.assert_array_equal(
            np.asarray(seg.motion.local_rotations, np.float32), p.local_rotations
        )
        np.testing.assert_array_equal(
            np.asarray(seg.motion.root_positions, np.float32), p.root_positions
        )
        # Typed diagnostics, field for field; only the timings differ between the two runs.
        assert isinstance(p.diagnostics, PairDiagnostics)
        assert _timeless(p.diagnostics) == _timeless(seg.diagnostics)


def _timeless(d: PairDiagnostics) -> str:
    # JSON so that NaN (path_cost of an unconnected pair) compares equal to itself.
    return json.dumps(replace(d, search_ms=0.0, ms=0.0).as_dict(), sort_keys=True)


def test_pair_results_carry_typed_and_legacy_diagnostics(server, db) -> None:
    # What any client sees on the wire: the typed message and, for old clients, the map with
    # the scalar fields by name.
    with grpc.insecure_channel(f"127.0.0.1:{server.port}") as ch:
        stub = pb_grpc.DmgServiceStub(ch)
        msgs = list(stub.Synthesize(_request(db, 3, max_iterations=4), timeout=60))
    pairs = [m.pair for m in msgs if m.WhichOneof("message") == "pair"]
    assert len(pairs) == 2
    for p in pairs:
        assert p.HasField("pair_diagnostics")
        typed = wire.pair_diagnostics_from_proto(p.pair_diagnostics)
        assert typed.pair_index == p.pair_index and typed.connected == p.connected
        assert typed.clips_used, "a pair's frames come from at least one clip"
        legacy = wire.legacy_diagnostics_from_proto(p.diagnostics)
        want = {k: v for k, v in typed.as_dict().items() if not isinstance(v, list)}
        assert legacy.keys() == want.keys()
        assert json.dumps(legacy, sort_keys=True) == json.dumps(want, sort_keys=True)


def test_pairs_stream_as_they_resolve(client: DmgClient, db: Database, server) -> None:  # type: ignore[no-untyped-def]
    # Streamed, pair 0 reaches the client while the job is still working on later pairs; had
    # the server sent everything at the end, the job would be over by then. Cancelling right
    # after pair 0 tells the two apart without a clock: the pool records a stop only for a
    # job that was still running.
    stream = client.synthesize(_keys(db, n=60), synthesis.SynthesisOptions(max_iterations=12))
    it = iter(stream)
    assert isinstance(next(it), StreamHeader)
    first = next(it)
    assert isinstance(first, PairEvent) and first.pair_index == 0
    before = len(server.pool.stats()["stop_latencies_s"])
    stream.cancel()
    with pytest.raises(DmgRpcError):
        for _ in it:
            pass
    assert _wait(lambda: len(server.pool.stats()["stop_latencies_s"]) > before, 2.0), (
        "the job had already finished when pair 0 arrived: pairs are not streamed"
    )
    # And in full, pairs arrive in order, each once.
    pairs = [ev for ev in client.synthesize(_keys(db, 6)) if isinstance(ev, PairEvent)]
    assert [p.pair_index for p in pairs] == list(range(5))
    assert [p.received_at for p in pairs] == sorted(p.received_at for p in pairs)


def test_explicit_pose_keyframes(client: DmgClient, db: Database) -> None:
    name, _ = _walk_clip(db)
    g = int(db.clip_starts[db.clip_index(name)]) + 10
    pose = synthesis.ExplicitPose(
        root_position=np.asarray(db.root_positions[g], np.float64),
        local_rotations=np.asarray(db.local_rotations[g], np.float64),
    )
    keys = [
        synthesis.Keyframe(time_s=0.0, pose=pose),
        synthesis.Keyframe(
            time_s=1.0, clip=name, frame=40, placement=synthesis.Placement(0.5, 1.0, 0.3)
        ),
    ]
    result = client.synthesize_motion(keys, synthesis.SynthesisOptions(max_iterations=4))
    assert result.motion.num_frames == result.summary.frame_count > 1
    assert np.all(np.isfinite(result.motion.local_rotations))


# --------------------------------------------------------------------------------------------
# Bad input


def _bad(req_edit, code: grpc.StatusCode, field: str, marks=()):
    return pytest.param(req_edit, code, field, id=field or code.name, marks=marks)


# The field comes from `dmg.synthesis.request.validate`, which names it so once h1 lands.


def _set_pose(req: pb.SynthesizeRequest, i: int, root, lrot) -> None:
    req.keyframes[i].explicit_pose.root_position[:] = root
    req.keyframes[i].explicit_pose.local_rotations[:] = lrot


def _good_rotations(n_joints: int) -> list[float]:
    return [1.0, 0.0, 0.0, 0.0] * n_joints


INVALID = grpc.StatusCode.INVALID_ARGUMENT
NOT_FOUND = grpc.StatusCode.NOT_FOUND

BAD_REQUESTS = [
    _bad(lambda r, j: r.keyframes.__delitem__(slice(1, None)), INVALID, "keyframes"),
    _bad(lambda r, j: setattr(r.keyframes[1], "time_s", r.keyframes[0].time_s), INVALID,
         "keyframes[1].time_s"),
    _bad(lambda r, j: setattr(r.keyframes[0], "time_s", math.nan), INVALID, "keyframes[0].time_s"),
    _bad(lambda r, j: setattr(r.keyframes[2], "time_s", math.inf), INVALID, "keyframes[2].time_s"),
    _bad(lambda r, j: r.keyframes[1].ClearField("frame_ref"), INVALID, "keyframes[1]"),
    _bad(lambda r, j: _set_pose(r, 1, [0, 1, 0], _good_rotations(j - 1)), INVALID,
         "keyframes[1].pose.local_rotations_wxyz"),
    _bad(lambda r, j: _set_pose(r, 1, [0, 1, 0], [2.0, 0, 0, 0] * j), INVALID,
         "keyframes[1].pose.local_rotations_wxyz[0]"),
    _bad(lambda r, j: _set_pose(r, 1, [0, 1, 0], [math.nan, 0, 0, 0] * j), INVALID,
         "keyframes[1].pose.local_rotations_wxyz"),
    _bad(lambda r, j: _set_pose(r, 1, [0, math.inf, 0], _good_rotations(j)), INVALID,
         "keyframes[1].pose.root_position_m"),
    _bad(lambda r, j: _set_pose(r, 1, [0, 1], _good_rotations(j)), INVALID,
         "keyframes[1].pose.root_position_m"),
    _bad(lambda r, j: setattr(r.keyframes[0].placement, "heading_rad", math.nan), INVALID,
         "keyframes[0].placement.heading_rad"),
    _bad(lambda r, j: setattr(r.keyframes[0].frame_ref, "clip", "no-such-clip"), NOT_FOUND,
         "keyframes[0].clip"),
    _bad(lambda r, j: setattr(r.keyframes[1].frame_ref, "frame", 10**6), NOT_FOUND,
         "keyframes[1].frame"),
    _bad(lambda r, j: setattr(r.keyframes[1].frame_ref, "frame", -1), NOT_FOUND,
         "keyframes[1].frame"),
    _bad(lambda r, j: setattr(r.options, "k", 0), INVALID, "options.k"),
    _bad(lambda r, j: setattr(r.options, "b", 1000), INVALID, "options.b"),
    _bad(lambda r, j: setattr(r.options, "max_iterations", -3), INVALID, "options.max_iterations"),
    _bad(lambda r, j: r.options.labels["mood"].values.append("calm"), INVALID,
         "options.labels[mood]"),
    _bad(lambda r, j: r.options.labels["style"].values.append("no-such-style"), INVALID,
         "options.labels[style]"),
    _bad(lambda r, j: r.options.labels["style"].ClearField("values"), INVALID,
         "options.labels[style]"),
    _bad(lambda r, j: r.pose_skeleton.CopyFrom(pb.Skeleton(
        joint_names=["a", "b"], parent_indices=[-1, 0], rest_offsets=[0.0] * 6)), INVALID,
         "pose_skeleton"),
    _bad(lambda r, j: r.options.exclude_clips.append("no-such-clip"), NOT_FOUND,
         "options.exclude_clips[0]"),
]


@pytest.mark.parametrize(("edit", "code", "field"), BAD_REQUESTS)
def test_bad_requests_name_the_field(client, db, server, edit, code, field) -> None:
    req = _request(db, 3)
    edit(req, db.skeleton.num_joints)
    with pytest.raises(DmgRpcError) as e:
        list(client.synthesize_request(req))
    assert e.value.code == code, e.value
    assert e.value.field == field, e.value
    assert field in e.value.details
    assert _idle(server), "a refused request must not occupy a worker"


def test_bad_request_details_are_a_standard_bad_request(server, db) -> None:
    # Any gRPC client (not only ours) finds the field in google.rpc.BadRequest; old clients
    # still find it in the `dmg-field` trailer.
    req = _request(db, 3)
    req.keyframes[0].frame_ref.clip = "no-such-clip"
    with grpc.insecure_channel(f"127.0.0.1:{server.port}") as ch:
        stub = pb_grpc.DmgServiceStub(ch)
        with pytest.raises(grpc.RpcError) as e:
            list(stub.Synthesize(req, timeout=30))
    assert e.value.code() == NOT_FOUND
    status = rpc_status.from_call(e.value)
    assert status is not None and status.code == NOT_FOUND.value[0]
    bad = error_details_pb2.BadRequest()
    assert len(status.details) == 1 and status.details[0].Unpack(bad)
    assert [(v.field, "no-such-clip" in v.description) for v in bad.field_violations] == [
        ("keyframes[0].clip", True)
    ]
    assert (FIELD_METADATA_KEY, "keyframes[0].clip") in tuple(e.value.trailing_metadata())


def test_client_reads_the_field_from_bad_request_first() -> None:
    # A BadRequest and a contradicting legacy trailer: the client believes the BadRequest.
    status = rpc_status.to_status(rich_status(wire.invalid("options.k", "bad")))

    class _Err(grpc.RpcError):
        def code(self):  # type: ignore[no-untyped-def]
            return status.code

        def details(self):  # type: ignore[no-untyped-def]
            return status.details

        def trailing_metadata(self):  # type: ignore[no-untyped-def]
            return (*status.trailing_metadata, (FIELD_METADATA_KEY, "legacy"))

    assert DmgRpcError.from_rpc_error(_Err()).field == "options.k"

    class _Old(_Err):
        def trailing_metadata(self):  # type: ignore[no-untyped-def]
            return ((FIELD_METADATA_KEY, "legacy"),)

    assert DmgRpcError.from_rpc_error(_Old()).field == "legacy"



def test_filters_that_leave_nothing_fail_precondition(client, db) -> None:
    req = _request(db, 3)
    req.options.exclude_clips.extend(db.clip_names)
    with pytest.raises(DmgRpcError) as e:
        list(client.synthesize_request(req))
    assert e.value.code == grpc.StatusCode.FAILED_PRECONDITION
    req = _request(db, 3)
    req.options.labels["content"].values.append("run")
    req.options.exclude_clips.extend(
        n for n, lab in zip(db.clip_names, db.clip_labels, strict=True) if lab["content"] == "run"
    )
    with pytest.raises(DmgRpcError) as e:
        list(client.synthesize_request(req))
    assert e.value.code == grpc.StatusCode.FAILED_PRECONDITION


def test_bad_usd_format(client, db) -> None:
    req = pb.ExportUsdRequest(keyframes=_request(db, 2).keyframes, format=7)
    with pytest.raises(grpc.RpcError) as e:
        list(client.stub.ExportUsd(req))
    assert e.value.code() == INVALID


def test_server_is_fine_after_bad_requests(client, db) -> None:
    result = client.synthesize_motion(_keys(db, 2), synthesis.SynthesisOptions(max_iterations=3))
    assert result.motion.num_frames > 1


# --------------------------------------------------------------------------------------------
# Cancellation, deadlines, limits, faults


# A request that takes seconds (cancelled long before). The library checks its stop event once
# per search iteration, so the iteration budget stays moderate: late iterations of a long
# search grow costly (see the report), and stop latency is bounded by one iteration.
LONG = dict(n=60)


def test_cancel_stops_work_promptly(client, db, server) -> None:
    stream = client.synthesize(_keys(db, **LONG), synthesis.SynthesisOptions(max_iterations=12))
    it = iter(stream)
    assert isinstance(next(it), StreamHeader)
    assert isinstance(next(it), PairEvent)
    before = len(server.pool.stats()["stop_latencies_s"])
    stream.cancel()
    with pytest.raises(DmgRpcError) as e:
        for _ in it:
            pass
    assert e.value.code == grpc.StatusCode.CANCELLED
    assert _wait(lambda: len(server.pool.stats()["stop_latencies_s"]) > before, 2.0), (
        "the worker never reported the job stopped"
    )
    # How soon it stopped is a figure of bench/server.py (cancellation), not an assertion.
    assert _wait(lambda: _idle(server), 1.0)
    test_server_is_fine_after_bad_requests(client, db)


def test_deadline_stops_work(client, db, server) -> None:
    before = len(server.pool.stats()["stop_latencies_s"])
    keys = _keys(db, **LONG)
    pairs = []
    with pytest.raises(DmgRpcError) as e:
        for ev in client.synthesize(keys, synthesis.SynthesisOptions(max_iterations=12),
                                    timeout=0.5):
            if isinstance(ev, PairEvent):
                pairs.append(ev)
    # What the user sees: the call ends DEADLINE_EXCEEDED part-way (the request did not run to
    # its end), the worker stops its job and is free for the next call. How long that takes
    # is a figure of bench/server.py ("deadline"), not an assertion here.
    assert e.value.code == grpc.StatusCode.DEADLINE_EXCEEDED
    assert len(pairs) < len(keys) - 1
    assert _wait(lambda: len(server.pool.stats()["stop_latencies_s"]) > before, 2.0)
    assert _wait(lambda: _idle(server), 1.0)
    test_server_is_fine_after_bad_requests(client, db)


def test_resource_exhausted_beyond_the_limit(client, db, server) -> None:
    # max_concurrent=3: three streams in flight (two on workers, one queued), the fourth is
    # refused; once they are cancelled a new call is admitted again.
    streams = [client.synthesize(_keys(db, **LONG), synthesis.SynthesisOptions(max_iterations=12))
               for _ in range(3)]
    iters = [iter(s) for s in streams]
    for it in iters:
        assert isinstance(next(it), StreamHeader)  # admitted
    with pytest.raises(DmgRpcError) as e:
        list(client.synthesize(_keys(db, 3)))
    assert e.value.code == grpc.StatusCode.RESOURCE_EXHAUSTED
    for s in streams:
        s.cancel()
    assert _wait(lambda: _idle(server), 2.0)
    test_server_is_fine_after_bad_requests(client, db)


def test_a_crashed_worker_fails_only_its_request(client, db, server) -> None:
    victim = client.synthesize(_keys(db, **LONG), synthesis.SynthesisOptions(max_iterations=12))
    it = iter(victim)
    next(it)
    next(it)  # running on a worker now
    busy = [w for w in server.pool.workers if w.job is not None]
    assert len(busy) == 1
    bystander: dict = {}

    def run_bystander() -> None:
        try:
            bystander["result"] = client.synthesize_motion(
                _keys(db, 3), synthesis.SynthesisOptions(max_iterations=4))
        except Exception as e:  # noqa: BLE001 - reported below
            bystander["error"] = e

    t = threading.Thread(target=run_bystander)
    t.start()
    restarts = server.pool.stats()["restarts"]
    os.kill(busy[0].pid, signal.SIGKILL)
    with pytest.raises(DmgRpcError) as e:
        for _ in it:
            pass
    assert e.value.code == grpc.StatusCode.INTERNAL
    t.join(60)
    assert "error" not in bystander, bystander.get("error")
    assert bystander["result"].motion.num_frames > 1
    assert server.pool.stats()["restarts"] == restarts + 1
    assert server.pool.wait_ready(timeout=60)
    test_server_is_fine_after_bad_requests(client, db)


# --------------------------------------------------------------------------------------------
# Health, reflection, export


def test_health_goes_serving_after_load(small_index: Path) -> None:
    rs = start_server(0, host="127.0.0.1", workers=1)
    try:
        with grpc.insecure_channel(f"127.0.0.1:{rs.port}") as ch:
            health = health_pb2_grpc.HealthStub(ch)
            req = health_pb2.HealthCheckRequest(service=SERVICE_NAME)
            assert health.Check(req, timeout=5).status == health_pb2.HealthCheckResponse.NOT_SERVING
            with DmgClient(f"127.0.0.1:{rs.port}") as c, pytest.raises(DmgRpcError) as e:
                c.describe()
            assert e.value.code == grpc.StatusCode.UNAVAILABLE
            rs.load(small_index)
            assert health.Check(req, timeout=5).status == health_pb2.HealthCheckResponse.SERVING
            overall = health_pb2.HealthCheckRequest(service="")
            assert health.Check(overall, timeout=5).status == health_pb2.HealthCheckResponse.SERVING
    finally:
        rs.stop(grace=0)


def test_reflection_lists_the_service(server) -> None:
    with grpc.insecure_channel(f"127.0.0.1:{server.port}") as ch:
        services = ProtoReflectionDescriptorDatabase(ch).get_services()
        assert SERVICE_NAME in services
        assert "grpc.health.v1.Health" in services


@pytest.mark.parametrize("fmt", ["usda", "usdc"])
def test_export_usd(client, db, fmt) -> None:
    progress = []
    data = client.export_usd(_keys(db, 3), synthesis.SynthesisOptions(max_iterations=4),
                             fmt=fmt, on_progress=progress.append)
    assert [p.pair_index for p in progress] == [0, 1]
    assert data.startswith(b"#usda 1.0" if fmt == "usda" else b"PXR-USDC")
    from pxr import Sdf, Usd, UsdSkel  # heavy optional dependency

    layer = Sdf.Layer.CreateAnonymous(f"x.{fmt}")
    if fmt == "usda":
        assert layer.ImportFromString(data.decode())
    else:
        with tempfile.NamedTemporaryFile(suffix=".usdc", delete=False) as f:
            f.write(data)
        layer = Sdf.Layer.FindOrOpen(f.name)
    stage = Usd.Stage.Open(layer)
    anims = [p for p in stage.Traverse() if p.IsA(UsdSkel.Animation)]
    assert anims, "no SkelAnimation in the exported stage"
    frames = sum(p.frame_count for p in progress)
    assert stage.GetEndTimeCode() - stage.GetStartTimeCode() + 1 == pytest.approx(frames)


# --------------------------------------------------------------------------------------------
# Client CLI


def _synth(server, *argv: str) -> int:
    """``dmg synth --server ... ARGV`` (search budget small, seed fixed)."""
    return dmg_main(["synth", "--server", f"127.0.0.1:{server.port}", "--k", "8", "--b", "2",
                     "--iterations", "4", "--seed", "1", *argv])


def test_remote_synth_cli_writes_bvh_and_jsonl(server, db, tmp_path, capsys) -> None:
    name, _ = _walk_clip(db)
    out = tmp_path / "out.bvh"
    argv = ("--keys-from", name, "--every", "1.0", "-o", str(out), "--progress", "jsonl")
    assert _synth(server, *argv, "--label", "content=walk") == 0
    lines = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    assert lines[0]["type"] == "header" and lines[-1]["type"] == "summary"
    pairs = [x for x in lines if x["type"] == "pair"]
    assert len(pairs) == lines[0]["pair_count"] >= 1
    assert all({"pair_index", "frames", "diagnostics", "received_at"} <= set(p) for p in pairs)
    motion = read_bvh(out)
    assert motion.num_frames == sum(p["frames"] for p in pairs) == lines[-1]["frame_count"]
    assert _synth(server, *argv, "--label", "mood=calm") == 2
    assert "options.labels[mood]" in capsys.readouterr().err


def test_remote_synth_cli_keys_file_to_usd_and_motion_file_keys(
    server, db, tmp_path, capsys
) -> None:
    keys_path = tmp_path / "keys.json"
    keys_path.write_text(json.dumps(keyframes_to_json(
        _keys(db, 3), synthesis.SynthesisOptions(max_iterations=4))))
    out = tmp_path / "out.usda"
    diag = tmp_path / "diag.json"
    assert _synth(server, "--keys", str(keys_path), "-o", str(out),
                  "--diagnostics", str(diag)) == 0
    text = capsys.readouterr().out
    assert text.count("pair ") == 2 and "wrote" in text
    assert out.read_bytes().startswith(b"#usda 1.0")
    assert len(json.loads(diag.read_text())["pairs"]) == 2
    # Keys from a motion file: explicit poses on that file's skeleton; the clip is excluded.
    name, _ = _walk_clip(db)
    src = Path(db.clip_sources[db.clip_index(name)])
    out = tmp_path / "fromfile.bvh"
    assert dmg_main(["synth", "--server", f"127.0.0.1:{server.port}", "--keys-from", str(src),
                     "--every", "1.0", "-o", str(out)]) == 0
    captured = capsys.readouterr()
    assert f"excluding {name}" in captured.err and out.is_file()


# --------------------------------------------------------------------------------------------
# Process: SIGTERM drains in-flight streams


def test_sigterm_drains_in_flight_streams_then_exits_0(small_index: Path, db: Database) -> None:
    proc = subprocess.Popen(
        [sys.executable, "-m", "dmg_server.main", "--index", str(small_index), "--port", "0",
         "--host", "127.0.0.1", "--workers", "1", "--grace", "30"],
        cwd=REPO, stderr=subprocess.PIPE, text=True,
    )
    try:
        port = None
        for line in proc.stderr:
            m = re.search(r"ready: .* on \S+:(\d+)", line)
            if m:
                port = int(m.group(1))
                break
        assert port, "server never logged ready"
        drained = threading.Thread(target=proc.stderr.read, daemon=True)  # keep the pipe empty
        drained.start()
        with DmgClient(f"127.0.0.1:{port}") as c:
            stream = c.synthesize(_keys(db, 8), synthesis.SynthesisOptions(max_iterations=12))
            it = iter(stream)
            assert isinstance(next(it), StreamHeader)
            first = next(it)
            proc.send_signal(signal.SIGTERM)

            def refused() -> bool:
                with DmgClient(f"127.0.0.1:{port}") as other:
                    try:
                        other.describe(timeout=1.0)
                    except DmgRpcError:
                        return True
                return False

            assert _wait(refused, 5.0, 0.05), "new calls are still accepted while draining"
            rest = list(it)  # the in-flight stream completes
        assert isinstance(first, PairEvent)
        assert isinstance(rest[-1], StreamSummary) and rest[-1].pair_count == 7
        assert proc.wait(timeout=30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


# ---- asyncio client ----------------------------------------------------------------------------


def test_async_client_streams_the_same_frames(client, db, server) -> None:
    keys, opts = _keys(db, 3), synthesis.SynthesisOptions(max_iterations=4, seed=7)
    want = client.synthesize_motion(keys, opts)

    async def run():  # type: ignore[no-untyped-def]
        async with AsyncDmgClient(f"127.0.0.1:{server.port}") as ac:
            info = await ac.describe(omit_clips=True)
            events = [ev async for ev in ac.synthesize(keys, opts)]
            result = await ac.synthesize_motion(keys, opts)
            with pytest.raises(DmgRpcError) as e:
                await ac.synthesize_motion(keys[:1], opts)
            return info, events, result, e.value

    info, events, got, err = asyncio.run(run())
    assert info.frame_count == db.num_frames and info.fps == pytest.approx(db.fps)
    kinds = [type(ev) for ev in events]
    assert kinds == [StreamHeader, PairEvent, PairEvent, StreamSummary]
    assert [ev.pair_index for ev in events if isinstance(ev, PairEvent)] == [0, 1]
    # Same request, same seed: the frames the sync client got, bit for bit.
    np.testing.assert_array_equal(got.motion.local_rotations, want.motion.local_rotations)
    np.testing.assert_array_equal(got.motion.root_positions, want.motion.root_positions)
    assert err.code == grpc.StatusCode.INVALID_ARGUMENT and err.field == "keyframes"


def test_async_client_leaving_the_loop_cancels_the_work(client, db, server) -> None:
    before = len(server.pool.stats()["stop_latencies_s"])

    async def run() -> None:
        async with AsyncDmgClient(f"127.0.0.1:{server.port}") as ac:
            stream = ac.synthesize(_keys(db, **LONG), synthesis.SynthesisOptions(max_iterations=12))
            async for ev in stream:
                if isinstance(ev, PairEvent):
                    break  # an editor that got what it needed
            await stream.aclose()

    asyncio.run(run())
    assert _wait(lambda: len(server.pool.stats()["stop_latencies_s"]) > before, 2.0), (
        "the worker never reported the job stopped"
    )
    assert server.pool.stats()["stop_latencies_s"][-1] < 0.1
    assert _wait(lambda: _idle(server), 1.0)
    test_server_is_fine_after_bad_requests(client, db)
