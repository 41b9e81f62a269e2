"""Worker processes that run synthesis, so concurrent requests use every core.

Synthesis is CPU-bound Python/numpy and holds the GIL, so the gRPC process only validates,
admits and forwards; each worker process (started with ``spawn``) memory-maps the index file
once and then runs one job at a time. Per worker there are two pipes:

- the *job* pipe: the parent sends ``("job", id, kind, keyframes, options, fmt, skeleton)``;
  the worker answers ``("msg", id, bytes)`` per streamed message (already serialized, so the
  parent does not spend its GIL re-encoding frames), ``("error", id, code, field, problem)``
  and finally ``("end", id, info)``;
- the *control* pipe: the parent sends ``("cancel", id)``. A thread in the worker blocks on it
  and sets the ``threading.Event`` that :func:`dmg.synthesis.stream.synthesize` watches, so a
  cancelled or expired call stops within one search iteration; EOF on it (the parent died)
  exits the worker.

In the parent, one reader thread per worker routes job-pipe messages to the job's queue and
puts the worker back on the idle queue when its job ends, also when nobody reads the job any
more (cancelled). A worker that dies (crash, OOM kill) fails only its own job and is replaced.
"""

from __future__ import annotations

import itertools
import logging
import multiprocessing as mp
import os
import queue
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from typing import Any

log = logging.getLogger(__name__)

CHUNK_BYTES = 1 << 20  # USD export chunk size (1 MiB), well under the message size limit
_THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


# --------------------------------------------------------------------------------------------
# Worker side


def _worker_main(index_path: str, slot: int, conn: Connection, ctrl: Connection) -> None:
    import signal

    # The parent decides when workers stop (after draining), not the terminal's signals.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    logging.basicConfig(level=logging.INFO, format=f"%(asctime)s worker{slot} %(message)s")
    from dmg.index import Database

    db = Database.load(index_path)
    try:
        db.prepare()  # the unfiltered kd-tree, so the first request does not pay for it
    except Exception:  # noqa: BLE001 - a worker without a warm tree still works
        log.exception("prewarming the kd-tree failed")
    state = _WorkerState()
    threading.Thread(target=_control_loop, args=(ctrl, state), daemon=True).start()
    conn.send(("ready", os.getpid()))
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        if msg[0] == "exit":
            return
        _, job_id, kind, keyframes, options, fmt, skeleton = msg
        stop = threading.Event()
        with state.lock:
            state.job_id, state.stop = job_id, stop
            if job_id in state.cancelled:
                stop.set()
        try:
            _run_job(db, conn, job_id, kind, keyframes, options, fmt, skeleton, stop)
        except (BrokenPipeError, EOFError, OSError):
            return
        finally:
            with state.lock:
                state.job_id, state.stop = None, None
                state.cancelled.discard(job_id)


@dataclass
class _WorkerState:
    lock: threading.Lock = field(default_factory=threading.Lock)
    job_id: int | None = None
    stop: threading.Event | None = None
    cancelled: set[int] = field(default_factory=set)


def _control_loop(ctrl: Connection, state: _WorkerState) -> None:
    while True:
        try:
            kind, job_id = ctrl.recv()
        except (EOFError, OSError):
            os._exit(0)  # parent is gone: nobody will read our results
        if kind == "cancel":
            with state.lock:
                if state.job_id == job_id and state.stop is not None:
                    state.stop.set()
                else:  # cancel raced ahead of the job message
                    state.cancelled.add(job_id)


def _run_job(
    db: Any,
    conn: Connection,
    job_id: int,
    kind: str,
    keyframes: list[Any],
    options: Any,
    fmt: str,
    skeleton: Any,
    stop: threading.Event,
) -> None:
    import numpy as np

    from dmg import wire as convert
    from dmg.synthesis import RequestError, synthesize
    from dmg.v1 import dmg_pb2 as pb

    t0 = t_last = time.perf_counter()
    info: dict[str, Any] = {"pair_count": 0, "unconnected": [], "frame_count": 0}
    segments = []
    try:
        for seg in synthesize(db, keyframes, options, stop_event=stop, skeleton=skeleton):
            now = time.perf_counter()
            dt, t_last = now - t_last, now
            if stop.is_set():
                break
            info["pair_count"] += 1
            info["frame_count"] += int(seg.motion.num_frames)
            if not seg.connected:
                info["unconnected"].append(int(seg.pair_index))
            if kind == "synthesize":
                out = pb.SynthesizeResponse(pair=convert.pair_to_proto(seg, dt))
            else:
                segments.append(seg)
                out = pb.ExportUsdResponse(
                    progress=pb.ExportProgress(
                        pair_index=int(seg.pair_index),
                        pair_count=len(keyframes) - 1,
                        connected=bool(seg.connected),
                        frame_count=int(seg.motion.num_frames),
                        compute_time_s=dt,
                    )
                )
                convert.diagnostics_to_proto(seg.diagnostics or {}, out.progress.diagnostics)
            conn.send(("msg", job_id, out.SerializeToString()))
        if kind == "export" and not stop.is_set():
            from dmg.io.usd import export_usd_bytes
            from dmg.motion.skeleton import Motion

            motion = Motion(
                skeleton=segments[0].motion.skeleton,
                local_rotations=np.concatenate([s.motion.local_rotations for s in segments]),
                root_positions=np.concatenate([s.motion.root_positions for s in segments]),
                fps=float(db.fps),
                name="synthesized",
            )
            data = export_usd_bytes(motion, fmt=fmt)
            for i in range(0, len(data), CHUNK_BYTES):
                if stop.is_set():
                    break
                chunk = pb.ExportUsdResponse(chunk=data[i : i + CHUNK_BYTES])
                conn.send(("msg", job_id, chunk.SerializeToString()))
            info["byte_count"] = len(data)
    except RequestError as e:
        p = convert.problem_from_request_error(e)
        conn.send(("error", job_id, p.code.name, p.field, p.problem))
    except (BrokenPipeError, EOFError):
        raise
    except Exception as e:  # noqa: BLE001 - one failing request must not take the worker down
        log.exception("job %d failed", job_id)
        conn.send(("error", job_id, "INTERNAL", "", f"{type(e).__name__}: {e}"))
    info["stopped"] = stop.is_set()
    info["compute_time_s"] = time.perf_counter() - t0
    conn.send(("end", job_id, info))


# --------------------------------------------------------------------------------------------
# Parent side


class WorkerCrashed(RuntimeError):
    """The worker process running a job died."""


@dataclass
class Job:
    """One request's run on a worker. Iterate :meth:`events` for its messages."""

    id: int
    worker: _Worker
    queue_time_s: float
    events_q: queue.Queue[tuple[Any, ...]] = field(default_factory=queue.Queue)
    cancel_time: float | None = None
    end_time: float | None = None
    done: threading.Event = field(default_factory=threading.Event)

    def cancel(self) -> None:
        """Ask the worker to stop this job (idempotent, safe from any thread)."""
        if self.done.is_set() or self.cancel_time is not None:
            return
        self.cancel_time = time.perf_counter()
        self.worker.send_control(("cancel", self.id))

    def events(self, poll_s: float = 0.05) -> Iterator[tuple[Any, ...]]:
        """Yield ``("msg", bytes)``, ``("error", code, field, problem)``, ``("end", info)``;
        raises :class:`WorkerCrashed` if the worker died. Stops after ``end``."""
        while True:
            try:
                ev = self.events_q.get(timeout=poll_s)
            except queue.Empty:
                continue
            if ev[0] == "crashed":
                raise WorkerCrashed(ev[1])
            yield ev
            if ev[0] == "end":
                return


class _Worker:
    def __init__(self, pool: WorkerPool, slot: int) -> None:
        self.pool = pool
        self.slot = slot
        ctx = mp.get_context("spawn")
        self.conn, child_conn = ctx.Pipe(duplex=True)
        self.ctrl, child_ctrl = ctx.Pipe(duplex=False)[::-1]  # parent writes, child reads
        self.proc = ctx.Process(
            target=_worker_main,
            args=(pool.index_path, slot, child_conn, child_ctrl),
            name=f"dmg-worker-{slot}",
            daemon=True,
        )
        self.proc.start()
        child_conn.close()
        child_ctrl.close()
        self.job: Job | None = None
        self.ready = threading.Event()
        self._send_lock = threading.Lock()
        self.reader = threading.Thread(
            target=self._read_loop, name=f"dmg-reader-{slot}", daemon=True
        )
        self.reader.start()

    @property
    def pid(self) -> int | None:
        return self.proc.pid

    def send_control(self, msg: tuple[Any, ...]) -> None:
        try:
            with self._send_lock:
                self.ctrl.send(msg)
        except (BrokenPipeError, OSError):
            pass  # the worker is gone; the reader reports the crash

    def start_job(
        self, job: Job, kind: str, keyframes: Any, options: Any, fmt: str, skeleton: Any
    ) -> None:
        self.job = job
        self.conn.send(("job", job.id, kind, keyframes, options, fmt, skeleton))

    def _read_loop(self) -> None:
        while True:
            try:
                msg = self.conn.recv()
            except (EOFError, OSError):
                break
            kind = msg[0]
            if kind == "ready":
                log.info("worker %d ready (pid %d)", self.slot, msg[1])
                self.ready.set()
                self.pool._release(self)
                continue
            job = self.job
            if job is None or msg[1] != job.id:
                continue
            if kind == "end":
                job.end_time = time.perf_counter()
                job.events_q.put(("end", msg[2]))
                job.done.set()
                self.job = None
                self.pool._job_finished(job, msg[2])
                self.pool._release(self)
            else:
                job.events_q.put((kind, *msg[2:]))
        # The pipe closed: an orderly exit, or the process died.
        job, self.job = self.job, None
        self.proc.join(timeout=1.0)
        code = self.proc.exitcode
        if job is not None:
            job.events_q.put(("crashed", f"worker process {self.pid} died (exit code {code})"))
            job.done.set()
        self.pool._worker_died(self, code)

    def close(self, timeout: float) -> None:
        try:
            with self._send_lock:
                self.conn.send(("exit",))
        except (BrokenPipeError, OSError):
            pass
        self.proc.join(timeout)
        if self.proc.is_alive():
            self.proc.terminate()
            self.proc.join(1.0)
        self.conn.close()
        self.ctrl.close()


class WorkerPool:
    """``n`` worker processes over one index file.

    ``submit`` blocks until a worker is idle (polling ``is_active`` so an abandoned caller
    gives up), starts the job and returns it. ``stats()`` reports what tests and benchmarks
    need: stop latencies of cancelled jobs, restarts, busy workers.
    """

    def __init__(self, index_path: str, n: int) -> None:
        self.index_path = str(index_path)
        self.n = max(1, int(n))
        self._idle: queue.Queue[_Worker] = queue.Queue()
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
            self.workers = [_Worker(self, i) for i in range(self.n)]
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
        self,
        kind: str,
        keyframes: Any,
        options: Any,
        fmt: str = "",
        skeleton: Any = None,
        is_active: Callable[[], bool] = lambda: True,
    ) -> Job | None:
        """Start a job on the next idle worker; None if ``is_active()`` turned false first."""
        t0 = time.perf_counter()
        while True:
            if self._closing:
                raise RuntimeError("worker pool is shutting down")
            try:
                w = self._idle.get(timeout=0.05)
            except queue.Empty:
                if not is_active():
                    return None
                continue
            if w.job is not None or not w.proc.is_alive():
                continue  # stale entry (worker died while idle)
            break
        job = Job(id=next(self._ids), worker=w, queue_time_s=time.perf_counter() - t0)
        try:
            w.start_job(job, kind, keyframes, options, fmt, skeleton)
        except (BrokenPipeError, OSError) as e:
            raise WorkerCrashed(f"worker {w.slot} is gone: {e}") from None
        return job

    def _release(self, w: _Worker) -> None:
        if not self._closing:
            self._idle.put(w)

    def _job_finished(self, job: Job, info: dict[str, Any]) -> None:
        with self._lock:
            self.jobs_done += 1
            if job.cancel_time is not None and job.end_time is not None:
                self.stop_latencies_s.append(job.end_time - job.cancel_time)

    def _worker_died(self, w: _Worker, code: int | None) -> None:
        if self._closing:
            return
        log.error(
            "worker %d (pid %s) died with exit code %s; starting a new one", w.slot, w.pid, code
        )
        with self._lock:
            self.restarts += 1
            nw = _Worker(self, w.slot)
            self.workers[w.slot] = nw

    def stats(self) -> dict[str, Any]:
        with self._lock:
            return {
                "workers": self.n,
                "busy": sum(w.job is not None for w in self.workers),
                "restarts": self.restarts,
                "jobs_done": self.jobs_done,
                "stop_latencies_s": list(self.stop_latencies_s),
                "pids": [w.pid for w in self.workers],
            }

    def close(self, timeout: float = 5.0) -> None:
        self._closing = True
        for w in list(self.workers):
            w.close(timeout)
