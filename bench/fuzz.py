"""Fuzz the input edges: the BVH, ASF and AMC readers, the index header, and the wire's
request conversion, over a seed corpus built from the shared data.

    python bench/fuzz.py [--seconds S | --inputs N] [--targets bvh,asf,amc,index,wire]

Each input is a seed from the corpus, mutated (byte flips, cut/duplicated/swapped lines,
numbers replaced by extreme ones: 1e308, 5e-324, nan, -1, 0, huge counts). The loop is
guided by outcomes: an input whose outcome (ok, or the error's type and message with the
numbers stripped) was not seen before joins the corpus and is mutated further (atheris is
not installed; line coverage via sys.settrace would cost 10x the speed).

Any exception other than the project's clean errors (``MotionFormatError``,
``DatabaseError``, ``RequestError``, the wire's ``RequestProblem``) is a failure: printed
with its input saved under ``--out``. Prints, per target: inputs, inputs/s, distinct
outcomes, failures, and the peak traced memory (tracemalloc, every 25th input) against the
input size, as the largest ratio over inputs of at least 64 KiB (the amplification target is
50x) and the largest absolute peak. ``tests/test_fuzz.py`` runs the same targets briefly
with hypothesis.
"""

from __future__ import annotations

import argparse
import os
import random
import re
import sys
import tempfile
import time
import traceback
import tracemalloc
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dmg.index import Database, DatabaseError  # noqa: E402
from dmg.io.asfamc import AsfModel, parse_asf, read_amc  # noqa: E402
from dmg.io.bvh import read_bvh  # noqa: E402
from dmg.io.errors import MotionFormatError  # noqa: E402
from dmg.synthesis.request import Keyframe, RequestError  # noqa: E402

CLEAN: tuple[type[BaseException], ...] = (MotionFormatError, DatabaseError, RequestError)
try:  # the wire needs grpc and the generated stubs
    from google.protobuf.message import DecodeError

    from dmg import wire
    from dmg.v1 import dmg_pb2 as pb

    CLEAN = (*CLEAN, wire.RequestProblem)
except ImportError:  # pragma: no cover - no wire target then
    wire = None  # type: ignore[assignment]

EXTREMES = [b"1e308", b"-1e308", b"5e-324", b"1e-300", b"nan", b"inf", b"-1", b"0", b"1e300",
            b"99999999999", b"-0", b"0.0000001", b"1e6", b"3"]
_NUM = re.compile(rb"-?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?")


def mutate(data: bytes, rng: random.Random, n_ops: int | None = None) -> bytes:
    """One mutated copy of ``data`` (a few random operations)."""
    b = bytearray(data)
    for _ in range(n_ops if n_ops is not None else rng.randint(1, 4)):
        op = rng.randrange(7)
        if not b:
            b = bytearray(rng.choice(EXTREMES))
            continue
        if op == 0:  # flip a byte
            i = rng.randrange(len(b))
            b[i] = rng.randrange(256)
        elif op == 1:  # replace a number by an extreme one
            nums = list(_NUM.finditer(bytes(b)))
            if nums:
                m = rng.choice(nums)
                b[m.start() : m.end()] = rng.choice(EXTREMES)
        elif op in (2, 3, 4):  # cut, duplicate or swap lines
            lines = bytes(b).split(b"\n")
            i, j = sorted(rng.randrange(len(lines)) for _ in range(2))
            if op == 2:
                del lines[i : j + 1]
            elif op == 3:
                lines[i:i] = lines[i : min(j + 1, i + 8)] * rng.choice([1, 2, 50])
            else:
                lines[i], lines[j] = lines[j], lines[i]
            b = bytearray(b"\n".join(lines))
        elif op == 5:  # truncate
            del b[rng.randrange(len(b)) :]
        else:  # insert random bytes
            i = rng.randrange(len(b) + 1)
            b[i:i] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 8)))
    return bytes(b)


# --------------------------------------------------------------------------------------------
# Seeds and targets


def _head_frames(text: bytes, frames: int) -> bytes:
    """A BVH cut to its first ``frames`` frames (a small, fast seed)."""
    head, motion = text.split(b"MOTION", 1)
    lines = motion.split(b"\n")
    body = [ln for ln in lines[3:] if ln.strip()][:frames]
    return head + b"MOTION\nFrames: %d\nFrame Time: 0.0333333\n" % len(body) + b"\n".join(body) \
        + b"\n"


def _amc_head(text: bytes, frames: int) -> bytes:
    out, n = [], 0
    for ln in text.split(b"\n"):
        if ln.strip().isdigit():
            n += 1
            if n > frames:
                break
        out.append(ln)
    return b"\n".join(out) + b"\n"


@dataclass
class Target:
    name: str
    seeds: list[bytes]
    run: Callable[[bytes], object]
    corpus: list[bytes] = field(default_factory=list)


def build_targets(shared: Path, work: Path, names: list[str] | None = None) -> list[Target]:
    """The fuzz targets over seeds from ``shared`` (the shared data folder); temporary files
    go to ``work``."""
    b1 = shared / "bandai-namco-1" / "data"
    cmu = shared / "cmu-asfamc" / "02"
    bvh_files = sorted(b1.glob("*.bvh"))[:3]
    seeds_bvh = [_head_frames(f.read_bytes(), 4) for f in bvh_files]
    asf_text = (cmu / "02.asf").read_bytes()
    amc_seed = _amc_head((cmu / "02_01.amc").read_bytes(), 4)
    model: AsfModel = parse_asf(cmu / "02.asf")

    def as_file(suffix: str) -> Callable[[bytes], Path]:
        p = work / f"fuzz{suffix}"

        def write(data: bytes) -> Path:
            p.write_bytes(data)
            return p

        return write

    bvh_path, asf_path, amc_path, idx_path = (as_file(s) for s in
                                              (".bvh", ".asf", ".amc", ".dmgidx"))
    targets = [
        Target("bvh", seeds_bvh, lambda d: read_bvh(bvh_path(d))),
        Target("asf", [asf_text], lambda d: parse_asf(asf_path(d))),
        Target("amc", [amc_seed], lambda d: read_amc(amc_path(d), model)),
    ]
    # A small index (two short clips): its file is the seed.
    motions = [read_bvh(f) for f in bvh_files[:2]]
    for m in motions:
        m.local_rotations = m.local_rotations[:40]
        m.root_positions = m.root_positions[:40]
    db = Database.from_motions(motions)
    db.save(work / "seed.dmgidx")
    index_seed = (work / "seed.dmgidx").read_bytes()

    def load_index(d: bytes) -> None:
        Database.load(idx_path(d))

    targets.append(Target("index", [index_seed], load_index))
    if wire is not None:
        name = db.clip_names[0]
        req = pb.SynthesizeRequest(
            keyframes=[wire.keyframe_to_proto(Keyframe(0.0, clip=name, frame=0)),
                       wire.keyframe_to_proto(Keyframe(1.0, clip=name, frame=30))],
            options=pb.SynthesisOptions(k=8, b=2, seed=3),
        )
        pose = pb.SynthesizeRequest()
        pose.CopyFrom(req)
        pose.pose_skeleton.CopyFrom(wire.skeleton_to_proto(db.skeleton))
        pose.keyframes[0].explicit_pose.root_position.extend([0.0, 0.9, 0.0])
        pose.keyframes[0].explicit_pose.local_rotations.extend(
            np.asarray(db.local_rotations[0], np.float64).ravel().tolist()
        )

        def parse(d: bytes) -> None:
            msg = pb.SynthesizeRequest()
            try:
                msg.ParseFromString(d)
            except (DecodeError, RuntimeWarning):
                return  # not a message: gRPC refuses it before the wire
            wire.parse_request(db, msg)

        targets.append(Target("wire", [req.SerializeToString(), pose.SerializeToString()],
                              parse))
    if names:
        targets = [t for t in targets if t.name in names]
    for t in targets:
        t.corpus = list(t.seeds)
    return targets


def outcome(target: Target, data: bytes) -> tuple[str, BaseException | None]:
    """``(signature, unexpected exception or None)`` of one input."""
    try:
        target.run(data)
    except CLEAN as e:
        return f"{type(e).__name__}:{_NUM.sub(b'#', str(e).encode()).decode()[-80:]}", None
    except Exception as e:  # noqa: BLE001 - any other exception is a fuzz failure
        return f"FAIL {type(e).__name__}", e
    return "ok", None


# --------------------------------------------------------------------------------------------


@dataclass
class Report:
    inputs: int = 0
    seconds: float = 0.0
    outcomes: int = 0
    failures: list[str] = field(default_factory=list)
    worst_ratio: float = 0.0
    worst_peak_mb: float = 0.0


def fuzz(target: Target, *, inputs: int, seconds: float, seed: int, out: Path | None) -> Report:
    rng = random.Random(seed)
    seen: set[str] = set()
    rep = Report()
    t0 = time.perf_counter()
    while rep.inputs < inputs and time.perf_counter() - t0 < seconds:
        data = mutate(rng.choice(target.corpus), rng)
        measure = rep.inputs % 25 == 0
        if measure:
            tracemalloc.start()
        sig, err = outcome(target, data)
        if measure:
            _, peak = tracemalloc.get_traced_memory()
            tracemalloc.stop()
            rep.worst_peak_mb = max(rep.worst_peak_mb, peak / 1e6)
            if len(data) >= 1 << 16:
                rep.worst_ratio = max(rep.worst_ratio, peak / len(data))
        rep.inputs += 1
        if sig not in seen:
            seen.add(sig)
            if len(target.corpus) < 2000 and len(data) < 1 << 20:
                target.corpus.append(data)
        if err is not None:
            tb = "".join(traceback.format_exception(err)[-3:])
            rep.failures.append(tb)
            if out is not None:
                out.mkdir(parents=True, exist_ok=True)
                (out / f"{target.name}-{len(rep.failures)}.bin").write_bytes(data)
    rep.seconds = time.perf_counter() - t0
    rep.outcomes = len(seen)
    return rep


def amplification(shared: Path, work: Path) -> None:
    """Peak traced memory / input size of whole real files and of the reported hostile
    shapes (AMC of frame numbers only, BVH of channel-less joints), one line each."""
    cmu = shared / "cmu-asfamc" / "02"
    b1 = sorted((shared / "bandai-namco-1" / "data").glob("*.bvh"))
    amc_frames = work / "frames.amc"
    amc_frames.write_bytes(b":DEGREES\n" + b"".join(b"%d\n" % i for i in range(1, 1_000_001)))
    joints = "".join(f"JOINT j{i}\n{{\nOFFSET 0 1 0\n}}\n" for i in range(400))
    flat = work / "flat.bvh"
    flat.write_text("HIERARCHY\nROOT r\n{\nOFFSET 0 0 0\nCHANNELS 1 Xposition\n" + joints
                    + "}\nMOTION\nFrames: 200000\nFrame Time: 0.033333\n" + "0\n" * 200_000)
    model = parse_asf(cmu / "02.asf")
    cases: list[tuple[str, Path, Callable[[Path], object]]] = [
        ("bvh dataset-1 clip", max(b1, key=lambda f: f.stat().st_size), read_bvh),
        ("amc CMU 02_01", cmu / "02_01.amc", lambda p: read_amc(p, model)),
        ("amc 1M frame numbers, no bones", amc_frames, lambda p: read_amc(p, model)),
        ("bvh 400 channel-less joints x 200k", flat, read_bvh),
    ]
    for name, path, fn in cases:
        tracemalloc.start()
        t0 = time.perf_counter()
        try:
            fn(path)
            result = "read"
        except CLEAN as e:
            result = f"refused ({str(e).split(': ', 1)[-1][:60]})"
        dt = time.perf_counter() - t0
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        size = path.stat().st_size
        print(f"  {name:36s} {size / 1e6:7.2f} MB in, peak {peak / 1e6:8.1f} MB "
              f"({peak / size:5.1f}x), {dt:5.2f} s, {result}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="per target (default 60)")
    ap.add_argument("--inputs", type=int, default=10**9, help="per target (default: no cap)")
    ap.add_argument("--targets", default="bvh,asf,amc,index,wire")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path(tempfile.gettempdir()) / "dmg-fuzz")
    ap.add_argument("--data", type=Path,
                    default=Path(os.environ.get("DMG_SHARED_DATA", "../shared/data")))
    args = ap.parse_args()
    import logging  # noqa: PLC0415 - readers warn on odd inputs: keep the report readable

    logging.disable(logging.WARNING)
    with tempfile.TemporaryDirectory(dir="/dev/shm" if Path("/dev/shm").is_dir() else None) \
            as work:
        targets = build_targets(args.data, Path(work), args.targets.split(","))
        print("amplification (peak traced memory / file size; target <= 50x):")
        amplification(args.data, Path(work))
        total_fail = 0
        for t in targets:
            rep = fuzz(t, inputs=args.inputs, seconds=args.seconds, seed=args.seed,
                       out=args.out)
            total_fail += len(rep.failures)
            print(f"{t.name:6s} {rep.inputs:8d} inputs  {rep.inputs / rep.seconds:8.0f}/s  "
                  f"{rep.outcomes:5d} outcomes  {len(rep.failures):3d} tracebacks  "
                  f"peak {rep.worst_peak_mb:7.1f} MB  max peak/input (>=64 KiB) "
                  f"{rep.worst_ratio:5.1f}x", flush=True)
            for tb in rep.failures[:3]:
                print("   ", tb.replace("\n", "\n    "))
    sys.exit(1 if total_fail else 0)


if __name__ == "__main__":
    main()
