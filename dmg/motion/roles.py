"""Joint roles (hips, head, hands, legs, feet, toes) found by name.

Covers the common naming conventions: Bandai Namco (``Hand_L``, ``UpperLeg_L``, ``Toes_L``),
CMU BVH and Mixamo (``LeftHand``, ``LeftUpLeg``, ``LeftToeBase``, ``mixamorig:``
namespaces), CMU/HDM05 ASF (``lhand``, ``lfemur``, ``ltibia``, ``lfoot``, ``ltoes``).
Anything else can be given explicitly with ``overrides={"left_foot": "MyAnkle", ...}``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from dmg.motion.skeleton import Skeleton

SIDED = {
    "hand": ("hand", "wrist"),
    "foot": ("foot", "ankle"),
    "toe": ("toebase", "toes", "toe", "ball"),
    "upleg": ("upleg", "upperleg", "thigh", "femur", "hip"),
    "knee": ("leg", "lowerleg", "knee", "shin", "calf", "tibia", "loleg"),
}
UNSIDED = {"hips": ("hips", "pelvis", "hip"), "head": ("head",)}
ROLE_NAMES = (
    "hips",
    "head",
    "left_hand",
    "right_hand",
    "left_upleg",
    "left_knee",
    "left_foot",
    "left_toe",
    "right_upleg",
    "right_knee",
    "right_foot",
    "right_toe",
)


def _split_side(name: str) -> tuple[str | None, str]:
    """('l' | 'r' | None, base name without separators), lower case, namespace removed."""
    n = name.split(":")[-1].split("|")[-1].lower()
    for pat in (r"^(left|right)[\s_.\-]*(.+)$", r"^(.+?)[\s_.\-]*(left|right)$"):
        m = re.match(pat, n)
        if m:
            side, base = (
                (m.group(1), m.group(2)) if pat.startswith("^(left") else (m.group(2), m.group(1))
            )
            return side[0], re.sub(r"[\s_.\-]", "", base)
    m = re.match(r"^(.+?)[\s_.\-]+([lr])$", n) or re.match(r"^([lr])[\s_.\-]+(.+)$", n)
    if m:
        a, b = m.group(1), m.group(2)
        side, base = (b, a) if b in ("l", "r") else (a, b)
        return side, re.sub(r"[\s_.\-]", "", base)
    base = re.sub(r"[\s_.\-]", "", n)
    # CMU ASF glues the side on: "lfoot", "rtibia". Accept only known words after it,
    # so "root" or "lowerback" are not read as sided.
    if base[:1] in ("l", "r"):
        words = {w for ws in SIDED.values() for w in ws}
        if base[1:] in words:
            return base[0], base[1:]
    return None, base


@dataclass(frozen=True)
class JointRoles:
    """Joint indices for each role (see :data:`ROLE_NAMES`)."""

    hips: int
    head: int
    left_hand: int
    right_hand: int
    left_upleg: int
    left_knee: int
    left_foot: int
    left_toe: int
    right_upleg: int
    right_knee: int
    right_foot: int
    right_toe: int

    @classmethod
    def from_skeleton(cls, skel: Skeleton, overrides: dict[str, str] | None = None) -> JointRoles:
        """Find every role by name; ``overrides`` maps role -> joint name and wins."""
        overrides = dict(overrides or {})
        unknown = set(overrides) - set(ROLE_NAMES)
        if unknown:
            raise ValueError(f"unknown joint roles {sorted(unknown)}; roles are {ROLE_NAMES}")
        parsed = [_split_side(n) for n in skel.names]
        found: dict[str, int] = {}
        for role in ROLE_NAMES:
            if role in overrides:
                found[role] = skel.index(overrides[role])
                continue
            if role in UNSIDED:
                cands = [
                    (UNSIDED[role].index(base), j)
                    for j, (side, base) in enumerate(parsed)
                    if side is None and base in UNSIDED[role]
                ]
                if role == "hips" and not cands:
                    cands = [(0, skel.root)]
            else:
                side, kind = role.split("_")
                cands = [
                    (SIDED[kind].index(base), j)
                    for j, (s, base) in enumerate(parsed)
                    if s == side[0] and base in SIDED[kind]
                ]
            if not cands:
                raise ValueError(
                    f"cannot find the {role.replace('_', ' ')} joint by name among "
                    f"{', '.join(skel.names)}; pass overrides={{'{role}': '<joint name>'}}"
                )
            found[role] = min(cands)[1]
        return cls(**found)

    @property
    def feature_joints(self) -> tuple[int, int, int, int, int]:
        """The five joints of F_E^15: left hand, right hand, left foot, right foot, head."""
        return (self.left_hand, self.right_hand, self.left_foot, self.right_foot, self.head)

    @property
    def contact_joints(self) -> tuple[int, int, int, int]:
        """Joints whose ground contact is tracked: left ankle, left toe, right ankle, right toe."""
        return (self.left_foot, self.left_toe, self.right_foot, self.right_toe)

    def as_dict(self) -> dict[str, int]:
        return {r: getattr(self, r) for r in ROLE_NAMES}


def leg_length(offsets: NDArray[np.floating], roles: JointRoles) -> float:
    """Leg length in metres: the mean over both legs of upper leg (hip to knee) plus lower leg
    (knee to ankle), i.e. of the knee's and the ankle's rest offsets ``offsets (J, 3)`` metres.

    The unit of the pose features and of the contact thresholds. Both legs are averaged so a
    skeleton with slightly uneven legs still gets one scale for the whole character.
    """
    # Four scalar norms summed left to right, exactly as the stored indexes were computed:
    # a vectorized norm can differ in the last bit, and leg lengths scale every feature.
    off = np.asarray(offsets, dtype=np.float64)
    return float(
        0.5
        * (
            np.linalg.norm(off[roles.left_knee])
            + np.linalg.norm(off[roles.left_foot])
            + np.linalg.norm(off[roles.right_knee])
            + np.linalg.norm(off[roles.right_foot])
        )
    )
