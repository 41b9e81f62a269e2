"""Preview rendering time: a 200-frame GIF and an 8-pose PNG strip of a dataset-1 dance.

    python bench/preview.py [--repeats N]

The figure ``tests/test_preview.py`` used to assert as wall-clock (a 200-frame GIF under 8 s);
the test now checks what is drawn, this prints how long drawing takes.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench._machine import print_machine  # noqa: E402
from dmg.evaluation.preview import render_preview  # noqa: E402
from dmg.io import read_bvh  # noqa: E402

TARGET_GIF_S = 8.0
CLIP = "bandai-namco-1/data/dataset-1_dance-short_normal_001.bvh"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    print_machine()
    data = Path(os.environ.get("DMG_SHARED_DATA", REPO.parent / "shared" / "data"))
    motion = read_bvh(data / CLIP).slice(0, 200)
    gif, png = [], []
    with tempfile.TemporaryDirectory(prefix="dmg-bench-preview-") as t:
        for i in range(args.repeats):
            t0 = time.perf_counter()
            n = render_preview(motion, Path(t) / f"{i}.gif", keyframes=[0, 100, 199])
            gif.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            render_preview(motion, Path(t) / f"{i}.png", keyframes=[0, 100, 199], poses=8)
            png.append(time.perf_counter() - t0)
    g = min(gif)
    print(f"200-frame GIF ({n} frames): best {g:.2f} s of {args.repeats}  "
          f"(<= {TARGET_GIF_S:g} s: {'PASS' if g <= TARGET_GIF_S else 'MISS'})")
    print(f"8-pose PNG strip:          best {min(png):.2f} s of {args.repeats}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
