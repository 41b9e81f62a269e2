"""BVH read / write speed on one dataset-1 clip, and the Euler conversions behind them.

    python bench/io.py [--clip PATH] [--repeat N]

Prints the machine, then the median of ``--repeat`` runs (ms) of: ``read_bvh``, ``write_bvh``
(to a temp folder), ``rotations.from_euler`` and ``rotations.to_euler`` over the clip's
joints (the conversions at the BVH edge). Run it before and after a change in one session.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _machine import print_machine  # noqa: E402

from dmg.io.bvh import read_bvh, write_bvh  # noqa: E402
from dmg.motion import rotations as rot  # noqa: E402

DEFAULT_CLIP = "bandai-namco-1/data/dataset-1_dance-short_normal_001.bvh"


def _median_ms(fn: Callable[[], object], repeat: int) -> float:
    fn()  # warm up (header cache, imports)
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    default_shared = Path(__file__).resolve().parents[2] / "shared" / "data"
    shared = Path(os.environ.get("DMG_SHARED_DATA", default_shared))
    ap.add_argument("--clip", type=Path, default=shared / DEFAULT_CLIP)
    ap.add_argument("--repeat", type=int, default=30)
    args = ap.parse_args()
    print_machine()
    motion = read_bvh(args.clip, dtype=np.float64)
    F, J = motion.local_rotations.shape[:2]
    size_mb = args.clip.stat().st_size / 1e6
    print(f"clip: {args.clip.name}  {F} frames x {J} joints  ({size_mb:.2f} MB)")
    angles = np.random.default_rng(0).uniform(-180.0, 180.0, size=(F, J, 3))
    q = motion.local_rotations
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "out.bvh"
        rows = {
            "read_bvh": lambda: read_bvh(args.clip),
            "write_bvh": lambda: write_bvh(out, motion),
            "from_euler (F, J, 3)": lambda: rot.from_euler(np.radians(angles), "zxy"),
            "to_euler (F, J, 4)": lambda: rot.to_euler(q, "zxy"),
        }
        for name, fn in rows.items():
            print(f"  {name:22s} {_median_ms(fn, args.repeat):8.2f} ms")


if __name__ == "__main__":
    main()
