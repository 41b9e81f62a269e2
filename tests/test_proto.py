"""The committed gRPC stubs are what the contract compiles to, and the contract is sane."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

import generate as protogen

pytest.importorskip("grpc_tools")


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
    from dmg.v1 import dmg_pb2, dmg_pb2_grpc

    assert "from dmg.v1 import dmg_pb2" in Path(dmg_pb2_grpc.__file__).read_text()
    assert dmg_pb2_grpc.dmg_dot_v1_dot_dmg__pb2 is dmg_pb2


def test_stubs_import_and_describe_the_service() -> None:
    from dmg.v1 import dmg_pb2, dmg_pb2_grpc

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
