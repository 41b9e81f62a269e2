"""The C++ client (``clients/cpp``) against a real server on a loopback port.

``.ci/run`` builds it (``cmake -S clients/cpp -B clients/cpp/build``); here the build is
brought up to date when cmake and the system gRPC are present (a no-op when it is), else the
module skips saying what is missing. The server runs in-process over the conftest's small
index, as in ``tests/test_server.py``; the TLS test puts a real gRPC TLS front (throwaway
certificates, a bearer-token and client-certificate check) before it.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import json
import os
import shutil
import subprocess
import time
from collections.abc import Iterator
from concurrent import futures
from pathlib import Path
from typing import Any

import grpc
import numpy as np
import pytest

from dmg.index import Database
from dmg.io import read_bvh
from dmg.synthesis import Keyframe, SynthesisOptions
from dmg.synthesis.keys import keyframes_at, keyframes_to_json, load_keys
from dmg.v1 import dmg_pb2 as pb
from dmg.v1 import dmg_pb2_grpc as pb_grpc
from dmg_clients.client import DmgClient
from dmg_server.limits import Limits
from dmg_server.service import _running_server

REPO = Path(__file__).resolve().parents[1]
CPP = REPO / "clients" / "cpp"
BUILD = CPP / "build"
CLI = BUILD / "dmg_cpp"
TOKEN = "cpp-client-test-token"


def _build() -> Path:
    """The built CLI, brought up to date; skips when the toolchain is missing."""
    missing = [t for t in ("cmake", "protoc", "grpc_cpp_plugin", "c++") if shutil.which(t) is None]
    if missing:
        pytest.skip(f"C++ client not buildable here: {', '.join(missing)} not found "
                    "(apt-get install cmake g++ libgrpc++-dev protobuf-compiler-grpc "
                    "nlohmann-json3-dev; .ci/run does)")
    steps = [] if (BUILD / "CMakeCache.txt").is_file() else [["cmake", "-S", str(CPP), "-B",
                                                               str(BUILD)]]
    steps.append(["cmake", "--build", str(BUILD), "-j2"])
    for cmd in steps:
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=1200)
        if r.returncode != 0:
            tail = (r.stdout + r.stderr).strip().splitlines()[-15:]
            missing_pkg = [line for line in tail if "Could not find" in line or "Could NOT" in line]
            if missing_pkg and "--build" not in cmd:
                pytest.skip(f"C++ client not buildable here: {missing_pkg[0].strip()}")
            pytest.fail(f"{' '.join(cmd)} failed:\n" + "\n".join(tail))
    return CLI


@pytest.fixture(scope="module")
def cli() -> Path:
    return _build()


@pytest.fixture(scope="module")
def server(small_index: Path):  # type: ignore[no-untyped-def]
    with _running_server(small_index, workers=2, max_concurrent=3,
                         limits=Limits(max_per_peer=3)) as rs:
        yield rs


def _run(cli: Path, *args: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if k != "DMG_TOKEN"}
    return subprocess.run([str(cli), *args], capture_output=True, text=True, timeout=timeout,
                          env=env)


def _lines(out: str) -> list[dict[str, Any]]:
    return [json.loads(line) for line in out.splitlines() if line.strip()]


def _walk(db: Database) -> tuple[str, int]:
    """The longest walk clip of the index: (name, frame count)."""
    best = max((i for i, lab in enumerate(db.clip_labels) if lab.get("content") == "walk"),
               key=lambda i: db.clip_stops[i] - db.clip_starts[i])
    return db.clip_names[best], int(db.clip_stops[best] - db.clip_starts[best])


def _keys_file(db: Database, shared_data: Path, path: Path) -> Path:
    """A keys file using every feature of the format: database frames, a placement in
    degrees (not a round angle, so its conversion is tested), one in radians, an explicit pose
    read from a BVH file, and every option."""
    name, frames = _walk(db)
    step = int(db.fps)
    pose_clip = sorted((shared_data / "bandai-namco-1" / "data").glob("dataset-1_walk_*.bvh"))[0]
    [pose_key] = keyframes_at(read_bvh(pose_clip), [45])
    keys = [
        Keyframe(0.0, clip=name, frame=0),
        Keyframe(1.0, clip=name, frame=step % (frames - 1)),
        Keyframe(2.0, pose=pose_key.pose),
        Keyframe(3.0, clip=name, frame=(3 * step) % (frames - 1)),
    ]
    doc = keyframes_to_json(keys, SynthesisOptions(k=8, b=3, max_iterations=10, seed=7,
                                                   labels={"content": ["walk", "run"]},
                                                   exclude_clips=[db.clip_names[-1]]))
    doc["keyframes"][1]["placement"] = {"x_m": 0.25, "z_m": 1.3, "heading_deg": 37.3}
    doc["keyframes"][3]["placement"] = {"x_m": -0.4, "z_m": 3.1, "heading_rad": 0.41}
    path.write_text(json.dumps(doc))
    return path


def _python_frames(port: int, keys_path: Path) -> tuple[np.ndarray, np.ndarray, list[bool]]:
    keys, options = load_keys(keys_path)
    with DmgClient(f"127.0.0.1:{port}") as c:
        res = c.synthesize_motion(keys, options)
    return (np.asarray(res.motion.local_rotations, np.float32),
            np.asarray(res.motion.root_positions, np.float32),
            [p.connected for p in res.pairs])


def _cpp_frames(path: Path, lines: list[dict[str, Any]]) -> tuple[np.ndarray, np.ndarray]:
    header = lines[0]
    f, j = lines[-1]["frame_count"], header["joints"]
    raw = np.fromfile(path, dtype="<f4")
    assert raw.size == f * j * 4 + f * 3, (raw.size, f, j)
    return raw[: f * j * 4].reshape(f, j, 4), raw[f * j * 4:].reshape(f, 3)


def test_frame_buffer_self_check(cli: Path) -> None:
    """Sampling (exact at frame times, slerp between), out-of-order pairs, a reader thread
    sampling while the writer appends (``src/buffer_check.cc``)."""
    r = subprocess.run([str(BUILD / "dmg_cpp_buffer_check")], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("ok"), r.stdout


def test_cpp_frames_equal_python_clients(cli, server, db, shared_data, tmp_path) -> None:  # type: ignore[no-untyped-def]
    keys = _keys_file(db, shared_data, tmp_path / "keys.json")
    frames_out = tmp_path / "frames.f32"
    r = _run(cli, "--server", f"127.0.0.1:{server.port}", "--keys", str(keys),
             "--frames-out", str(frames_out))
    assert r.returncode == 0, r.stderr
    assert r.stderr == ""
    lines = _lines(r.stdout)
    assert [x["type"] for x in lines] == ["header", "pair", "pair", "pair", "summary"]
    header, pairs, summary = lines[0], lines[1:-1], lines[-1]
    assert header["pair_count"] == 3 and header["keyframe_count"] == 4
    assert header["fps"] == db.fps and header["joints"] == db.skeleton.num_joints
    assert [p["pair_index"] for p in pairs] == [0, 1, 2]
    # Pairs tile the timeline; the buffer holds each pair's frames once it has arrived.
    starts = np.cumsum([0] + [p["frame_count"] for p in pairs])
    assert [p["start_frame"] for p in pairs] == starts[:-1].tolist()
    assert [p["frames_available"] for p in pairs] == starts[1:].tolist()
    assert summary["frame_count"] == starts[-1] == round(3.0 * db.fps) + 1
    assert all(p["compute_time_s"] > 0 for p in pairs)

    lrot, rpos = _cpp_frames(frames_out, lines)
    py_lrot, py_rpos, py_connected = _python_frames(server.port, keys)
    assert lrot.shape == py_lrot.shape and rpos.shape == py_rpos.shape
    # The same request gives the same frames, bit for bit (max difference 0).
    assert np.array_equal(lrot, py_lrot) and np.array_equal(rpos, py_rpos)
    assert [p["connected"] for p in pairs] == py_connected
    assert summary["connected_pair_count"] == sum(py_connected)


def test_cancel_stops_the_server_work(cli, server, db, tmp_path) -> None:  # type: ignore[no-untyped-def]
    name, frames = _walk(db)
    step = int(db.fps)
    keys = [Keyframe(float(i), clip=name, frame=(i * step) % (frames - 1)) for i in range(40)]
    path = tmp_path / "long.json"
    path.write_text(json.dumps(keyframes_to_json(keys)))
    before = len(server.pool.stats()["stop_latencies_s"])
    t0 = time.monotonic()
    r = _run(cli, "--server", f"127.0.0.1:{server.port}", "--keys", str(path),
             "--cancel-after-pairs", "1")
    took = time.monotonic() - t0
    assert r.returncode == 1
    assert [x["type"] for x in _lines(r.stdout)] == ["header", "pair"]
    assert len(r.stderr.strip().splitlines()) == 1 and ": CANCELLED:" in r.stderr, r.stderr
    assert took < 60, f"39 pairs would not be cut short: {took:.1f} s"
    deadline = time.monotonic() + 5
    while len(server.pool.stats()["stop_latencies_s"]) == before and time.monotonic() < deadline:
        time.sleep(0.02)
    assert len(server.pool.stats()["stop_latencies_s"]) > before, "the server never stopped"
    while server.pool.stats()["busy"] and time.monotonic() < deadline:
        time.sleep(0.02)
    assert server.pool.stats()["busy"] == 0


BAD_KEYS = [
    ({"keyframes": [{"time_s": 0, "clip": "a", "frame": 0}], "options": {"max_iteration": 3}},
     "options.max_iteration: unknown key 'max_iteration' (did you mean 'max_iterations'?)"),
    ({"keyframes": [{"time_s": 0, "clip": "a", "frame": 0.5}]},
     "keyframes[0].frame: give 'clip' and 'frame' (integer), or 'pose'"),
    ({"keyframes": [{"time_s": 0, "clip": "a", "frame": 0,
                     "placement": {"x_m": 1, "z_m": "2"}}]},
     "keyframes[0].placement.z_m: missing or not a number"),
    ({"keyframes": [{"time_s": 0, "pose": {"root_position_m": [0, 1, 0],
                                           "local_rotations_wxyz": [[1, 0, 0, 0], [1, 0]]}}]},
     "keyframes[0].pose.local_rotations_wxyz[1]: must be [w, x, y, z]"),
    ({"keyframes": [{"time_s": 0, "clip": "a", "frame": 0}], "options": {"k": "8"}},
     "options.k: must be an integer"),
]


@pytest.mark.parametrize("doc,message", BAD_KEYS)
def test_bad_keys_file_names_the_field(cli, tmp_path, doc, message) -> None:  # type: ignore[no-untyped-def]
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(doc))
    r = _run(cli, "--server", "127.0.0.1:1", "--keys", str(path))
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr.count("\n") == 1 and message in r.stderr, r.stderr
    # The Python reader of the same format names the same field.
    with pytest.raises(Exception) as e:
        load_keys(path)
    assert message.split(":")[0] in str(e.value)


def test_server_errors_are_one_line_with_the_status(cli, server, db, tmp_path) -> None:  # type: ignore[no-untyped-def]
    name, _ = _walk(db)
    path = tmp_path / "keys.json"
    path.write_text(json.dumps({"keyframes": [{"time_s": 0, "clip": "no_such_clip", "frame": 0},
                                              {"time_s": 1, "clip": name, "frame": 10}]}))
    r = _run(cli, "--server", f"127.0.0.1:{server.port}", "--keys", str(path))
    assert r.returncode == 1 and r.stdout == ""
    assert r.stderr.count("\n") == 1
    assert ": NOT_FOUND: keyframes[0].clip" in r.stderr, r.stderr
    # Nothing listens on port 1: UNAVAILABLE, one line.
    r = _run(cli, "--server", "127.0.0.1:1", "--keys", str(path), "--timeout-s", "5")
    assert r.returncode == 1 and r.stderr.count("\n") == 1 and ": UNAVAILABLE: " in r.stderr
    r = _run(cli, "--server", "127.0.0.1:1", "--keys", str(tmp_path / "missing.json"))
    assert r.returncode == 2 and "keys: cannot read" in r.stderr


# --------------------------------------------------------------------------------------------
# TLS, mTLS and the bearer token, against a real gRPC TLS front of the server


def _pki(folder: Path) -> dict[str, Path]:
    """A CA, a server certificate for 127.0.0.1/localhost and a client certificate (PEM)."""
    x509 = pytest.importorskip("cryptography.x509")
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    now = dt.datetime.now(dt.UTC)

    def name(cn: str) -> Any:
        return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])

    def cert(cn: str, key: Any, issuer: Any, issuer_key: Any, ca: bool, usage: Any = None,
             sans: Any = None) -> Any:
        b = (x509.CertificateBuilder().subject_name(name(cn)).issuer_name(issuer)
             .public_key(key.public_key()).serial_number(x509.random_serial_number())
             .not_valid_before(now - dt.timedelta(minutes=5))
             .not_valid_after(now + dt.timedelta(hours=2))
             .add_extension(x509.BasicConstraints(ca=ca, path_length=None), critical=True))
        if usage is not None:
            b = b.add_extension(x509.ExtendedKeyUsage([usage]), critical=False)
        if sans is not None:
            b = b.add_extension(x509.SubjectAlternativeName(sans), critical=False)
        return b.sign(issuer_key, hashes.SHA256())

    out: dict[str, Path] = {}

    def write(stem: str, key: Any, crt: Any) -> None:
        out[f"{stem}_key"] = folder / f"{stem}.key"
        out[f"{stem}_key"].write_bytes(key.private_bytes(
            serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
            serialization.NoEncryption()))
        out[stem] = folder / f"{stem}.pem"
        out[stem].write_bytes(crt.public_bytes(serialization.Encoding.PEM))

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca = cert("dmg test CA", ca_key, name("dmg test CA"), ca_key, True)
    write("ca", ca_key, ca)
    for stem, usage, sans in (
        ("server", ExtendedKeyUsageOID.SERVER_AUTH,
         [x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]),
        ("client", ExtendedKeyUsageOID.CLIENT_AUTH, None),
    ):
        key = ec.generate_private_key(ec.SECP256R1())
        write(stem, key, cert(f"dmg test {stem}", key, ca.subject, ca_key, False, usage, sans))
    return out


class _Front(pb_grpc.DmgServiceServicer):
    """Checks the bearer token, then relays the call to the real server."""

    def __init__(self, target: str) -> None:
        self.channel = grpc.insecure_channel(target)
        self.stub = pb_grpc.DmgServiceStub(self.channel)
        self.tokens: list[str] = []

    def Synthesize(  # noqa: N802 (the gRPC method name)
        self, request: pb.SynthesizeRequest, context: grpc.ServicerContext
    ) -> Iterator[pb.SynthesizeResponse]:
        auth = dict(context.invocation_metadata()).get("authorization", "")
        self.tokens.append(str(auth))
        if auth != f"Bearer {TOKEN}":
            context.abort(grpc.StatusCode.UNAUTHENTICATED, "missing or unknown token")
        call = self.stub.Synthesize(request)
        context.add_callback(call.cancel)
        yield from call


@pytest.fixture(scope="module")
def tls_front(server, tmp_path_factory):  # type: ignore[no-untyped-def]
    """``(port, pki, front)``: TLS requiring a client certificate the CA signed (mTLS)."""
    pki = _pki(tmp_path_factory.mktemp("pki"))
    front = _Front(f"127.0.0.1:{server.port}")
    srv = grpc.server(futures.ThreadPoolExecutor(max_workers=4))
    pb_grpc.add_DmgServiceServicer_to_server(front, srv)
    creds = grpc.ssl_server_credentials(
        [(pki["server_key"].read_bytes(), pki["server"].read_bytes())],
        root_certificates=pki["ca"].read_bytes(), require_client_auth=True)
    port = srv.add_secure_port("127.0.0.1:0", creds)
    srv.start()
    try:
        yield port, pki, front
    finally:
        srv.stop(0)
        front.channel.close()


def test_tls_client_certificate_and_token(cli, server, db, tls_front, tmp_path) -> None:  # type: ignore[no-untyped-def]
    port, pki, front = tls_front
    name, _ = _walk(db)
    keys = tmp_path / "keys.json"
    keys.write_text(json.dumps({"keyframes": [{"time_s": 0, "clip": name, "frame": 0},
                                              {"time_s": 1, "clip": name, "frame": 30}]}))
    token_file = tmp_path / "token"
    token_file.write_text(f"{TOKEN}\n")
    tls = ["--tls-ca", str(pki["ca"]), "--client-cert", str(pki["client"]),
           "--client-key", str(pki["client_key"])]
    base = ["--server", f"127.0.0.1:{port}", "--keys", str(keys), "--timeout-s", "60"]
    direct = tmp_path / "direct.f32"
    via_tls = tmp_path / "tls.f32"
    r = _run(cli, "--server", f"127.0.0.1:{server.port}", "--keys", str(keys),
             "--frames-out", str(direct))
    assert r.returncode == 0, r.stderr
    r = _run(cli, *base, *tls, "--token-file", str(token_file), "--frames-out", str(via_tls))
    assert r.returncode == 0, r.stderr
    assert front.tokens[-1] == f"Bearer {TOKEN}"
    assert direct.read_bytes() == via_tls.read_bytes()
    # The token from $DMG_TOKEN when no file is given.
    env_run = subprocess.run([str(cli), *base, *tls], capture_output=True, text=True, timeout=120,
                             env={"DMG_TOKEN": TOKEN, "PATH": "/usr/bin:/bin"})
    assert env_run.returncode == 0, env_run.stderr
    # No token: the front refuses; no client certificate: the handshake fails.
    r = _run(cli, *base, *tls)
    assert r.returncode == 1 and ": UNAUTHENTICATED: missing or unknown token" in r.stderr
    r = _run(cli, *base, "--tls-ca", str(pki["ca"]), "--token-file", str(token_file))
    assert r.returncode == 1 and ": UNAVAILABLE: " in r.stderr, r.stderr
    # Plaintext to a TLS port fails too; a CA file that is not there is named.
    r = _run(cli, *base, "--token-file", str(token_file))
    assert r.returncode == 1 and r.stderr.count("\n") == 1
    r = _run(cli, *base, "--tls-ca", str(tmp_path / "nope.pem"))
    assert r.returncode == 2 and "cannot read the CA file" in r.stderr
