"""Dataset registry, locate and fetch, offline: archives built here are served by a loopback
HTTP server; ``locate`` is also checked on the real shared data layout."""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import re
import socket
import tarfile
import threading
import time
import zipfile
from collections.abc import Iterator
from dataclasses import replace
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import platformdirs
import pytest

from dmg.cli import datasets as cli_ds
from dmg.io import datasets as ds
from dmg.io.bvh import read_bvh

TINY_BVH = """HIERARCHY
ROOT Hips
{
  OFFSET 0.0 0.0 0.0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT Spine
  {
    OFFSET 0.0 10.0 0.0
    CHANNELS 3 Zrotation Xrotation Yrotation
    End Site
    {
      OFFSET 0.0 10.0 0.0
    }
  }
}
MOTION
Frames: 3
Frame Time: 0.0333333
0.0 90.0 0.0 0.0 0.0 0.0 0.0 0.0 0.0
1.0 90.0 0.0 5.0 0.0 0.0 10.0 0.0 0.0
2.0 90.0 0.0 10.0 0.0 0.0 20.0 0.0 0.0
"""


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _zip_bytes(members: dict[str, str]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, text in members.items():
            zf.writestr(name, text)
    return buf.getvalue()


def _tar_xz_bytes(members: dict[str, str]) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:xz") as tf:
        for name, text in members.items():
            data = text.encode()
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tf.addfile(info, io.BytesIO(data))
    return buf.getvalue()


@pytest.fixture()
def dirs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> tuple[Path, Path]:
    """A fresh, empty ``$DMG_DATA`` and ``$DMG_CACHE``; no mirror from the environment."""
    data, cache = tmp_path / "data", tmp_path / "cache"
    monkeypatch.setenv(ds.ENV_DATA, str(data))
    monkeypatch.setenv(ds.ENV_CACHE, str(cache))
    monkeypatch.delenv(ds.ENV_BASE_URL, raising=False)
    return data, cache


class _Server:
    def __init__(self, root: Path) -> None:
        self.root = root
        self.requests: list[str] = []
        requests = self.requests

        class Handler(SimpleHTTPRequestHandler):
            def __init__(self, *args: object, **kwargs: object) -> None:
                super().__init__(*args, directory=str(root), **kwargs)  # type: ignore[arg-type]

            def do_GET(self) -> None:  # noqa: N802 (http.server API)
                requests.append(self.path)
                super().do_GET()

            def log_message(self, format: str, *args: object) -> None:  # noqa: A002
                pass

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}"

    def put(self, rel: str, data: bytes) -> None:
        path = self.root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)


@pytest.fixture()
def server(tmp_path: Path) -> Iterator[_Server]:
    srv = _Server(tmp_path / "www")
    srv.root.mkdir()
    thread = threading.Thread(target=srv.httpd.serve_forever, args=(0.02,), daemon=True)
    thread.start()
    try:
        yield srv
    finally:
        srv.httpd.shutdown()
        srv.httpd.server_close()
        thread.join(5)


LABELS = "walk\nrun\n"


@pytest.fixture()
def tiny(server: _Server) -> ds.DatasetEntry:
    """A dataset of 4 BVH clips from a zip, a tar.xz (with a top folder to strip) and a plain
    unpinned text file, published on the loopback server under ``tiny/``."""
    zdata = _zip_bytes({"data/a.bvh": TINY_BVH, "data/b.bvh": TINY_BVH})
    tdata = _tar_xz_bytes({"top/more/c.bvh": TINY_BVH, "top/more/d.bvh": TINY_BVH})
    server.put("tiny/clips.zip", zdata)
    server.put("tiny/more.tar.xz", tdata)
    server.put("tiny/cfg/labels.txt", LABELS.encode())
    dead = "http://upstream.invalid/tiny"  # never used: every test passes a base URL
    return ds.DatasetEntry(
        name="tiny",
        description="test dataset",
        license="CC0",
        citation="none",
        homepage=dead,
        layout=(ds.LayoutRule("**/*.bvh", 4), ds.LayoutRule("cfg/labels.txt", 1)),
        fps=30.0,
        file_format="bvh",
        sources=(
            ds.Source(f"{dead}/clips.zip", "clips.zip", "zip", _sha(zdata), len(zdata)),
            ds.Source(
                f"{dead}/more.tar.xz", "more.tar.xz", "tar.xz", _sha(tdata), strip_components=1
            ),
            ds.Source(f"{dead}/cfg/labels.txt", "cfg/labels.txt"),
        ),
    )


def _tree(root: Path) -> list[str]:
    """Every path under ``root``, hidden ones included, relative and sorted."""
    return sorted(str(p.relative_to(root)) for p in root.rglob("*")) if root.exists() else []


def _cli(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="dmg")
    cli_ds.register_cli(parser.add_subparsers(dest="command"))
    args = parser.parse_args(argv)
    return int(args.func(args))


# --------------------------------------------------------------------------------------------
# fetch
# --------------------------------------------------------------------------------------------


def test_fetch_downloads_verifies_unpacks_then_reuses(dirs, server, tiny) -> None:
    data, _ = dirs
    result = ds.fetch_report("tiny", entry=tiny, base_url=server.url, progress=False)

    assert result.path == data / "tiny"
    assert sorted(server.requests) == [
        "/tiny/cfg/labels.txt",
        "/tiny/clips.zip",
        "/tiny/more.tar.xz",
    ]
    files = _tree(result.path)
    for rel in ("data/a.bvh", "data/b.bvh", "more/c.bvh", "more/d.bvh", "cfg/labels.txt"):
        assert rel in files, files
    assert not any(f.endswith((".zip", ".xz", ".part", ".tmp")) for f in files), files
    # Only the finished folder in data_dir: no staging folder, no archive left behind.
    assert sorted(p.name for p in data.iterdir()) == ["tiny"]
    motion = read_bvh(result.path / "more" / "c.bvh")
    assert motion.num_frames == 3 and motion.fps == pytest.approx(30.0, rel=1e-4)

    by_path = {d.path: d for d in result.downloads}
    assert by_path["clips.zip"].pinned and by_path["more.tar.xz"].pinned
    assert not by_path["cfg/labels.txt"].pinned
    assert by_path["cfg/labels.txt"].sha256 == _sha(LABELS.encode())

    # Present now: locate finds it and a second fetch downloads nothing.
    assert ds.locate("tiny", entry=tiny) == result.path
    again = ds.fetch_report("tiny", entry=tiny, base_url=server.url, progress=False)
    assert again.path == result.path and not again.downloaded
    assert len(server.requests) == 3


def test_cli_fetch_via_registry_and_env_base_url(dirs, server, tiny, monkeypatch, capsys) -> None:
    data, _ = dirs
    monkeypatch.setitem(ds.REGISTRY, "tiny", tiny)
    monkeypatch.setenv(ds.ENV_BASE_URL, server.url + "/")
    assert _cli(["datasets", "fetch", "tiny"]) == 0
    out, err = capsys.readouterr()
    assert out.strip() == str(data / "tiny")
    assert "B/s" in err  # the tqdm progress bar went to stderr, not stdout
    # The computed sha256 of the unpinned file is printed, and said to be unpinned.
    line = next(x for x in err.splitlines() if x.startswith("UNPINNED"))
    assert "cfg/labels.txt" in line and _sha(LABELS.encode()) in line
    assert any(x.startswith("verified") and "clips.zip" in x for x in err.splitlines())

    assert _cli(["datasets", "fetch", "tiny", "--no-progress"]) == 0
    out, err = capsys.readouterr()
    assert "nothing downloaded" in err and len(server.requests) == 3

    assert _cli(["datasets", "list", "--json"]) == 0
    rows = {r["name"]: r for r in json.loads(capsys.readouterr().out)}
    assert rows["tiny"]["present"] and rows["tiny"]["path"] == str(data / "tiny")
    assert rows["tiny"]["size_bytes"] > 4 * len(TINY_BVH)


def test_checksum_mismatch_deletes_download_and_leaves_nothing(dirs, server, tiny) -> None:
    data, _ = dirs
    zip_src = tiny.sources[0]
    bad = replace(tiny, sources=(replace(zip_src, sha256="0" * 64), *tiny.sources[1:]))
    with pytest.raises(ds.DatasetError, match="checksum mismatch.*deleted"):
        ds.fetch("tiny", entry=bad, base_url=server.url, progress=False)
    assert _tree(data) == []
    assert ds.locate("tiny", entry=bad) is None


def test_layout_mismatch_fails_and_leaves_nothing(dirs, server, tiny) -> None:
    data, _ = dirs
    strict = replace(tiny, layout=(ds.LayoutRule("**/*.bvh", 5),))
    with pytest.raises(ds.DatasetError, match=r"\*\*/\*\.bvh: 4 files, expected at least 5"):
        ds.fetch("tiny", entry=strict, base_url=server.url, progress=False)
    assert _tree(data) == []


def test_http_error_is_reported(dirs, server, tiny) -> None:
    data, _ = dirs
    missing = replace(tiny, sources=(*tiny.sources, ds.Source("x", "absent.txt")))
    with pytest.raises(ds.DatasetError, match="HTTP 404.*absent.txt"):
        ds.fetch("tiny", entry=missing, base_url=server.url, progress=False)
    assert _tree(data) == []


def test_no_network_is_reported(dirs, tiny) -> None:
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(ds.DatasetError, match="cannot reach 127.0.0.1.*no network"):
        ds.fetch("tiny", entry=tiny, base_url=f"http://127.0.0.1:{port}", progress=False)
    assert _tree(dirs[0]) == []


def test_unknown_name_lists_known(dirs, capsys) -> None:
    with pytest.raises(ds.DatasetError, match="unknown dataset 'nope'.*bandai-namco-1.*hdm05"):
        ds.fetch("nope")
    with pytest.raises(ds.DatasetError, match="unknown dataset"):
        ds.locate("nope")
    assert _cli(["datasets", "fetch", "nope"]) == 1
    assert "cmu-asfamc" in capsys.readouterr().err


def test_hdm05_is_manual_and_found_once_placed(dirs, capsys) -> None:
    data, _ = dirs
    with pytest.raises(ds.ManualDownloadRequired) as info:
        ds.fetch("hdm05")
    msg = str(info.value)
    assert "resources.mpi-inf.mpg.de/HDM05" in msg and str(data / "hdm05") in msg
    assert _cli(["datasets", "fetch", "hdm05"]) == cli_ds.EXIT_MANUAL
    err = capsys.readouterr().err
    assert "manual download required" in err and "register" in err.lower()
    assert _tree(data) == []  # nothing pretended

    # Placed by hand (any sub-folders): located, and fetch returns it.
    (data / "hdm05" / "asf").mkdir(parents=True)
    (data / "hdm05" / "asf" / "HDM_bd.asf").write_text("# asf")
    (data / "hdm05" / "HDM_bd_01-01_01_120.amc").write_text("# amc")
    assert ds.locate("hdm05") == data / "hdm05"
    assert ds.fetch("hdm05") == data / "hdm05"


def test_incomplete_user_folder_is_not_used_nor_deleted(dirs, server, tiny) -> None:
    data, _ = dirs
    (data / "tiny").mkdir(parents=True)
    (data / "tiny" / "mine.bvh").write_text(TINY_BVH)
    assert ds.locate("tiny", entry=tiny) is None
    assert ds.status("tiny", entry=tiny).state == "incomplete"
    with pytest.raises(ds.DatasetError, match="exists but is incomplete"):
        ds.fetch("tiny", entry=tiny, base_url=server.url, progress=False)
    assert (data / "tiny" / "mine.bvh").is_file() and server.requests == []


@pytest.mark.parametrize(
    "fmt,member", [("zip", "../evil.bvh"), ("zip", "/abs.bvh"), ("tar.xz", "a/../../evil.bvh")]
)
def test_unsafe_archive_members_are_rejected(tmp_path, fmt, member) -> None:
    archive = tmp_path / f"bad.{fmt}"
    build = _zip_bytes if fmt == "zip" else _tar_xz_bytes
    archive.write_bytes(build({"ok.bvh": TINY_BVH, member: "x"}))
    dest = tmp_path / "out" / "inner"
    with pytest.raises(ds.DatasetError, match="unsafe archive member"):
        ds.extract_archive(archive, dest, fmt)
    assert not (tmp_path / "out" / "evil.bvh").exists() and not (tmp_path / "evil.bvh").exists()


def test_tar_links_are_rejected(tmp_path) -> None:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tf:
        info = tarfile.TarInfo("link.bvh")
        info.type = tarfile.SYMTYPE
        info.linkname = "/etc/passwd"
        tf.addfile(info)
    archive = tmp_path / "l.tar.gz"
    archive.write_bytes(buf.getvalue())
    with pytest.raises(ds.DatasetError, match="link or device"):
        ds.extract_archive(archive, tmp_path / "out", "tar.gz")
    assert not (tmp_path / "out" / "link.bvh").exists()


# --------------------------------------------------------------------------------------------
# locate / unpack once
# --------------------------------------------------------------------------------------------


def _small_bandai2(data: Path, n: int = 3, tag: str = "") -> ds.DatasetEntry:
    """A small ``bandai-namco-2.tar.xz`` in ``data`` shaped like the real one (a top folder
    ``bandai-namco-2/``), and the real registry entry adjusted to its size and checksum."""
    members = {f"bandai-namco-2/data/dataset-2_walk_normal_{i:03d}.bvh": TINY_BVH for i in range(n)}
    members["bandai-namco-2/cfg/content_label.txt"] = "walk" + tag
    blob = _tar_xz_bytes(members)
    data.mkdir(parents=True, exist_ok=True)
    (data / "bandai-namco-2.tar.xz").write_bytes(blob)
    real = ds.REGISTRY["bandai-namco-2"]
    packed = replace(real.packed[0], sha256=_sha(blob), size=len(blob))
    return replace(real, layout=(ds.LayoutRule("data/*.bvh", n),), packed=(packed,))


def test_packed_archive_is_unpacked_once_into_cache(dirs, monkeypatch) -> None:
    data, cache = dirs
    entry = _small_bandai2(data)
    calls = []
    real_extract = ds.extract_archive

    def counting_extract(*args, **kwargs):
        calls.append(args[0])
        return real_extract(*args, **kwargs)

    monkeypatch.setattr(ds, "extract_archive", counting_extract)

    assert ds.status("bandai-namco-2", entry=entry).state == "archive"
    assert not (cache / "unpacked").exists()  # status never unpacks
    path = ds.locate("bandai-namco-2", entry=entry)
    assert path == cache / "unpacked" / "bandai-namco-2"
    assert len(list(path.glob("data/*.bvh"))) == 3  # top folder stripped
    assert (path / ds.MARKER).is_file()
    assert sorted(p.name for p in path.parent.iterdir()) == ["bandai-namco-2"]  # no temp left
    assert ds.status("bandai-namco-2", entry=entry).state == "unpacked"

    assert ds.locate("bandai-namco-2", entry=entry) == path
    assert len(calls) == 1  # reused

    # An unpack without its marker (interrupted) is never trusted: redone.
    (path / ds.MARKER).unlink()
    assert ds.locate("bandai-namco-2", entry=entry) == path
    assert len(calls) == 2 and (path / ds.MARKER).is_file()

    # A changed archive is unpacked again.
    time.sleep(0.01)
    entry = _small_bandai2(data, n=4, tag="-v2")
    assert ds.locate("bandai-namco-2", entry=entry) == path
    assert len(calls) == 3 and len(list(path.glob("data/*.bvh"))) == 4
    assert (path / "cfg" / "content_label.txt").read_text() == "walk-v2"


def test_corrupt_packed_archive_fails_and_is_kept(dirs) -> None:
    data, cache = dirs
    entry = _small_bandai2(data)
    entry = replace(entry, packed=(replace(entry.packed[0], sha256="f" * 64),))
    with pytest.raises(ds.DatasetError, match="checksum mismatch"):
        ds.locate("bandai-namco-2", entry=entry)
    assert (data / "bandai-namco-2.tar.xz").is_file()  # the user's file: not ours to delete
    assert not (cache / "unpacked" / "bandai-namco-2").exists()


def test_locate_real_shared_layout_without_unpacking(shared_data, tmp_path, monkeypatch) -> None:
    monkeypatch.setenv(ds.ENV_DATA, str(shared_data))
    monkeypatch.setenv(ds.ENV_CACHE, str(tmp_path / "cache"))
    assert ds.locate("bandai-namco-1") == shared_data / "bandai-namco-1"
    assert len(list((shared_data / "bandai-namco-1").glob("data/*.bvh"))) == 174
    assert ds.locate("cmu-asfamc") == shared_data / "cmu-asfamc"
    assert ds.locate("hdm05") is None
    st = ds.status("bandai-namco-2")
    assert st.state == "archive" and st.path == shared_data / "bandai-namco-2.tar.xz"
    assert not (tmp_path / "cache").exists()

    # list: every registry entry, present where expected, without unpacking anything.
    rows = {r["name"]: r for r in cli_ds.list_rows(sorted(ds.REGISTRY))}
    assert set(rows) == {"bandai-namco-1", "bandai-namco-2", "cmu-asfamc", "hdm05"}
    assert rows["bandai-namco-1"]["present"] and rows["cmu-asfamc"]["present"]
    assert rows["hdm05"]["manual_download"] and not rows["hdm05"]["present"]
    assert not (tmp_path / "cache").exists()


@pytest.mark.slow
def test_locate_unpacks_real_bandai2_once(shared_data, tmp_path, monkeypatch) -> None:
    monkeypatch.setenv(ds.ENV_DATA, str(shared_data))
    monkeypatch.setenv(ds.ENV_CACHE, str(tmp_path / "cache"))
    calls: list[Path] = []
    real_extract = ds.extract_archive

    def counting_extract(*args, **kwargs):
        calls.append(args[0])
        return real_extract(*args, **kwargs)

    hashed: list[Path] = []
    real_sha256 = ds.sha256_file

    def counting_sha256(p):
        hashed.append(p)
        return real_sha256(p)

    monkeypatch.setattr(ds, "extract_archive", counting_extract)
    monkeypatch.setattr(ds, "sha256_file", counting_sha256)
    path = ds.locate("bandai-namco-2")  # verifies the pinned sha256, unpacks (~10 s)
    assert path == tmp_path / "cache" / "unpacked" / "bandai-namco-2"
    assert calls == hashed == [shared_data / "bandai-namco-2.tar.xz"]
    assert len(list(path.glob("data/*.bvh"))) == 2601
    assert (path / "cfg" / "style_label.txt").is_file()
    marker_mtime = (path / ds.MARKER).stat().st_mtime_ns
    # The second call reuses the unpack: no hashing, no extraction, the marker is untouched.
    assert ds.locate("bandai-namco-2") == path
    assert len(calls) == len(hashed) == 1
    assert (path / ds.MARKER).stat().st_mtime_ns == marker_mtime
    motion = read_bvh(next(iter(sorted(path.glob("data/*.bvh")))))
    assert motion.fps == pytest.approx(30.0, rel=1e-3)
    # "same joint names as dataset 1" (shared/data/README.md)
    d1 = read_bvh(next(iter(sorted((shared_data / "bandai-namco-1" / "data").glob("*.bvh")))))
    assert motion.skeleton.names == d1.skeleton.names


# --------------------------------------------------------------------------------------------
# registry and folders
# --------------------------------------------------------------------------------------------


def test_registry_entries_are_complete(shared_data) -> None:
    hex64 = re.compile(r"[0-9a-f]{64}")
    for name, e in ds.REGISTRY.items():
        assert e.name == name and e.license and e.citation and e.homepage and e.description
        assert e.fps > 0 and e.layout and all(r.min_count >= 1 for r in e.layout)
        assert bool(e.sources) != (e.manual is not None), name  # downloadable xor manual
        for s in e.sources + e.packed:
            assert s.sha256 is None or hex64.fullmatch(s.sha256), (name, s.path)
            assert s.format == "file" or s in e.packed or s.url.startswith("https://")
    assert ds.REGISTRY["cmu-asfamc"].fps == 120 and ds.REGISTRY["bandai-namco-1"].fps == 30
    assert len(ds.REGISTRY["cmu-asfamc"].sources) == 16  # 2 ASF + 14 AMC
    # The pinned checksum of the shared archive is the one its README publishes.
    readme = (shared_data / "README.md").read_text()
    published = re.search(r"bandai-namco-2\.tar\.xz`?:\s*([0-9a-f]{64})", readme)
    assert published and ds.REGISTRY["bandai-namco-2"].packed[0].sha256 == published.group(1)
    assert (
        ds.REGISTRY["bandai-namco-2"].packed[0].size
        == (shared_data / "bandai-namco-2.tar.xz").stat().st_size
    )


def test_data_and_cache_dirs_follow_env(tmp_path, monkeypatch) -> None:
    monkeypatch.delenv(ds.ENV_DATA, raising=False)
    monkeypatch.delenv(ds.ENV_CACHE, raising=False)
    assert ds.cache_dir() == Path(platformdirs.user_cache_dir("dmg"))
    assert ds.data_dir() == Path(platformdirs.user_cache_dir("dmg")) / "data"
    monkeypatch.setenv(ds.ENV_CACHE, str(tmp_path / "c"))
    assert ds.data_dir() == tmp_path / "c" / "data"
    monkeypatch.setenv(ds.ENV_DATA, str(tmp_path / "d"))
    assert ds.data_dir() == tmp_path / "d" and ds.cache_dir() == tmp_path / "c"


def test_unwritable_data_dir_fetch_error(tmp_path, monkeypatch, tiny, server) -> None:
    # A data folder under a regular file cannot be created, even by root (unlike chmod 555).
    (tmp_path / "file").write_text("")
    monkeypatch.setenv(ds.ENV_DATA, str(tmp_path / "file" / "data"))
    monkeypatch.setenv(ds.ENV_CACHE, str(tmp_path / "cache"))
    with pytest.raises(ds.DatasetError, match="cannot write to .*DMG_DATA"):
        ds.fetch("tiny", entry=tiny, base_url=server.url, progress=False)
    assert server.requests == []


def test_fetch_real_cmu_entry_from_a_mirror_of_the_shared_copy(dirs, server, shared_data) -> None:
    """The real registry entry (paths, layout) end to end, with the shared files as mirror."""
    data, _ = dirs
    (server.root / "cmu-asfamc").symlink_to(shared_data / "cmu-asfamc")
    result = ds.fetch_report("cmu-asfamc", base_url=server.url, progress=False)
    assert result.path == data / "cmu-asfamc" and len(server.requests) == 16
    assert not any(d.pinned for d in result.downloads)  # CMU checksums are unknown offline
    for d in result.downloads:
        assert d.sha256 == ds.sha256_file(shared_data / "cmu-asfamc" / d.path), d.path
    assert (result.path / "02" / "02_10.amc").read_bytes() == (
        shared_data / "cmu-asfamc" / "02" / "02_10.amc"
    ).read_bytes()
    assert ds.locate("cmu-asfamc") == result.path
