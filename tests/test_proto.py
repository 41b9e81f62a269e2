"""The committed gRPC stubs are what the contract compiles to, and the contract is sane."""

from __future__ import annotations

import dataclasses
import math
import os
import shutil
import subprocess
from pathlib import Path

import grpc_tools  # noqa: F401 - dev dependency, always installed: fail loudly if missing
import pytest

import generate as protogen
from dmg import wire
from dmg.synthesis.diagnostics import PairDiagnostics
from dmg.v1 import dmg_pb2, dmg_pb2_grpc


def test_committed_stubs_match_the_contract(tmp_path: Path) -> None:
    written = protogen.generate(tmp_path)
    assert written, "protoc wrote no stubs"
    stale = []
    for path in written:
        committed = protogen.GEN_ROOT / path.relative_to(tmp_path)
        if not committed.exists() or committed.read_text() != path.read_text():
            stale.append(str(committed.relative_to(protogen.REPO)))
    assert not stale, f"stubs out of date, run `python proto/generate.py`: {stale}"


def test_generated_imports_resolve_as_protoc_wrote_them() -> None:
    # protoc writes `from dmg.v1 import dmg_pb2`; the stubs live in dmg/v1/ so that import
    # needs no rewriting and yields the very module the wire layer uses.
    assert "from dmg.v1 import dmg_pb2" in Path(dmg_pb2_grpc.__file__).read_text()
    assert dmg_pb2_grpc.dmg_dot_v1_dot_dmg__pb2 is dmg_pb2


def test_stubs_import_and_describe_the_service() -> None:
    service = dmg_pb2.DESCRIPTOR.services_by_name["DmgService"]
    assert service.full_name == "dmg.v1.DmgService"
    assert {m.name for m in service.methods} == {"DescribeDatabase", "Synthesize", "ExportUsd"}
    streaming = {m.name for m in service.methods if m.server_streaming}
    assert streaming == {"Synthesize", "ExportUsd"}
    assert hasattr(dmg_pb2_grpc, "DmgServiceStub")


def test_every_field_and_enum_value_is_commented() -> None:
    # The contract promises a comment (unit and convention) on every field.
    text = (protogen.PROTO_ROOT / protogen.PROTO_FILES[0]).read_text().splitlines()
    missing = []
    for i, line in enumerate(text):
        s = line.strip()
        is_field = s.endswith(";") and "=" in s and not s.startswith(("//", "syntax", "option"))
        if is_field and not text[i - 1].strip().startswith("//"):
            missing.append(f"line {i + 1}: {s}")
    assert not missing, missing


def test_pair_diagnostics_message_mirrors_the_dataclass() -> None:
    wire_fields = [f.name for f in dmg_pb2.PairDiagnostics.DESCRIPTOR.fields]
    assert wire_fields == [f.name for f in dataclasses.fields(PairDiagnostics)]
    assert dmg_pb2.PairDiagnostics.DESCRIPTOR.fields_by_name["clips_used"].is_repeated
    for msg in (dmg_pb2.PairResult, dmg_pb2.ExportProgress):
        field = msg.DESCRIPTOR.fields_by_name["pair_diagnostics"]
        assert field.message_type is dmg_pb2.PairDiagnostics.DESCRIPTOR


@pytest.mark.parametrize("connected", [True, False])
def test_pair_diagnostics_round_trip(connected: bool) -> None:
    d = PairDiagnostics(
        pair_index=3, connected=connected, iterations=7, out_tree_nodes=120, in_tree_nodes=95,
        connections_found=4 if connected else 0, path_cost=1.25 if connected else math.nan,
        path_frames=58, frames=61, time_warp=0.95, foot_skate_cm_s=2.5, key_error_m=1e-6,
        search_ms=12.5, ms=20.0, blend_distance_m=0.03, clips_used=("a", "b"),
    )
    back = wire.pair_diagnostics_from_proto(
        dmg_pb2.PairDiagnostics.FromString(wire.pair_diagnostics_to_proto(d).SerializeToString())
    )
    if connected:
        assert back == d
    else:  # NaN != NaN: compare the rest, and that the NaN survived
        assert math.isnan(back.path_cost)
        assert dataclasses.replace(back, path_cost=0.0) == dataclasses.replace(d, path_cost=0.0)
    assert back.best_effort is not connected


def _buf() -> str | None:
    # $BUF: path of a buf binary, e.g. <tools>/node_modules/.bin/buf after
    # `npm install --prefix <tools> @bufbuild/buf`.
    cand = os.environ.get("BUF") or shutil.which("buf")
    return cand if cand and Path(cand).exists() else None


@pytest.mark.skipif(_buf() is None, reason="buf not found (set $BUF or put buf on PATH)")
def test_buf_lint_standard_is_clean() -> None:
    res = subprocess.run(
        [_buf(), "lint"], cwd=protogen.REPO, capture_output=True, text=True, timeout=120
    )
    assert res.returncode == 0, res.stdout + res.stderr
