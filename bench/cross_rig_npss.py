"""Where the cross-rig NPSS gap comes from (#15): the holdout of ``bench/cross_rig.py`` taken
apart.

    python bench/cross_rig_npss.py                       # the defaults below
    python bench/cross_rig_npss.py --png /tmp/npss.png   # and a picture

Per CMU clip (keys every ``--gap`` s against the index, on the CMU rig at 120 fps, the
protocol of ``dmg eval``):

1. NPSS split by joint group (legs, arms, torso, joints without a role: hands and fingers),
   dmg against interpolation. NPSS is a power-weighted sum over the joint channels, so the
   groups add up to the protocol's figure.
2. Whether the transfer or the database path makes the difference: the upper arm's fore-aft
   swing (std of its angle from hanging, in the heading frame, degrees) and the head's
   turning against the chest (RMS deviation from each pair's slerp, degrees) for ground
   truth, dmg on the CMU rig, and the same pairs' database-rig path before the transfer
   back (the first 10 s).
3. How far the clip is from the database: its root speed (median, m/s) against the index's
   walk frames scaled to the CMU rig, and each key's nearest database frame (feature
   distance in leg lengths, the keys as the search sees them: retargeted and lowered onto
   the floor), against the index's own held-out keys (``--holdout``, Bandai clips keyed the
   same way).

4. ``--sweep``: how far damping the database path's detail could take NPSS. The output is
   the slerp/lerp of each pair's two keys (interpolation) plus the detail ``D`` the path
   adds over it (per joint, local rotations; the identity at the keys); each pair becomes
   ``slerp * D^alpha`` (:func:`dmg.synthesis.rig.keep_detail`) for alpha in 0, 0.25, ...,
   1, on all joints (the root's translation lerped alike) or on the upper body only (the
   rig's first spine joint and below: legs and root as they are, the feet planted), and is
   scored as the protocol does. Prints the NPSS ratio per clip group (flat, terrain, all)
   and the oracle: each pair's best alpha chosen with the ground truth (no rule can do
   better with this ``D``). ``D`` is the output's own, after the rig's
   :func:`dmg.synthesis.rig.detail_weight`; alpha 0 does not depend on it.

``--png``: the group split as bars and the keys' nearest-frame distances per clip.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

from _machine import print_machine  # noqa: E402

from dmg.evaluation import protocol as ev  # noqa: E402
from dmg.index import Database  # noqa: E402
from dmg.io import load_motion  # noqa: E402
from dmg.motion import features as feat  # noqa: E402
from dmg.motion import rotations as rot  # noqa: E402
from dmg.motion.rigmap import JointMap, find_joint_map  # noqa: E402
from dmg.motion.roles import JointRoles, leg_length  # noqa: E402
from dmg.motion.skeleton import Motion  # noqa: E402
from dmg.synthesis import SynthesisOptions, concatenate, synthesize  # noqa: E402
from dmg.synthesis import rig as rigmod  # noqa: E402
from dmg.synthesis.keys import keyframes_at  # noqa: E402

DATA = Path("/work/shared/data")
CLIPS = ("02/02_01", "02/02_02", "02/02_03", "03/03_01", "03/03_02", "03/03_03", "03/03_04")
GROUPS = ("legs", "arms", "torso", "unmapped")
PATH_S = 10.0  # section 2 compares the first this many seconds of each clip
ALPHAS = (0.0, 0.25, 0.5, 0.75, 1.0)  # section 4's shares of the database path's detail


def channel_npss(gt_q: NDArray[np.float64], pred_q: NDArray[np.float64]) -> NDArray[np.float64]:
    """``(B, J)``: each joint's share of :func:`dmg.evaluation.metrics.npss` of the windows
    ``(B, F, J, 4)`` (global rotations); the sum is the metric."""
    B, F = gt_q.shape[:2]
    gt = rot.unroll(gt_q, axis=1).reshape(B, F, -1)
    pr = rot.unroll(pred_q, axis=1).reshape(B, F, -1)
    gt_f = np.abs(np.fft.fft(gt, axis=1)) ** 2
    pr_f = np.abs(np.fft.fft(pr, axis=1)) ** 2
    gt_tot = gt_f.sum(axis=1, keepdims=True)
    pr_tot = pr_f.sum(axis=1, keepdims=True)
    emd = np.abs(np.cumsum(gt_f / np.maximum(gt_tot, 1e-12), axis=1)
                 - np.cumsum(pr_f / np.maximum(pr_tot, 1e-12), axis=1)).sum(axis=1)
    w = gt_tot[:, 0, :]
    return (emd * w / max(float(w.sum()), 1e-12)).reshape(B, -1, 4).sum(axis=-1)


def joint_groups(jm: JointMap, num_joints: int) -> dict[str, list[int]]:
    legs = [j for s in ("l", "r") for r in ("thigh", "shin", "foot", "toe")
            if (j := jm.side(r, s)) is not None]
    arms = [j for s in ("l", "r") for r in ("clavicle", "upperarm", "forearm", "hand")
            if (j := jm.side(r, s)) is not None]
    torso = [jm.pelvis, *jm.spine, *jm.neck, jm.head]
    mapped = {*legs, *arms, *torso}
    return {"legs": legs, "arms": arms, "torso": torso,
            "unmapped": [j for j in range(num_joints) if j not in mapped]}


def _global(m: Motion) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    return rot.fk(np.asarray(m.local_rotations, np.float64),
                  m.skeleton.local_positions(np.asarray(m.root_positions, np.float64)),
                  m.skeleton.parents)


def arm_swing_deg(m: Motion, jm: JointMap, roles: JointRoles) -> float:
    """Std (deg) of the left upper arm's fore-aft angle from hanging, in the heading frame."""
    _, g = _global(m)
    _, yaw = feat.root_frames(g, roles)
    d = g[:, jm.forearm_l] - g[:, jm.upperarm_l]
    f = rot.rotate(rot.from_yaw(-yaw), d / np.linalg.norm(d, axis=-1, keepdims=True))
    return float(np.std(np.degrees(np.arctan2(f[:, 2], -f[:, 1]))))


def head_turning_deg(m: Motion, jm: JointMap, step: int) -> float:
    """RMS (deg) of the head's rotation against the chest away from its slerp over each run
    of ``step`` frames (a pair)."""
    g, _ = _global(m)
    rel = rot.inv_mul(g[:, jm.chest], g[:, jm.head])
    dev = []
    for a in range(0, rel.shape[0] - step, step):
        seg = rel[a : a + step + 1]
        lin = rot.slerp(seg[:1], seg[-1:], np.linspace(0.0, 1.0, step + 1)[:, None])
        dev.append(2.0 * np.degrees(np.arccos(np.clip(np.abs(np.sum(seg * lin, -1)), 0, 1))))
    return float(np.sqrt(np.mean(np.concatenate(dev) ** 2)))


def key_distances(db: Database, m: Motion, frames: list[int]) -> NDArray[np.float64]:
    """Each key's nearest database frame (feature distance, leg lengths), the key retargeted
    onto the database rig and lowered as the search gets it."""
    _, db_keys = rigmod.prepare(db, keyframes_at(m, frames), SynthesisOptions(fps=m.fps),
                                m.skeleton)
    lr = np.array([k.pose.local_rotations for k in db_keys if k.pose is not None])
    rr = np.array([k.pose.root_position for k in db_keys if k.pose is not None])
    _, g = rot.fk(lr, db.skeleton.local_positions(rr), db.skeleton.parents)
    _, d = db.knn(feat.features(g, db.roles, leg_length(db.skeleton.offsets, db.roles)), 1)
    return np.asarray(d, np.float64).reshape(-1)


def detail_sweep(
    m: Motion, dmg: Motion, keys: NDArray[np.int64], gt_rot: NDArray[np.float64],
    interp_npss: float,
) -> dict[tuple[str, float | str], float]:
    """Section 4 on one clip: ``{(mode, alpha): NPSS}`` for ``mode`` "all" or "upper" and
    alpha in :data:`ALPHAS` or "oracle" (each pair's best alpha), and ``("interp", 0.0)``;
    ``gt_rot (B, n, J, 4)``: the ground truth's global rotations in the protocol's
    windows."""
    jm = find_joint_map(m.skeleton)
    lrot = np.asarray(dmg.local_rotations, np.float64)
    root = np.asarray(dmg.root_positions, np.float64)
    n = gt_rot.shape[1]
    out: dict[tuple[str, float | str], float] = {("interp", 0.0): interp_npss}
    for mode, joints in (("all", np.arange(m.skeleton.num_joints)),
                         ("upper", rigmod.upper_body(m.skeleton, jm))):
        per_pair = []  # (alphas, B): each window's share of the clip's NPSS
        for alpha in ALPHAS:
            lr, rr = lrot.copy(), root.copy()
            for a, b in zip(keys[:-1], keys[1:], strict=True):
                lr[a : b + 1] = rigmod.keep_detail(lrot[a : b + 1], joints, alpha)
                if mode == "all":
                    s = np.linspace(0.0, 1.0, b - a + 1)[:, None]
                    lin = (1.0 - s) * root[a] + s * root[b]
                    rr[a : b + 1] = lin + alpha * (root[a : b + 1] - lin)
            win = np.stack([np.arange(k + 1, k + 1 + n) for k in keys[:-1]])
            g = rot.fk(lr, m.skeleton.local_positions(rr), m.skeleton.parents)[0][win]
            per_pair.append(channel_npss(gt_rot, g).sum(axis=1))
            out[(mode, alpha)] = float(per_pair[-1].sum())
        out[(mode, "oracle")] = float(np.min(per_pair, axis=0).sum())
    return out


def print_sweep(sweeps: dict[str, dict[tuple[str, float | str], float]]) -> None:
    """Section 4's table: the ratio of the group's mean NPSS to interpolation's."""
    groups = (("flat", [c for c in sweeps if c.startswith("02/")]),
              ("terrain", [c for c in sweeps if c.startswith("03/")]), ("all", list(sweeps)))
    print("\n4. slerp * D^alpha, D the output's detail over each pair's slerp: NPSS ratio "
          "(group mean / interpolation's); 'oracle' = each pair's best alpha, chosen with "
          "the ground truth")
    print(f"{'mode':6s} {'alpha':>6s} " + " ".join(f"{g:>8s}" for g, _ in groups))
    for mode in ("all", "upper"):
        for alpha in (*ALPHAS, "oracle"):
            row = [np.mean([sweeps[c][(mode, alpha)] for c in cs])
                   / np.mean([sweeps[c][("interp", 0.0)] for c in cs]) for _, cs in groups]
            label = alpha if isinstance(alpha, str) else f"{alpha:.2f}"
            print(f"{mode:6s} {label:>6s} " + " ".join(f"{v:8.3f}" for v in row))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--index", default="/tmp/split3/d2_train.dmgidx")
    ap.add_argument("--holdout", default="/tmp/split3/d2_holdout",
                    help="held-out clips of the index's own rig (BVH) for the distances")
    ap.add_argument("--data", default=str(DATA))
    ap.add_argument("--gap", type=float, default=1.0)
    ap.add_argument("--png", default=None)
    ap.add_argument("--sweep", action="store_true",
                    help="section 4: the detail sweep (alpha 0..1, all joints / upper body)")
    args = ap.parse_args()
    print_machine()
    db = Database.load(args.index)
    print(f"index {args.index}: {db.num_frames} frames, {len(db.clip_names)} clips")
    dbm = find_joint_map(db.skeleton)
    rows = []
    dists: dict[str, NDArray[np.float64]] = {}
    sweeps: dict[str, dict[tuple[str, float | str], float]] = {}
    print(f"\n1. NPSS by joint group, dmg / interpolation (keys every {args.gap:g} s)")
    print(f"{'clip':9s} " + " ".join(f"{g:>13s}" for g in (*GROUPS, "total")))
    for c in CLIPS:
        t0 = time.perf_counter()
        m = load_motion(Path(args.data) / "cmu-asfamc" / f"{c}.amc")
        m.name = c
        r = ev.evaluate_clip(db, m, args.gap, SynthesisOptions(), keep_motions=True)
        assert r.motions is not None
        ms, keys = r.motions.motions, r.motions.keys
        jm = find_joint_map(m.skeleton)
        n = int(np.diff(keys).min()) - 1
        win = np.stack([np.arange(k + 1, k + 1 + n) for k in keys[:-1]])
        gt = _global(ms["ground truth"])[0][win]
        split = {name: channel_npss(gt, _global(ms[name])[0][win]).sum(axis=0)
                 for name in ("dmg", "interpolation")}
        groups = joint_groups(jm, m.skeleton.num_joints)
        row: dict[str, object] = {"clip": c}
        for who, v in split.items():
            row[who] = {g: float(v[js].sum()) for g, js in groups.items()} | {
                "total": float(v.sum())}
        rows.append(row)
        d, i = row["dmg"], row["interpolation"]
        assert isinstance(d, dict) and isinstance(i, dict)
        print(f"{c:9s} " + " ".join(f"{d[g]:6.3f}/{i[g]:6.3f}" for g in (*GROUPS, "total"))
              + f"   ({time.perf_counter() - t0:.1f} s)")
        dists[c] = key_distances(db, m, [int(k) for k in keys])
        if args.sweep:
            sweeps[c] = detail_sweep(m, ms["dmg"], keys, gt,
                                     r.metrics["interpolation"]["npss"])
    print(f"\n2. the transfer or the database path (first {PATH_S:g} s of each clip): "
          "ground truth / dmg on the CMU rig / database-rig path")
    for c in CLIPS:
        m = load_motion(Path(args.data) / "cmu-asfamc" / f"{c}.amc")
        m = m.slice(0, min(m.num_frames, int(PATH_S * m.fps) + 1))
        step = round(args.gap * m.fps)
        keys = keyframes_at(m, list(range(0, m.num_frames, step)))
        opts = SynthesisOptions(fps=m.fps)
        _, db_keys = rigmod.prepare(db, keys, opts, m.skeleton)
        segs = list(synthesize(db, db_keys, replace(opts, fps=None), skeleton=db.skeleton))
        path = concatenate(segs)
        out = concatenate(list(rigmod.synthesize_on_rig(
            db, keys, opts, m.skeleton, lambda k, o, s, segs=segs: iter(segs))))
        jm = find_joint_map(m.skeleton)
        roles = jm.joint_roles()
        arm = [arm_swing_deg(x, j, ro) for x, j, ro in ((m, jm, roles), (out, jm, roles),
                                                        (path, dbm, db.roles))]
        head = [head_turning_deg(m, jm, step), head_turning_deg(out, jm, step),
                head_turning_deg(path, dbm, round(args.gap * db.fps))]
        print(f"{c:9s} upper-arm swing std {arm[0]:5.1f} / {arm[1]:5.1f} / {arm[2]:5.1f} deg; "
              f"head against chest {head[0]:5.1f} / {head[1]:5.1f} / {head[2]:5.1f} deg")
    print("\n3. how far from the database")
    rp = rigmod.rig_pair(db, load_motion(Path(args.data) / "cmu-asfamc" / "03" / "03_03.amc")
                         .skeleton)
    speeds = []
    for ci, name in enumerate(db.clip_names):
        if "walk" in name:
            r0 = np.asarray(db.root_positions[int(db.clip_starts[ci]):int(db.clip_stops[ci])],
                            np.float64)
            speeds.append(np.linalg.norm(np.diff(r0[:, [0, 2]], axis=0), axis=-1) * db.fps)
    sp = np.concatenate(speeds) * rp.from_db.root_scale
    print(f"index walk frames on the CMU rig: root speed p5 {np.percentile(sp, 5):.2f}, p25 "
          f"{np.percentile(sp, 25):.2f}, median {np.median(sp):.2f} m/s; below 0.7 m/s "
          f"{np.mean(sp < 0.7):.1%}")
    for c in CLIPS:
        m = load_motion(Path(args.data) / "cmu-asfamc" / f"{c}.amc")
        r = np.asarray(m.root_positions, np.float64)
        v = np.median(np.linalg.norm(np.diff(r[:, [0, 2]], axis=0), axis=-1) * m.fps)
        print(f"{c:9s} root speed {v:.2f} m/s; keys' nearest frame: median "
              f"{np.median(dists[c]):.3f}, max {dists[c].max():.3f} leg lengths")
    own = []
    for p in sorted(Path(args.holdout).glob("*.bvh"))[:12]:
        hm = load_motion(p)
        g = hm.global_positions()[list(range(0, hm.num_frames, round(args.gap * hm.fps)))]
        _, d = db.knn(feat.features(g, db.roles, leg_length(db.skeleton.offsets, db.roles)), 1)
        own.append(np.asarray(d, np.float64).reshape(-1))
    if own:
        dists["held-out"] = np.concatenate(own)
        print(f"{'held-out':9s} the index's own held-out keys ({len(own)} clips, "
              f"{dists['held-out'].size} keys): median {np.median(dists['held-out']):.3f}")
    if args.sweep:
        print_sweep(sweeps)
    if args.png:
        draw(rows, dists, Path(args.png))


def draw(rows: list[dict[str, object]], dists: dict[str, NDArray[np.float64]], out: Path
         ) -> None:
    import matplotlib  # noqa: PLC0415 - only with --png

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    fig, (a, b) = plt.subplots(1, 2, figsize=(14, 4.8))
    x = np.arange(len(rows))
    colors = ("tab:green", "tab:orange", "tab:purple", "tab:gray")
    for who, off, hatch in (("dmg", -0.2, None), ("interpolation", 0.2, "//")):
        bottom = np.zeros(len(rows))
        for g, c in zip(GROUPS, colors, strict=True):
            v = np.array([r[who][g] for r in rows])  # type: ignore[index]
            a.bar(x + off, v, 0.38, bottom=bottom, color=c, hatch=hatch,
                  alpha=1.0 if hatch is None else 0.55, label=g if hatch is None else None)
            bottom += v
    a.set_xticks(x, [str(r["clip"]) for r in rows], fontsize=8)
    a.set_ylabel("NPSS")
    a.set_title("NPSS by joint group: dmg (solid, left), interpolation (hatched, right)",
                fontsize=9)
    a.legend(fontsize=8)
    for i, (name, d) in enumerate(dists.items()):
        jitter = np.random.default_rng(i).uniform(-0.15, 0.15, d.size)
        color = "tab:red" if name.startswith("03") else "tab:blue" if name.startswith("02") else "k"
        b.scatter(np.full(d.size, i) + jitter, d, s=10, color=color)
        b.hlines(np.median(d), i - 0.3, i + 0.3, color="k")
    b.set_xticks(range(len(dists)), list(dists), fontsize=8)
    b.set_ylabel("nearest database frame (feature distance, leg lengths)")
    b.set_title("each key, as the search sees it, against its nearest frame (bar: median)",
                fontsize=9)
    fig.tight_layout()
    fig.savefig(out, dpi=80)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
