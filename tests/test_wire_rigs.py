"""Keys on the caller's own rig over gRPC (#15): a real server on loopback (the fixtures of
``tests/test_server.py``: a small Bandai dataset-1 index, real worker processes).

Keys on a UE-named rig, on a CMU ASF rig and on a rig whose names say nothing (mapped by an
explicit joint map) go in; the frames come back on that rig at the asked rate, bit for bit
what the library gives in this process, keys exact. A rig that cannot be mapped is
INVALID_ARGUMENT naming ``pose_skeleton`` and the missing roles. The rigs are built here from
the shared data (renamed copies of the Bandai skeleton, a CMU subject's ASF).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import grpc
import numpy as np
import pytest
from test_server import client, server  # noqa: F401 - fixtures

from dmg import synthesis, wire
from dmg.index import Database
from dmg.io import load_motion, read_bvh
from dmg.io.usd import read_usd
from dmg.motion.skeleton import Motion, Skeleton
from dmg.synthesis.keys import frames_every, keyframes_at
from dmg.v1 import dmg_pb2 as pb
from dmg_clients.client import DmgClient, DmgRpcError, PairEvent, StreamHeader

HELD_OUT = "bandai-namco-1/data/dataset-1_walk_tired_001.bvh"  # not in the small index
CMU = "cmu-asfamc/02/02_01.amc"
UE = {
    "joint_Root": "root", "Hips": "pelvis", "Spine": "spine_01", "Chest": "spine_02",
    "Neck": "neck_01", "Head": "head", "Shoulder_L": "clavicle_l", "UpperArm_L": "upperarm_l",
    "LowerArm_L": "lowerarm_l", "Hand_L": "hand_l", "Shoulder_R": "clavicle_r",
    "UpperArm_R": "upperarm_r", "LowerArm_R": "lowerarm_r", "Hand_R": "hand_r",
    "UpperLeg_L": "thigh_l", "LowerLeg_L": "calf_l", "Foot_L": "foot_l", "Toes_L": "ball_l",
    "UpperLeg_R": "thigh_r", "LowerLeg_R": "calf_r", "Foot_R": "foot_r", "Toes_R": "ball_r",
}
# A budget far over the iterations' cost: the iteration cap ends every search, so the
# server's result equals this process's even when a first call here loads the kernels.
FAST = {"k": 8, "b": 2, "max_iterations": 4, "seed": 5, "budget_ms": 60_000.0}


def _renamed(m: Motion, names: tuple[str, ...]) -> Motion:
    return replace(m, skeleton=replace(m.skeleton, names=names))


@pytest.fixture(scope="module")
def walk(shared_data: Path) -> Motion:
    return read_bvh(shared_data / HELD_OUT).slice(0, 61)


@pytest.fixture(scope="module")
def cmu(shared_data: Path) -> Motion:
    return load_motion(shared_data / CMU).slice(0, 241)  # 2 s at 120 fps


def _keys(m: Motion, every_s: float) -> list[synthesis.Keyframe]:
    return keyframes_at(m, frames_every(m.num_frames, m.fps, every_s))


def _over_the_wire(
    client: DmgClient,  # noqa: F811 - fixture
    keys: list[synthesis.Keyframe],
    options: synthesis.SynthesisOptions,
    skeleton: Skeleton,
    joint_map: dict | None = None,
) -> tuple[StreamHeader, list[PairEvent]]:
    events = list(client.synthesize(keys, options, skeleton=skeleton, joint_map=joint_map))
    header = events[0]
    assert isinstance(header, StreamHeader)
    pairs = [e for e in events if isinstance(e, PairEvent)]
    return header, pairs


def _assert_same_as_local(
    db: Database, pairs: list[PairEvent], keys, options, skeleton, joint_map=None
) -> list[synthesis.Segment]:
    local = list(synthesis.synthesize(db, keys, options, skeleton=skeleton, joint_map=joint_map))
    assert len(local) == len(pairs)
    for seg, p in zip(local, pairs, strict=True):
        assert seg.start_frame == p.start_frame
        np.testing.assert_array_equal(
            np.asarray(seg.motion.local_rotations, np.float32), p.local_rotations
        )
        np.testing.assert_array_equal(
            np.asarray(seg.motion.root_positions, np.float32), p.root_positions
        )
    return local


def _key_error_m(skeleton: Skeleton, pairs: list[PairEvent], keys, fps: float) -> float:
    """Largest joint distance (m) of the streamed key frames from the keys' own poses."""
    lrot = np.concatenate([p.local_rotations for p in pairs]).astype(np.float64)
    root = np.concatenate([p.root_positions for p in pairs]).astype(np.float64)
    got = Motion(skeleton, lrot, root, fps).global_positions()
    worst = 0.0
    for k in keys:
        f = int(round((k.time_s - keys[0].time_s) * fps))
        want = Motion(skeleton, k.pose.local_rotations[None], k.pose.root_position[None],
                      fps).global_positions()[0]
        worst = max(worst, float(np.abs(got[f] - want).max()))
    return worst


def test_ue_rig_at_60_fps(client, db: Database, walk: Motion) -> None:  # noqa: F811
    m = _renamed(walk, tuple(UE[n] for n in walk.skeleton.names))
    keys = _keys(m, 1.0)
    options = synthesis.SynthesisOptions(**FAST, fps=60.0)
    header, pairs = _over_the_wire(client, keys, options, m.skeleton)
    assert header.skeleton.names == m.skeleton.names
    assert header.fps == 60.0
    assert sum(p.num_frames for p in pairs) == 2 * 60 + 1  # keys at 0, 1, 2 s
    _assert_same_as_local(db, pairs, keys, options, m.skeleton)
    assert _key_error_m(m.skeleton, pairs, keys, 60.0) < 1e-3


def test_export_usd_on_the_ue_rig(client, walk: Motion, tmp_path: Path) -> None:  # noqa: F811
    """ExportUsd: the file is on the keys' rig at the asked rate (metres, Y-up: the wire's)."""
    m = _renamed(walk, tuple(UE[n] for n in walk.skeleton.names))
    keys = _keys(m, 1.0)
    data = client.export_usd(keys, synthesis.SynthesisOptions(**FAST, fps=24.0), fmt="usda",
                             skeleton=m.skeleton)
    path = tmp_path / "ue.usda"
    path.write_bytes(data)
    back = read_usd(path)
    assert back.skeleton.names == m.skeleton.names
    assert back.fps == 24.0 and back.num_frames == 2 * 24 + 1
    assert (back.units.metres_per_unit, back.units.up) == (1.0, "Y")


def test_cmu_rig_at_its_120_fps(client, db: Database, cmu: Motion) -> None:  # noqa: F811
    keys = _keys(cmu, 1.0)
    options = synthesis.SynthesisOptions(**FAST, fps=cmu.fps)
    header, pairs = _over_the_wire(client, keys, options, cmu.skeleton)
    assert header.skeleton.names == cmu.skeleton.names and header.skeleton.num_joints == 31
    assert header.fps == 120.0
    assert all(p.local_rotations.shape[1] == 31 for p in pairs)
    assert sum(p.num_frames for p in pairs) == 2 * 120 + 1
    _assert_same_as_local(db, pairs, keys, options, cmu.skeleton)
    assert _key_error_m(cmu.skeleton, pairs, keys, 120.0) < 1e-3


def test_an_explicit_joint_map_over_the_wire(client, db: Database, walk: Motion) -> None:  # noqa: F811
    """Names that say nothing and a rest pose lying flat (Bandai's): neither names nor the
    topology map it, the wire's joint map does."""
    names = tuple(f"j{i}" for i in range(walk.skeleton.num_joints))
    m = _renamed(walk, names)
    keys = _keys(m, 1.0)[:2]
    options = synthesis.SynthesisOptions(**FAST)
    with pytest.raises(DmgRpcError) as e:
        list(client.synthesize(keys, options, skeleton=m.skeleton))
    assert e.value.code == grpc.StatusCode.INVALID_ARGUMENT
    assert e.value.field == "pose_skeleton"
    b = {n: f"j{i}" for i, n in enumerate(walk.skeleton.names)}
    joint_map = {
        "pelvis": b["Hips"], "spine": [b["Spine"], b["Chest"]], "neck": [b["Neck"]],
        "head": b["Head"],
        **{f"{role}_{s}": b[f"{bandai}_{s.upper()}"]
           for s in ("l", "r")
           for role, bandai in (("clavicle", "Shoulder"), ("upperarm", "UpperArm"),
                                ("forearm", "LowerArm"), ("hand", "Hand"),
                                ("thigh", "UpperLeg"), ("shin", "LowerLeg"),
                                ("foot", "Foot"), ("toe", "Toes"))},
    }
    header, pairs = _over_the_wire(client, keys, options, m.skeleton, joint_map)
    assert header.skeleton.names == names
    _assert_same_as_local(db, pairs, keys, options, m.skeleton, joint_map)
    assert _key_error_m(m.skeleton, pairs, keys, db.fps) < 1e-3


def _refused(client: DmgClient, req: pb.SynthesizeRequest) -> DmgRpcError:  # noqa: F811
    with pytest.raises(DmgRpcError) as e:
        list(client.synthesize_request(req))
    assert e.value.code == grpc.StatusCode.INVALID_ARGUMENT, e.value
    return e.value


def _request(keys, skeleton: Skeleton, **opts) -> pb.SynthesizeRequest:
    req = pb.SynthesizeRequest(
        keyframes=[wire.keyframe_to_proto(k) for k in keys],
        options=pb.SynthesisOptions(**opts),
    )
    req.pose_skeleton.CopyFrom(wire.skeleton_to_proto(skeleton))
    return req


def test_an_unmappable_rig_names_pose_skeleton_and_the_missing_roles(client, cmu) -> None:  # noqa: F811
    # The CMU rig without its arms: no upper arms, forearms or hands to map.
    keep = [j for j, n in enumerate(cmu.skeleton.names)
            if not any(w in n for w in ("humerus", "radius", "wrist", "hand", "finger",
                                        "thumb", "clavicle"))]
    sk = cmu.skeleton
    remap = {old: new for new, old in enumerate(keep)}
    armless = Skeleton(
        names=tuple(sk.names[j] for j in keep),
        parents=np.array([remap.get(int(sk.parents[j]), -1) for j in keep]),
        offsets=sk.offsets[keep],
        root=remap[sk.root],
    )
    keys = [replace(k, pose=synthesis.ExplicitPose(k.pose.root_position,
                                                   k.pose.local_rotations[keep]))
            for k in _keys(cmu, 1.0)[:2]]
    err = _refused(client, _request(keys, armless, **FAST))
    assert err.field == "pose_skeleton"
    for role in ("upperarm_l", "hand_l", "hand_r"):
        assert role in err.details, err.details
    assert "lfemur" in err.details  # the joints it does have are listed


def test_bad_joint_maps_and_rates_name_their_field(client, walk: Motion) -> None:  # noqa: F811
    keys = _keys(walk, 1.0)[:2]
    req = _request(keys, walk.skeleton, **FAST)
    req.joint_map["wing_l"].joints.append("Hand_L")
    assert _refused(client, req).field == "joint_map[wing_l]"
    req = _request(keys, walk.skeleton, **FAST)
    req.joint_map["hand_l"].joints.extend(["Hand_L", "LowerArm_L"])
    assert _refused(client, req).field == "joint_map[hand_l]"
    ue = replace(walk.skeleton, names=tuple(UE[n] for n in walk.skeleton.names))
    req = _request(keys, ue, **FAST)
    req.joint_map["hand_l"].joints.append("no_such_joint")
    err = _refused(client, req)
    assert err.field == "joint_map" and "no_such_joint" in err.details
    # The database's own rig: a map is checked there too, not ignored.
    req = _request(keys, walk.skeleton, **FAST)
    req.joint_map["hand_l"].joints.append("no_such_joint")
    err = _refused(client, req)
    assert err.field == "joint_map" and "no_such_joint" in err.details
    req = _request(keys, walk.skeleton, **FAST)
    req.joint_map["hand_l"].joints.append("Hand_R")  # the hands swapped: not its roles
    req.joint_map["hand_r"].joints.append("Hand_L")
    err = _refused(client, req)
    assert err.field == "joint_map" and "hand_l is 'Hand_L' there" in err.details
    req = _request(keys, walk.skeleton, **FAST, fps=5000.0)
    assert _refused(client, req).field == "options.fps"
    req = pb.SynthesizeRequest(keyframes=req.keyframes)
    req.joint_map["hand_l"].joints.append("Hand_L")
    assert _refused(client, req).field == "joint_map"  # no pose_skeleton to map
    huge = pb.Skeleton(joint_names=[f"j{i}" for i in range(wire.MAX_POSE_JOINTS + 1)])
    req = pb.SynthesizeRequest(keyframes=req.keyframes, pose_skeleton=huge)
    err = _refused(client, req)
    assert err.field == "pose_skeleton" and "at most" in err.details


def test_describe_lists_the_rigs(client, db: Database) -> None:  # noqa: F811
    info = client.describe()
    assert [r.name for r in info.rigs] == [r.name for r in db.rigs] == ["bvh-22j"]
    rig = info.rigs[0]
    assert rig.joint_count == 22 and rig.clip_count == db.num_clips
    assert rig.skeleton.names == db.skeleton.names
    assert rig.source.startswith("bvh: ")
    assert {c.rig_index for c in info.clips} == {0}
