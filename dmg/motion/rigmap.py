"""Canonical humanoid roles of any skeleton: the :class:`JointMap`.

A humanoid rig is mapped onto these roles:

- ``pelvis``; ``spine``: the chain of joints from the pelvis (excluded) up to the joint the
  arms branch off (included, the chest), any length >= 1; ``neck``: the chain from there
  (excluded) up to the head (excluded), any length >= 0 (empty when the arms branch off the
  neck itself, as in 3ds Max Biped); ``head``;
- per side (``_l``, ``_r``): ``clavicle`` (optional), ``upperarm``, ``forearm``, ``hand``,
  ``thigh``, ``shin``, ``foot`` and ``toe`` (optional).

Joints that have no role (twist bones, fingers, props, CMU's ``lhipjoint``, UE's ``ik_*``
bones) are carried, not retargeted.

How a map is found (:func:`find_joint_map`):

1. **Names.** The hands, feet and head are found by name (any of the conventions: Bandai
   ``Hand_L``, UE ``hand_l``, Mixamo ``mixamorig:LeftHand``, Blender/Rigify ``hand.L`` with
   ``DEF-``/``ORG-`` prefixes, CMU ASF ``lwrist``, CMU BVH ``LeftWrist``/``LeftAnkle``,
   ``Bip001 L Hand``). The rest follows from the hierarchy: walking up from a hand, the
   joints below the branch point are forearm, upper arm and clavicle (twist joints
   skipped), walking up from a foot, shin and thigh; the pelvis is the joint the legs
   branch from (or the ``pelvis``/``hips`` joint above it). Walking the chain rather than
   matching each name avoids the conventions' conflicts (Mixamo's ``LeftShoulder`` is a
   clavicle, the CMU 3ds Max BVH's an upper arm).
2. **Topology**, when names fail: the pelvis is the motion root (or the first joint with
   more than one child under it); the two lowest leaves of the rest pose end the legs, the
   highest the spine and head, the two leaves farthest to the sides the arms; left is
   the +X side of a rest pose facing +Z (the toes' direction), so this needs a rest pose
   that stands (T or A pose), which most rigs from DCC tools have.
3. **Overrides** win over both (:func:`load_joint_map_file` reads them from JSON).

The override (joint-map) file format::

    {"roles": {"pelvis": "Hips", "spine": ["Spine", "Chest"], "neck": ["Neck"],
               "head": "Head", "hand_l": "MyLeftHand", "toe_r": null, ...}}

Keys are the role names of :data:`ROLES` (``spine``/``neck`` take a list of joint names,
the others one name, ``null`` for "none" on the optional ``clavicle_*``/``toe_*``). A
partial map is completed automatically; a file with unknown roles or joints is refused.

:class:`RigMapError` (a ``ValueError``) names the roles that could not be found and lists the
joints the skeleton has.
"""

from __future__ import annotations

import json
import logging
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dmg.motion.roles import JointRoles
from dmg.motion.skeleton import Skeleton

log = logging.getLogger(__name__)

SIDES = ("l", "r")
LIMB_ROLES = ("clavicle", "upperarm", "forearm", "hand", "thigh", "shin", "foot", "toe")
OPTIONAL_LIMB_ROLES = ("clavicle", "toe")
SINGLE_ROLES = ("pelvis", "head")
CHAIN_ROLES = ("spine", "neck")
# Every role name of a map (and of a joint-map file), in a fixed order.
ROLES: tuple[str, ...] = (
    "pelvis",
    "spine",
    "neck",
    "head",
    *(f"{r}_{s}" for s in SIDES for r in LIMB_ROLES),
)
REQUIRED_ROLES: tuple[str, ...] = tuple(
    r for r in ROLES if r != "neck" and r.rsplit("_", 1)[0] not in OPTIONAL_LIMB_ROLES
)

# Base names (side, separators and namespaces removed, lower case) that identify a joint.
_HAND = ("hand", "wrist")
_FOOT = ("foot", "ankle")
_HEAD = ("head",)
_TOE = ("toebase", "toes", "toe", "toe0", "ball", "toe01")
_PELVIS = ("hips", "pelvis", "hip")
_TWIST = re.compile(r"twist|roll|bend|share|helper|corrective")
_PREFIXES = re.compile(r"^(def|org|mch|drv)[-_.]", re.I)
_BIPED = re.compile(r"^bip\d*[\s_]+", re.I)


class RigMapError(ValueError):
    """A skeleton cannot be mapped onto the roles: ``missing`` names the roles, the message
    lists the joints the skeleton has."""

    def __init__(self, problem: str, missing: Sequence[str], names: Sequence[str]) -> None:
        self.missing = tuple(missing)
        self.joint_names = tuple(names)
        shown = ", ".join(names[:120]) + (" ..." if len(names) > 120 else "")
        need = f"missing roles: {', '.join(self.missing)}; " if self.missing else ""
        super().__init__(
            f"{problem}; {need}the skeleton's {len(names)} joints are: {shown} "
            f"(give a joint map, e.g. --joint-map map.json with "
            f'{{"roles": {{"hand_l": "<joint name>", ...}}}})'
        )


@dataclass(frozen=True)
class JointMap:
    """Joint indices of each role on one skeleton (``None``: an optional role the rig lacks).

    spine: pelvis (excluded) to chest (included, the joint the arms branch off), >= 1 joint.
    neck: chest (excluded) to head (excluded), >= 0 joints.
    """

    pelvis: int
    spine: tuple[int, ...]
    neck: tuple[int, ...]
    head: int
    clavicle_l: int | None
    upperarm_l: int
    forearm_l: int
    hand_l: int
    thigh_l: int
    shin_l: int
    foot_l: int
    toe_l: int | None
    clavicle_r: int | None
    upperarm_r: int
    forearm_r: int
    hand_r: int
    thigh_r: int
    shin_r: int
    foot_r: int
    toe_r: int | None

    @property
    def chest(self) -> int:
        """The joint the arms branch off (last of the spine chain)."""
        return self.spine[-1]

    def side(self, role: str, side: str) -> int | None:
        """The joint of limb ``role`` (e.g. ``"hand"``) on ``side`` (``"l"`` or ``"r"``)."""
        v: int | None = getattr(self, f"{role}_{side}")
        return v

    def arm(self, side: str) -> tuple[int, ...]:
        """Clavicle (if any), upper arm, forearm, hand of ``side``."""
        js = [self.side(r, side) for r in ("clavicle", "upperarm", "forearm", "hand")]
        return tuple(j for j in js if j is not None)

    def leg(self, side: str) -> tuple[int, ...]:
        """Thigh, shin, foot, toe (if any) of ``side``."""
        js = [self.side(r, side) for r in ("thigh", "shin", "foot", "toe")]
        return tuple(j for j in js if j is not None)

    def mapped(self) -> tuple[int, ...]:
        """Every joint that has a role, sorted."""
        out: set[int] = set()
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, tuple):
                out.update(v)
            elif v is not None:
                out.add(v)
        return tuple(sorted(out))

    def as_names(self, skeleton: Skeleton) -> dict[str, Any]:
        """The map in the joint-map file's form: role -> joint name (list for chains, None
        for absent optional roles)."""
        out: dict[str, Any] = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, tuple):
                out[f.name] = [skeleton.names[j] for j in v]
            else:
                out[f.name] = None if v is None else skeleton.names[v]
        return out

    def joint_roles(self) -> JointRoles:
        """The feature/contact roles (:class:`dmg.motion.roles.JointRoles`) of this map: a
        missing toe is replaced by the foot (contacts then track the ankle twice)."""
        return JointRoles(
            hips=self.pelvis,
            head=self.head,
            left_hand=self.hand_l,
            right_hand=self.hand_r,
            left_upleg=self.thigh_l,
            left_knee=self.shin_l,
            left_foot=self.foot_l,
            left_toe=self.foot_l if self.toe_l is None else self.toe_l,
            right_upleg=self.thigh_r,
            right_knee=self.shin_r,
            right_foot=self.foot_r,
            right_toe=self.foot_r if self.toe_r is None else self.toe_r,
        )


# --------------------------------------------------------------------------------------------
# Names


def normalize_name(name: str) -> str:
    """Lower case, namespace (``mixamorig:``, ``a|b``), rig prefixes (``DEF-``, ``ORG-``) and
    the 3ds Max ``Bip001`` prefix removed."""
    n = name.split(":")[-1].split("|")[-1].strip()
    n = _PREFIXES.sub("", n)
    n = _BIPED.sub("", n)
    return n.lower()


def split_side(name: str) -> tuple[str | None, str]:
    """``('l' | 'r' | None, base)`` of a joint name: base in lower case without separators.

    ``LeftUpLeg`` -> ('l', 'upleg'), ``thigh_r`` / ``thigh.R`` / ``Thigh_R`` -> ('r', 'thigh'),
    ``Bip001 L Thigh`` -> ('l', 'thigh'), CMU's ``lfemur`` -> ('l', 'femur') (a glued side
    letter only before a known limb word, so ``root`` and ``lowerback`` stay unsided)."""
    n = normalize_name(name)
    sep = r"[\s_.\-]"
    m = re.match(rf"^(left|right){sep}*(.+)$", n)
    if m:
        return m.group(1)[0], re.sub(sep, "", m.group(2))
    m = re.match(rf"^(.+?){sep}*(left|right)$", n)
    if m:
        return m.group(2)[0], re.sub(sep, "", m.group(1))
    m = re.match(rf"^(.+?){sep}+([lr])$", n)
    if m:
        return m.group(2), re.sub(sep, "", m.group(1))
    m = re.match(rf"^([lr]){sep}+(.+)$", n)
    if m:
        return m.group(1), re.sub(sep, "", m.group(2))
    base = re.sub(sep, "", n)
    if base[:1] in ("l", "r") and base[1:] in _GLUED_WORDS:
        return base[0], base[1:]
    return None, base


_GLUED_WORDS = frozenset(
    {*_HAND, *_FOOT, *_TOE, "femur", "tibia", "humerus", "radius", "clavicle", "hipjoint",
     "upleg", "leg", "arm", "forearm", "shoulder", "collar", "thumb", "fingers"}
)


def _is_twist(skeleton: Skeleton, j: int, chain_names: set[str]) -> bool:
    """A helper joint inside a limb chain: twist/roll bones, and Rigify's numbered segments
    (``upper_arm.L.001`` next to ``upper_arm.L``)."""
    n = normalize_name(skeleton.names[j])
    if _TWIST.search(n):
        return True
    m = re.match(r"^(.*)\.\d{3}$", skeleton.names[j])
    return m is not None and m.group(1) in chain_names


# --------------------------------------------------------------------------------------------
# Hierarchy helpers


def _ancestors(parents: NDArray[np.int32], j: int) -> list[int]:
    """``j``'s ancestors, nearest first (``j`` excluded)."""
    out = []
    p = int(parents[j])
    while p >= 0:
        out.append(p)
        p = int(parents[p])
    return out


def _path_between(parents: NDArray[np.int32], top: int, bottom: int) -> list[int] | None:
    """Joints strictly below ``top`` down to ``bottom`` (included), top first; None if
    ``top`` is not an ancestor of ``bottom``."""
    chain = [bottom]
    for a in _ancestors(parents, bottom):
        if a == top:
            return chain[::-1]
        chain.append(a)
    return None


def _depth(parents: NDArray[np.int32], j: int) -> int:
    return len(_ancestors(parents, j))


def _lca(parents: NDArray[np.int32], a: int, b: int) -> int:
    aa = [a, *_ancestors(parents, a)]
    bb = {b, *_ancestors(parents, b)}
    for j in aa:
        if j in bb:
            return j
    return 0


# --------------------------------------------------------------------------------------------
# Finding the map


def _by_name(skeleton: Skeleton) -> dict[str, int]:
    """Hands, feet, head, pelvis and toes found by name (roles that match nothing absent)."""
    parsed = [split_side(n) for n in skeleton.names]
    par = skeleton.parents
    found: dict[str, int] = {}

    def shallowest(cands: list[int]) -> int | None:
        return min(cands, key=lambda j: (_depth(par, j), j)) if cands else None

    for side in SIDES:
        for role, words in (("hand", _HAND), ("foot", _FOOT)):
            # The shallowest: CMU's lwrist sits above its lhand, and the wrist is the hand.
            j = shallowest([i for i, (s, b) in enumerate(parsed) if s == side and b in words])
            if j is not None:
                found[f"{role}_{side}"] = j
    j = shallowest([i for i, (s, b) in enumerate(parsed) if s is None and b in _HEAD])
    if j is not None:
        found["head"] = j
    j = shallowest([i for i, (s, b) in enumerate(parsed) if s is None and b in _PELVIS])
    if j is not None:
        found["pelvis"] = j
    for side in SIDES:
        foot = found.get(f"foot_{side}")
        if foot is None:
            continue
        below = [i for i, (s, b) in enumerate(parsed) if b in _TOE and foot in _ancestors(par, i)]
        j = shallowest(below)
        if j is not None:
            found[f"toe_{side}"] = j
    return found


def _by_topology(skeleton: Skeleton) -> dict[str, int]:
    """Hands, feet, head, pelvis and toes from the rest pose's shape (see module doc)."""
    par = skeleton.parents
    n = skeleton.num_joints
    gpos = skeleton.rest_global_positions()
    pelvis = skeleton.root
    while len(skeleton.children(pelvis)) == 1:
        pelvis = skeleton.children(pelvis)[0]
    below = [j for j in range(n) if pelvis in _ancestors(par, j)]
    leaves = [j for j in below if not skeleton.children(j)]
    if len(leaves) < 5:
        return {}
    found: dict[str, int] = {"pelvis": pelvis}
    by_height = sorted(leaves, key=lambda j: gpos[j, 1])
    legs = by_height[:2]
    head = by_height[-1]
    # Legs end well below the pelvis, the head well above it (else this is no standing rest).
    span = gpos[head, 1] - gpos[pelvis, 1]
    if span <= 0 or max(gpos[legs, 1]) > gpos[pelvis, 1] - span:
        return {}
    # Left/right: +X when facing +Z; facing from the toes (the last bone of each leg).
    fwd = np.zeros(3)
    feet: list[tuple[int, int | None]] = []
    for leaf in legs:
        bone = gpos[leaf] - gpos[par[leaf]]
        if abs(bone[1]) < 0.7 * np.linalg.norm(bone):  # mostly horizontal: a toe
            feet.append((int(par[leaf]), leaf))
            fwd += bone * np.array([1.0, 0.0, 1.0])
        else:
            feet.append((leaf, None))
    fwd = fwd / np.linalg.norm(fwd) if np.linalg.norm(fwd) > 1e-9 else np.array([0.0, 0, 1])
    left_dir = np.cross([0.0, 1.0, 0.0], fwd)
    feet.sort(key=lambda ft: -float(gpos[ft[0]] @ left_dir))
    for side, (foot, toe) in zip(SIDES, feet, strict=True):
        found[f"foot_{side}"] = foot
        if toe is not None:
            found[f"toe_{side}"] = toe
    found["head"] = head
    head_path = {head, *_ancestors(par, head)}
    arms = [j for j in leaves if j not in legs and j != head]
    arms.sort(key=lambda j: float(gpos[j] @ left_dir))
    if len(arms) < 2:
        return found
    for side, leaf in (("l", arms[-1]), ("r", arms[0])):
        branch = next(a for a in _ancestors(par, leaf) if a in head_path)
        chain = _path_between(par, branch, leaf) or []
        # clavicle, upper arm, forearm, hand[, finger joints...]: the hand is the 4th joint
        # of a long arm, the 3rd of a short one.
        found[f"hand_{side}"] = chain[3] if len(chain) >= 5 else chain[-1]
    return found


_END = re.compile(r"(end|top|nub|tip)$")


def _head_above_arms(skeleton: Skeleton, hand_l: int, hand_r: int) -> int | None:
    """The head of a rig whose head is not named so (Rigify's ``spine.006``): the end of the
    longest chain going on from where the arms branch, not into an arm; an end marker
    (``head_end``, ``HeadTop_End``) is skipped."""
    par = skeleton.parents
    branch = _lca(par, hand_l, hand_r)
    arms = {hand_l, hand_r, *_ancestors(par, hand_l), *_ancestors(par, hand_r)}
    best: tuple[int, int] | None = None
    for j in range(skeleton.num_joints):
        if j in arms or branch not in _ancestors(par, j) or skeleton.children(j):
            continue
        path = _path_between(par, branch, j) or []
        if any(p in arms for p in path):
            continue
        if _END.search(normalize_name(skeleton.names[j])) and len(path) > 1:
            j, path = path[-2], path[:-1]
        if best is None or len(path) > best[0]:
            best = (len(path), j)
    return None if best is None else best[1]


def _complete(skeleton: Skeleton, ends: Mapping[str, int]) -> tuple[dict[str, Any], list[str]]:
    """The whole map from its ends (hands, feet, head, maybe pelvis and toes), walking the
    hierarchy; returns the roles and the list of required roles it could not find."""
    par = skeleton.parents
    roles: dict[str, Any] = {"clavicle_l": None, "clavicle_r": None, "neck": ()}
    roles.update({k: v for k, v in ends.items()})
    roles.setdefault("toe_l", None)
    roles.setdefault("toe_r", None)
    if "head" not in ends and "hand_l" in ends and "hand_r" in ends:
        head = _head_above_arms(skeleton, ends["hand_l"], ends["hand_r"])
        if head is not None:
            ends = {**ends, "head": head}
            roles["head"] = head
    missing = [r for r in ("hand_l", "hand_r", "foot_l", "foot_r", "head") if r not in ends]
    if missing:
        return roles, missing
    head = ends["head"]
    head_path = [head, *_ancestors(par, head)]
    names = set(skeleton.names)
    legs_lca = _lca(par, ends["foot_l"], ends["foot_r"])
    for side in SIDES:
        foot = ends[f"foot_{side}"]
        above = {legs_lca, *_ancestors(par, legs_lca)}
        chain = [j for j in _ancestors(par, foot) if j not in above]
        chain = [j for j in chain if not _is_twist(skeleton, j, names)]
        if len(chain) < 2:
            missing += [f"shin_{side}", f"thigh_{side}"][len(chain):]
            continue
        roles[f"shin_{side}"], roles[f"thigh_{side}"] = chain[0], chain[1]
    pelvis = ends.get("pelvis")
    if pelvis is None or pelvis not in (legs_lca, *_ancestors(par, legs_lca)):
        pelvis = legs_lca
    roles["pelvis"] = pelvis
    branch_l = branch_r = None
    for side in SIDES:
        hand = ends[f"hand_{side}"]
        up = _ancestors(par, hand)
        branch = next((a for a in up if a in head_path), None)
        if branch is None:
            missing += [f"upperarm_{side}", f"forearm_{side}"]
            continue
        chain = [j for j in up[: up.index(branch)] if not _is_twist(skeleton, j, names)]
        if len(chain) < 2:
            missing += [f"forearm_{side}", f"upperarm_{side}"][len(chain):]
            continue
        roles[f"forearm_{side}"], roles[f"upperarm_{side}"] = chain[0], chain[1]
        roles[f"clavicle_{side}"] = chain[2] if len(chain) >= 3 else None
        if side == "l":
            branch_l = branch
        else:
            branch_r = branch
    if branch_l is not None and branch_r is not None:
        chest = branch_l if _depth(par, branch_l) <= _depth(par, branch_r) else branch_r
        spine = _path_between(par, pelvis, chest)
        if not spine:
            missing.append("spine")
        else:
            roles["spine"] = tuple(spine)
            neck = _path_between(par, chest, head) or [head]
            roles["neck"] = tuple(neck[:-1])
    return roles, missing


def _resolve_overrides(skeleton: Skeleton, overrides: Mapping[str, Any]) -> dict[str, Any]:
    """Role -> joint index (tuple for chains, None for "none") from role -> joint name(s)."""
    out: dict[str, Any] = {}
    unknown = sorted(set(overrides) - set(ROLES))
    if unknown:
        raise RigMapError(f"unknown roles {unknown} in the joint map (roles: "
                          f"{', '.join(ROLES)})", (), skeleton.names)

    def index(role: str, name: Any) -> int:
        if not isinstance(name, str) or name not in skeleton.names:
            raise RigMapError(f"joint map role {role!r}: no joint named {name!r}", (),
                              skeleton.names)
        return skeleton.names.index(name)

    for role, v in overrides.items():
        if role in CHAIN_ROLES:
            if isinstance(v, str) or not isinstance(v, Sequence):
                raise RigMapError(f"joint map role {role!r} must be a list of joint names",
                                  (), skeleton.names)
            out[role] = tuple(index(role, x) for x in v)
        elif v is None:
            if role not in REQUIRED_ROLES:
                out[role] = None
            else:
                raise RigMapError(f"joint map role {role!r} is required (cannot be null)",
                                  (role,), skeleton.names)
        else:
            out[role] = index(role, v)
    return out


def _check(skeleton: Skeleton, roles: Mapping[str, Any]) -> JointMap:
    """The :class:`JointMap` of complete ``roles``, checked: distinct joints, chains that are
    connected paths of the hierarchy."""
    par = skeleton.parents
    missing = [r for r in REQUIRED_ROLES if roles.get(r) in (None, ())]
    if missing:
        raise RigMapError("cannot map the skeleton onto the humanoid roles", missing,
                          skeleton.names)
    jm = JointMap(**{r: roles.get(r) for r in ROLES})  # type: ignore[arg-type]
    used: list[int] = []
    for f in fields(jm):
        v = getattr(jm, f.name)
        used += list(v) if isinstance(v, tuple) else ([] if v is None else [v])
    if len(used) != len(set(used)):
        dup = sorted({skeleton.names[j] for j in used if used.count(j) > 1})
        raise RigMapError(f"joints {dup} have more than one role", (), skeleton.names)
    chain = [jm.pelvis, *jm.spine, *jm.neck, jm.head]
    for a, b in zip(chain[:-1], chain[1:], strict=True):
        if a not in _ancestors(par, b):
            raise RigMapError(
                f"the pelvis-spine-neck-head chain is broken: {skeleton.names[a]!r} is not "
                f"above {skeleton.names[b]!r}", (), skeleton.names)
    for side in SIDES:
        for limb in (jm.arm(side), jm.leg(side)):
            for a, b in zip(limb[:-1], limb[1:], strict=True):
                if a not in _ancestors(par, b):
                    raise RigMapError(
                        f"the {'left' if side == 'l' else 'right'} limb is broken: "
                        f"{skeleton.names[a]!r} is not above {skeleton.names[b]!r}",
                        (), skeleton.names)
    return jm


def find_joint_map(
    skeleton: Skeleton, overrides: Mapping[str, Any] | None = None
) -> JointMap:
    """The :class:`JointMap` of ``skeleton``: by names, else by topology, ``overrides``
    (role -> joint name, or list of names for ``spine``/``neck``, None for an absent
    optional role) winning over both. Raises :class:`RigMapError`."""
    over = _resolve_overrides(skeleton, overrides or {})
    ends_keys = ("hand_l", "hand_r", "foot_l", "foot_r", "head", "pelvis", "toe_l", "toe_r")
    attempts = []
    for how, finder in (("names", _by_name), ("topology", _by_topology)):
        ends = finder(skeleton)
        ends.update({k: v for k, v in over.items() if k in ends_keys and v is not None})
        roles, missing = _complete(skeleton, ends)
        roles.update(over)
        missing = [r for r in missing if roles.get(r) in (None, ())]
        missing += [r for r in REQUIRED_ROLES if roles.get(r) in (None, ()) and r not in missing]
        if not missing:
            try:
                jm = _check(skeleton, roles)
            except RigMapError as e:
                attempts.append((how, e.missing, str(e).split(";")[0]))
                continue
            log.debug("joint map of %d joints found by %s", skeleton.num_joints, how)
            return jm
        attempts.append((how, tuple(missing), ""))
    _how, gone, problem = attempts[0] if attempts[0][1] or not attempts[1][1] else attempts[1]
    raise RigMapError(problem or "cannot map the skeleton onto the humanoid roles (by "
                      "names or by topology)", gone, skeleton.names)


def load_joint_map_file(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The overrides of a joint-map JSON file (format in the module doc). Raises
    ``ValueError`` naming the file for a malformed one."""
    try:
        with open(path, encoding="utf-8") as fh:
            data = json.load(fh)
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"cannot read joint map {path}: {e}") from None
    return parse_joint_map(data, str(path))


def parse_joint_map(data: Any, where: str = "joint map") -> dict[str, Any]:
    """Overrides from a parsed joint-map document ``{"roles": {...}}`` (checked shape)."""
    if not isinstance(data, dict) or not isinstance(data.get("roles"), dict):
        raise ValueError(f'{where}: expected an object {{"roles": {{role: joint name}}}}')
    if set(data) - {"roles", "comment"}:
        raise ValueError(f"{where}: unknown keys {sorted(set(data) - {'roles', 'comment'})}")
    roles = data["roles"]
    for role, v in roles.items():
        if role not in ROLES:
            raise ValueError(f"{where}: unknown role {role!r}; roles: {', '.join(ROLES)}")
        if role in CHAIN_ROLES:
            if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
                raise ValueError(f"{where}: role {role!r} takes a list of joint names")
        elif v is not None and not isinstance(v, str):
            raise ValueError(f"{where}: role {role!r} takes a joint name (or null)")
    return dict(roles)
