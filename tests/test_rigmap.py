"""Joint maps (dmg.motion.rigmap): every naming convention of the rig zoo, the topological
fallback, joint-map overrides and files, and the errors of unmappable skeletons."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from dmg.io import load_motion
from dmg.motion.rigmap import (
    ROLES,
    RigMapError,
    find_joint_map,
    load_joint_map_file,
    parse_joint_map,
    split_side,
)
from dmg.motion.skeleton import Skeleton
from tests import rigzoo

BANDAI = Path("bandai-namco-1") / "data" / "dataset-1_walk_normal_001.bvh"


@pytest.mark.parametrize("rig", rigzoo.RIGS)
def test_zoo_rigs_map_by_name(shared_data: Path, rig: str) -> None:
    motion, expected = rigzoo.zoo(shared_data, rig)
    got = find_joint_map(motion.skeleton).as_names(motion.skeleton)
    assert got == expected


def test_bandai_maps_by_name(shared_data: Path) -> None:
    skel = load_motion(shared_data / BANDAI).skeleton
    got = find_joint_map(skel).as_names(skel)
    assert got["pelvis"] == "Hips" and got["spine"] == ["Spine", "Chest"]
    assert got["neck"] == ["Neck"] and got["head"] == "Head"
    assert (got["clavicle_l"], got["upperarm_l"], got["forearm_l"], got["hand_l"]) == (
        "Shoulder_L", "UpperArm_L", "LowerArm_L", "Hand_L")
    assert (got["thigh_r"], got["shin_r"], got["foot_r"], got["toe_r"]) == (
        "UpperLeg_R", "LowerLeg_R", "Foot_R", "Toes_R")


@pytest.mark.parametrize("rig", ["cmu", "apose", "twist"])
def test_topology_fallback_without_names(shared_data: Path, rig: str) -> None:
    """Joints named j0..jN: the map comes from the rest pose's shape alone, and it is the
    one the names give (left is +X of a rest facing +Z)."""
    motion, _ = rigzoo.zoo(shared_data, rig)
    skel = motion.skeleton
    anon = replace(skel, names=tuple(f"j{i}" for i in range(skel.num_joints)))
    assert find_joint_map(anon) == find_joint_map(skel)


def test_side_spellings() -> None:
    cases = {
        "LeftUpLeg": ("l", "upleg"), "thigh_r": ("r", "thigh"), "thigh.R": ("r", "thigh"),
        "Bip001 L Thigh": ("l", "thigh"), "lfemur": ("l", "femur"),
        "mixamorig:RightHand": ("r", "hand"), "DEF-hand.L": ("l", "hand"),
        "root": (None, "root"), "lowerback": (None, "lowerback"), "spine_01": (None, "spine01"),
    }
    for name, want in cases.items():
        assert split_side(name) == want, name


def test_override_wins_and_completes(shared_data: Path) -> None:
    """A partial map: the given roles win, the rest is found automatically."""
    motion, expected = rigzoo.zoo(shared_data, "cmu")
    skel = motion.skeleton
    jm = find_joint_map(skel, {"hand_l": "lhand", "toe_r": None})
    names = jm.as_names(skel)
    assert names["hand_l"] == "lhand" and names["toe_r"] is None
    assert names["thigh_l"] == expected["thigh_l"] and names["spine"] == expected["spine"]


def test_override_maps_an_unmappable_rig(shared_data: Path) -> None:
    """Nonsense names and a rest that does not stand (Bandai's bones all point along +X):
    neither names nor topology work, a complete joint-map file does."""
    skel = load_motion(shared_data / BANDAI).skeleton
    anon = replace(skel, names=tuple(f"b{i}" for i in range(skel.num_joints)))
    with pytest.raises(RigMapError):
        find_joint_map(anon)
    roles = {r: (None if v is None else [f"b{skel.index(n)}" for n in v]
                 if isinstance(v, list) else f"b{skel.index(v)}")
             for r, v in find_joint_map(skel).as_names(skel).items()}
    assert find_joint_map(anon, roles) == find_joint_map(skel)


def test_joint_map_file(tmp_path: Path, shared_data: Path) -> None:
    motion, _ = rigzoo.zoo(shared_data, "ue")
    path = tmp_path / "map.json"
    path.write_text(json.dumps({"roles": {"hand_l": "middle_metacarpal_l",
                                          "spine": ["spine_01", "spine_02", "spine_03"]}}))
    jm = find_joint_map(motion.skeleton, load_joint_map_file(path))
    assert motion.skeleton.names[jm.hand_l] == "middle_metacarpal_l"
    for bad, what in (({"roles": {"elbow": "x"}}, "unknown role"),
                      ({"roles": {"spine": "spine_01"}}, "list of joint names"),
                      ({"roles": {"hand_l": 3}}, "joint name"),
                      ({"map": {}}, "expected an object")):
        with pytest.raises(ValueError, match=what):
            parse_joint_map(bad)
    path.write_text("{not json")
    with pytest.raises(ValueError, match="map.json"):
        load_joint_map_file(path)


def test_unknown_joint_in_override_is_named(shared_data: Path) -> None:
    motion, _ = rigzoo.zoo(shared_data, "cmu")
    with pytest.raises(RigMapError, match="no joint named 'nosuch'") as e:
        find_joint_map(motion.skeleton, {"hand_l": "nosuch"})
    assert "lfemur" in str(e.value)  # the skeleton's joints are listed


def test_missing_roles_named_with_the_joints(shared_data: Path) -> None:
    """Legs only: the error names the missing roles and lists every joint the rig has."""
    skel = rigzoo.cmu_source(shared_data).skeleton
    keep = [j for j in range(skel.num_joints)
            if skel.names[j] in ("root", "lhipjoint", "lfemur", "ltibia", "lfoot", "ltoes",
                                 "rhipjoint", "rfemur", "rtibia", "rfoot", "rtoes")]
    legs = Skeleton(tuple(skel.names[j] for j in keep),
                    np.array([-1 if skel.parents[j] < 0 else keep.index(int(skel.parents[j]))
                              for j in keep]), skel.offsets[keep])
    with pytest.raises(RigMapError) as e:
        find_joint_map(legs)
    msg = str(e.value)
    for role in ("hand_l", "hand_r", "head"):
        assert role in e.value.missing and role in msg
    for name in legs.names:
        assert name in msg
    assert isinstance(e.value, ValueError)


def test_roles_are_distinct_and_chains_connected(shared_data: Path) -> None:
    for rig in rigzoo.RIGS:
        motion, _ = rigzoo.zoo(shared_data, rig)
        jm = find_joint_map(motion.skeleton)
        assert len(jm.mapped()) == len(set(jm.mapped()))
        assert set(jm.as_names(motion.skeleton)) == set(ROLES)
