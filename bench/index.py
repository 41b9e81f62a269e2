"""Index benchmark: cold build, warm start, memory, index size and kNN latency.

    python bench/index.py            # dataset 1 and dataset 2
    python bench/index.py --quick    # dataset 1 only
    python bench/index.py --baseline 912c1c2 --repeats 3   # + cold builds against that commit
    python bench/index.py --compare-only                    # only those cold builds

Datasets: ``../shared/data/bandai-namco-1`` beside the clone (or ``$DMG_SHARED_DATA``) and
dataset 2, unpacked from ``bandai-namco-2.tar.xz`` into a temporary cache (timed on its own),
or reused from ``$DMG_BENCH_CACHE`` when it already holds ``bandai-namco-2/data``.

Every phase runs in a fresh subprocess, so its peak RSS (``getrusage`` high-water mark) is
its own: ``build`` (parse + FK + features + contacts over worker processes, then save),
``open`` (``Database.open`` on an empty cache, then again on the cache it wrote: the figure
``tests/test_database.py`` used to assert as wall-clock),
``warm`` (``Database.load`` and the first kNN query, which builds the kd-tree, timed apart)
followed by the kNN latencies for k = 16, 64, 256 on realistic queries (database features
plus small noise), single and batched (256 queries), against a brute-force numpy kNN in the
same process. Dataset 2 also gets ``index add`` (the last tenth of its files added to an index
of the rest) and, with ``--baseline REV`` (default: 912c1c2, before the build was sped up),
cold builds of this tree and of REV (a temporary ``git worktree``) alternated in the same
session, their frames/s and the ratio. "cold" means no index exists yet; the OS file cache is
whatever it is (the files were just unpacked or read), the benchmark does not drop it.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from _machine import print_machine  # noqa: E402

from dmg.index import Database  # noqa: E402
from dmg.index.build import find_sources  # noqa: E402

TARGETS = {
    "build_s": 8.0,  # dataset 2 cold build
    "warm_s": 0.5,  # load + first query
    "memory_bytes": 2**30,  # 1 GiB
    "knn64_single_us": 150.0,
    "knn64_speedup": 100.0,
}
KS = (16, 64, 256)
BATCH = 256
NOISE = 0.02  # leg lengths: a pose a couple of centimetres off a recorded one


def _shared_data() -> Path:
    return Path(os.environ.get("DMG_SHARED_DATA", HERE.parents[1] / "shared" / "data"))


def _peak_rss() -> dict[str, int]:
    """High-water marks in bytes: this process, and the largest waited-for child (workers)."""
    scale = 1 if sys.platform == "darwin" else 1024  # ru_maxrss is KiB on Linux
    return {
        "self": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * scale,
        "children": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss * scale,
    }


# ---- phases (each runs in its own subprocess and prints one JSON line) ------------------------


def phase_build(paths: list[str], index: str, workers: int | None) -> dict:
    t0 = time.perf_counter()
    db = Database.build(paths, progress=False, workers=workers)
    t1 = time.perf_counter()
    db.save(index)
    t2 = time.perf_counter()
    return {
        "frames": db.num_frames, "clips": db.num_clips, "fps": db.fps,
        "variants": int(db.offsets.shape[0]),
        "build_s": t1 - t0, "save_s": t2 - t1, "rss": _peak_rss(),
        "workers": workers or min(db.num_clips, os.cpu_count() or 1),
    }


def _time_calls(fn, n: int) -> list[float]:  # type: ignore[no-untyped-def]
    out = []
    for i in range(n):
        t0 = time.perf_counter()
        fn(i)
        out.append(time.perf_counter() - t0)
    return out


def _brute_knn(feats, sq, q, k):  # type: ignore[no-untyped-def]
    """Exact kNN by numpy: squared distances through one matrix product, then argpartition."""
    d2 = sq[None, :] - 2.0 * (q @ feats.T) + np.einsum("ij,ij->i", q, q)[:, None]
    part = np.argpartition(d2, k - 1, axis=1)[:, :k]
    dd = np.take_along_axis(d2, part, axis=1)
    order = np.argsort(dd, axis=1)
    return np.take_along_axis(part, order, axis=1), np.sqrt(np.maximum(
        np.take_along_axis(dd, order, axis=1), 0.0))


def _naive_knn(feats, q, k):  # type: ignore[no-untyped-def]
    """The brute force anyone writes first: every distance, then argpartition."""
    d = np.linalg.norm(feats - q, axis=1)
    part = np.argpartition(d, k - 1)[:k]
    return part[np.argsort(d[part])]


def phase_warm(index: str, n_single: int) -> dict:
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    db = Database.load(index)
    t1 = time.perf_counter()
    pick = rng.integers(0, db.num_frames, size=max(n_single, BATCH) + 1)
    queries = (np.asarray(db.features[pick], np.float64)
               + rng.normal(scale=NOISE, size=(pick.size, 15))).astype(np.float32)
    db.knn(queries[-1], 16)  # the first query builds the kd-tree
    t2 = time.perf_counter()
    rss_warm = _peak_rss()["self"]

    feats = np.ascontiguousarray(db.features, dtype=np.float32)
    sq = np.einsum("ij,ij->i", feats, feats)
    res: dict = {"load_s": t1 - t0, "first_query_s": t2 - t1, "rss_warm": rss_warm,
                 "frames": db.num_frames, "knn": {}}
    for k in KS:
        single = _time_calls(lambda i, k=k: db.knn(queries[i], k), n_single)
        batch = _time_calls(lambda i, k=k: db.knn(queries[:BATCH], k), 5)
        n_bf = max(5, min(50, n_single // 10))
        bf_single = _time_calls(lambda i, k=k: _brute_knn(feats, sq, queries[i : i + 1], k), n_bf)

        def bf_batch(i, k=k):  # type: ignore[no-untyped-def]
            for s in range(0, BATCH, 32):  # chunks keep the distance matrix in cache-ish sizes
                _brute_knn(feats, sq, queries[s : s + 32], k)

        bf_b = _time_calls(bf_batch, 3)
        naive = _time_calls(lambda i, k=k: _naive_knn(feats, queries[i], k), n_bf)
        # Same answers (distances; frames may differ only among exact ties).
        f_t, d_t = db.knn(queries[:BATCH], k)
        f_b, d_b = _brute_knn(feats, sq, queries[:BATCH], k)
        agree = bool(np.allclose(d_t, d_b, atol=1e-4))
        res["knn"][k] = {
            "single_med_s": float(np.median(single)), "single_p99_s": float(np.percentile(single,
                                                                                          99)),
            "batch_s": float(np.median(batch)),
            "brute_single_s": float(np.median(bf_single)), "brute_batch_s": float(np.median(bf_b)),
            "naive_single_s": float(np.median(naive)), "agree": agree,
        }
    res["rss"] = _peak_rss()
    return res


def phase_open(paths: list[str], cache: str) -> dict:
    """``Database.open`` twice on an empty cache folder: the first builds, saves and maps the
    index; the second only hashes the sources' heads and tails and maps the cached file."""
    t0 = time.perf_counter()
    Database.open(paths, cache, progress=False)
    t1 = time.perf_counter()
    Database.open(paths, cache, progress=False)
    t2 = time.perf_counter()
    return {"cold_open_s": t1 - t0, "cached_open_s": t2 - t1}


def phase_file(paths: list[str], index: str, workers: int | None) -> dict:
    """``Database.build_file`` (what ``dmg index build`` runs): build and save in one."""
    t0 = time.perf_counter()
    db = Database.build_file(index, paths, progress=False, workers=workers)
    return {"frames": db.num_frames, "file_s": time.perf_counter() - t0, "rss": _peak_rss()}


def phase_cpu(paths: list[str], index: str) -> dict:
    """A build and save in this one process (``workers=1``: no pool), timed in CPU seconds,
    which a busy machine inflates far less than wall time. Only APIs that every compared
    revision has, so the same phase runs against a baseline's ``dmg`` (``PYTHONPATH``)."""
    c0, t0 = time.process_time(), time.perf_counter()
    db = Database.build(paths, progress=False, workers=1)
    db.save(index)
    return {"frames": db.num_frames, "cpu_s": time.process_time() - c0,
            "wall_s": time.perf_counter() - t0}


def phase_add(index: str, listing: str, n_old: int) -> dict:
    """Build and save the first ``n_old`` files of ``listing`` (one path a line), then time
    ``Database.add`` of the others: parsing only the new files, streaming the old clips."""
    files = Path(listing).read_text().split("\n")
    Database.build(files[:n_old], progress=False).save(index)
    t0 = time.perf_counter()
    db = Database.add(index, files[n_old:], progress=False)
    t1 = time.perf_counter()
    return {"add_s": t1 - t0, "frames": db.num_frames, "clips": db.num_clips,
            "new_frames": db.meta["added"][-1]["frames"], "new_clips": len(files) - n_old}


def _run_phase(args: list[str], script: Path | None = None,
               env: dict[str, str] | None = None) -> dict:
    cmd = [sys.executable, str(script or Path(__file__).resolve()), "--phase", *args]
    r = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if r.returncode != 0:
        sys.stderr.write(r.stderr)
        raise SystemExit(f"phase {args[0]} failed ({r.returncode})")
    return json.loads(r.stdout.strip().splitlines()[-1])


# ---- driver ------------------------------------------------------------------------------------


def _dataset2(tmp: Path) -> tuple[Path, float | None, str]:
    """(data folder, unpack seconds or None if reused, how)."""
    cache = os.environ.get("DMG_BENCH_CACHE")
    if cache:
        data = Path(cache) / "bandai-namco-2" / "data"
        if any(data.glob("dataset-2_*.bvh")):
            return data, None, f"reused {data}"
    archive = _shared_data() / "bandai-namco-2.tar.xz"
    if not archive.is_file():
        raise SystemExit(f"{archive} not found")
    dest = Path(cache) if cache else tmp / "cache"
    dest.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    subprocess.run(["tar", "xJf", str(archive), "-C", str(dest)], check=True)
    dt = time.perf_counter() - t0
    data = dest / "bandai-namco-2" / "data"
    if not any(data.glob("dataset-2_*.bvh")):
        hits = sorted(dest.glob("**/dataset-2_*.bvh"))
        if not hits:
            raise SystemExit(f"no dataset-2 BVH files in {archive}")
        data = hits[0].parent
    return data, dt, f"unpacked into {dest}"


def _fmt_us(s: float) -> str:
    return f"{s * 1e6:,.0f} µs" if s < 0.1 else f"{s * 1e3:,.1f} ms"


def _mib(b: float) -> str:
    return f"{b / 2**20:,.0f} MiB"


def bench_dataset(name: str, paths: list[Path], tmp: Path, n_single: int,
                  workers: int | None) -> dict:
    index = tmp / f"{name}.dmgidx"
    b = _run_phase(["build", str(index), str(workers or 0), *map(str, paths)])
    w = _run_phase(["warm", str(index), str(n_single)])
    o = _run_phase(["open", str(tmp / f"{name}-open-cache"), *map(str, paths)])
    shutil.rmtree(tmp / f"{name}-open-cache", ignore_errors=True)
    size = index.stat().st_size
    print(f"\n== {name}: {b['clips']} clips, {b['frames']:,} frames at {b['fps']:g} fps, "
          f"{b['variants']} skeleton variants, {b['workers']} worker processes")
    print(f"cold build:         {b['build_s']:.2f} s  ({b['frames'] / b['build_s']:,.0f} frames/s)"
          f"   + save {b['save_s']:.2f} s")
    print(f"index file:         {_mib(size)}  ({size / b['frames']:.0f} B/frame)")
    print(f"build peak RSS:     parent {_mib(b['rss']['self'])}, largest worker "
          f"{_mib(b['rss']['children'])}")
    print(f"warm start:         load {_fmt_us(w['load_s'])} + first query (kd-tree build) "
          f"{_fmt_us(w['first_query_s'])} = {_fmt_us(w['load_s'] + w['first_query_s'])}")
    print(f"cache open:         first {o['cold_open_s']:.2f} s (build + save + map), cached "
          f"{_fmt_us(o['cached_open_s'])} (source key + map) = "
          f"{o['cold_open_s'] / o['cached_open_s']:.0f}x faster")
    print(f"serving RSS:        {_mib(w['rss_warm'])} after load + tree, "
          f"{_mib(w['rss']['self'])} peak incl. brute-force baseline")
    print(f"kNN ({n_single} single queries, batches of {BATCH}; noise {NOISE} leg lengths):")
    print("  brute force: 'naive' = norm(F - q) + argpartition; 'BLAS' = |f|^2 - 2 F q + |q|^2")
    print(f"  {'k':>4} {'single med':>11} {'p99':>9} {'batch/query':>12} {'naive single':>13} "
          f"{'BLAS single':>12} {'BLAS batch/q':>13} {'x naive':>8} {'x BLAS 1/batch':>15} agree")
    for k, r in w["knn"].items():
        print(f"  {k:>4} {_fmt_us(r['single_med_s']):>11} {_fmt_us(r['single_p99_s']):>9} "
              f"{_fmt_us(r['batch_s'] / BATCH):>12} {_fmt_us(r['naive_single_s']):>13} "
              f"{_fmt_us(r['brute_single_s']):>12} {_fmt_us(r['brute_batch_s'] / BATCH):>13} "
              f"{r['naive_single_s'] / r['single_med_s']:>7.0f}x "
              f"{r['brute_single_s'] / r['single_med_s']:>8.0f}x/"
              f"{r['brute_batch_s'] / r['batch_s']:<5.0f}"
              f"  {'yes' if r['agree'] else 'NO'}")
    return {"build": b, "warm": w, "open": o, "size": size}


def compare_builds(rev: str, paths: list[Path], tmp: Path, repeats: int,
                   workers: int | None) -> None:
    """Cold builds by this tree and by commit ``rev`` (a temporary ``git worktree``), run
    alternately in the same session, so the ratio holds however busy the machine is."""
    repo = HERE.parent
    wt = tmp / "baseline"
    r = subprocess.run(["git", "-C", str(repo), "worktree", "add", "--detach", str(wt), rev],
                       capture_output=True, text=True)
    if r.returncode != 0:
        print(f"\n(no baseline build: git worktree add {rev} failed: {r.stderr.strip()})")
        return
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        str(wt / d) if d else str(wt) for d in ("", "server", "clients", "proto")))
    runs: dict[str, list[float]] = {"this": [], rev: []}
    cpu: dict[str, list[float]] = {"this": [], rev: []}
    frames = 0
    try:
        for i in range(repeats):
            for who in (("this", rev) if i % 2 == 0 else (rev, "this")):
                out = str(tmp / f"cmp-{i}.dmgidx")
                if who == "this":  # `dmg index build` = Database.build_file here
                    r = _run_phase(["file", out, str(workers or 0), *map(str, paths)])
                    runs[who].append(r["file_s"])
                    frames = r["frames"]
                else:  # and Database.build + save there
                    r = _run_phase(["build", out, str(workers or 0), *map(str, paths)],
                                   wt / "bench" / "index.py", env)
                    runs[who].append(r["build_s"] + r["save_s"])
                Path(out).unlink(missing_ok=True)
        # The same comparison in CPU seconds: one process each (this bench's own phase,
        # importing each revision's dmg), alternated.
        for i in range(repeats):
            for who in (("this", rev) if i % 2 == 0 else (rev, "this")):
                out = str(tmp / f"cpu-{i}.dmgidx")
                r = _run_phase(["cpu", out, *map(str, paths)], env=None if who == "this"
                               else env)
                cpu[who].append(r["cpu_s"])
                Path(out).unlink(missing_ok=True)
    finally:
        subprocess.run(["git", "-C", str(repo), "worktree", "remove", "--force", str(wt)],
                       capture_output=True)
    med = {w: float(np.median(v)) for w, v in runs.items()}
    print(f"\ncold build to an index file (what `dmg index build` does), this tree vs {rev}")
    print(f"(same session, alternated, median of {repeats}):")
    for w, t in med.items():
        print(f"  {w:<8} {t:6.2f} s  ({frames / t:>8,.0f} frames/s)   runs: "
              + ", ".join(f"{x:.2f}" for x in runs[w]))
    print(f"  speed-up per frame (wall): {med[rev] / med['this']:.2f}x  (target >= 2x)")
    mc = {w: float(np.median(v)) for w, v in cpu.items()}
    print("one process, no pool, CPU seconds (a busy machine inflates these far less):")
    for w, t in mc.items():
        print(f"  {w:<8} {t:6.2f} s  ({frames / t:>8,.0f} frames per CPU-second)   runs: "
              + ", ".join(f"{x:.2f}" for x in cpu[w]))
    print(f"  speed-up per frame (CPU): {mc[rev] / mc['this']:.2f}x  (target >= 2x)")


def bench_add(paths: list[Path], tmp: Path, full_build_s: float, full_frames: int) -> None:
    """``Database.add`` of the last ~10% of the files to an index of the others."""
    files = [str(f) for f in find_sources(paths)]
    n_old = len(files) - max(1, len(files) // 10)
    listing = tmp / "files.txt"
    listing.write_text("\n".join(files))
    a = _run_phase(["add", str(tmp / "add.dmgidx"), str(listing), str(n_old)])
    (tmp / "add.dmgidx").unlink(missing_ok=True)
    share = a["new_frames"] / a["frames"]
    print(f"\nindex add: {a['new_clips']} clips ({a['new_frames']:,} frames, {share:.0%} of "
          f"the frames) added to an index of {n_old} in {a['add_s']:.2f} s = "
          f"{a['add_s'] / full_build_s:.0%} of a full build + save ({full_build_s:.2f} s of "
          f"{full_frames:,} frames); the rest of the cost is rewriting the file and the "
          "kd-tree over all frames")


def print_targets(res: dict, label: str) -> None:
    b, w = res["build"], res["warm"]
    k64 = w["knn"]["64"] if "64" in w["knn"] else w["knn"][64]
    mem = max(b["rss"]["self"] + b["rss"]["children"], w["rss_warm"])
    rows = [
        (f"{label} cold build", f"{b['build_s']:.2f} s", f"<= {TARGETS['build_s']:g} s",
         b["build_s"] <= TARGETS["build_s"]),
        ("warm start (load + first query)", f"{w['load_s'] + w['first_query_s']:.3f} s",
         f"<= {TARGETS['warm_s']:g} s", w["load_s"] + w["first_query_s"] <= TARGETS["warm_s"]),
        ("index memory (build parent + worker, or serving)", _mib(mem), "<= 1 GiB",
         mem <= TARGETS["memory_bytes"]),
        ("kNN k=64 single query (median)", _fmt_us(k64["single_med_s"]),
         f"<= {TARGETS['knn64_single_us']:g} µs",
         k64["single_med_s"] * 1e6 <= TARGETS["knn64_single_us"]),
        ("kNN k=64 speedup vs naive brute force (single)",
         f"{k64['naive_single_s'] / k64['single_med_s']:.0f}x", f">= {TARGETS['knn64_speedup']:g}x",
         k64["naive_single_s"] / k64["single_med_s"] >= TARGETS["knn64_speedup"]),
    ]
    print(f"\ntargets ({label}):")
    for what, got, target, ok in rows:
        print(f"  {what:<50} {got:>12}  {target:>10}  {'PASS' if ok else 'MISS'}")
    # The target's baseline is numpy brute force as written above (norm + argpartition). The
    # BLAS form is a far stronger baseline that no exact index reaches 100x against here (an
    # HNSW graph, approximate, measured 34 µs at 98.5% recall: ~70x); shown, not judged.
    single = k64["brute_single_s"] / k64["single_med_s"]
    batched = k64["brute_batch_s"] / k64["batch_s"]
    print(f"  reference: k=64 vs BLAS brute force {single:.0f}x single, {batched:.0f}x batched "
          "(no target)")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="dataset 1 only")
    p.add_argument("--queries", type=int, default=1000, help="single queries timed per k")
    p.add_argument("--workers", type=int, default=None, help="build worker processes")
    p.add_argument("--baseline", default="912c1c2", metavar="REV",
                   help="commit whose cold build is timed against this tree's ('' for none)")
    p.add_argument("--repeats", type=int, default=3, help="builds per side of that comparison")
    p.add_argument("--compare-only", action="store_true",
                   help="only the cold builds against --baseline (dataset 2)")
    p.add_argument("--phase", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
    args = p.parse_args(argv)

    if args.phase:
        kind, *rest = args.phase
        if kind == "build":
            index, workers, *paths = rest
            out = phase_build(paths, index, int(workers) or None)
        elif kind == "file":
            index, workers, *paths = rest
            out = phase_file(paths, index, int(workers) or None)
        elif kind == "cpu":
            index, *paths = rest
            out = phase_cpu(paths, index)
        elif kind == "add":
            out = phase_add(*rest[:2], int(rest[2]))
        elif kind == "open":
            cache, *paths = rest
            out = phase_open(paths, cache)
        else:
            out = phase_warm(rest[0], int(rest[1]))
        print(json.dumps(out))
        return 0

    print_machine()
    if args.compare_only:
        with tempfile.TemporaryDirectory(prefix="dmg-bench-index-") as t:
            data2, _, how = _dataset2(Path(t))
            print(f"\ndataset 2: {how}")
            compare_builds(args.baseline or "912c1c2", [data2], Path(t), args.repeats,
                           args.workers)
        return 0
    d1 = _shared_data() / "bandai-namco-1"
    if not d1.is_dir():
        raise SystemExit(f"{d1} not found")
    with tempfile.TemporaryDirectory(prefix="dmg-bench-index-") as t:
        tmp = Path(t)
        r1 = bench_dataset("bandai-namco-1", [d1], tmp, args.queries, args.workers)
        if args.quick:
            print_targets(r1, "dataset 1")
            print("\n(--quick: the build target is set for dataset 2; dataset 1 is ~9x smaller)")
            return 0
        data2, unpack_s, how = _dataset2(tmp)
        print(f"\ndataset 2: {how}" + (f" in {unpack_s:.1f} s (not part of the build)"
                                        if unpack_s is not None else ""))
        r2 = bench_dataset("bandai-namco-2", [data2], tmp, args.queries, args.workers)
        print_targets(r2, "dataset 2")
        b2 = r2["build"]
        bench_add([data2], tmp, b2["build_s"] + b2["save_s"], b2["frames"])
        if args.baseline:
            compare_builds(args.baseline, [data2], tmp, args.repeats, args.workers)
        if not os.environ.get("DMG_BENCH_CACHE"):
            shutil.rmtree(tmp / "cache", ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
