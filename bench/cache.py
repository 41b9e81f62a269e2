"""Benchmark of the server's pair cache: what re-running an edited request costs.

    python bench/cache.py                                  # dataset 1 index, 8 rounds
    python bench/cache.py --index /tmp/split3/d2_train.dmgidx --rounds 8 --keys 10

Starts a server in this process (``--workers`` workers, ``--cache-mb``) and, per round, takes
a random request of ``--keys`` walk keys ``--gap`` s apart (a request the library synthesizes
without raising), then over gRPC:

1. ``full``: the request once, every pair computed (and cached);
2. ``repeat``: the same request again: every pair from the cache;
3. ``edit``: one key (not the first or the last) moved to another frame of its clip: its two
   pairs are computed, the others streamed from the cache;
4. ``bypass``: the edited request with ``bypass_cache``: every pair computed (for scale).

Times are wall-clock from the call to its summary at the client. The target (issue 11):
``edit`` costs at most its two computed pairs' compute time + 10 ms; the ``overhead`` column
is ``edit`` minus the compute time of the pairs it computed (``PairResult.compute_time_s``).
It also checks that the edited request's frames equal the bypass run's, bit for bit.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench._machine import print_machine  # noqa: E402
from dmg.index import Database  # noqa: E402
from dmg.synthesis import Keyframe, SynthesisOptions, synthesize  # noqa: E402
from dmg_clients.client import DmgClient, PairEvent  # noqa: E402
from dmg_server.service import _running_server  # noqa: E402

DEFAULT_INDEX = "/tmp/split3/d1.dmgidx"


def random_keys(db: Database, n: int, gap_s: float, rng: np.random.Generator) -> list[Keyframe]:
    clips = [i for i, lab in enumerate(db.clip_labels) if lab.get("content") == "walk"]
    clips = clips or list(range(db.num_clips))
    out = []
    for i in range(n):
        c = int(rng.choice(clips))
        frames = int(db.clip_stops[c] - db.clip_starts[c])
        out.append(Keyframe(time_s=i * gap_s, clip=db.clip_names[c],
                            frame=int(rng.integers(0, frames))))
    return out


def timed(client: DmgClient, keys: list[Keyframe], opts: SynthesisOptions
          ) -> tuple[float, list[PairEvent]]:
    t = time.perf_counter()
    pairs = [ev for ev in client.synthesize(keys, opts) if isinstance(ev, PairEvent)]
    return time.perf_counter() - t, pairs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--index", default=DEFAULT_INDEX)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--cache-mb", type=float, default=128.0)
    ap.add_argument("--rounds", type=int, default=8)
    ap.add_argument("--keys", type=int, default=10)
    ap.add_argument("--gap", type=float, default=1.0)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    print_machine()
    db = Database.load(args.index)
    print(f"index: {args.index}: {db.num_clips} clips, {db.num_frames} frames; "
          f"{args.keys} keys {args.gap:g} s apart, cache {args.cache_mb:g} MiB")
    rng = np.random.default_rng(args.seed)
    rows = []
    with _running_server(args.index, workers=args.workers, cache_mb=args.cache_mb) as rs, \
            DmgClient(f"127.0.0.1:{rs.port}") as client:
        client.wait_until_serving()
        print(f"\n{'round':>5} {'full ms':>8} {'repeat ms':>9} {'edit ms':>8} "
              f"{'computed':>8} {'2 pairs ms':>10} {'overhead':>8} {'bypass ms':>9} "
              f"{'identical':>9}")
        r = 0
        while len(rows) < args.rounds and r < 20 * args.rounds:
            r += 1
            keys = random_keys(db, args.keys, args.gap, rng)
            opts = SynthesisOptions(seed=int(rng.integers(0, 2**31)))
            try:
                for _ in synthesize(db, keys[:2], opts):
                    pass
            except Exception:  # noqa: BLE001 - a request the engine refuses says nothing here
                continue
            full, _ = timed(client, keys, opts)
            repeat, rep_pairs = timed(client, keys, opts)
            assert all(p.diagnostics.cached for p in rep_pairs)
            i = int(rng.integers(1, args.keys - 1))
            c = db.clip_index(keys[i].clip or "")
            frames = int(db.clip_stops[c] - db.clip_starts[c])
            edited = list(keys)
            edited[i] = replace(keys[i], frame=(int(keys[i].frame or 0) + frames // 2) % frames)
            edit, edit_pairs = timed(client, edited, opts)
            computed = [p for p in edit_pairs if not p.diagnostics.cached]
            assert sorted(p.pair_index for p in computed) == [i - 1, i], (i, computed)
            two = sum(p.compute_time_s for p in computed)
            bypass, by_pairs = timed(client, edited, replace(opts, bypass_cache=True))
            same = all(np.array_equal(a.local_rotations, b.local_rotations)
                       and np.array_equal(a.root_positions, b.root_positions)
                       for a, b in zip(edit_pairs, by_pairs, strict=True))
            rows.append((full, repeat, edit, two, edit - two, bypass, same))
            print(f"{len(rows):>5} {1000 * full:>8.1f} {1000 * repeat:>9.1f} {1000 * edit:>8.1f} "
                  f"{len(computed):>8} {1000 * two:>10.1f} {1000 * (edit - two):>8.1f} "
                  f"{1000 * bypass:>9.1f} {'yes' if same else 'NO':>9}")
    st = rs.servicer.cache.stats()
    med = [statistics.median(col) for col in list(zip(*rows, strict=True))[:6]]
    worst_over = max(row[4] for row in rows)
    print(f"\nmedian: full {1000 * med[0]:.1f} ms, repeat (all cached) {1000 * med[1]:.1f} ms, "
          f"edit {1000 * med[2]:.1f} ms = its 2 pairs {1000 * med[3]:.1f} ms + overhead "
          f"{1000 * med[4]:.1f} ms (worst {1000 * worst_over:.1f} ms; target <= 10 ms), "
          f"bypass {1000 * med[5]:.1f} ms")
    print(f"edit / bypass: {med[2] / med[5]:.2f}; frames identical in "
          f"{sum(r[6] for r in rows)}/{len(rows)} rounds")
    print(f"cache: {st.entries} pairs, {st.bytes / 2**20:.1f} MiB, {st.hits} hits, "
          f"{st.misses} misses, {st.bypassed} bypassed")


if __name__ == "__main__":
    main()
