"""``dmg keys from``: a keys file (``dmg synth --keys``) from frames of a motion file.

    dmg keys from MOTION_FILE --frames 0,60,120 [--times 0,2,4] [--explicit]
                  [--index INDEX | --server HOST:PORT] -o keys.json

Each listed frame becomes one keyframe at ``--times`` (default: the frame's time in the file,
``frame / fps``, so the first key is at 0 only when frame 0 is listed). When the database
(``--index`` or ``--server``) holds the file as a clip (same name, same frame count), the keys
are frame references (``"clip": NAME, "frame": N``), short and exact; otherwise, or with
``--explicit``, they are explicit poses (``root_position_m`` and one ``[w, x, y, z]`` per
joint, metres, Y-up, as read from the file). MOTION_FILE may also be the name of a database
clip (with ``--index``/``--server``): frame references, nothing read from disk.

The file is written atomically; exit 0 written, 2 bad input, 1 server unreachable.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from dmg.cli.remote import add_connection_flags, connect
from dmg.index import Database, DatabaseError
from dmg.io import MotionFormatError, load_motion
from dmg.io.atomic import atomic_write
from dmg.synthesis import ExplicitPose, Keyframe, RequestError
from dmg.synthesis.keys import dumps_keys, keyframes_to_json
from dmg_clients.client import DmgClient, DmgRpcError

#: Decimals kept in explicit poses (quaternion norms stay within 1e-5 of 1).
DECIMALS = 6


class KeysUsageError(Exception):
    """A bad argument, printed as ``dmg keys from: error: <message>`` (exit 2)."""


def parse_ints(text: str, flag: str) -> list[int]:
    """``"0,60,120"`` -> ``[0, 60, 120]``; errors name ``flag``."""
    try:
        out = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise KeysUsageError(f"{flag} expects whole numbers separated by commas, got {text!r}")\
            from None
    if not out:
        raise KeysUsageError(f"{flag} lists no frame")
    return out


def parse_floats(text: str, flag: str) -> list[float]:
    """``"0,2,4"`` -> ``[0.0, 2.0, 4.0]``; errors name ``flag``."""
    try:
        out = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise KeysUsageError(f"{flag} expects numbers separated by commas, got {text!r}")\
            from None
    if not all(np.isfinite(out)):
        raise KeysUsageError(f"{flag} must be finite numbers, got {text!r}")
    return out


def database_clips(
    index: str | None, server: str | None, args: argparse.Namespace | None = None
) -> tuple[dict[str, int], float]:
    """``(clip name -> frame count, frame rate)`` of the database given (``args``: the
    command's connection flags, :func:`dmg.cli.remote.connect`)."""
    if index:
        db = Database.load(index)
        return ({n: int(db.clip_stops[c] - db.clip_starts[c])
                 for c, n in enumerate(db.clip_names)}, float(db.fps))
    with connect(args, timeout=30) if args is not None else DmgClient(
            str(server), timeout=30) as client:
        info = client.describe()
        return {c.name: int(c.frame_count) for c in info.clips}, float(info.fps)


def key_times(frames: list[int], times: list[float] | None, fps: float) -> list[float]:
    """The keys' times: ``times`` as given (one per frame, increasing), else ``frame / fps``."""
    if times is None:
        times = [f / fps for f in frames]
    elif len(times) != len(frames):
        raise KeysUsageError(
            f"--times lists {len(times)} time(s) for {len(frames)} frame(s); give one per frame"
        )
    if any(b <= a for a, b in zip(times, times[1:], strict=False)):
        raise KeysUsageError(
            f"key times must increase strictly, got {', '.join(f'{t:g}' for t in times)} "
            f"(list the frames in order, or give --times)"
        )
    return [round(float(t), 6) for t in times]


def _check_frames(frames: list[int], n: int, what: str) -> None:
    bad = [f for f in frames if not 0 <= f < n]
    if bad:
        raise KeysUsageError(f"--frames: frame {bad[0]} is outside {what} (frames 0..{n - 1})")


def _cmd_keys_from(args: argparse.Namespace) -> int:
    try:
        if args.index and args.server:
            raise KeysUsageError("give --index or --server, not both")
        frames = parse_ints(args.frames, "--frames")
        times = parse_floats(args.times, "--times") if args.times else None
        source = str(args.motion)
        is_file = Path(source).is_file()
        clips, db_fps = (database_clips(args.index, args.server, args)
                         if (args.index or args.server) else (None, 0.0))
        if not is_file and (clips is None or source not in clips):
            raise KeysUsageError(
                f"{source}: no such file" + ("" if clips is None else " nor database clip")
            )
        keys: list[Keyframe]
        if not is_file:  # a clip of the database, by name
            assert clips is not None
            if args.explicit:
                raise KeysUsageError("--explicit needs a motion file, not a clip name")
            _check_frames(frames, clips[source], f"clip {source!r}")
            keys = [Keyframe(time_s=t, clip=source, frame=f)
                    for f, t in zip(frames, key_times(frames, times, db_fps), strict=True)]
            kind = f"frame references to clip {source}"
        else:
            motion = load_motion(source)
            name = Path(source).stem
            _check_frames(frames, motion.num_frames, Path(source).name)
            ts = key_times(frames, times, motion.fps)
            as_refs = (not args.explicit and clips is not None
                       and clips.get(name) == motion.num_frames)
            if as_refs:
                keys = [Keyframe(time_s=t, clip=name, frame=f)
                        for f, t in zip(frames, ts, strict=True)]
                kind = f"frame references to database clip {name}"
            else:
                keys = [
                    Keyframe(time_s=t, pose=ExplicitPose(
                        root_position=np.round(np.asarray(motion.root_positions[f], np.float64),
                                               DECIMALS),
                        local_rotations=np.round(
                            np.asarray(motion.local_rotations[f], np.float64), DECIMALS),
                    ))
                    for f, t in zip(frames, ts, strict=True)
                ]
                why = ("--explicit" if args.explicit else
                       "no --index/--server given" if clips is None else
                       f"{name} is not a clip of the database")
                kind = f"explicit poses, {motion.skeleton.num_joints} joints ({why})"
    except KeysUsageError as e:
        return _fail(str(e))
    except (MotionFormatError, DatabaseError, RequestError, ValueError, KeyError) as e:
        return _fail(str(e))
    except DmgRpcError as e:
        return _fail(f"{args.server}: {e.code.name}: {e.details}", 1)
    except OSError as e:
        return _fail(str(e), 1)
    data = keyframes_to_json(keys)
    try:
        with atomic_write(args.output, "w") as f:
            f.write(dumps_keys(data))
    except OSError as e:
        return _fail(f"cannot write {args.output}: {e}", 1)
    print(f"wrote {args.output}: {len(keys)} keys at "
          f"{', '.join(f'{k.time_s:g}' for k in keys)} s, {kind}")
    return 0


def _fail(message: str, code: int = 2) -> int:
    print(f"dmg keys from: error: {message}", file=sys.stderr)
    return code


def _cmd_keys(args: argparse.Namespace) -> int:
    if getattr(args, "keys_command", None) != "from":
        args.keys_parser.print_help(sys.stderr)
        return 2
    return _cmd_keys_from(args)


def register_cli(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("keys", help="make keys files (dmg synth --keys) from motion files")
    ksub = p.add_subparsers(dest="keys_command", metavar="ACTION")
    f = ksub.add_parser(
        "from", help="keys at frames of a motion file",
        description="Write a keys file with one key per listed frame of MOTION_FILE: frame "
        "references when the database (--index/--server) holds the file as a clip, else (or "
        "with --explicit) explicit poses. The output feeds 'dmg synth --keys'.",
    )
    f.add_argument("motion", metavar="MOTION_FILE",
                   help="BVH, ASF/AMC or UsdSkel file (or a database clip's name)")
    f.add_argument("--frames", required=True, metavar="F,F,...",
                   help="frame indices of the file, e.g. 0,60,120")
    f.add_argument("--times", metavar="T,T,...",
                   help="key times in seconds, one per frame (default: frame / fps)")
    f.add_argument("--explicit", action="store_true",
                   help="always write explicit poses, even for a database clip")
    f.add_argument("--index", metavar="INDEX", help="the database, to write frame references")
    f.add_argument("--server", metavar="HOST:PORT", help="the database of a running server")
    add_connection_flags(f)
    f.add_argument("-o", "--output", required=True, metavar="KEYS.json", help="file to write")
    p.set_defaults(func=_cmd_keys, keys_parser=p)
