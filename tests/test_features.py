"""Joint roles, the F_E^15 pose feature and foot contacts, on real clips.

- roles: found by name for Bandai, CMU BVH, Mixamo and CMU ASF skeletons; overrides; a clear
  error for a skeleton nobody can guess.
- features: invariant to any horizontal translation and yaw of the root (hypothesis
  property test on real poses), and scale-normalized (all lengths x1.3: same features).
- contacts: on Bandai-1 walks the feet alternate at a plausible cadence with no flight;
  runs have flight phases.
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dmg.index import leg_length
from dmg.io import load_motion
from dmg.io.bvh import read_bvh
from dmg.motion import features as feat
from dmg.motion import rotations as rot
from dmg.motion.contacts import detect_contacts
from dmg.motion.roles import ROLE_NAMES, JointRoles
from dmg.motion.roles import leg_length as motion_leg_length
from dmg.motion.skeleton import Motion, Skeleton


@pytest.fixture(scope="module")
def bandai1(shared_data: Path) -> Path:
    d = shared_data / "bandai-namco-1" / "data"
    if not d.is_dir():
        pytest.skip(f"{d} not found")
    return d


@functools.cache
def _clip(folder: Path, name: str) -> Motion:
    # float64 so that the invariance checks measure the feature, not float32 FK noise.
    return read_bvh(folder / f"{name}.bvh", dtype=np.float64)


def _flat_skeleton(names: list[str]) -> Skeleton:
    """Every joint a child of joint 0: roles are found by name only."""
    n = len(names)
    parents = np.array([-1] + [0] * (n - 1))
    return Skeleton(names=tuple(names), parents=parents, offsets=np.ones((n, 3)))


# ---- roles -----------------------------------------------------------------------------------

CMU_BVH = [
    "Hips", "LHipJoint", "LeftUpLeg", "LeftLeg", "LeftFoot", "LeftToeBase", "RHipJoint",
    "RightUpLeg", "RightLeg", "RightFoot", "RightToeBase", "LowerBack", "Spine", "Spine1",
    "Neck", "Neck1", "Head", "LeftShoulder", "LeftArm", "LeftForeArm", "LeftHand",
    "LeftFingerBase", "LeftHandIndex1", "LThumb", "RightShoulder", "RightArm", "RightForeArm",
    "RightHand", "RightFingerBase", "RightHandIndex1", "RThumb",
]
MIXAMO = [
    "mixamorig:Hips", "mixamorig:Spine", "mixamorig:Spine1", "mixamorig:Spine2",
    "mixamorig:Neck", "mixamorig:Head", "mixamorig:HeadTop_End", "mixamorig:LeftShoulder",
    "mixamorig:LeftArm", "mixamorig:LeftForeArm", "mixamorig:LeftHand",
    "mixamorig:LeftHandThumb1", "mixamorig:RightShoulder", "mixamorig:RightArm",
    "mixamorig:RightForeArm", "mixamorig:RightHand", "mixamorig:RightHandIndex1",
    "mixamorig:LeftUpLeg", "mixamorig:LeftLeg", "mixamorig:LeftFoot", "mixamorig:LeftToeBase",
    "mixamorig:LeftToe_End", "mixamorig:RightUpLeg", "mixamorig:RightLeg",
    "mixamorig:RightFoot", "mixamorig:RightToeBase", "mixamorig:RightToe_End",
]
CMU_ASF = [
    "root", "lhipjoint", "lfemur", "ltibia", "lfoot", "ltoes", "rhipjoint", "rfemur", "rtibia",
    "rfoot", "rtoes", "lowerback", "upperback", "thorax", "lowerneck", "upperneck", "head",
    "lclavicle", "lhumerus", "lradius", "lwrist", "lhand", "lfingers", "lthumb", "rclavicle",
    "rhumerus", "rradius", "rwrist", "rhand", "rfingers", "rthumb",
]
BANDAI = [
    "joint_Root", "Hips", "Spine", "Chest", "Neck", "Head", "Shoulder_L", "UpperArm_L",
    "LowerArm_L", "Hand_L", "Shoulder_R", "UpperArm_R", "LowerArm_R", "Hand_R", "UpperLeg_L",
    "LowerLeg_L", "Foot_L", "Toes_L", "UpperLeg_R", "LowerLeg_R", "Foot_R", "Toes_R",
]

EXPECTED_ROLES = {
    "cmu-bvh": (CMU_BVH, {
        "hips": "Hips", "head": "Head", "left_hand": "LeftHand", "right_hand": "RightHand",
        "left_upleg": "LeftUpLeg", "left_knee": "LeftLeg", "left_foot": "LeftFoot",
        "left_toe": "LeftToeBase", "right_upleg": "RightUpLeg", "right_knee": "RightLeg",
        "right_foot": "RightFoot", "right_toe": "RightToeBase",
    }),
    "mixamo": (MIXAMO, {
        "hips": "mixamorig:Hips", "head": "mixamorig:Head", "left_hand": "mixamorig:LeftHand",
        "right_hand": "mixamorig:RightHand", "left_upleg": "mixamorig:LeftUpLeg",
        "left_knee": "mixamorig:LeftLeg", "left_foot": "mixamorig:LeftFoot",
        "left_toe": "mixamorig:LeftToeBase", "right_upleg": "mixamorig:RightUpLeg",
        "right_knee": "mixamorig:RightLeg", "right_foot": "mixamorig:RightFoot",
        "right_toe": "mixamorig:RightToeBase",
    }),
    "cmu-asf": (CMU_ASF, {
        "hips": "root", "head": "head", "left_hand": "lhand", "right_hand": "rhand",
        "left_upleg": "lfemur", "left_knee": "ltibia", "left_foot": "lfoot", "left_toe": "ltoes",
        "right_upleg": "rfemur", "right_knee": "rtibia", "right_foot": "rfoot",
        "right_toe": "rtoes",
    }),
    "bandai": (BANDAI, {
        "hips": "Hips", "head": "Head", "left_hand": "Hand_L", "right_hand": "Hand_R",
        "left_upleg": "UpperLeg_L", "left_knee": "LowerLeg_L", "left_foot": "Foot_L",
        "left_toe": "Toes_L", "right_upleg": "UpperLeg_R", "right_knee": "LowerLeg_R",
        "right_foot": "Foot_R", "right_toe": "Toes_R",
    }),
}


@pytest.mark.parametrize("convention", list(EXPECTED_ROLES))
def test_roles_by_name(convention):
    names, want = EXPECTED_ROLES[convention]
    skel = _flat_skeleton(names)
    roles = JointRoles.from_skeleton(skel)
    got = {r: skel.names[i] for r, i in roles.as_dict().items()}
    assert got == want
    assert set(got) == set(ROLE_NAMES)


@pytest.mark.parametrize("convention", list(EXPECTED_ROLES))
def test_roles_survive_reordering(convention):
    # Found by name, not by position: reverse the joint order (all still children of 0).
    names, want = EXPECTED_ROLES[convention]
    skel = _flat_skeleton([names[0]] + names[1:][::-1])
    got = {r: skel.names[i] for r, i in JointRoles.from_skeleton(skel).as_dict().items()}
    assert got == want


def test_roles_on_real_bandai_and_cmu_skeletons(shared_data, bandai1):
    skel = _clip(bandai1, "dataset-1_walk_normal_001").skeleton
    roles = JointRoles.from_skeleton(skel)
    assert skel.names[roles.hips] == "Hips"  # not the static joint_Root above it
    assert [skel.names[j] for j in roles.feature_joints] == [
        "Hand_L", "Hand_R", "Foot_L", "Foot_R", "Head"]
    amc = shared_data / "cmu-asfamc" / "02" / "02_01.amc"
    assert amc.is_file(), f"{amc} missing from the shared data"
    cmu = load_motion(amc).skeleton
    r = JointRoles.from_skeleton(cmu)
    assert [cmu.names[j] for j in r.contact_joints] == ["lfoot", "ltoes", "rfoot", "rtoes"]


def test_roles_override_wins_and_fills_gaps():
    names = ["pelvis_jnt", "spine", "skull", "L_wrist_jnt", "R_wrist_jnt", "L_thigh_jnt",
             "L_shin_jnt", "L_ankle_jnt", "L_ball_jnt", "R_thigh_jnt", "R_shin_jnt",
             "R_ankle_jnt", "R_ball_jnt", "LeftFoot"]
    skel = _flat_skeleton(names)
    with pytest.raises(ValueError, match="head"):
        JointRoles.from_skeleton(skel)
    over = {"hips": "pelvis_jnt", "head": "skull", "left_hand": "L_wrist_jnt",
            "right_hand": "R_wrist_jnt", "left_upleg": "L_thigh_jnt", "left_knee": "L_shin_jnt",
            "left_foot": "L_ankle_jnt", "left_toe": "L_ball_jnt", "right_upleg": "R_thigh_jnt",
            "right_knee": "R_shin_jnt", "right_foot": "R_ankle_jnt", "right_toe": "R_ball_jnt"}
    roles = JointRoles.from_skeleton(skel, overrides=over)
    assert {r: names[i] for r, i in roles.as_dict().items()} == over
    # Only some overrides: the rest is found by name; the override beats the "LeftFoot" match.
    skel2 = _flat_skeleton(CMU_BVH + ["LeftAnkleHelper"])
    r2 = JointRoles.from_skeleton(skel2, overrides={"left_foot": "LeftAnkleHelper"})
    assert skel2.names[r2.left_foot] == "LeftAnkleHelper"
    assert skel2.names[r2.right_foot] == "RightFoot"


def test_roles_unknown_skeleton_clear_error():
    skel = _flat_skeleton([f"bone{i:02d}" for i in range(20)])
    with pytest.raises(ValueError) as ei:
        JointRoles.from_skeleton(skel)
    msg = str(ei.value)
    assert "cannot find" in msg and "bone00" in msg and "overrides=" in msg


def test_roles_bad_overrides():
    skel = _flat_skeleton(CMU_BVH)
    with pytest.raises(ValueError, match="left_elbow"):
        JointRoles.from_skeleton(skel, overrides={"left_elbow": "LeftForeArm"})
    with pytest.raises(KeyError, match="NoSuchJoint"):
        JointRoles.from_skeleton(skel, overrides={"head": "NoSuchJoint"})


# ---- features --------------------------------------------------------------------------------

FEATURE_CLIPS = ["dataset-1_walk_normal_001", "dataset-1_dance-short_normal_001",
                 "dataset-1_kick_normal_001", "dataset-1_walk-left_sad_001"]


def _features_of(m: Motion, lrot: np.ndarray, rpos: np.ndarray, offsets=None) -> np.ndarray:
    skel = m.skeleton if offsets is None else m.skeleton.with_offsets(offsets)
    _, g = rot.fk(lrot, skel.local_positions(rpos), skel.parents)
    roles = JointRoles.from_skeleton(skel)
    return feat.features(g, roles, leg_length(skel.offsets, roles))


def test_features_shape_and_meaning(bandai1):
    m = _clip(bandai1, "dataset-1_walk_normal_001")
    roles = JointRoles.from_skeleton(m.skeleton)
    leg = leg_length(m.skeleton.offsets, roles)
    g = m.global_positions()
    f = feat.features(g, roles, leg)
    assert f.shape == (m.num_frames, feat.FEATURE_DIM) and f.dtype == np.float32
    # Height is kept: the last three entries are the head, its y in leg lengths.
    np.testing.assert_allclose(f[:, 13], g[:, roles.head, 1] / leg, atol=1e-5)
    # The heading frame is centred on the hips: the head is close above them horizontally.
    assert np.abs(f[:, [12, 14]]).max() < 0.5
    # The character faces +Z in its own frame while walking: feet swing along z, not x.
    feet_z = f[:, [8, 11]]
    feet_x = f[:, [6, 9]]
    assert np.ptp(feet_z) > 2 * np.ptp(feet_x - feet_x.mean(axis=0))
    # And it changes with the pose (a feature that cannot fail is no feature).
    assert np.linalg.norm(f[0] - f[15]) > 0.1
    with pytest.raises(ValueError, match=r"\(22, 2\)"):
        feat.features(np.zeros((22, 2)), roles, leg)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_features_of_clips_are_each_clips_own(bandai1, dtype):
    # A build computes a chunk's features in one pass: every clip must get the bits that
    # features() gives it alone, with its own leg length (here scaled skeletons of one rig,
    # as a dataset's actors are), clips of 1 frame included.
    clips = [read_bvh(bandai1 / f"{n}.bvh", dtype=dtype) for n in FEATURE_CLIPS]
    roles = JointRoles.from_skeleton(clips[0].skeleton)
    gs, legs = [], []
    for k, m in enumerate(clips):
        scale = (0.8, 1.0, 1.17, 0.93)[k]
        g = m.global_positions()[: (1, None, 40, None)[k]] * scale
        gs.append(g.astype(dtype))
        legs.append(leg_length(m.skeleton.offsets * scale, roles))
    got = feat.features_of_clips(np.concatenate(gs), roles, legs, [len(g) for g in gs])
    assert got.dtype == np.float32 and got.shape == (sum(map(len, gs)), feat.FEATURE_DIM)
    at = 0
    for g, leg in zip(gs, legs, strict=True):
        want = feat.features(g, roles, leg)
        assert np.array_equal(got[at : at + len(g)].view(np.int32), want.view(np.int32))
        at += len(g)
    # And the leg lengths matter: one leg for all gives other features for the others.
    same = feat.features_of_clips(np.concatenate(gs), roles, [legs[1]] * 4, [len(g) for g in gs])
    assert not np.array_equal(same[:1], got[:1])
    with pytest.raises(ValueError, match="4 clips of .* and 3 leg lengths"):
        feat.features_of_clips(np.concatenate(gs), roles, legs[:3], [len(g) for g in gs])
    with pytest.raises(ValueError, match=r"\(22, 2\)"):
        feat.features_of_clips(np.zeros((22, 2)), roles, [1.0], [22])


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    clip=st.sampled_from(FEATURE_CLIPS),
    frame=st.integers(min_value=0, max_value=10_000),
    yaw=st.floats(min_value=-np.pi, max_value=np.pi),
    dx=st.floats(min_value=-50.0, max_value=50.0),
    dz=st.floats(min_value=-50.0, max_value=50.0),
)
def test_features_invariant_to_root_yaw_and_horizontal_translation(
    bandai1, clip, frame, yaw, dx, dz
):
    m = _clip(bandai1, clip)
    f0 = frame % m.num_frames
    lrot = np.array(m.local_rotations[f0 : f0 + 5])
    rpos = np.array(m.root_positions[f0 : f0 + 5])
    root = m.skeleton.root
    # The joints above the motion root are static and neutral in these files, so turning and
    # moving the root's local transform turns and moves the whole character in the world.
    for a in range(root):
        np.testing.assert_allclose(m.local_rotations[:, a], rot.identity((m.num_frames,)))
        np.testing.assert_allclose(m.skeleton.offsets[a], 0.0)
    q = rot.from_yaw(np.array(yaw))
    lrot2 = lrot.copy()
    lrot2[:, root] = rot.mul(q, lrot[:, root])
    rpos2 = rot.rotate(q, rpos) + np.array([dx, 0.0, dz])
    a = _features_of(m, lrot, rpos)
    b = _features_of(m, lrot2, rpos2)
    np.testing.assert_allclose(b, a, atol=1e-5)


@pytest.mark.parametrize("clip", FEATURE_CLIPS)
def test_features_vertical_move_is_not_invariant(bandai1, clip):
    # Height is kept on purpose (every clip shares the floor): lifting the root changes it.
    m = _clip(bandai1, clip)
    lrot, rpos = m.local_rotations[:10], m.root_positions[:10]
    a = _features_of(m, lrot, rpos)
    b = _features_of(m, lrot, rpos + np.array([0.0, 0.2, 0.0]))
    assert np.abs(b - a).max() > 0.1


@pytest.mark.parametrize("clip", FEATURE_CLIPS)
@pytest.mark.parametrize("scale", [1.3, 0.7])
def test_features_scale_normalized(bandai1, clip, scale):
    m = _clip(bandai1, clip)
    lrot, rpos = m.local_rotations, m.root_positions
    a = _features_of(m, lrot, rpos)
    b = _features_of(m, lrot, rpos * scale, offsets=m.skeleton.offsets * scale)
    np.testing.assert_allclose(b, a, atol=1e-5)


# ---- contacts --------------------------------------------------------------------------------


def _foot_contacts(m: Motion) -> tuple[np.ndarray, np.ndarray]:
    """(left, right) foot on the ground per frame: ankle or toe in contact."""
    roles = JointRoles.from_skeleton(m.skeleton)
    leg = leg_length(m.skeleton.offsets, roles)
    c = detect_contacts(m.global_positions(), m.fps, roles.contact_joints, leg_length_m=leg)
    assert c.shape == (m.num_frames, 4) and c.dtype == bool
    return c[:, 0] | c[:, 1], c[:, 2] | c[:, 3]


def _onsets(x: np.ndarray) -> np.ndarray:
    return np.flatnonzero(x[1:] & ~x[:-1]) + 1


def _longest_run(x: np.ndarray) -> int:
    best = n = 0
    for v in x:
        n = n + 1 if v else 0
        best = max(best, n)
    return best


def _bandai_clips(folder: Path, content: str) -> list[str]:
    return sorted(p.stem for p in folder.glob(f"dataset-1_{content}_*.bvh"))


def test_contacts_walks_alternate_at_a_walking_cadence(bandai1):
    walks = _bandai_clips(bandai1, "walk")
    assert len(walks) == 30
    cadences = []
    for name in walks:
        m = _clip(bandai1, name)
        left, right = _foot_contacts(m)
        events = sorted([(t, "L") for t in _onsets(left)] + [(t, "R") for t in _onsets(right)])
        seq = "".join(s for _, s in events)
        assert len(seq) >= 2, name
        # Foot strikes alternate: never the same foot twice in a row.
        assert "LL" not in seq and "RR" not in seq, f"{name}: {seq}"
        times = np.array([t for t, _ in events]) / m.fps
        cadence = 1.0 / np.median(np.diff(times))  # steps per second
        cadences.append(cadence)
        # Never both feet off the ground for more than a few frames while walking.
        assert _longest_run(~left & ~right) <= 3, name
        # Step length from the hips' ground speed: a plausible human step.
        hips = m.global_positions()[:, JointRoles.from_skeleton(m.skeleton).hips]
        speed = np.linalg.norm(hips[-1, [0, 2]] - hips[0, [0, 2]]) / m.duration_s
        assert 0.2 < speed / cadence < 1.0, f"{name}: step {speed / cadence:.2f} m"
        # Every clip within the slowest and fastest human walking cadences.
        assert 1.0 <= cadence <= 2.8, f"{name}: {cadence:.2f} steps/s"
    # The usual walking range, 1.2-2.8 steps/s, holds for (nearly) every clip: the slow
    # "sad" and "proud" walks go down to about 1.1 steps/s with long double support.
    inside = np.mean([(1.2 <= c <= 2.8) for c in cadences])
    assert inside >= 0.9, sorted(np.round(cadences, 2))
    assert 1.5 <= np.median(cadences) <= 2.2


def test_contacts_runs_have_flight_phases(bandai1):
    runs = _bandai_clips(bandai1, "run")
    assert len(runs) == 15
    for name in runs:
        m = _clip(bandai1, name)
        left, right = _foot_contacts(m)
        flight = ~left & ~right
        assert _longest_run(flight) >= 2, name
        assert flight.mean() >= 0.05, f"{name}: {flight.mean():.2f} of frames in flight"
        seq = "".join(
            s for _, s in sorted([(t, "L") for t in _onsets(left)] +
                                 [(t, "R") for t in _onsets(right)]))
        assert "LL" not in seq and "RR" not in seq, f"{name}: {seq}"


def test_contacts_standing_clip_keeps_both_feet_down(bandai1):
    m = _clip(bandai1, "dataset-1_bow_normal_001")
    left, right = _foot_contacts(m)
    assert left.mean() > 0.95 and right.mean() > 0.95


def test_contacts_bad_shape():
    with pytest.raises(ValueError, match=r"\(10, 3\)"):
        detect_contacts(np.zeros((10, 3)), 30.0, (0, 1))


# ---- leg length ------------------------------------------------------------------------------


def test_leg_length_by_hand_and_the_index_export():
    # Hips, then per side upper leg (hip joint, offset from the hips), knee and ankle: the leg
    # length is the mean over both legs of |knee offset| + |ankle offset|; the hip joint's own
    # offset (hip width) and the toes are not part of it.
    names = ("Hips", "Head", "LeftHand", "RightHand",
             "LeftUpLeg", "LeftLeg", "LeftFoot", "LeftToeBase",
             "RightUpLeg", "RightLeg", "RightFoot", "RightToeBase")
    parents = np.array([-1, 0, 0, 0, 0, 4, 5, 6, 0, 8, 9, 10])
    offsets = np.zeros((12, 3))
    offsets[4] = [0.1, 0.0, 0.0]       # left hip, 10 cm to the side: not counted
    offsets[5] = [0.0, -0.3, 0.4]      # left thigh: 0.5 m (3-4-5)
    offsets[6] = [0.0, -0.4, 0.0]      # left shin: 0.4 m
    offsets[7] = [0.0, 0.0, 0.15]      # left toe: not counted
    offsets[8] = [-0.1, 0.0, 0.0]
    offsets[9] = [0.0, -0.6, 0.0]      # right thigh: 0.6 m
    offsets[10] = [0.0, -0.3, -0.4]    # right shin: 0.5 m
    offsets[11] = [0.0, 0.0, 0.15]
    skel = Skeleton(names=names, parents=parents, offsets=offsets)
    roles = JointRoles.from_skeleton(skel)
    want = 0.5 * ((0.5 + 0.4) + (0.6 + 0.5))  # = 1.0 m
    assert leg_length(skel.offsets, roles) == pytest.approx(want, abs=1e-12)
    assert motion_leg_length(skel.offsets, roles) == leg_length(skel.offsets, roles)
    assert not hasattr(Skeleton, "leg_length")  # one definition, in dmg.motion.roles
