"""One index of two rigs (#15): Bandai Namco dataset-1 BVH clips (22 joints, 30 fps) and CMU
ASF/AMC clips (31 joints, 120 fps). ``dmg index build`` stores the CMU clips retargeted onto
the Bandai skeleton at 30 fps (:mod:`dmg.index.rigs`), ``dmg index info`` lists both rigs,
and keys on either rig synthesize on that rig, at its rate, keys exact.
"""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from dmg import synthesis
from dmg.index import Database, DatabaseError
from dmg.index.store import check_store
from dmg.io import load_motion
from dmg.motion.skeleton import Motion, Skeleton
from dmg.synthesis.keys import frames_every, keyframes_at

BANDAI = [f"bandai-namco-1/data/dataset-1_walk_{s}_001.bvh"
          for s in ("normal", "angry", "happy", "proud")]
CMU = ["cmu-asfamc/02/02_01.amc", "cmu-asfamc/03/03_01.amc", "cmu-asfamc/03/03_02.amc"]
HELD_OUT_BANDAI = "bandai-namco-1/data/dataset-1_walk_tired_001.bvh"
HELD_OUT_CMU = "cmu-asfamc/02/02_02.amc"
FAST = {"k": 8, "b": 2, "max_iterations": 6, "seed": 1, "budget_ms": 60_000.0}


def _dmg(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "dmg.cli", *args], capture_output=True,
                          text=True, timeout=600)


@pytest.fixture(scope="module")
def mixed(shared_data: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("mixed") / "mixed.dmgidx"
    r = _dmg("index", "build", *(str(shared_data / p) for p in BANDAI + CMU), "-o", str(path),
             "--quiet")
    assert r.returncode == 0, r.stderr
    return path


@pytest.fixture(scope="module")
def db(mixed: Path) -> Database:
    return Database.load(mixed)


def test_index_info_reports_both_rigs(mixed: Path, db: Database) -> None:
    r = _dmg("index", "info", str(mixed), "--json")
    assert r.returncode == 0, r.stderr
    rigs = json.loads(r.stdout)["rigs"]
    assert [(g["name"], g["joints"], g["clips"]) for g in rigs] == [
        ("bvh-22j", 22, len(BANDAI)), ("asf-amc-31j", 31, len(CMU))
    ]
    assert rigs[1]["source"].startswith("asf/amc: cmu-asfamc/")
    text = _dmg("index", "info", str(mixed)).stdout
    assert "rig:               asf-amc-31j: 31 joints, 3 clip(s)" in text
    # Stored on the canonical (Bandai) skeleton at its rate; each clip knows its rig.
    assert db.skeleton.num_joints == 22 and db.fps == 30.0
    assert db.clip_rigs.tolist() == [0] * len(BANDAI) + [1] * len(CMU)
    assert db.rigs[1].skeleton.num_joints == 31


def test_cmu_clips_are_stored_retargeted_at_the_database_rate(
    shared_data: Path, db: Database
) -> None:
    src = load_motion(shared_data / CMU[0])
    stored = db.clip_motion(db.clip_index(Path(CMU[0]).stem))
    # 120 -> 30 fps over the same duration (first and last frame kept).
    assert stored.num_frames == round((src.num_frames - 1) / 4) + 1
    # The pelvis travels the same way, scaled by the hip-height ratio (one number for all
    # frames): its path on the Bandai rig is the CMU path times a constant.
    g_src = src.global_positions()[::4][: stored.num_frames]
    g_db = stored.global_positions()
    travel_src = g_src[-1, 0, [0, 2]] - g_src[0, 0, [0, 2]]
    hips = db.roles.hips
    travel_db = g_db[-1, hips, [0, 2]] - g_db[0, hips, [0, 2]]
    ratio = np.linalg.norm(travel_db) / np.linalg.norm(travel_src)
    assert 0.6 < ratio < 1.4, ratio
    cos = travel_db @ travel_src / (np.linalg.norm(travel_db) * np.linalg.norm(travel_src))
    assert cos > 0.99  # same direction on the floor
    # Features are computed on the stored (retargeted) frames: walking has contacts.
    a, b = int(db.clip_starts[db.clip_index("02_01")]), int(db.clip_stops[db.clip_index("02_01")])
    assert db.contacts[a:b].any(axis=0).all()


def _key_error_m(m: Motion, keys: list[synthesis.Keyframe], out: Motion) -> float:
    g = out.global_positions()
    worst = 0.0
    for k in keys:
        f = int(round((k.time_s - keys[0].time_s) * out.fps))
        want = Motion(m.skeleton, k.pose.local_rotations[None], k.pose.root_position[None],
                      m.fps).global_positions()[0]
        worst = max(worst, float(np.abs(g[f] - want).max()))
    return worst


@pytest.mark.parametrize("clip", [HELD_OUT_BANDAI, HELD_OUT_CMU])
def test_synthesizes_on_either_rig(shared_data: Path, db: Database, clip: str) -> None:
    m = load_motion(shared_data / clip)
    m = m.slice(0, int(round(2 * m.fps)) + 1)  # 2 s: keys at 0, 1, 2 s
    keys = keyframes_at(m, frames_every(m.num_frames, m.fps, 1.0))
    options = synthesis.SynthesisOptions(**FAST, fps=m.fps)
    segs = list(synthesis.synthesize(db, keys, options, skeleton=m.skeleton))
    out = synthesis.concatenate(segs)
    assert out.skeleton.names == m.skeleton.names
    assert out.fps == m.fps and out.num_frames == m.num_frames
    assert _key_error_m(m, keys, out) < 1e-3
    # The in-betweens are motion, not a frozen pose: the root moves like a walk does.
    speed = np.linalg.norm(np.diff(out.root_positions[:, [0, 2]], axis=0), axis=-1) * m.fps
    assert 0.3 < float(np.median(speed)) < 3.0


def test_rigs_survive_the_index_file_and_are_checked(db: Database) -> None:
    arrays = {name: getattr(db, name) for name in db._ARRAYS}
    assert check_store(arrays, db.meta) == ""
    bad = {**db.meta, "clip_rigs": [0] * (db.num_clips - 1)}
    assert "clip_rigs" in check_store(arrays, bad)
    bad = {**db.meta, "clip_rigs": [5] * db.num_clips}
    assert "out of range" in check_store(arrays, bad)


def test_a_rig_that_cannot_be_mapped_is_refused(db: Database) -> None:
    """Named with its source and the role it lacks (a folder build skips such files)."""
    src = db.clip_motion(0).slice(0, 30)
    skel = src.skeleton
    # A rig with no legs below the hips (only the upper body) cannot be mapped.
    keep = [j for j, n in enumerate(skel.names) if "Leg" not in n and "Foot" not in n
            and "Toes" not in n]
    remap = {old: new for new, old in enumerate(keep)}
    upper = Skeleton(tuple(f"x{j}" for j in keep),
                     np.array([remap.get(int(skel.parents[j]), -1) for j in keep]),
                     skel.offsets[keep], root=remap[skel.root])
    other = replace(src, skeleton=upper, local_rotations=src.local_rotations[:, keep],
                    name="upper", source="upper-body.bvh")
    with pytest.raises(DatabaseError, match="upper-body.bvh: .*head"):
        Database.from_motions([db.clip_motion(1), other])


@pytest.mark.parametrize("rig", ["biped", "blender_def"])
def test_a_rig_only_the_joint_map_knows_is_built(shared_data: Path, db: Database,
                                                 rig: str) -> None:
    """3ds Max Biped (``Bip001 L Calf``) and Rigify ``DEF-`` names: the older role finder
    of :mod:`dmg.motion.roles` finds no head there; the build takes :mod:`dmg.motion.rigmap`'s
    roles instead of skipping the clip, and stores it retargeted with the other rig."""
    from tests import rigzoo

    m, _ = rigzoo.zoo(shared_data, rig)
    m = m.slice(0, 240)
    out = Database.from_motions([db.clip_motion(0), m])
    assert len(out.clip_names) == 2 and len(out.rigs) == 2
    assert out.skeleton.topology_key() == db.skeleton.topology_key()
    assert np.all(np.isfinite(out.clip_motion(1).global_positions()))
