"""The pair cache: ``synthesize(pairs=...)``, content keys, the LRU bound, and the server
serving cached pairs bit-identically (a real server on loopback over the small index)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from dmg import synthesis
from dmg.index import Database
from dmg.io import load_motion
from dmg.motion.skeleton import Motion
from dmg.synthesis import Keyframe, SynthesisOptions, synthesize
from dmg.synthesis.cache import ENTRY_OVERHEAD_BYTES, CachedPair, PairCache, pair_keys
from dmg.synthesis.keys import keyframes_at, keyframes_from_json, keyframes_to_json
from dmg.synthesis.request import ExplicitPose, Placement
from dmg_clients.client import DmgClient, PairEvent, StreamSummary
from dmg_server.limits import Limits
from dmg_server.service import _running_server

ONE_WORKER = Limits(express_workers=0, max_concurrent=0)  # one worker process in all


def _walk(db: Database) -> tuple[str, int]:
    best = max((i for i, lab in enumerate(db.clip_labels) if lab.get("content") == "walk"),
               key=lambda i: db.clip_stops[i] - db.clip_starts[i])
    return db.clip_names[best], int(db.clip_stops[best] - db.clip_starts[best])


def _keys(db: Database, n: int, shift: int = 0) -> list[Keyframe]:
    """``n`` keys 1 s apart on the longest walk clip, frames offset by ``shift``."""
    name, frames = _walk(db)
    step = round(float(db.fps))
    return [Keyframe(time_s=float(i), clip=name, frame=(i * step + shift) % (frames - 1))
            for i in range(n)]


def _moved(keys: list[Keyframe], i: int, frames: int) -> list[Keyframe]:
    """``keys`` with key ``i`` moved ``frames`` frames later in its clip."""
    out = list(keys)
    out[i] = replace(keys[i], frame=int(keys[i].frame or 0) + frames)
    return out


# --------------------------------------------------------------------------------------------
# Library


def test_synthesize_computes_only_the_pairs_asked_for_bit_identically(db: Database) -> None:
    keys = _keys(db, 5)
    opts = SynthesisOptions(seed=3)
    full = list(synthesize(db, keys, opts))
    part = list(synthesize(db, keys, opts, pairs=[1, 3]))
    assert [s.pair_index for s in part] == [1, 3]
    for s in part:
        ref = full[s.pair_index]
        assert s.start_frame == ref.start_frame
        assert np.array_equal(s.motion.local_rotations, ref.motion.local_rotations)
        assert np.array_equal(s.motion.root_positions, ref.motion.root_positions)
    assert list(synthesize(db, keys, opts, pairs=[])) == []


def test_pair_keys_follow_content(db: Database) -> None:
    keys = _keys(db, 6)
    opts = SynthesisOptions()
    base = pair_keys(db, keys, opts)
    assert len(base) == 5 and len(set(base)) == 5
    assert pair_keys(db, keys, opts) == base  # a pure function of the request
    # Moving key 3 changes its two pairs (2 and 3), and only those.
    moved = pair_keys(db, _moved(keys, 3, 7), opts)
    assert [i for i in range(5) if moved[i] != base[i]] == [2, 3]
    # The bypass flag is not part of the content; every other option is.
    assert pair_keys(db, keys, replace(opts, bypass_cache=True)) == base
    for changed in (replace(opts, seed=1), replace(opts, k=8), replace(opts, max_iterations=5),
                    replace(opts, labels={"content": ["walk"]})):
        assert not set(pair_keys(db, keys, changed)) & set(base)
    # Shifting every time keeps the pairs (frames count from the first key); lengthening one
    # gap changes its pair and, since their first output frame moves, the pairs after it.
    later = [replace(k, time_s=k.time_s + 10.0) for k in keys]
    assert pair_keys(db, later, opts) == base
    stretched = [replace(k, time_s=k.time_s + (0.5 if i >= 4 else 0.0))
                 for i, k in enumerate(keys)]
    diff = [i for i, (a, b) in enumerate(zip(pair_keys(db, stretched, opts), base,
                                             strict=True)) if a != b]
    assert diff == [3, 4]
    # A placement is content; so is an explicit pose, by its exact values.
    placed = list(keys)
    placed[0] = replace(keys[0], placement=Placement(1.0, 2.0, 0.5))
    assert [a != b for a, b in zip(pair_keys(db, placed, opts), base, strict=True)] == [
        True, False, False, False, False]
    f = int(db.clip_starts[db.clip_index(keys[5].clip)]) + int(keys[5].frame or 0)
    pose = ExplicitPose(np.asarray(db.root_positions[f], np.float64),
                        np.asarray(db.local_rotations[f], np.float64))
    posed = keys[:5] + [Keyframe(time_s=keys[5].time_s, pose=pose)]
    p1 = pair_keys(db, posed, opts)
    assert p1[:4] == base[:4] and p1[4] != base[4]
    pose2 = ExplicitPose(pose.root_position + [0.0, 0.0, 1e-9], pose.local_rotations)
    p2 = pair_keys(db, keys[:5] + [Keyframe(time_s=keys[5].time_s, pose=pose2)], opts)
    assert p2[4] != p1[4]


def test_lru_is_bounded_in_bytes_and_keeps_the_recently_used() -> None:
    entry = CachedPair(b"x" * 1000, True, 30)
    cost = 1000 + ENTRY_OVERHEAD_BYTES
    cache = PairCache(max_bytes=3 * cost)
    for k in (b"a", b"b", b"c"):
        cache.put(k, entry)
    assert len(cache) == 3 and cache.stats().bytes == 3 * cost
    assert cache.get(b"a") is entry  # now the most recent: b is the oldest
    cache.put(b"d", entry)
    assert cache.get(b"b") is None and cache.get(b"a") is entry and cache.get(b"d") is entry
    st = cache.stats()
    assert (st.entries, st.bytes, st.evictions, st.hits, st.misses) == (3, 3 * cost, 1, 3, 1)
    cache.put(b"huge", CachedPair(b"x" * (4 * cost), True, 30))  # over the bound: not kept
    assert cache.get(b"huge") is None and len(cache) == 3
    off = PairCache(0)
    off.put(b"a", entry)
    assert not off.enabled and off.get(b"a") is None


# --------------------------------------------------------------------------------------------
# Keys on another rig (CMU ASF/AMC) and at another rate: pairs independent as well


def _cmu(shared_data: Path) -> Motion:
    """A CMU walk on uneven terrain (keys on raised ground: the ground offsets too)."""
    return load_motion(shared_data / "cmu-asfamc" / "03" / "03_01.amc").slice(0, 370)


def _cmu_keys(m: Motion, db: Database, moved: int | None = None) -> list[Keyframe]:
    """Keys every 0.75 s on the CMU rig (key ``moved`` with the pose 9 frames later, at the
    same time), one of them a database frame and one placed: every kind of key a rig
    request holds."""
    frames = [0, 90, 180, 270, 360]
    poses = [f + 9 * (i == moved) for i, f in enumerate(frames)]
    keys = [replace(k, time_s=f / m.fps) for k, f in zip(keyframes_at(m, poses), frames,
                                                          strict=True)]
    name, _ = _walk(db)
    keys[2] = replace(keys[2], placement=Placement(0.3, 1.2, 0.4))
    keys[3] = Keyframe(time_s=keys[3].time_s, clip=name, frame=40 + (moved == 3) * 9)
    return keys


def _same_segments(a: list, b: list) -> None:
    assert [s.pair_index for s in a] == [s.pair_index for s in b]
    for x, y in zip(a, b, strict=True):
        assert x.start_frame == y.start_frame
        assert np.array_equal(x.motion.local_rotations, y.motion.local_rotations), x.pair_index
        assert np.array_equal(x.motion.root_positions, y.motion.root_positions), x.pair_index


def test_rig_pairs_alone_and_after_an_edit_are_bit_identical(db: Database,
                                                             shared_data: Path) -> None:
    m = _cmu(shared_data)
    opts = SynthesisOptions(seed=2, fps=m.fps)
    keys = _cmu_keys(m, db)
    full = list(synthesize(db, keys, opts, skeleton=m.skeleton))
    assert len(full) == 4
    part = list(synthesize(db, keys, opts, skeleton=m.skeleton, pairs=[1, 3]))
    _same_segments(part, [full[1], full[3]])
    # Moving key 2 changes pairs 1 and 2 only; the others are those of the first request.
    edited = list(synthesize(db, _cmu_keys(m, db, moved=2), opts, skeleton=m.skeleton))
    _same_segments([edited[0], edited[3]], [full[0], full[3]])
    assert not np.array_equal(edited[1].motion.local_rotations, full[1].motion.local_rotations)
    # The same rig at another rate only (the database's topology): likewise.
    dkeys = _keys(db, 4, shift=5)
    at60 = SynthesisOptions(seed=2, fps=60.0)
    _same_segments(list(synthesize(db, dkeys, at60, pairs=[2])),
                   [list(synthesize(db, dkeys, at60))[2]])


def test_rig_pair_keys_are_per_pair(db: Database, shared_data: Path) -> None:
    m = _cmu(shared_data)
    opts = SynthesisOptions(fps=m.fps)
    base = pair_keys(db, _cmu_keys(m, db), opts, m.skeleton)
    assert len(set(base)) == 4
    for moved, pairs in ((0, [0]), (2, [1, 2]), (3, [2, 3]), (4, [3])):
        keys = pair_keys(db, _cmu_keys(m, db, moved=moved), opts, m.skeleton)
        assert [i for i in range(4) if keys[i] != base[i]] == pairs
    # The output rate, the joint map and the rig are content of every pair.
    for other in (pair_keys(db, _cmu_keys(m, db), replace(opts, fps=60.0), m.skeleton),
                  pair_keys(db, _cmu_keys(m, db), opts, m.skeleton, {"toe_l": None}),
                  pair_keys(db, _cmu_keys(m, db), opts,
                            replace(m.skeleton, offsets=m.skeleton.offsets * 1.01))):
        assert not set(other) & set(base)
    # Spans on the output timeline that round alike at the database's rate differ at 120 fps.
    keys = _cmu_keys(m, db)
    nudged = [replace(k, time_s=k.time_s + (0.01 if i == 4 else 0.0))
              for i, k in enumerate(keys)]
    assert [a != b for a, b in zip(pair_keys(db, nudged, opts, m.skeleton), base,
                                   strict=True)] == [False, False, False, True]


# --------------------------------------------------------------------------------------------
# Server


@pytest.fixture(scope="module")
def server(small_index: Path):
    with _running_server(small_index, workers=1, cache_mb=64) as rs:
        yield rs


def _run(client: DmgClient, keys: list[Keyframe], opts: SynthesisOptions
         ) -> tuple[list[PairEvent], StreamSummary]:
    pairs, summary = [], None
    for ev in client.synthesize(keys, opts):
        if isinstance(ev, PairEvent):
            pairs.append(ev)
        elif isinstance(ev, StreamSummary):
            summary = ev
    assert summary is not None
    return pairs, summary


def _same_frames(a: list[PairEvent], b: list[PairEvent]) -> None:
    assert [p.pair_index for p in a] == [p.pair_index for p in b]
    for x, y in zip(a, b, strict=True):
        assert x.start_frame == y.start_frame
        assert np.array_equal(x.local_rotations, y.local_rotations), x.pair_index
        assert np.array_equal(x.root_positions, y.root_positions), x.pair_index


def _cached(pairs: list[PairEvent]) -> list[int]:
    return [p.pair_index for p in pairs if p.diagnostics.cached]


def test_server_serves_cached_pairs_bit_identically_and_recomputes_only_edited_ones(
    server, db: Database
) -> None:
    keys = _keys(db, 7, shift=3)
    opts = SynthesisOptions(seed=11)
    with DmgClient(f"127.0.0.1:{server.port}") as client:
        first, s1 = _run(client, keys, opts)
        assert _cached(first) == []
        jobs = server.pool.stats()["jobs_done"]
        again, s2 = _run(client, keys, opts)
        assert _cached(again) == list(range(6))
        assert server.pool.stats()["jobs_done"] == jobs  # no worker was used
        _same_frames(again, first)
        assert all(p.compute_time_s == 0.0 for p in again)
        assert (s2.pair_count, s2.frame_count, s2.connected_pair_count) == (
            s1.pair_count, s1.frame_count, s1.connected_pair_count)
        # Edit one key of seven: its two pairs are computed, the rest streamed from the cache,
        # in pair order, bit-identical to a full computation of the edited request.
        edited = _moved(keys, 3, 9)
        part, s3 = _run(client, edited, opts)
        assert [p.pair_index for p in part] == list(range(6))
        assert _cached(part) == [0, 1, 4, 5]
        fresh, s4 = _run(client, edited, replace(opts, bypass_cache=True))
        assert _cached(fresh) == []
        _same_frames(part, fresh)
        assert (s3.pair_count, s3.frame_count, s3.connected_pair_count,
                s3.unconnected_pair_indices) == (s4.pair_count, s4.frame_count,
                                                 s4.connected_pair_count,
                                                 s4.unconnected_pair_indices)
        # And against the library in this process.
        local = list(synthesize(db, edited, opts))
        for p, seg in zip(part, local, strict=True):
            assert np.array_equal(p.local_rotations, seg.motion.local_rotations)
    st = server.servicer.cache.stats()
    assert st.hits >= 6 + 4 and st.bypassed >= 6 and st.bytes <= st.max_bytes


def test_server_caches_rig_requests_per_pair(server, db: Database, shared_data: Path) -> None:
    m = _cmu(shared_data)
    opts = SynthesisOptions(seed=4, fps=m.fps)

    def run(keys: list[Keyframe], o: SynthesisOptions) -> list[PairEvent]:
        with DmgClient(f"127.0.0.1:{server.port}") as client:
            return [ev for ev in client.synthesize(keys, o, skeleton=m.skeleton)
                    if isinstance(ev, PairEvent)]

    first = run(_cmu_keys(m, db), opts)
    assert _cached(first) == []
    edited = run(_cmu_keys(m, db, moved=2), opts)
    assert _cached(edited) == [0, 3]  # only key 2's two pairs were computed
    _same_frames(edited, run(_cmu_keys(m, db, moved=2), replace(opts, bypass_cache=True)))


def test_bypass_neither_reads_nor_fills_the_cache(server, db: Database) -> None:
    keys = _keys(db, 4, shift=17)
    opts = SynthesisOptions(seed=5, bypass_cache=True)
    with DmgClient(f"127.0.0.1:{server.port}") as client:
        before = server.servicer.cache.stats()
        a, _ = _run(client, keys, opts)
        b, _ = _run(client, keys, opts)
        assert _cached(a) == _cached(b) == []
        _same_frames(a, b)  # determinism without the cache
        after = server.servicer.cache.stats()
        assert after.entries == before.entries and after.hits == before.hits
        assert after.bypassed == before.bypassed + 6
        c, _ = _run(client, keys, replace(opts, bypass_cache=False))
        assert _cached(c) == []  # the bypassed calls left nothing behind
        _same_frames(c, a)


def test_a_small_cache_stays_within_its_bound(small_index: Path, db: Database) -> None:
    with _running_server(small_index, workers=1, cache_mb=0.1, limits=ONE_WORKER) as rs, \
            DmgClient(f"127.0.0.1:{rs.port}") as client:
        for shift in range(0, 40, 8):
            _run(client, _keys(db, 4, shift=shift), SynthesisOptions())
        st = rs.servicer.cache.stats()
        assert 0 < st.bytes <= 0.1 * 2**20 and st.evictions > 0
    with _running_server(small_index, workers=1, cache_mb=0, limits=ONE_WORKER) as rs, \
            DmgClient(f"127.0.0.1:{rs.port}") as client:
        keys = _keys(db, 3)
        _run(client, keys, SynthesisOptions())
        again, _ = _run(client, keys, SynthesisOptions())
        assert _cached(again) == []  # off


def test_keys_file_option() -> None:
    keys = [Keyframe(time_s=0.0, clip="c", frame=0), Keyframe(time_s=1.0, clip="c", frame=30)]
    data = keyframes_to_json(keys, SynthesisOptions(bypass_cache=True))
    assert data["options"]["bypass_cache"] is True
    assert keyframes_from_json(data)[1].bypass_cache is True
    data["options"]["bypass_cache"] = "yes"
    with pytest.raises(synthesis.RequestError, match="bypass_cache"):
        keyframes_from_json(data)
