"""Benchmark of cancellation: how long ``synthesize`` takes to return once its stop event is
set (the tests check *that* it stops, by counting checks; this prints *how fast*).

    python bench/cancel.py                  # dataset-1 walks and runs from $DMG_DATA
    python bench/cancel.py --repeats 20

Prints the machine, then median / max over the repeats of:
1. between pairs: the event set after a segment arrives, until the generator is exhausted;
2. during a search: a pair that cannot connect (its end key 50 m away, 200 iterations), the
   event set from another thread ``--delay-ms`` into the search, until the generator returns;
   for scale, what one iteration of that search costs uncancelled (a 20-iteration run; the
   trees, and the cost of an iteration, keep growing).
Target: both well under 0.2 s (one search iteration plus one check).
"""

from __future__ import annotations

import argparse
import os
import sys
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench._machine import print_machine  # noqa: E402
from dmg.index import Database  # noqa: E402
from dmg.synthesis import Keyframe, Placement, SynthesisOptions, synthesize  # noqa: E402

HOLDOUT = "dataset-1_walk_normal_001"
STYLES = ("normal", "angry", "masculinity", "happy", "proud", "tired")


def _database(data: Path) -> Database:
    """The test suite's small index: dataset-1 walks, turns and runs in a few styles."""
    folder = data / "bandai-namco-1" / "data"
    names = [f"dataset-1_walk_{s}_00{t}" for s in STYLES for t in (1, 2)]
    names += [f"dataset-1_walk-{d}_{s}_001" for d in ("left", "right") for s in STYLES[:2]]
    names += [f"dataset-1_run_{s}_001" for s in STYLES[:4]]
    files = [folder / f"{n}.bvh" for n in names]
    missing = [f for f in files if not f.is_file()]
    if missing:
        sys.exit(f"dataset-1 clips missing under {folder}: {missing[:2]}")
    db = Database.build(files, progress=False, workers=2)
    db.prepare()
    return db


def _options(max_iterations: int | None = None) -> SynthesisOptions:
    options = SynthesisOptions(exclude_clips=[HOLDOUT])
    if max_iterations is not None:
        options.max_iterations = max_iterations
    return options


def between_pairs_s(db: Database) -> float:
    """Seconds from setting the event after the first segment to the generator's end."""
    keys = [Keyframe(f / db.fps, clip=HOLDOUT, frame=f) for f in range(0, 180, 30)]
    stop = threading.Event()
    gen = synthesize(db, keys, _options(), stop_event=stop)
    next(gen)
    t0 = time.perf_counter()
    stop.set()
    rest = list(gen)
    elapsed = time.perf_counter() - t0
    assert rest == []
    return elapsed


def _unconnectable(db: Database) -> list[Keyframe]:
    return [Keyframe(0.0, clip=HOLDOUT, frame=0),
            Keyframe(2.0, clip=HOLDOUT, frame=60, placement=Placement(50.0, 0.0, 0.0))]


def during_search_s(db: Database, delay_s: float) -> float:
    """Seconds from setting the event (``delay_s`` into a long search) to the return."""
    stop = threading.Event()
    set_at: list[float] = []

    def fire() -> None:
        set_at.append(time.perf_counter())
        stop.set()

    timer = threading.Timer(delay_s, fire)
    gen = synthesize(db, _unconnectable(db), _options(max_iterations=200), stop_event=stop)
    timer.start()
    got = list(gen)
    end = time.perf_counter()
    timer.join()
    assert got == [] and set_at, "the search finished before the event was set: lower --delay-ms"
    return end - set_at[0]


def iteration_s(db: Database, iterations: int = 20) -> float:
    """Seconds per search iteration of the unconnectable pair, uncancelled."""
    t0 = time.perf_counter()
    (seg,) = synthesize(db, _unconnectable(db), _options(max_iterations=iterations))
    assert seg.diagnostics.iterations == iterations
    return (time.perf_counter() - t0) / iterations


def _summary(name: str, values: list[float]) -> None:
    ms = np.asarray(values) * 1000.0
    print(f"  {name:<34} median {np.median(ms):8.2f} ms   max {ms.max():8.2f} ms   "
          f"(n={ms.size})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, default=Path(os.environ.get("DMG_DATA", "data")),
                    help="folder holding bandai-namco-1/data (default $DMG_DATA)")
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--delay-ms", type=float, default=20.0,
                    help="when the event is set into the long search (default 20 ms)")
    args = ap.parse_args()
    print_machine()
    t0 = time.perf_counter()
    db = _database(args.data)
    print(f"index: {db.num_frames} frames, {len(db.clip_names)} clips "
          f"(built in {time.perf_counter() - t0:.1f} s)")
    print("cancellation latency (event set -> generator returned):")
    _summary("between pairs", [between_pairs_s(db) for _ in range(args.repeats)])
    _summary(f"during a search (set at {args.delay_ms:.0f} ms)",
             [during_search_s(db, args.delay_ms / 1000.0) for _ in range(args.repeats)])
    _summary("one iteration of it (of 20, scale)", [iteration_s(db) for _ in range(3)])


if __name__ == "__main__":
    main()
