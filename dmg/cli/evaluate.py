"""``dmg eval``: the evaluation protocol on a folder of held-out clips (see
:mod:`dmg.evaluation.protocol`)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from dmg.cli.synth import parse_labels
from dmg.evaluation import protocol as ev
from dmg.evaluation import scenes
from dmg.index import Database, DatabaseError
from dmg.io.atomic import atomic_write
from dmg.synthesis import RequestError, SynthesisOptions


def _labels(flag: str, items: list[str] | None) -> dict[str, list[str]]:
    try:
        return parse_labels(items, flag)
    except RequestError as e:
        raise SystemExit(f"dmg eval: {e}") from None


def _jsonable(x: Any) -> Any:
    if isinstance(x, float) and x != x:
        return None  # NaN is not JSON
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    return x


def _cmd_scenes(args: argparse.Namespace, db: Database) -> int:
    """``dmg eval --scenes N``: random scenes on the index (:mod:`dmg.evaluation.scenes`)."""
    if args.scenes < 1:
        print("dmg eval: error: --scenes must be at least 1", file=sys.stderr)
        return 2
    opts = SynthesisOptions(seed=args.seed, budget_ms=args.budget_ms)
    try:
        report = scenes.evaluate_scenes(db, args.scenes, args.seed, opts, args.scenes_out,
                                        plot_path=args.plot)
    except (RequestError, ValueError) as e:
        print(f"dmg eval: error: {e}", file=sys.stderr)
        return 2
    report["index"] = str(Path(args.index).resolve())
    if args.json:
        with atomic_write(args.json) as f:
            json.dump(_jsonable(report), f, indent=1)
            f.write("\n")
    return 0


def _cmd_eval(args: argparse.Namespace) -> int:
    try:
        db = Database.load(args.index)
    except (DatabaseError, OSError) as e:
        print(f"dmg eval: error: {e}", file=sys.stderr)
        return 2
    if args.scenes is not None:
        return _cmd_scenes(args, db)
    if args.holdout is None:
        print("dmg eval: error: give --holdout DIR (or --scenes N)", file=sys.stderr)
        return 2
    try:
        files = ev.holdout_files(args.holdout)
    except FileNotFoundError as e:
        print(f"dmg eval: error: {e}", file=sys.stderr)
        return 2
    if not files:
        print(f"dmg eval: error: no motion files in {args.holdout}", file=sys.stderr)
        return 2
    gaps = args.gap or [2.0]
    if any(g * db.fps < 1 for g in gaps):
        print("dmg eval: error: every --gap must be at least one frame", file=sys.stderr)
        return 2
    opts = SynthesisOptions(labels=_labels("--search-label", args.search_label), seed=args.seed,
                            budget_ms=args.budget_ms)
    if args.k is not None:
        opts.k = args.k
    if args.b is not None:
        opts.b = args.b
    if args.iterations is not None:
        opts.max_iterations = args.iterations
    if args.previews_count < 0:
        print("dmg eval: error: --previews-count must be >= 0", file=sys.stderr)
        return 2
    db.prepare(opts.labels or None)
    results: list[ev.ClipResult] = []
    try:
        report = ev.evaluate(db, files, gaps, opts, select=_labels("--labels", args.labels),
                             limit=args.limit, progress=not args.quiet,
                             previews=args.previews_count if args.previews else 0,
                             on_result=results.append)
    except RequestError as e:
        print(f"dmg eval: error: {e}", file=sys.stderr)
        return 2
    report["index"] = str(Path(args.index).resolve())
    report["holdout"] = str(Path(args.holdout).resolve())
    print(ev.format_table(report["table"]))
    if report["table"]:
        print("\ncolumns (means over clips; see dmg eval --help):")
        print(ev.columns_help())
    print()
    print(_counts(report))
    n_ex = len(report["excluded_from_index"])
    if n_ex:
        shown = ", ".join(report["excluded_from_index"][:3])
        print(f"note: {n_ex} held-out clip(s) are also in the index; excluded from the search "
              f"with exclude_clips ({shown}{', ...' if n_ex > 3 else ''})")
    for err in report["errors"]:
        print(f"error: {err['clip']} at {err['gap_s']:g} s: {err['error']}", file=sys.stderr)
    for line in skip_lines(report["skipped"], args.show_skipped):
        print(line, file=sys.stderr)
    if args.previews:
        report["previews"] = []
        for r in ev.choose_previews(results, args.previews_count):
            try:
                path = ev.preview_clip(r, ev.preview_path(args.previews, r, args.previews_format))
            except (ValueError, OSError) as e:
                print(f"dmg eval: error: preview of {r.clip}: {e}", file=sys.stderr)
                continue
            report["previews"].append(str(path))
            print(f"wrote preview {path}")
        for r in results:
            r.motions = None
    if args.json:
        with atomic_write(args.json) as f:
            json.dump(_jsonable(report), f, indent=1)
            f.write("\n")
    if args.plot:
        ev.plot(report["table"], args.plot)
    return 0 if report["clips_evaluated"] else 1


def _counts(report: dict[str, Any]) -> str:
    """Clips and clip x gap runs, counted apart."""
    gaps = ", ".join(f"{g:g}" for g in report["gaps_s"])
    text = (f"{report['clips_evaluated']} clip(s) evaluated of {report['clips_selected']} "
            f"selected; {report['runs_evaluated']} clip x gap run(s) at gap(s) {gaps} s")
    if report["runs_skipped"]:
        text += f", {report['runs_skipped']} run(s) skipped"
    if report["runs_crashed"]:
        text += f", {report['runs_crashed']} crashed in synthesis (not in the table)"
    if report["clips_unreadable"]:
        text += f"; {report['clips_unreadable']} clip(s) unreadable"
    return text + f"; {report['wall_s']:.1f} s"


def skip_lines(skipped: list[dict[str, Any]], limit: int) -> list[str]:
    """One line per skipped run or file, ``skipped: CLIP at G s: REASON`` (the clip named
    once), at most ``limit`` (0: all), then ``... and N more``."""
    lines = []
    for s in skipped:
        at = f" at {float(s['gap_s']):g} s" if "gap_s" in s else ""
        lines.append(f"skipped: {s['clip']}{at}: {s['reason']}")
    if limit and len(lines) > limit:
        more = len(lines) - limit
        lines = [*lines[:limit], f"... and {more} more skipped (all listed under 'skipped' in "
                 f"--json, or use --show-skipped 0)"]
    return lines


def register_cli(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "eval", help="evaluate in-betweening on held-out clips against baselines",
        description="Keys every --gap seconds of each held-out clip, synthesis through them, "
        "and L2P/L2Q/NPSS/foot skate/key error/smoothness/success/latency against ground "
        "truth, beside interpolation and zero-velocity baselines, split by content label.",
        epilog="Table columns (means over the clips of a row):\n" + ev.columns_help(),
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--index", required=True, metavar="INDEX", help="index from 'dmg index build'")
    p.add_argument("--holdout", metavar="DIR", help="folder of held-out clips")
    p.add_argument("--scenes", type=int, metavar="N",
                   help="instead of held-out clips: N random scenes of 4 keys (walk/run frames "
                   "of the index placed 2-10 s apart at walking or running spacing, turns up "
                   "to 60 degrees) from --seed; a table by gap, a plot (--plot, default "
                   "SCENES_OUT/scenes.png) and a keys file per failing scene")
    p.add_argument("--scenes-out", default="scenes", metavar="DIR",
                   help="folder for the scenes' plot and keys files (default ./scenes)")
    p.add_argument("--budget-ms", type=float, metavar="MS",
                   help="wall-clock search budget per pair (default: sized to the gap)")
    p.add_argument("--gap", type=float, action="append", metavar="SECONDS",
                   help="key spacing in seconds (repeatable; default 2.0)")
    p.add_argument("--json", metavar="OUT.json", help="write the full report")
    p.add_argument("--plot", metavar="OUT.png", help="plot the metrics against the gap")
    p.add_argument("--previews", metavar="DIR",
                   help="draw stick figures of ground truth, dmg and interpolation for a few "
                   "clips into DIR (CLIP_gapGs.png or .gif, one per gap)")
    p.add_argument("--previews-count", type=int, default=3, metavar="N",
                   help="clips to draw, each at every gap: spread over kinds of motion "
                   "(walk, run, wave, raise, ...), preferring clips long enough for every gap "
                   "(default 3)")
    p.add_argument("--show-skipped", type=int, default=10, metavar="N",
                   help="print at most N skipped runs, then 'and N more' (0: all; default 10)")
    p.add_argument("--previews-format", choices=("png", "gif"), default="png",
                   help="png: one row per method; gif: one column per method (default png)")
    p.add_argument("--limit", type=int, metavar="N", help="evaluate at most N clips")
    p.add_argument("--labels", action="append", metavar="KEY=VALUE[,VALUE]",
                   help="evaluate only held-out clips with these labels, e.g. content=walk,run "
                        "(repeatable; values of one key are alternatives)")
    p.add_argument("--search-label", action="append", metavar="KEY=VALUE[,VALUE]",
                   help="restrict the search to index clips with these labels (as --labels)")
    p.add_argument("--k", type=int, help="neighbours per expanded node")
    p.add_argument("--b", type=int, help="nodes expanded per tree and iteration")
    p.add_argument("--iterations", type=int, help="search iteration cap per second of gap")
    p.add_argument("--seed", type=int, default=0, help="seed")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_eval)
