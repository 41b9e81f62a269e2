"""De-spiking (dmg.synthesis.refine.remove_snaps) on real mocap with glitches put in by hand:
a one-frame knee flick, a one-frame root jump, a chest jerk. The snaps go, the keys and the
frames away from the glitch stay bit for bit, and the joints the glitch does not move (the
feet under a chest jerk, Bandai's ``joint_Root`` at the origin) are not touched."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dmg.io import load_motion
from dmg.motion import rotations as rot
from dmg.motion import snaps
from dmg.motion.skeleton import Motion
from dmg.synthesis.refine import remove_snaps

WALKS = ("active_001", "angry_002", "happy_001", "proud_001", "sad_001", "tired_001")
HELD = "normal_001"


@pytest.fixture(scope="module")
def walk(shared_data: Path) -> tuple[Motion, np.ndarray]:
    """A held-out walk and the snap thresholds of six other walks."""
    data = shared_data / "bandai-namco-1" / "data"
    refs = [load_motion(data / f"dataset-1_walk_{w}.bvh") for w in WALKS]
    thr = snaps.joint_thresholds((m.global_positions(), m.fps) for m in refs)
    return load_motion(data / f"dataset-1_walk_{HELD}.bvh"), thr


def _arrays(m: Motion, frames: slice) -> tuple[np.ndarray, np.ndarray]:
    return (np.asarray(m.local_rotations[frames], np.float64).copy(),
            np.asarray(m.root_positions[frames], np.float64).copy())


def _gpos(m: Motion, lrot: np.ndarray, root: np.ndarray) -> np.ndarray:
    return rot.fk(lrot, m.skeleton.local_positions(root), m.skeleton.parents)[1]


def test_a_clean_walk_comes_back_unchanged(walk) -> None:  # type: ignore[no-untyped-def]
    m, thr = walk
    lrot, root = _arrays(m, slice(0, 90))
    out_l, out_r = remove_snaps(m.skeleton, lrot, root, thr, [0, 89], m.fps)
    assert out_l is lrot and out_r is root


@pytest.mark.parametrize("what", ["knee", "root", "chest"])
def test_a_one_frame_glitch_is_smoothed_away(walk, what: str) -> None:  # type: ignore[no-untyped-def]
    m, thr = walk
    names = list(m.skeleton.names)
    lrot, root = _arrays(m, slice(0, 90))
    clean = _gpos(m, lrot, root)
    keys = [0, 60, 89]
    t = 40
    if what == "knee":  # bent to straight and back in one frame
        lrot[t, names.index("LowerLeg_R")] = [1.0, 0.0, 0.0, 0.0]
    elif what == "root":  # the hips jump 3 cm for one frame, as at a bad splice
        root[t] += [0.03, 0.0, 0.0]
    else:  # the chest jerks by 12 degrees for one frame
        lrot[t, names.index("Chest")] = rot.mul(
            lrot[t, names.index("Chest")], rot.from_axis_angle(np.array([1.0, 0, 0]), 0.21))
    before = snaps.find_snaps(_gpos(m, lrot, root), m.fps, thr)
    assert before.count >= 1 and set(before.frames.tolist()) <= {t - 1, t, t + 1}
    out_l, out_r = remove_snaps(m.skeleton, lrot, root, thr, keys, m.fps)
    g = _gpos(m, out_l, out_r)
    after = snaps.find_snaps(g, m.fps, thr)
    assert after.count == 0, after
    # Keys bit for bit; frames well away from the glitch untouched.
    assert np.array_equal(out_l[keys], lrot[keys]) and np.array_equal(out_r[keys], root[keys])
    far = np.r_[0:t - 12, t + 13:90]
    assert np.array_equal(out_r[far], root[far])
    assert np.allclose(np.abs(np.sum(out_l[far] * lrot[far], axis=-1)), 1.0, atol=1e-12)
    # Joints above the root joint (Bandai's joint_Root, at the world origin) never turn.
    assert np.allclose(np.abs(np.sum(out_l[:, 0] * lrot[:, 0], axis=-1)), 1.0, atol=1e-12)
    g0 = _gpos(m, lrot, root)
    if what == "chest":  # only the chest's chain moves: the legs and feet stay where they were
        legs = [j for j, n in enumerate(names) if n.split("_")[0] in
                ("UpperLeg", "LowerLeg", "Foot", "Toes")]
        np.testing.assert_allclose(g[:, legs], g0[:, legs], atol=1e-9)
    # It goes back towards the clean motion (a smooth bump remains of a root jump, under the
    # threshold: the pass removes snaps, it does not know the clean motion).
    err = np.linalg.norm(g - clean, axis=-1).max()
    assert err < 0.8 * np.linalg.norm(g0 - clean, axis=-1).max(), err
