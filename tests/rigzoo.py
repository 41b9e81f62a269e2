"""A zoo of humanoid rigs built in the tests from real motion (never files on disk).

Every rig is made from a CMU ASF/AMC clip of the shared data (``cmu-asfamc/02/02_01.amc``,
a walk at 120 fps, T-pose rest) by operations that keep the motion a real one:

- renamed to the UE mannequin, Mixamo, Blender/Rigify (also ``DEF-``), 3ds Max CMU BVH and
  3ds Max Biped conventions (:data:`CONVENTIONS`), joints without a role renamed too;
- an A-pose rest (:func:`re_rest`: the same world motion on a skeleton whose rest has the
  arms 45 degrees down);
- an extra spine joint (:func:`insert_joint`: a bone split in two, the world pose unchanged)
  and a missing one (:func:`remove_joint`: the joint's rotation folded into its children);
- twist joints (:func:`add_leaf`: UE-style ``*_twist_01_*`` children half-way down the
  upper arms, forearms and thighs, turning with half their child's rotation);
- a UE-style ``root`` joint on the floor above the pelvis carrying the translation
  (:func:`ground_root`);
- a smaller rig marked as centimetres and Z-up (:func:`scaled`; inside ``dmg`` lengths are
  metres and Y up, the file convention rides along in ``Motion.units``);
- 24, 60 and 120 fps (:func:`dmg.motion.resample.resample`).

``zoo(name)`` returns ``(motion, expected)``: the rig's motion and, for every role, the joint
name the map must find (``None`` where that rig has no such optional role).
"""

from __future__ import annotations

import functools
from dataclasses import replace
from pathlib import Path

import numpy as np

from dmg.io import load_motion
from dmg.motion import rotations as rot
from dmg.motion.resample import resample
from dmg.motion.skeleton import Motion, Skeleton, SourceUnits

CMU_CLIP = Path("cmu-asfamc") / "02" / "02_01.amc"

# The CMU skeleton's role joints (left side; the right side mirrors l -> r).
CMU_ROLES = {
    "pelvis": "root", "spine": ["lowerback", "upperback", "thorax"],
    "neck": ["lowerneck", "upperneck"], "head": "head",
    "clavicle_l": "lclavicle", "upperarm_l": "lhumerus", "forearm_l": "lradius",
    "hand_l": "lwrist", "thigh_l": "lfemur", "shin_l": "ltibia", "foot_l": "lfoot",
    "toe_l": "ltoes",
}

# CMU joint name (left side, or unsided) -> the convention's name; "{S}" is the side in the
# convention's spelling (see SIDE_SPELLING).
CONVENTIONS: dict[str, dict[str, str]] = {
    "ue": {
        "root": "pelvis", "lowerback": "spine_01", "upperback": "spine_02",
        "thorax": "spine_03", "lowerneck": "neck_01", "upperneck": "neck_02", "head": "head",
        "lclavicle": "clavicle_{S}", "lhumerus": "upperarm_{S}", "lradius": "lowerarm_{S}",
        "lwrist": "hand_{S}", "lhand": "middle_metacarpal_{S}", "lfingers": "middle_01_{S}",
        "lthumb": "thumb_01_{S}", "lhipjoint": "hip_attach_{S}", "lfemur": "thigh_{S}",
        "ltibia": "calf_{S}", "lfoot": "foot_{S}", "ltoes": "ball_{S}",
    },
    "mixamo": {
        "root": "mixamorig:Hips", "lowerback": "mixamorig:Spine",
        "upperback": "mixamorig:Spine1", "thorax": "mixamorig:Spine2",
        "lowerneck": "mixamorig:Neck", "upperneck": "mixamorig:Neck1",
        "head": "mixamorig:Head", "lclavicle": "mixamorig:{S}Shoulder",
        "lhumerus": "mixamorig:{S}Arm", "lradius": "mixamorig:{S}ForeArm",
        "lwrist": "mixamorig:{S}Hand", "lhand": "mixamorig:{S}HandMiddle1",
        "lfingers": "mixamorig:{S}HandMiddle2", "lthumb": "mixamorig:{S}HandThumb1",
        "lhipjoint": "mixamorig:{S}UpLegRoot", "lfemur": "mixamorig:{S}UpLeg",
        "ltibia": "mixamorig:{S}Leg", "lfoot": "mixamorig:{S}Foot",
        "ltoes": "mixamorig:{S}ToeBase",
    },
    "blender": {
        "root": "spine", "lowerback": "spine.001", "upperback": "spine.002",
        "thorax": "spine.003", "lowerneck": "spine.004", "upperneck": "spine.005",
        "head": "spine.006", "lclavicle": "shoulder.{S}", "lhumerus": "upper_arm.{S}",
        "lradius": "forearm.{S}", "lwrist": "hand.{S}", "lhand": "palm.02.{S}",
        "lfingers": "f_middle.01.{S}", "lthumb": "thumb.01.{S}", "lhipjoint": "pelvis.{S}",
        "lfemur": "thigh.{S}", "ltibia": "shin.{S}", "lfoot": "foot.{S}", "ltoes": "toe.{S}",
    },
    "3dsmax": {
        "root": "Hips", "lowerback": "Chest", "upperback": "Chest2", "thorax": "Chest3",
        "lowerneck": "Neck", "upperneck": "Neck1", "head": "Head",
        "lclavicle": "{S}Collar", "lhumerus": "{S}Shoulder", "lradius": "{S}Elbow",
        "lwrist": "{S}Wrist", "lhand": "{s}hand", "lfingers": "{S}FingerBase",
        "lthumb": "{S}Thumb", "lhipjoint": "{S}HipJoint", "lfemur": "{S}Hip",
        "ltibia": "{S}Knee", "lfoot": "{S}Ankle", "ltoes": "{S}Toe",
    },
    "biped": {
        "root": "Bip001 Pelvis", "lowerback": "Bip001 Spine", "upperback": "Bip001 Spine1",
        "thorax": "Bip001 Spine2", "lowerneck": "Bip001 Neck", "upperneck": "Bip001 Neck1",
        "head": "Bip001 Head", "lclavicle": "Bip001 {B} Clavicle",
        "lhumerus": "Bip001 {B} UpperArm", "lradius": "Bip001 {B} Forearm",
        "lwrist": "Bip001 {B} Hand", "lhand": "Bip001 {B} Finger2",
        "lfingers": "Bip001 {B} Finger21", "lthumb": "Bip001 {B} Finger0",
        "lhipjoint": "Bip001 {B} HipJoint", "lfemur": "Bip001 {B} Thigh",
        "ltibia": "Bip001 {B} Calf", "lfoot": "Bip001 {B} Foot", "ltoes": "Bip001 {B} Toe0",
    },
}
# Side spellings per placeholder: {S} as in UE/Blender/Mixamo, {s} lower case, {B} Biped.
SIDE_SPELLING = {
    "ue": {"S": ("l", "r")}, "blender": {"S": ("L", "R")},
    "mixamo": {"S": ("Left", "Right")}, "3dsmax": {"S": ("Left", "Right"), "s": ("l", "r")},
    "biped": {"B": ("L", "R")},
}

RIGS = (
    "cmu", "ue", "ue_root", "mixamo", "blender", "blender_def", "3dsmax", "biped", "apose",
    "extra_spine", "short_spine", "twist", "small_cm_zup", "fps24", "fps60",
)


def cmu_source(shared_data: Path) -> Motion:
    """The base clip (first 2 s at 120 fps, so tests stay fast)."""
    return _cmu(str(shared_data))


@functools.lru_cache(maxsize=2)
def _cmu(shared_data: str) -> Motion:
    m = load_motion(Path(shared_data) / CMU_CLIP)
    return m.slice(0, 241)


def _convention_name(conv: str, cmu_name: str) -> str:
    table = CONVENTIONS[conv]
    side = None
    base = cmu_name
    if cmu_name not in table and cmu_name[:1] in ("l", "r") and "l" + cmu_name[1:] in table:
        side, base = cmu_name[0], "l" + cmu_name[1:]
    pattern = table[base]
    for key, (left, right) in SIDE_SPELLING[conv].items():
        pattern = pattern.replace("{" + key + "}", left if side != "r" else right)
    return pattern


def renamed(m: Motion, names: list[str]) -> Motion:
    skel = replace(m.skeleton, names=tuple(names), rotation_orders=None)
    return replace(m, skeleton=skel)


def expected_roles(conv: str | None, cmu_roles: dict[str, object] | None = None
                   ) -> dict[str, object]:
    """Role -> joint name on a rig renamed by ``conv`` (None: CMU names)."""
    out: dict[str, object] = {}
    for role, v in (cmu_roles or CMU_ROLES).items():
        for side in ("l", "r"):
            if not role.endswith("_l") and side == "r":
                continue
            r = role if not role.endswith("_l") else role[:-1] + side
            names = v if isinstance(v, list) else [v]
            names = [n if side == "l" or role in ("spine", "neck") else "r" + n[1:]
                     for n in names]  # type: ignore[index]
            if conv is not None:
                names = [_convention_name(conv, str(n)) for n in names]
            out[r] = names if isinstance(v, list) else names[0]
    return out


def re_rest(m: Motion, rest_lrot: np.ndarray) -> Motion:
    """The same world motion on a skeleton whose rest pose is ``rest_lrot (J, 4)`` of the old
    one (its offsets are that pose's bones in world space; rotations re-expressed)."""
    skel = m.skeleton
    g_b, p_b = rot.fk(rest_lrot, skel.offsets, skel.parents)
    off = skel.offsets.copy()
    for j in range(1, skel.num_joints):
        off[j] = p_b[j] - p_b[skel.parents[j]]
    g, _ = m.fk()
    g_new = rot.mul(np.asarray(g, np.float64), rot.conj(g_b))
    lrot = rot.ik_local(g_new, skel.parents)
    new = replace(skel, offsets=off, end_sites=None, rotation_orders=None)
    return replace(m, skeleton=new, local_rotations=rot.normalize(lrot))


def insert_joint(m: Motion, child: str, new_name: str) -> Motion:
    """Split the bone into ``child`` in two at its middle: the world pose is unchanged."""
    skel = m.skeleton
    c = skel.index(child)
    p = int(skel.parents[c])
    order = list(range(c)) + [-1] + list(range(c, skel.num_joints))
    names, parents, offsets, cols = [], [], [], []
    index_of = {}
    for k, j in enumerate(order):
        index_of[j] = k
    for j in order:
        if j == -1:
            names.append(new_name)
            parents.append(index_of[p])
            offsets.append(skel.offsets[c] / 2)
            cols.append(rot.identity((m.num_frames,)))
        else:
            names.append(skel.names[j])
            par = -1 if skel.parents[j] < 0 else (index_of[-1] if j == c else
                                                  index_of[int(skel.parents[j])])
            parents.append(par)
            offsets.append(skel.offsets[c] / 2 if j == c else skel.offsets[j])
            cols.append(np.asarray(m.local_rotations[:, j], np.float64))
    new = Skeleton(tuple(names), np.array(parents), np.array(offsets), root=index_of[skel.root])
    return replace(m, skeleton=new, local_rotations=np.stack(cols, axis=1))


def remove_joint(m: Motion, name: str) -> Motion:
    """Remove joint ``name``; its children hang from its parent, its rotation folded into
    theirs (their world rotations stay, their positions move by what it bent)."""
    skel = m.skeleton
    j = skel.index(name)
    keep = [k for k in range(skel.num_joints) if k != j]
    index_of = {k: i for i, k in enumerate(keep)}
    lrot = np.asarray(m.local_rotations, np.float64).copy()
    offsets = skel.offsets.copy()
    parents = []
    for k in keep:
        p = int(skel.parents[k])
        if p == j:
            lrot[:, k] = rot.mul(lrot[:, j], lrot[:, k])
            offsets[k] = skel.offsets[j] + skel.offsets[k]
            p = int(skel.parents[j])
        parents.append(-1 if p < 0 else index_of[p])
    new = Skeleton(tuple(skel.names[k] for k in keep), np.array(parents), offsets[keep],
                   root=index_of[skel.root])
    return replace(m, skeleton=new, local_rotations=lrot[:, keep])


def add_leaf(m: Motion, parent: str, towards: str, new_name: str) -> Motion:
    """A twist joint: a child of ``parent`` half-way to ``towards``, turning with half of
    ``towards``' local rotation."""
    skel = m.skeleton
    p, c = skel.index(parent), skel.index(towards)
    lrot = np.asarray(m.local_rotations, np.float64)
    half = rot.slerp(rot.identity((m.num_frames,)), lrot[:, c], 0.5)
    new = Skeleton(
        (*skel.names, new_name), np.append(skel.parents, p),
        np.vstack([skel.offsets, skel.offsets[c] / 2]), root=skel.root,
    )
    return replace(m, skeleton=new, local_rotations=np.concatenate([lrot, half[:, None]], 1))


def ground_root(m: Motion, name: str = "root", height_m: float = 0.9) -> Motion:
    """A new top joint on the floor carrying the translation (as UE's ``root``): the old
    root hangs under it at a fixed ``height_m`` and keeps its rotation; the world motion is
    unchanged."""
    skel = m.skeleton
    n = skel.num_joints
    parents = np.concatenate([[-1], np.where(skel.parents < 0, 0, skel.parents + 1)])
    offsets = np.vstack([np.zeros(3), skel.offsets])
    offsets[1 + skel.root] = [0.0, height_m, 0.0]
    lrot = np.concatenate([rot.identity((m.num_frames, 1)),
                           np.asarray(m.local_rotations, np.float64)], axis=1)
    root = np.asarray(m.root_positions, np.float64) - [0.0, height_m, 0.0]
    new = Skeleton((name, *skel.names), parents.astype(np.int32), offsets, root=0)
    assert new.num_joints == n + 1
    return replace(m, skeleton=new, local_rotations=lrot, root_positions=root)


def scaled(m: Motion, k: float) -> Motion:
    """The rig and its motion ``k`` times the size."""
    skel = replace(m.skeleton, offsets=m.skeleton.offsets * k, end_sites=None)
    return replace(m, skeleton=skel, root_positions=np.asarray(m.root_positions) * k)


def a_pose(m: Motion) -> Motion:
    """``m`` on a rig whose rest has the arms 45 degrees down (an A pose)."""
    skel = m.skeleton
    b = rot.identity((skel.num_joints,))
    b[skel.index("lhumerus")] = rot.from_axis_angle(np.array([0.0, 0, 1]), -np.pi / 4)
    b[skel.index("rhumerus")] = rot.from_axis_angle(np.array([0.0, 0, 1]), np.pi / 4)
    return re_rest(m, b)


def zoo(shared_data: Path, name: str) -> tuple[Motion, dict[str, object]]:
    """Rig ``name`` of :data:`RIGS`: its motion and the role -> joint name map to find."""
    base = cmu_source(shared_data)
    expected = expected_roles(None)
    if name == "cmu":
        return base, expected
    if name == "ue_root":
        ue, exp = zoo(shared_data, "ue")
        return ground_root(ue), exp
    if name in CONVENTIONS or name == "blender_def":
        conv = "blender" if name == "blender_def" else name
        names = [_convention_name(conv, n) for n in base.skeleton.names]
        exp = expected_roles(conv)
        if name == "blender_def":
            names = ["DEF-" + n for n in names]
            exp = {k: (["DEF-" + x for x in v] if isinstance(v, list) else
                       None if v is None else "DEF-" + str(v)) for k, v in exp.items()}
        return renamed(base, names), exp
    if name == "apose":
        return a_pose(base), expected
    if name == "extra_spine":
        m = insert_joint(base, "upperback", "spine_mid")
        return m, {**expected, "spine": ["lowerback", "spine_mid", "upperback", "thorax"]}
    if name == "short_spine":
        m = remove_joint(base, "upperback")
        return m, {**expected, "spine": ["lowerback", "thorax"]}
    if name == "twist":
        m = base
        for side in ("l", "r"):
            for parent, child, twist in (("humerus", "radius", "upperarm_twist_01"),
                                         ("radius", "wrist", "lowerarm_twist_01"),
                                         ("femur", "tibia", "thigh_twist_01")):
                m = add_leaf(m, side + parent, side + child, f"{twist}_{side}")
        return m, expected
    if name == "small_cm_zup":
        m = scaled(base, 0.7)
        m.units = SourceUnits(metres_per_unit=0.01, angles="deg", up="Z", format="bvh")
        return m, expected
    if name in ("fps24", "fps60"):
        fps = 24.0 if name == "fps24" else 60.0
        m, _ = resample(base, fps)
        return m, expected
    raise KeyError(f"no rig {name!r}; rigs: {', '.join(RIGS)}")
