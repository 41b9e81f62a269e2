"""``dmg synth``: in-between keyframes locally (or on a server with ``--server``)."""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np


def _labels(pairs: list[str] | None) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for p in pairs or []:
        if "=" not in p:
            raise SystemExit(f"dmg synth: --label wants KEY=VALUE, got {p!r}")
        k, v = p.split("=", 1)
        out.setdefault(k, []).append(v)
    return out


def _cmd_synth(args: argparse.Namespace) -> int:
    if args.server:
        try:
            from dmg.cli.remote import run_remote_synth
        except ImportError as e:
            print(f"dmg synth: the gRPC client is not installed ({e})", file=sys.stderr)
            return 2
        return int(run_remote_synth(args))
    if not args.index:
        print("dmg synth: give --index INDEX (or --server HOST:PORT)", file=sys.stderr)
        return 2
    from dmg.index import Database, DatabaseError
    from dmg.io import MotionFormatError, load_motion, save_motion
    from dmg.synthesis import RequestError, SynthesisOptions, concatenate, synthesize
    from dmg.synthesis.keys import keyframes_from_clip, load_keys

    t0 = time.perf_counter()
    try:
        db = Database.load(args.index)
    except DatabaseError as e:
        print(f"dmg synth: {e}", file=sys.stderr)
        return 2
    skeleton = None
    units = None
    try:
        if args.keys:
            keys, options = load_keys(args.keys)
        elif args.keys_from:
            if args.every is None:
                print("dmg synth: --keys-from needs --every SECONDS", file=sys.stderr)
                return 2
            clip = load_motion(args.keys_from)
            keys, _ = keyframes_from_clip(clip, args.every)
            skeleton, units = clip.skeleton, clip.units
            options = SynthesisOptions()
            if clip.name in db.clip_names:
                options.exclude_clips = [clip.name]
                print(f"excluding {clip.name} (the key clip) from the search", file=sys.stderr)
        else:
            print(
                "dmg synth: give --keys KEYS.json or --keys-from CLIP --every SECONDS",
                file=sys.stderr,
            )
            return 2
        over: dict[str, Any] = {}
        if args.k is not None:
            over["k"] = args.k
        if args.b is not None:
            over["b"] = args.b
        if args.iterations is not None:
            over["max_iterations"] = args.iterations
        if args.seed is not None:
            over["seed"] = args.seed
        if args.label:
            over["labels"] = _labels(args.label)
        options = replace(options, **over)
        db.prepare(options.labels or None)
        t_ready = time.perf_counter()
        segments = []
        diags = []
        stop = threading.Event()
        for seg in synthesize(db, keys, options, stop_event=stop, skeleton=skeleton):
            d = seg.diagnostics
            segments.append(seg)
            diags.append(d)
            mark = "ok " if seg.connected else "BEST-EFFORT"
            print(
                f"pair {seg.pair_index + 1}/{len(keys) - 1} {mark} frames {d['frames']:4d} "
                f"warp {d['time_warp']:.3f} iter {d['iterations']:2d} "
                f"nodes {d['out_tree_nodes']}+{d['in_tree_nodes']} "
                f"skate {d['foot_skate_cm_s']:.1f} cm/s  {d['ms']:.0f} ms",
                flush=True,
            )
    except (RequestError, MotionFormatError, KeyError) as e:
        print(f"dmg synth: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted; nothing written", file=sys.stderr)
        return 130
    motion = concatenate(segments, name=Path(args.output).stem)
    if units is not None:
        motion.units = units
    try:
        save_motion(args.output, motion)
    except (ValueError, OSError) as e:
        print(f"dmg synth: cannot write {args.output}: {e}", file=sys.stderr)
        return 2
    total = time.perf_counter() - t0
    ms = np.array([d["ms"] for d in diags])
    print(
        f"wrote {args.output}: {motion.num_frames} frames at {motion.fps:g} fps, "
        f"{sum(s.connected for s in segments)}/{len(segments)} pairs connected, "
        f"median {np.median(ms):.0f} ms/pair, {total:.2f} s total "
        f"({t_ready - t0:.2f} s loading)"
    )
    if args.diagnostics:
        from dmg.io.atomic import atomic_write

        with atomic_write(args.diagnostics, "w") as f:
            json.dump(
                {"pairs": diags, "frames": motion.num_frames, "fps": motion.fps},
                f,
                indent=2,
                default=float,
            )
    if args.preview:
        from dmg.evaluation.preview import render_preview

        key_frames = [int(round((k.time_s - keys[0].time_s) * db.fps)) for k in keys]
        render_preview(motion, args.preview, keyframes=key_frames)
        print(f"wrote {args.preview}")
    return 0


def register_cli(sub: Any) -> None:
    p = sub.add_parser(
        "synth",
        help="synthesize motion through keyframes",
        description="In-between keyframes with Dynamic Motion Graphs. Keys from a JSON file "
        "(format in the README and dmg/keys.py) or every SECONDS of a clip.",
    )
    p.add_argument("--index", metavar="INDEX", help="index file from 'dmg index build'")
    p.add_argument("--server", metavar="HOST:PORT", help="synthesize on a dmg-server instead")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--keys", metavar="KEYS.json", help="keyframes file")
    src.add_argument("--keys-from", metavar="CLIP", help="take keys from this motion file")
    p.add_argument("--every", type=float, metavar="SECONDS", help="key spacing for --keys-from")
    p.add_argument(
        "-o", "--output", required=True, metavar="OUT", help="output motion (.bvh, .usda, .usdc)"
    )
    p.add_argument("--diagnostics", metavar="FILE.json", help="write per-pair diagnostics")
    p.add_argument("--preview", metavar="OUT.gif", help="render a stick-figure preview")
    p.add_argument("--k", type=int, help="neighbours per expanded node (default 16)")
    p.add_argument("--b", type=int, help="nodes expanded per tree and iteration (default 4)")
    p.add_argument("--iterations", type=int, help="search iterations per pair (default 12)")
    p.add_argument("--seed", type=int, help="seed (same seed, same frames)")
    p.add_argument(
        "--label",
        action="append",
        metavar="KEY=VALUE",
        help="restrict the search, e.g. --label content=walk (repeatable)",
    )
    p.add_argument(
        "--progress",
        choices=["text", "jsonl"],
        default="text",
        help="with --server: jsonl writes one JSON object per streamed message",
    )
    p.set_defaults(func=_cmd_synth)
