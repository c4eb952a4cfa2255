"""Tests of jaxmpc._rotations against independent numpy/scipy constructions.

Tolerances:
    ROUND_TRIP_TOL: a round trip is a handful of float64 operations on O(1)
        numbers, so errors are a few eps (≈ 1e-16); 1e-12 leaves margin for
        the ill-conditioned corners tested (pitch near ±π/2 excluded, angles
        near π included) while still catching any wrong formula (O(1e-3) or more).
    EXPM_TOL: scipy.linalg.expm (Padé + scaling) is itself accurate to ~1e-15.
    GRAD_EXACT_TOL: analytic gradients at zero are reproduced to round-off.
    FD_TOL: central differences with ε = ∛eps have truncation + round-off
        error ≈ eps^(2/3) ≈ 4e-11 relative to the curvature scale; 1e-7 is safe.
    RATE_FD_TOL: Euler rates against a central difference of rot_to_euler
        along R exp(t[ω]×) with h = 1e-5: truncation h²·|d³Θ/dt³|/6 ≈ 1e-10
        for |pitch| ≤ 1.2 (1/cos φ ≤ 2.8), round-off eps/h ≈ 2e-11; 1e-8.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
from scipy.spatial.transform import Rotation

from helpers import central_difference
from jaxmpc._rotations import (
    euler_rates,
    euler_to_quat,
    euler_to_rot,
    quat_mul,
    quat_normalize,
    quat_to_rot,
    rot_to_euler,
    rot_to_quat,
    rot_x,
    rot_y,
    rot_z,
    skew,
    so3_exp,
    so3_log,
    unwrap_angle,
)

ROUND_TRIP_TOL = 1e-12
EXPM_TOL = 1e-12
GRAD_EXACT_TOL = 1e-12
FD_TOL = 1e-7
# d log(exp φ)/dφ = I: autodiff of the closed forms just outside their Taylor
# regions loses ≈ eps/θ² (θ ≈ 0.02 → 5e-13); 1e-10 is a comfortable bound.
JAC_TOL = 1e-10
RATE_FD_TOL = 1e-8


def _np_rx(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _np_ry(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _np_rz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _random_eulers(n, seed=0):
    rng = np.random.default_rng(seed)
    roll = rng.uniform(-math.pi + 1e-3, math.pi - 1e-3, n)
    pitch = rng.uniform(-math.pi / 2 + 1e-2, math.pi / 2 - 1e-2, n)
    yaw = rng.uniform(-math.pi + 1e-3, math.pi - 1e-3, n)
    return np.stack([roll, pitch, yaw], axis=-1)


def _random_unit(rng, n):
    x = rng.normal(size=(n, 3))
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def _test_quaternions():
    """Unit quaternions: random, identity, and rotations at and near π."""
    rng = np.random.default_rng(1)
    qs = list(rng.normal(size=(20, 4)))
    qs.append(np.array([1.0, 0.0, 0.0, 0.0]))
    for axis in np.eye(3):  # exactly π about each axis (w = 0)
        qs.append(np.concatenate([[0.0], axis]))
    for n in _random_unit(rng, 4):
        for angle in (math.pi, math.pi - 1e-8, math.pi - 1e-4, 1e-9):
            qs.append(np.concatenate([[math.cos(angle / 2)], math.sin(angle / 2) * n]))
    return [q / np.linalg.norm(q) for q in qs]


def test_skew_is_cross_product():
    rng = np.random.default_rng(2)
    a, b = rng.normal(size=3), rng.normal(size=3)
    np.testing.assert_allclose(skew(a) @ b, np.cross(a, b), rtol=0, atol=ROUND_TRIP_TOL)
    np.testing.assert_allclose(skew(a), -skew(a).T, rtol=0, atol=0)


@pytest.mark.parametrize("angle", [-2.5, 0.0, 0.3, 3.0])
def test_elementary_rotations(angle):
    np.testing.assert_allclose(rot_x(angle), _np_rx(angle), rtol=0, atol=ROUND_TRIP_TOL)
    np.testing.assert_allclose(rot_y(angle), _np_ry(angle), rtol=0, atol=ROUND_TRIP_TOL)
    np.testing.assert_allclose(rot_z(angle), _np_rz(angle), rtol=0, atol=ROUND_TRIP_TOL)


def test_euler_to_rot_is_zyx_product():
    for roll, pitch, yaw in _random_eulers(10):
        expected = _np_rz(yaw) @ _np_ry(pitch) @ _np_rx(roll)
        got = euler_to_rot(jnp.array([roll, pitch, yaw]))
        np.testing.assert_allclose(got, expected, rtol=0, atol=ROUND_TRIP_TOL)
        # scipy's intrinsic "ZYX" takes (yaw, pitch, roll).
        scipy_r = Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_matrix()
        np.testing.assert_allclose(got, scipy_r, rtol=0, atol=ROUND_TRIP_TOL)


def test_euler_round_trip():
    eulers = _random_eulers(200, seed=3)
    got = jax.vmap(lambda e: rot_to_euler(euler_to_rot(e)))(jnp.asarray(eulers))
    np.testing.assert_allclose(got, eulers, rtol=0, atol=ROUND_TRIP_TOL)
    # Pitch close to the singularity stays accurate (atan2 form, no arcsin).
    e = np.array([0.2, math.pi / 2 - 1e-6, -0.4])
    np.testing.assert_allclose(rot_to_euler(euler_to_rot(e))[1], e[1], rtol=0, atol=ROUND_TRIP_TOL)


def test_euler_rates_are_the_derivative_of_the_measured_angles():
    # Independent check of eq. (7)'s inverse: differentiate rot_to_euler along
    # the body-rate flow Ṙ = R[ω]× (R(t) = R0 exp(t[ω]×), exact by scipy expm).
    rng = np.random.default_rng(7)
    h = 1e-5
    for _ in range(20):
        euler = np.array([rng.uniform(-2.5, 2.5), rng.uniform(-1.2, 1.2), rng.uniform(-2.5, 2.5)])
        w = rng.normal(size=3)
        r0 = _np_rz(euler[2]) @ _np_ry(euler[1]) @ _np_rx(euler[0])
        ahead = np.asarray(rot_to_euler(jnp.asarray(r0 @ scipy.linalg.expm(h * np.asarray(skew(w))))))
        behind = np.asarray(rot_to_euler(jnp.asarray(r0 @ scipy.linalg.expm(-h * np.asarray(skew(w))))))
        fd = (ahead - behind) / (2 * h)
        np.testing.assert_allclose(euler_rates(jnp.asarray(euler), jnp.asarray(w)), fd, rtol=0, atol=RATE_FD_TOL)
    # At zero roll and pitch the Euler rates are the body rates (eq. 8).
    w = np.array([0.3, -0.7, 1.1])
    np.testing.assert_allclose(euler_rates(jnp.array([0.0, 0.0, 2.0]), jnp.asarray(w)), w, rtol=0, atol=0)
    # Finite at the gimbal-lock pitch.
    assert np.all(np.isfinite(euler_rates(jnp.array([0.1, math.pi / 2, 0.0]), jnp.asarray(w))))


def test_euler_to_quat_matches_euler_to_rot():
    for e in _random_eulers(20, seed=4):
        q = euler_to_quat(e)
        np.testing.assert_allclose(jnp.linalg.norm(q), 1.0, rtol=0, atol=ROUND_TRIP_TOL)
        np.testing.assert_allclose(quat_to_rot(q), euler_to_rot(e), rtol=0, atol=ROUND_TRIP_TOL)


def test_quat_to_rot_matches_scipy_and_sign_invariant():
    for q in _test_quaternions():
        expected = Rotation.from_quat(np.roll(q, -1)).as_matrix()  # scipy is scalar-last
        np.testing.assert_allclose(quat_to_rot(q), expected, rtol=0, atol=ROUND_TRIP_TOL)
        np.testing.assert_allclose(quat_to_rot(-q), expected, rtol=0, atol=ROUND_TRIP_TOL)
        # A non-unit quaternion gives the same rotation (homogeneous form).
        np.testing.assert_allclose(quat_to_rot(2.5 * q), expected, rtol=0, atol=ROUND_TRIP_TOL)


def test_quat_rot_round_trip():
    for q in _test_quaternions():
        R = quat_to_rot(q)
        back = np.asarray(rot_to_quat(R))
        # Same quaternion up to sign, and the same rotation.
        sign = np.sign(np.dot(back, q))
        np.testing.assert_allclose(sign * back, q, rtol=0, atol=ROUND_TRIP_TOL)
        np.testing.assert_allclose(quat_to_rot(back), R, rtol=0, atol=ROUND_TRIP_TOL)
        np.testing.assert_allclose(rot_to_quat(quat_to_rot(-q)), back, rtol=0, atol=ROUND_TRIP_TOL)


def test_quat_mul_composes_rotations():
    rng = np.random.default_rng(5)
    for _ in range(10):
        a, b = rng.normal(size=4), rng.normal(size=4)
        a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
        np.testing.assert_allclose(
            quat_to_rot(quat_mul(a, b)), quat_to_rot(a) @ quat_to_rot(b), rtol=0, atol=ROUND_TRIP_TOL
        )
    # Euler angles compose as q_z ⊗ q_y ⊗ q_x.
    roll, pitch, yaw = 0.3, -0.2, 1.1
    qx = np.array([math.cos(roll / 2), math.sin(roll / 2), 0, 0])
    qy = np.array([math.cos(pitch / 2), 0, math.sin(pitch / 2), 0])
    qz = np.array([math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)])
    np.testing.assert_allclose(
        quat_mul(qz, quat_mul(qy, qx)), euler_to_quat([roll, pitch, yaw]), rtol=0, atol=ROUND_TRIP_TOL
    )


def _test_rotation_vectors():
    rng = np.random.default_rng(6)
    axes = _random_unit(rng, 3)
    angles = [0.0, 1e-12, 1e-8, 1e-4, 0.05, 0.0999, 0.1, 0.1001, 0.5, 1.0, 2.0, 3.0,
              math.pi - 1e-4, math.pi - 1e-6, math.pi - 1e-9]
    return [angle * n for n in axes for angle in angles]


def test_so3_exp_matches_expm():
    for phi in _test_rotation_vectors():
        expected = scipy.linalg.expm(np.asarray(skew(phi)))
        np.testing.assert_allclose(so3_exp(phi), expected, rtol=0, atol=EXPM_TOL)


def test_so3_log_exp_round_trip():
    for phi in _test_rotation_vectors():
        R = so3_exp(phi)
        np.testing.assert_allclose(so3_log(R), phi, rtol=0, atol=ROUND_TRIP_TOL)
        np.testing.assert_allclose(so3_exp(so3_log(R)), R, rtol=0, atol=ROUND_TRIP_TOL)
    # Exactly π: either sign of the axis is a valid log; exp(log R) = R.
    for R in (np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0])):
        phi = so3_log(R)
        np.testing.assert_allclose(jnp.linalg.norm(phi), math.pi, rtol=0, atol=ROUND_TRIP_TOL)
        np.testing.assert_allclose(so3_exp(phi), R, rtol=0, atol=ROUND_TRIP_TOL)


def test_so3_log_matches_scipy_rotvec():
    for q in _test_quaternions():
        expected = Rotation.from_quat(np.roll(q, -1)).as_rotvec()
        if np.linalg.norm(expected) > math.pi - 1e-6:
            continue  # sign of the axis is ambiguous at π; covered above
        np.testing.assert_allclose(so3_log(quat_to_rot(q)), expected, rtol=0, atol=ROUND_TRIP_TOL)


_M = jnp.arange(1.0, 10.0).reshape(3, 3) ** 1.5  # generic weights for a scalar of R
_C = jnp.array([0.7, -1.3, 2.1])


@jax.jit
def _exp_scalar(phi):
    return jnp.sum(_M * so3_exp(phi))


_exp_grad = jax.jit(jax.grad(_exp_scalar))


@jax.jit
def _log_scalar(R):
    return jnp.dot(_C, so3_log(R))


@jax.jit
def _log_exp(phi):
    return so3_log(so3_exp(phi))


_log_grad = jax.jit(jax.grad(_log_scalar))
_log_exp_jacfwd = jax.jit(jax.jacfwd(_log_exp))
_log_exp_jacrev = jax.jit(jax.jacrev(_log_exp))


def test_so3_exp_gradient_at_zero_is_analytic():
    # d/dφ Σ M ∘ (I + [φ]× + …) at 0 = (M21 − M12, M02 − M20, M10 − M01).
    m = np.asarray(_M)
    expected = np.array([m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]])
    zero = jnp.zeros(3)
    np.testing.assert_allclose(_exp_grad(zero), expected, rtol=0, atol=GRAD_EXACT_TOL)
    np.testing.assert_allclose(jax.jit(jax.jacfwd(_exp_scalar))(zero), expected, rtol=0, atol=GRAD_EXACT_TOL)
    # Second order: Σ M ∘ [φ]×²/2 — compare with central differences of the gradient.
    hess = jax.jit(jax.hessian(_exp_scalar))(zero)
    assert np.all(np.isfinite(hess))
    fd = np.stack([central_difference(lambda p, k=k: _exp_grad(p)[k], zero) for k in range(3)])
    np.testing.assert_allclose(hess, fd, rtol=0, atol=FD_TOL * float(jnp.max(jnp.abs(_M))))


@pytest.mark.parametrize("angle", [1e-6, 0.05, 0.0999999, 0.1000001, 0.7, 2.5])
def test_so3_exp_gradient_matches_finite_differences(angle):
    phi = angle * jnp.array([0.6, -0.48, 0.64])
    np.testing.assert_allclose(
        _exp_grad(phi), central_difference(_exp_scalar, phi), rtol=FD_TOL, atol=FD_TOL
    )


def test_so3_log_gradient_at_identity_is_analytic():
    zero = jnp.zeros(3)
    # log(exp(φ)) = φ, so the gradient of c·log(exp(φ)) is c — at φ = 0 exactly.
    np.testing.assert_allclose(_C @ _log_exp_jacrev(zero), _C, rtol=0, atol=GRAD_EXACT_TOL)
    # With respect to R at I: log(R) ≈ vee((R − Rᵀ)/2), gradient [c]×/2.
    gR = _log_grad(jnp.eye(3))
    np.testing.assert_allclose(gR, np.asarray(skew(_C)) / 2, rtol=0, atol=GRAD_EXACT_TOL)
    np.testing.assert_allclose(gR, central_difference(_log_scalar, jnp.eye(3)), rtol=0, atol=FD_TOL)


@pytest.mark.parametrize("angle", [1e-7, 0.01, 0.0199, 0.0201, 1.0, 3.0])
def test_so3_log_gradient_through_exp_is_identity(angle):
    # The Taylor switch of so3_log sits at sin²(θ/2) = 1e-4 (θ ≈ 0.02).
    phi = angle * jnp.array([0.36, 0.48, -0.8])
    np.testing.assert_allclose(_log_exp_jacfwd(phi), np.eye(3), rtol=0, atol=JAC_TOL)
    np.testing.assert_allclose(_log_exp_jacrev(phi), np.eye(3), rtol=0, atol=JAC_TOL)


def test_quat_normalize_gradient():
    c = jnp.array([1.0, 2.0, 3.0, 4.0])

    def f(q):
        return jnp.dot(c, quat_normalize(q))

    # d/dq c·q/‖q‖ = (I − q̂q̂ᵀ) c / ‖q‖.
    for q in (jnp.array([1.0, 0.0, 0.0, 0.0]), jnp.array([2.0, 0.0, 0.0, 0.0]), jnp.array([0.5, -1.0, 0.3, 2.0])):
        qn = np.asarray(q) / np.linalg.norm(q)
        expected = (np.eye(4) - np.outer(qn, qn)) @ np.asarray(c) / np.linalg.norm(q)
        np.testing.assert_allclose(jax.grad(f)(q), expected, rtol=0, atol=GRAD_EXACT_TOL)
    g0 = jax.grad(f)(jnp.zeros(4))
    assert np.all(np.isfinite(g0))
    np.testing.assert_array_equal(quat_normalize(jnp.zeros(4)), [1.0, 0.0, 0.0, 0.0])


@jax.jit
def _euler_chain_scalar(e):
    """A scalar touching every Euler/quaternion conversion."""
    return (
        jnp.sum(_M * euler_to_rot(e))
        + jnp.sum(rot_to_euler(euler_to_rot(e)) * _C)
        + jnp.sum(rot_to_quat(euler_to_rot(e)) * jnp.array([1.0, 2.0, 3.0, 4.0]))
        + jnp.sum(quat_to_rot(euler_to_quat(e)) * _M.T)
    )


def test_gradients_finite_at_zero_rotation():
    zero = jnp.zeros(3)
    g = jax.jit(jax.grad(_euler_chain_scalar))(zero)
    assert np.all(np.isfinite(g))
    np.testing.assert_allclose(g, central_difference(_euler_chain_scalar, zero), rtol=0, atol=FD_TOL * 100)
    # rot_to_euler ∘ euler_to_rot is the identity near zero.
    jac = jax.jit(jax.jacfwd(lambda e: rot_to_euler(euler_to_rot(e))))(zero)
    np.testing.assert_allclose(jac, np.eye(3), rtol=0, atol=GRAD_EXACT_TOL)


@pytest.mark.parametrize(
    ("angle", "reference", "expected"),
    [
        (0.1, 0.0, 0.1),
        (-3.1, 3.0, 2 * math.pi - 3.1),
        (3.1, -3.0, 3.1 - 2 * math.pi),
        (0.1, 4 * math.pi + 0.2, 0.1 + 4 * math.pi),
        (0.5, -6 * math.pi, 0.5 - 6 * math.pi),
    ],
)
def test_unwrap_angle(angle, reference, expected):
    got = unwrap_angle(jnp.asarray(angle), jnp.asarray(reference))
    np.testing.assert_allclose(got, expected, rtol=0, atol=ROUND_TRIP_TOL)
    assert jax.grad(unwrap_angle)(jnp.asarray(angle), jnp.asarray(reference)) == 1.0


def test_unwrap_angle_random():
    rng = np.random.default_rng(7)
    angle = rng.uniform(-math.pi, math.pi, 500)
    reference = rng.uniform(-30, 30, 500)
    got = np.asarray(jax.vmap(unwrap_angle)(jnp.asarray(angle), jnp.asarray(reference)))
    assert np.all(np.abs(got - reference) <= math.pi + 1e-12)
    k = (got - angle) / (2 * math.pi)
    np.testing.assert_allclose(k, np.round(k), rtol=0, atol=1e-12)


def test_jit_and_vmap_agree_with_single_calls():
    eulers = jnp.asarray(_random_eulers(5, seed=8))
    batched = jax.jit(jax.vmap(lambda e: so3_log(euler_to_rot(e))))(eulers)
    for e, b in zip(eulers, batched):
        np.testing.assert_allclose(b, so3_log(euler_to_rot(e)), rtol=0, atol=ROUND_TRIP_TOL)
