"""Building the store from motion files: discovery, the parallel per-file ingest (parse, FK,
features, contacts in worker processes) and the concatenation into one array per attribute.

Clips must share one joint topology, root and frame rate; bone-length variants of it
(several actors) become rows of ``offsets`` with a per-frame ``skeleton_ids``.
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import logging
import multiprocessing
import multiprocessing.forkserver
import os
import signal
import sys
import tempfile
import threading
import time
from collections.abc import Iterable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from dmg.index.errors import DatabaseError
from dmg.index.fileformat import INDEX_VERSION
from dmg.index.labels import BandaiCfg, clip_labels
from dmg.index.spill import Spilled, spill, unspill
from dmg.io import bvh, load_motion, numparse
from dmg.motion import contacts
from dmg.motion import features as feat
from dmg.motion.contacts import detect_contacts
from dmg.motion.jit import Kernel
from dmg.motion.rigmap import joint_roles_of
from dmg.motion.roles import JointRoles, leg_length
from dmg.motion.skeleton import Motion, Skeleton, SourceUnits

if TYPE_CHECKING:  # store imports rigs, which imports this module
    from dmg.index.store import ClipStore

log = logging.getLogger(__name__)

SOURCE_SUFFIXES = (".bvh", ".amc")

# A skeleton topology: (joint names and parents, motion root).
_Topology = tuple[tuple[tuple[str, ...], tuple[int, ...]], int]


def find_sources(paths: Iterable[str | os.PathLike[str]]) -> list[Path]:
    """Motion files among ``paths`` (files, or folders searched recursively, not into
    symbolic links to folders), resolved, sorted, unique."""
    out: set[str] = set()
    for p in paths:
        p = os.fspath(p)
        if os.path.isdir(p):
            _find_in(os.path.realpath(p), out)
        elif os.path.isfile(p):
            if os.path.splitext(p)[1].lower() not in SOURCE_SUFFIXES:
                raise DatabaseError(f"{p}: not a motion file (expected .bvh or .amc)")
            out.add(os.path.realpath(p))
        else:
            raise DatabaseError(f"{p}: no such file or folder")
    return sorted(map(Path, out))


def _find_in(folder: str, out: set[str]) -> None:
    """Add the motion files under ``folder`` (resolved) to ``out``, resolved. Only links are
    resolved one by one: ``Path.resolve`` of every file cost a dataset's listing 0.1 s."""
    todo = [folder]
    while todo:
        with os.scandir(todo.pop()) as entries:
            for e in entries:
                if e.is_dir(follow_symlinks=False):
                    todo.append(e.path)
                elif os.path.splitext(e.name)[1].lower() in SOURCE_SUFFIXES:
                    out.add(os.path.realpath(e.path) if e.is_symlink() else e.path)


# --------------------------------------------------------------------------------------------
# Per-clip processing (runs in worker processes)


@dataclass
class Clip:
    """One clip on its way into the store (built in a worker, pickled to the parent)."""

    name: str
    source: str
    labels: dict[str, str]
    fps: float
    skeleton: Skeleton
    lrot: NDArray[np.float32]
    rpos: NDArray[np.float32]
    gpos: NDArray[np.float32]
    units: SourceUnits | None = None
    features: NDArray[np.float32] | None = None
    contacts: NDArray[np.bool_] | None = None


def analyse(
    c: Clip, role_overrides: dict[str, str] | None, roles: JointRoles | None = None,
    features: NDArray[np.float32] | None = None,
) -> Clip:
    """Features and contacts of one clip (in the worker, so the parent only concatenates).
    ``roles``: the clip's joint roles if already found for its topology; ``features``: its
    features if already computed with its neighbours' (:func:`read_clips`)."""
    roles = roles or joint_roles_of(c.skeleton, role_overrides)
    leg = leg_length(c.skeleton.offsets, roles)
    c.features = feat.features(c.gpos, roles, leg) if features is None else features
    c.contacts = detect_contacts(c.gpos, c.fps, roles.contact_joints, leg_length_m=leg)
    return c


@dataclass(frozen=True)
class Skipped:
    """A source file left out of a build, and why (the reader's or the check's message)."""

    source: str
    problem: str


def _load(p: str) -> Motion | Skipped:
    """The file's motion, or why it cannot be indexed. Only picklable plain data crosses
    the process pool: an exception raised in a worker used to break the whole pool."""
    try:
        m = load_motion(p)
    except MemoryError:
        raise
    except Exception as e:  # noqa: BLE001 - any reader failure skips this one file
        msg = str(e) if isinstance(e, ValueError) else f"{type(e).__name__}: {e}"
        return Skipped(p, msg if msg.startswith(p) else f"{p}: {msg}")
    return m


def read_clips(
    paths: list[str], role_overrides: dict[str, str] | None = None
) -> list[Clip | Skipped]:
    """Read a chunk of files and run FK once over all of their frames (FK loops over
    joints, so one call over many clips costs about as much as one call over one).
    A file that cannot be read or analysed comes back as :class:`Skipped` in its place."""
    loaded = [_load(p) for p in paths]
    out: list[Clip | Skipped] = [x for x in loaded if isinstance(x, Skipped)]
    keep = [i for i, x in enumerate(loaded) if not isinstance(x, Skipped)]
    order = {p: n for n, p in enumerate(paths)}
    paths = [paths[i] for i in keep]
    motions = [m for m in loaded if isinstance(m, Motion)]
    by_topo: dict[_Topology, list[int]] = {}
    for i, m in enumerate(motions):
        by_topo.setdefault((m.skeleton.topology_key(), m.skeleton.root), []).append(i)
    # Roles by name matching cost more than a clip's features: once per topology.
    roles_of: dict[int, JointRoles] = {}
    for idx in list(by_topo.values()):
        try:
            r = joint_roles_of(motions[idx[0]].skeleton, role_overrides)
        except ValueError as e:
            out.extend(Skipped(paths[i], f"{paths[i]}: joint roles: {e}") for i in idx)
            for k, v in list(by_topo.items()):
                if v is idx:
                    del by_topo[k]
            continue
        for i in idx:
            roles_of[i] = r
    gpos_of: dict[int, NDArray[np.float32]] = {}
    features_of: dict[int, NDArray[np.float32]] = {}
    for idx in by_topo.values():
        g = fk_positions([motions[i] for i in idx])
        lengths = [motions[i].num_frames for i in idx]
        cuts = np.cumsum(lengths)[:-1]
        # The chunk's features in one pass over its frames too (the same bits per clip).
        f = feat.features_of_clips(
            g, roles_of[idx[0]], [leg_length(motions[i].skeleton.offsets, roles_of[i])
                                  for i in idx], lengths)
        for i, gi, fi in zip(idx, np.split(g, cuts), np.split(f, cuts), strict=True):
            gpos_of[i] = gi
            features_of[i] = fi
    cfg_cache: dict[str, BandaiCfg] = {}
    for i, (p, m) in enumerate(zip(paths, motions, strict=True)):
        if i not in roles_of:
            continue
        try:
            c = analyse(
                Clip(
                    name=m.name,
                    source=p,
                    labels=clip_labels(p, cfg_cache),
                    fps=m.fps,
                    skeleton=m.skeleton,
                    lrot=np.asarray(m.local_rotations, dtype=np.float32),
                    rpos=np.asarray(m.root_positions, dtype=np.float32),
                    gpos=gpos_of[i],
                    units=m.units,
                ),
                role_overrides,
                roles_of[i],
                features_of[i],
            )
        except MemoryError:
            raise
        except Exception as e:  # noqa: BLE001 - one clip's failure skips that clip only
            out.append(Skipped(p, f"{p}: analysis failed ({type(e).__name__}: {e})"))
            continue
        problem = _numbers_problem(c)
        if problem:
            out.append(Skipped(p, f"{p}: {problem}"))
            continue
        out.append(c)
    out.sort(key=lambda x: order[x.source])  # file order, as given
    return out


# A chunk's clips as the pool sends them back: their per-frame arrays concatenated per
# attribute (pickling cost about 25 us an array, five arrays a clip), the clips without them,
# and the clips' frame counts. Clips of one bone-length variant share one Skeleton (pickled
# once). The arrays go through a file in the build's spill folder (:mod:`dmg.index.spill`),
# or through the pipe where no file can be written (a full or read-only temporary folder).
_PACKED = ("lrot", "rpos", "gpos", "features", "contacts")
_Packed = tuple[list["Clip | Skipped"], "dict[str, NDArray[Any]] | Spilled", list[int]]


def _read_packed(paths: list[str], role_overrides: dict[str, str] | None = None,
                 folder: str | None = None) -> _Packed:
    """:func:`read_clips` packed for the trip back to the parent (see :func:`_unpack`), its
    arrays in a new file in the spill folder ``folder`` if given."""
    items = read_clips(paths, role_overrides)
    clips = [c for c in items if isinstance(c, Clip)]
    if not clips:
        return items, {}, []
    lengths = [c.lrot.shape[0] for c in clips]
    parts = {a: [getattr(c, a) for c in clips] for a in _PACKED}
    packed: dict[str, NDArray[Any]] | Spilled = {}
    if folder is not None:
        try:
            packed = spill(parts, folder)
        except OSError as e:
            log.debug("chunk arrays through the pipe: %s", e)
    if not packed:
        packed = {a: np.concatenate(p) for a, p in parts.items()}
    skeletons: dict[tuple[Any, ...], Skeleton] = {}
    for c in clips:
        for a in _PACKED:
            setattr(c, a, None)
        sk = c.skeleton
        key = (sk.names, sk.root, sk.rotation_orders, sk.parents.tobytes(), sk.offsets.tobytes(),
               np.asarray(sk.end_sites).tobytes())
        c.skeleton = skeletons.setdefault(key, c.skeleton)
    return items, packed, lengths


def _unpack(packed: _Packed) -> list[Clip | Skipped]:
    """The clips of :func:`_read_packed`, their arrays views of the chunk's."""
    items, arrays, lengths = packed
    if isinstance(arrays, tuple):
        arrays = unspill(arrays)
    clips = [c for c in items if isinstance(c, Clip)]
    at = 0
    for c, n in zip(clips, lengths, strict=True):
        for a in _PACKED:
            setattr(c, a, arrays[a][at : at + n])
        at += n
    return items


def fk_positions(motions: Sequence[Motion]) -> NDArray[np.float32]:
    """Global joint positions ``(sum F, J, 3) float32`` metres of motions of one topology
    (bone lengths may differ), frames concatenated; float64 inside, the products of
    :func:`dmg.motion.rotations.fk` written out (within 1e-6 m of it; bit-identical to the
    numpy FK this replaced on dataset 2 and CMU).

    A compiled loop over frames and joints (:data:`_FK`): numpy's per-joint passes over
    all frames were 20 % of a build's worker time even joint-major."""
    sk = motions[0].skeleton
    F = sum(m.num_frames for m in motions)
    out = np.empty((F, sk.num_joints, 3), np.float32)
    parents = np.asarray(sk.parents, np.int64)
    at = 0
    for m in motions:
        n = m.num_frames
        _FK(np.ascontiguousarray(m.local_rotations, np.float32),
            np.ascontiguousarray(m.root_positions, np.float64),
            np.ascontiguousarray(m.skeleton.offsets, np.float64), parents, int(m.skeleton.root),
            out[at : at + n])
        at += n
    return out


def _fk_kernel(lrot: Any, rpos: Any, offsets: Any, parents: Any, root: int, gpos: Any) -> None:
    """``gpos (F, J, 3) float32`` from ``lrot (F, J, 4) float32`` w-first, ``rpos (F, 3)``,
    ``offsets (J, 3)`` metres (parents before children). v' = v + 2w (u x v) + 2 u x (u x v),
    u = (x, y, z): :func:`dmg.motion.rotations.rotate` written out."""
    F, J = lrot.shape[0], lrot.shape[1]
    gq = np.empty((J, 4))
    gp = np.empty((J, 3))
    for f in range(F):
        for j in range(J):
            p = parents[j]
            if p < 0:
                for c in range(4):
                    gq[j, c] = lrot[f, j, c]
                if j == root:
                    for c in range(3):
                        gp[j, c] = rpos[f, c]
                else:
                    for c in range(3):
                        gp[j, c] = offsets[j, c]
            else:
                w, x, y, z = gq[p, 0], gq[p, 1], gq[p, 2], gq[p, 3]
                bw = np.float64(lrot[f, j, 0])
                bx = np.float64(lrot[f, j, 1])
                by = np.float64(lrot[f, j, 2])
                bz = np.float64(lrot[f, j, 3])
                vx, vy, vz = offsets[j, 0], offsets[j, 1], offsets[j, 2]
                if j == root:
                    vx, vy, vz = rpos[f, 0], rpos[f, 1], rpos[f, 2]
                tx = 2.0 * (y * vz - z * vy)
                ty = 2.0 * (z * vx - x * vz)
                tz = 2.0 * (x * vy - y * vx)
                gp[j, 0] = vx + w * tx + (y * tz - z * ty) + gp[p, 0]
                gp[j, 1] = vy + w * ty + (z * tx - x * tz) + gp[p, 1]
                gp[j, 2] = vz + w * tz + (x * ty - y * tx) + gp[p, 2]
                gq[j, 0] = w * bw - x * bx - y * by - z * bz
                gq[j, 1] = w * bx + x * bw + y * bz - z * by
                gq[j, 2] = w * by - x * bz + y * bw + z * bx
                gq[j, 3] = w * bz + x * by - y * bx + z * bw
            for c in range(3):
                gpos[f, j, c] = gp[j, c]


# Inputs read-only (a writable array passes too): they may be an index's memory map.
_FK = Kernel(_fk_kernel, lambda t: t.none(
    t.Array(t.float32, 3, "C", readonly=True), t.Array(t.float64, 2, "C", readonly=True),
    t.Array(t.float64, 2, "C", readonly=True), t.Array(t.int64, 1, "C", readonly=True), t.int64,
    t.Array(t.float32, 3, "C")))


def warm() -> None:
    """Compile (or load) the build's kernels in this process: the BVH reader's (MOTION text,
    Euler angles), FK and the contacts (see :mod:`dmg.index.warm`)."""
    bvh.warm()
    _FK.compiled()
    contacts.warm()


def _numbers_problem(c: Clip) -> str:
    """Why a clip's arrays cannot be indexed (non-finite or degenerate), or ``""``."""
    for what, a in (("positions", c.gpos), ("features", c.features), ("rotations", c.lrot),
                    ("root positions", c.rpos)):
        if a is not None and not np.all(np.isfinite(a)):
            return f"non-finite {what} after forward kinematics (values out of range)"
    return ""


def _watch_parent(parent_pid: int) -> None:
    """Pool initializer: the worker exits when the building process dies, even by kill -9
    (the pool's own shutdown never runs then, and workers lived on under PID 1).

    Linux: ``PR_SET_PDEATHSIG`` kills the worker when its parent (the fork server) exits;
    everywhere: a daemon thread polls that ``parent_pid`` (the building process) still
    exists, every 0.2 s."""
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)

    def watch() -> None:
        while True:
            time.sleep(0.2)
            try:
                os.kill(parent_pid, 0)
            except ProcessLookupError:
                os._exit(1)
            except PermissionError:  # pid reused by another user's process: gone too
                os._exit(1)

    threading.Thread(target=watch, name="dmg-parent-watch", daemon=True).start()


_PR_SET_PDEATHSIG = 1


def _worker_pid(_: object = None) -> int:
    """The pid of the worker that runs it (tests of the pool's lifetime)."""
    time.sleep(0.05)
    return os.getpid()


def _pool_context() -> multiprocessing.context.BaseContext:
    """How the pool's workers start: forked from this process when it runs no other Python
    thread (Linux), else from a clean fork server.

    A fork starts a worker in milliseconds, with this process's imports. It is safe only
    while no other thread can hold a lock the child inherits: a caller such as a test runner
    or a server runs threads (gRPC, pool managers), and a forked child inherits their objects
    without the threads, so a finalizer that joins one spins forever. Such a caller gets the
    fork server: it imports numpy/scipy/dmg and loads the build's kernels once for all
    workers, which takes most of a second before the first one starts. (The other threads
    a fork here may copy are BLAS's own, which re-initialize in the child.)"""
    if sys.platform.startswith("linux") and threading.active_count() == 1:
        return multiprocessing.get_context("fork")
    if "forkserver" not in multiprocessing.get_all_start_methods():
        return multiprocessing.get_context("spawn")
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload([__name__, "dmg.index.warm"])
    return ctx


def _start_worker(parent_pid: int) -> None:
    """Pool initializer: default signal handlers (a forked worker inherits its parent's, a
    server's SIGTERM handler would keep it alive), exit with the building process
    (:func:`_watch_parent`), and the build's kernels loaded (a forked worker has none yet)."""
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    _watch_parent(parent_pid)
    switch = _hugepage_switch()  # a build's worker: see small_pages()
    if switch is not None:
        switch(False)
    warm()


def _hugepage_switch() -> Any:
    """numpy's switch for ``madvise(MADV_HUGEPAGE)`` on its large allocations
    (``_set_madvise_hugepage``; ``numpy._core`` from numpy 2), or ``None``."""
    core = getattr(np, "_core", None)
    multiarray = getattr(core, "multiarray", None) if core is not None else None
    if multiarray is None:
        with contextlib.suppress(ImportError, AttributeError):
            multiarray = np.core.multiarray
    return getattr(multiarray, "_set_madvise_hugepage", None)


@contextlib.contextmanager
def small_pages() -> Iterator[None]:
    """A build's own numpy arrays on ordinary 4 KiB pages, numpy's default restored after.

    numpy asks Linux for transparent huge pages on every array of 4 MiB or more. Where the
    kernel's THP ``defrag`` setting is ``madvise`` (this VM, and many distributions' default)
    and no free 2 MiB page is at hand, the fault stalls on a synchronous compaction instead of
    falling back (numpy issue 31590): touching a fresh 100 MB array took 0.18 s, against
    0.036 s on small pages. A build writes each of its large arrays once and streams them to
    the file, so it gains nothing from huge pages' fewer TLB misses: off, a dataset-2 build
    took 2.73-2.87 s against 2.87-3.12 s (four alternated runs each). Forked workers inherit
    the setting; fork-server workers set it in :func:`_start_worker`."""
    switch = _hugepage_switch()
    if switch is None:
        yield
        return
    before = switch(False)
    try:
        yield
    finally:
        switch(bool(before))


@contextlib.contextmanager
def worker_pool(workers: int | None = None) -> Iterator[ProcessPoolExecutor | None]:
    """The build's worker processes (``workers``, default one per CPU), started now, so
    that they get ready while the caller still looks for the files; ``None`` (no pool)
    for one worker."""
    n = workers or os.cpu_count() or 1
    if n <= 1:
        yield None
        return
    ctx = _pool_context()
    with ProcessPoolExecutor(max_workers=n, mp_context=ctx, initializer=_start_worker,
                             initargs=(os.getpid(),)) as ex:
        if isinstance(ctx, multiprocessing.context.ForkContext):
            ex.submit(int)  # forks every worker now, before this process starts any thread
        elif isinstance(ctx, multiprocessing.context.ForkServerContext):
            multiprocessing.forkserver.ensure_running()  # boots while the files are found
        yield ex


def ingest(
    files: Sequence[Path],
    *,
    progress: bool = True,
    workers: int | None = None,
    role_overrides: dict[str, str] | None = None,
    pool: ProcessPoolExecutor | None = None,
) -> tuple[list[Clip], list[Skipped]]:
    """Every file read and analysed, in ``files`` order, and the files that could not be
    (malformed, out-of-range numbers, joints without roles), each with its problem. Over
    ``pool``, or a :func:`worker_pool` of ``workers`` processes started here (default: one
    per CPU). Files go out in chunks of up to 64 (about four per worker at least) so FK runs
    over many clips at once and the pool's per-task cost is paid rarely."""
    workers = workers or min(len(files), os.cpu_count() or 1)
    names = [str(f) for f in files]
    chunk = max(1, min(64, len(names) // (4 * workers) or 1))
    chunks = [names[i : i + chunk] for i in range(0, len(names), chunk)]
    results: list[Clip | Skipped] = []
    with contextlib.ExitStack() as stack:
        if workers > 1 and len(chunks) > 1 and pool is None:
            pool = stack.enter_context(worker_pool(workers))  # before tqdm's thread
        bar = stack.enter_context(tqdm(total=len(files), unit="file", desc="indexing",
                                       dynamic_ncols=True)) if progress else None
        if workers > 1 and len(chunks) > 1 and pool is not None:
            folder: str | None = None
            try:
                folder = stack.enter_context(tempfile.TemporaryDirectory(prefix="dmg-build-"))
            except OSError as e:  # no writable temporary folder: chunks through the pipe
                log.debug("no spill folder: %s", e)
            work = functools.partial(_read_packed, role_overrides=role_overrides, folder=folder)
            for packed in pool.map(work, chunks):
                part = _unpack(packed)
                results.extend(part)
                if bar is not None:
                    bar.update(len(part))
        else:
            if sum(f.stat().st_size for f in files) >= numparse.WORTH_BYTES:
                warm()  # as the pool's workers do (_start_worker)
            for c in chunks:
                results.extend(read_clips(c, role_overrides))
                if bar is not None:
                    bar.update(len(c))
    clips = [c for c in results if isinstance(c, Clip)]
    skipped = [c for c in results if isinstance(c, Skipped)]
    return clips, skipped


def clips_from_motions(
    motions: Sequence[Motion], role_overrides: dict[str, str] | None = None
) -> list[Clip]:
    """Motions already in memory (tests, USD sources, augmented data) as analysed clips."""
    clips = []
    for m in motions:
        check_motion_numbers(m)
        _, gpos = m.fk()
        clip = Clip(
            m.name,
            m.source,
            dict(m.labels),
            m.fps,
            m.skeleton,
            np.asarray(m.local_rotations, np.float32),
            np.asarray(m.root_positions, np.float32),
            gpos.astype(np.float32),
            m.units,
        )
        try:
            clips.append(analyse(clip, role_overrides))
        except ValueError as e:
            raise DatabaseError(f"{m.source or m.name}: {e}") from None
        problem = _numbers_problem(clips[-1])
        if problem:
            raise DatabaseError(f"{m.source or m.name}: {problem}")
    return clips


def check_motion_numbers(m: Motion) -> None:
    """:class:`DatabaseError` for a motion in memory whose numbers cannot be indexed."""
    where = m.source or m.name
    if not (np.isfinite(m.fps) and 1.0 <= m.fps <= 1000.0):
        raise DatabaseError(f"{where}: frame rate {m.fps} is outside [1, 1000]")
    for what, a in (("root positions", m.root_positions), ("rotations", m.local_rotations),
                    ("offsets", m.skeleton.offsets)):
        a = np.asarray(a, np.float64)
        if not np.all(np.isfinite(a)) or (a.size and np.abs(a).max() > 1e4):
            raise DatabaseError(f"{where}: {what} are not finite or beyond 10 km")


# --------------------------------------------------------------------------------------------
# Extending a store (``dmg index add``)


def store_roles(store: ClipStore) -> dict[str, str]:
    """The store's joint roles as overrides (role -> joint name), so clips added to it are
    analysed with the roles its own clips were."""
    return {r: store.skeleton.names[j] for r, j in store.roles.as_dict().items()}


def store_clips(store: ClipStore) -> list[Clip]:
    """The store's clips as :class:`Clip` s whose arrays are views of its arrays (slices of
    the memory map: nothing is read or copied until written), in store order."""
    u = store.meta.get("source_units")
    units = None if u is None else SourceUnits(**u)
    out = []
    for i, name in enumerate(store.clip_names):
        a, b = int(store.clip_starts[i]), int(store.clip_stops[i])
        out.append(Clip(
            name=name, source=store.clip_sources[i], labels=store.clip_labels[i],
            fps=store.fps, skeleton=store.skeleton_of(a), lrot=store.local_rotations[a:b],
            rpos=store.root_positions[a:b], gpos=store.global_positions[a:b], units=units,
            features=store.features[a:b], contacts=store.contacts[a:b],
        ))
    return out


def extend_parts(
    store: ClipStore, clips: list[Clip]
) -> tuple[dict[str, list[NDArray[Any]]], dict[str, Any]]:
    """:func:`assemble_parts` of the store's clips followed by ``clips`` (new, analysed):
    the arrays a build of the old and new sources in that order would make.

    Raises :class:`DatabaseError` for a new clip whose name is already in the store (or in
    ``clips`` twice), and, from the assembly, one that does not fit the store (skeleton,
    root, frame rate)."""
    have = {n: src for n, src in zip(store.clip_names, store.clip_sources, strict=True)}
    # A store built from same-stem files holds folder/stem names: the stem is taken too.
    have.update({n.rsplit("/", 1)[-1]: src for n, src in list(have.items())})
    for c in clips:
        if c.name in have:
            raise DatabaseError(
                f"{c.source}: clip {c.name!r} is already in the index (from {have[c.name]}); "
                "rename the file or build a new index"
            )
        have[c.name] = c.source
    return assemble_parts(store_clips(store) + clips, store_roles(store))


# --------------------------------------------------------------------------------------------
# Concatenation


def assemble(
    clips: list[Clip], role_overrides: dict[str, str] | None = None
) -> tuple[dict[str, NDArray[Any]], dict[str, Any]]:
    """The store's ``(arrays, meta)`` from analysed clips (see :mod:`dmg.index.store`)."""
    parts, meta = assemble_parts(clips, role_overrides)
    return {k: np.concatenate(v) for k, v in parts.items()}, meta


def assemble_parts(
    clips: list[Clip], role_overrides: dict[str, str] | None = None
) -> tuple[dict[str, list[NDArray[Any]]], dict[str, Any]]:
    """:func:`assemble` with each array left as its parts (per clip), so that a caller can
    stream them into an index file (:func:`dmg.index.fileformat.write_index`) without
    holding the concatenation."""
    if not clips:
        raise DatabaseError("no clips to index")
    ref = clips[0].skeleton
    topo = ref.topology_key()
    for c in clips[1:]:
        if c.skeleton.topology_key() != topo:
            raise DatabaseError(
                f"{c.source}: joint topology differs from {clips[0].source} "
                f"({c.skeleton.num_joints} vs {ref.num_joints} joints); "
                "build one index per skeleton"
            )
        if c.skeleton.root != ref.root:
            raise DatabaseError(f"{c.source}: motion root differs from {clips[0].source}")
    fps = clips[0].fps
    for c in clips:
        if abs(c.fps - fps) > 1e-3 * fps:
            raise DatabaseError(f"{c.source}: {c.fps:.4g} fps, but the database is {fps:.4g} fps")
    names = [c.name for c in clips]
    if len(set(names)) != len(names):
        # Same stem in different folders: qualify with the folder name.
        names = [f"{Path(c.source).parent.name}/{c.name}" for c in clips]
    try:
        roles = joint_roles_of(ref, role_overrides)
    except ValueError as e:
        raise DatabaseError(f"{clips[0].source}: joint roles: {e}") from None

    # Bone-length variants: offsets except the root's (its rest translation is unused,
    # the animated root_positions replace it) rounded to 0.1 mm.
    variant_keys: dict[bytes, int] = {}
    variant_offsets: list[NDArray[np.float64]] = []
    clip_variant = np.empty(len(clips), dtype=np.int16)
    for i, c in enumerate(clips):
        off = c.skeleton.offsets.copy()
        off[ref.root] = 0.0
        k = np.round(off, 4).tobytes()
        if k not in variant_keys:
            variant_keys[k] = len(variant_offsets)
            variant_offsets.append(c.skeleton.offsets)
        clip_variant[i] = variant_keys[k]
    offsets = np.stack(variant_offsets)
    legs = np.array([leg_length(o, roles) for o in offsets])

    lengths = np.array([c.lrot.shape[0] for c in clips], dtype=np.int64)
    stops = np.cumsum(lengths)
    starts = stops - lengths
    arrays: dict[str, list[NDArray[Any]]] = {
        "local_rotations": [c.lrot for c in clips],
        "root_positions": [c.rpos for c in clips],
        "global_positions": [c.gpos for c in clips],
        "features": [_analysed(c.features, c) for c in clips],
        "contacts": [_analysed(c.contacts, c) for c in clips],
        "clip_starts": [starts],
        "clip_stops": [stops],
        "clip_ids": [np.repeat(np.arange(len(clips), dtype=np.int32), lengths)],
        "skeleton_ids": [np.repeat(clip_variant, lengths)],
        "offsets": [offsets],
        "leg_lengths": [legs],
    }
    units = clips[0].units
    ref_ends = ref.end_sites
    assert ref_ends is not None  # Skeleton.__post_init__ fills None with NaN
    meta = {
        "version": INDEX_VERSION,
        "fps": fps,
        "clip_names": names,
        "clip_sources": [c.source for c in clips],
        "clip_labels": [c.labels for c in clips],
        "skeleton": {
            "names": list(ref.names),
            "parents": [int(p) for p in ref.parents],
            "root": ref.root,
            "end_sites": np.nan_to_num(ref_ends, nan=np.nan).tolist(),
            "rotation_orders": list(ref.rotation_orders) if ref.rotation_orders else None,
        },
        "roles": roles.as_dict(),
        "source_units": None
        if units is None
        else {
            "metres_per_unit": units.metres_per_unit,
            "angles": units.angles,
            "up": units.up,
            "format": units.format,
        },
    }
    return arrays, meta


def _analysed(x: NDArray[Any] | None, c: Clip) -> NDArray[Any]:
    if x is None:
        raise DatabaseError(f"{c.source}: clip was not analysed (no features or contacts)")
    return x
