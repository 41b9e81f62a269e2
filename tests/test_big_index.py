"""What keeps a worker small over a big index: the search's per-frame quantities derived on
demand (bit-identical to the per-frame tables they replace), the fastest-speed percentile
cached, and the memory watchdog's own-memory measure, which leaves out the shared index map."""

from __future__ import annotations

import os

import numpy as np

from dmg.index import Database
from dmg.motion.contacts import contact_changes
from dmg.synthesis import search
from dmg_server.workers import anon_rss_bytes, own_rss_bytes


def _tables_as_before(db: Database) -> tuple[np.ndarray, np.ndarray]:
    """The per-frame tables the search kept before (reverse/forward cumulative scans)."""
    F = db.num_frames
    change = contact_changes(np.asarray(db.contacts))
    change[np.asarray(db.clip_starts)] = True
    idx = np.arange(F)
    nxt = np.minimum.accumulate(np.where(change, idx, F)[::-1])[::-1]
    nxt = np.minimum(np.concatenate([nxt[1:], [F]]),
                     np.asarray(db.clip_stops)[np.asarray(db.clip_ids)] - 1)
    prv = np.maximum.accumulate(np.where(change, idx, -1))
    prv = np.maximum(np.concatenate([[-1], prv[:-1]]),
                     np.asarray(db.clip_starts)[np.asarray(db.clip_ids)])
    return nxt.astype(np.int64), prv.astype(np.int64)


def test_contact_changes_on_demand_equal_the_tables(db: Database) -> None:
    f = np.arange(db.num_frames, dtype=np.int64)
    nxt, prv = search._next_change(db, f), search._prev_change(db, f)  # every frame, on demand
    old_nxt, old_prv = _tables_as_before(db)
    assert np.array_equal(nxt, old_nxt) and np.array_equal(prv, old_prv)
    # The worker keeps the change positions only: a fraction of the frames.
    assert search._change_positions(db).size < db.num_frames / 2


def test_speeds_on_demand_are_bit_identical(db: Database) -> None:
    full = search._root_speeds(db)
    f = np.arange(db.num_frames)
    assert np.array_equal(search._speeds_at(db, f).view(np.int64), full.view(np.int64))
    # Clip edges and an arbitrary gather order, as the search asks for them.
    last = np.asarray(db.clip_stops) - 1
    pick = np.concatenate([last, np.asarray(db.clip_starts),
                           np.random.default_rng(0).integers(0, db.num_frames, 500)])
    assert np.array_equal(search._speeds_at(db, pick), full[pick])


def test_fastest_speed_is_cached_per_filter_and_mask(db: Database) -> None:
    v = search._root_speeds(db)
    allowed = np.ones(db.num_frames, bool)
    allowed[: db.num_frames // 3] = False
    assert search.fastest_speed_m_s(db) == float(np.percentile(v, search.FASTEST_PERCENTILE))
    got = search.fastest_speed_m_s(db, None, allowed)
    assert got == float(np.percentile(v[allowed], search.FASTEST_PERCENTILE))
    assert search.fastest_speed_m_s(db, None, allowed.copy()) == got  # same mask, same key
    cache = db._fastest_cache  # type: ignore[attr-defined]
    assert len(cache) == 2
    # A different mask is a different entry; no frame left: 0.
    assert search.fastest_speed_m_s(db, None, np.zeros(db.num_frames, bool)) == 0.0
    assert len(cache) == 3


def test_own_memory_leaves_out_the_index_map(small_index) -> None:  # type: ignore[no-untyped-def]
    db = Database.load(small_index)
    arrays = [db.global_positions, db.local_rotations, db.features]
    nbytes = sum(a.nbytes for a in arrays)
    before = own_rss_bytes(os.getpid(), str(small_index))
    # Reading the arrays maps their pages in (sums: no copies that would grow the heap).
    assert all(np.isfinite(float(np.asarray(a).sum(dtype=np.float64))) for a in arrays)
    own = own_rss_bytes(os.getpid(), str(small_index))
    rss = anon_rss_bytes(os.getpid(), "VmRSS:")
    assert before is not None and own is not None and rss is not None
    # The pages are resident and counted by VmRSS, not by the own measure.
    assert rss - own >= 0.9 * nbytes
    assert own - before < 0.5 * nbytes
    assert own_rss_bytes(None, str(small_index)) is None
