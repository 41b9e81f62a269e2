"""Arrays handed between a build's processes through files instead of pipes.

A worker writes its arrays into a new file in a spill folder (:func:`spill`); the receiving
process maps the file copy-on-write and deletes it (:func:`unspill`): the mapping keeps its
pages, nothing is copied again, and no process waits on a pipe. Through the pool's pipe, a
chunk's 4 MB took a worker 15 ms, 64 KB at a time, each waiting for the parent to read it.
"""

from __future__ import annotations

import contextlib
import math
import mmap
import os
import sys
import tempfile
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

# madvise(MADV_POPULATE_READ): 22 since Linux 5.14 (Python's mmap module may not name it).
_POPULATE_READ: int | None = getattr(mmap, "MADV_POPULATE_READ", 22) if (
    sys.platform.startswith("linux") and hasattr(mmap.mmap, "madvise")) else None

# A spilled set of arrays: the file, and (name, dtype, shape, byte offset) of each.
Spilled = tuple[str, list[tuple[str, str, tuple[int, ...], int]]]


def spill(arrays: Mapping[str, Sequence[NDArray[Any]]], folder: str) -> Spilled:
    """Each entry's parts (arrays alike but for their first axis) written one after another
    into one new file in ``folder``, each entry at a 64-byte aligned offset. Raises OSError
    when the file cannot be written (the folder gone, read-only or full), leaving no file.

    Written with ``write``, not through a shared mapping: the kernel copies each part into
    the page cache, where a mapping took a fault and a zeroed page for every 4 KiB."""
    layout: list[tuple[str, str, tuple[int, ...], int]] = []
    at = 0
    for name, parts in arrays.items():
        shape = (sum(p.shape[0] for p in parts), *parts[0].shape[1:])
        layout.append((name, parts[0].dtype.str, shape, at))
        at += (math.prod(shape) * parts[0].dtype.itemsize + 63) // 64 * 64
    fd, path = tempfile.mkstemp(dir=folder, suffix=".spill")
    try:
        for (_, dt, _, off), parts in zip(layout, arrays.values(), strict=True):
            os.lseek(fd, off, os.SEEK_SET)  # the gap before an entry reads back as zeros
            for p in parts:
                if p.size:
                    _write_all(fd, np.ascontiguousarray(p, dt).data.cast("B"))
        os.ftruncate(fd, max(at, 1))
    except BaseException:
        os.unlink(path)
        raise
    finally:
        os.close(fd)
    return path, layout


def _write_all(fd: int, data: memoryview) -> None:
    """All of ``data`` to ``fd`` (``os.write`` may write less than it is given)."""
    while len(data):
        data = data[os.write(fd, data) :]


def unspill(spilled: Spilled) -> dict[str, NDArray[Any]]:
    """The arrays of :func:`spill`, mapped copy-on-write from its file, which is deleted."""
    path, layout = spilled
    try:
        with open(path, "rb") as f:
            mm = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_COPY)
    finally:
        os.unlink(path)
    if _POPULATE_READ is not None:
        # Map every page now, in one call, while the receiver waits for the next chunk:
        # otherwise each 4 KiB page faults on first touch, when the save streams the
        # arrays to the index file and the kd-tree is being built beside it (dataset 2's
        # 290 MB: 71k faults, 0.07 s of the save). Read faults of a private mapping share
        # the cached pages: nothing is copied. Kernels before 5.14 refuse it: skipped.
        with contextlib.suppress(OSError):
            mm.madvise(_POPULATE_READ)
    return {name: np.ndarray(shape, dt, buffer=mm, offset=off) for name, dt, shape, off in layout}
