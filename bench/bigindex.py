"""Big-library benchmark: a ~10 M-frame index built from dataset 2, served by workers that
share one memory map.

    python bench/bigindex.py --frames 10e6            # the full run (a few minutes)
    python bench/bigindex.py --frames 1e6 --requests 6  # a quicker look

Steps, each printed with its figures:
1. dataset 2 (2,601 BVH clips) cold-built into an index (the latency baseline; frames/s);
2. variants of its clips, mirrored (left/right swapped, reflected across the body's
   sagittal plane) and time-stretched (0.7x to 1.5x, rotations by nlerp), made in memory by
   worker processes until ``--frames`` frames exist, analysed (FK, features, contacts) with
   the index's own code and spilled as raw arrays to a temporary folder, then written into
   one index file as parts (:func:`dmg.index.fileformat.write_index`) with its kd-tree:
   build time, peak memory (parent and workers) and file size;
3. both indexes served by real ``dmg-server`` workers (2 each) on loopback: each worker's
   memory from ``/proc/PID/smaps_rollup`` (RSS; PSS; private = USS; anonymous PSS, i.e.
   what is not the shared file map) and the median per-pair latency of the same requests
   against each server, alternated so that drifts of the machine hit both.

The variants and the big index live in a temporary folder that is deleted at the end
(``--keep`` keeps the index). Nothing here is committed data.
"""

from __future__ import annotations

import argparse
import os
import re
import resource
import statistics
import sys
import tempfile
import threading
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench._machine import print_machine  # noqa: E402
from dmg.index import Database  # noqa: E402
from dmg.index import build as _build  # noqa: E402
from dmg.index.database import write_parts  # noqa: E402
from dmg.motion.roles import JointRoles  # noqa: E402
from dmg.motion.skeleton import Motion  # noqa: E402
from dmg.synthesis import SynthesisOptions  # noqa: E402
from dmg_clients.client import DmgClient  # noqa: E402
from dmg_server.limits import Limits  # noqa: E402
from dmg_server.service import _running_server  # noqa: E402

TARGETS = {"build_s": 180.0, "worker_extra_mib": 200.0, "latency_ratio": 1.5}
# Time stretches tried in this order, each unmirrored then mirrored, until enough frames.
STRETCHES = (1.0, 0.8, 1.25, 0.9, 1.1, 0.7, 1.4, 0.85, 1.15, 0.75, 1.3, 0.95, 1.05, 1.2, 1.5,
             0.72, 1.35, 0.88, 1.45, 0.78, 1.22, 0.92, 1.08)
CLIPS_PER_TASK = 260  # ~40k frames a task: small enough to keep every worker busy
SPILLED = ("lrot", "rpos", "gpos", "features", "contacts")


def _dataset2() -> Path:
    for base in (os.environ.get("DMG_BENCH_CACHE"), "/tmp/dmgcache-bench/unpacked",
                 os.environ.get("DMG_CACHE", "") + "/unpacked"):
        if base and (Path(base) / "bandai-namco-2" / "data").is_dir():
            return Path(base) / "bandai-namco-2" / "data"
    shared = Path(os.environ.get("DMG_SHARED_DATA", REPO.parent / "shared" / "data"))
    return shared / "bandai-namco-2.tar.xz"  # `Database.build` unpacks nothing: say so below


def _mib(b: float) -> str:
    return f"{b / 2**20:,.0f} MiB"


# ---- variants (worker side) ------------------------------------------------------------------

_DB: Database | None = None


def _db(path: str) -> Database:
    global _DB
    if _DB is None:
        _DB = Database.load(path, verify=False)
    return _DB


def mirror_map(names: tuple[str, ...]) -> np.ndarray:
    """Joint index of each joint's mirror image (``_L``/``_R``, ``Left``/``Right`` swapped)."""
    out = np.arange(len(names))
    for j, n in enumerate(names):
        for a, b in (("_L", "_R"), ("_R", "_L"), ("Left", "Right"), ("Right", "Left")):
            if a in n and n.replace(a, b) in names:
                out[j] = names.index(n.replace(a, b))
                break
    return out


def mirrored(lrot: np.ndarray, rpos: np.ndarray, off: np.ndarray, swap: np.ndarray):  # type: ignore[no-untyped-def]
    """Reflection across the YZ plane: x -> -x, quaternion (w, x, y, z) -> (w, x, -y, -z),
    left and right joints swapped."""
    return (lrot[:, swap] * np.array([1, 1, -1, -1], np.float32),
            rpos * np.array([-1, 1, 1], np.float32), off[swap] * np.array([-1.0, 1.0, 1.0]))


def stretched(lrot: np.ndarray, rpos: np.ndarray, s: float):  # type: ignore[no-untyped-def]
    """The clip played ``s`` times as long: rotations by nlerp, root by lerp, frame rate kept."""
    n = lrot.shape[0]
    if s == 1.0 or n < 2:
        return lrot, rpos
    n2 = max(2, int(round((n - 1) * s)) + 1)
    t = np.arange(n2) * ((n - 1) / (n2 - 1))
    i0 = np.minimum(t.astype(np.int64), n - 2)
    a = (t - i0)[:, None].astype(np.float32)
    q0, q1 = lrot[i0], lrot[i0 + 1]
    q1 = np.where((q0 * q1).sum(-1, keepdims=True) < 0, -q1, q1)
    q = q0 * (1 - a[..., None]) + q1 * a[..., None]
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return q.astype(np.float32), (rpos[i0] * (1 - a) + rpos[i0 + 1] * a).astype(np.float32)


@dataclass
class Spilled:
    """A task's clips without their arrays (those are in ``<stem>.<array>.npy``)."""

    stem: str
    names: list[str]
    sources: list[str]
    labels: list[dict[str, str]]
    lengths: list[int]
    offsets: list[np.ndarray]


def make_variants(index: str, clip_ids: list[int], mirror: bool, s: float, stem: str) -> Spilled:
    """Variants of ``clip_ids`` of the index, analysed as a build would and spilled to disk."""
    db = _db(index)
    swap = mirror_map(db.skeleton.names)
    roles = JointRoles(**db.meta["roles"])
    motions, meta = [], []
    tag = f"{'m' if mirror else ''}x{s:.2f}"
    for c in clip_ids:
        a, b = int(db.clip_starts[c]), int(db.clip_stops[c])
        lrot, rpos = np.asarray(db.local_rotations[a:b]), np.asarray(db.root_positions[a:b])
        off = db.offsets[int(db.skeleton_ids[a])]
        if mirror:
            lrot, rpos, off = mirrored(lrot, rpos, off, swap)
        lrot, rpos = stretched(lrot, rpos, s)
        name = db.clip_names[c] if (not mirror and s == 1.0) else f"{db.clip_names[c]}@{tag}"
        motions.append(Motion(skeleton=db.skeleton.with_offsets(off), local_rotations=lrot,
                              root_positions=rpos, fps=db.fps, name=name,
                              source=f"{db.clip_sources[c]}#{tag}"))
        meta.append((name, {**db.clip_labels[c], "variant": tag}, off))
    gpos = _build.fk_positions(motions)
    cuts = np.cumsum([m.num_frames for m in motions])[:-1]
    clips = []
    for m, g in zip(motions, np.split(gpos, cuts), strict=True):
        c = _build.Clip(m.name, m.source, {}, m.fps, m.skeleton,
                        np.asarray(m.local_rotations), np.asarray(m.root_positions), g)
        clips.append(_build.analyse(c, None, roles))
    for what in SPILLED:
        np.save(f"{stem}.{what}.npy", np.concatenate([getattr(c, what) for c in clips]))
    return Spilled(stem, [x[0] for x in meta], [m.source for m in motions],
                   [x[1] for x in meta], [m.num_frames for m in motions], [x[2] for x in meta])


def _hwm_kib(pid: int) -> int:
    m = re.search(r"^VmHWM:\s+(\d+)", Path(f"/proc/{pid}/status").read_text(), re.M)
    return int(m.group(1)) if m else 0


class AnonPeak:
    """Highest anonymous RSS (``RssAnon``: heap, arrays; not file pages, which the kernel
    can drop) of this process, sampled every 0.2 s by a thread while in the block. The
    plain peak RSS also counts the memory-mapped spill files and index pages read while
    writing, which are page cache."""

    def __init__(self) -> None:
        self.peak = 0
        self._stop = threading.Event()

    def _run(self) -> None:
        while not self._stop.wait(0.2):
            m = re.search(r"^RssAnon:\s+(\d+)", Path("/proc/self/status").read_text(), re.M)
            self.peak = max(self.peak, int(m.group(1)) * 1024 if m else 0)

    def __enter__(self) -> AnonPeak:
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._t.join()


# ---- the big build (parent side) ------------------------------------------------------------


def big_build(d2_index: Path, d2: Database, target: int, out: Path, tmp: Path,
              workers: int) -> dict[str, Any]:
    """Variants of dataset 2 until ``target`` frames, streamed into the index ``out``."""
    plan, frames = [], 0
    lengths = (d2.clip_stops - d2.clip_starts).astype(np.int64)
    for s in STRETCHES:
        for mirror in (False, True):
            if frames >= target:
                break
            plan.append((mirror, s))
            frames += int(sum(max(2, round((n - 1) * s) + 1) if n > 1 else 1 for n in lengths))
    ids = list(range(d2.num_clips))
    tasks = [(m, s, ids[i : i + CLIPS_PER_TASK]) for m, s in plan
             for i in range(0, len(ids), CLIPS_PER_TASK)]
    print(f"  {len(plan)} variants (mirror, stretch): "
          + ", ".join(f"{'m' if m else ''}{s:g}" for m, s in plan)
          + f"; ~{frames:,} frames in {len(tasks)} tasks over {workers} worker processes")
    t0 = time.perf_counter()
    done: dict[int, Spilled] = {}
    made = 0
    hwm_workers: dict[int, int] = {}
    with ProcessPoolExecutor(max_workers=workers, mp_context=_build._pool_context()) as ex:
        futs = {ex.submit(make_variants, str(d2_index), ids_, m, s, str(tmp / f"t{i:04d}")): i
                for i, (m, s, ids_) in enumerate(tasks)}
        last = 0.0
        for f in as_completed(futs):
            sp = f.result()
            done[futs[f]] = sp
            made += sum(sp.lengths)
            now = time.perf_counter() - t0
            for pid in list(ex._processes):  # noqa: SLF001 - the pool's own workers
                try:
                    hwm_workers[pid] = max(hwm_workers.get(pid, 0), _hwm_kib(pid))
                except OSError:
                    pass
            if now - last > 5 or len(done) == len(tasks):
                last = now
                print(f"  [{now:6.1f} s] {len(done)}/{len(tasks)} tasks, {made:,} frames "
                      f"({made / now:,.0f} frames/s)", flush=True)
    t_variants = time.perf_counter() - t0
    clips: list[_build.Clip] = []
    units = _build.store_clips(d2)[0].units
    for i in sorted(done):
        sp = done[i]
        arr = {w: np.load(f"{sp.stem}.{w}.npy", mmap_mode="r") for w in SPILLED}
        at = 0
        for name, src, lab, n, off in zip(sp.names, sp.sources, sp.labels, sp.lengths,
                                          sp.offsets, strict=True):
            sl = slice(at, at + n)
            at += n
            clips.append(_build.Clip(name, src, lab, d2.fps, d2.skeleton.with_offsets(off),
                                     arr["lrot"][sl], arr["rpos"][sl], arr["gpos"][sl],
                                     units=units, features=arr["features"][sl],
                                     contacts=arr["contacts"][sl]))
    parts, meta = _build.assemble_parts(clips, _build.store_roles(d2))
    meta["source_paths"] = [f"{d2_index} (variants)"]
    t1 = time.perf_counter()
    print(f"  [{t1 - t0:6.1f} s] assembled {len(clips):,} clips; writing the index and its "
          "kd-tree", flush=True)
    write_parts(out, parts, meta)
    total = time.perf_counter() - t0
    del parts, clips
    for f in tmp.glob("t*.npy"):
        f.unlink()
    return {"frames": made, "variants_s": t_variants, "write_s": total - (t1 - t0),
            "total_s": total, "size": out.stat().st_size, "tasks": len(tasks),
            "parent_hwm": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,
            "worker_hwm": max(hwm_workers.values(), default=0) * 1024}


# ---- serving -----------------------------------------------------------------------------------


def _children() -> set[int]:
    """This process's children that are multiprocessing workers (the servers' workers)."""
    me = str(os.getpid())
    out = set()
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
                cmd = (d / "cmdline").read_bytes()
            except OSError:
                continue
            if stat.rsplit(")", 1)[1].split()[1] == me and b"spawn_main" in cmd:
                out.add(int(d.name))
    return out


def smaps(pid: int) -> dict[str, int]:
    """``smaps_rollup`` fields in bytes (Rss, Pss, Pss_Anon, Pss_File, Private_*)."""
    out = {}
    for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines()[1:]:
        k, v, *_ = line.split()
        out[k.rstrip(":")] = int(v) * 1024
    out["USS"] = out.get("Private_Clean", 0) + out.get("Private_Dirty", 0)
    return out


def pair_latencies(client: DmgClient, keys: list, options: SynthesisOptions) -> list[float]:
    t_last, out = time.perf_counter(), []
    for ev in client.synthesize(keys, options):
        if type(ev).__name__ == "PairEvent":
            now = time.perf_counter()
            out.append(now - t_last)
            t_last = now
    return out


def workers_of(index: Path) -> set[int]:
    """This process's children that map ``index`` (the workers serving it, now)."""
    out = set()
    for pid in _children():
        try:
            if str(index) in Path(f"/proc/{pid}/maps").read_text():
                out.add(pid)
        except OSError:
            continue
    return out


def memory_of(index: Path) -> dict[int, dict[str, int]]:
    out = {}
    for pid in workers_of(index):
        try:
            out[pid] = smaps(pid)
        except OSError:  # gone meanwhile
            continue
    return out


def serve_and_compare(small: Path, big: Path, requests: int, keys: int, gap: float) -> dict:
    sys.path.insert(0, str(REPO / "bench"))
    from server import screened_requests  # noqa: PLC0415 - the server bench's own requests

    small_db = Database.load(small)
    args = argparse.Namespace(keys=keys, gap=gap)
    reqs = screened_requests(small_db, requests, args)
    del small_db
    options = SynthesisOptions(seed=0)
    res: dict[str, Any] = {"requests": len(reqs)}
    # The server's default limits, idle recycling included: it measures a worker's own
    # memory without the index map's pages (which a big index's queries map in by the
    # hundreds of MiB), so a worker is replaced only if its heap grew.
    lim = Limits()
    with _running_server(small, workers=2, limits=lim) as rs_small, \
            _running_server(big, workers=2, limits=lim) as rs_big, \
            DmgClient(f"127.0.0.1:{rs_small.port}") as cs, \
            DmgClient(f"127.0.0.1:{rs_big.port}") as cb:
        mem_ready = {"small": memory_of(small), "big": memory_of(big)}
        seen = {"small": set(mem_ready["small"]), "big": set(mem_ready["big"])}
        for _ in range(2):  # each of the two workers of each server once
            pair_latencies(cs, reqs[0], options)
            pair_latencies(cb, reqs[0], options)
        lat: dict[str, list[float]] = {"small": [], "big": []}
        for i, k in enumerate(reqs):
            order = (("small", cs), ("big", cb)) if i % 2 == 0 else (("big", cb), ("small", cs))
            for name, c in order:
                lat[name].extend(pair_latencies(c, k, options))
            seen["small"] |= workers_of(small)
            seen["big"] |= workers_of(big)
        mem_after = {"small": memory_of(small), "big": memory_of(big)}
        res["recycled"] = {n: rs.pool.stats()["recycled"] if rs.pool else 0
                           for n, rs in (("small", rs_small), ("big", rs_big))}
    res["pairs"] = lat
    res["memory"] = {n: {p: (mem_ready[n].get(p), m) for p, m in mem_after[n].items()}
                     for n in ("small", "big")}
    res["workers_seen"] = {n: len(v) for n, v in seen.items()}
    return res


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--frames", type=float, default=10e6, help="frames of the big index")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                   help="build worker processes")
    p.add_argument("--requests", type=int, default=12, help="synthesis requests per server")
    p.add_argument("--keys", type=int, default=4, help="keys per request (pairs + 1)")
    p.add_argument("--gap", type=float, default=1.0, help="seconds between keys")
    p.add_argument("--tmp", default=None, help="folder for the temporary files")
    p.add_argument("--index", default=None, type=Path, metavar="INDEX",
                   help="write the big index here and keep it; if it exists, serve it as is")
    args = p.parse_args(argv)
    print_machine()
    data = _dataset2()
    if not data.is_dir():
        raise SystemExit(f"dataset 2 not unpacked (looked for bandai-namco-2/data; {data})")
    with tempfile.TemporaryDirectory(prefix="dmg-bigindex-", dir=args.tmp) as t:
        tmp = Path(t)
        small = tmp / "d2.dmgidx"
        print(f"\n== 1. dataset 2 cold build ({data})")
        t0 = time.perf_counter()
        d2 = Database.build([data], progress=False, workers=args.workers)
        d2.save(small)
        dt = time.perf_counter() - t0
        print(f"  {d2.num_clips} clips, {d2.num_frames:,} frames: build + save {dt:.1f} s "
              f"({d2.num_frames / dt:,.0f} frames/s), {_mib(small.stat().st_size)}")
        d2 = Database.load(small)
        big = args.index.resolve() if args.index else tmp / "big.dmgidx"
        b: dict[str, Any] | None = None
        if big.is_file():
            print(f"\n== 2. big index: reusing {big} ({_mib(big.stat().st_size)}; not rebuilt)")
        else:
            print(f"\n== 2. big index: {args.frames:,.0f} frames from dataset 2 variants")
            with AnonPeak() as anon:
                b = big_build(small, d2, int(args.frames), big, tmp, args.workers)
            print(f"  built {b['frames']:,} frames in {b['total_s']:.1f} s (variants + analysis "
                  f"{b['variants_s']:.1f} s, assemble + write + kd-tree {b['write_s']:.1f} s): "
                  f"{b['frames'] / b['total_s']:,.0f} frames/s")
            print(f"  index file {_mib(b['size'])} ({b['size'] / b['frames']:.0f} B/frame); peak "
                  f"RSS: parent {_mib(b['parent_hwm'])} (anonymous {_mib(anon.peak)}; the rest "
                  f"is mapped file pages), largest worker {_mib(b['worker_hwm'])}")
        del d2
        print(f"\n== 3. serving: 2 workers per index, {args.requests} requests of "
              f"{args.keys - 1} pairs ({args.gap} s gaps) on each, alternated")
        s = serve_and_compare(small, big, args.requests, args.keys, args.gap)
        print("  worker memory (MiB) at ready -> after the requests; 'anonymous' is what is not")
        print("  a file map (heap, Python, trees of label filters): the memory beyond the index")
        print(f"  {'index':<6} {'pid':>7} {'RSS':>13} {'PSS':>13} {'USS':>13} "
              f"{'anonymous':>13}")
        for name in ("small", "big"):
            for pid, (m0, m1) in s["memory"][name].items():
                row = [(f"{m0[k] / 2**20:,.0f}" if m0 else "?") + f"->{m1[k] / 2**20:,.0f}"
                       for k in ("Rss", "Pss", "USS", "Anonymous")]
                print(f"  {name:<6} {pid:>7} " + " ".join(f"{x:>13}" for x in row))
        print(f"  worker processes seen (2 per server unless one was replaced): "
              f"{s['workers_seen']}; recycled for their memory: {s['recycled']}")
        med = {k: statistics.median(v) for k, v in s["pairs"].items()}
        print(f"  per-pair latency median: dataset 2 {med['small'] * 1e3:.1f} ms, big "
              f"{med['big'] * 1e3:.1f} ms ({len(s['pairs']['big'])} pairs each): "
              f"{med['big'] / med['small']:.2f}x")
        big_anon = max((m1["Anonymous"] for m0, m1 in s["memory"]["big"].values()), default=0)
        rows = [] if b is None else [
            ("10 M-frame build", f"{b['total_s']:.0f} s", f"<= {TARGETS['build_s']:.0f} s",
             b["total_s"] <= TARGETS["build_s"])]
        rows += [
            ("worker memory beyond the shared map (anonymous)", _mib(big_anon),
             f"<= {TARGETS['worker_extra_mib']:.0f} MiB",
             big_anon <= TARGETS["worker_extra_mib"] * 2**20),
            ("median per-pair latency, big / dataset 2", f"{med['big'] / med['small']:.2f}x",
             f"<= {TARGETS['latency_ratio']:g}x", med["big"] / med["small"]
             <= TARGETS["latency_ratio"]),
        ]
        print("\ntargets:")
        for what, got, target, ok in rows:
            print(f"  {what:<48} {got:>10}  {target:>10}  {'PASS' if ok else 'MISS'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
