"""Stick-figure previews (GIF/PNG) and the ``dmg preview`` / ``dmg convert`` commands, on real
Bandai and CMU clips."""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from dmg.cli import main as dmg_main
from dmg.cli import media as cli_media
from dmg.evaluation.preview import (
    MAX_GIF_FPS,
    guess_foot_joints,
    joint_side,
    render_comparison,
    render_preview,
)
from dmg.io import load_motion, read_bvh
from dmg.io.usd import read_usd
from dmg.motion.skeleton import Motion
from dmg.synthesis.keys import frames_every

GOLD = np.array([0xE8, 0xA3, 0x17])
GREEN = np.array([0x2B, 0xB2, 0x4C])


def _need(path: Path) -> Path:
    # The shared data is there (the shared_data fixture skips otherwise): a missing clip is a
    # broken setup, not a reason to pass.
    assert path.is_file(), f"data not found at {path}"
    return path


@pytest.fixture(scope="module")
def walk_file(shared_data: Path) -> Path:
    return _need(shared_data / "bandai-namco-1" / "data" / "dataset-1_walk_active_001.bvh")


@pytest.fixture(scope="module")
def dance_file(shared_data: Path) -> Path:
    return _need(shared_data / "bandai-namco-1" / "data" / "dataset-1_dance-short_normal_001.bvh")


@pytest.fixture(scope="module")
def cmu_amc(shared_data: Path) -> Path:
    return _need(shared_data / "cmu-asfamc" / "02" / "02_01.amc")


@pytest.fixture(scope="module")
def walk(walk_file: Path) -> Motion:
    return read_bvh(walk_file)


def _gif_frames(path: Path) -> tuple[list[np.ndarray], list[int]]:
    im = Image.open(path)
    frames, durations = [], []
    for i in range(im.n_frames):
        im.seek(i)
        frames.append(np.asarray(im.convert("RGB"), dtype=np.int16))
        durations.append(im.info["duration"])
    return frames, durations


def _count(img: np.ndarray, colour: np.ndarray, tol: int = 12) -> int:
    return int(np.count_nonzero(np.all(np.abs(img - colour) <= tol, axis=-1)))


def test_gif_of_a_real_walk(walk: Motion, tmp_path: Path):
    out = tmp_path / "walk.gif"
    keys = [0, 60, 120]
    n = render_preview(walk, out, keyframes=keys)
    frames, durations = _gif_frames(out)
    # 30 fps subsampled to 15 fps: every other frame, plus the last one.
    assert n == len(frames) == int(np.ceil((walk.num_frames - 1) / 2)) + 1
    assert frames[0].shape == (400, 480, 3)
    # Each GIF frame lasts the motion time it covers (GIF stores 10 ms units).
    assert sum(durations) == pytest.approx(walk.num_frames / walk.fps * 1000, rel=0.05)
    # The figure moves: consecutive and distant frames differ in many pixels.
    diff = [np.count_nonzero(np.any(a != b, axis=-1))
            for a, b in zip(frames[:-1], frames[1:], strict=True)]
    assert min(diff) > 200
    assert np.count_nonzero(np.any(frames[10] != frames[40], axis=-1)) > 2000
    # Keyframes are drawn in gold (frames 0, 60, 120 are GIF frames 0, 30, 60); in between,
    # only the faint ghosts carry a tint of it.
    for k in keys:
        assert _count(frames[k // 2], GOLD) > 300, k
    assert _count(frames[15], GOLD) < 100


def test_contacts_colour_the_feet(walk: Motion, tmp_path: Path):
    clip = walk.slice(0, 20)
    feet = guess_foot_joints(clip.skeleton)
    on = np.ones((clip.num_frames, len(feet)), dtype=bool)
    render_preview(clip, tmp_path / "on.gif", contacts=on)
    render_preview(clip, tmp_path / "off.gif", contacts=~on)
    frames_on, _ = _gif_frames(tmp_path / "on.gif")
    frames_off, _ = _gif_frames(tmp_path / "off.gif")
    # The legend has one green dot; feet in contact add four more.
    assert _count(frames_on[3][:-20], GREEN) > 100
    assert _count(frames_off[3][:-20], GREEN) == 0
    with pytest.raises(ValueError, match="contacts must have shape"):
        render_preview(clip, tmp_path / "bad.gif", contacts=on[:, :2])
    assert not (tmp_path / "bad.gif").exists()


def test_default_contacts_find_the_stance_foot(walk: Motion, tmp_path: Path):
    render_preview(walk, tmp_path / "walk.gif")
    frames, _ = _gif_frames(tmp_path / "walk.gif")
    green = [_count(f[:-20], GREEN) for f in frames]  # without the legend row
    # Walking: some frame shows a planted foot, and contact changes over the clip.
    assert max(green) > 100
    assert min(green) < max(green) / 2


def test_png_strip(walk: Motion, tmp_path: Path):
    out = tmp_path / "walk.png"
    keys = [0, 45, 100]
    n = render_preview(walk, out, keyframes=keys, size=(200, 340))
    assert n == 8
    img = np.asarray(Image.open(out).convert("RGB"), dtype=np.int16)
    assert img.shape == (340, 200 * 8, 3)
    panels = [img[:, i * 200:(i + 1) * 200] for i in range(8)]
    assert all(np.count_nonzero(np.any(p < 200, axis=-1)) > 500 for p in panels)  # a figure
    gold = [_count(p, GOLD) for p in panels]
    assert sum(g > 300 for g in gold) == len(keys)  # keyframe poses are gold
    # Poses differ from panel to panel.
    assert all(np.count_nonzero(np.any(a != b, axis=-1)) > 500
               for a, b in zip(panels[:-1], panels[1:], strict=True))


def test_comparison(walk: Motion, tmp_path: Path):
    """Several motions in one picture: rows of a PNG strip, columns of a GIF, all framed by
    the first motion (a copy moved 30 cm sideways is drawn off-centre, not re-centred)."""
    clip = walk.slice(0, 61)
    moved = replace(clip, root_positions=clip.root_positions + np.array([0.3, 0.0, 0.0]))
    out = tmp_path / "cmp.png"
    n = render_comparison([clip, clip, moved], out, labels=["a", "b", "c"], keyframes=[0, 60],
                          poses=5, title="three rows")
    assert n == 5
    img = np.asarray(Image.open(out).convert("RGB"), dtype=np.int16)
    assert img.shape == (24 + 3 * 340, 5 * 200, 3)
    rows = [img[24 + r * 340 + 30: 24 + (r + 1) * 340 - 2] for r in range(3)]  # below labels
    assert np.array_equal(rows[0], rows[1])  # the same motion draws the same
    assert np.count_nonzero(np.any(rows[0] != rows[2], axis=-1)) > 2000
    assert all(_count(rows[r][:, :200], GOLD) > 300 for r in range(3))  # keys gold in each row

    gif = tmp_path / "cmp.gif"
    assert render_comparison([clip.slice(0, 21), moved.slice(0, 21)], gif,
                             labels=["clip", "moved"], size=(300, 320)) == 11
    frames, _ = _gif_frames(gif)
    assert len(frames) == 11 and frames[0].shape == (320, 600, 3)

    with pytest.raises(ValueError, match="differ in length"):
        render_comparison([clip, walk], tmp_path / "x.png", labels=["a", "b"])
    with pytest.raises(ValueError, match="one label per motion"):
        render_comparison([clip, clip], tmp_path / "x.gif", labels=["a"])
    with pytest.raises(ValueError, match="gif or .png"):
        render_comparison([clip], tmp_path / "x.jpg", labels=["a"])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cmp.gif", "cmp.png"]


def test_long_gif(dance_file: Path, tmp_path: Path):
    # (How long it takes: bench/preview.py.)
    motion = read_bvh(dance_file).slice(0, 200)
    out = tmp_path / "dance.gif"
    n = render_preview(motion, out, keyframes=[0, 100, 199])
    assert n == 101  # 200 frames at 30 fps shown at 15 fps, the odd last key included
    frames, durations = _gif_frames(out)
    assert len(frames) == n
    # Every GIF frame lasts the motion time it covers: 199 frame steps at 30 fps in all.
    assert abs(sum(durations) - 1000.0 * 200 / motion.fps) <= 10 * n


def test_gif_fps_is_capped(walk: Motion, tmp_path: Path):
    clip = walk.slice(0, 61)
    assert render_preview(clip, tmp_path / "a.gif", fps=60) == 31  # capped at 15 fps
    assert render_preview(clip, tmp_path / "b.gif", fps=5) == 11
    assert MAX_GIF_FPS == 15


def test_cmu_preview(cmu_amc: Path, tmp_path: Path):
    motion = load_motion(cmu_amc).slice(0, 240)
    names = motion.skeleton.names
    assert [names[j] for j in guess_foot_joints(motion.skeleton)] == [
        "lfoot", "ltoes", "rfoot", "rtoes"]
    # 120 fps -> 15 fps: every 8th frame.
    assert render_preview(motion, tmp_path / "cmu.gif") == 31
    assert render_preview(motion, tmp_path / "cmu.png", poses=6) == 6


def test_joint_roles_by_name():
    assert [joint_side(n) for n in ("Foot_L", "Toes_R", "Hips", "LeftUpLeg", "RightHand")] == [
        "left", "right", "centre", "left", "right"]
    assert [joint_side(n) for n in ("lfemur", "rtoes", "root", "lowerback", "rhipjoint")] == [
        "left", "right", "centre", "centre", "right"]


def test_bandai_feet(walk: Motion):
    names = walk.skeleton.names
    assert [names[j] for j in guess_foot_joints(walk.skeleton)] == [
        "Foot_L", "Toes_L", "Foot_R", "Toes_R"]


def test_bad_arguments_leave_no_file(walk: Motion, tmp_path: Path):
    with pytest.raises(ValueError, match="gif or .png"):
        render_preview(walk, tmp_path / "x.jpg")
    with pytest.raises(ValueError, match="keyframes"):
        render_preview(walk, tmp_path / "x.gif", keyframes=[walk.num_frames])
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------------------------
# Command line


def _run(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="dmg")
    cli_media.register_cli(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return args.func(args)


def test_keyframes_every(walk_file: Path, tmp_path: Path, capsys):
    # dmg preview --keys-every uses the shared rule (first and last frame included).
    assert frames_every(146, 30.0, 2.0) == [0, 60, 120, 145]
    with pytest.raises(ValueError):
        frames_every(146, 30.0, 0.0)
    never = tmp_path / "never.png"
    assert _run(["preview", str(walk_file), "-o", str(never), "--keys-every", "0"]) == 2
    assert "--keys-every must be a positive number" in capsys.readouterr().err
    assert not never.exists()


def test_cli_preview(walk_file: Path, tmp_path: Path, capsys):
    out = tmp_path / "w.png"
    assert _run(["preview", str(walk_file), "-o", str(out), "--keys-every", "2"]) == 0
    assert Image.open(out).size == (1600, 340)
    assert "4 keyframes" in capsys.readouterr().out
    assert _run(["preview", str(tmp_path / "missing.bvh"), "-o", str(out)]) == 2
    assert "no such file" in capsys.readouterr().err
    assert _run(["preview", str(walk_file), "-o", str(tmp_path / "w.mp4")]) == 2


def test_cli_convert_bvh_usd_bvh(walk: Motion, walk_file: Path, tmp_path: Path, capsys):
    usd = tmp_path / "walk.usdc"
    assert _run(["convert", str(walk_file), str(usd), "--up", "Z", "--units", "cm"]) == 0
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.Open(str(usd))
    assert UsdGeom.GetStageUpAxis(stage) == "Z"
    assert UsdGeom.GetStageMetersPerUnit(stage) == pytest.approx(0.01)
    bvh = tmp_path / "back.bvh"
    assert _run(["convert", str(usd), str(bvh), "--up", "Y", "--units", "cm"]) == 0
    again = read_bvh(bvh)
    assert again.units.metres_per_unit == 0.01
    assert np.abs(again.global_positions() - walk.global_positions()).max() < 1e-4


def test_cli_convert_cmu_to_usd(cmu_amc: Path, tmp_path: Path):
    out = tmp_path / "cmu.usda"
    assert _run(["convert", str(cmu_amc), str(out)]) == 0
    back = read_usd(out)
    want = load_motion(cmu_amc)
    assert back.num_frames == want.num_frames
    assert np.abs(back.global_positions() - want.global_positions()).max() < 1e-4


def test_cli_convert_errors(walk_file: Path, tmp_path: Path, capsys):
    junk = tmp_path / "junk.bvh"
    junk.write_text("HIERARCHY\nROOT Hips\n{\n")
    assert _run(["convert", str(junk), str(tmp_path / "o.usda")]) == 2
    err = capsys.readouterr().err
    assert "junk.bvh" in err and "error" in err
    assert _run(["convert", str(walk_file), str(tmp_path / "o.fbx")]) == 2
    assert _run(["convert", str(tmp_path / "nope.usda"), str(tmp_path / "o.bvh")]) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["junk.bvh"]


def test_main_cli_has_the_media_commands(walk_file: Path, tmp_path: Path):
    out = tmp_path / "w.usda"
    assert dmg_main(["convert", str(walk_file), str(out)]) == 0
    assert out.exists()
