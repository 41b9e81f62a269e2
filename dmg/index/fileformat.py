"""The index file and the cache policy.

File: ``INDEX_MAGIC``, the header length (8 bytes, little-endian), a JSON header ``{"arrays":
[{name, dtype, shape, offset, crc32}], "meta": {...}}``, the header's own checksum
(``HEADER_SUM_TAG`` + CRC-32 of the length field and the JSON, 4 bytes little-endian), then
the raw arrays, each aligned to 64 bytes from the first 64-byte boundary after that.

The index verifies itself: :func:`read_index` checks the header checksum always and each
array's CRC-32 with ``verify=True`` (the default; zlib-ng's CRC-32, zlib's values, reads
about 9 GB/s here against zlib's 2.2: 0.03 s for the 290 MB dataset-2 index), and
:func:`check_store` checks the structural invariants the store relies on. Raw aligned arrays can be
memory-mapped: a server restart reads no text and copies nothing until a page is touched.
``meta["version"]`` must equal ``INDEX_VERSION``; bump it whenever what the arrays mean
changes (features, contacts, leg lengths), so stale caches are rebuilt rather than misread.

Cache: an index built from source files is cached as ``<cache>/index/<key[:24]>.dmgidx``
where the key (:func:`source_key`) hashes the sources' names, sizes, heads and tails, and
the index version.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import zlib
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from zlib_ng import zlib_ng  # SIMD CRC-32: zlib's values, 4x its speed here

from dmg.index.errors import DatabaseError
from dmg.io.atomic import atomic_write
from dmg.io.datasets import cache_dir as dmg_cache_dir

INDEX_MAGIC = b"DMGIDX01"
# 3: per-array CRC-32 and a header checksum (2 had none; it is refused with "rebuild").
INDEX_VERSION = 3
HEADER_SUM_TAG = b"DMGSUM01"
_ALIGN = 64
_SYNC_STEP = 1 << 26  # written bytes between the writer's background fdatasyncs (64 MiB)
_CHUNK = 1 << 24  # CRC-32 in 16 MiB steps: one call over a whole memory map holds the GIL


def _crc32(a: memoryview, c: int = 0) -> int:
    """CRC-32 of a buffer (an array's ``.data``), in chunks, continuing from ``c``."""
    mv = a.cast("B")
    for i in range(0, len(mv), _CHUNK):
        c = zlib_ng.crc32(mv[i : i + _CHUNK], c)
    return c


def _aligned(n: int) -> int:
    return (n + _ALIGN - 1) // _ALIGN * _ALIGN


# An array to write: one array, or parts to be written one after another as the
# concatenation along the first axis (a build streams clips without concatenating them).
ArrayParts = NDArray[Any] | Sequence[NDArray[Any]]


def _parts(name: str, x: ArrayParts) -> tuple[list[NDArray[Any]], np.dtype[Any], tuple[int, ...]]:
    """``(parts, dtype, shape of the concatenation)`` of an array or its parts."""
    parts = [np.ascontiguousarray(x)] if isinstance(x, np.ndarray) else [
        np.ascontiguousarray(a) for a in x
    ]
    if not parts:
        raise ValueError(f"array {name}: no parts")
    dt, tail = parts[0].dtype, parts[0].shape[1:]
    for a in parts:
        if a.dtype != dt or a.shape[1:] != tail or a.ndim == 0:
            raise ValueError(f"array {name}: parts of {a.dtype} {a.shape} and {dt} {tail}")
    return _coalesced(parts), dt, (sum(a.shape[0] for a in parts), *tail)


def _coalesced(parts: list[NDArray[Any]]) -> list[NDArray[Any]]:
    """``parts`` with each run of consecutive slices of one buffer merged into one view of
    it (no copy), empty parts dropped: a build's clips are views of the chunk each worker
    sent, and writing and checksumming 40 views instead of 2,600 keeps the save's Python
    loop from holding the GIL that the kd-tree's thread needs. A run's view is made once,
    at its end (a view per merged clip cost 0.14 s of dataset 2's save)."""
    out: list[NDArray[Any]] = []
    first: NDArray[Any] | None = None  # the current run's first part
    owner: object = None
    rows = end = 0  # the run's rows so far, and the address where it ends

    def close() -> None:
        if first is None:
            return
        if rows == first.shape[0]:
            out.append(first)
            return
        shape = (rows, *first.shape[1:])
        # C strides from the shape: a contiguous array's size-1 axes may have any stride.
        strides = tuple(int(first.itemsize * math.prod(shape[k + 1 :])) for k in range(len(shape)))
        out.append(np.lib.stride_tricks.as_strided(first, shape, strides, writeable=False))

    for a in parts:
        if a.shape[0] == 0:
            continue
        at = a.ctypes.data
        if first is not None and at == end and a.flags.c_contiguous and _owner(a) is owner:
            rows += a.shape[0]
            end += a.nbytes
            continue
        close()
        first, owner, rows, end = a, _owner(a), a.shape[0], at + a.nbytes
    close()
    return out or parts[:1]


def _owner(a: NDArray[Any]) -> object:
    """The object that owns an array's memory (its last ``base``)."""
    x: object = a
    while isinstance(x, np.ndarray) and x.base is not None:
        x = x.base
    return x


def write_index(
    path: str | os.PathLike[str], arrays: Mapping[str, ArrayParts], meta: Mapping[str, Any],
    tail: Callable[[], Mapping[str, ArrayParts]] | None = None, tail_names: Sequence[str] = (),
) -> None:
    """Write ``arrays`` (in the given order) and ``meta`` atomically. An array may be given
    as a sequence of parts (memory maps, per-clip slices), written without concatenating
    them: each part is checksummed and written in turn, so the peak memory is a part's.

    ``tail``: arrays still being computed (the kd-tree, in another thread), fetched once
    ``arrays`` are written and written after them; ``tail_names`` are their names, for the
    room their header entries take. The header goes in last, into room reserved at the start
    (a JSON header may end in spaces), so the store's 200+ MB are written while the tree
    builds instead of after it.

    JSON has no NaN: the skeleton's ``end_sites`` NaNs (joints without an end site) are
    written as null and read back as NaN by :func:`read_index`.
    """
    out_meta = dict(meta)
    out_meta["skeleton"] = dict(out_meta["skeleton"])
    out_meta["skeleton"]["end_sites"] = [
        [None if x is None or np.isnan(x) else x for x in row]
        for row in np.asarray(meta["skeleton"]["end_sites"], dtype=np.float64).tolist()
    ]
    laid = [(name, *_parts(name, arr)) for name, arr in arrays.items()]
    entries: list[dict[str, Any]] = [
        {"name": n, "dtype": dt.str, "shape": list(shape), "offset": 0, "crc32": 0}
        for n, _, dt, shape in laid
    ]
    # Room for the header: every number at its widest (20 digits), the tail's too.
    widest = 10**19
    room = [{**e, "shape": [widest] * len(shape), "offset": widest, "crc32": widest}
            for e, (_, _, _, shape) in zip(entries, laid, strict=True)]
    room += [{"name": n, "dtype": "<f8", "shape": [widest] * 3, "offset": widest,
              "crc32": widest} for n in tail_names]
    # allow_nan=False: a NaN or Inf in meta would not read back as JSON.
    n_room = len(json.dumps({"arrays": room, "meta": out_meta}, allow_nan=False).encode())
    base = _aligned(len(INDEX_MAGIC) + 8 + n_room + len(HEADER_SUM_TAG) + 4)
    # A second thread flushes the store to disk while the tail is still being computed
    # (fsync releases the GIL): the final fsync then has only the tail to write.
    with atomic_write(path, "wb") as f, ThreadPoolExecutor(max_workers=1) as side:
        f.seek(base)
        pos = 0
        crcs: list[int] = []
        behind: list[Future[None]] = []
        unsynced = 0

        def put(entry: dict[str, Any], parts: list[NDArray[Any]]) -> None:
            nonlocal pos, unsynced
            off = _aligned(pos)
            f.write(b"\0" * (off - pos))
            crc = 0
            for a in parts:
                # a.data is memoryview(a); numpy's stubs give ndarray no __buffer__ before
                # Python 3.12, so memoryview(a) itself does not type-check.
                crc = _crc32(a.data, crc)
                f.write(a.data.cast("B"))
                unsynced += a.nbytes
                if unsynced >= _SYNC_STEP and (not behind or behind[-1].done()):
                    # The disk starts on what is written while the rest is being written
                    # (the kernel would wait seconds to start on its own).
                    f.flush()
                    behind.append(side.submit(os.fdatasync, f.fileno()))
                    unsynced = 0
            entry["offset"] = off
            crcs.append(crc)
            pos = off + sum(a.nbytes for a in parts)

        for e, (_, parts, _, _) in zip(entries, laid, strict=True):
            put(e, parts)
        f.flush()
        synced = side.submit(os.fsync, f.fileno())
        for name, arr in (tail() if tail is not None else {}).items():
            parts, dt, shape = _parts(name, arr)
            if name not in tail_names or len(shape) > 3:
                raise ValueError(f"array {name}: not among the tail's names or over 3-D")
            e = {"name": name, "dtype": dt.str, "shape": list(shape), "offset": 0, "crc32": 0}
            put(e, parts)
            entries.append(e)
        for e, crc in zip(entries, crcs, strict=True):
            e["crc32"] = crc
        synced.result()
        header = json.dumps({"arrays": entries, "meta": out_meta}, allow_nan=False).encode()
        # Spaces up to the reserved room: the arrays start where the reader computes.
        header += b" " * (base - len(INDEX_MAGIC) - 8 - len(HEADER_SUM_TAG) - 4 - len(header))
        length = len(header).to_bytes(8, "little")
        f.seek(0)
        f.write(INDEX_MAGIC)
        f.write(length)
        f.write(header)
        f.write(HEADER_SUM_TAG + zlib.crc32(length + header).to_bytes(4, "little"))


def _shared_if_strings() -> Callable[[dict[str, Any]], dict[str, Any]]:
    """A ``json.loads`` object hook that returns one shared dict for equal dicts of strings
    (a header's clip labels: 2,030 distinct sets among 75k clips at 10 M frames, where a
    dict each held 30 MiB in every server worker). Each duplicate is dropped as soon as it is
    decoded, so its memory is reused by the next one instead of fragmenting the heap (freeing
    them afterwards gave nothing back). Such dicts are read, never mutated."""
    seen: dict[tuple[tuple[str, Any], ...], dict[str, Any]] = {}

    def hook(d: dict[str, Any]) -> dict[str, Any]:
        if len(d) > 16 or not all(isinstance(v, str) for v in d.values()):
            return d
        return seen.setdefault(tuple(d.items()), d)

    return hook


def read_index(
    path: str | os.PathLike[str],
    required: Sequence[str],
    *,
    mmap: bool = True,
    verify: bool = True,
    writable: Sequence[str] = (),
) -> tuple[dict[str, NDArray[Any]], dict[str, Any]]:
    """``(arrays, meta)`` of an index file (arrays memory-mapped read-only by default;
    those named in ``writable`` copy-on-write: shared with every process that maps the file
    until written to, which a caller that needs writable buffers, such as scipy's kd-tree,
    never does).

    Raises :class:`DatabaseError` for anything that is not an intact index of this version,
    including a header of valid JSON but the wrong structure, a header checksum mismatch, a
    missing ``required`` array, or (``verify``) an array whose CRC-32 does not match.
    """
    path = Path(path)
    try:
        size = path.stat().st_size
        with open(path, "rb") as f:
            magic = f.read(len(INDEX_MAGIC))
            if magic != INDEX_MAGIC:
                raise DatabaseError(f"{path}: not a dmg index file (bad magic {magic!r})")
            raw_n = f.read(8)
            n = int.from_bytes(raw_n, "little")
            if len(raw_n) < 8 or len(INDEX_MAGIC) + 8 + n > size:
                raise DatabaseError(
                    f"{path}: corrupt index header (length {n} but the file is {size} bytes)"
                )
            raw_header = f.read(n)
            header = json.loads(raw_header, object_hook=_shared_if_strings())
            stored_sum = f.read(len(HEADER_SUM_TAG) + 4)
    except OSError as e:
        raise DatabaseError(f"{path}: cannot read index: {e.strerror}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DatabaseError(f"{path}: corrupt index header ({e})") from None
    if not isinstance(header, dict) or not isinstance(header.get("meta"), dict):
        raise DatabaseError(f"{path}: corrupt index header (not an index header)")
    version = header["meta"].get("version")
    if version != INDEX_VERSION:
        raise DatabaseError(
            f"{path}: index version {version}, expected {INDEX_VERSION}: rebuild it "
            "(dmg index build)"
        )
    want = HEADER_SUM_TAG + zlib.crc32(raw_n + raw_header).to_bytes(4, "little")
    if stored_sum != want:
        raise DatabaseError(f"{path}: corrupt index (header checksum mismatch)")
    base = _aligned(len(INDEX_MAGIC) + 8 + n + len(want))
    try:
        return _from_header(path, header, base, size, required, mmap, verify, writable)
    except DatabaseError:
        raise
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        # Valid JSON of the wrong structure: the file is not one we wrote.
        raise DatabaseError(f"{path}: corrupt index header ({type(e).__name__}: {e})") from None


def _from_header(
    path: Path,
    header: dict[str, Any],
    base: int,
    size: int,
    required: Sequence[str],
    mmap: bool,
    verify: bool,
    writable: Sequence[str] = (),
) -> tuple[dict[str, NDArray[Any]], dict[str, Any]]:
    """The arrays and meta described by a parsed ``header`` whose arrays start at ``base``."""
    meta = header["meta"]
    arrays: dict[str, NDArray[Any]] = {}  # np.memmap, or in-memory arrays without mmap
    for e in header["arrays"]:
        dt = np.dtype(e["dtype"])
        if dt.hasobject or dt.itemsize == 0:
            raise DatabaseError(f"{path}: corrupt index (array {e['name']} dtype {dt})")
        shape = tuple(int(x) for x in e["shape"])
        if any(x < 0 for x in shape) or int(e["offset"]) < 0:
            raise DatabaseError(f"{path}: corrupt index (array {e['name']} shape {shape})")
        nbytes = math.prod(shape) * dt.itemsize
        if base + e["offset"] + nbytes > size:
            raise DatabaseError(f"{path}: truncated index (array {e['name']})")
        if nbytes == 0:
            arrays[e["name"]] = np.zeros(shape, dtype=dt)
            continue
        if mmap:
            arrays[e["name"]] = np.memmap(
                path, dtype=dt, mode="c" if e["name"] in writable else "r",
                offset=base + e["offset"], shape=shape,
            )
        else:
            with open(path, "rb") as f:
                f.seek(base + e["offset"])
                arrays[e["name"]] = np.frombuffer(f.read(nbytes), dtype=dt).reshape(shape)
        if verify and _crc32(arrays[e["name"]].data) != int(e["crc32"]):
            raise DatabaseError(f"{path}: corrupt index (array {e['name']} checksum mismatch)")
    missing = [a for a in required if a not in arrays]
    if missing:
        raise DatabaseError(f"{path}: corrupt index (missing arrays {', '.join(missing)})")
    meta["skeleton"]["end_sites"] = [
        [np.nan if x is None else x for x in row] for row in meta["skeleton"]["end_sites"]
    ]
    return arrays, meta


# --------------------------------------------------------------------------------------------
# Cache policy


def source_key(files: Sequence[Path]) -> str:
    """Cache key from the sources' content: size plus the first and last 4 KiB of each file.

    Reading whole files would cost more than loading the index; the head holds the skeleton
    and frame count, the tail the last frames, the size everything in between.
    """
    h = hashlib.sha256(f"v{INDEX_VERSION}".encode())
    for f in files:
        size = f.stat().st_size
        h.update(f"{f.name}\0{size}\0".encode())
        with open(f, "rb") as fh:
            h.update(fh.read(4096))
            if size > 8192:
                fh.seek(-4096, os.SEEK_END)
            h.update(fh.read(4096))
    return h.hexdigest()


def default_cache_dir() -> Path:
    """``index/`` in the cache folder of ``dmg`` (``$DMG_CACHE``, else the user cache folder),
    the same folder :mod:`dmg.io.datasets` unpacks archives into."""
    return dmg_cache_dir() / "index"


def cached_index_path(key: str, cache_dir: str | os.PathLike[str] | None = None) -> Path:
    """Where the index of sources with :func:`source_key` ``key`` is cached."""
    return Path(default_cache_dir() if cache_dir is None else cache_dir) / f"{key[:24]}.dmgidx"
