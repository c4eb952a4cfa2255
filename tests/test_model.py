"""Control-design model, eqs. (5)–(10), against its closed form and the truth model."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmpc
from jaxmpc._model import continuous_dynamics, discrete_dynamics, wrench
from jaxmpc._rotations import euler_to_rot, quat_to_rot, rot_to_euler, skew
from jaxmpc._simulator import truth_state, vector_field

# Same formula evaluated two ways in float64.
EXACT = 1e-11

PARAMS = jaxmpc.Params()
M, I, G = PARAMS.mass, np.asarray(PARAMS.inertia), np.asarray(PARAMS.gravity)


def _random_input(rng):
    r = rng.normal(size=(4, 3)) * 0.3 + [0, 0, -0.45]
    f = rng.normal(size=(4, 3)) * 20 + [0, 0, 80]
    return r, f, np.stack([r, f], 1).reshape(24)


def test_discrete_dynamics_matches_paper_matrices():
    """x̂_{i+1} = A x̂ + B ĥ + d with the block matrices of (10), assembled by hand."""
    rng = np.random.default_rng(0)
    x = rng.normal(size=12)
    r, f, u = _random_input(rng)
    dt = 0.0625
    yaw = x[5]
    Rz = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    h = np.concatenate([f.sum(0), Rz.T @ sum(np.cross(r[j], f[j]) for j in range(4))])  # eq. (5)
    A = np.block([[np.eye(6), dt * np.eye(6)], [np.zeros((6, 6)), np.eye(6)]])
    Iinv = np.diag(1 / np.r_[M, M, M, I])
    B = np.vstack([dt**2 / 2 * Iinv, dt * Iinv])
    ag = np.r_[G, 0, 0, 0]
    d = np.r_[dt**2 / 2 * ag, dt * ag]
    expect = A @ x + B @ h + d
    got = discrete_dynamics(jnp.asarray(x), jnp.asarray(u), dt, M, jnp.asarray(I), jnp.asarray(G))
    np.testing.assert_allclose(np.asarray(got), expect, rtol=EXACT, atol=EXACT)
    f_net, tau = wrench(jnp.asarray(x), jnp.asarray(u))
    np.testing.assert_allclose(np.r_[f_net, tau], h, rtol=EXACT, atol=EXACT)
    # Δt = 0 (padding) is the identity.
    same = discrete_dynamics(jnp.asarray(x), jnp.asarray(u), 0.0, M, jnp.asarray(I), jnp.asarray(G))
    np.testing.assert_array_equal(np.asarray(same), x)


def _truth_rates(euler, w, r, f):
    """Truth (p̈, Θ̇, ω̇) for CoM at the origin, feet at r, forces f."""
    state = truth_state(jnp.zeros(3), jnp.asarray(euler), jnp.zeros(3), jnp.asarray(w))
    rate = vector_field(state, jnp.asarray(r), jnp.asarray(f), jnp.ones(4), PARAMS)
    # Θ̇ from q̇ through the Euler map (independent of the model's Θ̇ = ω).
    theta_dot = jax.jvp(lambda q: rot_to_euler(quat_to_rot(q)), (state.q,), (rate.q,))[1]
    return np.asarray(rate.v), np.asarray(theta_dot), np.asarray(rate.w)


def _model_rates(euler, w, u):
    x = jnp.concatenate([jnp.zeros(3), jnp.asarray(euler), jnp.zeros(3), jnp.asarray(w)])
    xdot = continuous_dynamics(x, jnp.asarray(u), M, jnp.asarray(I), jnp.asarray(G))
    return np.asarray(xdot[6:9]), np.asarray(xdot[3:6]), np.asarray(xdot[9:12])


@pytest.mark.parametrize("yaw", [0.0, 0.8, -2.5])
def test_model_equals_truth_at_level_rest(yaw):
    """At zero roll, pitch and rate the model's rates equal the truth's (any yaw)."""
    rng = np.random.default_rng(1)
    r, f, u = _random_input(rng)
    euler = np.array([0.0, 0.0, yaw])
    tv, tth, tw = _truth_rates(euler, np.zeros(3), r, f)
    mv, mth, mw = _model_rates(euler, np.zeros(3), u)
    np.testing.assert_allclose(mv, tv, atol=EXACT)
    np.testing.assert_allclose(mth, tth, atol=EXACT)
    np.testing.assert_allclose(mw, tw, rtol=EXACT, atol=EXACT)


def test_model_equals_truth_to_first_order():
    """Jacobians w.r.t. rate and forces agree at the level, resting point (first order).

    In roll and pitch the model differs already at first order (it uses R_z
    instead of R in (5)); that is the approximation of (4), tested below.
    """
    rng = np.random.default_rng(2)
    r, f, u = _random_input(rng)
    euler = np.array([0.0, 0.0, 0.4])

    def truth_w(w, f):
        return jnp.concatenate([jnp.asarray(x) for x in _truth_rates_j(euler, w, r, f)])

    def model_w(w, f):
        uu = jnp.stack([jnp.asarray(r), f], 1).reshape(24)
        x = jnp.concatenate([jnp.zeros(3), jnp.asarray(euler), jnp.zeros(3), w])
        xd = continuous_dynamics(x, uu, M, jnp.asarray(I), jnp.asarray(G))
        return jnp.concatenate([xd[6:9], xd[3:6], xd[9:12]])

    w0, f0 = jnp.zeros(3), jnp.asarray(f)
    for argnum in (0, 1):
        jt = jax.jacfwd(truth_w, argnums=argnum)(w0, f0)
        jm = jax.jacfwd(model_w, argnums=argnum)(w0, f0)
        np.testing.assert_allclose(np.asarray(jm), np.asarray(jt), rtol=1e-9, atol=1e-9)


def _truth_rates_j(euler, w, r, f):
    state = truth_state(jnp.zeros(3), jnp.asarray(euler), jnp.zeros(3), w)
    rate = vector_field(state, jnp.asarray(r), f, jnp.ones(4), PARAMS)
    theta_dot = jax.jvp(lambda q: rot_to_euler(quat_to_rot(q)), (state.q,), (rate.q,))[1]
    return rate.v, theta_dot, rate.w


def test_model_error_grows_with_roll_and_pitch():
    """The body-torque error of (4)–(5) grows with tilt, linearly for small angles (Sec. II-B)."""
    rng = np.random.default_rng(3)
    r, f, u = _random_input(rng)
    w = np.array([0.3, -0.2, 0.5])
    errors = []
    for angle in (0.05, 0.1, 0.2, 0.4):
        euler = np.array([angle, -angle, 0.3])
        _, tth, tw = _truth_rates(euler, w, r, f)
        _, mth, mw = _model_rates(euler, w, u)
        # Remove the gyroscopic term (dropped on purpose, (6)) to isolate the tilt error.
        gyro = np.cross(w, I * w) / I
        errors.append((np.linalg.norm(mw - (tw + gyro)), np.linalg.norm(mth - tth)))
    errors = np.asarray(errors)
    assert np.all(np.diff(errors[:, 0]) > 0) and np.all(np.diff(errors[:, 1]) > 0)
    # First order in the angle: doubling a small angle roughly doubles the error.
    ratio = errors[1:3, 0] / errors[0:2, 0]
    assert np.all((ratio > 1.7) & (ratio < 2.3)), ratio
    # And with Rᵀ exact, the truth torque equals Rᵀ Σ r×f — check the truth against a hand formula.
    euler = np.array([0.3, -0.2, 0.1])
    R = np.asarray(euler_to_rot(jnp.asarray(euler)))
    tau = R.T @ sum(skew(jnp.asarray(r[j])) @ f[j] for j in range(4))
    _, _, tw = _truth_rates(euler, w, r, f)
    np.testing.assert_allclose(tw, (np.asarray(tau) - np.cross(w, I * w)) / I, rtol=1e-10)


def test_midpoint_arm_removes_most_of_the_lever_arm_artefact():
    """SPEC §3: with world-fixed feet the truth arm shrinks by ≈ ṗΔt/2 over a division.

    One K = 4 trot division at 1 m/s (level, feet on a diagonal pair) run in the
    truth model (RK4, 1 ms) against one step of (9): the pitch-rate error of the
    paper's arm is first order in v·Δt; the midpoint arm (``arm_lag = 0.5``)
    leaves only a second-order remainder, so it must be far smaller.
    """
    from jaxmpc._simulator import simulate_division

    dt, v = 0.0625, 1.0
    p0 = np.array([0.0, 0.0, 0.45])
    feet = np.array([[0.35, -0.1, 0.0], [0.35, 0.1, 0.0], [-0.35, -0.1, 0.0], [-0.35, 0.1, 0.0]])
    contact = np.array([1.0, 0.0, 0.0, 1.0])  # trot pair FR + HL
    f = np.zeros((4, 3))
    f[[0, 3], 2] = M * 9.81 / 2
    f[0, 0], f[3, 0] = 5.0, 5.0
    state = truth_state(jnp.asarray(p0), jnp.zeros(3), jnp.array([v, 0.0, 0.0]), jnp.zeros(3))
    end = simulate_division(state, jnp.asarray(feet), jnp.asarray(f), jnp.asarray(contact), dt, PARAMS,
                            n_substeps=63).state
    r = np.where(contact[:, None] > 0, feet - p0, [0.0, 0.0, -0.45])
    x = jnp.concatenate([jnp.asarray(p0), jnp.zeros(3), jnp.array([v, 0.0, 0.0]), jnp.zeros(3)])
    u = jnp.asarray(np.stack([r, f], 1).reshape(24))
    err = {}
    for lag in (0.0, 0.5):
        nxt = discrete_dynamics(x, u, dt, M, jnp.asarray(I), jnp.asarray(G), lag)
        err[lag] = abs(float(nxt[10]) - float(end.w[1]))
    # paper arm: Δω_y ≈ Δt · (v Δt/2) Σf_z / Iyy (first order); observed ≈ 0.2 rad/s
    expected = dt * (v * dt / 2) * M * 9.81 / I[1]
    assert 0.7 * expected < err[0.0] < 1.3 * expected
    assert err[0.5] < 0.05 * err[0.0]
    # the net force and hence the CoM motion are unchanged by the arm timing
    a = discrete_dynamics(x, u, dt, M, jnp.asarray(I), jnp.asarray(G), 0.0)
    b = discrete_dynamics(x, u, dt, M, jnp.asarray(I), jnp.asarray(G), 0.5)
    np.testing.assert_array_equal(np.asarray(a)[[0, 1, 2, 6, 7, 8]], np.asarray(b)[[0, 1, 2, 6, 7, 8]])
