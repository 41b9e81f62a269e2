"""The index build's compiled kernels. The MOTION reader (dmg.io.numparse) against
np.loadtxt: the same float64 bits on real files and on generated decimals, and ``None`` (so
the caller falls back to loadtxt and its error message) for anything that is not a decimal
table. The build's FK against Motion.fk, the contacts' blip filter against scipy's, and
the index file written with the kd-tree after the store."""

from __future__ import annotations

import dataclasses
import io
import tempfile
import threading
from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage

from dmg.index import Database, build, fileformat
from dmg.index.build import fk_positions
from dmg.index.fileformat import (
    INDEX_VERSION,
    _coalesced,
    _shared_if_strings,
    read_index,
    write_index,
)
from dmg.index.spill import spill, unspill
from dmg.index.store import STORE_ARRAYS
from dmg.io import bvh, load_motion, numparse
from dmg.motion import contacts
from dmg.motion.contacts import FLOOR_PERCENTILE, _dilate3, _erode3, floor_levels
from dmg.motion.rigmap import joint_roles_of


def _loadtxt(body: bytes) -> np.ndarray:
    return np.loadtxt(io.BytesIO(body), dtype=np.float64, ndmin=2, comments=None)


def _body(path: Path) -> bytes:
    raw = path.read_bytes()
    at = raw.index(b"Frame Time:")
    return raw[raw.index(b"\n", at) + 1 :]


def test_real_files_bit_identical(shared_data: Path) -> None:
    files = sorted((shared_data / "bandai-namco-1" / "data").glob("*.bvh"))[::12]
    assert len(files) >= 10
    for f in files:
        body = _body(f)
        got = numparse.parse_table(body)
        assert got is not None, f.name
        want = _loadtxt(body)
        assert got.shape == want.shape, f.name
        # Bits, not values: -0.0 keeps its sign, as strtod gives it.
        assert np.array_equal(got.view(np.int64), want.view(np.int64)), f.name


@pytest.mark.parametrize("fmt", ["%.6f", "%.3f", "%.1f", "%.0f", "%.9f", "%.15g", "%g", "%.6E"])
def test_generated_decimals_bit_identical(fmt: str) -> None:
    rng = np.random.default_rng(7)
    x = rng.normal(scale=[[1.0, 30.0, 180.0, 1e4, 1e-3]], size=(200, 5))
    text = "\n".join(" ".join(fmt % v for v in row) for row in x) + "\n"
    body = text.encode()
    want = _loadtxt(body)
    got = numparse.parse_table(body)
    assert got is not None
    assert np.array_equal(got.view(np.int64), want.view(np.int64))


def test_layouts_it_accepts() -> None:
    got = numparse.parse_table(b"  1 -2.5\t+3.\r\n\n.25 -0 7E+2\n")
    assert got is not None
    assert got.tolist() == [[1.0, -2.5, 3.0], [0.25, 0.0, 700.0]]
    assert np.signbit(got[1, 1])
    got = numparse.parse_table(b"4 5 6")  # no final newline
    assert got is not None and got.shape == (1, 3)


def test_values_beyond_the_exact_path() -> None:
    body = (b"1.50341e-18 1234567890123456 0.12345678901234567890123\n"
            b"-1e-300 12345678901234567890 2.5e+30\n" * 3)
    got = numparse.parse_table(body)
    assert got is not None
    assert np.array_equal(got.view(np.int64), _loadtxt(body).view(np.int64))


@pytest.mark.parametrize("body", [
    b"1 2 3\n4 5\n",  # ragged
    b"1e 2 3\n",
    b"nan 1\n",
    b"inf 1\n",
    b"1.2.3 4\n",
    b"- 4\n",
    b". 4\n",
    b"1,5 4\n",
    b"\n  \n",
    b"",
])
def test_falls_back_on_anything_else(body: bytes) -> None:
    assert numparse.parse_table(body) is None


def test_read_bvh_same_motion_either_way(
    shared_data: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = sorted((shared_data / "bandai-namco-1" / "data").glob("dataset-1_run_*.bvh"))[0]
    numparse.warm()
    fast = bvh.read_bvh(path)
    monkeypatch.setattr(numparse, "worth", lambda n: False)
    slow = bvh.read_bvh(path)
    np.testing.assert_array_equal(fast.local_rotations, slow.local_rotations)
    np.testing.assert_array_equal(fast.root_positions, slow.root_positions)
    np.testing.assert_array_equal(fast.skeleton.offsets, slow.skeleton.offsets)


def test_malformed_file_still_names_the_line(tmp_path: Path) -> None:
    numparse.warm()
    good = (
        "HIERARCHY\nROOT Hips\n{\n  OFFSET 0 0 0\n  CHANNELS 6 Xposition Yposition Zposition "
        "Zrotation Xrotation Yrotation\n  End Site\n  {\n    OFFSET 0 10 0\n  }\n}\n"
        "MOTION\nFrames: 2\nFrame Time: 0.033333\n"
    )
    p = tmp_path / "bad.bvh"
    p.write_text(good + "0 90 0 0 0 0\n0 90 0 0 x 0\n")
    with pytest.raises(bvh.MotionFormatError, match=r"bad\.bvh:15: bad MOTION data"):
        bvh.read_bvh(p)


def test_build_fk_matches_motion_fk(shared_data: Path) -> None:
    """The build's compiled FK against Motion.fk on Bandai and CMU clips, several at once
    (bone-length variants concatenated, as a build's worker does)."""
    bandai = sorted((shared_data / "bandai-namco-1" / "data").glob("*.bvh"))[:3]
    cmu = sorted((shared_data / "cmu-asfamc").rglob("*.amc"))[:2]
    for group in (bandai, cmu):
        motions = [load_motion(p) for p in group]
        got = fk_positions(motions)
        want = np.concatenate([m.fk()[1] for m in motions]).astype(np.float32)
        assert got.shape == want.shape
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-6)


@pytest.mark.parametrize("frames", [1, 2, 3, 4, 7, 60])
def test_contact_blip_filter_is_scipy_closing_then_opening(frames: int) -> None:
    """The contacts' blip filter written with slices gives scipy.ndimage's closing (kept
    where already on) then opening, border off, on random flags of every density."""
    rng = np.random.default_rng(frames)
    for density in (0.1, 0.5, 0.9):
        for _ in range(40):
            x = rng.random((frames, 4)) < density
            want = ndimage.binary_closing(x, structure=np.ones((3, 1)), border_value=0) | x
            want = ndimage.binary_opening(want, structure=np.ones((3, 1)))
            got = _dilate3(_erode3(_erode3(_dilate3(x)) | x))
            assert np.array_equal(got, want), x.astype(int).T


@pytest.mark.parametrize("sync_step", [1 << 26, 64])
def test_index_file_with_a_tail_written_after_the_store(tmp_path: Path, sync_step: int,
                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    """Arrays fetched after the others (the kd-tree, built while the store is written) read
    back intact, checksums verified, and the reserved header room holds the widest tail;
    also with the writer's background syncs after every few parts (``sync_step`` bytes)."""
    monkeypatch.setattr(fileformat, "_SYNC_STEP", sync_step)
    meta = {"version": INDEX_VERSION, "skeleton": {"end_sites": [[np.nan, 0.0, 1.0]]}}
    rng = np.random.default_rng(1)
    first = {"a": [rng.normal(size=(5, 3)), rng.normal(size=(7, 3))],
             "b": np.arange(12, dtype=np.int16)}
    late = {"t": rng.normal(size=(3, 2, 2)), "u": np.array([2**62, 5], np.int64)}
    path = tmp_path / "x.dmgidx"
    write_index(path, first, meta, tail=lambda: late, tail_names=("t", "u"))
    arrays, got_meta = read_index(path, ["a", "b", "t", "u"], verify=True)
    np.testing.assert_array_equal(arrays["a"], np.concatenate(first["a"]))
    np.testing.assert_array_equal(arrays["b"], first["b"])
    np.testing.assert_array_equal(arrays["t"], late["t"])
    np.testing.assert_array_equal(arrays["u"], late["u"])
    assert np.isnan(got_meta["skeleton"]["end_sites"][0][0])
    with pytest.raises(ValueError, match="array v"):
        write_index(tmp_path / "y.dmgidx", first, meta, tail=lambda: {"v": np.zeros(2)},
                    tail_names=("t",))
    assert not (tmp_path / "y.dmgidx").exists()  # nothing half-written


@pytest.mark.parametrize("frames", [1, 2, 3, 30, 51, 52, 333, 4097])
def test_floor_levels_is_numpy_percentile(frames: int) -> None:
    """The floor level written out gives np.percentile's own bits (every index's contacts
    were detected with it), for one column, many, NaN columns and every frame count."""
    rng = np.random.default_rng(frames)
    for shape in ((frames,), (frames, 4), (frames, 2, 3)):
        x = rng.normal(size=shape) * rng.choice([0.01, 1.0, 100.0])
        if x.ndim == 2:
            x[rng.integers(frames), 1] = np.nan
        want = np.percentile(x, FLOOR_PERCENTILE, axis=0)
        got = floor_levels(x)
        assert np.shape(got) == np.shape(want)
        assert np.array_equal(np.asarray(got).view(np.int64), np.asarray(want).view(np.int64))


def test_build_fk_takes_read_only_arrays(shared_data: Path) -> None:
    """An index's memory-mapped rotations are read-only: FK over them works."""
    m = load_motion(sorted((shared_data / "bandai-namco-1" / "data").glob("*.bvh"))[0])
    want = fk_positions([m])
    lrot = np.array(m.local_rotations)
    lrot.setflags(write=False)
    np.testing.assert_array_equal(fk_positions([dataclasses.replace(m, local_rotations=lrot)]),
                                  want)


@pytest.mark.parametrize("other_thread", [False, True], ids=["forked", "fork-server"])
def test_pool_build_equals_serial_build(shared_data: Path, tmp_path: Path,
                                        other_thread: bool) -> None:
    """Clips sent back from the worker pool packed per chunk (through spill files) make the
    same index as a build in this process, array for array: with workers forked from this
    process, and from the fork server when another thread runs here. The spill folder is
    gone afterwards."""
    files = sorted((shared_data / "bandai-namco-1" / "data").glob("*.bvh"))[:24]
    stop = threading.Event()
    runner = threading.Thread(target=stop.wait, daemon=True)
    if other_thread:
        runner.start()
    tempfile.tempdir = str(tmp_path)  # where the build's spill folder goes
    try:
        method = build._pool_context().get_start_method()
        pooled = Database.build(files, progress=False, workers=2)
    finally:
        tempfile.tempdir = None
        stop.set()
    if other_thread:
        assert method == "forkserver"
    serial = Database.build(files, progress=False, workers=1)
    assert pooled.clip_names == serial.clip_names
    for name in STORE_ARRAYS:
        np.testing.assert_array_equal(getattr(pooled, name), getattr(serial, name), err_msg=name)
    assert list(tmp_path.glob("dmg-build-*")) == []


def test_chunk_arrays_through_the_pipe_when_no_spill_file(shared_data: Path,
                                                          tmp_path: Path) -> None:
    """A spill folder that cannot take a file (gone, read-only, full) sends the chunk's
    arrays through the pool's pipe instead: the same clips."""
    files = [str(f) for f in sorted((shared_data / "bandai-namco-1" / "data").glob("*.bvh"))[:3]]
    spilled = build._unpack(build._read_packed(files, folder=str(tmp_path)))
    piped = build._read_packed(files, folder=str(tmp_path / "gone"))
    assert isinstance(piped[1], dict)
    for a, b in zip(spilled, build._unpack(piped), strict=True):
        assert isinstance(a, build.Clip) and isinstance(b, build.Clip)
        for name in ("lrot", "rpos", "gpos", "features", "contacts"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert list(tmp_path.iterdir()) == []  # the spill file is deleted once mapped


def test_build_without_a_writable_temporary_folder(shared_data: Path, tmp_path: Path) -> None:
    """A temporary folder that does not exist (``TMPDIR`` pointing nowhere) still builds:
    the chunks come back through the pool's pipe."""
    files = sorted((shared_data / "bandai-namco-1" / "data").glob("*.bvh"))[:12]
    tempfile.tempdir = str(tmp_path / "missing")
    try:
        pooled = Database.build(files, progress=False, workers=2)
    finally:
        tempfile.tempdir = None
    serial = Database.build(files, progress=False, workers=1)
    for name in STORE_ARRAYS:
        np.testing.assert_array_equal(getattr(pooled, name), getattr(serial, name), err_msg=name)


def test_contacts_kernel_gives_numpy_flags(shared_data: Path) -> None:
    """The compiled contact detection (index builds) against the numpy one: the same flags
    on real clips of both datasets' rigs and on random walks, with and without floors."""
    m1 = load_motion(sorted((shared_data / "bandai-namco-1" / "data").glob("*.bvh"))[5])
    m2 = load_motion(next(iter(sorted(shared_data.glob("cmu*/**/*.amc")))))
    cases = [(fk_positions([m]), m.fps, joint_roles_of(m.skeleton).contact_joints, 0.9, None)
             for m in (m1, m2)]
    rng = np.random.default_rng(7)
    for i in range(200):
        F = int(rng.integers(2, 50))
        g = rng.normal(0, 0.03, (F, 4, 3)).cumsum(0)
        g[..., 1] = np.abs(g[..., 1]) * rng.uniform(0.1, 2)
        cases.append((g, 30.0, (1, 3), 0.9, None if i % 2 else rng.normal(0, 0.02, 2)))
    saved = contacts._KERNEL._compiled
    try:
        contacts._KERNEL._compiled = None  # the numpy path
        want = [contacts.detect_contacts(*c) for c in cases]
        contacts.warm()
        got = [contacts.detect_contacts(*c) for c in cases]
    finally:
        contacts._KERNEL._compiled = saved
    for i, (a, b) in enumerate(zip(want, got, strict=True)):
        np.testing.assert_array_equal(a, b, err_msg=f"case {i}")
    assert any(a.any() and not a.all() for a in want[:2])  # real clips step on and off


def test_find_sources_resolves_links_and_sorts_like_paths(tmp_path: Path) -> None:
    """Motion files under folders (any case of suffix), resolved, unique, in Path order; a
    link to a file counts as its target, a link to a folder is not followed."""
    (tmp_path / "a" / "deep").mkdir(parents=True)
    (tmp_path / "a-b").mkdir()
    for rel in ("a/x.bvh", "a/deep/y.AMC", "a-b/z.bvh", "a/notes.txt", "a/x.bvh.json"):
        (tmp_path / rel).write_text("")
    (tmp_path / "a" / "link.bvh").symlink_to(tmp_path / "a-b" / "z.bvh")
    (tmp_path / "a" / "folder-link").symlink_to(tmp_path / "a-b", target_is_directory=True)
    found = build.find_sources([tmp_path / "a", tmp_path / "a-b", tmp_path / "a" / "x.bvh"])
    want = sorted({(tmp_path / p).resolve() for p in ("a/x.bvh", "a/deep/y.AMC", "a-b/z.bvh")})
    assert found == want
    assert found.index((tmp_path / "a" / "x.bvh").resolve()) < found.index(
        (tmp_path / "a-b" / "z.bvh").resolve())  # ("a", ...) before ("a-b", ...), as Paths


def test_equal_clip_labels_are_one_dict_after_load(tmp_path: Path) -> None:
    """A header's equal label dicts come back as one shared dict (a 10 M-frame library has a
    few thousand label sets among 75k clips), with their values intact; other dicts do not."""
    hook = _shared_if_strings()
    walk = {"content": "walk", "style": "normal"}
    a, b = hook(dict(walk)), hook(dict(walk))
    c = hook({"content": "run", "style": "normal"})
    assert a is b and a == {"content": "walk", "style": "normal"} and c is not a
    mixed = {"fps": 30.0, "name": "x"}
    assert hook(dict(mixed)) is not hook(dict(mixed))  # not all strings: left alone
    meta = {"version": INDEX_VERSION, "skeleton": {"end_sites": [[0.0, 0.0, 0.0]]},
            "clip_labels": [{"content": "walk"}, {"content": "walk"}, {"content": "run"}]}
    write_index(tmp_path / "x.dmgidx", {"a": np.zeros((2, 3), np.float32)}, meta)
    _, back = read_index(tmp_path / "x.dmgidx", ["a"])
    labels = back["clip_labels"]
    assert labels == meta["clip_labels"] and labels[0] is labels[1] and labels[2] is not labels[0]


@pytest.mark.parametrize("other_thread", [False, True])
def test_build_arrays_on_small_pages_and_numpy_default_restored(other_thread: bool) -> None:
    """A build asks for no transparent huge pages (their synchronous compaction stalled a
    build's fresh arrays; see build.small_pages), in this process and in its workers, forked
    or from the fork server, and gives numpy its setting back afterwards, even on an error."""
    switch = build._hugepage_switch()
    if switch is None:
        pytest.skip("this numpy has no huge-page switch")
    state = np.core.multiarray._get_madvise_hugepage
    before = switch(True)
    stop = threading.Event()
    runner = threading.Thread(target=stop.wait, daemon=True)
    if other_thread:
        runner.start()
    try:
        with build.small_pages():
            assert state() is False
            with build.worker_pool(2) as pool:
                assert pool is not None
                assert {pool.submit(state).result() for _ in range(4)} == {False}
        assert state() is True
        with pytest.raises(KeyError), build.small_pages():
            raise KeyError("x")
        assert state() is True
    finally:
        stop.set()
        switch(bool(before))


def _numpy_euler(monkeypatch: pytest.MonkeyPatch) -> None:
    """The reader's Euler and normalize kernels off: numpy's form."""
    monkeypatch.setattr(bvh._EULER, "_compiled", None)
    monkeypatch.setattr(bvh._NORMALIZE, "_compiled", None)


def test_euler_kernels_give_numpy_rotations(shared_data: Path,
                                            monkeypatch: pytest.MonkeyPatch) -> None:
    """The compiled Euler product and normalize give the float32 bits of numpy's form on
    real files (the random-angle test below covers other rotation orders)."""
    files = sorted((shared_data / "bandai-namco-1" / "data").glob("*.bvh"))[::15]
    assert len(files) >= 8
    bvh.warm()
    fast = [bvh.read_bvh(p) for p in files]
    _numpy_euler(monkeypatch)
    for p, f in zip(files, fast, strict=True):
        slow = bvh.read_bvh(p)
        np.testing.assert_array_equal(f.local_rotations, slow.local_rotations, err_msg=str(p))
        assert f.local_rotations.dtype == np.float32


@pytest.mark.parametrize("order", ["zxy", "xyz", "zyx", "yxz"])
def test_euler_kernels_on_random_angles(order: str, tmp_path: Path,
                                        monkeypatch: pytest.MonkeyPatch) -> None:
    """The same bits on random angles up to the reader's limit, every rotation order, in a
    generated file: large angles, negative cosines and signed zeros included."""
    rng = np.random.default_rng(7)
    F = 300
    ang = rng.uniform(-360, 360, size=(F, 3, 3))
    ang[::7] = 0.0
    ang[3::11, :, 1] = -0.0
    ch = " ".join(f"{a.upper()}rotation" for a in order)
    lines = ["HIERARCHY", "ROOT Hips", "{", "OFFSET 0 0 0",
             f"CHANNELS 6 Xposition Yposition Zposition {ch}",
             "JOINT Spine", "{", "OFFSET 0 10 0", f"CHANNELS 3 {ch}",
             "JOINT Head", "{", "OFFSET 0 10 0", f"CHANNELS 3 {ch}",
             "End Site", "{", "OFFSET 0 5 0", "}", "}", "}", "}",
             "MOTION", f"Frames: {F}", "Frame Time: 0.033333"]
    pos = np.c_[np.linspace(0, 100, F), np.full(F, 90.0), np.zeros(F)]
    rows = np.concatenate([pos, ang.reshape(F, 9)], axis=1)
    lines += [" ".join(f"{x:.6f}" for x in r) for r in rows]
    path = tmp_path / "r.bvh"
    path.write_text("\n".join(lines) + "\n")
    bvh.warm()
    fast = bvh.read_bvh(path)
    _numpy_euler(monkeypatch)
    slow = bvh.read_bvh(path)
    np.testing.assert_array_equal(fast.local_rotations, slow.local_rotations)


def test_store_parts_written_as_runs_of_their_buffers(tmp_path: Path) -> None:
    # A build hands the save one view per clip of each chunk's buffer: consecutive views of
    # a buffer are written as one part; any other order, gap or buffer starts a new one. The
    # file must hold the parts' concatenation either way.
    rng = np.random.default_rng(3)
    a = rng.standard_normal((40, 3)).astype(np.float32)
    b = rng.standard_normal((25, 3)).astype(np.float32)
    parts = [a[0:5], a[5:5], a[5:17], a[17:40], b[0:10], b[12:20], b[10:12], a[0:3], b[20:25]]
    merged = _coalesced(parts)
    assert [p.shape[0] for p in merged] == [40, 10, 8, 2, 3, 5]
    assert all(np.shares_memory(p, a) or np.shares_memory(p, b) for p in merged)  # no copies
    write_index(tmp_path / "r.dmgidx", {"x": parts}, {"version": INDEX_VERSION, "skeleton": {
        "end_sites": np.zeros((1, 3)).tolist()}})
    got, _ = read_index(tmp_path / "r.dmgidx", ["x"])
    np.testing.assert_array_equal(got["x"], np.concatenate(parts))


def test_spilled_arrays_read_back_whole(tmp_path: Path) -> None:
    # Entries of odd byte sizes (bools, float32 rows of 3), from several parts, some empty:
    # each reads back as the parts' concatenation at its aligned offset, and the file is gone.
    rng = np.random.default_rng(5)
    arrays = {
        "a": [rng.standard_normal((n, 3)).astype(np.float32) for n in (7, 0, 5)],
        "b": [rng.random((n, 4)) < 0.5 for n in (3, 9)],
        "c": [rng.standard_normal((11,))[::2]],  # not contiguous
    }
    spilled = spill(arrays, str(tmp_path))
    assert all(off % 64 == 0 for _, _, _, off in spilled[1])
    got = unspill(spilled)
    for k, parts in arrays.items():
        np.testing.assert_array_equal(got[k], np.concatenate(parts))
        assert got[k].dtype == parts[0].dtype
    assert list(tmp_path.iterdir()) == []
