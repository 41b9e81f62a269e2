"""Registry of the public mocap datasets, and finding / fetching them (the command line over
it, ``dmg datasets list|fetch``, is :mod:`dmg.cli.datasets`).

Where data lives:

- ``data_dir()`` is ``$DMG_DATA`` or ``<cache>/data``. A dataset is present there as a folder
  named after it (``bandai-namco-1/``, ``cmu-asfamc/``) or, for some, as a packed archive
  (``bandai-namco-2.tar.xz``). ``$DMG_DATA`` may be read-only (CI points it at the shared
  data), so nothing is ever written there except by ``fetch``.
- ``cache_dir()`` is ``$DMG_CACHE`` or ``platformdirs.user_cache_dir("dmg")``. A packed archive
  found in ``data_dir()`` is unpacked ONCE into ``<cache>/unpacked/<name>/`` and reused.

Integrity: an expected sha256 is stored only where it is really known. The Bandai archives'
checksums come from their git-lfs pointer files (the LFS ``oid`` IS the sha256 of the file),
at a pinned commit of the upstream repository; the shared ``bandai-namco-2.tar.xz`` checksum
comes from ``shared/data/README.md``. Everything else (the CMU files, the small Bandai text
files) has ``sha256=None``: we cannot know it offline and we do not invent one. Those files are
accepted by the expected layout (file counts per glob), and the sha256 we computed is reported
(``fetch_report`` / the CLI) so that the user can pin it in this registry.

Everything we write is written atomically: a download goes to a temporary file renamed when
complete and verified; a dataset is assembled in a temporary folder renamed when complete; an
unpack goes to a temporary folder that gets a marker file last and is then renamed. An
interrupted run leaves at worst a hidden ``.*.tmp``/``.*.partial`` folder, never a half dataset
under the real name.
"""

from __future__ import annotations

import contextlib
import hashlib
import http.client
import json
import logging
import os
import shutil
import stat
import sys
import tarfile
import tempfile
import time
import urllib.error
import urllib.parse
import urllib.request
import zipfile
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any, Literal

import platformdirs
from tqdm import tqdm

from dmg.io.atomic import atomic_path, atomic_write

log = logging.getLogger(__name__)

ENV_DATA = "DMG_DATA"
ENV_CACHE = "DMG_CACHE"
ENV_BASE_URL = "DMG_DATASETS_BASE_URL"

#: Written last into a finished folder (fetched dataset or unpacked archive); a folder without it
#: was never completed. Holds JSON describing what produced the folder.
MARKER = ".dmg-complete"

ArchiveFormat = Literal["file", "zip", "tar", "tar.gz", "tar.bz2", "tar.xz"]

_CHUNK = 1 << 20  # 1 MiB: large enough that Python overhead per chunk is negligible
_TIMEOUT_S = 60.0  # per socket operation, not for the whole download
_STALE_TEMP_S = 6 * 3600.0  # temp folders older than this are leftovers of a killed run


class DatasetError(RuntimeError):
    """Anything that prevents a dataset from being located or fetched, with a message that says
    what to do about it."""


class ManualDownloadRequired(DatasetError):
    """The dataset cannot be downloaded automatically (e.g. registration required)."""


# --------------------------------------------------------------------------------------------
# Registry
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Source:
    """One file to download (or, in ``DatasetEntry.packed``, to look for in ``data_dir()``).

    ``path``: for ``format="file"``, where the file goes inside the dataset folder (POSIX,
    relative); for archives, the archive's own file name. It is also the file's path on a
    mirror: ``{base_url}/{dataset name}/{path}``.
    ``sha256``: expected hex digest, or ``None`` when unknown offline (then the layout decides).
    ``size``: expected size in bytes, or ``None``.
    ``dest``: for archives, the folder inside the dataset folder the members are extracted to.
    ``strip_components``: leading path components removed from archive members (like tar's).
    """

    url: str
    path: str
    format: ArchiveFormat = "file"
    sha256: str | None = None
    size: int | None = None
    dest: str = ""
    strip_components: int = 0


@dataclass(frozen=True)
class LayoutRule:
    """At least ``min_count`` files match ``pattern`` (a ``Path.glob`` pattern, relative to the
    dataset folder; ``**/`` to search recursively)."""

    pattern: str
    min_count: int


@dataclass(frozen=True)
class DatasetEntry:
    """A dataset: what it is, where it comes from, what it must look like once present.

    ``sources``: what ``fetch`` downloads into ``data_dir()/<name>/``.
    ``packed``: archives also recognised in ``data_dir()`` (``Source.path`` is the file name
    there), unpacked into the cache on first use.
    ``manual``: instructions when the data cannot be fetched automatically (then ``sources`` is
    empty and ``fetch`` raises ``ManualDownloadRequired``).
    ``fps``: frames per second of the clips; ``file_format``: ``"bvh"`` or ``"asf/amc"``.
    """

    name: str
    description: str
    license: str
    citation: str
    homepage: str
    layout: tuple[LayoutRule, ...]
    fps: float
    file_format: str
    sources: tuple[Source, ...] = ()
    packed: tuple[Source, ...] = ()
    manual: str | None = None
    notes: str = ""

    @property
    def archive_formats(self) -> tuple[str, ...]:
        """Distinct formats of the sources (``"zip"``, ``"tar.xz"``, ``"file"``...)."""
        return tuple(dict.fromkeys(s.format for s in self.sources + self.packed))

    @property
    def download_size(self) -> int | None:
        """Sum of the known source sizes in bytes (the unknown ones are small text files or
        unknown altogether), ``None`` when no size is known."""
        sizes = [s.size for s in self.sources if s.size is not None]
        return sum(sizes) if sizes else None


_BANDAI_REPO = "BandaiNamcoResearchInc/Bandai-Namco-Research-Motiondataset"
# The commit whose git-lfs pointers give the data.zip checksums below. Pinned so that the URL
# and the checksum cannot drift apart when upstream moves its branch.
_BANDAI_COMMIT = "60c0ef1971398d0e62c036b7ebafa536b1152efe"
_BANDAI_CITATION = (
    'Kobayashi et al., "Motion Capture Dataset for Practical Use of AI-based Motion Editing and '
    'Stylization", arXiv:2306.08861 (2023). Source: github.com/' + _BANDAI_REPO
)


def _bandai_sources(n: int, zip_sha256: str, zip_size: int) -> tuple[Source, ...]:
    folder = f"dataset/Bandai-Namco-Research-Motiondataset-{n}"
    lfs = f"https://media.githubusercontent.com/media/{_BANDAI_REPO}/{_BANDAI_COMMIT}/{folder}"
    raw = f"https://raw.githubusercontent.com/{_BANDAI_REPO}/{_BANDAI_COMMIT}/{folder}"
    # data.zip is a git-lfs object: raw.githubusercontent.com would return the pointer text,
    # media.githubusercontent.com returns the content. The small text files are plain git blobs
    # (their sha256 is not published; they are checked by presence).
    return (
        Source(f"{lfs}/data.zip", "data.zip", "zip", sha256=zip_sha256, size=zip_size),
        Source(f"{raw}/cfg/content_label.txt", "cfg/content_label.txt"),
        Source(f"{raw}/cfg/style_label.txt", "cfg/style_label.txt"),
        Source(f"{raw}/LICENSE", "LICENSE"),
        Source(f"{raw}/README.md", "README.md"),
    )


def _cmu_sources(trials: dict[str, int]) -> tuple[Source, ...]:
    out = []
    for subject, count in trials.items():
        base = f"https://mocap.cs.cmu.edu/subjects/{subject}"
        out.append(Source(f"{base}/{subject}.asf", f"{subject}/{subject}.asf"))
        for t in range(1, count + 1):
            out.append(Source(f"{base}/{subject}_{t:02d}.amc", f"{subject}/{subject}_{t:02d}.amc"))
    return tuple(out)


_HDM05_MANUAL = """\
HDM05 cannot be downloaded automatically: the ASF/AMC files are distributed by the HDM05 site
after registration.
  1. Register and download the ASF/AMC data at  http://resources.mpi-inf.mpg.de/HDM05/
     (the actor skeletons HDM_bd.asf, HDM_bk.asf, HDM_dg.asf, HDM_mm.asf, HDM_tr.asf and the
     motions, e.g. HDM_bd_01-01_01_120.amc).
  2. Put (or unpack) them under  {folder}
     any sub-folder layout is fine: the folder is searched recursively for *.asf and *.amc.
  3. Check with  dmg datasets list
Cite: M. Muller, T. Roder, M. Clausen, B. Eberhardt, B. Kruger, A. Weber: Documentation Mocap
Database HDM05. Technical report CG-2007-2, Universitat Bonn, June 2007."""

REGISTRY: dict[str, DatasetEntry] = {}
"""Known datasets by name. Tests (or plugins) may add entries."""


def _register(entry: DatasetEntry) -> None:
    REGISTRY[entry.name] = entry


_register(
    DatasetEntry(
        name="bandai-namco-1",
        description=(
            "Bandai Namco Research Motion Dataset 1: 174+ BVH clips, 17 contents (walk, run, "
            "dash, bow, kick, punch, dance, ...) x 15 styles; 21 joints, Y-up, centimetres"
        ),
        license="CC BY-NC 4.0",
        citation=_BANDAI_CITATION,
        homepage=f"https://github.com/{_BANDAI_REPO}",
        # 174 .bvh in the shared copy (the very long dance-long clip is absent there); upstream
        # lists 175, hence a minimum rather than an exact count.
        layout=(LayoutRule("**/*.bvh", 174), LayoutRule("**/*.json", 174)),
        fps=30.0,
        file_format="bvh",
        sources=_bandai_sources(
            1, "6dbcdbba53e0d45595bd332cc814ff4636bd06e3c484f66a8e67d6f79b116757", 12_000_689
        ),
    )
)
_register(
    DatasetEntry(
        name="bandai-namco-2",
        description=(
            "Bandai Namco Research Motion Dataset 2: 2,601+ BVH clips, 10 contents (walk, "
            "walk-turn, run, wave, raise-up hands) x 7 styles; same skeleton as dataset 1"
        ),
        license="CC BY-NC 4.0",
        citation=_BANDAI_CITATION,
        homepage=f"https://github.com/{_BANDAI_REPO}",
        # 2,601 .bvh in the shared archive; upstream's README says 2,902, hence a minimum.
        layout=(LayoutRule("**/*.bvh", 2601), LayoutRule("**/*.json", 2601)),
        fps=30.0,
        file_format="bvh",
        sources=_bandai_sources(
            2, "62b24dc8aa8934f2c2239746218ddbf1b004b5a238ad461330690d07ed1486bd", 126_309_261
        ),
        # The project's shared copy: one top folder ``bandai-namco-2/`` (stripped on unpack).
        packed=(
            Source(
                url="",
                path="bandai-namco-2.tar.xz",
                format="tar.xz",
                sha256="8cd61b06b475df2fb04672070ca362ce28f72defeff59df3f5a010535cc88601",
                size=70_962_868,
                strip_components=1,
            ),
        ),
    )
)
_register(
    DatasetEntry(
        name="cmu-asfamc",
        description=(
            "CMU Graphics Lab Motion Capture Database, subjects 02 (walk, run, jump, punch, "
            "swordplay, wash) and 03 (walk on uneven terrain), native ASF/AMC, 31 bones"
        ),
        license="free for all uses (citation requested)",
        citation=(
            "The data used in this project was obtained from mocap.cs.cmu.edu. The database was "
            "created with funding from NSF EIA-0196217."
        ),
        homepage="http://mocap.cs.cmu.edu",
        layout=(LayoutRule("**/*.asf", 2), LayoutRule("**/*.amc", 14)),
        fps=120.0,
        file_format="asf/amc",
        sources=_cmu_sources({"02": 10, "03": 4}),
        notes="checksums unknown offline: verified by file counts; fetch prints each sha256",
    )
)
_register(
    DatasetEntry(
        name="hdm05",
        description=(
            "HDM05 (MPI Informatik / Universitat Bonn): >3 h of mocap, >70 motion classes, 5 "
            "actors, ASF/AMC and C3D; manual download only"
        ),
        license="CC BY-SA 3.0 (as stated on the HDM05 site)",
        citation=(
            "M. Muller, T. Roder, M. Clausen, B. Eberhardt, B. Kruger, A. Weber: Documentation "
            "Mocap Database HDM05. Technical report CG-2007-2, Universitat Bonn, June 2007. "
            "Acknowledge: The data used in this project was obtained from HDM05."
        ),
        homepage="http://resources.mpi-inf.mpg.de/HDM05/",
        layout=(LayoutRule("**/*.asf", 1), LayoutRule("**/*.amc", 1)),
        fps=120.0,
        file_format="asf/amc",
        manual=_HDM05_MANUAL,
    )
)


def get_entry(name: str) -> DatasetEntry:
    """The registry entry for ``name``; ``DatasetError`` listing the known names otherwise."""
    try:
        return REGISTRY[name]
    except KeyError:
        known = ", ".join(sorted(REGISTRY))
        raise DatasetError(f"unknown dataset {name!r}; known datasets: {known}") from None


def manual_instructions(entry: DatasetEntry) -> str:
    """The entry's manual-download instructions with the real target folder filled in."""
    text = entry.manual or ""
    return text.replace("{folder}", str(data_dir() / entry.name))


# --------------------------------------------------------------------------------------------
# Folders
# --------------------------------------------------------------------------------------------


def cache_dir() -> Path:
    """``$DMG_CACHE`` or the user cache folder of ``dmg`` (``~/.cache/dmg`` on Linux)."""
    env = os.environ.get(ENV_CACHE)
    return Path(env).expanduser() if env else Path(platformdirs.user_cache_dir("dmg"))


def data_dir() -> Path:
    """``$DMG_DATA`` or ``cache_dir()/"data"``: where datasets are looked for and fetched to."""
    env = os.environ.get(ENV_DATA)
    return Path(env).expanduser() if env else cache_dir() / "data"


def unpacked_dir(name: str) -> Path:
    """Where the packed archive of dataset ``name`` is unpacked: ``<cache>/unpacked/<name>``."""
    return cache_dir() / "unpacked" / name


# --------------------------------------------------------------------------------------------
# Layout checks
# --------------------------------------------------------------------------------------------


def layout_problems(entry: DatasetEntry, folder: Path) -> list[str]:
    """What is missing in ``folder`` for ``entry`` (empty list: the layout is complete)."""
    if not folder.is_dir():
        return [f"{folder} is not a folder"]
    problems = []
    for rule in entry.layout:
        n = sum(1 for p in folder.glob(rule.pattern) if p.is_file())
        if n < rule.min_count:
            problems.append(f"{rule.pattern}: {n} files, expected at least {rule.min_count}")
    return problems


def _folder_size(folder: Path) -> int:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())


# --------------------------------------------------------------------------------------------
# Locate (never downloads)
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Status:
    """Presence of a dataset, cheap to compute (never unpacks, never downloads).

    ``state``: ``"folder"`` (in ``data_dir()``), ``"unpacked"`` (archive in ``data_dir()``,
    already unpacked in the cache), ``"archive"`` (archive in ``data_dir()``, unpacked on first
    ``locate``), ``"incomplete"`` (a folder with the wrong layout) or ``"missing"``.
    ``path``: the folder to index, or the archive, or ``None``. ``size``: bytes on disk there.
    """

    name: str
    state: str
    path: Path | None
    size: int | None
    problems: tuple[str, ...] = ()

    @property
    def present(self) -> bool:
        return self.state in ("folder", "unpacked", "archive")


def status(name: str, *, entry: DatasetEntry | None = None) -> Status:
    """Where dataset ``name`` is, without unpacking or downloading anything."""
    entry = entry or get_entry(name)
    folder = data_dir() / entry.name
    problems: list[str] = []
    if folder.is_dir():
        problems = layout_problems(entry, folder)
        if not problems:
            return Status(entry.name, "folder", folder, _folder_size(folder))
    for packed in entry.packed:
        archive = data_dir() / packed.path
        if archive.is_file():
            target = unpacked_dir(entry.name)
            if _marker_matches(target, _archive_stamp(archive)):
                return Status(entry.name, "unpacked", target, _folder_size(target))
            return Status(entry.name, "archive", archive, archive.stat().st_size)
    if problems:
        return Status(entry.name, "incomplete", folder, _folder_size(folder), tuple(problems))
    return Status(entry.name, "missing", None, None)


def locate(name: str, *, entry: DatasetEntry | None = None) -> Path | None:
    """The folder holding dataset ``name`` (to be indexed recursively), or ``None``.

    Never downloads. A folder ``data_dir()/<name>`` with the expected layout is returned as
    is. Otherwise a packed archive in ``data_dir()`` (e.g. ``bandai-namco-2.tar.xz``) is
    unpacked once into ``<cache>/unpacked/<name>`` (``data_dir()`` may be read-only) and that
    folder is returned, now and on later calls, until the archive changes (size or mtime).
    Raises ``DatasetError`` when an archive is present but corrupt.
    """
    entry = entry or get_entry(name)
    folder = data_dir() / entry.name
    if folder.is_dir():
        problems = layout_problems(entry, folder)
        if not problems:
            return folder
        log.warning("%s is incomplete (%s); ignoring it", folder, "; ".join(problems))
    for packed in entry.packed:
        archive = data_dir() / packed.path
        if archive.is_file():
            return _unpack_cached(entry, packed, archive)
    return None


def _archive_stamp(archive: Path) -> dict[str, Any]:
    st = archive.stat()
    return {"archive": str(archive.resolve()), "size": st.st_size, "mtime_ns": st.st_mtime_ns}


def _marker_matches(folder: Path, stamp: dict[str, Any]) -> bool:
    try:
        written = json.loads((folder / MARKER).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return isinstance(written, dict) and all(written.get(k) == v for k, v in stamp.items())


def _write_marker(folder: Path, info: dict[str, Any]) -> None:
    with atomic_write(folder / MARKER, "w", encoding="utf-8") as f:
        json.dump(info, f, indent=1, sort_keys=True)


def _unpack_cached(entry: DatasetEntry, packed: Source, archive: Path) -> Path:
    """Unpack ``archive`` into ``unpacked_dir(entry.name)`` unless a finished unpack of this
    very archive is there already."""
    target = unpacked_dir(entry.name)
    stamp = _archive_stamp(archive)
    if _marker_matches(target, stamp):
        return target

    t0 = time.perf_counter()
    log.info("unpacking %s into %s (once)", archive, target)
    if packed.sha256 is not None:
        digest = sha256_file(archive)
        if digest != packed.sha256:
            # Not ours to delete: data_dir() belongs to the user (and may be read-only).
            raise DatasetError(
                f"checksum mismatch for {archive}: expected sha256 {packed.sha256}, got {digest}; "
                f"the archive is corrupt or a different version; replace it"
            )
    target.parent.mkdir(parents=True, exist_ok=True)
    _remove_stale_temps(target.parent, f".{entry.name}.")
    tmp = _make_temp_dir(target.parent, f".{entry.name}.", ".tmp")
    try:
        extract_archive(archive, tmp, packed.format, strip_components=packed.strip_components)
        problems = layout_problems(entry, tmp)
        if problems:
            raise DatasetError(f"{archive} does not hold {entry.name}: " + "; ".join(problems))
        # The marker goes in last: a folder without it is never trusted.
        _write_marker(tmp, {**stamp, "sha256": packed.sha256, "dataset": entry.name})
        _replace_dir(tmp, target, lambda t: _marker_matches(t, stamp))
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    log.info("unpacked %s in %.1f s", entry.name, time.perf_counter() - t0)
    return target


def _replace_dir(tmp: Path, target: Path, keep_existing: Callable[[Path], bool]) -> None:
    """Rename the finished folder ``tmp`` to ``target``, replacing an unfinished or outdated
    ``target``. If another process finished the same job meanwhile (``keep_existing(target)``),
    keep theirs and drop ours."""
    for _ in range(3):
        try:
            os.rename(tmp, target)
            return
        except OSError:
            if not target.exists():
                raise
            if keep_existing(target):
                shutil.rmtree(tmp, ignore_errors=True)
                return
            # Move the old folder aside first so ``target`` is never half-deleted under its name.
            old = target.with_name(f".{target.name}.{os.getpid()}.old.tmp")
            os.rename(target, old)
            shutil.rmtree(old, ignore_errors=True)
    raise DatasetError(f"could not replace {target}")


def _make_temp_dir(parent: Path, prefix: str, suffix: str) -> Path:
    """A fresh hidden folder in ``parent``; mode 755 because it becomes the dataset folder
    (``mkdtemp`` makes it 700)."""
    tmp = Path(tempfile.mkdtemp(prefix=prefix, suffix=suffix, dir=parent))
    tmp.chmod(0o755)
    return tmp


def _remove_stale_temps(parent: Path, prefix: str) -> None:
    """Remove temp folders of killed runs (older than ``_STALE_TEMP_S``): young ones may belong
    to a run in progress in another process."""
    now = time.time()
    for p in parent.glob(prefix + "*"):
        if p.is_dir() and p.name.endswith((".tmp", ".partial")):
            with contextlib.suppress(OSError):
                if now - p.stat().st_mtime > _STALE_TEMP_S:
                    shutil.rmtree(p, ignore_errors=True)


# --------------------------------------------------------------------------------------------
# Safe extraction
# --------------------------------------------------------------------------------------------


def _safe_member_path(name: str, strip_components: int) -> PurePosixPath | None:
    """The relative path an archive member may be written to, ``None`` to skip it (stripped
    away entirely); ``DatasetError`` for absolute paths and ``..`` (path traversal). zipfile's
    ``extract`` and tarfile's ``"data"`` filter would silently rewrite absolute names; an
    archive holding them is refused instead."""
    posix = name.replace("\\", "/")
    p = PurePosixPath(posix)
    if posix.startswith("/") or (len(posix) > 1 and posix[1] == ":") or ".." in p.parts:
        raise DatasetError(f"unsafe archive member {name!r} (absolute path or '..'); refusing")
    parts = [part for part in p.parts if part not in ("", ".")]
    parts = parts[strip_components:]
    return PurePosixPath(*parts) if parts else None


def _extract_zip(archive: Path, dest: Path, strip_components: int) -> int:
    count = 0
    with zipfile.ZipFile(archive) as zf:
        for info in zf.infolist():
            rel = _safe_member_path(info.filename, strip_components)
            if info.is_dir() or rel is None:
                continue
            if stat.S_ISLNK(info.external_attr >> 16):
                raise DatasetError(f"archive member {info.filename!r} is a symlink")
            out = dest.joinpath(*rel.parts)
            # Defence in depth: _safe_member_path already excludes anything escaping dest.
            if not out.resolve().is_relative_to(dest.resolve()):
                raise DatasetError(f"unsafe archive member {info.filename!r}; refusing")
            out.parent.mkdir(parents=True, exist_ok=True)
            with zf.open(info) as src, open(out, "wb") as f:
                shutil.copyfileobj(src, f, _CHUNK)
            count += 1
    return count


def _extract_tar(archive: Path, dest: Path, strip_components: int) -> int:
    """tarfile's ``"data"`` filter does the safety checks (no path leaving ``dest``, no
    absolute or device members, sane modes); on top of it links are refused outright (a
    dataset never needs one) and ``strip_components`` leading folders are removed."""
    count = 0

    def keep(member: tarfile.TarInfo, path: str) -> tarfile.TarInfo | None:
        nonlocal count
        if not (member.isfile() or member.isdir()):
            raise DatasetError(f"archive member {member.name!r} is a link or device; refusing")
        rel = _safe_member_path(member.name, strip_components)
        if rel is None:
            return None  # a stripped top folder
        try:
            safe = tarfile.data_filter(member.replace(name=str(rel), deep=False), path)
        except tarfile.FilterError as exc:
            raise DatasetError(f"unsafe archive member {member.name!r} ({exc}); refusing") from exc
        count += safe.isfile()
        return safe

    with tarfile.open(archive, "r:*") as tf:
        tf.extractall(dest, filter=keep)
    return count


def extract_archive(
    archive: Path, dest: Path, fmt: ArchiveFormat, *, strip_components: int = 0
) -> int:
    """Extract regular files of a zip or tar.* ``archive`` into ``dest``; returns their count.

    Rejects (``DatasetError``) members with absolute paths or ``..`` that would leave
    ``dest``, and links / devices; symlinks are never created. Directories are created as
    needed.
    """
    dest.mkdir(parents=True, exist_ok=True)
    try:
        if fmt == "zip":
            return _extract_zip(archive, dest, strip_components)
        if fmt.startswith("tar"):
            return _extract_tar(archive, dest, strip_components)
    except DatasetError:
        raise
    except (zipfile.BadZipFile, tarfile.TarError, EOFError, OSError) as exc:
        raise DatasetError(f"cannot unpack {archive} ({fmt}): {exc}") from exc
    raise DatasetError(f"{archive}: unsupported archive format {fmt!r}")


# --------------------------------------------------------------------------------------------
# Download
# --------------------------------------------------------------------------------------------


def sha256_file(path: Path) -> str:
    """Hex sha256 of a file."""
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


@dataclass(frozen=True)
class Download:
    """One downloaded file: where from, how big, its sha256 and whether that was checked
    against a pinned value (``pinned=False``: unknown offline, the layout was checked instead)."""

    url: str
    path: str
    size: int
    sha256: str
    pinned: bool


@dataclass(frozen=True)
class FetchResult:
    """What ``fetch_report`` did: the dataset folder, and the files it downloaded (empty when
    the dataset was already present)."""

    path: Path
    downloads: tuple[Download, ...] = field(default_factory=tuple)
    #: The archive this call unpacked into ``path`` (None: nothing was unpacked now).
    unpacked_from: Path | None = None

    @property
    def downloaded(self) -> bool:
        return bool(self.downloads)


def _source_url(entry: DatasetEntry, src: Source, base_url: str | None) -> str:
    if base_url:
        return f"{base_url.rstrip('/')}/{entry.name}/{src.path}"
    return src.url


def _download(url: str, dest: Path, src: Source, *, progress: bool) -> Download:
    """Stream ``url`` to ``dest`` (temp file renamed on success), verify size and sha256."""
    req = urllib.request.Request(url, headers={"User-Agent": "dmg-datasets (python urllib)"})
    h = hashlib.sha256()
    nbytes = 0
    try:
        with atomic_path(dest) as tmp, urllib.request.urlopen(req, timeout=_TIMEOUT_S) as resp:
            length = resp.headers.get("Content-Length")
            total = int(length) if length and length.isdigit() else src.size
            with (
                open(tmp, "wb") as f,
                tqdm(
                    total=total,
                    unit="B",
                    unit_scale=True,
                    unit_divisor=1024,
                    desc=src.path,
                    file=sys.stderr,
                    disable=not progress,
                    leave=False,
                ) as bar,
            ):
                for chunk in iter(lambda: resp.read(_CHUNK), b""):
                    f.write(chunk)
                    h.update(chunk)
                    nbytes += len(chunk)
                    bar.update(len(chunk))
            if length and length.isdigit() and nbytes != int(length):
                raise DatasetError(f"{url}: connection closed after {nbytes} of {length} bytes")
            digest = h.hexdigest()
            if src.sha256 is not None and digest != src.sha256:
                # Raising inside atomic_path deletes the temp file: nothing bad is kept.
                raise DatasetError(
                    f"checksum mismatch for {url}: expected sha256 {src.sha256}, got {digest} "
                    f"({nbytes} bytes); the download was deleted"
                )
            if src.size is not None and nbytes != src.size:
                raise DatasetError(
                    f"size mismatch for {url}: expected {src.size} bytes, got {nbytes}; "
                    f"the download was deleted"
                )
    except urllib.error.HTTPError as exc:
        raise DatasetError(f"download failed: HTTP {exc.code} {exc.reason} for {url}") from exc
    except urllib.error.URLError as exc:
        raise DatasetError(
            f"cannot reach {urllib.parse.urlsplit(url).netloc or url}: {exc.reason} "
            f"(no network? a mirror can be given with --base-url or ${ENV_BASE_URL}; or put "
            f"the files in {data_dir()} by hand)"
        ) from exc
    except (TimeoutError, ConnectionError, http.client.HTTPException) as exc:
        raise DatasetError(f"download of {url} failed: {exc!r}") from exc
    return Download(url, src.path, nbytes, digest, pinned=src.sha256 is not None)


def fetch_report(
    name: str,
    *,
    progress: bool = True,
    base_url: str | None = None,
    entry: DatasetEntry | None = None,
) -> FetchResult:
    """``fetch``, also telling what was downloaded and each file's sha256 (see ``fetch``)."""
    entry = entry or get_entry(name)
    before = status(entry.name, entry=entry)  # never unpacks: tells whether locate will
    found = locate(entry.name, entry=entry)
    if found is not None:
        archive = None
        if before.state == "archive":
            archive = next((data_dir() / p.path for p in entry.packed
                            if (data_dir() / p.path).is_file()), None)
        return FetchResult(found, unpacked_from=archive)
    if entry.manual is not None:
        raise ManualDownloadRequired(manual_instructions(entry))
    if not entry.sources:
        raise DatasetError(f"{entry.name} has no download source")
    base_url = base_url or os.environ.get(ENV_BASE_URL) or None

    root = data_dir()
    final = root / entry.name
    if final.exists():
        # Not created by us (ours appear complete or not at all): never delete user files.
        missing = "; ".join(layout_problems(entry, final))
        raise DatasetError(
            f"{final} exists but is incomplete ({missing}); complete it or move it away, "
            f"then fetch again"
        )
    try:
        root.mkdir(parents=True, exist_ok=True)
        _remove_stale_temps(root, f".{entry.name}.")
        staging = _make_temp_dir(root, f".{entry.name}.", ".partial")
    except OSError as exc:
        raise DatasetError(
            f"cannot write to {root} ({exc.strerror}); set ${ENV_DATA} to a writable folder"
        ) from exc

    downloads: list[Download] = []
    try:
        for src in entry.sources:
            url = _source_url(entry, src, base_url)
            log.info("downloading %s", url)
            if src.format == "file":
                downloads.append(_download(url, staging / src.path, src, progress=progress))
                continue
            archive = staging / f".download.{PurePosixPath(src.path).name}"
            downloads.append(_download(url, archive, src, progress=progress))
            extract_archive(
                archive, staging / src.dest, src.format, strip_components=src.strip_components
            )
            archive.unlink()
        problems = layout_problems(entry, staging)
        if problems:
            raise DatasetError(
                f"downloaded {entry.name} does not have the expected layout: " + "; ".join(problems)
            )
        _write_marker(staging, {"dataset": entry.name, "downloads": [asdict(d) for d in downloads]})
        _replace_dir(staging, final, lambda t: not layout_problems(entry, t))
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    for d in downloads:
        if not d.pinned:
            log.warning(
                "sha256 of %s is not pinned in the registry (unknown offline); computed %s",
                d.path,
                d.sha256,
            )
    return FetchResult(final, tuple(downloads))


def fetch(
    name: str,
    *,
    progress: bool = True,
    base_url: str | None = None,
    entry: DatasetEntry | None = None,
) -> Path:
    """The folder of dataset ``name``, downloading it into ``data_dir()/<name>`` if absent.

    Present (``locate``) means no download. Otherwise every source is downloaded (progress bar
    on stderr when ``progress``), its sha256 verified when the registry knows it (a mismatch
    deletes the download), archives are unpacked safely, the layout is checked, and the
    finished folder is renamed into place. ``base_url`` (or ``$DMG_DATASETS_BASE_URL``) replaces
    the upstream hosts: files are then read from ``{base_url}/{name}/{source.path}``.
    ``entry`` overrides the registry entry (tests). Raises ``ManualDownloadRequired`` for
    datasets that must be downloaded by hand, ``DatasetError`` for everything else.
    """
    return fetch_report(name, progress=progress, base_url=base_url, entry=entry).path
