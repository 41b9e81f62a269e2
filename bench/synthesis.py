"""Benchmark of in-process synthesis: per-pair latency, time to first segment, where the
time goes, and how latency grows with the database size.

    python bench/synthesis.py                           # defaults below
    python bench/synthesis.py --clips 10 --no-large     # quicker
    python bench/synthesis.py --d2 train.dmgidx --holdout DIR --d1 d1.dmgidx

Without --d1/--d2/--holdout it uses (and first builds) bench/holdout.py's split: every tenth
dataset-2 clip held out, the rest indexed, from ``$DMG_DATA``.

Keys come from held-out clips (explicit poses every gap seconds, clip excluded from the
search if the index holds it). Prints:
1. the machine;
2. per gap (1, 2, 4 s) on the dataset-2 index: per-pair latency median/p95 (diagnostics
   ``ms``), search vs assemble+refine split (``search_ms`` vs ``ms - search_ms``) and time to
   first segment (wall time from the call, validation and key resolution included);
3. a cProfile of the 2-s run, top functions by cumulative time;
4. latency at 2 s against database size: dataset 1, dataset 2, and dataset 2 enlarged in
   memory by mirroring (X reflected, left/right joints swapped by name) and time-stretching
   (x0.8 / x1.25 by slerp) to ~1.4 M frames.
Targets: median <= 50 ms, p95 <= 150 ms per 2-s pair; first segment <= 100 ms; sub-linear
growth with database size.
"""

from __future__ import annotations

import argparse
import cProfile
import glob
import io
import os
import pstats
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench._machine import print_machine  # noqa: E402
from bench.holdout import make_split  # noqa: E402
from dmg.evaluation.protocol import key_frames  # noqa: E402
from dmg.index import Database  # noqa: E402
from dmg.io import load_motion  # noqa: E402
from dmg.motion import features as feat  # noqa: E402
from dmg.motion import rotations as rot  # noqa: E402
from dmg.motion.skeleton import Motion  # noqa: E402
from dmg.synthesis import ExplicitPose, Keyframe, SynthesisOptions, synthesize  # noqa: E402


def _keys(m: Motion, db: Database, gap_s: float) -> list[Keyframe]:
    """Explicit-pose keys on the evaluation protocol's frames (its regular grid)."""
    lrot = rot.normalize(np.asarray(m.local_rotations, np.float64))
    root = np.asarray(m.root_positions, np.float64)
    return [Keyframe(time_s=int(f) / db.fps, pose=ExplicitPose(root[f], lrot[f]))
            for f in key_frames(m.num_frames, db.fps, gap_s)]


def run(db: Database, motions: list[Motion], gap_s: float) -> dict[str, list[float]]:
    """Synthesize through every clip with keys every ``gap_s``; per-pair and first times."""
    out: dict[str, list[float]] = {"ms": [], "search_ms": [], "first_ms": [], "connected": []}
    for m in motions:
        keys = _keys(m, db, gap_s)
        if len(keys) < 2:
            continue
        opts = SynthesisOptions(exclude_clips=[m.name] if db.has_clip(m.name) else [])
        t0 = time.perf_counter()
        try:
            for i, s in enumerate(synthesize(db, keys, opts)):
                if i == 0:
                    out["first_ms"].append((time.perf_counter() - t0) * 1000.0)
                out["ms"].append(s.diagnostics.ms)
                out["search_ms"].append(s.diagnostics.search_ms)
                out["connected"].append(float(s.connected))
        except Exception as e:  # an engine crash is reported, the benchmark goes on
            print(f"  {m.name} at {gap_s:g} s: synthesis failed: {type(e).__name__}: {e}")
    return out


def _stats(x: list[float]) -> str:
    if not x:
        return "n/a"
    a = np.asarray(x)
    return f"median {np.median(a):6.1f}  p95 {np.percentile(a, 95):6.1f}  max {a.max():6.1f}"


def report(name: str, r: dict[str, list[float]]) -> None:
    rest = [a - b for a, b in zip(r["ms"], r["search_ms"], strict=True)]
    ok = float(np.mean(r["connected"])) if r["ms"] else 0.0
    print(f"  {name}: {len(r['ms'])} pairs, connected {ok:.1%}")
    print(f"    per pair ms        {_stats(r['ms'])}")
    print(f"    search ms          {_stats(r['search_ms'])}")
    print(f"    assemble+refine ms {_stats(rest)}")
    print(f"    first segment ms   {_stats(r['first_ms'])}")


# --------------------------------------------------------------------------------------------
# Enlarged database (in memory)


def _mirror_map(names: tuple[str, ...]) -> np.ndarray:
    idx = {n: i for i, n in enumerate(names)}
    out = np.arange(len(names))
    for i, n in enumerate(names):
        for a, b in (("_L", "_R"), ("_R", "_L"), ("Left", "Right"), ("Right", "Left")):
            if n.endswith(a) or a in n:
                other = n.replace(a, b)
                if other in idx:
                    out[i] = idx[other]
                    break
    return out


def enlarge(db: Database, stretches: tuple[float, ...] = (1.25,)) -> Database:
    """Dataset + its mirror, each also time-stretched by ``stretches`` (slerp/lerp), built
    from the arrays (features recomputed from the transformed global positions)."""
    sw = _mirror_map(db.skeleton.names)
    lr = np.asarray(db.local_rotations)
    rp = np.asarray(db.root_positions)
    gp = np.asarray(db.global_positions)
    con = np.asarray(db.contacts)
    # Mirror in X: positions x -> -x; rotations (w, x, y, z) -> (w, x, -y, -z); swap sides.
    m_lr = lr[:, sw] * np.array([1, 1, -1, -1], np.float32)
    m_rp = rp * np.array([-1, 1, 1], np.float32)
    m_gp = gp[:, sw] * np.array([-1, 1, 1], np.float32)
    m_con = con[:, [2, 3, 0, 1]]
    parts = [(lr, rp, gp, con, ""), (m_lr, m_rp, m_gp, m_con, "~mirror")]
    starts, stops = np.asarray(db.clip_starts), np.asarray(db.clip_stops)
    for s in stretches:
        for lr_, rp_, gp_, con_, tag in list(parts[:2]):
            L, R, G, C = [], [], [], []
            for a, b in zip(starts, stops, strict=True):
                n = int(b - a)
                n_out = max(2, int(round(n * s)))
                src = np.linspace(0.0, n - 1.0, n_out)
                i0 = np.floor(src).astype(np.int64)
                i1 = np.minimum(i0 + 1, n - 1)
                t = (src - i0).astype(np.float64)
                q0, q1 = lr_[a + i0].astype(np.float64), lr_[a + i1].astype(np.float64)
                L.append(rot.slerp(q0, q1, np.broadcast_to(t[:, None], q0.shape[:2]))
                         .astype(np.float32))
                R.append((rp_[a + i0] + t[:, None] * (rp_[a + i1] - rp_[a + i0]))
                         .astype(np.float32))
                G.append((gp_[a + i0] + t[:, None, None] * (gp_[a + i1] - gp_[a + i0]))
                         .astype(np.float32))
                C.append(con_[a + np.round(src).astype(np.int64)])
            parts.append((np.concatenate(L), np.concatenate(R), np.concatenate(G),
                          np.concatenate(C), f"{tag}~x{s:g}"))
    names, labels, sources, lengths = [], [], [], []
    for p in parts:
        if p[4] == "" or "~x" not in p[4]:
            ls = (stops - starts).tolist()
        else:
            ls = [max(2, int(round(int(b - a) * float(p[4].split("~x")[1]))))
                  for a, b in zip(starts, stops, strict=True)]
        lengths += ls
        names += [n + p[4] for n in db.clip_names]
        labels += db.clip_labels
        sources += db.clip_sources
    lengths_a = np.asarray(lengths, np.int64)
    new_stops = np.cumsum(lengths_a)
    gpos = np.concatenate([p[2] for p in parts])
    leg = float(db.leg_lengths[0])
    arrays = {
        "local_rotations": np.concatenate([p[0] for p in parts]),
        "root_positions": np.concatenate([p[1] for p in parts]),
        "global_positions": gpos,
        "features": feat.features(gpos, db.roles, leg).astype(np.float32),
        "contacts": np.concatenate([p[3] for p in parts]),
        "clip_starts": new_stops - lengths_a,
        "clip_stops": new_stops,
        "clip_ids": np.repeat(np.arange(len(names), dtype=np.int32), lengths_a),
        "skeleton_ids": np.zeros(int(new_stops[-1]), np.int16),
        "offsets": np.asarray(db.offsets),
        "leg_lengths": np.asarray(db.leg_lengths),
    }
    meta = dict(db.meta)
    meta.update(clip_names=names, clip_labels=labels, clip_sources=sources)
    return Database(arrays, meta)


# --------------------------------------------------------------------------------------------


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--split", type=Path, default=Path(os.environ.get(
        "DMG_BENCH_CACHE", Path.home() / ".cache" / "dmg" / "bench")) / "split",
        help="folder of bench/holdout.py's split, built there if missing "
             "(default $DMG_BENCH_CACHE/split or ~/.cache/dmg/bench/split)")
    ap.add_argument("--d1", help="dataset-1 index (default: the split's)")
    ap.add_argument("--d2", help="dataset-2 index without the held-out clips (the split's)")
    ap.add_argument("--holdout", help="held-out dataset-2 clips (default: the split's)")
    ap.add_argument("--clips", type=int, default=30, help="held-out clips to key from")
    ap.add_argument("--no-large", action="store_true", help="skip the ~1.4 M-frame database")
    ap.add_argument("--no-profile", action="store_true")
    args = ap.parse_args()
    print_machine()
    if not (args.d1 and args.d2 and args.holdout):
        d2, holdout, d1 = make_split(args.split)
        args.d2, args.holdout, args.d1 = args.d2 or d2, args.holdout or holdout, args.d1 or d1
    files = sorted(glob.glob(os.path.join(args.holdout, "*.bvh")))
    # Spread the chosen clips over the content labels (files are sorted by content).
    pick = np.linspace(0, len(files) - 1, min(args.clips, len(files))).round().astype(int)
    motions = []
    for i in sorted(set(pick.tolist())):
        m = load_motion(files[i])
        m.name = Path(files[i]).stem
        motions.append(m)
    print(f"keys from {len(motions)} held-out clips of {args.holdout}")

    t = time.perf_counter()
    d2 = Database.load(args.d2)
    d2.prepare()
    print(f"\ndataset 2 ({args.d2}): {d2.num_frames} frames, {d2.num_clips} clips, "
          f"load+prepare {time.perf_counter() - t:.2f} s")
    run(d2, motions[:2], 2.0)  # warm caches (contact tables, kd-tree pages)
    results = {}
    for gap in (1.0, 2.0, 4.0):
        results[gap] = run(d2, motions, gap)
        report(f"gap {gap:g} s", results[gap])

    if not args.no_profile:
        print("\nprofile of the 2-s run (top 18 by cumulative time):")
        pr = cProfile.Profile()
        pr.enable()
        run(d2, motions, 2.0)
        pr.disable()
        s = io.StringIO()
        pstats.Stats(pr, stream=s).sort_stats("cumulative").print_stats(18)
        print("\n".join(line for line in s.getvalue().splitlines()[6:] if line.strip()))

    print("\nlatency at 2 s against database size:")
    sizes = []
    d1 = Database.load(args.d1)
    d1.prepare()
    dbs = [("dataset 1", d1), ("dataset 2", d2)]
    if not args.no_large:
        t = time.perf_counter()
        big = enlarge(d2)
        big.prepare()
        print(f"  (enlarged database built in {time.perf_counter() - t:.1f} s)")
        dbs.append(("dataset 2 x mirror x stretch", big))
    for name, db in dbs:
        run(db, motions[:2], 2.0)
        r = results[2.0] if db is d2 else run(db, motions, 2.0)
        sizes.append((db.num_frames, float(np.median(r["ms"])) if r["ms"] else float("nan")))
        report(f"{name} ({db.num_frames} frames)", r)
    if len(sizes) >= 2:
        f = np.log([s[0] for s in sizes])
        ms = np.log([s[1] for s in sizes])
        slope = float(np.polyfit(f, ms, 1)[0])
        print(f"  growth exponent (log median ms vs log frames): {slope:.2f} "
              f"({'sub-linear' if slope < 1 else 'linear or worse'})")
    med2 = float(np.median(results[2.0]["ms"]))
    p952 = float(np.percentile(results[2.0]["ms"], 95))
    first = float(np.median(results[2.0]["first_ms"]))
    print(f"\ntargets (2 s): median {med2:.1f} ms (<= 50: {'met' if med2 <= 50 else 'NOT met'}), "
          f"p95 {p952:.1f} ms (<= 150: {'met' if p952 <= 150 else 'NOT met'}), first segment "
          f"median {first:.1f} ms (<= 100: {'met' if first <= 100 else 'NOT met'})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
