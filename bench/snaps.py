"""Snap frames (``dmg.motion.snaps``) where they were seen: the held-out 2-s protocol and the
README's ``examples/keys.json``.

    python bench/snaps.py                                   # the split of bench/holdout.py
    python bench/snaps.py --split /tmp/split3 --limit 40 --plot /tmp/snaps.png

1. Held-out protocol (``dmg eval``'s, at ``--gap`` s): every held-out clip keyed every gap,
   synthesized, and scored; snaps against the thresholds of the ground truth of the label
   (every held-out clip of it, topped up to 10,000 frames with the index's clips of the
   label, as ``dmg eval`` does; the count against the ground truth alone is printed too,
   ``GT-only``). Prints the
   summary row of dmg (NPSS, MPJPE, foot skate with ground truth's, success, snap frames and
   the share of clips with one) and each snapped clip with its frames and worst joints.
2. ``examples/keys.json`` on the dataset-1 index: the per-pair snap diagnostics (thresholds
   from the database's clips of the labels each path used).
``--plot``: per joint group, acceleration over its threshold along the keys.json output and
along the worst held-out clips, snap frames marked.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
from tqdm import tqdm

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from _machine import print_machine  # noqa: E402

from dmg.evaluation import protocol as ev  # noqa: E402
from dmg.index import Database  # noqa: E402
from dmg.index.reference import clip_thresholds  # noqa: E402
from dmg.io import load_motion  # noqa: E402
from dmg.io.atomic import atomic_path  # noqa: E402
from dmg.motion import snaps  # noqa: E402
from dmg.synthesis import SynthesisOptions, concatenate, synthesize  # noqa: E402
from dmg.synthesis.keys import load_keys  # noqa: E402

sys.path.insert(0, str(REPO / "bench"))


def holdout(db: Database, folder: Path, gap: float, limit: int | None
            ) -> tuple[list[ev.ClipResult], list[tuple[ev.ClipResult, snaps.Snaps, np.ndarray,
                                                        np.ndarray]]]:
    """Protocol results of every clip, and for the snapped ones (result, snaps, dmg
    accelerations (F, J), thresholds (J,))."""
    files = ev.holdout_files(folder)
    if limit is not None and limit < len(files):  # spread over the labels (files sort by them)
        files = [files[i] for i in np.linspace(0, len(files) - 1, limit).astype(int)]
    chosen = [(p, ev.clip_labels(p.resolve())) for p in files]
    thresholds = ev.snap_thresholds(chosen, progress=True, db=db)
    alone = ev.snap_thresholds(chosen)
    results, snapped = [], []
    gt_only = [0, 0]  # snap frames, clips with one, against the ground truth alone
    for path, labels in tqdm(chosen, unit="clip", desc=f"held-out {gap:g} s", dynamic_ncols=True):
        motion = load_motion(path)
        motion.name = path.stem
        label = labels.get("content", "?")
        thr = thresholds[label]
        try:
            r = ev.evaluate_clip(db, motion, gap, SynthesisOptions(), label, keep_motions=True,
                                 snap_thresholds=thr)
        except ev.EvaluationError:
            continue
        assert r.motions is not None
        out = r.motions.motions["dmg"].global_positions()
        found = snaps.find_snaps(out, db.fps, thr)
        assert found.count == r.metrics["dmg"]["snap_frames"]
        n_alone = snaps.find_snaps(out, db.fps, alone[label]).count
        gt_only[0] += n_alone
        gt_only[1] += n_alone > 0
        if found.count:
            snapped.append((r, found, snaps.joint_accelerations(out, db.fps), thr))
        r.motions = None
        results.append(r)
    print(f"GT-only thresholds: {gt_only[0]} snap frames in {gt_only[1]} clips")
    return results, snapped


def keys_example(db: Database, keys_path: Path) -> tuple[list, np.ndarray, np.ndarray]:
    """Segments of the keys file, the accelerations (F, J) of the whole output and the
    thresholds (J,) of all clips the paths used."""
    kf, opts = load_keys(keys_path)
    segs = list(synthesize(db, kf, opts))
    out = concatenate(segs)
    g = out.global_positions()
    used = sorted({db.clip_index(c) for s in segs for c in s.diagnostics.clips_used})
    return segs, snaps.joint_accelerations(g, db.fps), clip_thresholds(db, used)


GROUPS = (("legs", ("UpperLeg", "LowerLeg", "Foot", "Toes")), ("root/spine", ("Hips", "Spine",
          "Chest")), ("arms", ("Shoulder", "UpperArm", "LowerArm", "Hand")))


def plot(panels: list[tuple[str, np.ndarray, np.ndarray, list[str], list[int]]],
         path: Path, fps: float) -> None:
    """One row per motion, one column per joint group: acceleration / threshold per joint
    over time (s), the snap line at 1, keys dotted, snap frames marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(panels), len(GROUPS), figsize=(15, 2.6 * len(panels)),
                             squeeze=False, constrained_layout=True)
    for row, (title, acc, thr, names, keys) in zip(axes, panels, strict=True):
        ratio = acc / thr[None]
        t = np.arange(acc.shape[0]) / fps
        for ax, (gname, parts) in zip(row, GROUPS, strict=True):
            js = [j for j, n in enumerate(names) if any(n.startswith(p) for p in parts)]
            for j in js:
                ax.plot(t, ratio[:, j], lw=0.8, label=names[j])
                over = np.flatnonzero(ratio[:, j] > 1.0)
                ax.plot(t[over], ratio[over, j], "rv", ms=6)
            ax.axhline(1.0, color="r", lw=0.8, ls="--")
            for k in keys:
                ax.axvline(k / fps, color="0.6", lw=0.6, ls=":")
            ax.set_ylim(0, max(1.6, float(np.nanmax(ratio[:, js])) * 1.05))
            ax.set_title(f"{title}: {gname}", fontsize=9)
            ax.set_xlabel("s")
            ax.legend(fontsize=6, ncol=2, loc="upper right")
        row[0].set_ylabel("acceleration / snap threshold")
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=90)
    plt.close(fig)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--split", type=Path, default=Path("/tmp/split3"),
                    help="folder of bench/holdout.py (d2_train.dmgidx, d2_holdout, d1.dmgidx)")
    ap.add_argument("--gap", type=float, default=2.0, help="key spacing, s (default 2)")
    ap.add_argument("--limit", type=int, help="at most N held-out clips")
    ap.add_argument("--keys", type=Path, default=REPO / "examples" / "keys.json")
    ap.add_argument("--plot", type=Path, help="PNG of accelerations with snap frames marked")
    args = ap.parse_args()
    print_machine()
    from holdout import make_split

    train, folder, d1 = make_split(args.split)
    db = Database.load(train)
    db.prepare()
    t0 = time.perf_counter()
    results, snapped = holdout(db, folder, args.gap, args.limit)
    rows = [r for r in ev.summarize(results) if r["label"] == "all" and r["method"] == "dmg"]
    if not rows:
        print("no held-out clip evaluated")
        return 1
    row = rows[0]
    print(f"\nheld-out protocol, gap {args.gap:g} s, {row['clips']} clips, {row['pairs']} pairs "
          f"({time.perf_counter() - t0:.0f} s):")
    print(f"  snap frames {row['snap_frames']}  clips with a snap {row['snap_clips']:.1%}  "
          f"NPSS {row['npss']:.4f}  MPJPE {row['mpjpe_cm']:.2f} cm  "
          f"foot skate {row['foot_skate_cm_s']:.2f} cm/s (GT {row['gt_foot_skate_cm_s']:.2f})"
          f"  connected {row['success']:.1%}")
    joints: Counter[str] = Counter()
    names = list(db.skeleton.names)
    for r, found, _, _ in snapped:
        joints.update(names[j] for j in found.joints)
        at = ", ".join(f"{f}:{names[j]}({x:.1f}x)" for f, j, x in
                       zip(found.frames, found.joints, found.ratios, strict=True))
        print(f"  {r.clip} [{r.label}] keys every {round(args.gap * db.fps)} frames: {at}")
    if joints:
        print("  worst joint of the snap frames: "
              + ", ".join(f"{n} {c}" for n, c in joints.most_common()))

    ddb = Database.load(d1)
    segs, acc, thr = keys_example(ddb, args.keys)
    total = sum(s.diagnostics.snap_frames for s in segs)
    print(f"\n{args.keys.name} on {d1.name}: {total} snap frame(s)")
    for s in segs:
        d = s.diagnostics
        print(f"  pair {d.pair_index}: {d.snap_frames} snaps {list(d.snap_at)} "
              f"worst {d.snap_joint or '-'} {d.snap_ratio:.2f}x  warp {d.time_warp:.3f}  "
              f"{'connected' if d.connected else 'best effort'}")
    if args.plot:
        key_frames = [0] + [s.start_frame + s.motion.num_frames - 1 for s in segs]
        panels = [(args.keys.name, acc, thr, list(ddb.skeleton.names), key_frames)]
        worst = sorted(snapped, key=lambda x: -x[1].worst_ratio)[:3]
        step = round(args.gap * db.fps)
        for r, _, a, t in worst:
            panels.append((r.clip.removeprefix("dataset-2_"), a, t, names,
                           list(range(0, r.frames, step))))
        plot(panels, args.plot, db.fps)
        print(f"\nwrote {args.plot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
