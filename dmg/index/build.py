"""Building the store from motion files: discovery, the parallel per-file ingest (parse, FK,
features, contacts in worker processes) and the concatenation into one array per attribute.

Clips must share one joint topology, root and frame rate; bone-length variants of it
(several actors) become rows of ``offsets`` with a per-frame ``skeleton_ids``.
"""

from __future__ import annotations

import functools
import multiprocessing
import os
from collections.abc import Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from dmg.index.errors import DatabaseError
from dmg.index.fileformat import INDEX_VERSION
from dmg.index.labels import BandaiCfg, clip_labels
from dmg.io import load_motion
from dmg.motion import features as feat
from dmg.motion import rotations as rot
from dmg.motion.contacts import detect_contacts
from dmg.motion.roles import JointRoles, leg_length
from dmg.motion.skeleton import Motion, Skeleton, SourceUnits

SOURCE_SUFFIXES = (".bvh", ".amc")

# A skeleton topology: (joint names and parents, motion root).
_Topology = tuple[tuple[tuple[str, ...], tuple[int, ...]], int]


def find_sources(paths: Iterable[str | os.PathLike[str]]) -> list[Path]:
    """Motion files among ``paths`` (files, or folders searched recursively), sorted, unique."""
    out: set[Path] = set()
    for p in paths:
        p = Path(p)
        if p.is_dir():
            out.update(f for f in p.rglob("*") if f.suffix.lower() in SOURCE_SUFFIXES)
        elif p.is_file():
            if p.suffix.lower() not in SOURCE_SUFFIXES:
                raise DatabaseError(f"{p}: not a motion file (expected .bvh or .amc)")
            out.add(p)
        else:
            raise DatabaseError(f"{p}: no such file or folder")
    return sorted(f.resolve() for f in out)


# --------------------------------------------------------------------------------------------
# Per-clip processing (runs in worker processes)


@dataclass
class Clip:
    """One clip on its way into the store (built in a worker, pickled to the parent)."""

    name: str
    source: str
    labels: dict[str, str]
    fps: float
    skeleton: Skeleton
    lrot: NDArray[np.float32]
    rpos: NDArray[np.float32]
    gpos: NDArray[np.float32]
    units: SourceUnits | None = None
    features: NDArray[np.float32] | None = None
    contacts: NDArray[np.bool_] | None = None


def analyse(
    c: Clip, role_overrides: dict[str, str] | None, roles: JointRoles | None = None
) -> Clip:
    """Features and contacts of one clip (in the worker, so the parent only concatenates).
    ``roles``: the clip's joint roles if already found for its topology."""
    roles = roles or JointRoles.from_skeleton(c.skeleton, role_overrides)
    leg = leg_length(c.skeleton.offsets, roles)
    c.features = feat.features(c.gpos, roles, leg)
    c.contacts = detect_contacts(c.gpos, c.fps, roles.contact_joints, leg_length_m=leg)
    return c


def read_clips(paths: list[str], role_overrides: dict[str, str] | None = None) -> list[Clip]:
    """Read a chunk of files and run FK once over all of their frames (FK loops over
    joints, so one call over many clips costs about as much as one call over one)."""
    motions = [load_motion(p) for p in paths]
    by_topo: dict[_Topology, list[int]] = {}
    for i, m in enumerate(motions):
        by_topo.setdefault((m.skeleton.topology_key(), m.skeleton.root), []).append(i)
    gpos_of: dict[int, NDArray[np.float32]] = {}
    for idx in by_topo.values():
        lrot = np.concatenate([motions[i].local_rotations for i in idx])
        lpos = np.concatenate([motions[i].local_positions() for i in idx])
        _, g = rot.fk(lrot, lpos, motions[idx[0]].skeleton.parents)
        cuts = np.cumsum([motions[i].num_frames for i in idx])[:-1]
        for i, gi in zip(idx, np.split(g.astype(np.float32), cuts), strict=True):
            gpos_of[i] = gi
    cfg_cache: dict[Path, BandaiCfg] = {}
    # Roles by name matching cost more than a clip's features: once per topology.
    roles_of: dict[int, JointRoles] = {}
    for idx in by_topo.values():
        r = JointRoles.from_skeleton(motions[idx[0]].skeleton, role_overrides)
        for i in idx:
            roles_of[i] = r
    return [
        analyse(
            Clip(
                name=m.name,
                source=p,
                labels=clip_labels(Path(p), cfg_cache),
                fps=m.fps,
                skeleton=m.skeleton,
                lrot=np.asarray(m.local_rotations, dtype=np.float32),
                rpos=np.asarray(m.root_positions, dtype=np.float32),
                gpos=gpos_of[i],
                units=m.units,
            ),
            role_overrides,
            roles_of[i],
        )
        for i, (p, m) in enumerate(zip(paths, motions, strict=True))
    ]


def _pool_context() -> multiprocessing.context.BaseContext:
    """Worker processes start from a clean fork server, not a fork of the caller: a caller
    such as a test runner or a server already runs threads (gRPC, pool managers), and a
    forked child inherits their objects without the threads, so a finalizer that joins one
    spins forever, and signal handlers installed by the caller run in the child too."""
    if "forkserver" not in multiprocessing.get_all_start_methods():
        return multiprocessing.get_context("spawn")
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload([__name__])  # the fork server imports numpy/scipy/dmg once
    return ctx


def ingest(
    files: Sequence[Path],
    *,
    progress: bool = True,
    workers: int | None = None,
    role_overrides: dict[str, str] | None = None,
) -> list[Clip]:
    """Every file read and analysed, in ``files`` order, over ``workers`` processes (default:
    one per CPU). Files go out in chunks of up to 64 (about four per worker at least) so
    FK runs over many clips at once and the pool's per-task cost is paid rarely."""
    workers = workers or min(len(files), os.cpu_count() or 1)
    clips: list[Clip] = []
    bar = tqdm(total=len(files), unit="file", desc="indexing", dynamic_ncols=True) if progress \
        else None
    names = [str(f) for f in files]
    chunk = max(1, min(64, len(names) // (4 * workers) or 1))
    chunks = [names[i : i + chunk] for i in range(0, len(names), chunk)]
    try:
        if workers > 1 and len(chunks) > 1:
            with ProcessPoolExecutor(max_workers=workers, mp_context=_pool_context()) as ex:
                work = functools.partial(read_clips, role_overrides=role_overrides)
                for part in ex.map(work, chunks):
                    clips.extend(part)
                    if bar is not None:
                        bar.update(len(part))
        else:
            for c in chunks:
                clips.extend(read_clips(c, role_overrides))
                if bar is not None:
                    bar.update(len(c))
    finally:
        if bar is not None:
            bar.close()
    return clips


def clips_from_motions(
    motions: Sequence[Motion], role_overrides: dict[str, str] | None = None
) -> list[Clip]:
    """Motions already in memory (tests, USD sources, augmented data) as analysed clips."""
    clips = []
    for m in motions:
        _, gpos = m.fk()
        clip = Clip(
            m.name,
            m.source,
            dict(m.labels),
            m.fps,
            m.skeleton,
            np.asarray(m.local_rotations, np.float32),
            np.asarray(m.root_positions, np.float32),
            gpos.astype(np.float32),
            m.units,
        )
        clips.append(analyse(clip, role_overrides))
    return clips


# --------------------------------------------------------------------------------------------
# Concatenation


def assemble(
    clips: list[Clip], role_overrides: dict[str, str] | None = None
) -> tuple[dict[str, NDArray[Any]], dict[str, Any]]:
    """The store's ``(arrays, meta)`` from analysed clips (see :mod:`dmg.index.store`)."""
    if not clips:
        raise DatabaseError("no clips to index")
    ref = clips[0].skeleton
    topo = ref.topology_key()
    for c in clips[1:]:
        if c.skeleton.topology_key() != topo:
            raise DatabaseError(
                f"{c.source}: joint topology differs from {clips[0].source} "
                f"({c.skeleton.num_joints} vs {ref.num_joints} joints); "
                "build one index per skeleton"
            )
        if c.skeleton.root != ref.root:
            raise DatabaseError(f"{c.source}: motion root differs from {clips[0].source}")
    fps = clips[0].fps
    for c in clips:
        if abs(c.fps - fps) > 1e-3 * fps:
            raise DatabaseError(f"{c.source}: {c.fps:.4g} fps, but the database is {fps:.4g} fps")
    names = [c.name for c in clips]
    if len(set(names)) != len(names):
        # Same stem in different folders: qualify with the folder name.
        names = [f"{Path(c.source).parent.name}/{c.name}" for c in clips]
    roles = JointRoles.from_skeleton(ref, role_overrides)

    # Bone-length variants: offsets except the root's (its rest translation is unused,
    # the animated root_positions replace it) rounded to 0.1 mm.
    variant_keys: dict[bytes, int] = {}
    variant_offsets: list[NDArray[np.float64]] = []
    clip_variant = np.empty(len(clips), dtype=np.int16)
    for i, c in enumerate(clips):
        off = c.skeleton.offsets.copy()
        off[ref.root] = 0.0
        k = np.round(off, 4).tobytes()
        if k not in variant_keys:
            variant_keys[k] = len(variant_offsets)
            variant_offsets.append(c.skeleton.offsets)
        clip_variant[i] = variant_keys[k]
    offsets = np.stack(variant_offsets)
    legs = np.array([leg_length(o, roles) for o in offsets])

    lengths = np.array([c.lrot.shape[0] for c in clips], dtype=np.int64)
    stops = np.cumsum(lengths)
    starts = stops - lengths
    arrays: dict[str, NDArray[Any]] = {
        "local_rotations": np.concatenate([c.lrot for c in clips]),
        "root_positions": np.concatenate([c.rpos for c in clips]),
        "global_positions": np.concatenate([c.gpos for c in clips]),
        "features": np.concatenate([_analysed(c.features, c) for c in clips]),
        "contacts": np.concatenate([_analysed(c.contacts, c) for c in clips]),
        "clip_starts": starts,
        "clip_stops": stops,
        "clip_ids": np.repeat(np.arange(len(clips), dtype=np.int32), lengths),
        "skeleton_ids": np.repeat(clip_variant, lengths),
        "offsets": offsets,
        "leg_lengths": legs,
    }
    units = clips[0].units
    ref_ends = ref.end_sites
    assert ref_ends is not None  # Skeleton.__post_init__ fills None with NaN
    meta = {
        "version": INDEX_VERSION,
        "fps": fps,
        "clip_names": names,
        "clip_sources": [c.source for c in clips],
        "clip_labels": [c.labels for c in clips],
        "skeleton": {
            "names": list(ref.names),
            "parents": [int(p) for p in ref.parents],
            "root": ref.root,
            "end_sites": np.nan_to_num(ref_ends, nan=np.nan).tolist(),
            "rotation_orders": list(ref.rotation_orders) if ref.rotation_orders else None,
        },
        "roles": roles.as_dict(),
        "source_units": None
        if units is None
        else {
            "metres_per_unit": units.metres_per_unit,
            "angles": units.angles,
            "up": units.up,
            "format": units.format,
        },
    }
    return arrays, meta


def _analysed(x: NDArray[Any] | None, c: Clip) -> NDArray[Any]:
    if x is None:
        raise DatabaseError(f"{c.source}: clip was not analysed (no features or contacts)")
    return x
