"""Motion transfer between humanoid skeletons of any topology (world-space rotation deltas).

Each rig's rest pose is aligned once to a canonical T pose: for every joint with a role
(:mod:`dmg.motion.rigmap`) a rotation ``C_j`` (world space, ``(J, 4)`` w-first) takes its
rest frame onto the canonical one, built from two directions: the bone's own (towards its
child in the chain: +Y up the spine, +-X out along the arms, -Y down the legs, +Z from foot
to toe) and a body direction (the hip or shoulder line, +X, or the body's forward, +Z). A
pose is then a world-space *delta* per role, ``D_j = G_j C_j^-1`` (``G_j`` the joint's
global rotation), which means the same on every rig; the target's global rotation is
``D C_target``. Bones point the same way on both rigs, so a T-pose rig and an A-pose rig
exchange motion correctly, and Bandai's rest (every bone along +X) needs nothing special.

- Spine and neck chains of different lengths share their rotation: the target's joint at
  fraction ``u`` of its chain takes the source delta slerped at ``u`` of the source's chain
  (the pelvis at 0, the chest at 1), so the chest is exact and the bend is spread.
- The root translation is the source pelvis position scaled by the hip-height ratio
  (target leg length over source leg length, thigh plus shin, both sides averaged),
  written into the target's motion root so that the target pelvis lands there.
- Target joints without a role (twist bones, fingers, props) keep the rotations given in
  ``fill_lrot`` (the key's, interpolated by the caller) or their rest (identity).
- An optional role one rig lacks: a target clavicle follows the chest, a target toe the
  foot; a source-only one is dropped.

Vectorized over frames; loops over joints only. Construction (once per skeleton pair) does
the alignment; :meth:`Retargeter.transfer` is the cheap per-call part.
"""

from __future__ import annotations

import logging

import numpy as np
from numpy.typing import NDArray

from dmg.motion import rotations as rot
from dmg.motion.rigmap import SIDES, JointMap, find_joint_map
from dmg.motion.skeleton import Skeleton

log = logging.getLogger(__name__)

_X = np.array([1.0, 0.0, 0.0])
_Y = np.array([0.0, 1.0, 0.0])
_Z = np.array([0.0, 0.0, 1.0])
_EPS = 1e-6


def _unit(v: NDArray[np.float64]) -> NDArray[np.float64]:
    n = float(np.linalg.norm(v))
    return v / n if n > _EPS else np.zeros(3)


def _frame(aim: NDArray[np.float64], sec: NDArray[np.float64]) -> NDArray[np.float64]:
    """Orthonormal basis (columns) with x along ``aim`` and y towards ``sec``."""
    x = _unit(aim)
    z = _unit(np.cross(x, sec))
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)


def leg_length(skeleton: Skeleton, jm: JointMap) -> float:
    """Thigh plus shin bone length in metres, mean of both sides (the hip-height measure)."""
    p = skeleton.rest_global_positions()
    total = 0.0
    for s in SIDES:
        thigh, shin, foot = jm.side("thigh", s), jm.side("shin", s), jm.side("foot", s)
        total += float(np.linalg.norm(p[shin] - p[thigh]) + np.linalg.norm(p[foot] - p[shin]))
    return 0.5 * total


def canonical_alignment(skeleton: Skeleton, jm: JointMap) -> NDArray[np.float64]:
    """``(J, 4)`` float64: per joint with a role, the world rotation taking its rest frame
    onto the canonical T pose's (identity for joints without a role)."""
    p = skeleton.rest_global_positions()
    out = rot.identity((skeleton.num_joints,))

    def first_nonzero(*vs: NDArray[np.float64]) -> NDArray[np.float64]:
        for v in vs:
            if np.linalg.norm(v) > _EPS:
                return _unit(v)
        return _unit(vs[-1])

    up = first_nonzero(p[jm.chest] - p[jm.pelvis], p[jm.head] - p[jm.pelvis])
    hips = first_nonzero(
        p[jm.thigh_l] - p[jm.thigh_r], p[jm.shin_l] - p[jm.shin_r], p[jm.foot_l] - p[jm.foot_r]
    )
    shoulders = first_nonzero(p[jm.upperarm_l] - p[jm.upperarm_r], hips)
    fwd = _unit(np.cross(hips - (hips @ up) * up, up))
    body = ((hips, _X), (fwd, _Z), (up, _Y), (shoulders, _X))

    def align(j: int, aim_r: NDArray[np.float64], aim_c: NDArray[np.float64],
              sec: tuple[NDArray[np.float64], NDArray[np.float64]]) -> None:
        aim_r = _unit(aim_r)
        for sec_r, sec_c in (sec, *body):
            # A body direction nearly along the bone cannot fix its twist: try the next one.
            if np.linalg.norm(np.cross(aim_r, sec_r)) > 0.2 and np.linalg.norm(
                np.cross(aim_c, sec_c)
            ) > 0.2:
                m = _frame(aim_c, sec_c) @ _frame(aim_r, sec_r).T
                out[j] = rot.from_matrix(m)
                return
        out[j] = rot.between(aim_r, aim_c)

    torso = [jm.pelvis, *jm.spine, *jm.neck, jm.head]
    align(jm.pelvis, up, _Y, (hips, _X))
    for k, j in enumerate(torso[1:-1], start=1):
        nxt = first_nonzero(*(p[c] - p[j] for c in torso[k + 1 :]), up)
        align(j, nxt, _Y, (shoulders, _X))
    align(jm.head, first_nonzero(p[jm.head] - p[torso[-2]], up), _Y, (shoulders, _X))
    for s, sign in zip(SIDES, (1.0, -1.0), strict=True):
        arm = jm.arm(s)
        for a, b in zip(arm[:-1], arm[1:], strict=True):
            align(a, first_nonzero(p[b] - p[a], sign * shoulders), sign * _X, (fwd, _Z))
        hand, fore = jm.side("hand", s), jm.side("forearm", s)
        assert hand is not None and fore is not None
        align(hand, first_nonzero(p[hand] - p[fore], sign * shoulders), sign * _X, (fwd, _Z))
        thigh, shin, foot, toe = (jm.side(r, s) for r in ("thigh", "shin", "foot", "toe"))
        assert thigh is not None and shin is not None and foot is not None
        align(thigh, first_nonzero(p[shin] - p[thigh], -up), -_Y, (fwd, _Z))
        align(shin, first_nonzero(p[foot] - p[shin], -up), -_Y, (fwd, _Z))
        if toe is not None:
            toe_dir = first_nonzero(p[toe] - p[foot], fwd)
            align(foot, toe_dir, _Z, (hips, _X))
            align(toe, toe_dir, _Z, (hips, _X))
        else:
            align(foot, first_nonzero(p[foot] - p[shin], -up), -_Y, (fwd, _Z))
    return out


def _chain_recipe(
    src: list[int], n_tgt: int
) -> list[tuple[int, int, float]]:
    """For each of ``n_tgt`` target chain joints, ``(source a, source b, weight of b)``;
    ``src[0]`` is the chain's base (pelvis or chest, fraction 0), the rest its joints."""
    n_src = len(src) - 1
    out = []
    for k in range(n_tgt):
        x = (k + 1) / n_tgt * n_src
        lo = min(int(np.floor(x + 1e-9)), n_src)
        hi = min(lo + 1, n_src)
        out.append((src[lo], src[hi], float(x - lo) if hi != lo else 0.0))
    return out


class Retargeter:
    """Transfers motion from ``source`` to ``target`` (any humanoid topologies).

    Built once per skeleton pair (the maps are found if not given; raises
    :class:`~dmg.motion.rigmap.RigMapError`); :meth:`transfer` is vectorized over frames.

    ``root_scale``: the hip-height ratio, target over source.
    """

    def __init__(
        self,
        source: Skeleton,
        target: Skeleton,
        source_map: JointMap | None = None,
        target_map: JointMap | None = None,
    ) -> None:
        self.source = source
        self.target = target
        self.source_map = source_map or find_joint_map(source)
        self.target_map = target_map or find_joint_map(target)
        sm, tm = self.source_map, self.target_map
        self._c_src = canonical_alignment(source, sm)
        self._c_tgt = canonical_alignment(target, tm)
        self.root_scale = leg_length(target, tm) / leg_length(source, sm)
        # Per target joint: (source a, source b, weight of b), or absent: no role.
        recipe: dict[int, tuple[int, int, float]] = {tm.pelvis: (sm.pelvis, sm.pelvis, 0.0)}
        j: int
        for j, r in zip(tm.spine, _chain_recipe([sm.pelvis, *sm.spine], len(tm.spine)),
                        strict=True):
            recipe[j] = r
        for j, r in zip(tm.neck, _chain_recipe([sm.chest, *sm.neck], len(tm.neck)),
                        strict=True):
            recipe[j] = r
        recipe[tm.head] = (sm.head, sm.head, 0.0)
        for s in SIDES:
            for role in ("upperarm", "forearm", "hand", "thigh", "shin", "foot"):
                a = sm.side(role, s)
                assert a is not None
                recipe[int(tm.side(role, s))] = (a, a, 0.0)  # type: ignore[arg-type]
            for role, fallback in (("clavicle", sm.chest), ("toe", sm.side("foot", s))):
                tj = tm.side(role, s)
                if tj is not None:
                    src = sm.side(role, s)
                    src = fallback if src is None else src
                    assert src is not None
                    recipe[tj] = (src, src, 0.0)
        self._recipe = recipe
        self._sources = sorted({x for a, b, _ in recipe.values() for x in (a, b)})
        # The target's motion root must carry the pelvis (be it or above it).
        if target.root != tm.pelvis and target.root not in _ancestors_of(target, tm.pelvis):
            raise ValueError(
                f"the target's motion root {target.names[target.root]!r} is not the pelvis "
                f"{target.names[tm.pelvis]!r} nor above it"
            )
        log.debug("retargeter %d -> %d joints, root scale %.3f", source.num_joints,
                  target.num_joints, self.root_scale)

    @property
    def unmapped_target_joints(self) -> tuple[int, ...]:
        """Target joints without a role (they keep ``fill_lrot`` or their rest)."""
        return tuple(j for j in range(self.target.num_joints) if j not in self._recipe)

    def transfer(
        self,
        lrot: NDArray[np.floating],
        root: NDArray[np.floating],
        fill_lrot: NDArray[np.floating] | None = None,
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The source motion ``lrot (F, Js, 4)``, ``root (F, 3)`` m on the target rig:
        ``(lrot (F, Jt, 4), root (F, 3) m)`` float64. ``fill_lrot (F, Jt, 4)`` or ``(Jt, 4)``:
        local rotations of the target's joints without a role (default: rest, identity);
        its values at joints with a role are ignored."""
        lrot_s = np.asarray(lrot, dtype=np.float64)
        root_s = np.asarray(root, dtype=np.float64)
        F = lrot_s.shape[0]
        src, tgt = self.source, self.target
        grot_s, gpos_s = rot.fk(lrot_s, src.local_positions(root_s), src.parents)
        deltas = {a: rot.mul_inv(grot_s[:, a], self._c_src[a]) for a in self._sources}
        if fill_lrot is None:
            fill = rot.identity((F, tgt.num_joints))
        else:
            fill = np.broadcast_to(np.asarray(fill_lrot, np.float64), (F, tgt.num_joints, 4))
        out = np.empty((F, tgt.num_joints, 4))
        grot = np.empty_like(out)
        for j in range(tgt.num_joints):
            p = int(tgt.parents[j])
            r = self._recipe.get(j)
            if r is None:
                out[:, j] = fill[:, j]
                grot[:, j] = out[:, j] if p < 0 else rot.mul(grot[:, p], out[:, j])
                continue
            a, b, w = r
            d = deltas[a] if w == 0.0 else rot.slerp(deltas[a], deltas[b], w)
            grot[:, j] = rot.mul(d, self._c_tgt[j])
            out[:, j] = grot[:, j] if p < 0 else rot.inv_mul(grot[:, p], grot[:, j])
        out = rot.normalize(out)
        # Root: put the target pelvis at the scaled source pelvis. A root translation moves
        # the pelvis by the root's parent rotation (static) applied to it, linearly.
        want = self.root_scale * gpos_s[:, self.source_map.pelvis]
        zero = np.zeros((F, 3))
        grot0, gpos0 = rot.fk(out, tgt.local_positions(zero), tgt.parents)
        pr = int(tgt.parents[tgt.root])
        shift = want - gpos0[:, self.target_map.pelvis]
        root_t = shift if pr < 0 else rot.inv_rotate(grot0[:, pr], shift)
        return out, root_t


def _ancestors_of(skeleton: Skeleton, j: int) -> list[int]:
    out = []
    p = int(skeleton.parents[j])
    while p >= 0:
        out.append(p)
        p = int(skeleton.parents[p])
    return out
