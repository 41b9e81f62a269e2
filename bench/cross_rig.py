"""Keys on another rig than the index (#15): the cross-rig holdout, the cost of the rig
transfer and of resampling, and a picture.

    python bench/cross_rig.py                                  # the defaults below
    python bench/cross_rig.py --index /tmp/split3/d2_train.dmgidx --gap 1 --png /tmp/x.png

1. Cross-rig holdout: CMU locomotion clips (subject 02's walks and run, subject 03's walks on
   uneven terrain; ASF/AMC at 120 fps) keyed every ``--gap`` s against a Bandai index
   (dataset 2 by default), synthesized on the CMU rig at 120 fps and scored against the CMU
   ground truth (``dmg eval``'s protocol, :func:`dmg.evaluation.protocol.evaluate_clip`),
   interpolation on the same rig as the baseline. Prints per clip and the means: NPSS
   (dmg, interpolation, ratio; target <= 0.6), MPJPE, foot skate against ground truth's
   (target <= 1.3x), snap frames (target 0; thresholds from the CMU ground truth of all the
   clips) and the share of pairs connected (target 100%).
2. Cost: per pair, the time of the transfer onto the keys' rig (:func:`dmg.synthesis.rig.
   pair_on_rig`: retarget, keys' residual, foot IK, resample) against the database-rig
   synthesis of the same pair (target <= 15% of the pair's latency); and resampling a 2-s
   pair (61 frames at 30 fps, 31 joints) to 120 fps (target <= 5 ms), cubic and linear.
3. ``--png``: a result on the CMU rig over its ground truth and the interpolation, stick
   figures over time (:func:`dmg.evaluation.preview.render_comparison`).
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

from _machine import print_machine  # noqa: E402

from dmg.evaluation import protocol as ev  # noqa: E402
from dmg.evaluation.preview import render_comparison  # noqa: E402
from dmg.index import Database  # noqa: E402
from dmg.io import load_motion  # noqa: E402
from dmg.motion import snaps  # noqa: E402
from dmg.motion.resample import resample_arrays  # noqa: E402
from dmg.motion.rigmap import find_joint_map  # noqa: E402
from dmg.synthesis import SynthesisOptions, synthesize  # noqa: E402
from dmg.synthesis import rig as rigmod  # noqa: E402
from dmg.synthesis.keys import keyframes_at  # noqa: E402

DATA = Path("/work/shared/data")
CLIPS = ("02/02_01", "02/02_02", "02/02_03", "03/03_01", "03/03_02", "03/03_03", "03/03_04")


def holdout(db: Database, data: Path, gap: float, png: Path | None) -> None:
    motions = []
    for c in CLIPS:
        m = load_motion(data / "cmu-asfamc" / f"{c}.amc")
        m.name = c
        motions.append(m)
    thr = snaps.joint_thresholds([(m.global_positions(), m.fps) for m in motions])
    rows = []
    print(f"\n1. cross-rig holdout: CMU clips keyed every {gap:g} s, index "
          f"{db.num_frames} frames at {db.fps:g} fps, output on the CMU rig at 120 fps")
    print(f"{'clip':9s} {'s':>5s} {'pairs':>6s} {'conn':>5s} {'NPSS dmg':>9s} {'interp':>7s} "
          f"{'ratio':>6s} {'MPJPE':>6s} {'interp':>7s} {'skate':>6s} {'GT':>5s} {'x GT':>5s} "
          f"{'snaps':>5s} {'key mm':>7s} {'ms/pair':>8s}")
    shown = None
    for m in motions:
        t0 = time.perf_counter()
        r = ev.evaluate_clip(db, m, gap, SynthesisOptions(), keep_motions=png is not None,
                             snap_thresholds=thr)
        d, i = r.metrics["dmg"], r.metrics["interpolation"]
        row = {
            "clip": m.name, "s": m.duration_s, "pairs": len(r.connected),
            "connected": float(np.mean(r.connected)), "npss": d["npss"], "npss_i": i["npss"],
            "mpjpe": d["mpjpe_cm"], "mpjpe_i": i["mpjpe_cm"], "skate": d["foot_skate_cm_s"],
            "skate_gt": d["gt_foot_skate_cm_s"], "snaps": d["snap_frames"],
            "key_mm": d["key_error_mm"], "ms": float(np.mean(r.pair_ms)),
        }
        rows.append(row)
        print(f"{m.name:9s} {m.duration_s:5.1f} {row['pairs']:6d} {row['connected']:5.0%} "
              f"{row['npss']:9.3f} {row['npss_i']:7.3f} {row['npss'] / row['npss_i']:6.2f} "
              f"{row['mpjpe']:6.1f} {row['mpjpe_i']:7.1f} {row['skate']:6.2f} "
              f"{row['skate_gt']:5.2f} {row['skate'] / row['skate_gt']:5.2f} "
              f"{int(row['snaps']):5d} {row['key_mm']:7.3f} {row['ms']:8.0f}"
              f"   ({time.perf_counter() - t0:.1f} s)")
        if png is not None and shown is None and r.motions is not None:
            shown = r
    pairs = sum(r["pairs"] for r in rows)
    conn = sum(r["connected"] * r["pairs"] for r in rows) / pairs

    def mean(k: str) -> float:
        return float(np.mean([r[k] for r in rows]))

    print(f"{'mean':9s} {'':5s} {pairs:6d} {conn:5.0%} {mean('npss'):9.3f} {mean('npss_i'):7.3f} "
          f"{mean('npss') / mean('npss_i'):6.2f} {mean('mpjpe'):6.1f} {mean('mpjpe_i'):7.1f} "
          f"{mean('skate'):6.2f} {mean('skate_gt'):5.2f} {mean('skate') / mean('skate_gt'):5.2f} "
          f"{int(sum(r['snaps'] for r in rows)):5d} {max(r['key_mm'] for r in rows):7.3f} "
          f"{mean('ms'):8.0f}")
    print(f"targets: NPSS ratio <= 0.6 ({mean('npss') / mean('npss_i'):.2f}), foot skate <= "
          f"1.3x GT ({mean('skate') / mean('skate_gt'):.2f}x), 0 snap frames "
          f"({int(sum(r['snaps'] for r in rows))}), 100% connected ({conn:.0%})")
    if png is not None and shown is not None and shown.motions is not None:
        ms = shown.motions.motions
        names = ["ground truth", "dmg", "interpolation"]
        jm = find_joint_map(ms["ground truth"].skeleton)
        render_comparison([ms[n] for n in names], png, labels=names,
                          keyframes=[int(k) for k in shown.motions.keys],
                          title=f"{shown.clip}: keys every {gap:g} s on the CMU rig, "
                                f"Bandai index",
                          foot_joints=[jm.foot_l, jm.toe_l, jm.foot_r, jm.toe_r], poses=10)
        print(f"wrote {png}")


def cost(db: Database, data: Path, gap: float) -> None:
    print("\n2. cost")
    m = load_motion(data / "cmu-asfamc" / "02" / "02_01.amc")
    frames = list(range(0, m.num_frames, round(gap * m.fps)))
    keys = keyframes_at(m, frames)
    opts = SynthesisOptions(fps=m.fps)
    shares, rig_ms, core_ms = [], [], []
    for _ in range(3):
        t = time.perf_counter()
        req, db_keys = rigmod.prepare(db, keys, opts, m.skeleton)
        prep = (time.perf_counter() - t) * 1000
        segs = list(synthesize(db, db_keys, replace(opts, fps=None), skeleton=db.skeleton))
        last = None
        for s in segs:
            lrot = np.asarray(s.motion.local_rotations, np.float64)
            root = np.asarray(s.motion.root_positions, np.float64)
            if last is not None:
                lrot, root = np.concatenate([last[0][None], lrot]), np.concatenate(
                    [last[1][None], root])
            last = (lrot[-1], root[-1])
            t = time.perf_counter()
            rigmod.pair_on_rig(req, s.pair_index, lrot, root)
            ms = (time.perf_counter() - t) * 1000 + prep / len(segs)
            rig_ms.append(ms)
            core_ms.append(s.diagnostics.ms)
            shares.append(ms / (ms + s.diagnostics.ms))
    print(f"rig transfer per pair (keys every {gap:g} s, CMU rig, 120 fps): median "
          f"{np.median(rig_ms):.1f} ms against {np.median(core_ms):.1f} ms of database-rig "
          f"synthesis: {np.median(shares):.1%} of the pair's latency (target <= 15%)")
    rng = np.random.default_rng(0)
    lrot = np.asarray(m.local_rotations[:241:4], np.float64)  # a 2-s pair at 30 fps
    root = np.asarray(m.root_positions[:241:4], np.float64)
    assert lrot.shape[0] == 61
    pos = np.linspace(0.0, 60.0, 241)
    for method in ("cubic", "linear"):
        ts = []
        for _ in range(50):
            t = time.perf_counter()
            resample_arrays(lrot, root + rng.normal(0, 1e-9, root.shape), pos, method)
            ts.append((time.perf_counter() - t) * 1000)
        print(f"resampling a 2-s pair (61 frames at 30 fps, {lrot.shape[1]} joints) to 120 fps, "
              f"{method}: median {np.median(ts):.2f} ms (target <= 5 ms)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--index", default="/tmp/split3/d2_train.dmgidx")
    ap.add_argument("--data", default=str(DATA))
    ap.add_argument("--gap", type=float, default=1.0)
    ap.add_argument("--png", default=None, help="picture of one result (PNG)")
    args = ap.parse_args()
    print_machine()
    t = time.perf_counter()
    db = Database.load(args.index)
    print(f"index {args.index}: {db.num_frames} frames, {len(db.clip_names)} clips "
          f"({time.perf_counter() - t:.1f} s to load)")
    holdout(db, Path(args.data), args.gap, Path(args.png) if args.png else None)
    cost(db, Path(args.data), args.gap)


if __name__ == "__main__":
    main()
