"""Random scenes on an index (issue 10; DESIGN.md, "Random scenes"): 4 keys per scene, walk or
run frames of the index placed 2-10 s apart at walking or running spacing with up to +-60
degrees of turn. Prints the machine, then (:func:`dmg.evaluation.scenes.evaluate_scenes`, the
same as ``dmg eval --scenes N``) by gap length: best-effort pairs, time warp (share within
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


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--index", required=True)
    ap.add_argument("--scenes", type=int, default=20)
    ap.add_argument("--seed", type=int, action="append",
                    help="scene seed (repeatable: one run per seed; default 1)")
    ap.add_argument("--out", type=Path, default=Path("scenes-out"))
    ap.add_argument("--budget-ms", type=float, default=None,
                    help="per-pair wall-clock budget (default: sized to the gap)")
    args = ap.parse_args()
    print_machine()
    db = Database.load(args.index)
    db.prepare(None)
    print(f"index {args.index}: {db.num_frames} frames, {len(db.clip_names)} clips")
    seeds = args.seed or [1]
    merged = sc.SceneRun()
    for seed in seeds:
        out = args.out / f"seed{seed}"
        report = sc.evaluate_scenes(db, args.scenes, seed,
                                    SynthesisOptions(budget_ms=args.budget_ms), out)
        with atomic_write(out / "scenes.json", "w") as f:
            json.dump(report, f, indent=1, default=float)
        print(f"wrote {out / 'scenes.json'}\n")
        merged.pairs += [sc.PairScore(**p) for p in report["pairs"]]
        merged.first_pair_ms += report["first_pair_ms"]
        merged.first_pair_cpu_ms += report["first_pair_cpu_ms"]
    if len(seeds) > 1:
        # Every seed's pairs together: the figures by gap length over all the scenes.
        print(f"all {len(seeds)} seeds ({', '.join(map(str, seeds))}), "
              f"{len(seeds) * args.scenes} scenes:")
        print(sc.format_table(sc.summarize(merged), merged))
        png = args.out / "scenes_all.png"
        sc.plot(merged, png, f"{len(seeds) * args.scenes} random scenes, seeds "
                f"{', '.join(map(str, seeds))}")
        print(f"wrote {png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
