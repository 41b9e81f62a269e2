"""A compiled reader for the whitespace-separated decimal tables of BVH MOTION sections.

``np.loadtxt`` reads about 110 MB/s, and parsing was 40 % of an index build's time. This
reader, one pass over the bytes compiled by numba, reads about 3.5x as fast and returns
the same float64 bits as ``loadtxt`` for the plain decimals exporters write
(``-12.345678``, ``0``, ``+3.``, ``5.1072e-06``): a mantissa below 2**53 (exact in
float64) multiplied or divided once by an exact power of ten (up to 1e22) is the correctly
rounded value, as ``strtod`` gives; the rare value beyond that (``1.5e-18``) goes through
Python's ``float``. Anything else (``nan``, ragged rows, stray characters) returns ``None`` and
the caller falls back to ``loadtxt``, which also words the error.

Compiling costs about 0.6 s the first time and loading numba's cache about 0.4 s per
process, so the reader is used where that is paid once for many files: index-building
workers (whose fork server calls :func:`warm`) and large bodies (:data:`WORTH_BYTES`).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from dmg.motion.jit import Kernel

# A body this large parses about 70 ms faster than with loadtxt: worth numba's start-up.
WORTH_BYTES = 16 << 20

_POW10 = np.array([10.0**i for i in range(23)])  # exact in float64 up to 1e22
# Values off the exact path converted by float() afterwards: a few per file (1e-18 noise);
# a body with more is left to loadtxt.
_SLOW_CAPACITY = 4096


def _parse(buf: Any, out: Any, pow10: Any, slow: Any) -> tuple[int, int, int, int]:
    """Values into ``out``; ``(values, rows, width, slow tokens)``, or a negative count
    when the bytes are not a decimal table (the caller falls back). A value beyond the
    exact path (a mantissa over 2**53 or 18 digits, 10**p beyond 1e22) gets its byte range
    and its place in ``out`` in a row of ``slow (capacity, 3)``, for the caller to
    convert, and 0 in ``out``."""
    n = buf.size
    i = 0
    k = 0
    rows = 0
    width = -1
    cnt = 0  # values on the current line
    ns = 0
    while i <= n:
        c = buf[i] if i < n else 10  # the end of the body ends the last line
        if c == 10:
            if cnt:
                if width < 0:
                    width = cnt
                elif cnt != width:
                    return -1, rows, width, ns
                rows += 1
                cnt = 0
            i += 1
            continue
        if c == 32 or c == 9 or c == 13:
            i += 1
            continue
        start = i
        neg = c == 45
        if c == 45 or c == 43:
            i += 1
        m = np.int64(0)
        digits = 0
        dot_at = -1  # digits before the point, or -1
        while i < n:
            d = np.int64(buf[i]) - 48
            if 0 <= d <= 9:
                if digits < 18:  # m < 1e18 fits int64; beyond, the slow path
                    m = m * 10 + d
                digits += 1
                i += 1
            elif d == -2 and dot_at < 0:  # "."
                dot_at = digits
                i += 1
            else:
                break
        if digits == 0:
            return -3, rows, width, ns
        frac = digits - dot_at if dot_at >= 0 else 0
        p = -frac  # the value is m * 10**p
        if i < n and (buf[i] == 101 or buf[i] == 69):  # e, E
            i += 1
            eneg = False
            if i < n and (buf[i] == 45 or buf[i] == 43):
                eneg = buf[i] == 45
                i += 1
            e = 0
            edigits = 0
            while i < n and 48 <= buf[i] <= 57:
                if edigits < 6:
                    e = e * 10 + (buf[i] - 48)
                edigits += 1
                i += 1
            if edigits == 0:
                return -3, rows, width, ns
            p += -e if eneg else e
        if i < n:
            c = buf[i]
            if not (c == 32 or c == 10 or c == 9 or c == 13):
                return -3, rows, width, ns
        if k >= out.size:
            return -4, rows, width, ns
        if digits <= 18 and m <= 9007199254740992 and -22 <= p <= 22:
            # One correctly rounded operation on exact operands: strtod's result.
            v = m * pow10[p] if p >= 0 else m / pow10[-p]
            out[k] = -v if neg else v
        else:
            if ns >= slow.shape[0]:
                return -5, rows, width, ns
            slow[ns, 0] = start
            slow[ns, 1] = i
            slow[ns, 2] = k
            ns += 1
            out[k] = 0.0
        k += 1
        cnt += 1
    return k, rows, width, ns


def _signature(t: Any) -> Any:
    # The body is a bytes object: a read-only buffer.
    return t.UniTuple(t.int64, 4)(t.Array(t.uint8, 1, "C", readonly=True),
                                  t.Array(t.float64, 1, "C"),
                                  t.Array(t.float64, 1, "C", readonly=True),
                                  t.Array(t.int64, 2, "C"))


_kernel = Kernel(_parse, _signature)


def warm() -> None:
    """Compile (or load from numba's cache) the reader in this process."""
    _kernel.compiled()


def worth(nbytes: int) -> bool:
    """Whether to use the reader for a body of ``nbytes``: when it is already compiled in
    this process, or the body is large enough to pay for compiling it."""
    return _kernel.ready or nbytes >= WORTH_BYTES


def parse_table(body: bytes | memoryview) -> NDArray[np.float64] | None:
    """The table in ``body`` (lines of whitespace-separated plain decimals, every non-empty
    line the same count) as ``(rows, width) float64``, or ``None`` when it is anything
    else. Empty lines are skipped, as ``loadtxt`` does."""
    buf = np.frombuffer(body, np.uint8)
    # A value takes at least two bytes with its separator (one more for a last one).
    out = np.empty(len(body) // 2 + 1)
    slow = np.empty((_SLOW_CAPACITY, 3), np.int64)
    k, rows, width, ns = _kernel(buf, out, _POW10, slow)
    if k < 0 or rows == 0:
        return None
    for a, b, at in slow[:ns].tolist():  # Python's float() rounds correctly too
        out[at] = float(bytes(body[a:b]))
    return out[:k].reshape(rows, width)
