"""The one error type the readers raise for malformed input, and the small parsing helpers
that raise it the same way in every reader."""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np


class MotionFormatError(ValueError):
    """A motion file is malformed: names the file, the line (1-based, 0 if unknown) and what.

    Subclasses ``ValueError`` so callers that validate input generally can catch it.
    """

    def __init__(self, path: str | os.PathLike[str], line: int, problem: str) -> None:
        self.path = os.fspath(path)
        self.line = line
        self.problem = problem
        where = f"{self.path}:{line}" if line else self.path
        super().__init__(f"{where}: {problem}")

    def __reduce__(self) -> tuple[type[MotionFormatError], tuple[str, int, str]]:
        # Default exception pickling re-calls __init__ with the one formatted message, which
        # does not fit this signature: a worker process's error could not reach the parent.
        return (type(self), (self.path, self.line, self.problem))


# Physically sensible magnitudes: anything outside is a corrupt or hostile file, refused
# before it becomes inf in float32 or a singular matrix downstream.
MAX_POSITION_M = 1e4  # 10 km from the origin
MAX_ANGLE_DEG = 1e5  # Euler channels: a few hundred turns at most
MIN_FPS, MAX_FPS = 1.0, 1000.0
# Peak reader memory per (frame, joint) in bytes, and the largest accepted ratio of memory to
# input size: a file declaring far more frames x joints than its bytes can hold (joints
# without channels, frames without data) is refused instead of amplified.
BYTES_PER_JOINT_FRAME = 320
MAX_AMPLIFICATION = 50
_AMPLIFICATION_FLOOR = 1 << 20  # small files may always make a small motion


def check_fps(path: str, fps: float, line: int, what: str = "frame rate") -> float:
    """``fps`` if finite and within [MIN_FPS, MAX_FPS], else :class:`MotionFormatError`."""
    if not (math.isfinite(fps) and MIN_FPS <= fps <= MAX_FPS):
        raise MotionFormatError(
            path, line, f"{what} gives {fps:.6g} fps, outside [{MIN_FPS:g}, {MAX_FPS:g}]"
        )
    return fps


def check_size(path: str, frames: int, joints: int, input_bytes: int, line: int) -> None:
    """Refuse a motion whose arrays would need more than ``MAX_AMPLIFICATION`` times the
    input's size in memory."""
    need = frames * max(joints, 1) * BYTES_PER_JOINT_FRAME
    if need > MAX_AMPLIFICATION * max(input_bytes, _AMPLIFICATION_FLOOR):
        raise MotionFormatError(
            path,
            line,
            f"{frames} frames x {joints} joints would need about {need / 1e6:.0f} MB from a "
            f"{input_bytes}-byte file (most frames or joints carry no data)",
        )


def check_metres(path: str, values: object, line: int, what: str) -> None:
    """Refuse lengths/positions (metres) that are not finite or beyond ``MAX_POSITION_M``."""
    a = np.asarray(values, dtype=np.float64)
    # One pass: the max of |a| is NaN if any value is, and NaN or inf fails the comparison.
    if a.size and not float(np.abs(a).max()) <= MAX_POSITION_M:
        worst = float(np.nanmax(np.abs(np.where(np.isfinite(a), a, np.inf))))
        raise MotionFormatError(
            path, line, f"{what}: {worst:.6g} m is beyond {MAX_POSITION_M:g} m (10 km)"
        )


def parse_float(path: str, tok: str, line: int, what: str) -> float:
    """``float(tok)``, or :class:`MotionFormatError` naming ``what`` if it is not a finite
    number."""
    try:
        v = float(tok)
    except ValueError:
        raise MotionFormatError(path, line, f"{what}: expected a number, got {tok!r}") from None
    if not math.isfinite(v):
        raise MotionFormatError(path, line, f"{what}: value {tok!r} is not finite")
    return v


def read_text(path: str) -> str:
    """The file as text: UTF-8, else Latin-1 (old exporters); unreadable files raise
    :class:`MotionFormatError`."""
    try:
        raw = Path(path).read_bytes()
    except OSError as e:
        raise MotionFormatError(path, 0, f"cannot read: {e.strerror}") from None
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError:
        return raw.decode("latin-1")
