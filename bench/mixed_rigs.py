"""Mixed-rig index (#15): build time and quality on held-out keys per rig.

Builds two indexes in this run: **A** = Bandai Namco dataset 1 (one rig, 22 joints, 30 fps)
and **B** = dataset 1 + CMU subjects 02 and 03 (31 joints, 120 fps, stored retargeted onto
the Bandai skeleton at 30 fps by :mod:`dmg.index.rigs`). Then, for a few held-out clips of
each rig (each clip excluded from the search when the index holds it), keys every ``--gap``
seconds are synthesized on the clip's own rig at its own rate and scored against the clip
(in-between frames; :func:`dmg.evaluation.protocol.score`), beside interpolation on the same
rig. Prints the machine, the build times (and the retargeting's share) and one row per clip,
index and method, then the mean per rig and index::

    DMG_DATA=../shared/data python bench/mixed_rigs.py [--gap 1] [--seconds 6] [--workers 2]
                                                       [--plot mixed_rigs.png]

``--plot`` draws the per-rig means (L2P, NPSS, foot skate) as grouped bars.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

from _machine import print_machine  # noqa: E402

from dmg.evaluation.protocol import interpolate_keys, key_frames, score  # noqa: E402
from dmg.index import Database  # noqa: E402
from dmg.io import load_motion  # noqa: E402
from dmg.motion.rigmap import find_joint_map  # noqa: E402
from dmg.motion.skeleton import Motion  # noqa: E402
from dmg.synthesis import SynthesisOptions, concatenate, synthesize  # noqa: E402
from dmg.synthesis.keys import keyframes_at  # noqa: E402

HELD_OUT = {
    "bandai": ["dataset-1_walk_tired_001.bvh", "dataset-1_walk_sad_002.bvh",
               "dataset-1_run_happy_001.bvh"],
    "cmu": ["02/02_01.amc", "02/02_02.amc", "03/03_01.amc", "03/03_02.amc"],
}


def _score_clip(db: Database, m: Motion, gap: float, seed: int) -> dict[str, dict[str, float]]:
    keys_f = key_frames(m.num_frames, m.fps, gap)
    keys = keyframes_at(m, keys_f.tolist())
    opts = SynthesisOptions(seed=seed, fps=m.fps,
                            exclude_clips=[m.name] if db.has_clip(m.name) else [])
    t0 = time.perf_counter()
    segs = list(synthesize(db, keys, opts, skeleton=m.skeleton))
    wall = time.perf_counter() - t0
    out = concatenate(segs)
    n = int(keys_f[-1]) + 1
    gt = m.slice(0, n)
    feet = find_joint_map(m.skeleton).joint_roles().contact_joints
    res = {"dmg": score(m.skeleton, gt.local_rotations, gt.root_positions,
                        out.local_rotations, out.root_positions, keys_f, m.fps, feet)}
    res["dmg"]["connected_pct"] = 100.0 * np.mean([s.connected for s in segs])
    res["dmg"]["ms_per_pair"] = 1000.0 * wall / len(segs)
    il, ir = interpolate_keys(m.local_rotations, m.root_positions, keys_f)
    res["interp"] = score(m.skeleton, gt.local_rotations, gt.root_positions, il, ir, keys_f,
                          m.fps, feet)
    return res


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    data = Path(os.environ.get("DMG_DATA", REPO.parent / "shared" / "data"))
    p.add_argument("--bandai", type=Path, default=data / "bandai-namco-1" / "data")
    p.add_argument("--cmu", type=Path, default=data / "cmu-asfamc")
    p.add_argument("--gap", type=float, default=1.0, help="key spacing, seconds")
    p.add_argument("--seconds", type=float, default=6.0, help="length of each held-out clip")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--plot", type=Path, default=None, help="PNG of the per-rig means")
    a = p.parse_args(argv)
    print_machine()

    t0 = time.perf_counter()
    dba = Database.build([a.bandai], progress=False, workers=a.workers)
    ta = time.perf_counter() - t0
    t0 = time.perf_counter()
    dbb = Database.build([a.bandai, a.cmu / "02", a.cmu / "03"], progress=False,
                         workers=a.workers)
    tb = time.perf_counter() - t0
    rt = float(dbb.meta.get("retarget_time_s") or 0.0)
    print(f"\nbuild A (Bandai-1):       {ta:6.2f} s  {dba.num_clips} clips, {dba.num_frames} "
          f"frames")
    print(f"build B (Bandai-1 + CMU): {tb:6.2f} s  {dbb.num_clips} clips, {dbb.num_frames} "
          f"frames; retargeting {rt:.2f} s ({100 * rt / tb:.0f} % of the build), "
          f"B/A {tb / ta:.2f}x")
    for r in dbb.rigs:
        print(f"  rig {r.name}: {r.skeleton.num_joints} joints, {r.clip_count} clips, "
              f"{r.source}")

    cols = ("l2p_cm", "npss", "foot_skate_cm_s", "gt_foot_skate_cm_s", "key_error_mm")
    print(f"\nkeys every {a.gap:g} s, first {a.seconds:g} s of each clip, output on the clip's "
          "rig at its rate")
    print(f"{'rig':7} {'clip':28} {'index':5} {'method':7} " + " ".join(f"{c:>10}" for c in
          ("L2P cm", "NPSS", "skate", "gt skate", "key mm", "conn %", "ms/pair")))
    means: dict[tuple[str, str, str], list[list[float]]] = {}
    for rig, files in HELD_OUT.items():
        folder = a.bandai if rig == "bandai" else a.cmu
        for f in files:
            m = load_motion(folder / f)
            m = m.slice(0, min(m.num_frames, int(round(a.seconds * m.fps)) + 1))
            for name, db in (("A", dba), ("B", dbb)):
                res = _score_clip(db, m, a.gap, a.seed)
                for method, r in res.items():
                    row = [r[c] for c in cols] + [r.get("connected_pct", np.nan),
                                                  r.get("ms_per_pair", np.nan)]
                    means.setdefault((rig, name, method), []).append(row)
                    print(f"{rig:7} {m.name:28} {name:5} {method:7} "
                          + " ".join(f"{v:10.3f}" for v in row), flush=True)
    print("\nmean per rig, index and method")
    mean = {k: np.nanmean(np.array(rows), axis=0) for k, rows in means.items()}
    for (rig, name, method), v in mean.items():
        print(f"{rig:7} {'(mean)':28} {name:5} {method:7} " + " ".join(f"{x:10.3f}" for x in v))
    if a.plot is not None:
        _plot(mean, a.plot, a.gap)
        print(f"wrote {a.plot}")
    return 0


def _plot(mean: dict[tuple[str, str, str], np.ndarray], path: Path, gap: float) -> None:
    bars = (("A", "dmg", "dmg, index A (Bandai-1)"), ("B", "dmg", "dmg, index B (+ CMU)"),
            ("A", "interp", "interpolation"))
    panels = ((0, "L2P (cm)"), (1, "NPSS"), (2, "foot skate (cm/s)"))
    rigs = sorted({k[0] for k in mean})
    fig, axes = plt.subplots(1, len(panels), figsize=(12, 3.6))
    for ax, (col, title) in zip(axes, panels, strict=True):
        for b, (idx, method, label) in enumerate(bars):
            vals = [mean[(r, idx, method)][col] for r in rigs]
            ax.bar(np.arange(len(rigs)) + (b - 1) * 0.27, vals, 0.27, label=label)
        ax.set_xticks(np.arange(len(rigs)), [f"keys on {r} rig" for r in rigs])
        ax.set_title(title)
    axes[0].legend(fontsize=8)
    fig.suptitle(f"held-out keys every {gap:g} s, output on the keys' rig at its rate "
                 "(lower is better)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)


if __name__ == "__main__":
    raise SystemExit(main())
