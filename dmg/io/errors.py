"""The one error type the readers raise for malformed input, and the small parsing helpers
that raise it the same way in every reader."""

from __future__ import annotations

import math
import os
from pathlib import Path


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
