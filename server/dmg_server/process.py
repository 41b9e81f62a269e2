"""``dmg-server`` as a child process, for tests and benches that need real server processes
(several replicas, kills, memory): started with ``python -m dmg_server.main``, its stderr
read into :attr:`ServerProcess.lines` by a thread, its port taken from its ``ready`` line."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import threading
from collections.abc import Sequence
from pathlib import Path

_READY = re.compile(r"ready: .* on \S+:(\d+)")
_REPO = Path(__file__).resolve().parents[2]


class ServerProcess:
    """A ``dmg-server`` child with ``args`` (pass ``--port 0`` for a free port: :attr:`port`
    is set from its log once :attr:`ready` is). The child imports this checkout's packages
    (``PYTHONPATH``), whatever is installed."""

    def __init__(self, args: Sequence[str]) -> None:
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(
            str(_REPO / d) if d else str(_REPO) for d in ("", "server", "clients", "proto"))}
        self.proc = subprocess.Popen([sys.executable, "-m", "dmg_server.main", *args],
                                     cwd=_REPO, stderr=subprocess.PIPE, text=True, env=env)
        self.lines: list[str] = []
        self.port = 0
        self.ready = threading.Event()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            self.lines.append(line)
            m = _READY.search(line)
            if m:
                self.port = int(m.group(1))
                self.ready.set()

    def wait_ready(self, timeout: float) -> bool:
        """Whether it logged ready within ``timeout`` seconds."""
        return self.ready.wait(timeout)

    def count(self, line: re.Pattern[str]) -> int:
        """Log lines so far matching ``line``."""
        return sum(bool(line.search(ln)) for ln in list(self.lines))

    def stop(self, timeout: float = 30.0) -> None:
        """SIGTERM (the server drains), then SIGKILL after ``timeout`` seconds."""
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._reader.join(timeout=5)
