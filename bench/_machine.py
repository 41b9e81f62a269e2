"""The machine a benchmark ran on: CPU, cores, RAM, Python, numpy/scipy, BLAS settings.

Benchmarks print this next to their figures so numbers from different machines are never
compared blind. API: :func:`machine_info` -> dict, :func:`print_machine`.
"""

from __future__ import annotations

import os
import platform
import sys
import time
from typing import Any

BLAS_ENV = (
    "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "BLIS_NUM_THREADS",
    "VECLIB_MAXIMUM_THREADS", "NUMEXPR_NUM_THREADS",
)


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _ram_bytes() -> int | None:
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemTotal:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return None


def _blas() -> str:
    """The BLAS numpy was built against (numpy >= 1.25 records it in its build config)."""
    try:
        import numpy as np

        cfg = np.show_config(mode="dicts")  # type: ignore[call-arg]
        blas = cfg.get("Build Dependencies", {}).get("blas", {})
        name = blas.get("name", "?")
        version = blas.get("version", "")
        return f"{name} {version}".strip()
    except Exception:  # noqa: BLE001 - informational only, never fail a benchmark on it
        return "unknown"


def speed_probe_ms() -> float:
    """Best of 3 of a fixed pure-Python loop (ms): one core's speed right now. Shared VMs
    drift by 2x within an hour (CPU steal); print it beside absolute timings."""
    best = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        s = 0
        for i in range(2_000_000):
            s += i * i
        best = min(best, time.perf_counter() - t0)
    return best * 1000.0


def machine_info() -> dict[str, Any]:
    """CPU model, logical cores (and those this process may use), RAM, versions, BLAS env."""
    import numpy as np
    import scipy

    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count()
    ram = _ram_bytes()
    return {
        "cpu": _cpu_model(),
        "cores": os.cpu_count(),
        "cores_usable": usable,
        "ram_gib": round(ram / 2**30, 1) if ram else None,
        "os": f"{platform.system()} {platform.release()}",
        "python": sys.version.split()[0],
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "blas": _blas(),
        "blas_env": {k: os.environ[k] for k in BLAS_ENV if k in os.environ},
    }


def print_machine(file=None) -> None:  # type: ignore[no-untyped-def]
    """Print :func:`machine_info` as a short block."""
    info = machine_info()
    out = file or sys.stdout
    print("machine:", file=out)
    print(f"  cpu:     {info['cpu']}", file=out)
    print(f"  cores:   {info['cores']} ({info['cores_usable']} usable)   "
          f"ram: {info['ram_gib']} GiB   {info['os']}", file=out)
    print(f"  python:  {info['python']}   numpy {info['numpy']}   scipy {info['scipy']}   "
          f"blas: {info['blas']}", file=out)
    env = " ".join(f"{k}={v}" for k, v in info["blas_env"].items()) or "(none set)"
    print(f"  blas env: {env}", file=out)
    print(f"  speed:   {speed_probe_ms():.0f} ms for a fixed pure-Python loop "
          "(~80 on this machine unloaded; larger = slower right now)", file=out)


if __name__ == "__main__":
    print_machine()
