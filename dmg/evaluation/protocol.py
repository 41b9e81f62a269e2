"""The evaluation protocol: held-out clips keyed every ``gap`` seconds, the synthesis run
through the keys, and metrics of the in-between frames against ground truth, beside two
baselines computed in the same run (interpolation and zero-velocity).

Protocol, per held-out clip and gap:
1. Keys: the frames of :func:`dmg.synthesis.keys.frames_every` on the regular grid only,
   ``round(i * gap * fps)`` for ``i = 0, 1, ...`` (:func:`key_frames`). The shared rule also
   keys a clip's last frame; the protocol does not, and evaluates the clip trimmed to its
   last regular key instead, so every pair spans one full gap and the figures at a gap
   measure that gap. (Where ``gap * fps`` is a whole number, as for 1, 2 and 4 s at 30 fps,
   these are exactly frames ``0, n, 2n, ...`` with ``n = gap * fps``.) Clips with fewer than
   two keys are skipped.
2. Synthesis: the keys are given as explicit poses (root position + local rotations of the
   held-out clip), so the clip's own frames never enter the search; a clip of the same name
   in the index is also excluded with ``SynthesisOptions.exclude_clips``.
3. Baselines over the same keys: :func:`interpolate_keys` (root lerp, local rotation slerp)
   and :func:`zero_velocity_keys` (every frame holds the previous key).
4. Metrics (:func:`score`, definitions in :mod:`dmg.evaluation.metrics`): every method's
   output on the held-out clip's skeleton. Position and rotation errors (L2P, MPJPE, L2Q)
   over the in-between frames (keys excluded); NPSS over each window strictly between two
   keys; foot skate, key error and p99 acceleration (smoothness, as a ratio to ground
   truth's) over the whole span, foot skate against the floor level of ground truth's feet
   (:func:`dmg.motion.contacts.floor_levels`). Snaps (:mod:`dmg.motion.snaps`) over the
   whole span: frames where some joint accelerates beyond 1.5x the 99.9th percentile of
   that joint over ground truth of the same content label, i.e. all held-out clips of the
   label being evaluated (:func:`snap_thresholds`; a clip evaluated alone: its own ground
   truth). One clip is too small a sample of "real motion of that kind": a standing
   ground truth would call the first step any method takes a snap. A label's held-out
   clips (~3,000 frames on the 1-in-10 split) are still too few for a 99.9th percentile,
   so they are topped up to 10,000 frames with the index's clips of the label.
5. Summary (:func:`summarize`): means over clips per content label (and ``all``), gap and
   method; snap frames summed over the clips, with the share of clips that have one;
   success (pairs connected) and per-pair latency pooled over pairs.

The layers and the data flow of the project are described in ``ARCHITECTURE.md`` at the
repository root.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from dmg.evaluation import metrics
from dmg.evaluation.preview import render_comparison
from dmg.index import Database, clip_labels, reference
from dmg.index.labels import matches
from dmg.io import MOTION_SUFFIXES, load_motion
from dmg.io.atomic import atomic_path
from dmg.motion import rotations as rot
from dmg.motion import snaps
from dmg.motion.contacts import floor_levels, foot_skate_cm_s
from dmg.motion.rigmap import RigMapError, find_joint_map
from dmg.motion.skeleton import Motion, Skeleton
from dmg.synthesis import (
    ExplicitPose,
    Keyframe,
    Segment,
    SynthesisOptions,
    concatenate,
    synthesize,
)
from dmg.synthesis.keys import frames_every

log = logging.getLogger(__name__)

METHODS = ("dmg", "interpolation", "zero-velocity")
# Metrics averaged over clips (success and latency are pooled over pairs instead).
MEAN_METRICS = ("l2p_cm", "mpjpe_cm", "l2q", "npss", "foot_skate_cm_s", "gt_foot_skate_cm_s",
                "key_error_mm", "smoothness")


class EvaluationError(ValueError):
    """A held-out clip cannot be evaluated against this index (topology, fps, length)."""


# --------------------------------------------------------------------------------------------
# Keys and baselines


def key_frames(num_frames: int, fps: float, gap_s: float) -> NDArray[np.int64]:
    """The protocol's key frames ``(K,)`` of a ``num_frames`` clip: those of
    :func:`dmg.synthesis.keys.frames_every` that lie on its regular grid, i.e. without the
    last frame that the shared rule adds when it is off the grid (the clip is evaluated up
    to its last regular key; see the module doc).

    Raises ``ValueError`` unless the gap is at least one frame.
    """
    if not round(gap_s * fps) >= 1:
        raise ValueError(f"the gap must be at least one frame, got {gap_s} s at {fps:g} fps")
    keys = frames_every(num_frames, fps, gap_s)
    if len(keys) >= 2:
        # frames_every always ends on the last frame; keep it only if it is a grid point.
        i = round(keys[-1] / (gap_s * fps))
        if round(i * gap_s * fps) != keys[-1]:
            keys = keys[:-1]
    return np.asarray(keys, dtype=np.int64)


def interpolate_keys(
    lrot: NDArray[np.floating], root: NDArray[np.floating], keys: NDArray[np.int64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Interpolation baseline over frames ``[0, keys[-1]]``: root positions lerped, every
    local rotation slerped between consecutive keys.

    lrot: (F, J, 4) w-first, root: (F, 3) m (only the key frames are read); keys: (K,)
    increasing frame indices starting at 0. Returns ``(keys[-1] + 1, J, 4)`` and ``(..., 3)``.
    """
    keys = np.asarray(keys, np.int64)
    lk = rot.unroll(np.asarray(lrot, np.float64)[keys], axis=0)
    rk = np.asarray(root, np.float64)[keys]
    t = np.arange(int(keys[-1]) + 1)
    # Segment of every frame: the key at or before it (the last key belongs to the last pair).
    seg = np.clip(np.searchsorted(keys, t, side="right") - 1, 0, max(len(keys) - 2, 0))
    if len(keys) == 1:
        return lk[[0]], rk[[0]]
    a = (t - keys[seg]) / (keys[seg + 1] - keys[seg])
    out_rot = rot.slerp(lk[seg], lk[seg + 1], np.broadcast_to(a[:, None], (t.size, lk.shape[1])))
    out_root = rk[seg] + a[:, None] * (rk[seg + 1] - rk[seg])
    # Exact keys (slerp renormalizes).
    out_rot[keys], out_root[keys] = lk, rk
    return out_rot, out_root


def zero_velocity_keys(
    lrot: NDArray[np.floating], root: NDArray[np.floating], keys: NDArray[np.int64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Zero-velocity baseline over ``[0, keys[-1]]``: every frame holds the previous key."""
    keys = np.asarray(keys, np.int64)
    t = np.arange(int(keys[-1]) + 1)
    held = keys[np.searchsorted(keys, t, side="right") - 1]
    return np.asarray(lrot, np.float64)[held], np.asarray(root, np.float64)[held]


# --------------------------------------------------------------------------------------------
# Metrics of one result


def _fk(skel: Skeleton, lrot: NDArray[np.floating], root: NDArray[np.floating]
        ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    return rot.fk(np.asarray(lrot, np.float64), skel.local_positions(root), skel.parents)


def score(
    skel: Skeleton, gt_lrot: NDArray[np.floating], gt_root: NDArray[np.floating],
    lrot: NDArray[np.floating], root: NDArray[np.floating], keys: NDArray[np.int64],
    fps: float, foot_joints: Sequence[int],
    snap_thresholds: NDArray[np.floating] | None = None,
) -> dict[str, float]:
    """Protocol metrics of one motion against ground truth, both ``(keys[-1] + 1, ...)``.

    Position/rotation metrics use only in-between frames (keys excluded); foot skate,
    smoothness and snaps the whole span (the floor level of every foot joint from ground
    truth); NPSS is the spectrum of each in-between window (the frames strictly between two
    keys). snap_thresholds: ``(J,)`` m/s^2 (default: from this ground truth alone).
    """
    keys = np.asarray(keys, np.int64)
    F = int(keys[-1]) + 1
    if lrot.shape[0] != F or gt_lrot.shape[0] != F:
        raise ValueError(f"expected {F} frames, got {lrot.shape[0]} and {gt_lrot.shape[0]}")
    g_rot, g_pos = _fk(skel, gt_lrot, gt_root)
    p_rot, p_pos = _fk(skel, lrot, root)
    between = np.ones(F, bool)
    between[keys] = False
    foot = list(foot_joints)
    floor = floor_levels(g_pos[:, foot, 1])
    out: dict[str, float] = {}
    if between.any():
        out["l2p_cm"] = metrics.l2p_cm(p_pos[between], g_pos[between])
        out["mpjpe_cm"] = metrics.mpjpe_cm(p_pos[between], g_pos[between])
        out["l2q"] = metrics.l2q(p_rot[between], g_rot[between])
        # Windows between consecutive keys; all the same length when keys are evenly spaced.
        lens = np.diff(keys) - 1
        if lens.size and lens.min() > 1:
            n = int(lens.min())
            win = np.stack([np.arange(k + 1, k + 1 + n) for k in keys[:-1]])
            out["npss"] = metrics.npss(g_rot[win], p_rot[win])
        else:
            out["npss"] = float("nan")
    else:
        out.update(l2p_cm=float("nan"), mpjpe_cm=float("nan"), l2q=float("nan"),
                   npss=float("nan"))
    out["foot_skate_cm_s"] = foot_skate_cm_s(p_pos, fps, foot, floor)
    out["gt_foot_skate_cm_s"] = foot_skate_cm_s(g_pos, fps, foot, floor)
    out["key_error_mm"] = metrics.max_key_error_m(p_pos[keys], g_pos[keys]) * 1000.0
    acc_gt = metrics.acceleration_p99(g_pos, fps)
    acc = metrics.acceleration_p99(p_pos, fps)
    out["accel_p99"] = acc
    out["gt_accel_p99"] = acc_gt
    out["smoothness"] = acc / acc_gt if acc_gt > 0 else float("nan")
    if snap_thresholds is None:
        snap_thresholds = snaps.joint_thresholds([(g_pos, fps)])
    found = snaps.find_snaps(p_pos, fps, snap_thresholds)
    out["snap_frames"] = float(found.count)
    out["snap_worst_ratio"] = found.worst_ratio
    return out


# --------------------------------------------------------------------------------------------
# One clip


@dataclass
class ClipMotions:
    """What a :class:`ClipResult` was measured on, kept for pictures: the key frame indices
    ``(K,)`` and every motion over frames ``[0, keys[-1]]`` on the held-out clip's skeleton,
    by name (``"ground truth"`` and each of :data:`METHODS`)."""

    keys: NDArray[np.int64]
    motions: dict[str, Motion]


@dataclass
class ClipResult:
    """Results of one held-out clip at one gap: ``metrics[method]`` plus the synthesis'
    per-pair facts (``connected``, ``pair_ms`` from diagnostics ``ms``, ``search_ms``) and
    ``first_segment_ms`` (wall time from the call to the first yielded segment)."""

    clip: str
    label: str
    gap_s: float
    frames: int
    keys: int
    excluded_from_index: bool
    metrics: dict[str, dict[str, float]]
    connected: list[bool] = field(default_factory=list)
    pair_ms: list[float] = field(default_factory=list)
    search_ms: list[float] = field(default_factory=list)
    first_segment_ms: float = float("nan")
    # Only when asked for (evaluate_clip(keep_motions=True)); never in the JSON.
    motions: ClipMotions | None = field(default=None, repr=False, compare=False)

    def to_json(self) -> dict[str, Any]:
        return {k: v for k, v in self.__dict__.items() if k != "motions"}


def check_clip(db: Database, motion: Motion) -> None:
    """Raise :class:`EvaluationError` if ``motion`` cannot be keyed for this index: a clip
    on another rig must map onto the humanoid roles (it is then evaluated on its own rig at
    its own rate, :func:`cross_rig`)."""
    if cross_rig(db, motion):
        try:
            find_joint_map(motion.skeleton)
        except RigMapError as e:
            raise EvaluationError(f"{motion.name}: {e}") from None
        return
    if motion.skeleton.root != db.skeleton.root:
        raise EvaluationError(f"{motion.name}: motion root differs from the index's")
    if abs(motion.fps - db.fps) > 1e-3 * db.fps:
        raise EvaluationError(f"{motion.name}: {motion.fps:.4g} fps, index is {db.fps:.4g} fps")


def cross_rig(db: Database, motion: Motion) -> bool:
    """The clip is on another rig than the index (another joint topology): keys, output and
    scores are then on the clip's rig at the clip's rate (retargeted both ways,
    :mod:`dmg.synthesis.rig`), the baselines on the same rig."""
    return motion.skeleton.topology_key() != db.skeleton.topology_key()


def evaluate_clip(
    db: Database, motion: Motion, gap_s: float, options: SynthesisOptions | None = None,
    label: str = "", keep_motions: bool = False,
    snap_thresholds: NDArray[np.floating] | None = None,
) -> ClipResult:
    """Run the protocol on one held-out clip at one gap (see module doc). With
    ``keep_motions`` the result also carries the motions it measured (``.motions``).
    snap_thresholds: ``(J,)`` m/s^2 of the clip's label (:func:`snap_thresholds`; default
    from the clip's own ground truth).

    Raises :class:`EvaluationError` if the clip does not fit the index or is shorter than
    two keys.
    """
    check_clip(db, motion)
    options = options or SynthesisOptions()
    foreign = cross_rig(db, motion)
    fps = float(motion.fps) if foreign else db.fps
    if foreign:
        options = replace(options, fps=fps)
    keys = key_frames(motion.num_frames, fps, gap_s)
    if keys.size < 2:
        raise EvaluationError(
            f"{motion.name}: {motion.num_frames} frames is too short for a {gap_s:g} s gap")
    excluded = db.has_clip(motion.name)
    if excluded and motion.name not in options.exclude_clips:
        options = replace(options, exclude_clips=[*options.exclude_clips, motion.name])
    span = int(keys[-1]) + 1
    gt_lrot = rot.normalize(np.asarray(motion.local_rotations[:span], np.float64))
    gt_root = np.asarray(motion.root_positions[:span], np.float64)
    kf = [Keyframe(time_s=float(k) / fps,
                   pose=ExplicitPose(root_position=gt_root[k], local_rotations=gt_lrot[k]))
          for k in keys]
    t0 = time.perf_counter()
    segs: list[Segment] = []
    first_ms = float("nan")
    for s in synthesize(db, kf, options, skeleton=motion.skeleton if foreign else None):
        if not segs:
            first_ms = (time.perf_counter() - t0) * 1000.0
        segs.append(s)
    out = concatenate(segs)
    if out.num_frames != span:
        raise RuntimeError(
            f"{motion.name}: synthesis gave {out.num_frames} frames, expected {span}")
    skel = motion.skeleton
    foot = find_joint_map(skel).joint_roles().contact_joints if foreign else db.roles.contact_joints
    results = {
        "dmg": score(skel, gt_lrot, gt_root, np.asarray(out.local_rotations, np.float64),
                     np.asarray(out.root_positions, np.float64), keys, fps, foot,
                     snap_thresholds),
    }
    kept: dict[str, tuple[NDArray[np.float64], NDArray[np.float64]]] = {
        "ground truth": (gt_lrot, gt_root),
        "dmg": (np.asarray(out.local_rotations, np.float64),
                np.asarray(out.root_positions, np.float64)),
    }
    for name, fn in (("interpolation", interpolate_keys), ("zero-velocity", zero_velocity_keys)):
        lr, rr = fn(gt_lrot, gt_root, keys)
        kept[name] = (lr, rr)
        results[name] = score(skel, gt_lrot, gt_root, lr, rr, keys, fps, foot,
                              snap_thresholds)
    clip_motions = None
    if keep_motions:
        clip_motions = ClipMotions(keys=keys, motions={
            name: Motion(skeleton=skel, local_rotations=lr, root_positions=rr, fps=fps,
                         name=f"{motion.name} ({name})", labels=dict(motion.labels))
            for name, (lr, rr) in kept.items()
        })
    return ClipResult(
        clip=motion.name, label=label, gap_s=float(gap_s), frames=span, keys=int(keys.size),
        excluded_from_index=excluded, metrics=results,
        connected=[bool(s.connected) for s in segs],
        pair_ms=[s.diagnostics.ms for s in segs],
        search_ms=[s.diagnostics.search_ms for s in segs],
        first_segment_ms=first_ms, motions=clip_motions,
    )


# --------------------------------------------------------------------------------------------
# A whole held-out folder


def holdout_files(folder: str | Path) -> list[Path]:
    """Motion clips in ``folder`` (recursively), sorted by path."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: no such folder")
    return sorted(p for p in folder.rglob("*") if p.suffix.lower() in MOTION_SUFFIXES
                  and p.is_file())


def _family(label: str) -> str:
    """The kind of motion a content label belongs to: its first word (``raise-up-left-hand``
    -> ``raise``, ``walk-turn-left`` -> ``walk``), so previews spread over kinds first."""
    return label.split("-", 1)[0]


def _spread(items: Sequence[tuple[str, Any]]) -> list[Any]:
    """``(label, item)`` pairs in a deterministic order that covers as many kinds of motion
    as it can: round-robin over label families (alphabetically), within a family over its
    labels, within a label in the given order."""
    tree: dict[str, dict[str, list[Any]]] = {}
    for label, item in items:
        tree.setdefault(_family(label), {}).setdefault(label, []).append(item)
    # Each family: its labels interleaved, so a family's first picks differ in label.
    families = []
    for fam in sorted(tree):
        queues = [list(tree[fam][lab]) for lab in sorted(tree[fam])]
        order: list[Any] = []
        while any(queues):
            for q in queues:
                if q:
                    order.append(q.pop(0))
        families.append(order)
    out: list[Any] = []
    while any(families):
        for q in families:
            if q:
                out.append(q.pop(0))
    return out


def preview_selection(
    chosen: Sequence[tuple[Path, dict[str, str]]], count: int
) -> list[Path]:
    """Up to ``count`` clips to draw, deterministically and spread over kinds of motion
    (:func:`_spread`: round-robin over label families such as walk/run/wave/raise, then over
    the labels of a family, then over clips in the given order)."""
    order = _spread([(labels.get("content", "?"), Path(path)) for path, labels in chosen])
    return order[: max(count, 0)]


def choose_previews(results: Sequence[ClipResult], count: int) -> list[ClipResult]:
    """The results to draw: ``count`` clips spread over kinds of motion (:func:`_spread`),
    preferring clips evaluated at every gap, each drawn at every gap it was evaluated at;
    and, for a gap those clips miss (too short for it), one more clip that has it. Results
    without motions (``keep_motions`` off) are ignored. Ordered by clip, then gap."""
    have = [r for r in results if r.motions is not None]
    gaps = sorted({r.gap_s for r in have})
    by_clip: dict[str, list[ClipResult]] = {}
    for r in have:
        by_clip.setdefault(r.clip, []).append(r)
    full = [(rs[0].label, c) for c, rs in by_clip.items() if {r.gap_s for r in rs} >= set(gaps)]
    rest = [(rs[0].label, c) for c, rs in by_clip.items() if (rs[0].label, c) not in full]
    picked = (_spread(full) + _spread(rest))[: max(count, 0)]
    if count > 0:
        for gap in gaps:
            if not any(r.gap_s == gap for c in picked for r in by_clip[c]):
                extra = _spread([(rs[0].label, c) for c, rs in by_clip.items()
                                 if any(r.gap_s == gap for r in rs) and c not in picked])
                picked += extra[:1]
    return [r for c in picked for r in sorted(by_clip[c], key=lambda r: r.gap_s)]


def snap_thresholds(
    chosen: Sequence[tuple[Path, dict[str, str]]], progress: bool = False,
    db: Database | None = None,
) -> dict[str, NDArray[np.float64]]:
    """Per content label of ``chosen`` (``(path, labels)`` of held-out clips), the snap
    thresholds ``(J,)`` m/s^2 of its ground truth: every clip of the label, whole. Clips
    that cannot be read are left out (the evaluation reports them).

    db: a label whose ground truth has fewer than
    :data:`~dmg.index.reference.MIN_REFERENCE_FRAMES` frames is topped up to that many with
    the database's own clips of the label (same skeleton only), real motion of the same
    label too: a 99.9th percentile of 3,000 frames rests on 3 of them and is biased low."""
    accs: dict[str, list[NDArray[np.float64]]] = {}
    names: dict[str, list[str]] = {}
    for path, labels in tqdm(chosen, unit="clip", desc="ground truth", disable=not progress,
                             dynamic_ncols=True):
        try:
            m = load_motion(path)
        except Exception:  # noqa: BLE001 - reported by the evaluation itself
            continue
        a = snaps.joint_accelerations(m.global_positions(), m.fps)
        s = snaps.stride(m.fps)
        lab = labels.get("content", "?")
        same = accs.setdefault(lab, [])
        # A clip of another skeleton cannot be evaluated either (check_clip): leave it out.
        if a.shape[0] > 2 * s and (not same or same[0].shape[1] == a.shape[1]):
            same.append(a[s:-s])
            names.setdefault(lab, list(m.skeleton.names))
    out = {}
    for lab, parts in accs.items():
        if not parts:
            continue
        short = reference.MIN_REFERENCE_FRAMES - sum(x.shape[0] for x in parts)
        if db is not None and short > 0 and names[lab] == list(db.skeleton.names):
            parts = [*parts, reference.label_accelerations(db, lab, short).astype(np.float64)]
        out[lab] = snaps.thresholds_from_accelerations(np.concatenate(parts))
    return out


def evaluate(
    db: Database, files: Sequence[Path], gaps: Sequence[float],
    options: SynthesisOptions | None = None, *, select: dict[str, list[str]] | None = None,
    limit: int | None = None, progress: bool = True,
    on_result: Callable[[ClipResult], None] | None = None, previews: int = 0,
) -> dict[str, Any]:
    """Evaluate every clip of ``files`` at every gap; returns the JSON-ready report
    (``results`` per clip and gap, ``table`` rows by label/gap/method, skipped clips).

    previews: keep the motions (:attr:`ClipResult.motions`) of enough clips of every label
    at every gap for :func:`choose_previews` to pick this many (``on_result`` gets every
    result; draw the chosen ones with :func:`preview_clip`)."""
    options = options or SynthesisOptions()
    results: list[ClipResult] = []
    skipped: list[dict[str, Any]] = []
    excluded: list[str] = []
    errors: list[dict[str, Any]] = []
    chosen = []
    for f in files:
        labels = clip_labels(Path(f).resolve())
        if select and not matches(labels, select):
            continue
        chosen.append((Path(f), labels))
    if limit is not None:
        chosen = chosen[:limit]
    # Motions kept for previews: enough clips of every label at every gap for
    # choose_previews to spread its picks over labels and cover every gap (a clip too short
    # for a gap is skipped there), so at most ceil(previews / labels) + 1 per label and gap.
    n_labels = max(len({lab.get("content", "?") for _, lab in chosen}), 1)
    per_label = -(-previews // n_labels) + 1 if previews > 0 else 0
    kept: dict[tuple[float, str], int] = {}
    thresholds = snap_thresholds(chosen, progress, db)
    bar = None
    if progress:
        bar = tqdm(total=len(chosen), unit="clip", desc="evaluating", dynamic_ncols=True)
    t0 = time.perf_counter()
    try:
        for path, labels in chosen:
            try:
                motion = load_motion(path)
            except Exception as e:  # a broken file is reported, not fatal
                skipped.append({"clip": path.stem, "path": str(path),
                                "reason": f"{type(e).__name__}: {e}"})
                log.warning("%s: skipped (%s)", path, e)
                if bar is not None:
                    bar.update(1)
                continue
            motion.name = path.stem
            if db.has_clip(motion.name):
                excluded.append(motion.name)
            for gap in gaps:
                label = labels.get("content", "?")
                keep = kept.get((float(gap), label), 0) < per_label
                try:
                    r = evaluate_clip(db, motion, gap, options, label, keep_motions=keep,
                                      snap_thresholds=thresholds.get(label))
                except EvaluationError as e:
                    reason = str(e).removeprefix(f"{motion.name}: ")  # the clip is named apart
                    skipped.append({"clip": motion.name, "gap_s": float(gap), "reason": reason})
                    continue
                except Exception as e:  # a synthesis crash is a result to report, not fatal
                    log.exception("%s at %g s: synthesis failed", motion.name, gap)
                    errors.append({"clip": motion.name, "gap_s": float(gap),
                                   "error": f"{type(e).__name__}: {e}"})
                    continue
                results.append(r)
                if keep:
                    kept[(float(gap), label)] = kept.get((float(gap), label), 0) + 1
                if on_result is not None:
                    on_result(r)
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    if excluded:
        log.warning("%d held-out clip(s) are in the index and were excluded from the search: %s",
                    len(excluded), ", ".join(excluded[:5]) + (" ..." if len(excluded) > 5 else ""))
    return {
        # Clips and clip x gap runs are counted apart: a clip evaluated at 3 gaps is 1 clip
        # and 3 runs; a clip too short for the largest gap has 2 runs and 1 skipped run.
        "clips_evaluated": len({r.clip for r in results}),
        "clips_selected": len(chosen),
        "runs_evaluated": len(results),
        "runs_skipped": sum(1 for s in skipped if "gap_s" in s),
        "runs_crashed": len(errors),
        "clips_unreadable": sum(1 for s in skipped if "gap_s" not in s),
        "gaps_s": [float(g) for g in gaps],
        "excluded_from_index": excluded,
        "skipped": skipped,
        "errors": errors,
        "wall_s": round(time.perf_counter() - t0, 2),
        "options": dict(options.__dict__),
        "table": summarize(results),
        "results": [r.to_json() for r in results],
    }


def _pct(x: Iterable[float], q: float) -> float:
    a = np.asarray(list(x), np.float64)
    return float(np.percentile(a, q)) if a.size else float("nan")


def summarize(results: Sequence[ClipResult]) -> list[dict[str, Any]]:
    """Rows ``{label, gap_s, method, clips, pairs, <metric means>, success, latency}``:
    one per label (plus ``all``), gap and method, sorted by label, gap, method."""
    rows = []
    labels = sorted({r.label for r in results})
    for label in ["all", *labels]:
        for gap in sorted({r.gap_s for r in results}):
            rs = [r for r in results if r.gap_s == gap and (label == "all" or r.label == label)]
            if not rs:
                continue
            for method in METHODS:
                row: dict[str, Any] = {"label": label, "gap_s": gap, "method": method,
                                       "clips": len(rs), "pairs": sum(r.keys - 1 for r in rs)}
                for m in MEAN_METRICS:
                    row[m] = float(np.nanmean([r.metrics[method][m] for r in rs]))
                row["key_error_mm_max"] = float(max(r.metrics[method]["key_error_mm"] for r in rs))
                snapped = [r.metrics[method]["snap_frames"] for r in rs]
                row["snap_frames"] = int(sum(snapped))
                row["snap_clips"] = float(np.mean([n > 0 for n in snapped]))
                if method == "dmg":
                    con = [c for r in rs for c in r.connected]
                    ms = [x for r in rs for x in r.pair_ms]
                    row["success"] = float(np.mean(con))
                    row["pair_ms_median"] = _pct(ms, 50)
                    row["pair_ms_p95"] = _pct(ms, 95)
                    row["search_ms_median"] = _pct((x for r in rs for x in r.search_ms), 50)
                    row["first_segment_ms_median"] = _pct((r.first_segment_ms for r in rs), 50)
                rows.append(row)
    return rows


# --------------------------------------------------------------------------------------------
# Presentation


_COLUMNS = (("label", "{:<20}", 20), ("gap_s", "{:>4.1f}", 4), ("method", "{:<13}", 13),
            ("clips", "{:>5d}", 5), ("l2p_cm", "{:>7.2f}", 7), ("mpjpe_cm", "{:>7.2f}", 7),
            ("l2q", "{:>6.3f}", 6), ("npss", "{:>7.4f}", 7), ("foot_skate_cm_s", "{:>6.2f}", 6),
            ("gt_foot_skate_cm_s", "{:>6.2f}", 6), ("key_error_mm_max", "{:>7.3f}", 7),
            ("smoothness", "{:>6.2f}", 6), ("snap_frames", "{:>5d}", 5),
            ("snap_clips", "{:>6.1%}", 6), ("success", "{:>6.1%}", 6),
            ("pair_ms_median", "{:>6.1f}", 6), ("pair_ms_p95", "{:>6.1f}", 6))
_HEAD = {"label": "label", "gap_s": "gap", "method": "method", "clips": "clips",
         "l2p_cm": "L2P cm", "mpjpe_cm": "MPJPE", "l2q": "L2Q", "npss": "NPSS",
         "foot_skate_cm_s": "skate", "gt_foot_skate_cm_s": "gt sk", "key_error_mm_max": "key mm",
         "smoothness": "acc x", "snap_frames": "snaps", "snap_clips": "snap%",
         "success": "succ", "pair_ms_median": "ms p50",
         "pair_ms_p95": "ms p95"}


#: What each column of :func:`format_table` means (printed under the table by ``dmg eval``
#: and in its ``--help``).
COLUMN_HELP = (
    ("label", "content label of the held-out clips (all: every clip)"),
    ("gap", "seconds between keys"),
    ("clips", "held-out clips in the row (each evaluated once at this gap)"),
    ("method", "dmg (this search), interpolation, zero-velocity (baselines on the same keys)"),
    ("L2P cm", "global joint positions: per-frame L2 norm over all joints, mean over the "
               "in-between frames, cm"),
    ("MPJPE", "mean per-joint position error over the in-between frames, cm"),
    ("L2Q", "global rotations: per-frame L2 norm of the quaternion differences, mean"),
    ("NPSS", "power-spectrum distance to ground truth per key interval (0 = same spectrum)"),
    ("skate", "foot skate, cm/s of foot sliding near the floor (gt sk: ground truth's own)"),
    ("key mm", "worst distance from a key pose at a key frame over the clips, mm"),
    ("acc x", "p99 joint acceleration as a multiple of ground truth's (1 = as smooth)"),
    ("snaps", "snap frames summed over the clips: some joint accelerates beyond 1.5x ground "
              "truth's 99.9th percentile for that joint (target 0)"),
    ("snap%", "share of clips with at least one snap frame"),
    ("succ", "pairs connected by the search (dmg only; the baselines always 'succeed')"),
    ("ms p50/p95", "synthesis time per keyframe pair, median and 95th percentile"),
)


def columns_help() -> str:
    """:data:`COLUMN_HELP` as lines ``name: meaning``."""
    width = max(len(k) for k, _ in COLUMN_HELP)
    return "\n".join(f"  {k:<{width}}  {v}" for k, v in COLUMN_HELP)


def format_table(rows: Sequence[dict[str, Any]]) -> str:
    """Compact fixed-width text table of :func:`summarize` rows."""
    lines = [" ".join(f"{_HEAD[k]:>{w}}" if k not in ("label", "method") else f"{_HEAD[k]:<{w}}"
                      for k, _, w in _COLUMNS)]
    prev = None
    for r in rows:
        if prev is not None and (r["label"], r["gap_s"]) != prev:
            lines.append("")
        prev = (r["label"], r["gap_s"])
        cells = []
        for k, fmt, w in _COLUMNS:
            v = r.get(k)
            if v is None or (isinstance(v, float) and not np.isfinite(v)):
                cells.append(" " * (w - 1) + "-")
            else:
                cells.append(fmt.format(v[:w] if isinstance(v, str) else v))
        lines.append(" ".join(cells))
    return "\n".join(lines)


def plot(rows: Sequence[dict[str, Any]], path: str | Path, label: str = "all") -> None:
    """Metrics against the gap, one line per method (rows of ``label``), PNG written
    atomically."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = (("l2p_cm", "L2P (cm)"), ("l2q", "L2Q"), ("npss", "NPSS"),
              ("foot_skate_cm_s", "foot skate (cm/s)"), ("smoothness", "accel p99 / GT"),
              ("mpjpe_cm", "MPJPE (cm)"))
    sel = [r for r in rows if r["label"] == label]
    fig, axes = plt.subplots(2, 3, figsize=(13, 7), constrained_layout=True)
    for ax, (key, title) in zip(axes.flat, panels, strict=True):
        for method in METHODS:
            rs = sorted((r for r in sel if r["method"] == method), key=lambda r: r["gap_s"])
            if rs:
                ax.plot([r["gap_s"] for r in rs], [r[key] for r in rs], "o-", label=method)
        if key == "foot_skate_cm_s":
            rs = sorted((r for r in sel if r["method"] == "dmg"), key=lambda r: r["gap_s"])
            ax.plot([r["gap_s"] for r in rs], [r["gt_foot_skate_cm_s"] for r in rs], "k--",
                    label="ground truth")
        if key == "smoothness":
            ax.axhline(1.0, color="k", ls="--", lw=0.8)
        ax.set_title(title)
        ax.set_xlabel("gap (s)")
        ax.grid(alpha=0.3)
    axes.flat[0].legend()
    fig.suptitle(f"DMG in-betweening vs baselines ({label})")
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)


PREVIEW_METHODS = ("ground truth", "dmg", "interpolation")


def preview_path(folder: str | Path, result: ClipResult, fmt: str = "png") -> Path:
    """``FOLDER/<clip>_gap<gap>s.<fmt>``."""
    return Path(folder) / f"{result.clip}_gap{result.gap_s:g}s.{fmt}"


def preview_clip(
    result: ClipResult, path: str | Path, *, max_intervals: int = 3,
    methods: Sequence[str] = PREVIEW_METHODS,
) -> Path:
    """Draw ``result`` (evaluated with ``keep_motions=True``) as stick figures, ground truth
    beside each method: a ``.png`` with one row per motion (keys and two in-betweens per key
    interval) or a ``.gif`` with one column per motion. Shows the first ``max_intervals``
    key intervals; keyframes in gold; each row/column titled with its method and MPJPE over
    the whole clip. Written atomically; returns the path."""
    if result.motions is None:
        raise ValueError(f"{result.clip}: evaluated without keep_motions, nothing to draw")
    keys = np.asarray(result.motions.keys, np.int64)
    m = int(min(max(max_intervals, 1), len(keys) - 1))
    end = int(keys[m]) + 1
    motions, labels = [], []
    for name in methods:
        motions.append(result.motions.motions[name].slice(0, end))
        mp = result.metrics.get(name, {}).get("mpjpe_cm")
        labels.append(name if mp is None or not np.isfinite(mp) else f"{name}  MPJPE {mp:.1f} cm")
    gap_s = result.gap_s
    span_s = (result.frames - 1) / motions[0].fps
    shown = f"{span_s:.1f} s" if m == len(keys) - 1 else f"first {m * gap_s:g} of {span_s:.1f} s"
    title = f"{result.clip}  ({result.label})  keys every {gap_s:g} s, {shown}"
    path = Path(path)
    gif = path.suffix.lower() == ".gif"
    render_comparison(motions, path, labels=labels, keyframes=keys[: m + 1].tolist(),
                      title=title, poses=3 * m + 1, size=(360, 400) if gif else None)
    return path

