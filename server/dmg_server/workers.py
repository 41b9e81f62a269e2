"""Worker processes that run synthesis, so concurrent requests use every core.

Synthesis is CPU-bound Python/numpy and holds the GIL, so the gRPC process only validates,
admits and forwards; each worker process (started with ``spawn``) memory-maps the index file
once and then runs one job at a time. Per worker there are two pipes:

- the *job* pipe: the parent sends :class:`StartJob` (a :class:`SynthesizeJob` or an
  :class:`ExportJob`); the worker answers :class:`Streamed` per response message (already
  serialized, so the parent does not spend its GIL re-encoding frames), :class:`Failed` if the
  job fails, and finally :class:`Done` with the job's :class:`JobSummary`;
- the *control* pipe: the parent sends :class:`Cancel`. A thread in the worker blocks on it
  and sets the ``threading.Event`` that :func:`dmg.synthesis.stream.synthesize` watches, so a
  cancelled or expired call stops within one search iteration; EOF on it (the parent died)
  exits the worker.

In the parent, one reader thread per worker routes job-pipe messages to the job's queue and
puts the worker back among the idle ones once its job ended and it freed the job's memory
(:class:`Trimmed`), also when nobody reads the job any
more (cancelled). A worker that dies (crash, OOM kill) fails only its own job and is replaced.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import functools
import gc
import itertools
import logging
import multiprocessing as mp
import os
import queue
import signal
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from typing import Any, NoReturn, TypedDict

import numpy as np

from dmg import wire
from dmg.index import Database
from dmg.index.store import STORE_ARRAYS
from dmg.io.usd import export_usd_bytes
from dmg.motion.skeleton import Skeleton
from dmg.synthesis import (
    Keyframe,
    RequestError,
    Segment,
    SynthesisOptions,
    concatenate,
    rig,
    synthesize,
)
from dmg.synthesis.search import prepare_search
from dmg.v1 import dmg_pb2 as pb

log = logging.getLogger(__name__)

RECYCLE_IDLE_S = 2.0  # idle this long and still large: the worker is replaced (recycle_bytes)
CHUNK_BYTES = 1 << 20  # USD export chunk size (1 MiB), well under the message size limit
PAGE_BYTES = 4096
# Index bytes a worker pages in at start (touch_index_pages): every array of dataset 2
# (~220 MB); a 10 M-frame index beyond it is paged in by its jobs.
WARM_TOUCH_BYTES = 1 << 30
_THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


# --------------------------------------------------------------------------------------------
# Messages (pickled over the pipes)


@dataclass(frozen=True)
class SynthesizeJob:
    """Stream the frames of every pair (``SynthesizeResponse.pair``), or of ``pairs`` only
    (the others are in the server's pair cache). ``cache``: also send each pair's message
    as the cache keeps it (:attr:`Streamed.cached`)."""

    keyframes: list[Keyframe]
    options: SynthesisOptions
    skeleton: Skeleton | None
    joint_map: dict[str, Any] | None = None  # role overrides of `skeleton` (rigmap)
    pairs: tuple[int, ...] | None = None
    cache: bool = False


@dataclass(frozen=True)
class ExportJob:
    """Stream progress per pair, then the UsdSkel file (``fmt`` "usda" or "usdc") in chunks."""

    keyframes: list[Keyframe]
    options: SynthesisOptions
    skeleton: Skeleton | None
    fmt: str
    joint_map: dict[str, Any] | None = None


JobSpec = SynthesizeJob | ExportJob


@dataclass(frozen=True)
class StartJob:
    """Parent -> worker (job pipe): run ``spec`` as job ``job_id``."""

    job_id: int
    spec: JobSpec


@dataclass(frozen=True)
class Exit:
    """Parent -> worker (job pipe): stop after the current job."""


@dataclass(frozen=True)
class Cancel:
    """Parent -> worker (control pipe): stop job ``job_id`` within one search iteration."""

    job_id: int


@dataclass(frozen=True)
class Ready:
    """Worker -> parent: the index is mapped and a warm-up synthesis ran (``warmup_ms``
    milliseconds, 0 if it failed or was off), jobs may come. ``base_anon_bytes``: its private
    memory before the warm-up, what the memory a job keeps is measured from."""

    pid: int
    warmup_ms: float = 0.0
    base_anon_bytes: int = 0  # private memory before the warm-up (0: not known)


@dataclass(frozen=True)
class Streamed:
    """Worker -> parent: one response message of the job, already serialized (so the parent
    does not spend its GIL re-encoding frames). For a pair (a Synthesize job's pair or an
    ExportUsd job's progress): ``pair_index``, ``connected``, ``frames`` (frames it adds),
    ``compute_s``, the seconds it took, and, when a Synthesize job asked for it, ``cached``:
    the same message as the pair cache serves it (``cached`` set, compute time 0).
    ``pair_index`` is -1 for the other messages (header, summary, file chunks).
    """

    job_id: int
    data: bytes
    pair_index: int = -1
    connected: bool = False
    frames: int = 0
    cached: bytes | None = None
    compute_s: float = 0.0


@dataclass(frozen=True)
class Failed:
    """Worker -> parent: the job failed; ``code`` a ``grpc.StatusCode`` name, ``field`` in
    keys-file spelling (may be empty)."""

    job_id: int
    code: str
    field: str
    problem: str


@dataclass(frozen=True)
class JobSummary:
    """What the summary of a finished job reports. Times in seconds, sizes in bytes."""

    pair_count: int
    unconnected: tuple[int, ...]
    frame_count: int
    compute_time_s: float
    stopped: bool  # cancelled: no summary is sent
    byte_count: int = 0


@dataclass(frozen=True)
class Done:
    """Worker -> parent: the job ended (after any :class:`Failed`)."""

    job_id: int
    summary: JobSummary


@dataclass(frozen=True)
class Trimmed:
    """Worker -> parent, after :class:`Done`: the job's memory is freed (``trim_memory``);
    the worker takes the next job (or is recycled, if it still holds too much)."""

    job_id: int


@dataclass(frozen=True)
class Crashed:
    """Reader thread -> job queue: the worker process died while running the job."""

    reason: str


JobEvent = Streamed | Failed | Done
ToWorker = StartJob | Exit
FromWorker = Ready | Streamed | Failed | Done | Trimmed


# --------------------------------------------------------------------------------------------
# Worker side


def trim_memory(collect: bool = True) -> None:
    """Give freed heap memory back to the OS: a collection (``collect``), then glibc's
    ``malloc_trim(0)`` (a no-op elsewhere; ctypes releases the GIL while it runs). After a
    large job or call, glibc would otherwise keep the freed arenas and the process would stay
    at its peak."""
    if collect:
        gc.collect()
    libc = _libc()
    if libc is not None:
        with contextlib.suppress(Exception):
            libc.malloc_trim(0)


@functools.cache
def _libc() -> ctypes.CDLL | None:
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name or "libc.so.6")
        libc.malloc_trim  # noqa: B018 - glibc only
    except (OSError, AttributeError):
        return None
    return libc


def _worker_main(
    index_path: str, slot: int, conn: Connection, ctrl: Connection, nice: int = 0,
    warm: bool = True,
) -> None:
    # The parent decides when workers stop (after draining), not the terminal's signals.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    if nice > 0:
        with contextlib.suppress(OSError):
            os.nice(nice)  # bulk worker: express jobs and the gRPC process come first
    logging.basicConfig(level=logging.INFO, format=f"%(asctime)s worker{slot} %(message)s")
    # The server verified this file's array checksums before starting the pool; a worker
    # checks only the header sum and the invariants, instead of hashing (and paging in) the
    # whole index again at every start and every recycle.
    db = Database.load(index_path, verify=False)
    try:
        # The unfiltered kd-tree, the search tables and every label's snap thresholds, so
        # the first request does not pay for them.
        prepare_search(db)
    except Exception:  # noqa: BLE001 - a worker without warm tables still works
        log.exception("prewarming the search tables failed")
    if warm:
        try:
            # The rig kernels' machine code first: compiling them into an empty numba cache
            # (a new pod) leaves about 110 MiB of LLVM heap, loading them about 34 MiB; that
            # is the process's, not a job's, and counted in the base it would recycle every
            # new worker after its first job.
            rig.warm()
        except Exception:  # noqa: BLE001 - the first foreign-rig job compiles them instead
            log.exception("compiling the rig kernels failed")
    # What a job leaves behind is measured from here, before the warm-up synthesis, as it
    # was before there was one: the heap a first synthesis keeps counts against --recycle-mb.
    base_anon = anon_rss_bytes(os.getpid()) or 0
    warmup_ms = warm_up(db) if warm else 0.0
    state = _WorkerState()
    threading.Thread(target=_control_loop, args=(ctrl, state), daemon=True).start()
    conn.send(Ready(os.getpid(), warmup_ms, base_anon))
    while True:
        try:
            msg: ToWorker = conn.recv()
        except (EOFError, OSError):
            return
        if isinstance(msg, Exit):
            return
        stop = threading.Event()
        with state.lock:
            state.job_id, state.stop = msg.job_id, stop
            if msg.job_id in state.cancelled:
                stop.set()
        try:
            conn.send(Done(msg.job_id, _run_job(db, conn, msg, stop)))
            trim_memory()  # after Done, so a cancelled job's stop is not delayed by it
            conn.send(Trimmed(msg.job_id))
        except (BrokenPipeError, EOFError, OSError):
            return
        finally:
            with state.lock:
                state.job_id, state.stop = None, None
                state.cancelled.discard(msg.job_id)


def warmup_keys(db: Database) -> list[Keyframe]:
    """Three keys about 1 s apart on the database's longest clip (fewer if it is shorter):
    a small real request that every index has."""
    lengths = db.clip_stops - db.clip_starts
    c = int(lengths.argmax())
    n = int(lengths[c])
    step = max(1, min(round(float(db.fps)), (n - 1) // 2))
    frames = sorted({min(n - 1, i * step) for i in range(3)})
    return [Keyframe(time_s=f / float(db.fps), clip=db.clip_names[c], frame=f) for f in frames]


def touch_index_pages(db: Database, budget_bytes: int = WARM_TOUCH_BYTES) -> int:
    """Read one byte of every page of the memory-mapped per-frame arrays, up to
    ``budget_bytes`` in all (larger arrays are left to fault in on use); bytes touched.

    A fresh process maps the index but has none of its pages in its page table: each page a
    search reads first costs a fault (the file is in the page cache, shared by the workers,
    so this adds no memory, only the mapping). Touched here, sequentially, they cost about
    one millisecond per 10 MB instead of stalling the first jobs."""
    touched = 0
    for name in STORE_ARRAYS:
        a = getattr(db, name, None)
        if not isinstance(a, np.memmap) or not a.flags.c_contiguous:
            continue
        if touched + a.nbytes > budget_bytes:
            continue
        flat = np.asarray(a).reshape(-1).view(np.uint8)
        int(flat[::PAGE_BYTES].sum())  # the read is the point
        touched += a.nbytes
    return touched


def warm_up(db: Database) -> float:
    """Make a fresh worker as fast on its first job as on later ones; milliseconds spent.

    The kd-tree alone is not enough: the first synthesis in a process also pays for numpy and
    scipy code paths run for the first time, the index pages its search touches (mapped on
    first access) and the wire conversion and protobuf encoding of a pair. So a real
    request (:func:`warmup_keys`, default options) runs through the same code a job does,
    its messages encoded and discarded. USD is not loaded: its libraries add about 85 MiB
    of resident memory (38 MiB PSS) to every worker, for the 200 ms of plugin loading a
    worker's first ExportUsd call pays (1.29x its later ones); editors stream Synthesize.
    A failure is logged, never fatal: the worker still serves, only slower on its first
    job."""
    t0 = time.perf_counter()
    try:
        touch_index_pages(db)
        db.prepare()  # built already by the worker; a no-op then
        # The rig path's compiled kernels: loaded from numba's cache (about 0.6 s), or
        # compiled into it (about 8 s with an empty one, as in a new container), here
        # rather than in the first request on an editor's own rig.
        rig.warm()
        keys = warmup_keys(db)
        job = StartJob(0, SynthesizeJob(keys, SynthesisOptions(), None, cache=True))
        if len(keys) >= 2:
            for seg in synthesize(db, keys, job.spec.options):
                _pair_streamed(job, seg, 0.0)  # encoded as a job's, then dropped
    except Exception:  # noqa: BLE001 - a cold worker still works
        log.exception("warm-up failed; the first job on this worker will be slower")
        return 0.0
    return 1000 * (time.perf_counter() - t0)


@dataclass
class _WorkerState:
    lock: threading.Lock = field(default_factory=threading.Lock)
    job_id: int | None = None
    stop: threading.Event | None = None
    cancelled: set[int] = field(default_factory=set)


def _control_loop(ctrl: Connection, state: _WorkerState) -> None:
    while True:
        try:
            msg: Cancel = ctrl.recv()
        except (EOFError, OSError):
            os._exit(0)  # parent is gone: nobody will read our results
        with state.lock:
            if state.job_id == msg.job_id and state.stop is not None:
                state.stop.set()
            else:  # cancel raced ahead of the job message
                state.cancelled.add(msg.job_id)


def _pair_proto(spec: JobSpec, seg: Segment, dt_s: float
                ) -> pb.SynthesizeResponse | pb.ExportUsdResponse:
    if isinstance(spec, SynthesizeJob):
        return pb.SynthesizeResponse(pair=wire.pair_to_proto(seg, dt_s))
    return pb.ExportUsdResponse(
        progress=wire.export_progress_to_proto(seg, len(spec.keyframes) - 1, dt_s)
    )


def mark_cached(msg: pb.SynthesizeResponse) -> pb.SynthesizeResponse:
    """``msg`` (a pair) changed in place to what the pair cache serves: the same frames and
    diagnostics, ``pair_diagnostics.cached`` (and its legacy map entry) set and
    ``compute_time_s`` 0 (the serving call spent none)."""
    msg.pair.pair_diagnostics.cached = True
    msg.pair.diagnostics["cached"].bool_value = True
    msg.pair.compute_time_s = 0.0
    return msg


def _pair_streamed(job: StartJob, seg: Segment, dt_s: float) -> Streamed:
    spec = job.spec
    msg = _pair_proto(spec, seg, dt_s)
    data = msg.SerializeToString()
    cached = None
    if isinstance(msg, pb.SynthesizeResponse) and isinstance(spec, SynthesizeJob) and spec.cache:
        # The cached form re-encodes the same message (no second conversion of the frames).
        cached = mark_cached(msg).SerializeToString()
    # An ExportUsd progress message is a pair too (connected, latency), never cached.
    return Streamed(job.job_id, data, int(seg.pair_index), bool(seg.connected),
                    int(seg.motion.num_frames), cached, dt_s)


def _run_job(db: Database, conn: Connection, job: StartJob, stop: threading.Event) -> JobSummary:
    """Run one job, sending :class:`Streamed` / :class:`Failed` messages; its summary."""
    spec = job.spec
    t0 = t_last = time.perf_counter()
    segments: list[Segment] = []
    byte_count = 0
    try:
        pairs = spec.pairs if isinstance(spec, SynthesizeJob) else None
        for seg in synthesize(db, spec.keyframes, spec.options, stop_event=stop,
                              skeleton=spec.skeleton, joint_map=spec.joint_map,
                              pairs=pairs):
            now = time.perf_counter()
            dt, t_last = now - t_last, now
            if stop.is_set():
                break
            segments.append(seg)
            conn.send(_pair_streamed(job, seg, dt))
        if isinstance(spec, ExportJob) and not stop.is_set():
            data = export_usd_bytes(concatenate(segments), fmt=spec.fmt)
            for i in range(0, len(data), CHUNK_BYTES):
                if stop.is_set():
                    break
                chunk = pb.ExportUsdResponse(chunk=data[i : i + CHUNK_BYTES])
                conn.send(Streamed(job.job_id, chunk.SerializeToString()))
            byte_count = len(data)
    except RequestError as e:
        p = wire.problem_from_request_error(e)
        conn.send(Failed(job.job_id, p.code.name, p.field, p.problem))
    except (BrokenPipeError, EOFError):
        raise
    except Exception:  # noqa: BLE001 - one failing request must not take the worker down
        # The details stay in the log: a status message must not carry exception classes,
        # messages or paths to the caller. The reference ties the two together.
        ref = f"{os.getpid()}-{job.job_id}"
        log.exception("job %d failed (ref %s)", job.job_id, ref)
        conn.send(Failed(job.job_id, "INTERNAL", "", f"internal error (ref {ref})"))
    return JobSummary(
        pair_count=len(segments),
        unconnected=tuple(int(s.pair_index) for s in segments if not s.connected),
        frame_count=sum(int(s.motion.num_frames) for s in segments),
        compute_time_s=time.perf_counter() - t0,
        stopped=stop.is_set(),
        byte_count=byte_count,
    )


# --------------------------------------------------------------------------------------------
# Parent side


class WorkerCrashed(RuntimeError):
    """The worker process running a job died; ``code`` is the ``grpc.StatusCode`` name the
    call should end with (``RESOURCE_EXHAUSTED`` when the pool killed it for its memory)."""

    def __init__(self, reason: str, code: str = "INTERNAL") -> None:
        super().__init__(reason)
        self.code = code


@dataclass
class Job:
    """One request's run on a worker. Iterate :meth:`events` for its messages.

    Flow control: ``events_q`` holds at most one message. The worker's pipe reader blocks on
    it, so while the consumer (the gRPC response stream) has not taken the previous message,
    the reader stops reading the pipe and the worker blocks in its next send: a client that
    stops reading pauses its job instead of making the server buffer the whole response.
    After :meth:`cancel` the reader discards the job's messages, so the worker never stays
    blocked on a pipe nobody reads.
    """

    id: int
    worker: _Worker
    queue_time_s: float
    events_q: queue.Queue[JobEvent | Crashed] = field(default_factory=lambda: queue.Queue(1))
    cancel_time: float | None = None
    end_time: float | None = None
    done: threading.Event = field(default_factory=threading.Event)
    crash: Crashed | None = None
    over_memory: bool = False

    def cancel(self) -> None:
        """Ask the worker to stop this job (idempotent, safe from any thread)."""
        if self.done.is_set() or self.cancel_time is not None:
            return
        self.cancel_time = time.perf_counter()
        self.worker.send_control(Cancel(self.id))

    def deliver(self, ev: JobEvent | Crashed) -> None:
        """Reader side: hand ``ev`` to the consumer, waiting while it holds the previous one;
        dropped once the job is cancelled (nobody will take it)."""
        while True:
            if self.cancel_time is not None and not isinstance(ev, Done | Crashed):
                return
            try:
                self.events_q.put(ev, timeout=0.005)  # short: a cancel frees the worker soon
                return
            except queue.Full:
                if self.cancel_time is not None:
                    return  # the consumer left; `done` / `crash` tell a late one

    def events(
        self, poll_s: float = 0.02, stop: Callable[[], bool] = lambda: False
    ) -> Iterator[JobEvent]:
        """Yield the job's :class:`Streamed`, :class:`Failed` and, last, :class:`Done`
        messages; raises :class:`WorkerCrashed` if the worker died. Returns early once
        ``stop()`` is true."""
        while True:
            try:
                ev = self.events_q.get(timeout=poll_s)
            except queue.Empty:
                if stop():
                    return
                if self.cancel_time is not None and self.done.is_set() and self.events_q.empty():
                    if self.crash is not None:
                        self._raise(self.crash)
                    return  # ended while its last messages were discarded (cancelled)
                continue
            if isinstance(ev, Crashed):
                self._raise(ev)
            yield ev
            if isinstance(ev, Done):
                return

    def _raise(self, ev: Crashed) -> NoReturn:
        if self.over_memory:
            raise WorkerCrashed(ev.reason, "RESOURCE_EXHAUSTED")
        raise WorkerCrashed(ev.reason)


class _Worker:
    def __init__(self, pool: WorkerPool, slot: int) -> None:
        self.pool = pool
        self.slot = slot
        self.express = slot >= pool.n  # reserved for express jobs (see WorkerPool)
        self.recycling = False
        ctx = mp.get_context("spawn")
        self.conn, child_conn = ctx.Pipe(duplex=True)
        self.ctrl, child_ctrl = ctx.Pipe(duplex=False)[::-1]  # parent writes, child reads
        nice = 0 if self.express else pool.bulk_nice
        self.proc = ctx.Process(
            target=_worker_main,
            args=(pool.index_path, slot, child_conn, child_ctrl, nice, pool.warm),
            name=f"dmg-worker-{slot}",
            daemon=True,
        )
        self.proc.start()
        child_conn.close()
        child_ctrl.close()
        self.job: Job | None = None
        self.killed = False
        self.base_anon_bytes = 0  # private memory once ready: what a job's use is measured from
        self.base_rss_bytes = 0  # resident memory once ready, the index map's pages excluded
        self.idle_since = 0.0
        self.idle_checked = False  # its memory was looked at in this idle spell
        self.jobs = 0  # jobs this process finished (benchmarks tell workers apart by it)
        self.warmup_ms = 0.0  # the warm-up synthesis before Ready, milliseconds
        self.ready_at: float | None = None  # time.monotonic() of its Ready
        self.ready = threading.Event()
        self._send_lock = threading.Lock()
        self.reader = threading.Thread(
            target=self._read_loop, name=f"dmg-reader-{slot}", daemon=True
        )
        self.reader.start()

    @property
    def pid(self) -> int | None:
        return self.proc.pid

    def send_control(self, msg: Cancel) -> None:
        try:
            with self._send_lock:
                self.ctrl.send(msg)
        except (BrokenPipeError, OSError):
            pass  # the worker is gone; the reader reports the crash

    def start_job(self, job: Job, spec: JobSpec) -> None:
        self.job = job
        self.conn.send(StartJob(job.id, spec))

    def _read_loop(self) -> None:
        while True:
            try:
                msg: FromWorker = self.conn.recv()
            except (EOFError, OSError):
                break
            if isinstance(msg, Ready):
                log.info("worker %d ready (pid %d, warm-up %.0f ms)", self.slot, msg.pid,
                         msg.warmup_ms)
                self.warmup_ms = msg.warmup_ms
                self.ready_at = time.monotonic()
                self.base_anon_bytes = msg.base_anon_bytes or anon_rss_bytes(msg.pid) or 0
                self.base_rss_bytes = own_rss_bytes(msg.pid, self.pool.index_path) or 0
                self.ready.set()
                self.pool._release(self)
                continue
            if isinstance(msg, Trimmed):
                # Between jobs: free again (released even if the job's consumer is gone),
                # or replaced by a fresh process if its job left it too large.
                if self.pool._should_recycle(self):
                    self.recycle()
                else:
                    self.pool._release(self)
                continue
            job = self.job
            if job is None or msg.job_id != job.id:
                continue
            if isinstance(msg, Done):
                self.jobs += 1
                job.end_time = time.perf_counter()
                self.job = None
                self.pool._job_finished(job)
                job.done.set()
                job.deliver(msg)
                continue
            job.deliver(msg)
        # The pipe closed: an orderly exit, or the process died.
        job, self.job = self.job, None
        self.proc.join(timeout=1.0)
        code = self.proc.exitcode
        if job is not None:
            job.crash = Crashed(f"worker process {self.pid} died (exit code {code})")
            job.done.set()
            job.deliver(job.crash)
        self.pool._worker_died(self, code)

    def recycle(self) -> None:
        """Ask the (idle) worker to exit; the reader sees the pipe close and the pool starts
        a fresh one, so the memory a job left behind goes back to the OS."""
        self.recycling = True
        try:
            with self._send_lock:
                self.conn.send(Exit())
        except (BrokenPipeError, OSError):
            pass

    def kill(self) -> None:
        """SIGKILL the process; the reader sees the pipe close, fails the job, and the pool
        starts a replacement."""
        self.killed = True
        with contextlib.suppress(OSError, AttributeError):
            self.proc.kill()

    def close(self, timeout: float) -> None:
        try:
            with self._send_lock:
                self.conn.send(Exit())
        except (BrokenPipeError, OSError):
            pass
        self.proc.join(timeout)
        if self.proc.is_alive():
            self.proc.kill()  # not terminate(): workers ignore SIGTERM (the parent drains)
            self.proc.join(1.0)
        self.conn.close()
        self.ctrl.close()


def anon_rss_bytes(pid: int | None, entry: str = "RssAnon:") -> int | None:
    """Private resident memory (``RssAnon``) of process ``pid``: the memory-mapped index is
    file-backed and shared by every worker, so it is not counted against a job. ``entry``
    ``"VmRSS:"``: all its resident memory, file-backed pages included."""
    if pid is None:
        return None
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith(entry):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def own_rss_bytes(pid: int | None, shared_path: str) -> int | None:
    """Resident memory of process ``pid`` without the pages of its maps of ``shared_path``
    (the index file): heap, stacks, and the libraries it loaded count; the index's pages,
    shared by every worker through the page cache and dropped by the kernel under pressure,
    do not (with a 10 M-frame index a few queries map in more of them than --recycle-mb).
    From ``/proc/PID/smaps``; None if it cannot be read."""
    if pid is None:
        return None
    shared = os.path.realpath(shared_path)
    total = 0
    in_shared = False
    try:
        with open(f"/proc/{pid}/smaps") as f:
            for line in f:
                if line[0] in "0123456789abcdef":  # a mapping's header: "start-end perms ..."
                    parts = line.rstrip("\n").split(None, 5)
                    path = parts[5].removesuffix(" (deleted)") if len(parts) > 5 else ""
                    in_shared = path == shared
                elif line.startswith("Rss:") and not in_shared:
                    total += int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return total


class PoolStats(TypedDict):
    """A snapshot of the pool: ``stop_latencies_s`` are the seconds from cancel to the end of
    each recent cancelled job; ``pids`` the worker process ids."""

    workers: int
    busy: int
    restarts: int
    jobs_done: int
    stop_latencies_s: list[float]
    pids: list[int | None]
    waiting: int
    killed_overdue: int
    killed_memory: int
    express: int
    recycled: int


class WorkerPool:
    """``n`` worker processes over one index file.

    ``submit`` blocks until a worker is idle (polling ``is_active`` so an abandoned caller
    gives up), starts the job and returns it. ``stats()`` reports what tests and benchmarks
    need: stop latencies of cancelled jobs, restarts, busy workers.

    :meth:`supervise` (called periodically by the server's watchdog) enforces two backstops
    that do not depend on the job cooperating: a cancelled job still running
    ``kill_after_s`` after its cancel gets its worker killed (and replaced), and so does a
    job whose worker's private memory grew by more than ``max_job_bytes``; that job fails
    with RESOURCE_EXHAUSTED.
    """

    def __init__(
        self,
        index_path: str,
        n: int,
        *,
        kill_after_s: float = 2.0,
        max_job_bytes: int | None = None,
        express: int = 0,
        bulk_nice: int = 0,
        recycle_bytes: int | None = None,
        warm: bool = True,
    ) -> None:
        self.index_path = str(index_path)
        self.warm = warm  # each worker runs warm_up() before it reports Ready
        self.n = max(1, int(n))
        self.n_express = max(0, int(express))
        self.bulk_nice = max(0, int(bulk_nice))
        self.kill_after_s = float(kill_after_s)
        self.max_job_bytes = max_job_bytes
        self.recycle_bytes = recycle_bytes
        self.waiting = 0  # callers blocked in submit: the watchdog frees stalled jobs for them
        self.killed_overdue = 0
        self.killed_memory = 0
        self.recycled = 0
        self._last_idle_check = 0.0
        self._idle: list[_Worker] = []
        self._cond = threading.Condition()
        self._queue: deque[tuple[int, bool]] = deque()  # waiting submits: (ticket, express)
        self._tickets = itertools.count(1)
        self._ids = itertools.count(1)
        self._closing = False
        self._lock = threading.Lock()
        self.stop_latencies_s: deque[float] = deque(maxlen=256)
        self.restarts = 0
        self.jobs_done = 0
        saved = {k: os.environ.get(k) for k in _THREAD_ENV}
        # One BLAS thread per worker: the workers are the parallelism.
        for k in _THREAD_ENV:
            os.environ.setdefault(k, "1")
        try:
            self.workers = [_Worker(self, i) for i in range(self.n + self.n_express)]
        finally:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v

    def wait_ready(self, timeout: float | None = None) -> bool:
        deadline = None if timeout is None else time.monotonic() + timeout
        for w in list(self.workers):
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            while not w.ready.wait(0.1 if left is None else min(0.1, left)):
                if not w.proc.is_alive() and not w.ready.is_set():
                    raise RuntimeError(
                        f"worker {w.slot} exited during start-up (exit code {w.proc.exitcode})"
                    )
                if deadline is not None and time.monotonic() >= deadline:
                    return False
        return True

    def submit(
        self, spec: JobSpec, is_active: Callable[[], bool] = lambda: True, express: bool = False
    ) -> Job | None:
        """Start a job on the next idle worker; None if ``is_active()`` turned false first.

        Waiting submits are served in order, express ones (cheap calls, see
        ``Limits.express_budget``) first. An express job takes an idle express worker, else
        any idle worker; any other job only a regular (bulk) worker, so cheap calls never
        queue behind long ones while an express worker is free."""
        t0 = time.perf_counter()
        ticket = (next(self._tickets), express)
        with self._cond:
            self.waiting += 1
            self._queue.append(ticket)
            try:
                while True:
                    if self._closing:
                        raise RuntimeError("worker pool is shutting down")
                    w = self._pick(ticket)
                    if w is not None:
                        break
                    self._cond.wait(0.02)
                    if not is_active():
                        return None
            finally:
                self.waiting -= 1
                self._queue.remove(ticket)
                self._cond.notify_all()
            job = Job(id=next(self._ids), worker=w, queue_time_s=time.perf_counter() - t0)
            w.job = job  # taken before the lock goes: no other submit picks it
        try:
            w.start_job(job, spec)
        except (BrokenPipeError, OSError):
            raise WorkerCrashed(f"worker {w.slot} is gone") from None
        return job

    def _pick(self, ticket: tuple[int, bool]) -> _Worker | None:
        # Under self._cond. The worker for `ticket` if it is its turn, else None.
        self._idle = [w for w in self._idle if w.job is None and w.proc.is_alive()]
        order = [t for t in self._queue if t[1]] + [t for t in self._queue if not t[1]]
        free = list(self._idle)
        for t in order:  # hand idle workers out in queue order; stop at our own ticket
            usable = [w for w in free if t[1] or not w.express]
            if not usable:
                continue
            w = min(usable, key=lambda w: (not w.express) if t[1] else 0)
            if t == ticket:
                self._idle.remove(w)
                return w
            free.remove(w)
        return None

    def _release(self, w: _Worker) -> None:
        if not self._closing:
            with self._cond:
                w.idle_since = time.monotonic()
                w.idle_checked = False
                self._idle.append(w)
                self._cond.notify_all()

    def _recycle_idle(self) -> None:
        # A worker idle for RECYCLE_IDLE_S whose own resident memory (heap and the shared
        # libraries its jobs pulled in, e.g. USD's; not the index map's pages, which every
        # worker shares and the kernel can drop) stays recycle_bytes over its start: replaced
        # by a fresh process while nobody needs it, so memory returns after a busy spell
        # without restarting workers while they are in demand. An idle worker does not grow,
        # so it is looked at once per idle spell (reading smaps costs a few milliseconds).
        now = time.monotonic()
        if self.recycle_bytes is None or self._closing or now - self._last_idle_check < 0.5:
            return
        self._last_idle_check = now
        with self._cond:
            idle = [w for w in self._idle
                    if not w.idle_checked and now - w.idle_since >= RECYCLE_IDLE_S]
        for w in idle:
            w.idle_checked = True
            rss = own_rss_bytes(w.pid, self.index_path)
            if rss is None or rss - w.base_rss_bytes <= self.recycle_bytes:
                continue
            with self._cond:
                if w not in self._idle or w.job is not None:
                    continue
                self._idle.remove(w)
            log.info("worker %d, idle, holds %d MiB over its start: recycling it",
                     w.slot, (rss - w.base_rss_bytes) >> 20)
            with self._lock:
                self.recycled += 1
            w.recycle()

    def _should_recycle(self, w: _Worker) -> bool:
        if self.recycle_bytes is None or self._closing:
            return False
        anon = anon_rss_bytes(w.pid)
        if anon is None or anon - w.base_anon_bytes <= self.recycle_bytes:
            return False
        log.info("worker %d keeps %d MiB over its base after its job: recycling it",
                 w.slot, (anon - w.base_anon_bytes) >> 20)
        with self._lock:
            self.recycled += 1
        return True

    def _job_finished(self, job: Job) -> None:
        with self._lock:
            self.jobs_done += 1
            if job.cancel_time is not None and job.end_time is not None:
                self.stop_latencies_s.append(job.end_time - job.cancel_time)
                # bench/chaos.py reads this line from a dmg-server subprocess.
                log.info("job %d stopped %.1f ms after its cancel", job.id,
                         1000 * (job.end_time - job.cancel_time))

    def _worker_died(self, w: _Worker, code: int | None) -> None:
        if self._closing:
            return
        if w.recycling:
            log.info("worker %d (pid %s) recycled; a fresh one starts", w.slot, w.pid)
        else:
            log.error("worker %d (pid %s) died with exit code %s; starting a new one",
                      w.slot, w.pid, code)
        with self._lock:
            self.restarts += 0 if w.recycling else 1
            nw = _Worker(self, w.slot)
            self.workers[w.slot] = nw

    def supervise(self) -> None:
        """Kill workers whose job ignores its cancel or outgrows the memory limit; recycle
        idle workers that kept too much memory."""
        self._recycle_idle()
        now = time.perf_counter()
        for w in list(self.workers):
            job = w.job
            if job is None or job.done.is_set() or w.killed:
                continue
            if job.cancel_time is not None and now - job.cancel_time > self.kill_after_s:
                log.warning("job %d still runs %.1f s after its cancel: killing worker %d",
                            job.id, now - job.cancel_time, w.slot)
                with self._lock:
                    self.killed_overdue += 1
                w.kill()
                continue
            if self.max_job_bytes is not None:
                anon = anon_rss_bytes(w.pid)
                if anon is not None and anon - w.base_anon_bytes > self.max_job_bytes:
                    log.warning("job %d uses %d MiB over the worker's base: killing worker %d",
                                job.id, (anon - w.base_anon_bytes) >> 20, w.slot)
                    job.over_memory = True
                    with self._lock:
                        self.killed_memory += 1
                    w.kill()

    def stats(self) -> PoolStats:
        with self._lock:
            return {
                "workers": self.n,
                "busy": sum(w.job is not None for w in self.workers),
                "restarts": self.restarts,
                "jobs_done": self.jobs_done,
                "stop_latencies_s": list(self.stop_latencies_s),
                "pids": [w.pid for w in self.workers],
                "waiting": self.waiting,
                "killed_overdue": self.killed_overdue,
                "killed_memory": self.killed_memory,
                "express": self.n_express,
                "recycled": self.recycled,
            }

    def close(self, timeout: float = 5.0) -> None:
        self._closing = True
        busy = [w for w in self.workers if w.job is not None]
        for w in busy:
            assert w.job is not None
            w.job.cancel()  # a job left after the grace period: stop it before waiting
        for w in list(self.workers):
            # A job that ignores its cancel gets the same kill_after_s as under the watchdog.
            w.close(min(timeout, self.kill_after_s) if w in busy else timeout)
