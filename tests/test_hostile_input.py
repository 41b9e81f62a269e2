"""Regression tests for issue 13 (hostile input and faults), the input side and the search:
each reproduces one defect as it was reported and checks the clean error or bound."""

from __future__ import annotations

import os
import pickle
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from dmg.index import Database, DatabaseError
from dmg.index.fileformat import INDEX_VERSION, read_index, write_index
from dmg.io.asfamc import parse_asf, read_amc
from dmg.io.atomic import atomic_write
from dmg.io.bvh import read_bvh
from dmg.io.errors import MotionFormatError
from dmg.synthesis import synthesize
from dmg.synthesis.request import (
    ExplicitPose,
    Keyframe,
    RequestError,
    SynthesisOptions,
    validate,
)
from dmg.synthesis.search import SearchParams

CLIPS = ["dataset-1_walk_normal_001", "dataset-1_walk_normal_002", "dataset-1_run_normal_001",
         "dataset-1_walk_angry_001", "dataset-1_walk_happy_001", "dataset-1_walk_proud_001",
         "dataset-1_walk_tired_001"]


@pytest.fixture(scope="module")
def bandai1(shared_data: Path) -> Path:
    d = shared_data / "bandai-namco-1" / "data"
    if not all((d / f"{c}.bvh").is_file() for c in CLIPS):
        pytest.skip("dataset-1 clips missing")
    return d


@pytest.fixture(scope="module")
def cmu(shared_data: Path) -> Path:
    d = shared_data / "cmu-asfamc" / "02"
    if not (d / "02.asf").is_file():
        pytest.skip("CMU subject 02 missing")
    return d


@pytest.fixture(scope="module")
def small_db(bandai1: Path) -> Database:
    return Database.build([bandai1 / f"{c}.bvh" for c in CLIPS], progress=False, workers=1)


def _bvh_text(bandai1: Path) -> str:
    return (bandai1 / f"{CLIPS[0]}.bvh").read_text()


# ---- defect 3: one bad file in a folder build ----------------------------------------------


def test_motion_format_error_pickles() -> None:
    e = pickle.loads(pickle.dumps(MotionFormatError("a.bvh", 3, "bad")))
    assert (e.path, e.line, e.problem, str(e)) == ("a.bvh", 3, "bad", "a.bvh:3: bad")


def test_folder_build_skips_the_bad_file_and_names_it(bandai1: Path, tmp_path: Path) -> None:
    for c in CLIPS:
        shutil.copy(bandai1 / f"{c}.bvh", tmp_path)
    (tmp_path / "broken.bvh").write_text("HIERARCHY\n")
    db = Database.build([tmp_path], progress=False, workers=2)  # a process pool
    assert db.num_clips == 7
    assert [Path(s.source).name for s in db.skipped] == ["broken.bvh"]
    assert "broken.bvh" in db.skipped[0].problem and "MOTION" in db.skipped[0].problem
    assert db.meta["skipped_sources"][0]["source"].endswith("broken.bvh")


def test_build_fails_naming_the_files_when_none_is_usable(tmp_path: Path) -> None:
    (tmp_path / "a.bvh").write_text("HIERARCHY\n")
    (tmp_path / "b.bvh").write_text("nonsense\nMOTION\n")
    with pytest.raises(DatabaseError, match="no usable motion file") as ei:
        Database.build([tmp_path], progress=False, workers=2)
    assert "a.bvh" in str(ei.value) and "b.bvh" in str(ei.value)


def test_joints_without_roles_are_a_clean_error(bandai1: Path, tmp_path: Path) -> None:
    text = _bvh_text(bandai1)
    names = sorted({ln.split()[1] for ln in text.splitlines()
                    if ln.strip().startswith(("ROOT", "JOINT"))}, key=len, reverse=True)
    for i, n in enumerate(names):
        text = text.replace(f" {n}\n", f" j{i:03d}\n")
    (tmp_path / "anon.bvh").write_text(text)
    with pytest.raises(DatabaseError, match="joint roles"):
        Database.build([tmp_path], progress=False, workers=1)


# ---- defect 4: negative seed ------------------------------------------------------------------


@pytest.mark.parametrize("seed", [-1, 2**63, 1.5])
def test_seed_out_of_range_names_options_seed(small_db: Database, seed: object) -> None:
    keys = [Keyframe(0.0, clip=CLIPS[0], frame=0), Keyframe(1.0, clip=CLIPS[0], frame=30)]
    with pytest.raises(RequestError) as ei:
        validate(small_db, keys, SynthesisOptions(seed=seed))  # type: ignore[arg-type]
    assert ei.value.field == "options.seed"


def test_seed_minus_one_over_the_wire_is_invalid_argument(small_db: Database) -> None:
    grpc = pytest.importorskip("grpc")
    from dmg import wire  # noqa: PLC0415 - the wire needs grpc, skipped without it
    from dmg.v1 import dmg_pb2 as pb  # noqa: PLC0415

    req = pb.SynthesizeRequest(
        keyframes=[wire.keyframe_to_proto(Keyframe(0.0, clip=CLIPS[0], frame=0)),
                   wire.keyframe_to_proto(Keyframe(1.0, clip=CLIPS[0], frame=30))],
        options=pb.SynthesisOptions(seed=-1),
    )
    with pytest.raises(wire.RequestProblem) as ei:
        wire.parse_request(small_db, req)
    assert ei.value.code == grpc.StatusCode.INVALID_ARGUMENT
    assert ei.value.field == "options.seed"


# ---- defect 5: non-finite and degenerate numbers ----------------------------------------------


def _pose_keys(db: Database, root: list[float]) -> list[Keyframe]:
    lrot = np.asarray(db.local_rotations[0], np.float64)
    return [Keyframe(0.0, pose=ExplicitPose(np.array(root), lrot)),
            Keyframe(1.0, clip=CLIPS[0], frame=30)]


def test_root_position_beyond_10_km_is_refused(small_db: Database) -> None:
    with pytest.raises(RequestError, match="10 km") as ei:
        validate(small_db, _pose_keys(small_db, [1e300, 0, 0]), SynthesisOptions())
    assert ei.value.field == "keyframes[0].pose.root_position_m"


@pytest.mark.parametrize(("scale", "words"), [(1e300, "10 km"), (0.0, "leg")])
def test_pose_skeleton_offsets_are_bounded(small_db: Database, scale: float, words: str) -> None:
    skel = small_db.skeleton.with_offsets(small_db.skeleton.offsets * scale)
    keys = _pose_keys(small_db, [0, 0.9, 0])
    with pytest.raises(RequestError, match=words) as ei:
        list(synthesize(small_db, keys, SynthesisOptions(), skeleton=skel))
    assert ei.value.field == "skeleton"


def _with_frame_time(text: str, t: str) -> str:
    lines = text.splitlines(keepends=True)
    i = next(k for k, ln in enumerate(lines) if ln.startswith("Frame Time"))
    lines[i] = f"Frame Time: {t}\n"
    return "".join(lines)


@pytest.mark.parametrize("t", ["5e-324", "1e-300", "0.0000001", "1e6"])
def test_bvh_frame_time_out_of_range(bandai1: Path, tmp_path: Path, t: str) -> None:
    p = tmp_path / "x.bvh"
    p.write_text(_with_frame_time(_bvh_text(bandai1), t))
    with pytest.raises(MotionFormatError, match="fps") as ei:
        read_bvh(p)
    assert ei.value.line > 0


@pytest.mark.parametrize("value", ["1e308", "1e20"])
def test_bvh_huge_motion_value(bandai1: Path, tmp_path: Path, value: str) -> None:
    lines = _bvh_text(bandai1).splitlines(keepends=True)
    i = next(k for k, ln in enumerate(lines) if ln.startswith("Frame Time")) + 5
    vals = lines[i].split()
    vals[0] = value
    lines[i] = " ".join(vals) + "\n"
    p = tmp_path / "x.bvh"
    p.write_text("".join(lines))
    with pytest.raises(MotionFormatError, match="out of range") as ei:
        read_bvh(p)
    assert ei.value.line == i + 1


def test_bvh_huge_and_zero_offsets(bandai1: Path, tmp_path: Path) -> None:
    text = _bvh_text(bandai1)
    p = tmp_path / "x.bvh"
    p.write_text(text.replace("OFFSET", "OFFSET 1e300 0 0 #", 1).replace("#", "", 1))
    with pytest.raises(MotionFormatError):
        read_bvh(p)
    p.write_text("HIERARCHY\nROOT r\n{\nOFFSET 0 0 0\nCHANNELS 6 Xposition Yposition "
                 "Zposition Zrotation Xrotation Yrotation\nJOINT a\n{\nOFFSET 0 0 0\n"
                 "CHANNELS 3 Zrotation Xrotation Yrotation\nEnd Site\n{\nOFFSET 0 0 0\n}\n"
                 "}\n}\nMOTION\nFrames: 2\nFrame Time: 0.033333\n" + "0 1 0 0 0 0 0 0 0\n" * 2)
    with pytest.raises(MotionFormatError, match="zero"):
        read_bvh(p)


@pytest.mark.parametrize("line", ["  length 1e-320", "  length 1e300"])
def test_asf_units_length_out_of_range(cmu: Path, tmp_path: Path, line: str) -> None:
    text = (cmu / "02.asf").read_text()
    p = tmp_path / "x.asf"
    p.write_text(text.replace("  length 0.45", line, 1))
    with pytest.raises(MotionFormatError, match="length"):
        parse_asf(p)


def test_asf_bone_length_tiny_is_not_a_traceback(cmu: Path, tmp_path: Path) -> None:
    head, bones = (cmu / "02.asf").read_text().split(":bonedata", 1)
    text = head + ":bonedata" + re.sub(r"(\n\s+length) [0-9.]+", r"\1 1e-320", bones)
    p = tmp_path / "x.asf"
    p.write_text(text)
    with pytest.raises(MotionFormatError, match="zero"):
        parse_asf(p)


# ---- defect 6: input amplification ---------------------------------------------------------


def test_amc_of_frame_numbers_only_is_refused_cheaply(cmu: Path, tmp_path: Path) -> None:
    p = tmp_path / "x.amc"
    p.write_text(":FULLY-SPECIFIED\n:DEGREES\n" + "".join(f"{i}\n" for i in range(1, 200_001)))
    t0 = time.perf_counter()
    with pytest.raises(MotionFormatError, match="no bone data"):
        read_amc(p, cmu / "02.asf")
    assert time.perf_counter() - t0 < 5


def test_asf_long_chain_parses_in_linear_time(tmp_path: Path) -> None:
    def asf(n: int) -> Path:
        bones = "".join(
            f"begin\n id {i}\n name b{i}\n direction 0 1 0\n length 0.01\n axis 0 0 0 XYZ\n"
            f"end\n" for i in range(n)
        )
        hier = "root b0\n" + "".join(f"b{i} b{i + 1}\n" for i in range(n - 1))
        p = tmp_path / f"chain{n}.asf"
        p.write_text(":units\n  length 1\n:root\n  order TX TY TZ RX RY RZ\n  axis XYZ\n"
                     "  position 0 0 0\n  orientation 0 0 0\n:bonedata\n" + bones
                     + ":hierarchy\nbegin\n" + hier + "end\n")
        return p

    def cost(n: int) -> float:
        # Best of three: a loaded machine stretches single runs, not the best one.
        p = asf(n)
        best = float("inf")
        for _ in range(3):
            t0 = time.perf_counter()
            parse_asf(p)
            best = min(best, time.perf_counter() - t0)
        return best

    small, big = cost(2_000), cost(16_000)
    assert big < 20 * small + 0.5  # 8x the bones: linear is 8x, quadratic was 64x


def test_bvh_declaring_far_more_frames_than_its_bytes_is_refused(tmp_path: Path) -> None:
    joints = "".join(f"JOINT j{i}\n{{\nOFFSET 0 1 0\n}}\n" for i in range(400))
    p = tmp_path / "x.bvh"
    p.write_text("HIERARCHY\nROOT r\n{\nOFFSET 0 0 0\nCHANNELS 1 Xposition\n" + joints
                 + "}\nMOTION\nFrames: 200000\nFrame Time: 0.033333\n" + "0\n" * 200_000)
    with pytest.raises(MotionFormatError, match="would need"):
        read_bvh(p)


# ---- defect 7: corrupt indexes -----------------------------------------------------------------


@pytest.fixture(scope="module")
def saved(small_db: Database, tmp_path_factory: pytest.TempPathFactory) -> Path:
    p = tmp_path_factory.mktemp("idx") / "small.dmgidx"
    small_db.save(p)
    return p


def test_flipped_array_byte_fails_its_checksum(saved: Path, tmp_path: Path) -> None:
    raw = bytearray(saved.read_bytes())
    raw[len(raw) // 4] ^= 0xFF  # inside local_rotations
    bad = tmp_path / "bad.dmgidx"
    bad.write_bytes(bytes(raw))
    with pytest.raises(DatabaseError, match="checksum"):
        Database.load(bad)
    Database.load(bad, verify=False)  # the lazy choice skips array sums (invariants hold)


def test_header_edit_fails_the_header_checksum(saved: Path, tmp_path: Path) -> None:
    raw = saved.read_bytes()
    bad = tmp_path / "bad.dmgidx"
    bad.write_bytes(raw.replace(b'"fps": 30.0', b'"fps": 0.00', 1))
    with pytest.raises(DatabaseError, match="header checksum"):
        Database.load(bad)


def test_old_version_asks_for_a_rebuild(saved: Path, tmp_path: Path) -> None:
    raw = saved.read_bytes()
    bad = tmp_path / "old.dmgidx"
    bad.write_bytes(raw.replace(b'"version": %d' % INDEX_VERSION, b'"version": 2', 1))
    with pytest.raises(DatabaseError, match="rebuild"):
        Database.load(bad)


def _rewritten(saved: Path, tmp_path: Path, edit) -> Path:  # type: ignore[no-untyped-def]
    arrays, meta = read_index(saved, [], mmap=False)
    arrays = {k: np.array(v) for k, v in arrays.items()}
    edit(arrays, meta)
    out = tmp_path / "edited.dmgidx"
    write_index(out, arrays, meta)  # valid checksums: only the invariants can catch it
    return out


@pytest.mark.parametrize(
    ("edit", "words"),
    [
        (lambda a, m: a["clip_ids"].__setitem__(0, 10**6), "clip_ids"),
        (lambda a, m: m.__setitem__("fps", 0.0), "fps"),
        (lambda a, m: a["clip_stops"].__setitem__(0, 1), "tile"),
        (lambda a, m: a["features"].__setitem__((3, 2), np.nan), "NaN"),
        (lambda a, m: m["skeleton"]["parents"].__setitem__(1, 5), "parents"),
        (lambda a, m: a["skeleton_ids"].__setitem__(0, 9), "skeleton_ids"),
        (lambda a, m: m.__setitem__("clip_names", m["clip_names"][:-1]), "clip names"),
    ],
    ids=["clip-ids", "fps", "stops", "nan-feature", "parents", "skeleton-ids", "names"],
)
def test_broken_invariants_raise_database_error(saved, tmp_path, edit, words) -> None:  # type: ignore[no-untyped-def]
    bad = _rewritten(saved, tmp_path, edit)
    with pytest.raises(DatabaseError, match=words):
        Database.load(bad)


# ---- defect 9: leftovers after kill -9 ----------------------------------------------------------


def test_stale_temp_file_of_a_dead_writer_is_removed(tmp_path: Path) -> None:
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = tmp_path / f".out.txt.{dead.pid}.abc123.tmp"
    stale.write_text("half")
    live = tmp_path / f".out.txt.{os.getpid()}.zzz.tmp"
    live.write_text("mine, still being written")
    with atomic_write(tmp_path / "out.txt") as f:
        f.write("whole")
    assert not stale.exists() and live.exists()
    assert (tmp_path / "out.txt").read_text() == "whole"


_POOL_SCRIPT = """
import os, sys, time
from concurrent.futures import ProcessPoolExecutor
from dmg.index import build
if __name__ == "__main__":
    with ProcessPoolExecutor(2, mp_context=build._pool_context(),
                             initializer=build._watch_parent, initargs=(os.getpid(),)) as ex:
        print("up", flush=True)
        pids = set(ex.map(build._worker_pid, range(8)))
        print(" ".join(map(str, pids)), flush=True)
        time.sleep(60)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="Linux process checks")
def test_pool_workers_exit_when_the_builder_is_killed(tmp_path: Path) -> None:
    script = tmp_path / "pool.py"
    script.write_text(_POOL_SCRIPT)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True,
                            env=env)
    assert proc.stdout is not None
    proc.stdout.readline()
    pids = [int(x) for x in proc.stdout.readline().split()]
    assert pids
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    deadline = time.monotonic() + 5
    alive = pids
    while alive and time.monotonic() < deadline:
        time.sleep(0.1)
        alive = [p for p in pids if Path(f"/proc/{p}").exists()
                 and "zombie" not in Path(f"/proc/{p}/status").read_text().lower()]
    assert not alive, f"workers {alive} outlived the builder"


# ---- defect 2: maximum options -------------------------------------------------------------------


def _far_keys() -> list[Keyframe]:
    return [Keyframe(0.0, clip=CLIPS[0], frame=0), Keyframe(60.0, clip=CLIPS[2], frame=20)]


def test_node_cap_ends_a_maximum_options_pair_best_effort(small_db: Database) -> None:
    opts = SynthesisOptions(k=256, b=64, max_iterations=200)
    params = SearchParams(k=256, b=64, max_iterations=200, max_nodes=3000)
    (seg,) = list(synthesize(small_db, _far_keys(), opts, params=params))
    d = seg.diagnostics
    assert d.stop_reason == "node_limit" and d.best_effort
    assert d.out_tree_nodes + d.in_tree_nodes <= 3000
    assert seg.motion.num_frames == 60 * 30 + 1 and np.all(np.isfinite(seg.motion.root_positions))


def test_default_memory_budget_bounds_the_nodes() -> None:
    p = SearchParams(k=256, b=64, max_iterations=200)
    assert 2_000 < p.node_cap() < 20_000  # default requests grow < 2,000 nodes
    assert SearchParams(memory_budget_mb=6.4).node_cap() == p.node_cap() // 10


def test_cancel_inside_an_iteration_is_seen_quickly(small_db: Database) -> None:
    opts = SynthesisOptions(k=256, b=64, max_iterations=200)
    stop = threading.Event()
    seen: list[float] = []

    def cancel() -> None:
        time.sleep(0.15)
        seen.append(time.perf_counter())
        stop.set()

    threading.Thread(target=cancel, daemon=True).start()
    t0 = time.perf_counter()
    out = list(synthesize(small_db, _far_keys(), opts, stop_event=stop))
    t1 = time.perf_counter()
    if not seen:  # finished before the cancel: nothing to measure on this machine
        pytest.skip(f"search finished in {t1 - t0:.2f} s")
    assert out == []
    # Target 50 ms (bench/fuzz.py-style measurement on dataset 2: <= 40 ms between looks);
    # a loaded CI machine gets headroom.
    assert t1 - seen[0] < 0.25
