"""Frame-rate conversion (dmg.motion.resample): keys exact in the output for both
interpolants and dtypes, down- and upsampling, smoothness, and the errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dmg.evaluation.metrics import acceleration_p99
from dmg.motion.resample import output_key_frames, resample, resample_arrays
from tests import rigzoo


@pytest.mark.parametrize("method", ["cubic", "linear"])
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("fps", [24.0, 30.0, 60.0, 144.0])
def test_keys_exact(shared_data: Path, method: str, dtype: type, fps: float) -> None:
    src = rigzoo.cmu_source(shared_data)
    src.local_rotations = src.local_rotations.astype(dtype)
    src.root_positions = src.root_positions.astype(dtype)
    keys = [0, 57, 120, 181, 240]
    out, out_keys = resample(src, fps, keys, method)
    assert out.fps == fps and out.local_rotations.dtype == dtype
    assert list(out_keys) == [round(k / 120 * fps) for k in keys]
    assert out.num_frames == out_keys[-1] + 1
    for k, o in zip(keys, out_keys, strict=True):
        assert np.array_equal(out.local_rotations[o], src.local_rotations[k])
        assert np.array_equal(out.root_positions[o], src.root_positions[k])
    np.testing.assert_allclose(np.linalg.norm(out.local_rotations, axis=-1), 1.0, atol=1e-5)


def test_downsample_by_an_integer_factor_picks_frames(shared_data: Path) -> None:
    src = rigzoo.cmu_source(shared_data)
    out, _ = resample(src, 30.0)
    assert np.array_equal(out.local_rotations, src.local_rotations[::4])


def test_upsampling_is_smooth(shared_data: Path) -> None:
    """30 -> 120 fps: the cubic keeps the velocity continuous (no more acceleration than the
    120-fps recording's), slerp/lerp has a kink at every 30-fps frame."""
    src = rigzoo.cmu_source(shared_data)
    low, _ = resample(src, 30.0)
    gt = src.global_positions()
    acc = {}
    for method in ("cubic", "linear"):
        up, _ = resample(low, 120.0, None, method)
        assert up.num_frames == src.num_frames
        g = up.global_positions()
        acc[method] = acceleration_p99(g, 120.0)
        assert np.abs(g - gt).max() < (0.03 if method == "cubic" else 0.05)
    ref = acceleration_p99(gt, 120.0)
    assert acc["cubic"] < ref < acc["linear"]


def test_quaternion_sign_flips_do_not_spin(shared_data: Path) -> None:
    src = rigzoo.cmu_source(shared_data)
    q = np.asarray(src.local_rotations[:20], np.float64).copy()
    q[1::2] *= -1.0  # the same rotations, every other frame negated
    a, _ = resample_arrays(q, src.root_positions[:20], np.linspace(0, 19, 77))
    b, _ = resample_arrays(src.local_rotations[:20], src.root_positions[:20],
                           np.linspace(0, 19, 77))
    assert np.abs(np.abs(np.sum(a * b, -1)) - 1).max() < 1e-6


def test_errors(shared_data: Path) -> None:
    src = rigzoo.cmu_source(shared_data)
    for bad in (0.5, 2000.0, float("nan")):
        with pytest.raises(ValueError, match="fps must be in"):
            resample(src, bad)
    with pytest.raises(ValueError, match="closer than one output frame"):
        output_key_frames([0, 1, 2], 120.0, 24.0)
    with pytest.raises(ValueError, match="method"):
        resample_arrays(src.local_rotations, src.root_positions, np.zeros(2), "spline")


def test_keys_file_fps_round_trip() -> None:
    """``options.fps`` of a keys file: read, checked as a number, written back."""
    from dmg.synthesis import RequestError, SynthesisOptions
    from dmg.synthesis.keys import keyframes_from_json, keyframes_to_json

    doc = {"keyframes": [{"time_s": 0.0, "clip": "a", "frame": 0}], "options": {"fps": 60}}
    _, opts = keyframes_from_json(doc)
    assert opts.fps == 60.0
    assert keyframes_to_json([], SynthesisOptions(fps=24.0))["options"]["fps"] == 24.0
    assert "fps" not in keyframes_to_json([], SynthesisOptions())["options"]
    with pytest.raises(RequestError) as e:
        keyframes_from_json({**doc, "options": {"fps": "fast"}})
    assert e.value.field == "options.fps"


def test_compiled_catmull_rom_is_the_numpy_formula() -> None:
    """The compiled Catmull-Rom gives the numpy formulation's samples bit for bit (the
    padded end neighbours included), for 2 to 31 frames and positions at and near the ends."""
    from dmg.motion.resample import _catmull_rom

    rng = np.random.default_rng(0)
    for F in (2, 3, 5, 31):
        x = rng.normal(size=(F, 7, 4))
        pos = np.concatenate([np.linspace(0, F - 1, 4 * (F - 1) + 1), [F - 1 - 1e-9, 0.3, F - 1.5]])
        lo = np.floor(pos).astype(np.int64)
        w = pos - lo
        pad = np.concatenate([2.0 * x[:1] - x[1:2], x, 2.0 * x[-1:] - x[-2:-1]])
        p0, p1 = pad[lo], pad[lo + 1]
        p2, p3 = pad[np.minimum(lo + 2, F)], pad[np.minimum(lo + 3, F + 1)]
        t = w[:, None, None]
        want = 0.5 * (2.0 * p1 + (p2 - p0) * t + (2.0 * p0 - 5.0 * p1 + 4.0 * p2 - p3) * t**2
                      + (3.0 * (p1 - p2) + p3 - p0) * t**3)
        assert np.array_equal(_catmull_rom(x, lo, w), want)
