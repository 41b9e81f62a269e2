"""The motion database on real data: build facts, labels, bone-length variants, topology
checks, the index file (round trip, memory map, cache, corruption) and kNN against a
brute-force numpy search."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from dmg.index import labels as lab
from dmg.index.database import INDEX_MAGIC, INDEX_VERSION, Database, DatabaseError, find_sources
from dmg.io.asfamc import read_asf
from dmg.io.bvh import read_bvh

BANDAI1_FRAMES = 31_914
BANDAI1_CLIPS = 174
CMU_FRAMES = 22_897


@pytest.fixture(scope="module")
def bandai1_dir(shared_data) -> Path:
    d = shared_data / "bandai-namco-1"
    if not (d / "data").is_dir():
        pytest.skip(f"{d} not found")
    return d


@pytest.fixture(scope="module")
def cmu_dir(shared_data) -> Path:
    d = shared_data / "cmu-asfamc"
    if not d.is_dir():
        pytest.skip(f"{d} not found")
    return d


@pytest.fixture(scope="module")
def db1(bandai1_dir) -> Database:
    return Database.build([bandai1_dir], progress=False)


@pytest.fixture(scope="module")
def db1_saved(db1, tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("index") / "bandai1.dmgidx"
    db1.save(path)
    return path


# ---- build -----------------------------------------------------------------------------------


def test_bandai1_facts(db1):
    assert db1.num_frames == BANDAI1_FRAMES
    assert db1.num_clips == BANDAI1_CLIPS
    assert db1.fps == 30.0
    assert db1.num_joints == 22
    assert db1.duration_s == pytest.approx(BANDAI1_FRAMES / 30.0)
    F, J = BANDAI1_FRAMES, 22
    shapes = {
        "local_rotations": (F, J, 4), "root_positions": (F, 3), "global_positions": (F, J, 3),
        "features": (F, 15), "contacts": (F, 4), "clip_ids": (F,), "skeleton_ids": (F,),
        "clip_starts": (BANDAI1_CLIPS,), "clip_stops": (BANDAI1_CLIPS,),
    }
    for name, shape in shapes.items():
        assert getattr(db1, name).shape == shape, name
    assert np.all(np.isfinite(db1.features))
    # Clips tile the frames without gaps or overlaps.
    assert db1.clip_starts[0] == 0 and db1.clip_stops[-1] == F
    np.testing.assert_array_equal(db1.clip_starts[1:], db1.clip_stops[:-1])
    np.testing.assert_array_equal(
        db1.clip_ids, np.repeat(np.arange(BANDAI1_CLIPS), db1.clip_stops - db1.clip_starts))
    s = db1.summary()
    assert (s["clips"], s["frames"], s["fps"], s["joints"]) == (174, F, 30.0, 22)
    assert s["source_units"]["metres_per_unit"] == 0.01


def test_bandai1_clip_matches_its_file(db1, bandai1_dir):
    name = "dataset-1_kick_normal_001"
    c = db1.clip_index(name)
    a, b = db1.clip_starts[c], db1.clip_stops[c]
    m = read_bvh(bandai1_dir / "data" / f"{name}.bvh")
    assert b - a == m.num_frames
    np.testing.assert_allclose(db1.global_positions[a:b], m.global_positions(), atol=1e-5)
    np.testing.assert_allclose(db1.clip_motion(c).global_positions(), m.global_positions(),
                               atol=1e-5)
    with pytest.raises(KeyError, match="no-such-clip"):
        db1.clip_index("no-such-clip")


def test_bandai1_labels_from_json_and_cfg(db1, bandai1_dir):
    content = (bandai1_dir / "cfg" / "content_label.txt").read_text().split()
    style = (bandai1_dir / "cfg" / "style_label.txt").read_text().split()
    assert len(db1.clip_names) == BANDAI1_CLIPS
    for c, name in enumerate(db1.clip_names):
        idx = json.loads((bandai1_dir / "data" / f"{name}.json").read_text())
        want_c = content[idx["content"]].removeprefix("dataset-1_")
        want_s = style[idx["style"]].removeprefix("dataset-1_")
        assert db1.clip_labels[c]["content"] == want_c, name
        assert db1.clip_labels[c]["style"] == want_s, name
        # The file name agrees with the json.
        assert name.startswith(f"dataset-1_{want_c}_{want_s}_"), name
    values = db1.label_values()
    assert len(values["content"]) == 16  # 17 contents, dance-long is absent from the release
    assert "dance-long" not in values["content"]
    assert len(values["style"]) == 15
    walks = sum(lab["content"] == "walk" for lab in db1.clip_labels)
    assert walks == 30


def test_bandai1_bone_length_variants(db1, bandai1_dir):
    assert db1.offsets.shape == (3, 22, 3)
    assert set(np.unique(db1.skeleton_ids).tolist()) == {0, 1, 2}
    assert db1.leg_lengths.shape == (3,)
    assert np.all((db1.leg_lengths > 0.6) & (db1.leg_lengths < 1.1))
    for c in range(db1.num_clips):
        a, b = db1.clip_starts[c], db1.clip_stops[c]
        assert np.all(db1.skeleton_ids[a:b] == db1.skeleton_ids[a])  # one variant per clip
    # The variant stored for a clip is that file's skeleton (the root's rest offset aside).
    for name in ["dataset-1_walk_normal_001", "dataset-1_kick_normal_001",
                 "dataset-1_byebye_normal_001"]:
        c = db1.clip_index(name)
        off = read_bvh(bandai1_dir / "data" / f"{name}.bvh").skeleton.offsets
        got = db1.skeleton_of(int(db1.clip_starts[c])).offsets
        keep = np.arange(22) != db1.skeleton.root
        np.testing.assert_allclose(got[keep], off[keep], atol=1e-4)
    # The variants really differ.
    assert np.abs(db1.offsets[0] - db1.offsets[1]).max() > 0.01


def test_cmu_facts(cmu_dir):
    db = Database.build([cmu_dir / "02", cmu_dir / "03"], progress=False)
    assert db.num_frames == CMU_FRAMES
    assert db.fps == 120.0
    assert db.num_joints == 31
    assert db.label_values()["folder"] == ["02", "03"]
    assert db.offsets.shape[0] == 2  # two subjects, one topology
    asf = sorted((cmu_dir / "02").glob("*.asf"))
    assert len(asf) == 1, asf
    assert db.skeleton.names == read_asf(asf[0]).names


def test_mixing_files_and_folders(cmu_dir, bandai1_dir):
    one = cmu_dir / "03" / "03_01.amc"
    folder = cmu_dir / "02"
    db_folder = Database.build([folder], progress=False)
    db_one = Database.build([one], progress=False, workers=1)
    db = Database.build([folder, one], progress=False)
    assert db.num_frames == db_folder.num_frames + db_one.num_frames
    assert db.num_clips == db_folder.num_clips + 1
    # A file inside a folder that is also given is indexed once.
    data = bandai1_dir / "data"
    assert len(find_sources([data, data / "dataset-1_walk_normal_001.bvh"])) == BANDAI1_CLIPS


def test_mixing_topologies_builds_one_index_of_two_rigs(cmu_dir, bandai1_dir):
    # #15: the CMU clip is stored retargeted onto the Bandai skeleton (tests/test_mixed_index).
    paths = [bandai1_dir / "data" / "dataset-1_walk_normal_001.bvh", cmu_dir / "02" / "02_01.amc"]
    db = Database.build(paths, progress=False, workers=1)
    assert db.skeleton.num_joints == 22 and db.fps == 30.0
    assert [r.skeleton.num_joints for r in db.rigs] == [22, 31]


def test_build_bad_paths(tmp_path):
    with pytest.raises(DatabaseError, match="no such file"):
        Database.build([tmp_path / "missing"], progress=False)
    (tmp_path / "notes.txt").write_text("hello")
    with pytest.raises(DatabaseError, match="not a motion file"):
        Database.build([tmp_path / "notes.txt"], progress=False)
    with pytest.raises(DatabaseError, match="no .bvh or .amc"):
        Database.build([tmp_path], progress=False)


# ---- index file ------------------------------------------------------------------------------


def _assert_same_db(a: Database, b: Database) -> None:
    for name in Database._ARRAYS:
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape, name
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y), err_msg=name)
    assert a.clip_names == b.clip_names
    assert a.clip_labels == b.clip_labels
    assert a.clip_sources == b.clip_sources
    assert a.skeleton.names == b.skeleton.names
    np.testing.assert_array_equal(a.skeleton.end_sites, b.skeleton.end_sites)
    assert a.roles == b.roles
    assert a.summary() == b.summary()


def test_save_load_round_trip_memory_mapped(db1, db1_saved):
    db = Database.load(db1_saved)
    _assert_same_db(db1, db)
    for name in Database._ARRAYS:
        assert isinstance(getattr(db, name), np.memmap), name
        assert not getattr(db, name).flags.writeable, name
    eager = Database.load(db1_saved, mmap=False)
    _assert_same_db(db1, eager)
    assert not isinstance(eager.features, np.memmap)
    # Arrays are aligned in the file, so the memory map gives aligned views.
    assert db.features.ctypes.data % 16 == 0


def test_open_builds_once_then_loads_from_cache(bandai1_dir, tmp_path, monkeypatch):
    # (How long the cached open takes against the build: bench/index.py, "cache open".)
    cache = tmp_path / "cache"
    first = Database.open([bandai1_dir], cache, progress=False)
    files = list(cache.glob("*.dmgidx"))
    assert len(files) == 1
    mtime = files[0].stat().st_mtime_ns

    def no_build(*args, **kwargs):  # type: ignore[no-untyped-def]
        raise AssertionError("Database.open rebuilt although the cache was valid")

    # The cached open parses no motion file: it neither builds nor reads a BVH.
    monkeypatch.setattr(Database, "build", classmethod(no_build))
    monkeypatch.setattr("dmg.index.build.load_motion", no_build)
    second = Database.open([bandai1_dir], cache, progress=False)
    assert files[0].stat().st_mtime_ns == mtime  # not rewritten
    assert list(cache.glob("*")) == files  # nothing else written either
    assert isinstance(second.features, np.memmap)
    # The kd-tree order came from the file: the unfiltered tree is ready without a rebuild.
    assert isinstance(second.kd_order, np.memmap)
    _assert_same_db(first, second)


def test_open_rebuilds_when_sources_change(bandai1_dir, tmp_path):
    src = tmp_path / "src"
    (src / "data").mkdir(parents=True)
    shutil.copytree(bandai1_dir / "cfg", src / "cfg")
    for name in ["dataset-1_walk_normal_001", "dataset-1_run_normal_001"]:
        for ext in (".bvh", ".json"):
            shutil.copy(bandai1_dir / "data" / f"{name}{ext}", src / "data")
    cache = tmp_path / "cache"
    a = Database.open([src], cache, progress=False)
    assert a.num_clips == 2
    shutil.copy(bandai1_dir / "data" / "dataset-1_kick_normal_001.bvh", src / "data")
    b = Database.open([src], cache, progress=False)
    assert b.num_clips == 3
    assert len(list(cache.glob("*.dmgidx"))) == 2


def _corrupt(src: Path, dst: Path, fn) -> Path:
    dst.write_bytes(fn(src.read_bytes()))
    return dst


def _header_len(raw: bytes) -> int:
    return int.from_bytes(raw[len(INDEX_MAGIC) : len(INDEX_MAGIC) + 8], "little")


@pytest.mark.parametrize(
    ("mutate", "words"),
    [
        (lambda b: b[: len(b) // 2], "truncated"),
        (lambda b: b[:-1], "truncated"),
        (lambda b: b[:12], "corrupt"),
        (lambda b: b"", "bad magic"),
        (lambda b: b"NOTANIDX" + b[8:], "bad magic"),
        (lambda b: b[:16] + b"}" + b[17:], "corrupt"),
        (lambda b: b[:8] + (10**12).to_bytes(8, "little") + b[16:], "corrupt"),
        (lambda b: b.replace(b'"version": %d' % INDEX_VERSION, b'"version": 9', 1), "version"),
    ],
    ids=["half", "last-byte", "header-cut", "empty", "magic", "json", "header-length",
         "version"],
)
def test_corrupt_index_raises_database_error(db1_saved, tmp_path, mutate, words):
    bad = _corrupt(db1_saved, tmp_path / "bad.dmgidx", mutate)
    with pytest.raises(DatabaseError, match=words) as ei:
        Database.load(bad)
    assert str(bad) in str(ei.value)


@pytest.mark.parametrize("header", [b"{}",
                                    b'{"arrays": [], "meta": {"version": %d}}' % INDEX_VERSION],
                         ids=["empty", "no-skeleton"])
def test_wrong_structure_header_raises_database_error(tmp_path, header):
    bad = tmp_path / "bad.dmgidx"
    bad.write_bytes(INDEX_MAGIC + len(header).to_bytes(8, "little") + header)
    with pytest.raises(DatabaseError, match="corrupt index"):
        Database.load(bad)


def test_missing_index_raises_database_error(tmp_path):
    with pytest.raises(DatabaseError, match="cannot read"):
        Database.load(tmp_path / "nope.dmgidx")


# ---- kNN -------------------------------------------------------------------------------------


def _brute(db: Database, q: np.ndarray, k: int, mask: np.ndarray | None = None):
    """Exact kNN in float64 over the (optionally masked) frames: (frames, distances)."""
    feats = np.asarray(db.features, dtype=np.float64)
    d = np.sqrt(((q[:, None, :].astype(np.float64) - feats[None]) ** 2).sum(-1))
    if mask is not None:
        d[:, ~mask] = np.inf
    order = np.argsort(d, axis=1, kind="stable")[:, :k]
    return order, np.take_along_axis(d, order, axis=1)


def _assert_matches_brute(db, q, k, frames, dists, mask=None):
    bf, bd = _brute(db, q, k, mask)
    assert frames.shape == dists.shape == (q.shape[0], k)
    # Distances agree rank by rank; frames agree except among exactly tied distances.
    np.testing.assert_allclose(dists, bd, atol=1e-5)
    for r in range(q.shape[0]):
        if not np.array_equal(frames[r], bf[r]):
            odd = set(frames[r]) ^ set(bf[r])
            feats = np.asarray(db.features, np.float64)
            dd = np.linalg.norm(feats[list(odd)] - q[r], axis=-1)
            assert np.all(np.abs(dd - bd[r, -1]) < 1e-5), f"row {r}: {sorted(odd)}"
    # Ranked nearest first.
    assert np.all(np.diff(dists, axis=1) >= 0)


@pytest.fixture(scope="module")
def queries(db1) -> np.ndarray:
    rng = np.random.default_rng(5)
    frames = rng.choice(db1.num_frames, size=40, replace=False)
    q = np.asarray(db1.features[frames], np.float64) + rng.normal(scale=0.02, size=(40, 15))
    return q.astype(np.float32)


@pytest.mark.parametrize("k", [1, 16, 64])
def test_knn_equals_brute_force(db1, queries, k):
    frames, dists = db1.knn(queries, k)
    assert frames.dtype == np.int64 and dists.dtype == np.float32
    _assert_matches_brute(db1, queries, k, frames, dists)


@pytest.mark.parametrize("min_remaining", [0, 10])
@pytest.mark.parametrize("eps", [0.2, 1.0])
def test_knn_approximate_within_eps(db1, queries, min_remaining, eps):
    """With ``eps``, the i-th neighbour returned is at most ``1 + eps`` times the exact i-th
    neighbour's distance, ranked, and passes the frame filter; eps 0 is the exact query."""
    exact_f, exact_d = db1.knn(queries, 48, min_remaining=min_remaining)
    frames, dists = db1.knn(queries, 48, min_remaining=min_remaining, eps=eps)
    assert np.all(dists <= exact_d * (1 + eps) + 1e-5)
    assert np.all(dists >= exact_d - 1e-5)
    assert np.all(np.diff(dists, axis=1) >= 0)
    feats = np.asarray(db1.features, np.float64)
    np.testing.assert_allclose(
        np.linalg.norm(feats[frames] - queries[:, None].astype(np.float64), axis=-1), dists,
        rtol=1e-4, atol=1e-5)
    if min_remaining:
        after = db1.clip_stops[db1.clip_ids] - 1 - np.arange(db1.num_frames)
        assert np.all(after[frames] >= min_remaining)
    f0, d0 = db1.knn(queries, 48, min_remaining=min_remaining, eps=0.0)
    np.testing.assert_array_equal(f0, exact_f)


def test_knn_single_query_and_batch_shapes(db1, queries):
    f1, d1 = db1.knn(queries[0], 16)
    assert f1.shape == d1.shape == (16,)
    fb, db = db1.knn(queries[:6].reshape(2, 3, 15), 16)
    assert fb.shape == (2, 3, 16)
    np.testing.assert_array_equal(fb[0, 0], f1)
    # A database frame is its own nearest neighbour at distance 0.
    f, d = db1.knn(np.asarray(db1.features[1234]), 1)
    assert d[0] == pytest.approx(0.0, abs=1e-6)
    assert np.linalg.norm(db1.features[f[0]] - db1.features[1234]) < 1e-6


def test_knn_works_on_a_loaded_index(db1_saved, queries):
    db = Database.load(db1_saved)
    # The kd-tree's leaf order was saved: a permutation of the frames, used as it is.
    saved = np.asarray(db.kd_order)
    assert np.array_equal(np.sort(saved), np.arange(db.num_frames))
    frames, dists = db.knn(queries, 16)
    _assert_matches_brute(db, queries, 16, frames, dists)
    assert db.kd_order is not None and np.array_equal(db.kd_order, saved)


@pytest.mark.parametrize("labels", [
    {"content": ["walk"]},
    {"content": ["run", "dash"], "style": ["normal", "happy"]},
])
def test_knn_label_filter(db1, queries, labels):
    frames, dists = db1.knn(queries, 16, labels=labels)
    clips = db1.clip_ids[frames]
    for c in np.unique(clips):
        for key, values in labels.items():
            assert db1.clip_labels[c][key] in values
    mask = db1.label_mask(labels)
    assert mask.sum() > 16
    _assert_matches_brute(db1, queries, 16, frames, dists, mask)


def test_knn_fewer_frames_than_k_pads(db1, queries):
    labels = {"content": ["run"], "style": ["normal"]}
    n = int(db1.label_mask(labels).sum())
    assert n < 64
    frames, dists = db1.knn(queries[:3], 64, labels=labels)
    assert np.all(frames[:, :n] >= 0) and np.all(frames[:, n:] == -1)
    assert np.all(np.isfinite(dists[:, :n])) and np.all(np.isinf(dists[:, n:]))


@pytest.mark.parametrize("min_remaining", [10, 60, -30])
def test_knn_min_remaining(db1, queries, min_remaining):
    frames, dists = db1.knn(queries, 32, min_remaining=min_remaining)
    idx = np.arange(db1.num_frames)
    after = db1.clip_stops[db1.clip_ids] - 1 - idx  # frames left after each frame
    before = idx - db1.clip_starts[db1.clip_ids]
    mask = after >= min_remaining if min_remaining > 0 else before >= -min_remaining
    assert np.all(mask[frames])
    _assert_matches_brute(db1, queries, 32, frames, dists, mask)
    # Without the option, queries at clip ends (starts) find such frames: the option matters.
    edge = db1.clip_stops[:20] - 1 if min_remaining > 0 else db1.clip_starts[:20]
    f_any, d_any = db1.knn(np.asarray(db1.features[edge]), 1)
    assert np.allclose(d_any, 0.0)  # the edge frame itself (or an exact duplicate pose)
    f_opt, _ = db1.knn(np.asarray(db1.features[edge]), 1, min_remaining=min_remaining)
    assert np.all(mask[f_opt]) and not np.array_equal(f_opt, edge[:, None])


def test_knn_allowed_mask(db1, queries):
    allowed = np.ones(db1.num_frames, dtype=bool)
    held_out = db1.clip_ids[db1.knn(queries, 1)[0][:, 0]]  # each query's own clip
    for c in np.unique(held_out):
        allowed[db1.clip_starts[c] : db1.clip_stops[c]] = False
    frames, dists = db1.knn(queries, 16, allowed=allowed)
    assert np.all(allowed[frames])
    _assert_matches_brute(db1, queries, 16, frames, dists, allowed)
    # Combined with min_remaining and a label filter.
    labels = {"content": ["walk", "run"]}
    f2, d2 = db1.knn(queries, 8, allowed=allowed, min_remaining=20, labels=labels)
    mask = allowed & (db1.frames_to_end >= 20) & db1.label_mask(labels)
    _assert_matches_brute(db1, queries, 8, f2, d2, mask)


@pytest.mark.parametrize(
    ("kwargs", "exc", "words"),
    [
        ({"query": np.zeros(14), "k": 4}, ValueError, r"\(14,\)"),
        ({"query": np.zeros((3, 16)), "k": 4}, ValueError, r"\(3, 16\)"),
        ({"query": np.full(15, np.nan), "k": 4}, ValueError, "NaN"),
        ({"query": np.r_[np.zeros(14), np.inf], "k": 4}, ValueError, "Inf"),
        ({"query": np.zeros(15), "k": 0}, ValueError, "k must be"),
        ({"query": np.zeros(15), "k": -3}, ValueError, "k must be"),
        ({"query": np.zeros(15), "k": 4, "labels": {"mood": ["x"]}}, KeyError, "mood"),
        ({"query": np.zeros(15), "k": 4, "labels": {"content": ["fly"]}}, KeyError, "fly"),
    ],
    ids=["dim-14", "dim-16", "nan", "inf", "k0", "k-neg", "label-key", "label-value"],
)
def test_knn_bad_queries(db1, kwargs, exc, words):
    with pytest.raises(exc, match=words):
        db1.knn(**kwargs)


def test_knn_bad_allowed_mask_shape(db1):
    with pytest.raises(ValueError, match=r"\(10,\)"):
        db1.knn(np.zeros(15), 4, allowed=np.ones(10, dtype=bool))


# ---- labels ----------------------------------------------------------------------------------


def test_label_parsing_bandai_and_elsewhere(bandai1_dir, tmp_path):
    # Bandai names and cfg lines, parsed in one place.
    assert lab.bandai_stem_labels("dataset-1_walk-left_sad_001") == {
        "content": "walk-left", "style": "sad"}
    assert lab.bandai_stem_labels("02_01") == {}
    lines = lab.bandai_label_list(bandai1_dir / "cfg" / "content_label.txt")
    assert len(lines) == 17 and "walk" in lines and not any(x.startswith("dataset-") for x in lines)
    # A Bandai clip copied without its json falls back to its file name.
    bvh = tmp_path / "takes" / "dataset-1_run_happy_002.bvh"
    bvh.parent.mkdir()
    shutil.copy(bandai1_dir / "data" / "dataset-1_run_normal_001.bvh", bvh)
    assert lab.clip_labels(bvh) == {"folder": "takes", "content": "run", "style": "happy"}
    # Anything else: the folder only.
    other = tmp_path / "takes" / "jump.bvh"
    shutil.copy(bvh, other)
    assert lab.clip_labels(other) == {"folder": "takes"}
    # An unreadable json is ignored (with a warning), the name still gives the labels.
    bvh.with_suffix(".json").write_text("{not json")
    assert lab.clip_labels(bvh)["content"] == "run"


def test_label_filter(db1):
    assert lab.matches({"content": "walk", "style": "sad"}, {"content": ["walk", "run"]})
    assert not lab.matches({"content": "walk"}, {"content": ["walk"], "style": ["sad"]})
    assert lab.matches({"content": "walk"}, {})
    assert lab.filter_key(None) is None and lab.filter_key({}) is None
    assert lab.filter_key({"b": ["y", "x"], "a": ["z"]}) == lab.filter_key(
        {"a": ["z"], "b": ["x", "y"]})
    mask = db1.label_mask({"content": ["walk"], "style": ["normal", "sad"]})
    want = [lb["content"] == "walk" and lb["style"] in ("normal", "sad") for lb in db1.clip_labels]
    assert sum(want) >= 2
    np.testing.assert_array_equal(mask, np.asarray(want)[db1.clip_ids])
    assert db1.label_mask(None) is None and db1.label_mask({}) is None
    with pytest.raises(KeyError, match="mood"):
        db1.label_mask({"mood": ["x"]})
    with pytest.raises(KeyError, match="moonwalk"):
        db1.label_mask({"content": ["moonwalk"]})


def test_has_clip(db1):
    assert db1.has_clip("dataset-1_walk_normal_001")
    assert not db1.has_clip("dataset-1_walk_normal_999")
