"""Random scenes on an index (issue 10; DESIGN.md, "Random scenes"): 4 keys per scene, walk or
run frames of the index placed 2-10 s apart at walking or running spacing with up to +-60
degrees of turn. Prints, by gap length: best-effort pairs, time warp (share within
0.8-1.25x, percentiles), foot skate against the database's own, snap frames, latency (median
ms per second of gap) and time to the first pair; writes a PNG and, for every scene with a
best-effort, off-speed or snapping pair, its keys file (replay: ``dmg synth --index INDEX
--keys FILE -o out.bvh``).

    python bench/scenes.py --index /tmp/split3/d2_train.dmgidx --scenes 20 --seed 1 \\
        --out /tmp/scenes
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from _machine import print_machine  # noqa: E402

from dmg.evaluation import scenes as sc  # noqa: E402
from dmg.index import Database  # noqa: E402
from dmg.io.atomic import atomic_write  # noqa: E402
from dmg.synthesis import SynthesisOptions  # noqa: E402
from dmg.synthesis.keys import dumps_keys  # noqa: E402

try:  # the snap metric (issue 10, helper h10b): counted when available
    from dmg.motion import snaps as _snaps  # type: ignore[attr-defined]  # noqa: E402
except ImportError:  # pragma: no cover - before the snap metric is merged
    _snaps = None


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--index", required=True)
    ap.add_argument("--scenes", type=int, default=20)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", type=Path, default=Path("scenes-out"))
    ap.add_argument("--budget-ms", type=float, default=None,
                    help="per-pair wall-clock budget (default: sized to the gap)")
    args = ap.parse_args()
    print_machine()
    db = Database.load(args.index)
    db.prepare(None)
    print(f"index {args.index}: {db.num_frames} frames, {len(db.clip_names)} clips")
    print(f"seed {args.seed}, {args.scenes} scenes")
    opts = SynthesisOptions(seed=args.seed)
    if args.budget_ms is not None:
        opts.budget_ms = args.budget_ms  # type: ignore[attr-defined]
    scenes = sc.make_scenes(db, args.scenes, args.seed)

    def show(p: sc.PairScore) -> None:
        flag = "ok" if p.connected and p.warp_ok else ("BEST-EFFORT" if not p.connected
                                                        else f"warp {p.time_warp:.2f}x")
        print(f"scene {p.scene:3d} pair {p.pair} {p.kind:4s} gap {p.gap_s:4.0f} s "
              f"{p.distance_m:5.1f} m turn {p.turn_deg:+4.0f}: {flag:12s} warp "
              f"{p.time_warp:.2f} skate {p.skate_ratio:.2f}x {p.ms:6.0f} ms "
              f"{p.stop_reason} {p.reason}", flush=True)

    counter = getattr(_snaps, "scene_snap_counter", None) if _snaps is not None else None
    run = sc.run_scenes(db, scenes, opts, snap_counter=counter, on_pair=show)
    rows = sc.summarize(run)
    print()
    print(sc.format_table(rows, run))
    args.out.mkdir(parents=True, exist_ok=True)
    png = args.out / "scenes.png"
    sc.plot(run, png, f"{args.scenes} random scenes, seed {args.seed}")
    print(f"wrote {png}")
    for i in run.failed_scenes:
        path = args.out / f"scene{i:03d}.keys.json"
        with atomic_write(path, "w") as f:
            f.write(dumps_keys(sc.scene_keys_json(scenes[i], opts)))
        print(f"wrote {path} (a scene with a best-effort, off-speed or snapping pair)")
    with atomic_write(args.out / "scenes.json", "w") as f:
        json.dump({"seed": args.seed, "rows": rows, "first_pair_ms": run.first_pair_ms,
                   "pairs": [vars(p) for p in run.pairs]}, f, indent=1, default=float)
    return 0


if __name__ == "__main__":
    sys.exit(main())
