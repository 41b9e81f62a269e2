"""Atomic file writes: a temporary sibling, then a rename, so no reader sees half a file.

The temporary file is named ``.<name>.<pid>.<random>.tmp<suffix>`` beside its target: a
writer killed before the rename (kill -9, power loss) leaves it behind, and the next write
of the same target removes every such file whose writing process no longer exists
(:func:`clean_stale`)."""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any


def _umask() -> int:
    try:  # Linux: read it without changing it (os.umask is process-wide, threads race)
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    old = os.umask(0o022)
    os.umask(old)
    return old


def _publish(tmp: str | Path, path: Path) -> None:
    """Give the temporary file the mode a plain ``open`` would have (mkstemp makes it 0600,
    which other users and tools then cannot read): the existing file's, else 0666 & ~umask;
    then rename it over ``path``."""
    try:
        mode = path.stat().st_mode & 0o7777
    except FileNotFoundError:
        mode = 0o666 & ~_umask()
    os.chmod(tmp, mode)
    os.replace(tmp, path)


def _tmp_prefix(stem: str) -> str:
    return f".{stem}.{os.getpid()}."


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's live process
        return True
    return True


def clean_stale(path: str | os.PathLike[str]) -> list[Path]:
    """Remove temporary siblings of ``path`` left by writers that died before renaming
    (their pid, in the name, no longer runs); returns what was removed."""
    target = Path(path)
    removed: list[Path] = []
    stems = {target.name, target.stem}
    try:
        entries = list(target.parent.iterdir())
    except OSError:
        return removed
    for f in entries:
        if not f.name.startswith(".") or ".tmp" not in f.name:
            continue
        for stem in stems:
            head = f".{stem}."
            if not f.name.startswith(head):
                continue
            pid_s = f.name[len(head):].split(".", 1)[0]
            if pid_s.isdigit() and not _pid_alive(int(pid_s)):
                with contextlib.suppress(OSError):
                    f.unlink()
                    removed.append(f)
                break
    return removed


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike[str], mode: str = "w", **kwargs: Any) -> Iterator[IO[Any]]:
    """Open a temporary file next to ``path``; on success rename it over ``path``.

    On any exception the temporary file is removed and ``path`` is left untouched.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    clean_stale(path)
    fd, tmp = tempfile.mkstemp(prefix=_tmp_prefix(path.name), suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, mode, **kwargs) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        _publish(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def atomic_path(path: str | os.PathLike[str]) -> contextlib.AbstractContextManager[Path]:
    """Yield a temporary sibling path for a writer that wants a filename (e.g. USD, zip);
    it is renamed over ``path`` when the block succeeds, removed otherwise."""

    @contextlib.contextmanager
    def _cm() -> Iterator[Path]:
        target = Path(path)
        target.parent.mkdir(parents=True, exist_ok=True)
        clean_stale(target)
        fd, tmp = tempfile.mkstemp(
            prefix=_tmp_prefix(target.stem), suffix=f".tmp{target.suffix}", dir=target.parent
        )
        os.close(fd)
        try:
            yield Path(tmp)
            _publish(tmp, target)
        except BaseException:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
            raise

    return _cm()
