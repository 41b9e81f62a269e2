"""The evaluation split used by ``dmg eval`` and ``bench/synthesis.py``: every tenth clip of
Bandai dataset 2 held out, the other nine tenths indexed.

    python bench/holdout.py DIR            # DIR/d2_train.dmgidx, DIR/d2_holdout/, DIR/d1.dmgidx
    dmg eval --index DIR/d2_train.dmgidx --holdout DIR/d2_holdout --gap 1 --gap 2 --gap 4

Datasets come from ``$DMG_DATA`` through the registry (``dmg datasets fetch``: dataset 2's
archive is unpacked once into the cache). The held-out folder holds symbolic links to the
clips and their ``.json`` label files, nothing copied. Existing outputs are reused.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from dmg.index import Database  # noqa: E402
from dmg.io import datasets  # noqa: E402

EVERY = 10


def make_split(out: Path, every: int = EVERY) -> tuple[Path, Path, Path]:
    """``(d2_train index, d2_holdout folder, d1 index)`` under ``out``, built if missing."""
    out.mkdir(parents=True, exist_ok=True)
    train, holdout, d1 = out / "d2_train.dmgidx", out / "d2_holdout", out / "d1.dmgidx"
    if not train.exists() or not holdout.is_dir():
        d2 = datasets.fetch("bandai-namco-2")
        clips = sorted(d2.rglob("*.bvh"))
        held = clips[::every]
        kept = [c for i, c in enumerate(clips) if i % every]
        if not holdout.is_dir():
            tmp = holdout.with_name(holdout.name + ".tmp")
            tmp.mkdir(exist_ok=True)
            for c in held:
                for f in (c, c.with_suffix(".json")):
                    link = tmp / f.name
                    if f.exists() and not link.exists():
                        link.symlink_to(f.resolve())
            os.replace(tmp, holdout)
        if not train.exists():
            print(f"indexing {len(kept)} dataset-2 clips, {len(held)} held out (every {every}th)")
            Database.build(kept).save(train)
    if not d1.exists():
        print("indexing dataset 1")
        Database.build([datasets.fetch("bandai-namco-1")]).save(d1)
    return train, holdout, d1


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", type=Path, help="folder for the indexes and the held-out links")
    ap.add_argument("--every", type=int, default=EVERY, help="hold out every Nth clip")
    args = ap.parse_args()
    train, holdout, d1 = make_split(args.out, args.every)
    print(f"train index: {train}\nheld-out clips: {holdout}\ndataset-1 index: {d1}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
