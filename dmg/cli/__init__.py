"""The ``dmg`` command line: index, datasets, keys, synth, status, eval, preview, convert."""

from __future__ import annotations

import argparse
import importlib
import json
import logging
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, TextIO

from dmg import __version__
from dmg.cli.catalog import add_clips_parser
from dmg.index import Database, DatabaseError
from dmg.io.errors import MotionFormatError

log = logging.getLogger(__name__)


def _fmt_duration(seconds: float) -> str:
    h, rem = divmod(int(round(seconds)), 3600)
    m, s = divmod(rem, 60)
    return f"{h}h{m:02d}m{s:02d}s" if h else f"{m}m{s:02d}s"


def _print_summary(info: dict[str, Any], out: TextIO = sys.stdout) -> None:
    labels = info.get("labels", {})
    print(f"clips:             {info['clips']}", file=out)
    print(f"frames:            {info['frames']}", file=out)
    print(f"fps:               {info['fps']:g}", file=out)
    print(
        f"duration:          {_fmt_duration(info['duration_s'])} ({info['duration_s']:.1f} s)",
        file=out,
    )
    print(f"joints:            {info['joints']}", file=out)
    print(f"skeleton variants: {info['skeleton_variants']}", file=out)
    for r in info.get("rigs", []):
        print(f"rig:               {r['name']}: {r['joints']} joints, {r['clips']} clip(s), "
              f"from {r['source']}", file=out)
    for key, values in labels.items():
        if key == "folder" and len(values) > 8:
            print(f"labels[{key}]:  {len(values)} folders", file=out)
        else:
            print(f"labels[{key}]:  {', '.join(values)}", file=out)
    if info.get("build_time_s") is not None:
        print(f"build time:        {info['build_time_s']:.2f} s", file=out)


def _cmd_index_build(args: argparse.Namespace) -> int:
    t0 = time.perf_counter()
    try:
        db = Database.build_file(args.output, args.paths, progress=not args.quiet,
                                 workers=args.workers)
    except (DatabaseError, MotionFormatError) as e:
        print(f"dmg index build: error: {e}", file=sys.stderr)
        return 2
    info = db.summary()
    info["build_time_s"] = time.perf_counter() - t0
    if db.skipped:
        print(f"skipped {len(db.skipped)} file(s):", file=sys.stderr)
        for s in db.skipped:
            print(f"  {s.problem}", file=sys.stderr)
    print(f"wrote {args.output}")
    _print_summary(info)
    return 0


def _cmd_index_add(args: argparse.Namespace) -> int:
    t0 = time.perf_counter()
    try:
        before = Database.load(args.index)
        n_clips, n_frames = before.num_clips, before.num_frames
        del before
        db = Database.add(args.index, args.paths, progress=not args.quiet, workers=args.workers)
    except (DatabaseError, MotionFormatError) as e:
        print(f"dmg index add: error: {e}", file=sys.stderr)
        return 2
    if db.skipped:
        print(f"skipped {len(db.skipped)} file(s):", file=sys.stderr)
        for s in db.skipped:
            print(f"  {s.problem}", file=sys.stderr)
    print(f"added {db.num_clips - n_clips} clips ({db.num_frames - n_frames} frames) to "
          f"{args.index} in {time.perf_counter() - t0:.2f} s")
    _print_summary(db.summary())
    return 0


def _cmd_index_info(args: argparse.Namespace) -> int:
    try:
        db = Database.load(args.index)
    except DatabaseError as e:
        print(f"dmg index info: error: {e}", file=sys.stderr)
        return 2
    info = db.summary()
    info["index"] = str(Path(args.index).resolve())
    info["index_bytes"] = Path(args.index).stat().st_size
    if args.json:
        json.dump(info, sys.stdout, indent=2)
        print()
    else:
        print(f"index:             {info['index']} ({info['index_bytes'] / 2**20:.1f} MiB)")
        _print_summary(info)
    return 0


# Sub-command groups that live in their own modules: (module, function adding the parsers).
_PLUGINS = (
    ("dmg.cli.datasets", "register_cli"),
    ("dmg.cli.synth", "register_cli"),
    ("dmg.cli.media", "register_cli"),
    ("dmg.cli.evaluate", "register_cli"),
    ("dmg.cli.keys", "register_cli"),
    ("dmg.cli.catalog", "register_cli"),
)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="dmg",
        description="Dynamic Motion Graphs in-betweening: index mocap, synthesize, evaluate.",
    )
    p.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    p.add_argument("--version", action="version", version=f"dmg {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    idx = sub.add_parser("index", help="build or inspect a motion database index")
    isub = idx.add_subparsers(dest="index_command", required=True, metavar="ACTION")
    b = isub.add_parser(
        "build", help="index BVH and ASF/AMC files and folders",
        description="Index BVH and ASF/AMC files and folders (searched recursively). A file "
                    "that cannot be indexed (malformed, out-of-range numbers, joints that map "
                    "to no roles) is skipped with a line naming it and its problem; the build "
                    "fails only when no file is usable.")
    b.add_argument("paths", nargs="+", metavar="PATH", help="files or folders (recursive)")
    b.add_argument("-o", "--output", required=True, metavar="INDEX", help="index file to write")
    b.add_argument("--workers", type=int, default=None, help="parser processes (default: cores)")
    b.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    b.set_defaults(func=_cmd_index_build)
    a = isub.add_parser(
        "add", help="add motion files to an existing index",
        description="Add BVH and ASF/AMC files and folders to an index file, rewritten "
                    "atomically. Only the new files are parsed; the old clips are copied from "
                    "the index. A clip name already in the index is an error.")
    a.add_argument("index", metavar="INDEX", help="index file to extend")
    a.add_argument("paths", nargs="+", metavar="PATH", help="files or folders (recursive)")
    a.add_argument("--workers", type=int, default=None, help="parser processes (default: cores)")
    a.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    a.set_defaults(func=_cmd_index_add)
    i = isub.add_parser("info", help="describe an index")
    i.add_argument("index", metavar="INDEX")
    i.add_argument("--json", action="store_true", help="machine-readable output")
    i.set_defaults(func=_cmd_index_info)
    add_clips_parser(isub)

    for module, fn in _PLUGINS:
        try:
            mod = importlib.import_module(module)
        except ModuleNotFoundError as e:
            if e.name != module:
                raise
            continue
        getattr(mod, fn)(sub)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(levelname)s %(name)s: %(message)s",
    )
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `dmg index clips ... | head`: the reader is gone, not an error
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 0


if __name__ == "__main__":
    sys.exit(main())
