"""Databases of several rigs: clips recorded on different skeletons in one index.

A *rig* is a joint topology (names, parents, motion root). ``dmg index build`` may mix rigs
(Bandai Namco's 22-joint BVH skeleton and CMU's 31-joint ASF one): :func:`unify` stores every
clip on one *canonical* rig, the rig holding the most motion time (the first one on a tie), with
clips of the other rigs retargeted onto it (:class:`dmg.motion.retarget.Retargeter`: rest poses
aligned, world-space rotation changes copied, root translation scaled by the hip-height
ratio) and resampled to its frame rate. The store, the kNN index, the search, blend and
refinement then see one skeleton, as for a single-rig database; keys on any rig are mapped
onto it by the synthesis.

Why store retargeted rather than search in role space: a role-space search keeps each
rig's own arrays, so every step after the search (blend, refine, the per-frame arrays, the
index file's single skeleton table) would have to handle several topologies at once; stored
retargeted, nothing downstream changes, the retargeting is paid once at build time, and the
search's features are role features measured in leg lengths either way. The measured cost
and quality are in the README ("Mixed-rig databases") with the command that prints them.

What the database remembers of the rigs, in ``meta`` (JSON, so the index file format is
unchanged; an index without it holds one rig, its skeleton): ``rigs`` (per rig: name, joint
names, parents, root, rest offsets of its first clip in metres, source, clip count) and
``clip_rigs`` (the rig of each clip).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dmg.index.build import Clip, Skipped, analyse
from dmg.index.errors import DatabaseError
from dmg.motion import rotations as rot
from dmg.motion.resample import resample
from dmg.motion.retarget import Retargeter, Stance, stance_from_motion
from dmg.motion.rigmap import JointMap, RigMapError, find_joint_map
from dmg.motion.roles import JointRoles
from dmg.motion.skeleton import Motion, Skeleton

log = logging.getLogger(__name__)

_Topology = tuple[tuple[tuple[str, ...], tuple[int, ...]], int]


@dataclass(frozen=True)
class Rig:
    """One rig of a database.

    name: unique in the database, e.g. ``"bvh-22j"`` (source format and joint count).
    skeleton: the rig as recorded (its first clip's bone lengths), metres, Y-up.
    source: format and folder of its first clip, e.g. ``"bvh: bandai-namco-1/data"``.
    clip_count: clips of the database recorded on it.
    """

    name: str
    skeleton: Skeleton
    source: str
    clip_count: int

    def as_meta(self) -> dict[str, Any]:
        s = self.skeleton
        return {
            "name": self.name,
            "names": list(s.names),
            "parents": [int(p) for p in s.parents],
            "root": int(s.root),
            "offsets": np.asarray(s.offsets, np.float64).tolist(),
            "source": self.source,
            "clip_count": int(self.clip_count),
        }

    @staticmethod
    def from_meta(m: Mapping[str, Any]) -> Rig:
        skel = Skeleton(
            names=tuple(str(n) for n in m["names"]),
            parents=np.asarray(m["parents"], dtype=np.int32),
            offsets=np.asarray(m["offsets"], dtype=np.float64),
            root=int(m["root"]),
        )
        return Rig(str(m["name"]), skel, str(m["source"]), int(m["clip_count"]))


def topology(skeleton: Skeleton) -> _Topology:
    """What makes two skeletons the same rig: joint names, parents and motion root."""
    return skeleton.topology_key(), int(skeleton.root)


def _source_of(path: str, fmt: str) -> str:
    p = Path(path)
    folder = "/".join(p.parts[-3:-1]) if len(p.parts) >= 3 else str(p.parent)
    return f"{fmt or p.suffix.lstrip('.')}: {folder}" if path else fmt or "memory"


def group_rigs(
    skeletons: Sequence[Skeleton], sources: Sequence[str], formats: Sequence[str]
) -> tuple[list[Rig], NDArray[np.int32]]:
    """The rigs of clips with these skeletons (in order of first appearance) and each
    clip's rig index ``(C,) int32``. Rig names are the source format and the joint count
    (``bvh-22j``, ``asf-amc-31j``), numbered when two rigs would share one."""
    rig_of: dict[_Topology, int] = {}
    first_clip: list[int] = []
    clip_rig = np.empty(len(skeletons), dtype=np.int32)
    for i, s in enumerate(skeletons):
        r = rig_of.setdefault(topology(s), len(rig_of))
        if r == len(first_clip):
            first_clip.append(i)
        clip_rig[i] = r
    counts = np.bincount(clip_rig, minlength=len(rig_of))
    rigs: list[Rig] = []
    taken: set[str] = set()
    for r, i in enumerate(first_clip):
        fmt = formats[i] or Path(sources[i]).suffix.lstrip(".")
        base = f"{fmt.replace('/', '-') or 'rig'}-{skeletons[i].num_joints}j"
        name, n = base, 1
        while name in taken:
            n += 1
            name = f"{base}-{n}"
        taken.add(name)
        rigs.append(Rig(name, skeletons[i], _source_of(sources[i], fmt), int(counts[r])))
    return rigs, clip_rig


def rigs_meta(rigs: Sequence[Rig], clip_rig: NDArray[np.integer]) -> dict[str, Any]:
    """The ``meta`` entries of a database's rigs (see the module doc)."""
    return {"rigs": [r.as_meta() for r in rigs], "clip_rigs": [int(r) for r in clip_rig]}


def rigs_of_store(
    meta: Mapping[str, Any], skeleton: Skeleton, num_clips: int, source: str = ""
) -> tuple[list[Rig], NDArray[np.int32]]:
    """The rigs a store's ``meta`` records, and each clip's rig; an index without them
    (single-rig, or built before rigs were recorded) holds one rig: its own skeleton."""
    if meta.get("rigs"):
        rigs = [Rig.from_meta(m) for m in meta["rigs"]]
        return rigs, np.asarray(meta["clip_rigs"], dtype=np.int32)
    units = meta.get("source_units") or {}
    fmt = str(units.get("format") or "")
    rig, _ = group_rigs([skeleton], [source], [fmt])
    only = Rig(rig[0].name, skeleton, rig[0].source, num_clips)
    return [only], np.zeros(num_clips, dtype=np.int32)


def check_rigs(meta: Mapping[str, Any], num_clips: int) -> str:
    """The first broken invariant of a store's rig entries in words, or ``""``."""
    if not meta.get("rigs"):
        return ""
    n = len(meta["rigs"])
    for i, m in enumerate(meta["rigs"]):
        try:
            Rig.from_meta(m)
        except (KeyError, TypeError, ValueError) as e:
            return f"rig {i}: {e}"
    cr = np.asarray(meta.get("clip_rigs", []))
    if cr.shape != (num_clips,):
        return f"clip_rigs has {cr.shape} entries for {num_clips} clips"
    if num_clips and (cr.min() < 0 or cr.max() >= n):
        return f"clip_rigs out of range 0..{n - 1}"
    return ""


def unify(
    clips: Sequence[Clip], role_overrides: dict[str, str] | None = None
) -> tuple[list[Clip], list[Skipped], dict[str, Any]]:
    """Every clip on one rig (see the module doc): ``(clips, skipped, meta entries)``.

    Clips of the canonical rig (most seconds of motion) pass unchanged; the others are
    retargeted onto its skeleton (its first clip's bone lengths), resampled to its frame rate
    (first and last frame exact) and analysed again (features, contacts). A rig whose joints
    cannot be mapped onto the roles has its clips skipped, with the mapping's reason;
    ``meta`` records the rigs that have clips in the database, the canonical one and the
    retargeting time.
    """
    if not clips:
        return [], [], {}
    rigs, clip_rig = group_rigs(
        [c.skeleton for c in clips], [c.source for c in clips],
        [c.units.format if c.units is not None else "" for c in clips],
    )
    if len(rigs) == 1:
        return list(clips), [], rigs_meta(rigs, clip_rig)
    t0 = time.perf_counter()
    # The canonical rig holds the most motion time (frames would favour 120 fps rigs).
    seconds = np.bincount(clip_rig, weights=[c.lrot.shape[0] / c.fps for c in clips],
                          minlength=len(rigs))
    canon = int(np.argmax(seconds))  # first on a tie
    first = int(np.flatnonzero(clip_rig == canon)[0])
    target, fps = clips[first].skeleton, clips[first].fps
    try:
        target_map = find_joint_map(target)
    except RigMapError as e:
        raise DatabaseError(f"{clips[first].source}: the canonical rig {rigs[canon].name} "
                            f"cannot be mapped onto the roles: {e}") from None
    target_roles = JointRoles.from_skeleton(target, role_overrides)
    target_stance = stance_of(target, target_map, [c for c, r in zip(clips, clip_rig,
                                                                     strict=True) if r == canon])
    maps: dict[int, JointMap | RigMapError] = {}
    performers: dict[bytes, list[Clip]] = {}  # clips of each other-rig skeleton (bone lengths)
    for c, r in zip(clips, clip_rig, strict=True):
        if r != canon:
            performers.setdefault(_performer(c, int(r)), []).append(c)
    retargeters: dict[bytes, Retargeter] = {}
    out: list[Clip] = []
    skipped: list[Skipped] = []
    kept = np.zeros(len(clips), dtype=bool)
    for i, c in enumerate(clips):
        r = int(clip_rig[i])
        if r == canon:
            out.append(c)
            kept[i] = True
            continue
        if r not in maps:
            try:
                maps[r] = find_joint_map(c.skeleton)
            except RigMapError as e:
                maps[r] = e
        jm = maps[r]
        if isinstance(jm, RigMapError):
            skipped.append(Skipped(c.source, f"{c.source}: rig {rigs[r].name} cannot be "
                                   f"retargeted onto {rigs[canon].name}: {jm}"))
            continue
        key = _performer(c, r)
        if key not in retargeters:  # one per performer (bone lengths) of the rig
            retargeters[key] = Retargeter(
                c.skeleton, target, jm, target_map,
                stance_of(c.skeleton, jm, performers[key]), target_stance,
            )
        out.append(_retargeted(c, retargeters[key], fps, role_overrides, target_roles))
        kept[i] = True
    log.info("retargeted %d clip(s) of %d other rig(s) onto %s in %.2f s",
             int(np.sum(clip_rig != canon)), len(rigs) - 1, rigs[canon].name,
             time.perf_counter() - t0)
    # Rigs in first-appearance order, counted over the clips that made it in.
    counts = np.bincount(clip_rig[kept], minlength=len(rigs))
    rigs = [Rig(g.name, g.skeleton, g.source, int(n)) for g, n in zip(rigs, counts, strict=True)]
    used = [g for g in range(len(rigs)) if counts[g] > 0]
    renum = {g: n for n, g in enumerate(used)}
    meta = rigs_meta([rigs[g] for g in used], np.array([renum[int(g)] for g in clip_rig[kept]]))
    meta["canonical_rig"] = rigs[canon].name
    meta["retarget_time_s"] = round(time.perf_counter() - t0, 3)
    return out, skipped, meta


def _performer(c: Clip, rig: int) -> bytes:
    return np.asarray(c.skeleton.offsets).tobytes() + rig.to_bytes(4, "little")


STANCE_SAMPLE = 5_000  # frames measured for a rig's stance (evenly spaced over its clips)


def stance_of(skeleton: Skeleton, jm: JointMap, clips: Sequence[Clip]) -> Stance:
    """How a rig stands, measured on its clips (:func:`dmg.motion.retarget.stance_from_motion`
    over frames where a foot's ankle and toe are both in contact, up to
    :data:`STANCE_SAMPLE` frames): a rest pose need not stand (Bandai's bones all point
    along +X), and the elbow and knee hinges come from the motion."""
    lrot = np.concatenate([c.lrot for c in clips])
    rpos = np.concatenate([c.rpos for c in clips])
    con = np.concatenate([_analysed_contacts(c) for c in clips])
    rows = np.arange(0, lrot.shape[0], max(1, lrot.shape[0] // STANCE_SAMPLE))
    flat = np.stack([con[rows, 0] & con[rows, 1], con[rows, 2] & con[rows, 3]], axis=1)
    return stance_from_motion(skeleton, jm, lrot[rows], rpos[rows], flat)


def _analysed_contacts(c: Clip) -> NDArray[np.bool_]:
    if c.contacts is None:
        raise DatabaseError(f"{c.source}: clip was not analysed (no contacts)")
    return c.contacts


def _retargeted(
    c: Clip, rt: Retargeter, fps: float, role_overrides: dict[str, str] | None,
    roles: JointRoles,
) -> Clip:
    """Clip ``c`` moved onto ``rt.target`` at ``fps``, analysed again. Resampled on its own
    rig first (first and last frame exact), so the transfer runs on the frames kept (a
    120 fps clip into a 30 fps database: a quarter of them)."""
    src = Motion(c.skeleton, c.lrot, c.rpos, c.fps)
    if abs(c.fps - fps) > 1e-3 * fps:
        src, _ = resample(src, fps)
    lrot, root = rt.transfer(src.local_rotations, src.root_positions)
    lrot32 = rot.normalize(lrot).astype(np.float32)
    rpos32 = np.asarray(root, np.float32)
    _, gpos = rot.fk(lrot32, rt.target.local_positions(rpos32), rt.target.parents)
    out = Clip(
        name=c.name, source=c.source, labels=dict(c.labels), fps=float(fps),
        skeleton=rt.target, lrot=lrot32, rpos=rpos32, gpos=gpos.astype(np.float32),
        units=c.units,
    )
    return analyse(out, role_overrides, roles)
