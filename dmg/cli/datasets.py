"""``dmg datasets list|fetch``: the command line over :mod:`dmg.io.datasets`.

The registry, locating, unpacking and downloading live in ``dmg.io.datasets``; this module
only parses arguments, prints tables and maps errors to exit codes.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Iterable, Iterator
from typing import Any

import platformdirs

from dmg.io.datasets import (
    ENV_BASE_URL,
    ENV_CACHE,
    ENV_DATA,
    REGISTRY,
    DatasetError,
    ManualDownloadRequired,
    cache_dir,
    data_dir,
    fetch_report,
    status,
)

#: Exit code of ``dmg datasets fetch`` for a dataset that must be downloaded by hand.
EXIT_MANUAL = 3


def _human(n: int | None) -> str:
    if n is None:
        return "?"
    size = float(n)
    for unit in ("B", "KiB", "MiB", "GiB"):
        if size < 1024 or unit == "GiB":
            return f"{size:.0f} {unit}" if unit == "B" else f"{size:.1f} {unit}"
        size /= 1024
    return f"{n} B"


def list_rows(names: Iterable[str]) -> Iterator[dict[str, Any]]:
    """One JSON-able row per registered dataset (what ``datasets list --json`` prints);
    computed with ``status``, so nothing is unpacked or downloaded."""
    for name in names:
        entry = REGISTRY[name]
        st = status(name, entry=entry)
        yield {
            "name": name,
            "present": st.present,
            "state": st.state,
            "path": str(st.path) if st.path else None,
            "size_bytes": st.size,
            "download_size_bytes": entry.download_size,
            "license": entry.license,
            "source": entry.homepage,
            "urls": [s.url for s in entry.sources],
            "formats": list(entry.archive_formats),
            "fps": entry.fps,
            "file_format": entry.file_format,
            "manual_download": entry.manual is not None,
            "citation": entry.citation,
            "description": entry.description,
            "problems": list(st.problems),
        }


def _cmd_list(args: argparse.Namespace) -> int:
    rows = list(list_rows(sorted(REGISTRY)))
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0
    print(f"data folder: {data_dir()}   (cache: {cache_dir()})")
    headers = ("NAME", "PRESENT", "SIZE", "LICENSE", "WHERE / SOURCE")
    table = []
    for r in rows:
        state = {
            "folder": "yes",
            "unpacked": "yes (unpacked)",
            "archive": "yes (archive)",
            "incomplete": "INCOMPLETE",
            "missing": "manual" if r["manual_download"] else "no",
        }[r["state"]]
        if r["present"] or r["state"] == "incomplete":
            size, where = _human(r["size_bytes"]), r["path"]
        else:
            dl = r["download_size_bytes"]
            size = f"~{_human(dl)} dl" if dl else "-"
            where = r["source"]
        table.append((r["name"], state, size, r["license"], where))
    widths = [max(len(str(x)) for x in col) for col in zip(headers, *table, strict=False)]
    for line in (headers, *table):
        print("  ".join(str(x).ljust(w) for x, w in zip(line, widths, strict=True)).rstrip())
    for r in rows:
        if r["problems"]:
            print(f"{r['name']}: " + "; ".join(r["problems"]))
    if any(r["state"] == "archive" for r in rows):
        print("(archives are unpacked once into the cache on first use)")
    return 0


def _cmd_fetch(args: argparse.Namespace) -> int:
    err = sys.stderr
    try:
        result = fetch_report(args.name, progress=not args.no_progress, base_url=args.base_url)
    except ManualDownloadRequired as exc:
        print(f"{args.name}: manual download required, nothing was downloaded.\n{exc}", file=err)
        return EXIT_MANUAL
    except DatasetError as exc:
        print(f"error: {exc}", file=err)
        return 1
    if result.unpacked_from is not None:
        print(f"{args.name}: unpacked {result.unpacked_from} into {result.path} (once; later "
              f"runs reuse it), nothing downloaded", file=err)
    elif not result.downloaded:
        print(f"{args.name}: already present, nothing downloaded", file=err)
    for d in result.downloads:
        if d.pinned:
            print(f"verified  {d.path}  sha256 {d.sha256}  ({_human(d.size)})", file=err)
        else:
            print(
                f"UNPINNED  {d.path}  sha256 {d.sha256}  ({_human(d.size)}): no checksum is "
                f"known for this file offline; the dataset was accepted by its layout (file "
                f"counts). Pin this value in dmg/io/datasets.py to verify future downloads.",
                file=err,
            )
    print(result.path)
    return 0


def _cmd_datasets(args: argparse.Namespace) -> int:
    handler: Callable[[argparse.Namespace], int] | None = {
        "list": _cmd_list,
        "fetch": _cmd_fetch,
    }.get(args.datasets_command or "")
    if handler is None:
        args.datasets_parser.print_help(sys.stderr)
        return 2
    return handler(args)


def register_cli(
    subparsers: argparse._SubParsersAction[argparse.ArgumentParser],
) -> argparse.ArgumentParser:
    """Add ``datasets list [--json]`` and ``datasets fetch NAME [--base-url URL]`` to an
    argparse ``subparsers`` object. The handler is stored as ``args.func``; it returns the
    exit code (0 ok, 1 error, 2 usage, 3 manual download required)."""
    p = subparsers.add_parser(
        "datasets",
        help="list / fetch the public mocap datasets",
        description=f"Public mocap datasets. Data folder: ${ENV_DATA} (default <cache>/data); "
        f"cache: ${ENV_CACHE} (default {platformdirs.user_cache_dir('dmg')}).",
    )
    sub = p.add_subparsers(dest="datasets_command", metavar="{list,fetch}")
    pl = sub.add_parser("list", help="known datasets, whether present, where, size, license")
    pl.add_argument("--json", action="store_true", help="machine-readable output")
    pf = sub.add_parser("fetch", help="download a dataset into the data folder if absent")
    pf.add_argument("name", help="dataset name (see `datasets list`)")
    pf.add_argument(
        "--base-url",
        default=None,
        help=f"mirror serving {{base}}/<name>/<file> instead of the upstream hosts "
        f"(default ${ENV_BASE_URL})",
    )
    pf.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_datasets, datasets_parser=p)
    return p
