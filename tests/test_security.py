"""Secure by default: TLS, mTLS and bearer tokens against a live server on loopback.

Certificates are made here, per session, with the ``cryptography`` package: a CA, a server
certificate for localhost / 127.0.0.1 / ::1, a client certificate, and a second CA that
trusts nothing of ours (the stranger's). Servers run in-process over the small test index
(``conftest.small_index``) with real worker processes; the flag checks run ``dmg-server``'s
own code (:func:`dmg_server.main.server_security`, and the process for the bind refusal).
"""

from __future__ import annotations

import json
import logging
import os
import re
import signal
import socket
import stat
import subprocess
import sys
import time
from collections.abc import Iterator
from concurrent import futures
from pathlib import Path

import grpc
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc
from pki import Pki, make_pki

from dmg import synthesis
from dmg.cli import main as dmg_main
from dmg.index import Database
from dmg_clients.client import DmgClient, DmgRpcError, StreamSummary
from dmg_server import auth
from dmg_server.limits import Limits
from dmg_server.main import SecurityError, build_parser, is_loopback, server_security
from dmg_server.service import SERVICE_NAME, RunningServer, start_server

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Pki:
    return make_pki(tmp_path_factory.mktemp("pki"))


@pytest.fixture(scope="module")
def tokens(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    """A token file with one token for "alice": ``(file, token)``."""
    path = tmp_path_factory.mktemp("tokens") / "tokens.txt"
    return path, auth.add_token(path, "alice")


def _serve(small_index: Path, **kw: object) -> RunningServer:
    rs = start_server(0, host="127.0.0.1", workers=1, limits=Limits(express_workers=0), **kw)  # type: ignore[arg-type]
    rs.load(small_index)
    return rs


@pytest.fixture(scope="module")
def tls_server(small_index: Path, pki: Pki, tokens: tuple[Path, str]) -> Iterator[RunningServer]:
    """TLS and tokens, as ``dmg-server --tls-cert --tls-key --tokens`` sets them up."""
    args = build_parser().parse_args([
        "--tls-cert", str(pki.server_cert), "--tls-key", str(pki.server_key),
        "--tokens", str(tokens[0]),
    ])
    creds, interceptors, options = server_security(args)
    rs = _serve(small_index, credentials=creds, interceptors=interceptors, options=options)
    yield rs
    rs.stop(grace=0.5)


@pytest.fixture(scope="module")
def mtls_server(small_index: Path, pki: Pki) -> Iterator[RunningServer]:
    """TLS with client certificates required (``--tls-client-ca``), no tokens."""
    args = build_parser().parse_args([
        "--tls-cert", str(pki.server_cert), "--tls-key", str(pki.server_key),
        "--tls-client-ca", str(pki.ca),
    ])
    creds, interceptors, _ = server_security(args)
    assert interceptors == []
    rs = _serve(small_index, credentials=creds)
    yield rs
    rs.stop(grace=0.5)


def _keys(db: Database) -> list[synthesis.Keyframe]:
    name = db.clip_names[0]
    return [synthesis.Keyframe(0.0, clip=name, frame=0),
            synthesis.Keyframe(1.0, clip=name, frame=30)]


def _code(fn) -> grpc.StatusCode:  # type: ignore[no-untyped-def]
    with pytest.raises(DmgRpcError) as e:
        fn()
    return e.value.code


# --------------------------------------------------------------------------------------------
# TLS and tokens


def test_tls_with_a_valid_token_serves_describe_and_synthesize(tls_server, pki, tokens, db):
    with DmgClient(f"localhost:{tls_server.port}", tls_ca=pki.ca, token=tokens[1],
                   timeout=30) as c:
        assert c.describe(omit_clips=True).frame_count == db.num_frames
        events = list(c.synthesize(_keys(db), synthesis.SynthesisOptions(max_iterations=2)))
        assert isinstance(events[-1], StreamSummary) and events[-1].pair_count == 1


def test_token_from_file_and_from_the_environment(tls_server, pki, tokens, tmp_path,
                                                  monkeypatch) -> None:
    f = tmp_path / "token"
    f.write_text(tokens[1] + "\n")
    with DmgClient(f"127.0.0.1:{tls_server.port}", tls_ca=pki.ca, token_file=f) as c:
        c.describe(omit_clips=True, timeout=10)
    monkeypatch.setenv("DMG_TOKEN", tokens[1])
    with DmgClient(f"127.0.0.1:{tls_server.port}", tls_ca=pki.ca) as c:
        c.describe(omit_clips=True, timeout=10)


def test_missing_token_is_unauthenticated_unknown_is_permission_denied(tls_server, pki, db,
                                                                      monkeypatch) -> None:
    monkeypatch.delenv("DMG_TOKEN", raising=False)
    target = f"localhost:{tls_server.port}"
    with DmgClient(target, tls_ca=pki.ca, timeout=10) as c:
        assert _code(lambda: c.describe()) == grpc.StatusCode.UNAUTHENTICATED
        # The stream is refused the same way, before any work.
        assert _code(lambda: list(c.synthesize(_keys(db)))) == grpc.StatusCode.UNAUTHENTICATED
    with DmgClient(target, tls_ca=pki.ca, token="not-a-token-of-this-server", timeout=10) as c:
        assert _code(lambda: c.describe()) == grpc.StatusCode.PERMISSION_DENIED
        assert _code(lambda: list(c.synthesize(_keys(db)))) == grpc.StatusCode.PERMISSION_DENIED
    # A malformed header (not "Bearer") is not a token either.
    chan = grpc.secure_channel(target, grpc.ssl_channel_credentials(pki.ca.read_bytes()))
    stub = health_pb2_grpc.HealthStub(chan)
    describe = chan.unary_unary(f"/{SERVICE_NAME}/DescribeDatabase")
    with pytest.raises(grpc.RpcError) as e:
        describe(b"", metadata=(("authorization", "Basic YWxpY2U6c2VjcmV0"),), timeout=10)
    assert e.value.code() == grpc.StatusCode.PERMISSION_DENIED
    # Health stays open for probes: no token.
    r = stub.Check(health_pb2.HealthCheckRequest(service=SERVICE_NAME), timeout=10)
    assert r.status == health_pb2.HealthCheckResponse.SERVING
    chan.close()


def test_reflection_needs_a_token_like_the_service(tls_server, pki, tokens) -> None:
    chan = grpc.secure_channel(f"localhost:{tls_server.port}",
                               grpc.ssl_channel_credentials(pki.ca.read_bytes()))
    stub = reflection_pb2_grpc.ServerReflectionStub(chan)

    def list_services(metadata: tuple[tuple[str, str], ...]) -> list[str]:
        req = reflection_pb2.ServerReflectionRequest(list_services="")
        (resp,) = list(stub.ServerReflectionInfo(iter([req]), metadata=metadata, timeout=10))
        return [s.name for s in resp.list_services_response.service]

    with pytest.raises(grpc.RpcError) as e:
        list_services(())
    assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED
    assert SERVICE_NAME in list_services((("authorization", f"Bearer {tokens[1]}"),))
    chan.close()


def test_plaintext_and_untrusted_ca_cannot_talk_to_a_tls_server(tls_server, pki, tokens):
    port = tls_server.port
    with DmgClient(f"127.0.0.1:{port}", token=tokens[1], timeout=5, retries=False) as c:
        assert _code(lambda: c.describe()) == grpc.StatusCode.UNAVAILABLE
    with DmgClient(f"127.0.0.1:{port}", tls_ca=pki.stranger_ca, token=tokens[1], timeout=5,
                   retries=False) as c:
        assert _code(lambda: c.describe()) == grpc.StatusCode.UNAVAILABLE  # handshake fails


def test_a_token_added_to_the_file_works_without_a_restart(tls_server, pki, tokens,
                                                          monkeypatch) -> None:
    monkeypatch.setattr(auth, "RELOAD_CHECK_S", 0.0)
    new = auth.add_token(tokens[0], "render-farm")
    with DmgClient(f"localhost:{tls_server.port}", tls_ca=pki.ca, token=new, timeout=10) as c:
        c.describe(omit_clips=True)
        auth.revoke_token(tokens[0], "render-farm")
        time.sleep(0.01)  # a new mtime even on coarse clocks (the size changes as well)
        assert _code(lambda: c.describe()) == grpc.StatusCode.PERMISSION_DENIED


def test_the_call_log_names_each_callers_token(tls_server, pki, tokens, db, caplog,
                                              monkeypatch) -> None:
    """The INFO line per call says whose token made it (README "Tokens"), each call its own
    caller even when one server thread serves both in turn."""
    monkeypatch.setattr(auth, "RELOAD_CHECK_S", 0.0)
    bob = auth.add_token(tokens[0], "bob")
    caplog.set_level(logging.INFO, logger="dmg.calls")
    try:
        target = f"localhost:{tls_server.port}"
        with DmgClient(target, tls_ca=pki.ca, token=tokens[1], timeout=30) as alice_c, \
                DmgClient(target, tls_ca=pki.ca, token=bob, timeout=30) as bob_c:
            for c in (alice_c, bob_c, alice_c, bob_c):
                c.describe(omit_clips=True)
            list(bob_c.synthesize(_keys(db), synthesis.SynthesisOptions(max_iterations=2)))
    finally:
        auth.revoke_token(tokens[0], "bob")
    calls = [r.call for r in caplog.records if r.name == "dmg.calls"]  # type: ignore[attr-defined]
    assert [(c["method"], c["caller"]) for c in calls] == [
        ("DescribeDatabase", "alice"), ("DescribeDatabase", "bob"),
        ("DescribeDatabase", "alice"), ("DescribeDatabase", "bob"), ("Synthesize", "bob")]
    assert "caller=bob" in [r for r in caplog.records if r.name == "dmg.calls"][-1].getMessage()


def test_the_handler_sees_the_callers_token_name(tokens) -> None:
    """``auth.caller()`` inside a handler names the token's holder (for per-call logs)."""
    seen: list[str] = []

    def echo(request: bytes, context: grpc.ServicerContext) -> bytes:
        seen.append(auth.caller())
        return request

    server = grpc.server(futures.ThreadPoolExecutor(2),
                         interceptors=[auth.TokenInterceptor(auth.TokenStore(tokens[0]))])
    server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler(
        "t.Echo", {"Echo": grpc.unary_unary_rpc_method_handler(echo)}),))
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    try:
        with grpc.insecure_channel(f"127.0.0.1:{port}") as chan:
            call = chan.unary_unary("/t.Echo/Echo")
            assert call(b"x", metadata=(("authorization", f"Bearer {tokens[1]}"),),
                        timeout=10) == b"x"
    finally:
        server.stop(None)
    assert seen == ["alice"]
    assert auth.caller() == ""  # nothing leaks into other contexts


# --------------------------------------------------------------------------------------------
# mTLS


def test_mtls_needs_a_client_certificate_the_ca_signed(mtls_server, pki) -> None:
    target = f"localhost:{mtls_server.port}"
    with DmgClient(target, tls_ca=pki.ca, client_cert=pki.client_cert,
                   client_key=pki.client_key, timeout=10) as c:
        assert c.describe(omit_clips=True).frame_count > 0
    with DmgClient(target, tls_ca=pki.ca, timeout=5, retries=False) as c:
        assert _code(lambda: c.describe()) == grpc.StatusCode.UNAVAILABLE  # no certificate
    with DmgClient(target, tls_ca=pki.ca, client_cert=pki.stranger_cert,
                   client_key=pki.stranger_key, timeout=5, retries=False) as c:
        assert _code(lambda: c.describe()) == grpc.StatusCode.UNAVAILABLE  # another CA's


# --------------------------------------------------------------------------------------------
# The command line


def test_cli_status_and_clips_over_tls_with_a_token(tls_server, pki, tokens, tmp_path,
                                                    capsys, monkeypatch) -> None:
    monkeypatch.delenv("DMG_TOKEN", raising=False)
    f = tmp_path / "token"
    f.write_text(tokens[1])
    server = ["--server", f"localhost:{tls_server.port}", "--tls-ca", str(pki.ca)]
    assert dmg_main(["status", *server, "--token-file", str(f)]) == 0
    assert "health:   SERVING" in capsys.readouterr().out
    # Health is open, but describing the database needs the token: status says which.
    assert dmg_main(["status", *server]) == 1
    out = capsys.readouterr()
    assert "health:   SERVING" in out.out and "database: UNAUTHENTICATED" in out.out
    assert "needs a token" in out.err
    assert dmg_main(["status", *server, "--json"]) == 1
    got = json.loads(capsys.readouterr().out)
    assert (got["health"], got["database_error"]) == ("SERVING", "UNAUTHENTICATED")
    assert "database" not in got
    monkeypatch.setenv("DMG_TOKEN", tokens[1])
    assert dmg_main(["index", "clips", *server, "--json"]) == 0
    assert '"name"' in capsys.readouterr().out
    with pytest.raises(SystemExit) as e:
        dmg_main(["status", "--server", "localhost:1", "--tls-ca", str(tmp_path / "nope.pem")])
    assert e.value.code == 2
    assert "nope.pem" in capsys.readouterr().err


def test_tokens_command_stores_only_hashes(tmp_path, capsys) -> None:
    path = tmp_path / "tokens.txt"
    from dmg_server.main import main as server_main
    assert server_main(["tokens", "add", "bob", "--tokens", str(path)]) == 0
    token = capsys.readouterr().out.strip()
    assert len(token) >= 43
    text = path.read_text()
    assert token not in text and auth.hash_token(token) in text and " bob" in text
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert server_main(["tokens", "add", "bob", "--tokens", str(path)]) == 2  # one per name
    assert "already has a token" in capsys.readouterr().err
    assert server_main(["tokens", "list", "--tokens", str(path)]) == 0
    assert capsys.readouterr().out.split() == ["bob"]
    assert server_main(["tokens", "revoke", "bob", "--tokens", str(path)]) == 0
    assert auth.parse_tokens(path.read_text()) == []


@pytest.mark.parametrize("text, problem, line", [
    ("sha256:abc bob\n", "64 lowercase hex", 2),
    (f"md5:{'0' * 64} bob\n", "64 lowercase hex", 2),
    (f"sha256:{'0' * 64}\n", "expected 'sha256:HEX NAME'", 2),
    (f"sha256:{'0' * 64} b\u00f6b\n", "bad name", 2),
    (f"sha256:{'0' * 64} bob\nsha256:{'1' * 64} bob\n", "appears twice", 3),
])
def test_a_bad_token_file_is_refused_naming_the_line(tmp_path, text, problem, line) -> None:
    path = tmp_path / "tokens.txt"
    path.write_text("# comment\n" + text)
    with pytest.raises(auth.TokenFileError, match=re.escape(problem)) as e:
        auth.TokenStore(path)
    assert f"{path}:{line}:" in str(e.value)


# --------------------------------------------------------------------------------------------
# Binding: secure by default


def test_default_host_is_loopback() -> None:
    args = build_parser().parse_args([])
    assert args.host == "127.0.0.1" and is_loopback(args.host)
    assert is_loopback("localhost") and is_loopback("[::1]")
    assert not is_loopback("0.0.0.0") and not is_loopback("[::]")


def test_plaintext_on_every_interface_needs_insecure(caplog, pki) -> None:
    with pytest.raises(SecurityError, match="refusing to serve plaintext on 0.0.0.0"):
        server_security(build_parser().parse_args(["--host", "0.0.0.0"]))
    with caplog.at_level(logging.WARNING, logger="dmg.server"):
        creds, _, _ = server_security(build_parser().parse_args(["--host", "[::]", "--insecure"]))
    assert creds is None
    assert any("--insecure: serving plaintext on [::]" in r.getMessage() for r in caplog.records)
    creds, _, _ = server_security(build_parser().parse_args([
        "--host", "0.0.0.0", "--tls-cert", str(pki.server_cert), "--tls-key", str(pki.server_key),
    ]))
    assert creds is not None
    with pytest.raises(SecurityError, match="go together"):
        server_security(build_parser().parse_args(["--tls-cert", str(pki.server_cert)]))
    with pytest.raises(SecurityError, match="needs --tls-cert"):
        server_security(build_parser().parse_args(["--tls-client-ca", str(pki.ca)]))


def test_the_server_process_refuses_a_plaintext_public_bind(small_index: Path) -> None:
    r = subprocess.run(
        [sys.executable, "-m", "dmg_server.main", "--index", str(small_index), "--port", "0",
         "--host", "0.0.0.0"],
        cwd=REPO, capture_output=True, text=True, timeout=120,
        env={**os.environ, "PYTHONPATH": os.pathsep.join(
            [str(REPO), str(REPO / "server"), str(REPO / "clients"), str(REPO / "proto")])},
    )
    assert r.returncode == 2
    assert "refusing to serve plaintext on 0.0.0.0" in r.stderr and "--insecure" in r.stderr
    assert "listening" not in r.stderr  # refused before binding anything


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_probe_port_serves_plaintext_health_only(small_index: Path, pki, tokens) -> None:
    """``--health-port``: what Kubernetes' grpc probe (no TLS, no token) can ask, and nothing
    else; it follows the main port's health, drain included."""
    hp = _free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "dmg_server.main", "--index", str(small_index), "--port", "0",
         "--workers", "1", "--express-workers", "0", "--tls-cert", str(pki.server_cert),
         "--tls-key", str(pki.server_key), "--tokens", str(tokens[0]),
         "--health-port", str(hp), "--grace", "1"],
        cwd=REPO, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "PYTHONPATH": os.pathsep.join(
            [str(REPO), str(REPO / "server"), str(REPO / "clients"), str(REPO / "proto")])},
    )
    try:
        assert proc.stderr is not None
        lines = []
        for line in proc.stderr:
            lines.append(line)
            if "ready:" in line:
                break
        assert any(f"health (plaintext, no token) on 127.0.0.1:{hp}" in ln for ln in lines)
        assert any("security: TLS, 1 token(s)" in ln or "security: TLS, 2 token(s)" in ln
                   for ln in lines), lines
        with grpc.insecure_channel(f"127.0.0.1:{hp}") as chan:
            stub = health_pb2_grpc.HealthStub(chan)
            for service in ("", SERVICE_NAME):
                r = stub.Check(health_pb2.HealthCheckRequest(service=service), timeout=10)
                assert r.status == health_pb2.HealthCheckResponse.SERVING
            describe = chan.unary_unary(f"/{SERVICE_NAME}/DescribeDatabase")
            with pytest.raises(grpc.RpcError) as e:
                describe(b"", timeout=10)
            assert e.value.code() == grpc.StatusCode.UNIMPLEMENTED  # no data on this port
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
