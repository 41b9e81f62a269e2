"""``dmg preview`` and ``dmg convert``: pictures of a motion, and format conversion.

    dmg preview MOTION -o OUT.gif|OUT.png [--keys-every SECONDS] [--fps N] [--poses N]
    dmg convert IN OUT [--up Y|Z] [--units m|cm] [--asf SKELETON.asf]

Inputs are anything :func:`dmg.io.load_motion` reads (BVH, ASF/AMC, UsdSkel); ``convert``
writes BVH or UsdSkel (``.usda``/``.usdc``/``.usd``). Handlers return exit codes: 0 on
success, 2 for unreadable input or bad arguments (with a one-line reason on stderr).
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from dmg.evaluation.preview import render_preview
from dmg.io import MotionFormatError, load_motion, write_bvh
from dmg.io.usd import write_usd
from dmg.motion.skeleton import Motion
from dmg.synthesis.keys import frames_every
from dmg.synthesis.request import RequestError

log = logging.getLogger(__name__)

_OUT_SUFFIXES = (".bvh", ".usd", ".usda", ".usdc")


def _fail(cmd: str, message: object) -> int:
    print(f"dmg {cmd}: error: {message}", file=sys.stderr)
    return 2


def _load(cmd: str, path: str, asf: str | None = None) -> Motion | int:
    """The motion, or the exit code with the reason printed."""
    p = Path(path)
    if not p.is_file():
        return _fail(cmd, f"{path}: no such file")
    kwargs = {"asf": asf} if asf and p.suffix.lower() == ".amc" else {}
    try:
        return load_motion(p, **kwargs)
    except (MotionFormatError, ValueError, OSError, KeyError) as e:
        return _fail(cmd, e)


def _cmd_preview(args: argparse.Namespace) -> int:
    out = Path(args.output)
    if out.suffix.lower() not in (".gif", ".png"):
        return _fail("preview", f"output must be a .gif or .png file, got {out.name!r}")
    motion = _load("preview", args.motion, args.asf)
    if isinstance(motion, int):
        return motion
    try:
        keys = (
            frames_every(motion.num_frames, motion.fps, args.keys_every)
            if args.keys_every is not None
            else []
        )
    except RequestError as e:  # name the flag, not the request field
        return _fail("preview", f"--keys-every {e.problem}")
    try:
        n = render_preview(motion, out, keyframes=keys, fps=args.fps, poses=args.poses)
    except (ValueError, OSError) as e:
        return _fail("preview", e)
    kind = "frames" if out.suffix.lower() == ".gif" else "poses"
    print(f"wrote {out} ({n} {kind}, {len(keys)} keyframes, {motion.duration_s:.2f} s of motion)")
    return 0


def _cmd_convert(args: argparse.Namespace) -> int:
    out = Path(args.output)
    suffix = out.suffix.lower()
    if suffix not in _OUT_SUFFIXES:
        return _fail("convert", f"cannot write {out.name!r}: output must be one of "
                     f"{', '.join(_OUT_SUFFIXES)}")
    if Path(args.input).resolve() == out.resolve():
        return _fail("convert", "input and output are the same file")
    motion = _load("convert", args.input, args.asf)
    if isinstance(motion, int):
        return motion
    try:
        if suffix == ".bvh":
            # Unset options keep what the source used (a Bandai file stays cm, Y-up).
            write_bvh(
                out,
                motion,
                up=args.up,
                metres_per_unit=None if args.units is None else {"m": 1.0, "cm": 0.01}[
                    args.units],
            )
        else:
            write_usd(out, motion, up=args.up, units=args.units)
    except (ValueError, OSError) as e:
        return _fail("convert", e)
    print(f"wrote {out} ({motion.num_frames} frames at {motion.fps:g} fps, "
          f"{motion.skeleton.num_joints} joints)")
    return 0


def register_cli(subparsers: argparse._SubParsersAction) -> None:
    """Add ``preview`` and ``convert`` to the ``dmg`` command line."""
    p = subparsers.add_parser(
        "preview", help="draw a motion as an animated GIF or a PNG strip of poses",
        description="Stick-figure preview: .gif animation (at most 15 fps) or .png strip.",
    )
    p.add_argument("motion", metavar="MOTION", help="BVH, ASF/AMC or UsdSkel file")
    p.add_argument("-o", "--output", required=True, metavar="OUT", help=".gif or .png to write")
    p.add_argument("--keys-every", type=float, default=None, metavar="SECONDS",
                   help="highlight a keyframe every SECONDS (first and last frame included)")
    p.add_argument("--fps", type=float, default=None, help="GIF frame rate (default/max 15)")
    p.add_argument("--poses", type=int, default=8, help="poses in a PNG strip (default 8)")
    p.add_argument("--asf", default=None, metavar="ASF", help="skeleton for an .amc input")
    p.set_defaults(func=_cmd_preview)

    c = subparsers.add_parser(
        "convert", help="convert a motion between BVH, ASF/AMC and UsdSkel",
        description="Read BVH, ASF/AMC or UsdSkel; write BVH or UsdSkel (.usda/.usdc/.usd).",
    )
    c.add_argument("input", metavar="IN", help="BVH, ASF/AMC or UsdSkel file")
    c.add_argument("output", metavar="OUT", help=".bvh, .usda, .usdc or .usd to write")
    c.add_argument("--up", choices=("Y", "Z"), default=None,
                   help="up axis of the output (default: the source's)")
    c.add_argument("--units", choices=("m", "cm"), default=None,
                   help="length unit of the output (default: the source's; m for ASF/AMC)")
    c.add_argument("--asf", default=None, metavar="ASF", help="skeleton for an .amc input")
    c.set_defaults(func=_cmd_convert)
