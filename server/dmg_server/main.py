"""``dmg-server``: serve a motion database over gRPC (``dmg.v1.DmgService``).

    dmg-server                         # the bandai-namco-1 dataset (fetched first if absent)
    dmg-server --data bandai-namco-2   # any registered dataset (see `dmg datasets list`)
    dmg-server --data /path/to/bvh/    # a folder of .bvh/.amc files
    dmg-server --index db.dmgidx       # an index file written by Database.save

Datasets are indexed once; the index is cached by content (``Database.open``), so the second
start only memory-maps it. The server listens at once with health NOT_SERVING (and calls
answering UNAVAILABLE), loads, starts ``--workers`` synthesis processes, then reports SERVING
and logs ``ready``. SIGTERM or SIGINT: health goes NOT_SERVING, new calls are refused,
in-flight streams get ``--grace`` seconds to finish, then the process exits 0.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import tempfile
import threading
from pathlib import Path
from types import FrameType

from dmg import __version__
from dmg.index import Database
from dmg.io import datasets
from dmg_server.service import start_server

log = logging.getLogger("dmg.server")

DEFAULT_DATASET = "bandai-namco-1"


def index_path_of(db: Database) -> str:
    """The index file behind a memory-mapped database, so workers can map the same file;
    a database held in memory is saved to a temporary index first."""
    name = getattr(db.features, "filename", None)
    if name:
        return str(name)
    fd, tmp = tempfile.mkstemp(prefix="dmg-server-", suffix=".dmgidx")
    os.close(fd)
    db.save(tmp)
    return tmp


def open_database(index: str | None, data: str | None) -> tuple[Database, str]:
    """``(database, index file path)`` for the command-line choice."""
    if index:
        return Database.load(index), str(index)
    name = data or DEFAULT_DATASET
    folder = Path(name)
    if not folder.is_dir():
        log.info("locating dataset %s", name)
        folder = datasets.fetch(name)
    log.info("opening %s (indexed once, then cached)", folder)
    db = Database.open([folder])
    return db, index_path_of(db)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="dmg-server", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--version", action="version", version=f"dmg-server {__version__}")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--index", help="index file (.dmgidx) to serve")
    src.add_argument(
        "--data",
        help=f"registered dataset name or a folder of motion files (default {DEFAULT_DATASET})",
    )
    p.add_argument("--host", default="[::]", help="address to bind (default all interfaces)")
    p.add_argument("--port", type=int, default=50051, help="port (default 50051; 0 = any free)")
    p.add_argument(
        "--workers", type=int, default=os.cpu_count() or 1,
        help="synthesis worker processes (default: one per core)",
    )
    p.add_argument(
        "--max-concurrent", type=int, default=None,
        help="synthesis calls in flight at once; beyond it RESOURCE_EXHAUSTED (default 2x workers)",
    )
    p.add_argument(
        "--grace", type=float, default=10.0,
        help="seconds in-flight streams get to finish on SIGTERM (default 10)",
    )
    p.add_argument("--log-level", default="INFO", help="DEBUG, INFO, WARNING (default INFO)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=getattr(logging, str(args.log_level).upper(), logging.INFO),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    stop = threading.Event()

    def on_signal(signum: int, _frame: FrameType | None) -> None:
        log.info("received %s: draining", signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)

    try:
        rs = start_server(
            args.port, host=args.host, workers=max(1, args.workers),
            max_concurrent=args.max_concurrent,
        )
    except OSError as e:
        log.error("%s", e)
        return 2
    try:
        db, index_path = open_database(args.index, args.data)
        rs.load(index_path, db)
    except Exception as e:  # noqa: BLE001 - report and exit non-zero, never a traceback wall
        log.error("cannot load the database: %s", e)
        rs.stop(grace=0)
        return 1
    log.info(
        "ready: dmg.v1.DmgService on %s:%d (%d workers, at most %d concurrent synthesis calls)",
        args.host, rs.port, rs.workers, rs.servicer.max_concurrent,
    )
    while not stop.wait(1.0):
        pass
    rs.stop(grace=args.grace)
    log.info("stopped")
    return 0


if __name__ == "__main__":
    sys.exit(main())
