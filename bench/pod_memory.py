"""Memory of one ``dmg-server`` pod: the figures ``deploy/kubernetes/deployment.yaml`` sizes its
requests and limits from.

Starts ``dmg-server --index INDEX --workers N`` as a subprocess on 127.0.0.1 (default the
dataset-2 training index of ``bench/holdout.py``), waits for ``ready``, then reads
``/proc/PID/smaps_rollup`` of the server and of every worker process (its children):

- RSS: resident pages, shared ones (the memory-mapped index, libraries) counted in every
  process that touched them;
- PSS: each shared page divided among the processes sharing it, so the sum over the tree is
  what the processes hold together, each page once; this is close to what the pod's memory
  cgroup is charged (the index's page cache is charged once, to the first process reading
  it);
- USS (Private_Clean + Private_Dirty): what each process holds alone.

Measured at three moments: idle after start, at the peak while ``--calls`` Synthesize calls
run ``--concurrency`` at a time, and idle again after them. Bounded and loopback only.

    python bench/pod_memory.py [--index /tmp/split3/d2_train.dmgidx] [--workers 2]
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # `bench._machine` when run as `python bench/pod_memory.py`

from bench._machine import print_machine  # noqa: E402
from dmg.synthesis import Keyframe, SynthesisOptions  # noqa: E402
from dmg_clients.client import DmgClient  # noqa: E402

MiB = 2**20


def _children(pid: int) -> list[int]:
    try:
        text = Path(f"/proc/{pid}/task/{pid}/children").read_text()
    except OSError:
        return []
    return [int(x) for x in text.split()]


def _tree(pid: int) -> list[int]:
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        todo += _children(p)
    return out


def _rollup(pid: int) -> dict[str, int]:
    """RSS, PSS and USS of ``pid`` in bytes (0s if it is gone)."""
    try:
        text = Path(f"/proc/{pid}/smaps_rollup").read_text()
    except OSError:
        return {"rss": 0, "pss": 0, "uss": 0}

    def kb(key: str) -> int:
        m = re.search(rf"^{key}:\s+(\d+)", text, re.M)
        return int(m.group(1)) * 1024 if m else 0

    return {"rss": kb("Rss"), "pss": kb("Pss"),
            "uss": kb("Private_Clean") + kb("Private_Dirty")}


def snapshot(pid: int) -> list[tuple[int, dict[str, int]]]:
    return [(p, _rollup(p)) for p in _tree(pid)]


def _total(snap: list[tuple[int, dict[str, int]]], key: str) -> int:
    return sum(r[key] for _, r in snap)


def _print(label: str, snap: list[tuple[int, dict[str, int]]]) -> None:
    print(f"\n{label}: {len(snap)} processes (server first, then its workers)")
    print(f"  {'pid':>8} {'RSS MiB':>9} {'PSS MiB':>9} {'USS MiB':>9}")
    for p, r in snap:
        print(f"  {p:>8} {r['rss'] / MiB:9.1f} {r['pss'] / MiB:9.1f} {r['uss'] / MiB:9.1f}")
    print(f"  {'total':>8} {_total(snap, 'rss') / MiB:9.1f} {_total(snap, 'pss') / MiB:9.1f} "
          f"{_total(snap, 'uss') / MiB:9.1f}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--index", default="/tmp/split3/d2_train.dmgidx")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--calls", type=int, default=24)
    ap.add_argument("--concurrency", type=int, default=3,
                    help="calls at once (the server admits max-concurrent - 1 per connection)")
    ap.add_argument("--pairs", type=int, default=4, help="keyframe pairs per call (2 s each)")
    args = ap.parse_args()
    print_machine()
    index = Path(args.index)
    print(f"\nindex {index} ({index.stat().st_size / MiB:.0f} MiB), --workers {args.workers} "
          "(+1 express worker by default)")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(REPO), str(REPO / "server"), str(REPO / "clients"), str(REPO / "proto")])}
    proc = subprocess.Popen(
        [sys.executable, "-m", "dmg_server.main", "--index", str(index), "--port", "0",
         "--workers", str(args.workers)],
        stderr=subprocess.PIPE, text=True, env=env,
    )
    try:
        assert proc.stderr is not None
        t0 = time.monotonic()
        port = 0
        for line in proc.stderr:
            m = re.search(r"ready: .* on \S+:(\d+)", line)
            if m:
                port = int(m.group(1))
                break
        if not port:
            print("the server never logged ready", file=sys.stderr)
            return 1
        print(f"ready in {time.monotonic() - t0:.1f} s")
        threading.Thread(target=proc.stderr.read, daemon=True).start()
        time.sleep(3.0)  # workers settle (prewarm, first idle recycle check)
        idle = snapshot(proc.pid)
        _print("idle after start", idle)

        with DmgClient(f"127.0.0.1:{port}", timeout=300) as c:
            info = c.describe()
            clip = max(info.clips, key=lambda ci: ci.frame_count)
            step = int(2 * info.fps)
            keys = [Keyframe(2.0 * i, clip=clip.name, frame=(i * step) % (clip.frame_count - 1))
                    for i in range(args.pairs + 1)]
            peak: list[tuple[int, dict[str, int]]] = idle
            done = threading.Event()

            def watch() -> None:
                nonlocal peak
                while not done.wait(0.2):
                    s = snapshot(proc.pid)
                    if _total(s, "pss") > _total(peak, "pss"):
                        peak = s

            w = threading.Thread(target=watch, daemon=True)
            w.start()
            t1 = time.monotonic()
            with ThreadPoolExecutor(args.concurrency) as ex:
                list(ex.map(lambda i: c.synthesize_motion(keys, SynthesisOptions(seed=i)),
                            range(args.calls)))
            done.set()
            w.join()
            print(f"\n{args.calls} calls of {args.pairs} pairs, {args.concurrency} at a time, in "
                  f"{time.monotonic() - t1:.1f} s")
        _print("peak under load (largest total PSS seen, every 0.2 s)", peak)
        time.sleep(3.0)
        after = snapshot(proc.pid)
        _print("idle after the load", after)
        print(f"\nsummary: total PSS idle {_total(idle, 'pss') / MiB:.0f} MiB, peak "
              f"{_total(peak, 'pss') / MiB:.0f} MiB, after {_total(after, 'pss') / MiB:.0f} MiB; "
              f"sum of RSS at peak {_total(peak, 'rss') / MiB:.0f} MiB (shared pages counted "
              "per process)")
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
    return 0


if __name__ == "__main__":
    sys.exit(main())
