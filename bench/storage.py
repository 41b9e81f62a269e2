"""Could a frame's storage shrink? float16 rotations and/or features against the float32
index, measured on held-out clips (the ``bench/holdout.py`` split) and in bytes.

    python bench/holdout.py /tmp/split3                 # once: the split
    python bench/storage.py /tmp/split3 --limit 40 --gap 1 --gap 2

Each variant is the training index with the named arrays rounded to float16 and back (what a
float16 file would give after decoding; rotations renormalized), served from memory with a
kd-tree built over its own features; the same held-out clips, gaps and seed are evaluated
on each (``dmg.evaluation.protocol.evaluate``), and the ``dmg`` rows compared.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench._machine import print_machine  # noqa: E402
from dmg.evaluation import protocol as ev  # noqa: E402
from dmg.index import Database  # noqa: E402
from dmg.index.store import STORE_ARRAYS  # noqa: E402
from dmg.synthesis import SynthesisOptions  # noqa: E402

VARIANTS = {
    "float32 (as stored)": (),
    "float16 rotations": ("local_rotations",),
    "float16 features": ("features",),
    "float16 rotations + features": ("local_rotations", "features"),
}
SHOWN = ("l2p_cm", "mpjpe_cm", "l2q", "npss", "foot_skate_cm_s", "key_error_mm")


def variant(base: Database, halved: tuple[str, ...]) -> Database:
    arrays = {k: np.array(getattr(base, k)) for k in STORE_ARRAYS}
    for k in halved:
        a = arrays[k].astype(np.float16).astype(np.float32)
        if k == "local_rotations":
            a /= np.linalg.norm(a, axis=-1, keepdims=True)
        arrays[k] = a
    return Database(arrays, dict(base.meta))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("split", type=Path, help="folder of bench/holdout.py")
    p.add_argument("--limit", type=int, default=40, help="held-out clips evaluated")
    p.add_argument("--gap", type=float, action="append", help="key gap, s (repeatable)")
    args = p.parse_args()
    print_machine()
    base = Database.load(args.split / "d2_train.dmgidx")
    files = ev.holdout_files(args.split / "d2_holdout")
    gaps = args.gap or [1.0, 2.0]
    F = base.num_frames
    print(f"\ntraining index: {base.num_clips} clips, {F:,} frames; {args.limit} held-out "
          f"clips at gaps {', '.join(f'{g:g}' for g in gaps)} s; seed 0")
    per_frame = {k: getattr(base, k).nbytes / F for k in STORE_ARRAYS}
    total = sum(per_frame.values())
    print("stored bytes per frame (float32 index): " + ", ".join(
        f"{k} {v:.0f}" for k, v in per_frame.items() if v >= 1) + f"; total {total:.0f}")
    rows = []
    for name, halved in VARIANTS.items():
        db = variant(base, halved)
        db.prepare()
        t0 = time.perf_counter()
        report = ev.evaluate(db, files, gaps, SynthesisOptions(seed=0), limit=args.limit,
                             progress=False)
        saved = sum(per_frame[k] / 2 for k in halved)
        for r in report["table"]:
            if r["label"] == "all" and r["method"] == "dmg":
                rows.append((name, r, saved))
        print(f"  {name}: evaluated in {time.perf_counter() - t0:.0f} s", flush=True)
    print(f"\n{'variant':<30} {'gap':>4} " + " ".join(f"{m:>15}" for m in SHOWN)
          + f" {'success':>8} {'B/frame saved':>14}")
    for name, r, saved in sorted(rows, key=lambda x: (x[1]["gap_s"], list(VARIANTS).index(
            x[0]))):
        print(f"{name:<30} {r['gap_s']:>4g} " + " ".join(f"{r[m]:>15.4f}" for m in SHOWN)
              + f" {r['success']:>8.3f} {saved:>8.0f} ({saved / total:.0%})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
