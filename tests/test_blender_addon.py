"""The Blender add-on (``clients/blender``) against a live ``dmg-server`` on loopback.

Blender (``bpy`` as a module) runs the add-on in a subprocess (``tests/blender_addon_check.py``)
so its global state stays out of this process; the server runs here (real worker processes)
so the tests can watch its work. One Blender session imports a Bandai BVH with Blender's own
importer, keeps every 60th frame as keys, in-betweens with ``bpy.ops.dmg.inbetween``, moves
one key and re-runs, cancels a long call, and provokes the errors a user meets. The tests
compare what Blender's action holds with what the Python client receives for the same
request.
"""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
import time
from concurrent import futures
from pathlib import Path
from types import ModuleType

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health, health_pb2, health_pb2_grpc

from dmg.v1 import dmg_pb2 as pb
from dmg.v1 import dmg_pb2_grpc as pb_grpc
from dmg_clients.client import DmgClient, PairEvent, StreamHeader
from dmg_server.service import _running_server

pytestmark = pytest.mark.blender

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
CLIP = "bandai-namco-1/data/dataset-1_walk_normal_001.bvh"
EVERY, KEYS = 60, 4  # keys every 2 s: 3 pairs, 180 frames
TOKEN = "s3cret-token"


def _build_module() -> ModuleType:
    spec = importlib.util.spec_from_file_location("dmg_blender_build",
                                                  REPO / "clients" / "blender" / "build.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def blender_python() -> str:
    r = subprocess.run([sys.executable, "-c", "import bpy"], capture_output=True, text=True,
                       timeout=120)
    if r.returncode != 0:
        pytest.skip("bpy (Blender as a Python module) is not importable: "
                    + (r.stderr.strip().splitlines() or ["?"])[-1])
    return sys.executable


@pytest.fixture(scope="module")
def server(small_index: Path):
    with _running_server(small_index, workers=2) as rs:
        yield rs


def _idle(server) -> bool:  # type: ignore[no-untyped-def]
    return bool(server.pool.stats()["busy"] == 0)


def _run_session(py: str, server, bvh: Path, out: Path, steps: list[str],  # type: ignore[no-untyped-def]
                 **extra: str) -> dict:
    _build_module().stage(out / "addon")
    cfg = {"addon_parent": str(out / "addon"), "bvh": str(bvh), "every": EVERY,
           "keys": KEYS, "server": f"127.0.0.1:{server.port}", "out_dir": str(out),
           "steps": steps, **extra}
    (out / "cfg.json").write_text(json.dumps(cfg))
    stops_before = len(server.pool.stats()["stop_latencies_s"])
    r = subprocess.run([py, str(HERE / "blender_addon_check.py"),
                        str(out / "cfg.json"), str(out / "report.json")],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, f"Blender failed:\n{r.stdout[-2000:]}\n{r.stderr[-4000:]}"
    deadline = time.monotonic() + 3.0
    while len(server.pool.stats()["stop_latencies_s"]) <= stops_before and \
            time.monotonic() < deadline:
        time.sleep(0.02)
    return {"report": json.loads((out / "report.json").read_text()), "dir": out,
            "stops_before": stops_before,
            "stops_after": len(server.pool.stats()["stop_latencies_s"]),
            "stderr": r.stderr}


def _self_signed(folder: Path) -> tuple[bytes, bytes, Path]:
    """A throwaway certificate for ``localhost``: (key PEM, cert PEM, cert path)."""
    import datetime

    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "localhost")])
    now = datetime.datetime.now(datetime.UTC)
    cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name)
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5))
            .not_valid_after(now + datetime.timedelta(hours=1))
            .add_extension(x509.SubjectAlternativeName([x509.DNSName("localhost")]), False)
            .add_extension(x509.BasicConstraints(ca=True, path_length=None), True)
            .sign(key, hashes.SHA256()))
    key_pem = key.private_bytes(serialization.Encoding.PEM,
                                serialization.PrivateFormat.PKCS8,
                                serialization.NoEncryption())
    cert_pem = cert.public_bytes(serialization.Encoding.PEM)
    path = folder / "ca.pem"
    path.write_bytes(cert_pem)
    return key_pem, cert_pem, path


@pytest.fixture(scope="module")
def tls_front(server, tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    """A TLS front for the add-on's CA-file and token settings: real gRPC TLS with a throwaway
    certificate, a bearer-token check, health open like the server's, DescribeDatabase
    forwarded to the live server. Yields ``(target, CA file)``, or None without the
    ``cryptography`` package (the TLS test then skips, the others run)."""
    if importlib.util.find_spec("cryptography") is None:
        yield None
        return
    key_pem, cert_pem, ca = _self_signed(tmp_path_factory.mktemp("tls"))
    upstream = grpc.insecure_channel(f"127.0.0.1:{server.port}")

    class Describe(pb_grpc.DmgServiceServicer):
        def DescribeDatabase(self, request, context):  # type: ignore[no-untyped-def]
            if ("authorization", f"Bearer {TOKEN}") not in context.invocation_metadata():
                context.abort(grpc.StatusCode.UNAUTHENTICATED, "missing or unknown token")
            return pb_grpc.DmgServiceStub(upstream).DescribeDatabase(request, timeout=10)

    front = grpc.server(futures.ThreadPoolExecutor(max_workers=2))
    pb_grpc.add_DmgServiceServicer_to_server(Describe(), front)
    hs = health.HealthServicer()
    hs.set("dmg.v1.DmgService", health_pb2.HealthCheckResponse.SERVING)
    health_pb2_grpc.add_HealthServicer_to_server(hs, front)
    port = front.add_secure_port("127.0.0.1:0",
                                 grpc.ssl_server_credentials([(key_pem, cert_pem)]))
    front.start()
    try:
        yield f"localhost:{port}", ca
    finally:
        front.stop(0)
        upstream.close()


@pytest.fixture(scope="module")
def session(blender_python: str, server, tls_front, shared_data: Path,  # type: ignore[no-untyped-def]
            tmp_path_factory: pytest.TempPathFactory) -> dict:
    """One Blender session through every step; returns its report, the output folder and
    the server's stop count before and after."""
    steps = ["inbetween", "move_key", "panel", "cancel", "errors", "rig", "euler"]
    tls = {}
    if tls_front is not None:
        steps.append("tls")
        tls = {"tls_server": tls_front[0], "ca_file": str(tls_front[1]), "token": TOKEN}
    return _run_session(blender_python, server, shared_data / CLIP,
                        tmp_path_factory.mktemp("addon"), steps, **tls)


def _stream(server, request_path: Path) -> tuple[np.ndarray, np.ndarray, list[PairEvent]]:  # type: ignore[no-untyped-def]
    """What the Python client receives for the add-on's request: all frames, in order."""
    req = pb.SynthesizeRequest.FromString(request_path.read_bytes())
    with DmgClient(f"127.0.0.1:{server.port}", timeout=120) as c:
        events = list(c.synthesize_request(req))
    assert isinstance(events[0], StreamHeader)
    pairs = sorted((e for e in events if isinstance(e, PairEvent)), key=lambda p: p.pair_index)
    lrot = np.concatenate([p.local_rotations for p in pairs]).astype(np.float64)
    pos = np.concatenate([p.root_positions for p in pairs]).astype(np.float64)
    return lrot, pos, pairs


def _rotation_error(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per-frame max component difference of quaternions, q and -q being the same."""
    same = np.abs(a - b).max(axis=-1)
    flipped = np.abs(a + b).max(axis=-1)
    return np.minimum(same, flipped).max(axis=-1)


def test_bvh_armature_inbetween_fills_every_frame_like_the_stream(session, server) -> None:  # type: ignore[no-untyped-def]
    rep, out = session["report"], session["dir"]
    run = rep["steps"]["run1"]
    assert run["result"] == ["FINISHED"], run
    assert rep["rig"]["root"] == 1 and rep["rig"]["joints"][1] == "Hips"
    keys = run["keys"]
    assert len(keys) == KEYS and np.allclose(np.diff(keys), EVERY)
    # Every frame strictly between keys carries a GENERATED key on each written channel:
    # 22 bones x 3 Euler angles (the importer's ZXY) + the root's 3 location channels.
    between = int(keys[-1] - keys[0] + 1) - KEYS
    assert run["generated_keys"] == between * (22 * 3 + 3)
    got = np.load(out / "run1.npz")
    lrot, pos, pairs = _stream(server, out / "run1.request.bin")
    assert len(pairs) == KEYS - 1
    assert lrot.shape == got["lrot"].shape, "the action does not span the streamed frames"
    assert _rotation_error(got["lrot"], lrot).max() < 1e-5
    assert np.abs(got["pos"] - pos).max() < 1e-5
    # The motion moves (guards against comparing two rest poses).
    assert np.abs(pos[-1] - pos[0]).max() > 0.5


def test_animator_keys_stay_bit_exact_with_their_type(session) -> None:  # type: ignore[no-untyped-def]
    rep = session["report"]
    assert rep["keys_unchanged"], "the first in-between changed an animator key"
    assert rep["keys_unchanged_after_move"], "the re-run changed an animator key"
    kinds = {row[1] for rows in rep["after"].values() for row in rows}
    assert kinds == {"KEYFRAME", "BREAKDOWN"}


def test_rerun_after_moving_one_key_rewrites_only_its_two_pairs(session, server) -> None:  # type: ignore[no-untyped-def]
    rep, out = session["report"], session["dir"]
    run2 = rep["steps"]["run2"]
    assert run2["written"] == [1, 2], run2  # key 2 is the end of pair 1, start of pair 2
    first, second = np.load(out / "run1.npz"), np.load(out / "run2.npz")
    span0 = int(rep["steps"]["run1"]["keys"][1] - rep["steps"]["run1"]["keys"][0])
    assert np.array_equal(first["lrot"][:span0], second["lrot"][:span0])  # pair 0 untouched
    assert not np.allclose(first["pos"][span0:], second["pos"][span0:])
    lrot, pos, _ = _stream(server, out / "run2.request.bin")
    assert _rotation_error(second["lrot"], lrot).max() < 1e-5
    assert np.abs(second["pos"] - pos).max() < 1e-5


def test_cancel_stops_the_servers_work(session, server) -> None:  # type: ignore[no-untyped-def]
    c = session["report"]["steps"]["cancel"]
    assert c["cancelled"] and not c["error"], c
    assert 1 <= c["received"] < c["pairs"]
    assert session["stops_after"] > session["stops_before"], "the server's job never stopped"
    deadline = time.monotonic() + 2.0
    while not _idle(server) and time.monotonic() < deadline:
        time.sleep(0.02)
    assert _idle(server)


def test_panel_health_labels_and_pair_report(session, small_index: Path) -> None:  # type: ignore[no-untyped-def]
    p = session["report"]["steps"]["panel"]
    assert p["health"] == "SERVING" and p["health_down"] == "UNREACHABLE"
    assert p["refresh"] == ["FINISHED"]
    assert ["content", "walk"] in p["labels"] and ["content", "run"] in p["labels"]
    assert p["settings_labels"] == {"content": ["walk"]}
    assert p["request_labels"] == {"content": ["walk"]}
    assert p["request_fps"] == pytest.approx(session["report"]["scene_fps"])
    rows = p["pair_rows"]  # the re-run's report: pair 0 unchanged, pairs 1-2 rewritten
    assert len(rows) == KEYS - 1 and "unchanged" in rows[0][0] and "warp" in rows[1][0]


def test_tls_and_bearer_token(session) -> None:  # type: ignore[no-untyped-def]
    """The preferences' CA file and token, against :func:`tls_front`."""
    if "tls" not in session["report"]["steps"]:
        pytest.skip("the cryptography package (throwaway certificates) is not installed")
    t = session["report"]["steps"]["tls"]
    assert t["health"] == "SERVING"
    assert t["describe"].startswith("clips=") and t["describe"] != "clips=0"
    assert t["describe_no_token"].startswith("UNAUTHENTICATED"), t
    assert "unreachable" in t["describe_plaintext"] or "UNAVAILABLE" in t["describe_plaintext"]
    assert "CA file /nonexistent.pem" in t["missing_ca"]


def test_euler_conversion_equals_mathutils(session) -> None:  # type: ignore[no-untyped-def]
    """The vectorized port of Blender's quaternion -> compatible Euler conversion gives what
    ``mathutils`` gives frame by frame (float32 there: up to ~2e-5 rad near gimbal lock), and
    converts back to the same rotations."""
    e = session["report"]["steps"]["euler"]
    for order in ("XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX"):
        assert e[order] < 1e-4, (order, e[order])
        # Near gimbal lock mathutils' float32 is ill-conditioned; a wrong branch or turn
        # would be off by radians.
        assert e[f"{order}_gimbal"] < 5e-3, (order, e[f"{order}_gimbal"])
        assert e[f"{order}_back"] < 1e-12, (order, e[f"{order}_back"])


def test_errors_are_one_line_reports(session) -> None:  # type: ignore[no-untyped-def]
    e = session["report"]["steps"]["errors"]
    assert "unreachable" in e["server_down"]
    assert "at least 2" in e["one_key"]
    assert "INVALID_ARGUMENT" in e["unmapped_joint"] and "pose_skeleton" in e["unmapped_joint"]
    for msg in e.values():
        assert "Traceback" not in msg and msg.count("\n") <= 1
    assert "Traceback" not in session["stderr"]


def test_rigify_named_armature_at_24_fps(session, server) -> None:  # type: ignore[no-untyped-def]
    """Any rig (#15): Blender metarig bone names (thigh.L, spine.006, ...) and a 24 fps scene;
    the frames come back at 24 fps on the armature's own joints."""
    rig, out = session["report"]["steps"]["rig"], session["dir"]
    assert rig["result"] == ["FINISHED"], rig
    assert rig["keys_unchanged"] and rig["scene_fps"] == 24.0
    assert "thigh.L" in rig["joints"] and "Hips" not in rig["joints"]
    between = int(rig["keys"][-1] - rig["keys"][0] + 1) - len(rig["keys"])
    assert rig["generated_keys"] == between * (22 * 3 + 3)
    got = np.load(out / "rig.npz")
    lrot, pos, pairs = _stream(server, out / "rig.request.bin")
    assert lrot.shape == got["lrot"].shape
    assert _rotation_error(got["lrot"], lrot).max() < 1e-5
    assert np.abs(got["pos"] - pos).max() < 1e-5


@pytest.mark.slow
def test_rigify_metarig(blender_python: str, server, shared_data: Path,  # type: ignore[no-untyped-def]
                        tmp_path: Path) -> None:
    """Rigify's human metarig (159 bones, its own rest pose and rolls), keyed by hand."""
    s = _run_session(blender_python, server, shared_data / CLIP, tmp_path, ["metarig"])
    m = s["report"]["steps"]["metarig"]
    assert m["result"] == ["FINISHED"] and m["keys_unchanged"], m
    assert m["joints"] == 159 and m["root"] == "spine"
    between = int(m["keys"][-1] - m["keys"][0] + 1) - len(m["keys"])
    # Every frame between keys on every channel (each bone in its rotation mode), and the key
    # poses on the channels the animator never keyed (the curves the add-on adds).
    keys = len(m["keys"])
    assert m["generated_keys"] == between * m["channels"] + keys * (m["channels"]
                                                                    - m["keyed_curves"])
    assert len(m["modes"]) > 1, m["modes"]  # quaternion and Euler bones
    got = np.load(tmp_path / "metarig.npz")
    lrot, pos, _ = _stream(server, tmp_path / "metarig.request.bin")
    assert _rotation_error(got["lrot"], lrot).max() < 1e-5
    assert np.abs(got["pos"] - pos).max() < 1e-5


@pytest.mark.slow
def test_zip_builds_installs_and_enables(blender_python: str, tmp_path: Path) -> None:
    build = _build_module()
    try:
        zip_path = build.build(tmp_path / "dist", ["linux-x64"], work=tmp_path / "work")
    except subprocess.CalledProcessError as e:
        pytest.fail(f"build failed (wheels need the package index): {e}")
    tool = build.blender_ext_command()
    r = subprocess.run([*tool, "validate", str(zip_path)], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    user = tmp_path / "user"
    script = (
        "import bpy, sys, json\n"
        "r = bpy.ops.extensions.package_install_files(filepath=sys.argv[1], "
        "repo='user_default', enable_on_install=True)\n"
        "mods = [a.module for a in bpy.context.preferences.addons]\n"
        "json.dump({'result': sorted(r), 'addons': mods, "
        "'op': hasattr(bpy.ops.dmg, 'inbetween')}, open(sys.argv[2], 'w'))\n"
    )
    out = tmp_path / "install.json"
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(user))
    r = subprocess.run([blender_python, "-c", script, str(zip_path), str(out)], env=env,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    rep = json.loads(out.read_text())
    assert rep["result"] == ["FINISHED"] and rep["op"]
    assert "bl_ext.user_default.dmg_inbetween" in rep["addons"]
    site = user / "extensions" / ".local" / "lib" / "python3.11" / "site-packages"
    assert (site / "grpc").is_dir() and (site / "google" / "protobuf").is_dir()
    assert (site / "grpc_health").is_dir()
