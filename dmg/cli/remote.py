"""``dmg synth --server HOST:PORT ...``: synthesize on a remote ``dmg-server``.

:func:`run_remote_synth` is called by the main CLI (``dmg/cli/synth.py``) with its argparse
namespace; :func:`add_remote_arguments` adds the same options to any parser, and
``python -m dmg.cli.remote`` runs it standalone. It behaves like local ``dmg synth``:

- keys from a keys JSON file (``--keys``, format and options of :mod:`dmg.synthesis.keys`;
  command-line
  ``--k/--b/--iterations/--seed/--label`` override the file's options), or every ``--every``
  seconds of ``--keys-from``: a motion file (explicit poses, sent with that file's skeleton)
  or the name of a clip of the served database (frame references). A key clip that is in the
  database is excluded from the search, as locally;
- output by extension: ``.bvh`` is assembled here from the streamed frames; ``.usda``/``.usdc``
  is written by the server (``ExportUsd``), unless ``--preview`` needs the frames here;
- a line per resolved pair on stdout; ``--progress jsonl`` writes instead one JSON object per
  streamed message to stdout: ``{"type": "header"|"pair"|"summary", ..., "received_at": unix
  seconds}`` (pairs carry ``pair_index``, ``frames``, ``connected``, ``diagnostics``).

Exit codes: 0 done (also when some pairs were not connected: they are reported), 2 bad input
or the server refused the request, 1 anything else (server unreachable, I/O).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from pathlib import Path
from typing import Any

import grpc

from dmg_clients.client import (
    DatabaseInfo,
    DmgClient,
    DmgRpcError,
    ExportProgress,
    PairEvent,
    StreamEvent,
    StreamHeader,
    StreamSummary,
)

log = logging.getLogger(__name__)

_REFUSED = {
    grpc.StatusCode.INVALID_ARGUMENT, grpc.StatusCode.NOT_FOUND,
    grpc.StatusCode.FAILED_PRECONDITION, grpc.StatusCode.OUT_OF_RANGE,
}


# --------------------------------------------------------------------------------------------
# Keyframes


def parse_labels(items: list[str] | None) -> dict[str, list[str]]:
    """``["content=walk", "style=happy,sad"]`` -> ``{"content": ["walk"], "style": [...]}``;
    a key given twice accumulates values."""
    out: dict[str, list[str]] = {}
    for item in items or []:
        key, sep, values = item.partition("=")
        if not sep or not key.strip() or not values.strip():
            raise ValueError(f"--label expects key=value[,value...], got {item!r}")
        for v in values.split(","):
            if v.strip() and v.strip() not in out.setdefault(key.strip(), []):
                out[key.strip()].append(v.strip())
    return out


def keys_every(
    source: str, every_s: float, info: DatabaseInfo
) -> tuple[list[Any], Any, Any, str | None]:
    """Keys every ``every_s`` seconds of ``source``: ``(keys, skeleton, units, clip name)``.

    A clip of the served database gives frame references (``skeleton`` None); a motion file
    gives explicit poses (:func:`dmg.synthesis.keys.keyframes_from_clip`) on the file's skeleton."""
    from dmg.synthesis import Keyframe

    if not (math.isfinite(every_s) and every_s > 0):
        raise ValueError(f"--every must be a positive number of seconds, got {every_s}")
    names = {c.name: c for c in info.clips}
    if source in names and not Path(source).is_file():
        n, fps = names[source].frame_count, info.fps
        step = max(1, int(round(every_s * fps)))
        frames = list(range(0, n, step))
        return [Keyframe(time_s=f / fps, clip=source, frame=f) for f in frames], None, None, source
    from dmg.io import load_motion
    from dmg.synthesis.keys import keyframes_from_clip

    motion = load_motion(source)
    keys, _ = keyframes_from_clip(motion, every_s)
    return keys, motion.skeleton, motion.units, motion.name


def options_from_args(args: argparse.Namespace, base: Any = None) -> Any:
    """``base`` options (e.g. a keys file's) with the command line's overrides."""
    from dataclasses import replace

    from dmg.synthesis import SynthesisOptions

    over: dict[str, Any] = {}
    for name, attr in (("k", "k"), ("b", "b"), ("max_iterations", "iterations"), ("seed", "seed")):
        v = getattr(args, attr, None)
        if v is not None:
            over[name] = int(v)
    labels = parse_labels(getattr(args, "label", None))
    if labels:
        over["labels"] = labels
    return replace(base if base is not None else SynthesisOptions(), **over)


# --------------------------------------------------------------------------------------------
# Progress


class _Progress:
    def __init__(self, mode: str | None) -> None:
        self.jsonl = (mode or "").lower() == "jsonl"
        self.pair_count: int | None = None
        self.diagnostics: list[dict[str, Any]] = []

    def _emit(self, obj: dict[str, Any]) -> None:
        sys.stdout.write(json.dumps(obj, default=float) + "\n")
        sys.stdout.flush()

    def event(self, ev: StreamEvent | ExportProgress) -> None:
        if isinstance(ev, StreamHeader):
            self.pair_count = ev.pair_count
            if self.jsonl:
                self._emit({"type": "header", "pair_count": ev.pair_count, "fps": ev.fps,
                            "joints": ev.skeleton.num_joints, "received_at": ev.received_at})
        elif isinstance(ev, PairEvent | ExportProgress):
            frames = ev.num_frames if isinstance(ev, PairEvent) else ev.frame_count
            self.diagnostics.append(dict(ev.diagnostics))
            if self.jsonl:
                obj = {"type": "pair", "pair_index": ev.pair_index, "frames": frames,
                       "connected": ev.connected, "compute_time_s": ev.compute_time_s,
                       "diagnostics": ev.diagnostics, "received_at": ev.received_at}
                if isinstance(ev, PairEvent):
                    obj["start_frame"] = ev.start_frame
                self._emit(obj)
                return
            total: object = self.pair_count or getattr(ev, "pair_count", "?")
            d = ev.diagnostics
            mark = "ok " if ev.connected else "BEST-EFFORT"
            extra = ""
            if {"time_warp", "iterations", "out_tree_nodes", "in_tree_nodes"} <= set(d):
                extra = (f" warp {float(d['time_warp']):.3f} iter {int(d['iterations']):2d} "
                         f"nodes {d['out_tree_nodes']}+{d['in_tree_nodes']}")
            if "foot_skate_cm_s" in d:
                extra += f" skate {float(d['foot_skate_cm_s']):.1f} cm/s"
            print(f"pair {ev.pair_index + 1}/{total} {mark} frames {frames:4d}{extra}  "
                  f"{ev.compute_time_s * 1e3:.0f} ms", flush=True)
        elif isinstance(ev, StreamSummary) and self.jsonl:
            self._emit({"type": "summary", "pair_count": ev.pair_count,
                        "connected_pair_count": ev.connected_pair_count,
                        "unconnected_pair_indices": ev.unconnected_pair_indices,
                        "frame_count": ev.frame_count, "compute_time_s": ev.compute_time_s,
                        "queue_time_s": ev.queue_time_s, "received_at": ev.received_at})


# --------------------------------------------------------------------------------------------
# Command


def _fail(message: str, code: int = 2) -> int:
    print(f"dmg synth: {message}", file=sys.stderr)
    return code


def run_remote_synth(args: argparse.Namespace) -> int:
    """Run ``dmg synth --server ...`` (see the module docstring for fields and exit codes)."""
    from dmg.synthesis import RequestError

    out = Path(args.output)
    suffix = out.suffix.lower()
    if suffix not in (".bvh", ".usda", ".usdc", ".usd"):
        return _fail(f"output must be .bvh, .usda or .usdc, got {out.name!r}")
    progress = _Progress(getattr(args, "progress", None))
    preview = getattr(args, "preview", None)
    t0 = time.perf_counter()
    try:
        with DmgClient(args.server) as client:
            info = client.describe()
            skeleton = units = clip = None
            if getattr(args, "keys", None):
                from dmg.synthesis.keys import load_keys

                keyframes, base = load_keys(args.keys)
            elif getattr(args, "keys_from", None):
                if getattr(args, "every", None) is None:
                    return _fail("--keys-from needs --every SECONDS")
                keyframes, skeleton, units, clip = keys_every(args.keys_from, args.every, info)
                base = None
            else:
                return _fail("give --keys KEYS.json or --keys-from CLIP --every SECONDS")
            options = options_from_args(args, base)
            if clip is not None and clip in {c.name for c in info.clips}:
                options.exclude_clips = [*options.exclude_clips, clip]
                print(f"excluding {clip} (the key clip) from the search", file=sys.stderr)
            motion = None
            if suffix == ".bvh" or preview:
                result = client.synthesize_motion(
                    keyframes, options, on_event=progress.event, skeleton=skeleton
                )
                motion = result.motion
                motion.name = out.stem
                if units is not None:
                    motion.units = units
                from dmg.io import save_motion

                save_motion(out, motion)
                frames, unconnected = motion.num_frames, result.unconnected
            else:
                from dmg.io.atomic import atomic_write

                fmt = "usda" if suffix == ".usda" else "usdc"
                pairs: list[ExportProgress] = []

                def on_progress(p: ExportProgress) -> None:
                    pairs.append(p)
                    progress.event(p)

                data = client.export_usd(
                    keyframes, options, fmt=fmt, on_progress=on_progress, skeleton=skeleton
                )
                with atomic_write(out, "wb") as f:
                    f.write(data)
                frames = sum(p.frame_count for p in pairs)
                unconnected = [p.pair_index for p in pairs if not p.connected]
    except DmgRpcError as e:
        where = f" ({e.field})" if e.field else ""
        if e.code in _REFUSED:
            return _fail(f"server refused the request{where}: {e.details}")
        return _fail(f"{args.server}: {e.code.name}: {e.details}", 1)
    except (RequestError, ValueError, KeyError) as e:
        return _fail(f"error: {e}")
    except OSError as e:
        return _fail(f"error: {e}", 1)
    if getattr(args, "diagnostics", None):
        from dmg.io.atomic import atomic_write

        with atomic_write(args.diagnostics, "w") as f:
            json.dump({"pairs": progress.diagnostics, "frames": frames, "fps": info.fps}, f,
                      indent=2, default=float)
    if preview and motion is not None:
        from dmg.evaluation.preview import render_preview

        key_frames = [int(round((k.time_s - keyframes[0].time_s) * info.fps)) for k in keyframes]
        render_preview(motion, preview, keyframes=key_frames)
    if not progress.jsonl:
        note = f"; pairs not connected: {unconnected}" if unconnected else ""
        print(f"wrote {out}: {frames} frames at {info.fps:g} fps{note}, "
              f"{time.perf_counter() - t0:.2f} s total (server {args.server})")
    return 0


def add_remote_arguments(p: argparse.ArgumentParser) -> None:
    """The options :func:`run_remote_synth` reads."""
    p.add_argument("--server", required=True, help="HOST:PORT of a dmg-server")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--keys", help="keys JSON file")
    src.add_argument("--keys-from", dest="keys_from",
                     help="clip of the database (or a motion file) to take keyframes from")
    p.add_argument("--every", type=float, default=None, help="seconds between --keys-from keys")
    p.add_argument("-o", "--output", required=True, help="OUT.bvh, OUT.usda or OUT.usdc")
    p.add_argument("--progress", choices=("text", "jsonl"), default="text")
    p.add_argument("--k", type=int, default=None, help="neighbours per leaf (server default 16)")
    p.add_argument("--b", type=int, default=None, help="leaves per iteration (default 4)")
    p.add_argument("--iterations", type=int, default=None, help="iteration budget (default 12)")
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--label", action="append", default=[], help="key=value[,value] filter")
    p.add_argument("--diagnostics", help="write per-pair diagnostics (JSON)")
    p.add_argument("--preview", help="render a stick-figure preview (GIF/PNG)")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="dmg-remote-synth", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_remote_arguments(p)
    return run_remote_synth(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
