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
2. Cost: per clip (the long ones cut to 10 s), all that the keys' rig adds per pair
   (:func:`dmg.synthesis.rig.synthesize_on_rig` around already synthesized database-rig
   segments: keys on both rigs, transfer, keys' residual, foot IK, resampling and the
   diagnostics on the rig; best of 3) against the database-rig synthesis of the same pairs
   (their ``ms``, best of 3; target <= 15% of the pair's latency); and resampling a 2-s
   pair (61 frames at 30 fps, 31 joints) to 120 fps (target <= 5 ms), cubic and linear.
3. ``--png X.png``: the first 2 s of a walk (02_01) and of a terrain walk (03_01) on the CMU
   rig over ground truth and interpolation, stick figures over time
   (:func:`dmg.evaluation.preview.render_comparison`), written to ``X_02_02_01.png`` and
   ``X_03_03_01.png``.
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
# One walk and one uneven-terrain walk get a picture with --png.
PNG_CLIPS = ("02/02_01", "03/03_01")
COST_S = 10.0  # the cost section cuts the long clips to this many seconds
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
    shown = []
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
        if png is not None and m.name in PNG_CLIPS and r.motions is not None:
            shown.append(r)
    groups = (("02 flat", [r for r in rows if r["clip"].startswith("02/")]),
              ("03 terr", [r for r in rows if r["clip"].startswith("03/")]), ("mean", rows))
    for label, sub in groups:
        pairs = sum(r["pairs"] for r in sub)
        conn = sum(r["connected"] * r["pairs"] for r in sub) / pairs

        def mean(k: str, sub: list[dict] = sub) -> float:
            return float(np.mean([r[k] for r in sub]))

        nsnap = int(sum(r["snaps"] for r in sub))
        print(f"{label:9s} {'':5s} {pairs:6d} {conn:5.0%} {mean('npss'):9.3f} "
              f"{mean('npss_i'):7.3f} {mean('npss') / mean('npss_i'):6.2f} {mean('mpjpe'):6.1f} "
              f"{mean('mpjpe_i'):7.1f} {mean('skate'):6.2f} {mean('skate_gt'):5.2f} "
              f"{mean('skate') / mean('skate_gt'):5.2f} {nsnap:5d} "
              f"{max(r['key_mm'] for r in sub):7.3f} {mean('ms'):8.0f}")
    print(f"targets (all clips): NPSS ratio <= 0.6 ({mean('npss') / mean('npss_i'):.2f}), foot "
          f"skate <= 1.3x GT ({mean('skate') / mean('skate_gt'):.2f}x), 0 snap frames "
          f"({nsnap}), 100% connected ({conn:.0%}); '02 flat' = subject 02's walks and run on "
          "flat floor, '03 terr' = subject 03 walking on uneven terrain (raised ground the "
          "flat-floor Bandai index never has)")
    for r in shown if png is not None else []:
        assert png is not None and r.motions is not None
        ms = r.motions.motions
        names = ["ground truth", "dmg", "interpolation"]
        jm = find_joint_map(ms["ground truth"].skeleton)
        out = png.with_name(f"{png.stem}_{r.clip.replace('/', '_')}{png.suffix}")
        keys = [int(k) for k in r.motions.keys]
        # The first 2 s (three keys): a 38-s clip would not fit ten poses.
        show = [ms[n].slice(0, keys[min(2, len(keys) - 1)] + 1) for n in names]
        render_comparison(show, out, labels=names, keyframes=keys[:3],
                          title=f"{r.clip}: keys every {gap:g} s on the CMU rig, Bandai index",
                          foot_joints=[jm.foot_l, jm.toe_l, jm.foot_r, jm.toe_r], poses=10)
        print(f"wrote {out}")


def cost(db: Database, data: Path, gap: float) -> None:
    print("\n2. cost")
    rig_ms, core_ms = [], []
    for c in CLIPS:
        m = load_motion(data / "cmu-asfamc" / f"{c}.amc")
        m = m.slice(0, min(m.num_frames, int(COST_S * m.fps) + 1))
        keys = keyframes_at(m, list(range(0, m.num_frames, round(gap * m.fps))))
        opts = SynthesisOptions(fps=m.fps)
        req, db_keys = rigmod.prepare(db, keys, opts, m.skeleton)
        # Both sides best of 3 (the machine is shared: a single run of either would carry
        # whatever else ran at that moment).
        segs = list(synthesize(db, db_keys, replace(opts, fps=None), skeleton=db.skeleton))
        core = sum(s.diagnostics.ms for s in segs)
        for _ in range(2):
            again = synthesize(db, db_keys, replace(opts, fps=None), skeleton=db.skeleton)
            core = min(core, sum(s.diagnostics.ms for s in again))
        best = np.inf
        for _ in range(3):  # everything the rig adds: prepare, transfer, IK, resample, diagnostics
            t = time.perf_counter()
            list(rigmod.synthesize_on_rig(db, keys, opts, m.skeleton,
                                          lambda k, o, s, segs=segs: iter(segs)))
            best = min(best, (time.perf_counter() - t) * 1000)
        rig_ms.append(best / len(segs))
        core_ms.append(core / len(segs))
        print(f"{c:9s} {len(segs):3d} pairs: rig {rig_ms[-1]:6.1f} ms/pair, database-rig synthesis "
              f"{core_ms[-1]:6.1f} ms/pair: {rig_ms[-1] / (rig_ms[-1] + core_ms[-1]):5.1%}")
    share = np.array(rig_ms) / (np.array(rig_ms) + np.array(core_ms))
    print(f"rig transfer (keys every {gap:g} s, CMU rig, 120 fps; clips cut to {COST_S:g} s): "
          f"{np.median(rig_ms):.1f} ms/pair median against {np.median(core_ms):.1f} ms of "
          f"database-rig synthesis; share of the pair's latency median {np.median(share):.1%}, "
          f"max {share.max():.1%} (target <= 15%)")
    rng = np.random.default_rng(0)
    m = load_motion(data / "cmu-asfamc" / "02" / "02_01.amc")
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
    # One-off per-process work (the index's lazy arrays and search structures, the rig
    # caches) is paid by a first request, not timed: otherwise the first clip's first pair
    # spends its search budget on it (a server pays it once).
    rigmod.warm()  # the rig path's compiled kernels (a pair may need only some of them)
    warm = load_motion(Path(args.data) / "cmu-asfamc" / "02" / "02_01.amc")
    list(synthesize(db, keyframes_at(warm, [0, round(args.gap * warm.fps)]),
                    SynthesisOptions(fps=warm.fps), skeleton=warm.skeleton))
    holdout(db, Path(args.data), args.gap, Path(args.png) if args.png else None)
    cost(db, Path(args.data), args.gap)


if __name__ == "__main__":
    main()
