"""``dmg synth``: in-between keyframes locally (``--index``) or on a server (``--server``).

One command, one set of options, one code path; only the source of the segments differs (the
library's :func:`~dmg.synthesis.synthesize` in this process, or the stream of a ``dmg-server``,
:mod:`dmg.cli.remote`):

- keys from a keys JSON file (``--keys``, format and options of :mod:`dmg.synthesis.keys`), or
  every ``--every`` seconds of ``--keys-from`` (frames :func:`dmg.synthesis.keys.frames_every`):
  a motion file (explicit poses on that file's skeleton) or the name of a database clip (frame
  references). A key clip that is in the database is excluded from the search;
- ``--k/--b/--iterations/--seed/--label`` override the keys file's options only when given
  (defaults: :class:`dmg.synthesis.SynthesisOptions`); ``--label KEY=VALUE[,VALUE...]``,
  repeated flags merge;
- keys on any humanoid rig (``--keys-from`` a CMU ``.amc``, a Mixamo or UE-named BVH, ...):
  the output is on that rig (:mod:`dmg.synthesis.rig`), its roles found by name or topology
  or given by ``--joint-map map.json`` (format in :mod:`dmg.motion.rigmap`); ``--fps`` sets
  the output rate, by default the key file's own rate for ``--keys-from`` a motion file and
  the database's otherwise;
- output by extension; with ``--server`` a ``.usda``/``.usdc`` is written by the server
  (``ExportUsd``) unless ``--preview`` needs the frames here;
- a line per resolved pair on stdout, or with ``--progress jsonl`` one JSON object per line,
  the same objects for both sources: ``header``, one ``pair`` per pair, ``summary`` (the last
  line of a successful run); a run that fails or is interrupted ends with a ``result`` line
  (``status`` error/interrupted, ``code``, ``field``, ``message``) instead (schema in the
  README, "JSON lines").

``--index`` and ``--server`` together are refused (the server has its own database).

Exit codes: 0 done (also when some pairs were not connected: they are reported), 2 bad input or
the server refused the request, 1 anything else (server unreachable, I/O), 130 interrupted.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from dmg.cli.remote import (
    add_connection_flags,
    connect,
    refusal,
    remote_export,
    remote_segments,
)
from dmg.evaluation.preview import render_preview
from dmg.index import Database, DatabaseError
from dmg.io import MotionFormatError, load_motion, save_motion
from dmg.io.atomic import atomic_write
from dmg.motion.rigmap import load_joint_map_file
from dmg.motion.skeleton import Motion, Skeleton, SourceUnits
from dmg.synthesis import (
    Keyframe,
    RequestError,
    Segment,
    SynthesisOptions,
    concatenate,
    synthesize,
)
from dmg.synthesis.diagnostics import PairDiagnostics
from dmg.synthesis.keys import frames_every, keyframes_at, load_keys
from dmg.synthesis.request import validate
from dmg_clients.client import (
    DmgRpcError,
    ExportProgress,
    PairEvent,
    StreamEvent,
    StreamHeader,
    StreamSummary,
)

REMOTE_SUFFIXES = (".bvh", ".usda", ".usdc", ".usd")


class UsageError(Exception):
    """The command line is incomplete (printed as ``dmg synth: <message>``, exit 2)."""


# --------------------------------------------------------------------------------------------
# The request from the command line


def parse_labels(items: Iterable[str] | None, flag: str = "--label") -> dict[str, list[str]]:
    """``["content=walk,run", "style=happy"]`` -> ``{"content": ["walk", "run"], "style":
    ["happy"]}``: values split on commas, a key given twice accumulates values. The one
    parser of ``KEY=VALUE`` label flags (``dmg synth --label``, ``dmg eval --labels`` and
    ``--search-label``); errors name ``flag``."""
    out: dict[str, list[str]] = {}
    for item in items or []:
        key, sep, values = item.partition("=")
        if not sep or not key.strip() or not values.strip():
            raise RequestError(flag, f"expects KEY=VALUE[,VALUE...], got {item!r}")
        bucket = out.setdefault(key.strip(), [])
        for v in (v.strip() for v in values.split(",")):
            if v and v not in bucket:
                bucket.append(v)
    return out


def options_from_args(args: argparse.Namespace, base: SynthesisOptions) -> SynthesisOptions:
    """``base`` (a keys file's options, or the defaults) with the flags actually given."""
    return replace(
        base,
        k=base.k if args.k is None else int(args.k),
        b=base.b if args.b is None else int(args.b),
        max_iterations=base.max_iterations if args.iterations is None else int(args.iterations),
        budget_ms=base.budget_ms if args.budget_ms is None else float(args.budget_ms),
        seed=base.seed if args.seed is None else int(args.seed),
        labels=parse_labels(args.label) or base.labels,
        fps=base.fps if getattr(args, "fps", None) is None else float(args.fps),
    )


@dataclass
class KeyRequest:
    """What the command asks for: keys, options, the explicit poses' skeleton and the source
    file's units (both None for a keys file or database frames)."""

    keyframes: list[Keyframe]
    options: SynthesisOptions
    skeleton: Skeleton | None = None
    units: SourceUnits | None = None
    joint_map: dict[str, object] | None = None


def request_from_args(
    args: argparse.Namespace, clip_frames: Mapping[str, int], fps: float
) -> KeyRequest:
    """Keys and options of the command line; ``clip_frames`` maps the database's clip names to
    their frame counts, ``fps`` its frame rate."""
    key_clip = None
    if args.keys:
        keys, base = load_keys(args.keys)
        req = KeyRequest(keys, base)
    elif args.keys_from:
        if args.every is None:
            raise UsageError("--keys-from needs --every SECONDS")
        source = str(args.keys_from)
        if source in clip_frames and not Path(source).is_file():
            frames = frames_every(clip_frames[source], fps, args.every)
            keys = [Keyframe(time_s=f / fps, clip=source, frame=f) for f in frames]
            req, key_clip = KeyRequest(keys, SynthesisOptions()), source
            duration = (clip_frames[source] - 1) / fps
        else:
            up = getattr(args, "keys_up", None)
            if up is not None and Path(source).suffix.lower() != ".bvh":
                raise UsageError("--keys-up is for BVH files (ASF/AMC is Y-up, USD says its own)")
            motion = load_motion(source, **({"up": up} if up else {}))
            keys = keyframes_at(motion, frames_every(motion.num_frames, motion.fps, args.every))
            # Output at the key file's own rate unless --fps says otherwise.
            req = KeyRequest(keys, SynthesisOptions(fps=float(motion.fps)), motion.skeleton,
                             motion.units)
            key_clip, duration = motion.name, motion.duration_s
        if len(keys) < 2:
            raise RequestError(
                "every", f"{args.every} s gives fewer than 2 keys in a {duration:.2f} s clip"
            )
    else:
        raise UsageError("give --keys KEYS.json or --keys-from CLIP --every SECONDS")
    req.options = options_from_args(args, req.options)
    if getattr(args, "joint_map", None):
        try:
            req.joint_map = load_joint_map_file(args.joint_map)
        except ValueError as e:
            raise RequestError("--joint-map", str(e)) from None
    if key_clip is not None and key_clip in clip_frames:
        req.options.exclude_clips = [*req.options.exclude_clips, key_clip]
        print(f"excluding {key_clip} (the key clip) from the search", file=sys.stderr)
    return req


# --------------------------------------------------------------------------------------------
# Progress


@dataclass
class Progress:
    """Prints one line (text) or one JSON object (``jsonl``) per resolved pair and collects
    the diagnostics. In jsonl the objects are the same for both sources (schema in the README,
    "JSON lines"): one ``header``, one ``pair`` per pair in pair order, one ``summary``, then
    the final ``result`` line (:func:`result_line`)."""

    jsonl: bool
    pair_count: int
    diagnostics: list[PairDiagnostics] = field(default_factory=list)
    header_sent: bool = False
    summary_sent: bool = False
    frame_count: int = 0  # frames of the output so far
    compute_time_s: float = 0.0

    def _emit(self, obj: Mapping[str, object]) -> None:
        emit_json(obj)

    def header(self, keyframe_count: int, fps: float, joints: int, received_at: float) -> None:
        """The ``header`` object (once, before the first pair)."""
        if self.header_sent:
            return
        self.header_sent = True
        if self.jsonl:
            self._emit({"type": "header", "pair_count": self.pair_count,
                        "keyframe_count": keyframe_count, "fps": fps, "joints": joints,
                        "received_at": received_at})

    def pair(
        self,
        d: PairDiagnostics,
        frame_count: int,
        compute_time_s: float,
        received_at: float,
        start_frame: int | None = None,
    ) -> None:
        """``frame_count``: frames this pair adds to the output (pair 0 holds key 0, every
        pair its end key, so they sum to the output's frames); ``d.frames`` is the pair's span
        key to key with both keys counted (``frame_count + 1`` for every pair after 0)."""
        self.diagnostics.append(d)
        start = self.frame_count if start_frame is None else int(start_frame)
        self.frame_count = start + int(frame_count)
        self.compute_time_s += float(compute_time_s)
        if self.jsonl:
            self._emit({
                "type": "pair", "pair_index": d.pair_index, "start_frame": start,
                "frame_count": frame_count,
                "frames": frame_count,  # deprecated alias of frame_count (older readers)
                "connected": d.connected,
                "compute_time_s": compute_time_s, "diagnostics": d.as_dict(),
                "received_at": received_at,
            })
            return
        # "ok" only for a connected pair at natural speed; else what is wrong, and why.
        if not d.connected:
            mark = f"BEST-EFFORT ({d.stop_reason or 'not connected'})"
            mark += f" {d.warp_flag}" if d.warp_flag else ""
        else:
            mark = d.warp_flag or "ok "
        worst = f" ({d.snap_joint} {d.snap_ratio:.1f}x)" if d.snap_frames else ""
        print(
            f"pair {d.pair_index + 1}/{self.pair_count} {mark} frames {frame_count:4d} "
            f"warp {d.time_warp:.3f} iter {d.iterations:2d} "
            f"nodes {d.out_tree_nodes}+{d.in_tree_nodes} "
            f"skate {d.foot_skate_cm_s:.1f} cm/s "
            f"snaps {d.snap_frames}{worst}"
            f"  {d.ms:.0f} ms"
            + (f"  [{d.reason}]" if d.reason else ""),
            flush=True,
        )

    def summary(self, received_at: float, queue_time_s: float = 0.0,
                compute_time_s: float | None = None) -> None:
        """The ``summary`` object (once, after the last pair)."""
        if self.summary_sent:
            return
        self.summary_sent = True
        if self.jsonl:
            unconnected = [d.pair_index for d in self.diagnostics if not d.connected]
            self._emit({"type": "summary", "pair_count": len(self.diagnostics),
                        "connected_pair_count": len(self.diagnostics) - len(unconnected),
                        "unconnected_pair_indices": unconnected,
                        "frame_count": self.frame_count,
                        "compute_time_s": (self.compute_time_s if compute_time_s is None
                                           else compute_time_s),
                        "queue_time_s": queue_time_s, "received_at": received_at})

    def local(self, seg: Segment) -> None:
        """A segment synthesized in this process."""
        d = seg.diagnostics
        self.pair(d, seg.motion.num_frames, d.ms / 1e3, time.time(), seg.start_frame)

    def event(self, ev: StreamEvent | ExportProgress) -> None:
        """A message of the server's stream."""
        if isinstance(ev, PairEvent):
            self.pair(ev.diagnostics, ev.num_frames, ev.compute_time_s, ev.received_at,
                      ev.start_frame)
        elif isinstance(ev, ExportProgress):
            self.pair(ev.diagnostics, ev.frame_count, ev.compute_time_s, ev.received_at)
        elif isinstance(ev, StreamHeader):
            self.header(ev.keyframe_count, ev.fps, ev.skeleton.num_joints, ev.received_at)
        elif isinstance(ev, StreamSummary):
            self.summary(ev.received_at, ev.queue_time_s, ev.compute_time_s)


def emit_json(obj: Mapping[str, object]) -> None:
    """One JSON object on one line of stdout, flushed (NaN written as null)."""
    sys.stdout.write(json.dumps(_finite(obj), default=float) + "\n")
    sys.stdout.flush()


def _finite(x: object) -> object:
    """``x`` with NaN and Inf floats as None (JSON has neither)."""
    if isinstance(x, float):
        return x if np.isfinite(x) else None
    if isinstance(x, Mapping):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    return x


# --------------------------------------------------------------------------------------------
# Command


@dataclass
class Outcome:
    """A finished synthesis: the request, the motion (None when the server wrote the file),
    its frame count and frame rate, the pairs' diagnostics and what the source adds to the
    summary line."""

    request: KeyRequest
    motion: Motion | None
    frames: int
    fps: float
    diagnostics: list[PairDiagnostics]
    where: str


class SynthFailure(Exception):
    """Why ``dmg synth`` failed: ``message`` (stderr), ``exit_code``, ``code`` (a gRPC status
    name, also for local runs: INVALID_ARGUMENT, NOT_FOUND, ...) and ``field`` (keys-file
    spelling, or a flag such as ``--index``; empty when no single field is at fault)."""

    def __init__(self, message: str, exit_code: int = 2, code: str = "INVALID_ARGUMENT",
                 field: str = "") -> None:
        super().__init__(message)
        self.message, self.exit_code, self.code, self.field = message, exit_code, code, field


def result_line(status: str, code: str, field: str = "", message: str = "",
                **extra: object) -> dict[str, object]:
    """The final JSON line of a failed ``--progress jsonl`` run: ``{"type": "result",
    "status": "error" | "interrupted", "code", "field", "message", "exit_code"}``."""
    return {"type": "result", "status": status, "code": code, "field": field,
            "message": message, **extra}


def _save(segments: list[Segment], out: Path, units: SourceUnits | None) -> Motion:
    """Concatenate the segments and write them to ``out`` (format by extension)."""
    motion = concatenate(segments, name=out.stem)
    if units is not None:
        motion.units = units
    try:
        save_motion(out, motion)
    except (ValueError, OSError) as e:
        raise SynthFailure(f"cannot write {out}: {e}", 1, "UNKNOWN", "--output") from None
    return motion


def _run_local(args: argparse.Namespace, out: Path, t0: float) -> Outcome:
    try:
        db = Database.load(args.index)
    except DatabaseError as e:
        raise SynthFailure(str(e), 2, "INVALID_ARGUMENT", "--index") from None
    clip_frames = {
        name: int(db.clip_stops[c] - db.clip_starts[c]) for c, name in enumerate(db.clip_names)
    }
    req = request_from_args(args, clip_frames, db.fps)
    db.prepare(req.options.labels or None)
    t_ready = time.perf_counter()
    progress = Progress(args.progress == "jsonl", len(req.keyframes) - 1)
    validate(db, req.keyframes, req.options, skeleton=req.skeleton,
             joint_map=req.joint_map)  # no header when refused
    fps = db.fps if req.options.fps is None else req.options.fps
    joints = db.num_joints if req.skeleton is None else req.skeleton.num_joints
    progress.header(len(req.keyframes), fps, joints, time.time())
    segments = []
    for seg in synthesize(db, req.keyframes, req.options, skeleton=req.skeleton,
                          joint_map=req.joint_map):
        segments.append(seg)
        progress.local(seg)
    progress.summary(time.time(), compute_time_s=time.perf_counter() - t_ready)
    motion = _save(segments, out, req.units)
    where = f"{t_ready - t0:.2f} s loading"
    return Outcome(req, motion, motion.num_frames, fps, progress.diagnostics, where)


def _run_remote(args: argparse.Namespace, out: Path) -> Outcome:
    suffix = out.suffix.lower()
    if suffix not in REMOTE_SUFFIXES:
        raise SynthFailure(f"output must be .bvh, .usda or .usdc, got {out.name!r}",
                           field="--output")
    where = f"server {args.server}"
    with connect(args) as client:
        info = client.describe()
        req = request_from_args(args, {c.name: c.frame_count for c in info.clips}, info.fps)
        progress = Progress(args.progress == "jsonl", len(req.keyframes) - 1)
        if suffix == ".bvh" or args.preview:
            segments = list(remote_segments(
                client, req.keyframes, req.options, req.skeleton, progress.event, req.joint_map
            ))
            progress.summary(time.time())  # a no-op: the server's summary came last
            motion = _save(segments, out, req.units)
            return Outcome(req, motion, motion.num_frames, info.fps, progress.diagnostics, where)

        def on_progress(p: ExportProgress) -> None:
            progress.header(len(req.keyframes), info.fps, info.skeleton.num_joints, time.time())
            progress.event(p)

        fmt = "usda" if suffix == ".usda" else "usdc"
        data = remote_export(client, req.keyframes, req.options, req.skeleton, fmt, on_progress,
                             req.joint_map)
        progress.summary(time.time())  # ExportUsd's summary is not passed on by the client
        try:
            with atomic_write(out, "wb") as f:
                f.write(data)
        except OSError as e:
            raise SynthFailure(f"cannot write {out}: {e}", 1, "UNKNOWN", "--output") from None
        return Outcome(req, None, progress.frame_count, info.fps, progress.diagnostics, where)


def _failure(args: argparse.Namespace, e: BaseException) -> SynthFailure:
    """Any error of a run as a :class:`SynthFailure`."""
    if isinstance(e, SynthFailure):
        return e
    if isinstance(e, UsageError):
        return SynthFailure(str(e))
    if isinstance(e, DmgRpcError):
        message, exit_code = refusal(args.server, e)
        return SynthFailure(message, exit_code, e.code.name, e.field)
    if isinstance(e, RequestError):
        return SynthFailure(f"error: {e}", 2, "NOT_FOUND" if e.not_found else
                            "INVALID_ARGUMENT", e.field)
    if isinstance(e, MotionFormatError):
        return SynthFailure(f"error: {e}", 2, "INVALID_ARGUMENT", "--keys-from")
    if isinstance(e, (KeyError, ValueError)):
        return SynthFailure(f"error: {e}")
    if isinstance(e, KeyboardInterrupt):
        return SynthFailure("interrupted; nothing written", 130, "CANCELLED")
    return SynthFailure(f"error: {e}", 1, "UNKNOWN")


def _cmd_synth(args: argparse.Namespace) -> int:
    out = Path(args.output)
    jsonl = args.progress == "jsonl"
    t0 = time.perf_counter()
    try:
        if args.server and args.index:
            raise SynthFailure("give --index INDEX or --server HOST:PORT, not both "
                               "(the server has its own database)", field="--index")
        if not args.server and not args.index:
            raise SynthFailure("give --index INDEX (or --server HOST:PORT)", field="--index")
        result = _run_remote(args, out) if args.server else _run_local(args, out, t0)
    except (SynthFailure, UsageError, DmgRpcError, RequestError, MotionFormatError, KeyError,
            ValueError, OSError, KeyboardInterrupt) as e:
        f = _failure(args, e)
        print(f"dmg synth: {f.message}", file=sys.stderr)
        if jsonl:
            emit_json(result_line("interrupted" if f.exit_code == 130 else "error", f.code,
                                  f.field, f.message, exit_code=f.exit_code))
        return f.exit_code
    diags, req = result.diagnostics, result.request
    if args.diagnostics:
        with atomic_write(args.diagnostics, "w") as fh:
            json.dump(
                {"pairs": [d.as_dict() for d in diags], "frames": result.frames,
                 "fps": result.fps},
                fh,
                indent=2,
                default=float,
            )
    connected = sum(d.connected for d in diags)
    if not jsonl:
        ms = np.median([d.ms for d in diags]) if diags else float("nan")
        print(
            f"wrote {out}: {result.frames} frames at {result.fps:g} fps, "
            f"{connected}/{len(diags)} pairs connected, median {ms:.0f} ms/pair, "
            f"{time.perf_counter() - t0:.2f} s total ({result.where})"
        )
    if args.preview and result.motion is not None:
        t_first = req.keyframes[0].time_s
        key_frames = [int(round((k.time_s - t_first) * result.fps)) for k in req.keyframes]
        render_preview(result.motion, args.preview, keyframes=key_frames)
        print(f"wrote {args.preview}", file=sys.stderr if jsonl else sys.stdout)
    return 0


def add_synth_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``dmg synth`` (local and remote alike)."""
    defaults = SynthesisOptions()
    p.add_argument("--index", metavar="INDEX", help="index file from 'dmg index build'")
    p.add_argument("--server", metavar="HOST:PORT",
                   help="synthesize on a dmg-server instead (not with --index: the server "
                   "has its own database); dns:///NAME:PORT or A:P,B:P for several replicas")
    add_connection_flags(p)
    src = p.add_mutually_exclusive_group()
    src.add_argument("--keys", metavar="KEYS.json", help="keyframes file")
    src.add_argument(
        "--keys-from", metavar="CLIP",
        help="take keys from this motion file (or a clip of the database, by name)",
    )
    p.add_argument("--every", type=float, metavar="SECONDS", help="key spacing for --keys-from")
    p.add_argument(
        "--keys-up", choices=("Y", "Z"), default=None,
        help="up axis of a --keys-from BVH file (BVH does not say; default Y). The output "
        "file is written in the keys file's up axis and units",
    )
    p.add_argument(
        "-o", "--output", required=True, metavar="OUT", help="output motion (.bvh, .usda, .usdc)"
    )
    p.add_argument("--diagnostics", metavar="FILE.json", help="write per-pair diagnostics")
    p.add_argument(
        "--fps", type=float, metavar="FPS",
        help="output frame rate, 1-1000 (default: the rate of the --keys-from motion file, "
        "else the database's); resampled with the keys exact",
    )
    p.add_argument(
        "--joint-map", metavar="MAP.json",
        help='roles of the keys\' rig, {"roles": {"hand_l": "MyHand", ...}}, overriding the '
        "automatic map (by names, else topology); see the README, 'Any rig'",
    )
    p.add_argument("--preview", metavar="OUT.gif", help="render a stick-figure preview")
    # Default None = "not given": a keys file's options are overridden only by flags passed.
    p.add_argument("--k", type=int, help=f"neighbours per expanded node (default {defaults.k})")
    p.add_argument(
        "--b", type=int, help=f"nodes expanded per tree and iteration (default {defaults.b})"
    )
    p.add_argument(
        "--iterations", type=int,
        help=f"search iteration cap per second of gap (default {defaults.max_iterations}; "
        "--budget-ms usually ends an unconnected search first)",
    )
    p.add_argument(
        "--budget-ms", type=float, metavar="MS",
        help="wall-clock search budget per pair, milliseconds (default: sized to the gap, "
        "400 ms + 200 ms per second)",
    )
    p.add_argument(
        "--seed", type=int, help=f"seed (same seed, same frames; default {defaults.seed})"
    )
    p.add_argument(
        "--label",
        action="append",
        metavar="KEY=VALUE[,VALUE]",
        help="restrict the search, e.g. --label content=walk,run (repeatable; values merge)",
    )
    p.add_argument(
        "--progress",
        choices=["text", "jsonl"],
        default="text",
        help="jsonl: one JSON object per line, locally and with --server alike: header, one "
        "per pair, summary; a failed or interrupted run ends with a result line instead "
        "(schema in the README)",
    )


def register_cli(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "synth",
        help="synthesize motion through keyframes",
        description="In-between keyframes with Dynamic Motion Graphs. Keys from a JSON file "
        "(format in the README and dmg/synthesis/keys.py) or every SECONDS of a clip.",
    )
    add_synth_arguments(p)
    p.set_defaults(func=_cmd_synth)
