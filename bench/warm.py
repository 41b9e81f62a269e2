"""Benchmark: is every worker warm from its first call?

    python bench/warm.py                                   # dataset 2 split, 2 + 1 workers
    python bench/warm.py --index /tmp/split3/d2_train.dmgidx --rounds 3 --calls 12
    python bench/warm.py --export                          # ExportUsd calls instead

Per round it starts two fresh servers in this process, one after the other: one as shipped
(every worker runs a warm-up synthesis before health says SERVING) and, as the baseline, one
with the warm-up off (``RunningServer.load(warm=False)``: the kd-tree prewarm only). Each has
``--workers`` regular workers plus ``--express-workers``, never recycles workers (a
recycled worker starts cold again in the baseline) and runs the regular workers at nice 0
(at the default nice 10 their times measure the other load on a shared machine more than
the worker). Once SERVING, calls go one at a
time: a regular call (``--bulk-keys`` keys: over the express budget, so it runs on a regular
worker; they take turns) and an express call (``--express-keys`` keys, on the express
worker). The keys of a kind are the same in every call; each call has its own seed and
bypasses the pair cache, so every call computes about the same work.

For every worker it prints the time to the first pair of its first call against the median of
its later calls of the same kind (with ``--export``, ExportUsd calls and the time to the end
of the file) (target: first <= 1.5x median), per round and as the median
over rounds (the machine is shared and noisy: one round's figure says little), plus the
ready time (load + start + warm-up) and each worker's warm-up time.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench._machine import print_machine  # noqa: E402
from dmg.index import Database  # noqa: E402
from dmg.synthesis import Keyframe, SynthesisOptions  # noqa: E402
from dmg_clients.client import DmgClient, PairEvent  # noqa: E402
from dmg_server.limits import Limits  # noqa: E402
from dmg_server.service import start_server  # noqa: E402

DEFAULT_INDEX = "/tmp/split3/d2_train.dmgidx"


def walk_keys(db: Database, n: int, gap_s: float, seed: int) -> list[Keyframe]:
    """``n`` keys ``gap_s`` apart on walk clips, chosen by ``seed``."""
    rng = np.random.default_rng(seed)
    clips = [i for i, lab in enumerate(db.clip_labels) if lab.get("content") == "walk"]
    clips = clips or list(range(db.num_clips))
    keys = []
    for i in range(n):
        c = int(rng.choice(clips))
        frames = int(db.clip_stops[c] - db.clip_starts[c])
        keys.append(Keyframe(time_s=i * gap_s, clip=db.clip_names[c],
                             frame=int(rng.integers(0, frames))))
    return keys


def one_server(args: argparse.Namespace, db: Database, warm: bool, seed0: int
               ) -> tuple[float, dict[int, float], dict[int, tuple[str, float, float]]]:
    """Ready seconds, warm-up ms per worker, and per worker (kind, first s, median later s)."""
    t0 = time.perf_counter()
    rs = start_server(0, host="127.0.0.1", workers=args.workers,
                      limits=Limits(express_workers=args.express_workers, max_concurrent=0,
                                    recycle_mb=0, bulk_nice=0))
    try:
        rs.load(args.index, db, warm=warm)
        ready_s = time.perf_counter() - t0
        assert rs.pool is not None
        pool = rs.pool
        warm_ms = {w.slot: w.warmup_ms for w in pool.workers}
        bulk_keys = walk_keys(db, args.bulk_keys, args.gap, seed=1)
        express_keys = walk_keys(db, args.express_keys, args.gap, seed=2)
        ttfp: dict[int, list[float]] = defaultdict(list)
        kind_of: dict[int, str] = {}
        with DmgClient(f"127.0.0.1:{rs.port}") as client:
            client.wait_until_serving()  # connects the channel, as a real client would first
            for i in range(args.calls):
                express = i % (args.workers + 1) == args.workers
                keys = express_keys if express else bulk_keys
                opts = SynthesisOptions(seed=seed0 + i, bypass_cache=True)
                before = {w.slot: w.jobs for w in pool.workers}
                t = time.perf_counter()
                first = None
                if args.export:  # the file comes after every pair: the whole call
                    client.export_usd(keys, opts)
                    first = time.perf_counter() - t
                else:
                    for ev in client.synthesize(keys, opts):
                        if isinstance(ev, PairEvent) and first is None:
                            first = time.perf_counter() - t
                ran = [w.slot for w in pool.workers if w.jobs != before[w.slot]]
                assert first is not None and len(ran) == 1, (first, ran)
                ttfp[ran[0]].append(first)
                kind_of[ran[0]] = "express" if express else "regular"
    finally:
        rs.stop(grace=1.0)
    out = {s: (kind_of[s], ts[0], statistics.median(ts[1:])) for s, ts in ttfp.items()
           if len(ts) > 1}
    return ready_s, warm_ms, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--index", default=DEFAULT_INDEX)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--express-workers", type=int, default=1)
    ap.add_argument("--rounds", type=int, default=3, help="fresh server pairs (default 3)")
    ap.add_argument("--calls", type=int, default=12, help="calls per server (default 12)")
    ap.add_argument("--bulk-keys", type=int, default=6)
    ap.add_argument("--express-keys", type=int, default=3)
    ap.add_argument("--gap", type=float, default=1.0)
    ap.add_argument("--export", action="store_true",
                    help="ExportUsd calls (usdc), timed to the end of the file, instead of "
                         "Synthesize calls timed to their first pair")
    args = ap.parse_args()
    print_machine()
    db = Database.load(args.index)
    print(f"index: {args.index}: {db.num_clips} clips, {db.num_frames} frames")
    ratios: dict[tuple[bool, int], list[float]] = defaultdict(list)
    kinds: dict[int, str] = {}
    print(f"\n{'round':>5} {'server':>10} {'ready s':>8} {'worker':>6} {'kind':>8} "
          f"{'warm-up ms':>10} {'first ms':>9} {'median ms':>10} {'ratio':>6}")
    for r in range(args.rounds):
        for warm in (True, False):
            ready_s, warm_ms, per = one_server(args, db, warm, seed0=100 * r)
            for slot, (kind, first, med) in sorted(per.items()):
                kinds[slot] = kind
                ratios[(warm, slot)].append(first / med)
                print(f"{r:>5} {'warm-up' if warm else 'cold':>10} {ready_s:>8.2f} {slot:>6} "
                      f"{kind:>8} {warm_ms[slot]:>10.0f} {1000 * first:>9.1f} "
                      f"{1000 * med:>10.1f} {first / med:>6.2f}")
            sys.stdout.flush()
    print("\nfirst call / median of later calls, median over rounds:")
    for warm in (True, False):
        row = {s: statistics.median(v) for (w, s), v in ratios.items() if w == warm}
        cells = ", ".join(f"w{s} ({kinds[s]}) {x:.2f}" for s, x in sorted(row.items()))
        print(f"  {'with warm-up' if warm else 'cold (no warm-up)':>18}: {cells}; "
              f"worst {max(row.values()):.2f}" + ("  (target <= 1.5)" if warm else ""))


if __name__ == "__main__":
    main()
