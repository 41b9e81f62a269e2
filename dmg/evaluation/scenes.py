"""Random scenes (the paper's own experiment): keys far apart in space and time.

A scene is 4 keys, each a walk or run frame of the index placed on the floor. Consecutive
keys are 2, 4, 6, 8 or 10 s apart (``GAPS_S``), spaced at walking (0.9-1.4 m/s) or running
(2.2-3.2 m/s) speed, with up to +-60 degrees of heading change between them. There is no
ground truth: a scene is scored per pair on best effort, time warp outside 0.8-1.25x, foot
skate against the database's own skate for the pair's kind of motion, snap frames and
latency, all by gap length. The scenes come from one seed, and each can be written as a keys
file (:func:`scene_keys_json`) to replay it with ``dmg synth --keys``.

API: :func:`evaluate_scenes` (all of it: ``dmg eval --scenes N``, ``bench/scenes.py``);
:func:`make_scenes`, :func:`run_scenes` -> :class:`PairScore` rows, :func:`summarize` (per
gap), :func:`format_table`, :func:`plot`.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dmg.index import Database
from dmg.io.atomic import atomic_path, atomic_write
from dmg.motion.contacts import foot_skate_cm_s
from dmg.synthesis import Keyframe, SynthesisOptions, synthesize
from dmg.synthesis.diagnostics import warp_flag
from dmg.synthesis.keys import dumps_keys, keyframes_to_json
from dmg.synthesis.request import Placement
from dmg.synthesis.search import prepare_search

log = logging.getLogger(__name__)

GAPS_S = (2.0, 4.0, 6.0, 8.0, 10.0)
# Spacing between consecutive keys (m/s) and the content label of their key frames.
SPEEDS_M_S: dict[str, tuple[float, float]] = {"walk": (0.9, 1.4), "run": (2.2, 3.2)}
MAX_TURN_DEG = 60.0
KEYS_PER_SCENE = 4
WARP_RANGE = (0.8, 1.25)  # time warp played at natural speed
# Least horizontal root speed (m/s) of a key frame of each kind: locomotion, not a start.
MIN_KEY_SPEED_M_S = {"walk": 0.6, "run": 1.6}
_EDGE_FRAMES = 15  # key frames are taken this far from a clip's ends


@dataclass(frozen=True)
class Scene:
    """One scene: ``keyframes`` (placed database frames) and, per pair, its ``gaps_s`` and
    ``kinds`` ("walk" or "run": the spacing and the key frames' content)."""

    index: int
    keyframes: list[Keyframe]
    gaps_s: tuple[float, ...]
    kinds: tuple[str, ...]


@dataclass
class PairScore:
    """One synthesized pair of a scene. ``skate_ratio``: its foot skate over the database's
    own for its kind; ``snap_frames``: its snap frames (PairDiagnostics.snap_frames)."""

    scene: int
    pair: int
    gap_s: float
    kind: str
    distance_m: float
    turn_deg: float
    connected: bool
    time_warp: float
    foot_skate_cm_s: float
    skate_ratio: float
    ms: float
    stop_reason: str
    cpu_ms: float = float("nan")  # this thread's CPU time for the pair (load-independent)
    reason: str = ""
    snap_frames: int = -1

    @property
    def warp_ok(self) -> bool:
        return WARP_RANGE[0] <= self.time_warp <= WARP_RANGE[1]


@dataclass
class SceneRun:
    """All pairs of all scenes plus per-scene time to the first pair (ms)."""

    pairs: list[PairScore] = field(default_factory=list)
    first_pair_ms: list[float] = field(default_factory=list)
    first_pair_cpu_ms: list[float] = field(default_factory=list)
    failed_scenes: list[int] = field(default_factory=list)


def _root_speed(db: Database) -> NDArray[np.float64]:
    """Horizontal root speed (m/s) per db frame (forward differences, 0 at a clip's end)."""
    r = np.asarray(db.root_positions, np.float64)[:, [0, 2]]
    v = np.zeros(db.num_frames)
    v[:-1] = np.linalg.norm(np.diff(r, axis=0), axis=1) * db.fps
    v[np.asarray(db.clip_stops) - 1] = 0.0
    return v


def key_candidates(db: Database) -> dict[str, NDArray[np.int64]]:
    """Per kind, the db frames a key may be: clips whose ``content`` label is the kind, away
    from the clip's ends, moving at least ``MIN_KEY_SPEED_M_S``."""
    speed = _root_speed(db)
    out: dict[str, NDArray[np.int64]] = {}
    for kind in SPEEDS_M_S:
        frames = []
        for c, labels in enumerate(db.clip_labels):
            if labels.get("content") != kind:
                continue
            a, b = int(db.clip_starts[c]) + _EDGE_FRAMES, int(db.clip_stops[c]) - _EDGE_FRAMES
            if b > a:
                f = np.arange(a, b)
                frames.append(f[speed[f] >= MIN_KEY_SPEED_M_S[kind]])
        out[kind] = np.concatenate(frames) if frames else np.zeros(0, np.int64)
        if out[kind].size == 0:
            raise ValueError(f"the index has no {kind} frames (content={kind}) for scenes")
    return out


def _frame_ref(db: Database, f: int) -> tuple[str, int]:
    c = int(db.clip_ids[f])
    return db.clip_names[c], int(f - db.clip_starts[c])


def make_scenes(db: Database, count: int, seed: int) -> list[Scene]:
    """``count`` random scenes from ``seed`` (same index and seed, same scenes)."""
    rng = np.random.default_rng(seed)
    cand = key_candidates(db)
    scenes = []
    for s in range(count):
        kinds = tuple(str(rng.choice(list(SPEEDS_M_S))) for _ in range(KEYS_PER_SCENE - 1))
        gaps = tuple(float(rng.choice(GAPS_S)) for _ in range(KEYS_PER_SCENE - 1))
        heading = float(rng.uniform(-np.pi, np.pi))
        x = z = 0.0
        t = 0.0
        keys = []
        for i in range(KEYS_PER_SCENE):
            kind = kinds[min(i, len(kinds) - 1)] if i == 0 else kinds[i - 1]
            clip, frame = _frame_ref(db, int(rng.choice(cand[kind])))
            keys.append(Keyframe(time_s=t, clip=clip, frame=frame,
                                 placement=Placement(x_m=x, z_m=z, heading_rad=heading)))
            if i == KEYS_PER_SCENE - 1:
                break
            lo, hi = SPEEDS_M_S[kinds[i]]
            dist = float(rng.uniform(lo, hi)) * gaps[i]
            turn = float(np.radians(rng.uniform(-MAX_TURN_DEG, MAX_TURN_DEG)))
            # Travel along the mean heading of the two keys (an arc's chord), face the new one.
            travel = heading + 0.5 * turn
            x, z = x + dist * np.sin(travel), z + dist * np.cos(travel)
            heading = float(np.angle(np.exp(1j * (heading + turn))))
            t += gaps[i]
        scenes.append(Scene(s, keys, gaps, kinds))
    return scenes


def scene_keys_json(scene: Scene, options: SynthesisOptions) -> dict[str, Any]:
    """The scene as a keys-file document (``dmg synth --keys`` replays it)."""
    return keyframes_to_json(scene.keyframes, options)


def database_skate(db: Database, kinds: Sequence[str], clips_per_kind: int = 40,
                   seed: int = 0) -> dict[str, float]:
    """Per kind, the mean foot skate (cm/s) of up to ``clips_per_kind`` database clips whose
    content is that kind: real motion's own score (toes skim the floor in swing)."""
    rng = np.random.default_rng(seed)
    foot = list(db.roles.contact_joints)
    out = {}
    for kind in kinds:
        clips = [c for c, lab in enumerate(db.clip_labels) if lab.get("content") == kind]
        pick = rng.permutation(clips)[:clips_per_kind]
        vals = [foot_skate_cm_s(np.asarray(db.global_positions[int(db.clip_starts[c]):
                                                               int(db.clip_stops[c])]),
                                db.fps, foot) for c in pick]
        out[kind] = float(np.mean(vals)) if vals else float("nan")
    return out


def run_scenes(
    db: Database,
    scenes: Sequence[Scene],
    options: SynthesisOptions,
    *,
    on_pair: Callable[[PairScore], None] | None = None,
) -> SceneRun:
    """Synthesize every scene; one :class:`PairScore` per pair (snap frames from the pair's
    diagnostics: thresholds of the database's clips of the labels its path used)."""
    ref = database_skate(db, list(SPEEDS_M_S))
    run = SceneRun()
    for sc in scenes:
        t0, c0 = time.perf_counter(), time.thread_time()
        first = True
        failed = False
        for seg in synthesize(db, sc.keyframes, options):
            cpu_ms = (time.thread_time() - c0) * 1e3
            if first:
                run.first_pair_ms.append((time.perf_counter() - t0) * 1e3)
                run.first_pair_cpu_ms.append(cpu_ms)
                first = False
            d = seg.diagnostics
            i = seg.pair_index
            ka, kb = sc.keyframes[i].placement, sc.keyframes[i + 1].placement
            assert ka is not None and kb is not None
            dist = float(np.hypot(kb.x_m - ka.x_m, kb.z_m - ka.z_m))
            turn = float(np.degrees(np.angle(np.exp(1j * (kb.heading_rad - ka.heading_rad)))))
            score = PairScore(
                scene=sc.index, pair=i, gap_s=sc.gaps_s[i], kind=sc.kinds[i], distance_m=dist,
                turn_deg=turn, connected=d.connected, time_warp=d.time_warp,
                foot_skate_cm_s=d.foot_skate_cm_s,
                skate_ratio=d.foot_skate_cm_s / ref[sc.kinds[i]], ms=d.ms,
                stop_reason=d.stop_reason, reason=d.reason, snap_frames=d.snap_frames,
                cpu_ms=cpu_ms,
            )
            failed |= (not score.connected) or (not score.warp_ok) or score.snap_frames > 0
            run.pairs.append(score)
            if on_pair is not None:
                on_pair(score)
            c0 = time.thread_time()
        if failed:
            run.failed_scenes.append(sc.index)
    return run


def summarize(run: SceneRun) -> list[dict[str, Any]]:
    """One row per gap (and an ``all`` row): pairs, best-effort count, warp share in range
    and its 5th/50th/95th percentiles, mean skate ratio, snap frames, median ms per second
    of gap."""
    rows = []
    gaps: list[float | str] = [*sorted({p.gap_s for p in run.pairs}), "all"]
    for g in gaps:
        ps = [p for p in run.pairs if g == "all" or p.gap_s == g]
        if not ps:
            continue
        warp = np.array([p.time_warp for p in ps])
        snaps = [p.snap_frames for p in ps if p.snap_frames >= 0]
        rows.append({
            "gap_s": g,
            "pairs": len(ps),
            "best_effort": sum(not p.connected for p in ps),
            "warp_in_range": float(np.mean([p.warp_ok for p in ps])),
            "warp_p5": float(np.percentile(warp, 5)),
            "warp_p50": float(np.percentile(warp, 50)),
            "warp_p95": float(np.percentile(warp, 95)),
            "skate_ratio": float(np.mean([p.skate_ratio for p in ps])),
            "snap_frames": int(sum(snaps)) if snaps else -1,
            "ms_per_s": float(np.median([p.ms / p.gap_s for p in ps])),
            "cpu_ms_per_s": float(np.median([p.cpu_ms / p.gap_s for p in ps])),
            "ms_max": float(max(p.ms for p in ps)),
        })
    return rows


def format_table(rows: Sequence[dict[str, Any]], run: SceneRun) -> str:
    head = (f"{'gap s':>6} {'pairs':>5} {'best-eff':>8} {'warp ok':>7} {'warp p5':>7} "
            f"{'p50':>5} {'p95':>5} {'skate x':>7} {'snaps':>5} {'ms/s':>6} {'cpu/s':>6} "
            f"{'ms max':>7}")
    lines = [head]
    for r in rows:
        g = r["gap_s"] if isinstance(r["gap_s"], str) else f"{r['gap_s']:g}"
        snaps = "-" if r["snap_frames"] < 0 else str(r["snap_frames"])
        lines.append(
            f"{g:>6} {r['pairs']:5d} {r['best_effort']:8d} {100 * r['warp_in_range']:6.0f}% "
            f"{r['warp_p5']:7.2f} {r['warp_p50']:5.2f} {r['warp_p95']:5.2f} "
            f"{r['skate_ratio']:7.2f} {snaps:>5} {r['ms_per_s']:6.1f} {r['cpu_ms_per_s']:6.1f} "
            f"{r['ms_max']:7.0f}"
        )
    if run.first_pair_ms:
        fp = np.array(run.first_pair_ms)
        cp = np.array(run.first_pair_cpu_ms)
        lines.append(f"time to first pair: median {np.median(fp):.0f} ms, max {fp.max():.0f} ms "
                     f"over {fp.size} scenes (CPU time: median {np.median(cp):.0f} ms)")
    lines.append("ms/s: median wall-clock ms per second of gap; cpu/s: the same in this "
                 "thread's CPU time (what an unloaded core would take)")
    return "\n".join(lines)


def plot(run: SceneRun, path: str | Path, title: str = "") -> None:
    """A PNG: per gap, time warp of every pair (walk/run, best effort marked) with the
    0.8-1.25 band, foot skate ratio, and latency in CPU ms per second of gap (wall clock
    faint beside it)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(14, 4.2))
    jitter = np.random.default_rng(0)
    for kind, color in (("walk", "tab:blue"), ("run", "tab:orange")):
        ps = [p for p in run.pairs if p.kind == kind]
        if not ps:
            continue
        g = np.array([p.gap_s for p in ps]) + jitter.uniform(-0.35, 0.35, len(ps))
        be = np.array([not p.connected for p in ps])
        axes[2].scatter(g, [p.ms / p.gap_s for p in ps], s=10, color=color, alpha=0.25)
        for ax, vals in zip(axes, ([p.time_warp for p in ps], [p.skate_ratio for p in ps],
                                   [p.cpu_ms / p.gap_s for p in ps]), strict=True):
            v = np.asarray(vals)
            ax.scatter(g[~be], v[~be], s=18, color=color, label=kind, alpha=0.8)
            if be.any():
                ax.scatter(g[be], v[be], s=40, marker="x", color="red",
                           label=f"{kind} best effort")
    axes[0].axhspan(*WARP_RANGE, color="green", alpha=0.12)
    axes[0].set_ylabel("time warp (path frames / gap frames)")
    axes[1].axhline(1.2, color="green", ls="--", lw=1)
    axes[1].set_ylabel("foot skate / database's own")
    axes[2].axhline(25, color="green", ls="--", lw=1)
    axes[2].set_ylabel("CPU ms per second of gap (faint: wall clock)")
    axes[2].set_yscale("log")
    for ax in axes:
        ax.set_xlabel("gap (s)")
        ax.set_xticks(list(GAPS_S))
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=90, format="png")
    plt.close(fig)



def _pair_line(p: PairScore) -> str:
    if not p.connected:
        flag = "BEST-EFFORT"
    elif not p.warp_ok:
        flag = warp_flag(p.time_warp)
    elif p.snap_frames > 0:
        flag = f"{p.snap_frames} snap(s)"
    else:
        flag = "ok"
    return (f"scene {p.scene:3d} pair {p.pair} {p.kind:4s} gap {p.gap_s:4.0f} s "
            f"{p.distance_m:5.1f} m turn {p.turn_deg:+4.0f}: {flag:12s} warp {p.time_warp:.2f} "
            f"skate {p.skate_ratio:.2f}x snaps {p.snap_frames} {p.ms:6.0f} ms {p.stop_reason}"
            + (f"  [{p.reason}]" if p.reason else ""))


def evaluate_scenes(
    db: Database,
    count: int,
    seed: int,
    options: SynthesisOptions,
    out_dir: str | Path,
    *,
    plot_path: str | Path | None = None,
    echo: Callable[[str], None] = print,
) -> dict[str, Any]:
    """The whole scenes evaluation: ``count`` scenes from ``seed``, a line per pair and the
    table by gap through ``echo``, the plot (``plot_path``, default ``out_dir/scenes.png``)
    and a keys file ``out_dir/sceneNNN.keys.json`` for every scene with a best-effort,
    off-speed or snapping pair. Returns the JSON-ready report."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    echo(f"scenes: {count} from seed {seed} (replay one: dmg synth --keys "
         f"{out}/sceneNNN.keys.json)")
    scenes = make_scenes(db, count, seed)
    options = replace(options, seed=seed)
    # A warm server: the one-time tables (kd-tree, contact changes, snap thresholds of every
    # content label) are built before the clock of the first pair starts.
    prepare_search(db, options.labels or None)
    run = run_scenes(db, scenes, options, on_pair=lambda p: echo(_pair_line(p)))
    rows = summarize(run)
    echo("")
    echo(format_table(rows, run))
    png = Path(plot_path) if plot_path else out / "scenes.png"
    plot(run, png, f"{count} random scenes, seed {seed}")
    echo(f"wrote {png}")
    written = []
    for i in run.failed_scenes:
        path = out / f"scene{i:03d}.keys.json"
        with atomic_write(path, "w") as f:
            f.write(dumps_keys(scene_keys_json(scenes[i], options)))
        written.append(str(path))
        echo(f"wrote {path} (a scene with a best-effort, off-speed or snapping pair)")
    return {"seed": seed, "scenes": count, "rows": rows, "first_pair_ms": run.first_pair_ms,
            "first_pair_cpu_ms": run.first_pair_cpu_ms,
            "pairs": [asdict(p) for p in run.pairs], "failed_scene_keys": written,
            "plot": str(png)}
