"""Quaternion helpers against scipy.spatial.transform.Rotation.

scipy stores quaternions scalar-last (x, y, z, w); dmg is w-first. Every check runs over
several batch shapes and both float dtypes (parametrized in the style of viser's transform
tests), and checks that the dtype of the input is kept.
"""

from __future__ import annotations

import itertools
import warnings

import numpy as np
import pytest
from scipy.spatial.transform import Rotation as R

from dmg.motion import rotations as rot

SHAPES = [(), (5,), (3, 4)]
DTYPES = [np.float32, np.float64]
ORDERS = ["".join(p) for p in itertools.permutations("xyz")]  # all six Tait-Bryan orders
# float32 loses ~7 digits; products of a few rotations stay well inside 1e-5.
TOL = {np.float32: 2e-5, np.float64: 1e-10}

parametrize_batch = pytest.mark.parametrize(
    ("shape", "dtype"),
    list(itertools.product(SHAPES, DTYPES)),
    ids=lambda v: "x".join(map(str, v)) or "scalar" if isinstance(v, tuple) else v.__name__,
)


def _to_scipy(q: np.ndarray) -> R:
    """dmg w-first -> scipy (scalar-last), flattened over the batch."""
    q = np.asarray(q, dtype=np.float64).reshape(-1, 4)
    return R.from_quat(q[:, [1, 2, 3, 0]])


def _from_scipy(r: R, shape: tuple[int, ...]) -> np.ndarray:
    return r.as_quat()[:, [3, 0, 1, 2]].reshape((*shape, 4))


def _random_quats(rng: np.random.Generator, shape: tuple[int, ...], dtype: type) -> np.ndarray:
    q = rng.normal(size=(*shape, 4))
    return (q / np.linalg.norm(q, axis=-1, keepdims=True)).astype(dtype)


def _same_rotation(a: np.ndarray, b: np.ndarray, tol: float) -> None:
    """q and -q are one rotation: compare up to sign, per quaternion."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    assert a.shape == b.shape
    dot = np.abs(np.sum(a * b, axis=-1))
    np.testing.assert_allclose(dot, 1.0, atol=tol)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)


# ---- products and rotating vectors -----------------------------------------------------------


@parametrize_batch
def test_mul_matches_scipy(rng, shape, dtype):
    a = _random_quats(rng, shape, dtype)
    b = _random_quats(rng, shape, dtype)
    got = rot.mul(a, b)
    assert got.shape == (*shape, 4)
    # scipy composes like matrices: (ra * rb) applies rb first, as dmg's mul does.
    want = _from_scipy(_to_scipy(a) * _to_scipy(b), shape)
    _same_rotation(got, want, TOL[dtype])


@parametrize_batch
def test_rotate_matches_scipy(rng, shape, dtype):
    q = _random_quats(rng, shape, dtype)
    v = rng.normal(size=(*shape, 3)).astype(dtype)
    got = rot.rotate(q, v)
    assert got.shape == (*shape, 3)
    want = _to_scipy(q).apply(v.reshape(-1, 3).astype(np.float64)).reshape((*shape, 3))
    np.testing.assert_allclose(got, want, atol=5 * TOL[dtype])
    # inv_rotate undoes rotate.
    np.testing.assert_allclose(rot.inv_rotate(q, got), v, atol=5 * TOL[dtype])


@parametrize_batch
def test_conj_is_inverse(rng, shape, dtype):
    q = _random_quats(rng, shape, dtype)
    got = rot.mul(q, rot.conj(q))
    _same_rotation(got, rot.identity(shape), TOL[dtype])
    _same_rotation(rot.conj(q), _from_scipy(_to_scipy(q).inv(), shape), TOL[dtype])


# ---- Euler angles ----------------------------------------------------------------------------


@parametrize_batch
@pytest.mark.parametrize("order", ORDERS)
def test_from_euler_matches_scipy_intrinsic(rng, shape, dtype, order):
    # Intrinsic "zxy" is Rz @ Rx @ Ry: scipy's upper-case order.
    angles = rng.uniform(-np.pi, np.pi, size=(*shape, 3)).astype(dtype)
    got = rot.from_euler(angles, order)
    assert got.shape == (*shape, 4)
    want = _from_scipy(R.from_euler(order.upper(), angles.reshape(-1, 3)), shape)
    _same_rotation(got, want, TOL[dtype])
    # Upper case is accepted and means the same.
    np.testing.assert_array_equal(rot.from_euler(angles, order.upper()), got)


@parametrize_batch
@pytest.mark.parametrize("order", ORDERS)
def test_to_euler_matches_scipy_and_round_trips(rng, shape, dtype, order):
    q = _random_quats(rng, shape, dtype)
    got = rot.to_euler(q, order)
    assert got.shape == (*shape, 3)
    # Random rotations are far from gimbal lock, where the decomposition is unique with the
    # middle angle in [-pi/2, pi/2] (scipy's convention too): the angles must agree.
    want = _to_scipy(q).as_euler(order.upper()).reshape((*shape, 3))
    diff = np.angle(np.exp(1j * (got.astype(np.float64) - want)))  # wrap to (-pi, pi]
    np.testing.assert_allclose(diff, 0.0, atol=50 * TOL[dtype])
    _same_rotation(rot.from_euler(got, order), q, TOL[dtype])


@parametrize_batch
@pytest.mark.parametrize("order", ORDERS)
def test_from_euler_extrinsic_matches_scipy_fixed_axes(rng, shape, dtype, order):
    # Extrinsic "xyz" (Acclaim's fixed axes) is Rz @ Ry @ Rx: scipy's lower-case order, and
    # the intrinsic sequence reversed.
    angles = rng.uniform(-np.pi, np.pi, size=(*shape, 3)).astype(dtype)
    got = rot.from_euler(angles, order, extrinsic=True)
    assert got.shape == (*shape, 4) and got.dtype == dtype
    want = _from_scipy(R.from_euler(order, angles.reshape(-1, 3)), shape)
    _same_rotation(got, want, TOL[dtype])
    _same_rotation(got, rot.from_euler(angles[..., ::-1], order[::-1]), TOL[dtype])


@pytest.mark.parametrize("order", ORDERS)
def test_euler_degrees(rng, order):
    deg = rng.uniform(-180.0, 180.0, size=(6, 3))
    q = rot.from_euler(deg, order, degrees=True)
    _same_rotation(q, rot.from_euler(np.radians(deg), order), 1e-12)
    np.testing.assert_allclose(rot.to_euler(q, order, degrees=True), np.degrees(
        rot.to_euler(q, order)), atol=1e-9)


@pytest.mark.parametrize("order", ORDERS)
@pytest.mark.parametrize("middle", [np.pi / 2, -np.pi / 2])
def test_to_euler_gimbal_lock_still_reproduces_rotation(order, middle):
    angles = np.array([[0.3, middle, -0.7], [1.1, middle, 0.2]])
    q = rot.from_euler(angles, order)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the lock is expected here: no warning per call
        back = rot.to_euler(q, order)
    assert np.all(np.isfinite(back))
    _same_rotation(rot.from_euler(back, order), q, 1e-7)


@pytest.mark.parametrize("order", ORDERS)
def test_to_euler_slightly_non_unit_near_gimbal_lock(order):
    # A middle angle of 89.87 degrees, as on real Bandai spines; scaled by 1 + 3e-8.
    q = rot.from_euler(np.radians([-159.726, 89.871, 161.654]), order) * (1 + 3e-8)
    back = rot.from_euler(rot.to_euler(q, order), order)
    err = 2 * np.linalg.norm(rot.log(rot.mul(rot.conj(rot.normalize(q)), back)))
    assert err < 1e-9


@pytest.mark.parametrize("order", ORDERS)
@pytest.mark.parametrize("sign", [1, -1])
def test_to_euler_just_outside_gimbal_lock(order, sign):
    angles = np.array([1.6, sign * (np.pi / 2 - 3e-5), 0.4])
    q = rot.from_euler(angles, order)
    back = rot.from_euler(rot.to_euler(q, order), order)
    err = 2 * np.linalg.norm(rot.log(rot.mul(rot.conj(q), back)))
    assert err < 1e-9


# ---- matrices ----------------------------------------------------------------------------------


@parametrize_batch
def test_to_matrix_matches_scipy(rng, shape, dtype):
    q = _random_quats(rng, shape, dtype)
    m = rot.to_matrix(q)
    assert m.shape == (*shape, 3, 3)
    want = _to_scipy(q).as_matrix().reshape((*shape, 3, 3))
    np.testing.assert_allclose(m, want, atol=5 * TOL[dtype])


@parametrize_batch
def test_from_matrix_matches_scipy(rng, shape, dtype):
    want_r = R.random(max(1, int(np.prod(shape))), random_state=7)
    m = want_r.as_matrix().reshape((*shape, 3, 3)).astype(dtype)
    q = rot.from_matrix(m)
    assert q.shape == (*shape, 4)
    _same_rotation(q, _from_scipy(want_r, shape), TOL[dtype])
    # abs_w: the real part is non-negative.
    assert np.all(q[..., 0] >= 0)


@pytest.mark.parametrize("angle", [0.0, np.pi / 2, np.pi - 1e-9, np.pi])
@pytest.mark.parametrize("axis", [(1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 1, 1)])
def test_from_matrix_near_half_turn(axis, angle):
    # Shepperd's branch choice matters near 180 degrees, where the trace is -1.
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    want = rot.from_axis_angle(axis, np.array(angle))
    _same_rotation(rot.from_matrix(rot.to_matrix(want)), want, 1e-9)


# ---- interpolation and unrolling -------------------------------------------------------------


@parametrize_batch
def test_slerp_endpoints_and_midpoint(rng, shape, dtype):
    a = _random_quats(rng, shape, dtype)
    b = _random_quats(rng, shape, dtype)
    for t, want in ((np.zeros(shape, dtype), a), (np.ones(shape, dtype), b)):
        got = rot.slerp(a, b, t)
        assert got.shape == (*shape, 4)
        _same_rotation(got, want, TOL[dtype])
    # Midpoint: half of the relative rotation, taken along the shorter arc.
    mid = rot.slerp(a, b, np.full(shape, 0.5, dtype=dtype))
    ra, rb = _to_scipy(a), _to_scipy(b)
    rel = (ra.inv() * rb).as_rotvec()
    want = _from_scipy(ra * R.from_rotvec(0.5 * rel), shape)
    _same_rotation(mid, want, TOL[dtype])
    # Equal angle to both ends.
    ang_a = (_to_scipy(mid).inv() * ra).magnitude()
    ang_b = (_to_scipy(mid).inv() * rb).magnitude()
    np.testing.assert_allclose(ang_a, ang_b, atol=1e-3 if dtype == np.float32 else 1e-8)


def test_slerp_takes_short_arc_and_handles_equal_inputs():
    a = rot.from_axis_angle(np.array([0.0, 1.0, 0.0]), np.array(0.2))
    b = -rot.from_axis_angle(np.array([0.0, 1.0, 0.0]), np.array(0.4))  # same rotation as +
    mid = rot.slerp(a, b, 0.5)
    _same_rotation(mid, rot.from_axis_angle(np.array([0.0, 1.0, 0.0]), np.array(0.3)), 1e-12)
    same = rot.slerp(a, a, np.array(0.37))
    assert np.all(np.isfinite(same))
    _same_rotation(same, a, 1e-12)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("tail", [(), (4,), (2, 3)])
def test_unroll_makes_tracks_continuous(rng, dtype, tail):
    # A smooth track with random sign flips: unroll must undo exactly the flips.
    n = 50
    t = np.linspace(0, 3, n).reshape((n,) + (1,) * len(tail))
    axis = np.broadcast_to(np.array([0.0, 0.6, 0.8]), (n, *tail, 3))
    smooth = rot.from_axis_angle(axis, np.broadcast_to(t, (n, *tail))).astype(dtype)
    signs = np.where(rng.random((n, *tail, 1)) < 0.5, -1.0, 1.0).astype(dtype)
    signs[0] = 1.0
    flipped = smooth * signs
    out = rot.unroll(flipped)
    assert out.dtype == dtype
    assert out.shape == flipped.shape
    np.testing.assert_allclose(out, smooth, atol=TOL[dtype])
    assert np.all(np.sum(out[1:] * out[:-1], axis=-1) > 0)
    # Along another axis: time on axis 1.
    out1 = rot.unroll(np.moveaxis(flipped, 0, 1) if tail else flipped[None], axis=1)
    want1 = np.moveaxis(smooth, 0, 1) if tail else smooth[None]
    np.testing.assert_allclose(out1, want1, atol=TOL[dtype])
    # The input is not modified.
    np.testing.assert_array_equal(flipped, smooth * signs)


# ---- FK on a hand-computed chain ---------------------------------------------------------------


def test_fk_three_joint_chain_hand_computed():
    # root at (0, 1, 0) turned 90 degrees about Z; child 1 m along +X; grandchild 1 m along +X.
    # Rz(90) maps +X to +Y, so the chain stands straight up: y = 1, 2, 3.
    parents = np.array([-1, 0, 1])
    lpos = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    lrot = rot.identity((3,))
    lrot[0] = rot.from_axis_angle(np.array([0.0, 0.0, 1.0]), np.array(np.pi / 2))
    grot, gpos = rot.fk(lrot, lpos, parents)
    np.testing.assert_allclose(gpos, [[0, 1, 0], [0, 2, 0], [0, 3, 0]], atol=1e-12)
    _same_rotation(grot, np.repeat(lrot[:1], 3, axis=0), 1e-12)
    np.testing.assert_allclose(rot.ik_local(grot, parents), lrot, atol=1e-12)


def test_fk_same_for_small_and_large_batches_and_forests():
    # fk steps a depth at a time for small batches and a joint at a time for large ones:
    # both must give the same answer, on a branching forest (two roots) in any joint order
    # that keeps parents first.
    rng = np.random.default_rng(3)
    parents = np.array([-1, 0, 1, 1, 0, -1, 5, 3, 6, 2])
    frames = 5000
    lrot = _random_quats(rng, (frames, parents.size), np.float64)
    lpos = rng.normal(size=(frames, parents.size, 3))
    g_rot, g_pos = rot.fk(lrot, lpos, parents)  # 5,000 frames: one joint per step
    for chunk in np.array_split(np.arange(frames), 20):  # 250 frames: grouped by depth
        c_rot, c_pos = rot.fk(lrot[chunk], lpos[chunk], parents)
        np.testing.assert_allclose(c_pos, g_pos[chunk], atol=1e-12)
        _same_rotation(c_rot, g_rot[chunk], 1e-12)
    with pytest.raises(ValueError, match="joint 1 has parent 2"):
        rot.fk(lrot[:2, :3], lpos[:2, :3], np.array([-1, 2, 0]))


# ---- dtype ---------------------------------------------------------------------------------


def _dtype_calls(shape: tuple[int, ...], dtype: type) -> dict:
    rng = np.random.default_rng(0)
    q = _random_quats(rng, shape, dtype)
    v = rng.normal(size=(*shape, 3)).astype(dtype)
    t = np.full(shape, 0.5, dtype=dtype)
    m = rot.to_matrix(q.astype(np.float64)).astype(dtype)
    unit = (v / np.linalg.norm(v, axis=-1, keepdims=True)).astype(dtype)
    return {
        "mul": lambda: rot.mul(q, q),
        "conj": lambda: rot.conj(q),
        "rotate": lambda: rot.rotate(q, v),
        "inv_rotate": lambda: rot.inv_rotate(q, v),
        "normalize": lambda: rot.normalize(q),
        "from_axis_angle": lambda: rot.from_axis_angle(unit, t),
        "from_euler": lambda: rot.from_euler(v, "zxy"),
        "to_euler": lambda: rot.to_euler(q, "zxy"),
        "to_matrix": lambda: rot.to_matrix(q),
        "from_matrix": lambda: rot.from_matrix(m),
        "slerp": lambda: rot.slerp(q, q[::-1] if shape else q, t),
        "slerp_float_t": lambda: rot.slerp(q, q, 0.5),
        "unroll": lambda: rot.unroll(np.stack([q, -q])),
        "yaw": lambda: rot.yaw(q),
        "from_yaw": lambda: rot.from_yaw(t),
        "log": lambda: rot.log(q),
        "exp": lambda: rot.exp(v),
    }


def _dtype_cases():
    for fn in _dtype_calls((), np.float64):
        for shape, dtype in itertools.product(SHAPES, DTYPES):
            sid = "x".join(map(str, shape)) or "scalar"
            yield pytest.param(fn, shape, dtype, id=f"{fn}-{sid}-{dtype.__name__}")


@pytest.mark.parametrize(("fn", "shape", "dtype"), list(_dtype_cases()))
def test_dtype_is_kept(fn, shape, dtype):
    out = _dtype_calls(shape, dtype)[fn]()
    assert out.dtype == dtype, f"{fn}{shape}: {dtype.__name__} in, {out.dtype} out"


# ---- validation ------------------------------------------------------------------------------

BAD_QUAT = np.zeros((5, 3))  # a quaternion array with three components


def test_from_euler_bad_shape_shows_shape():
    with pytest.raises(ValueError, match=r"\(5, 2\)"):
        rot.from_euler(np.zeros((5, 2)), "xyz")


@pytest.mark.parametrize("order", ["xy", "xyzx", "abc", "xxy"])
def test_euler_bad_order(order):
    with pytest.raises(ValueError, match=repr(order)[1:-1]):
        rot.to_euler(rot.identity((2,)), order)
    if order != "xxy":  # proper-Euler-like repeated axes are composable, not decomposable
        with pytest.raises(ValueError):
            rot.from_euler(np.zeros((2, 3)), order)


def test_from_matrix_bad_shape_shows_shape():
    with pytest.raises(ValueError, match=r"\(2, 3, 4\)"):
        rot.from_matrix(np.zeros((2, 3, 4)))


@pytest.mark.parametrize(
    "call",
    [
        pytest.param(lambda: rot.mul(BAD_QUAT, rot.identity((5,))), id="mul"),
        pytest.param(lambda: rot.rotate(BAD_QUAT, np.zeros((5, 3))), id="rotate-q"),
        pytest.param(lambda: rot.rotate(rot.identity((5,)), np.zeros((5, 2))), id="rotate-v"),
        pytest.param(lambda: rot.to_matrix(BAD_QUAT), id="to_matrix"),
        pytest.param(lambda: rot.to_euler(BAD_QUAT, "xyz"), id="to_euler"),
    ],
)
def test_quaternion_functions_reject_bad_shapes(call):
    with pytest.raises(ValueError, match=r"\(5, [23]\)"):
        call()


@pytest.mark.parametrize(
    "call",
    [
        pytest.param(lambda: rot.slerp(BAD_QUAT, BAD_QUAT, 0.5), id="slerp"),
        pytest.param(lambda: rot.unroll(BAD_QUAT), id="unroll"),
    ],
)
def test_quaternion_functions_reject_bad_shapes_silent(call):
    with pytest.raises(ValueError, match=r"\(5, 3\)"):
        call()
