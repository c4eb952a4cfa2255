"""Tests of the truth simulator (SPEC §2, paper eqs. (1)–(3)).

The references are independent: closed forms, conservation laws, and a numpy
re-implementation of eq. (3) on the rotation matrix (Ṙ = R[ω]×, not the
quaternion code) integrated by scipy's DOP853.

Tolerances:
    CONSERVATION_RTOL: RK4 at h = 1 ms on rates of a few rad/s has a local
        error ~ (ωh)⁵/120 ≈ 1e-14 per step, so over 10⁴ steps energy and
        angular momentum drift ≲ 1e-10 (measured: ~1e-14 and ~3e-12).
    ORTHO_TOL: the quaternion is renormalised every step, so RᵀR = I to a few eps.
    ORDER_RANGE: RK4 is 4th order, so halving h divides the global error by
        2⁴ = 16; the asymptotic regime gives 15.8–16.3 here, and 12–20
        rejects a 3rd- or 5th-order method (8 or 32).
    SCIPY_TOL: RK4 at h = 1 ms over 0.5 s errs ~1e-12 here, DOP853 at
        rtol 1e-11 ~1e-11; 1e-8 (the brief's bound) is far above both.
    CLOSED_FORM_TOL: RK4 is exact for polynomial motion of degree ≤ 4, so free
        fall and constant force reproduce the closed form to round-off
        (~1e-15 m); 1e-10 is the brief's bound.
    BATCH_TOL: vmap changes only the order of floating-point reductions.
"""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from helpers import central_difference, tree_allclose
from jaxmpc._params import Params, hip_offsets
from jaxmpc._rotations import euler_rates, euler_to_rot, rot_to_euler
from jaxmpc._simulator import (
    DivisionResult,
    TruthState,
    angular_momentum_world,
    apply_push,
    energy,
    is_fallen,
    measure,
    rk4_step,
    simulate_division,
    transmitting,
    truth_state,
    vector_field,
)

CONSERVATION_RTOL = 1e-9
ORTHO_TOL = 1e-12
ORDER_RANGE = (12.0, 20.0)
SCIPY_TOL = 1e-8
CLOSED_FORM_TOL = 1e-10
BATCH_TOL = 1e-12

G = np.array([0.0, 0.0, -9.81])
NO_FEET = jnp.zeros((4, 3))
NO_CONTACT = jnp.zeros(4)


def _params(**changes) -> Params:
    """Table II parameters with numpy-array leaves changed (keeps one jit signature)."""
    changes = {k: np.asarray(v, dtype=np.float64) if np.ndim(v) else v for k, v in changes.items()}
    return dataclasses.replace(Params(), **changes)


def _state(p=(0.0, 0.0, 0.45), euler=(0.0, 0.0, 0.0), v=(0.0, 0.0, 0.0), w=(0.0, 0.0, 0.0)):
    return truth_state(jnp.array(p, float), jnp.array(euler, float), jnp.array(v, float), jnp.array(w, float))


def _np(state: TruthState):
    return [np.asarray(x) for x in state]


# ----------------------------------------------------------------------------
# Compiled steppers shared by the module (compiled once, reused).


@pytest.fixture(scope="module")
def spin():
    """Torque-free integration for n steps of h, tracking conservation diagnostics."""

    @jax.jit
    def run(state, params, h, n):
        e0 = energy(state, params)
        l0 = angular_momentum_world(state, params)

        def body(_, carry):
            s, de, dl, ortho, wy_min = carry
            s = rk4_step(s, NO_FEET, NO_FEET, NO_CONTACT, h, params)
            r = s.rotation
            de = jnp.maximum(de, jnp.abs(energy(s, params) - e0) / e0)
            dl = jnp.maximum(dl, jnp.linalg.norm(angular_momentum_world(s, params) - l0) / jnp.linalg.norm(l0))
            ortho = jnp.maximum(ortho, jnp.max(jnp.abs(r.T @ r - jnp.eye(3))))
            return s, de, dl, ortho, jnp.minimum(wy_min, s.w[1])

        zero = jnp.zeros(())
        return jax.lax.fori_loop(0, n, body, (state, zero, zero, zero, jnp.full((), jnp.inf)))

    return run


@pytest.fixture(scope="module")
def division():
    return jax.jit(simulate_division, static_argnames=("n_substeps",))


def _run(division, state, footholds, forces, contact, duration, params, n, fallen=False) -> DivisionResult:
    return division(
        state,
        jnp.asarray(footholds, float),
        jnp.asarray(forces, float),
        jnp.asarray(contact, float),
        jnp.asarray(duration, float),
        params,
        n_substeps=n,
        fallen=jnp.asarray(fallen),
    )


# ----------------------------------------------------------------------------
# Independent numpy reference: eq. (3) on (p, R, v, ω).


def _np_skew(w):
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def _reference(state: TruthState, footholds, forces, active, params: Params, t_end):
    m = float(params.mass)
    inertia = np.asarray(params.inertia, dtype=np.float64)
    g = np.asarray(params.gravity, dtype=np.float64)
    footholds, forces = np.asarray(footholds), np.asarray(forces)
    on = [j for j in range(4) if active[j]]

    def rhs(_, y):
        p, r, v, w = y[:3], y[3:12].reshape(3, 3), y[12:15], y[15:]
        f_total = sum((forces[j] for j in on), np.zeros(3))
        tau_world = sum((np.cross(footholds[j] - p, forces[j]) for j in on), np.zeros(3))
        tau_body = r.T @ tau_world
        w_dot = (tau_body - np.cross(w, inertia * w)) / inertia
        return np.concatenate([v, (r @ _np_skew(w)).ravel(), f_total / m + g, w_dot])

    y0 = np.concatenate(
        [np.asarray(state.p), np.asarray(state.rotation).ravel(), np.asarray(state.v), np.asarray(state.w)]
    )
    sol = solve_ivp(rhs, (0.0, t_end), y0, method="DOP853", rtol=1e-11, atol=1e-12)
    y = sol.y[:, -1]
    return y[:3], y[3:12].reshape(3, 3), y[12:15], y[15:]


# ----------------------------------------------------------------------------
# Torque-free rigid body.

SPIN_CASES = {
    # Table II body tumbling: axisymmetric (Iyy = Izz), so ω precesses about x.
    "table_ii": ((0.5, 2.9, 2.9), (3.0, 1.0, 2.0)),
    # Three distinct moments, spin about the intermediate axis: Dzhanibekov flip.
    "dzhanibekov": ((1.0, 2.0, 3.0), (0.02, 4.0, 0.02)),
}


@pytest.mark.parametrize("case", sorted(SPIN_CASES))
def test_torque_free_conservation(spin, case):
    inertia, w0 = SPIN_CASES[case]
    params = _params(inertia=inertia, gravity=(0.0, 0.0, 0.0))
    state = _state(euler=(0.1, 0.2, 0.3), v=(0.3, -0.2, 0.1), w=w0)
    final, de, dl, ortho, wy_min = spin(state, params, jnp.asarray(1e-3), jnp.asarray(10_000))
    assert float(de) < CONSERVATION_RTOL, f"energy drift {float(de):.2e}"
    assert float(dl) < CONSERVATION_RTOL, f"angular momentum drift {float(dl):.2e}"
    assert float(ortho) < ORTHO_TOL, f"RᵀR − I = {float(ortho):.2e}"
    # The motion is non-trivial: ω_y changes sign (precession / the flip).
    assert float(wy_min) < -0.5 * w0[1]
    if case == "dzhanibekov":
        assert float(wy_min) < -0.95 * w0[1], "intermediate-axis flip did not happen"
    # No force: the CoM moves uniformly.
    np.testing.assert_allclose(final.p, np.asarray(state.p) + 10.0 * np.asarray(state.v), rtol=0, atol=1e-10)


@pytest.mark.parametrize("case", sorted(SPIN_CASES))
def test_rk4_fourth_order_convergence(spin, case):
    inertia, w0 = SPIN_CASES[case]
    params = _params(inertia=inertia, gravity=(0.0, 0.0, 0.0))
    state = _state(euler=(0.1, 0.2, 0.3), w=w0)
    t_end = 3.0
    _, r_ref, _, w_ref = _reference(state, NO_FEET, NO_FEET, [0, 0, 0, 0], params, t_end)
    errors = []
    for h in (0.02, 0.01, 0.005):
        final = spin(state, params, jnp.asarray(h), jnp.asarray(round(t_end / h)))[0]
        errors.append(np.linalg.norm(np.asarray(final.rotation) - r_ref) + np.linalg.norm(np.asarray(final.w) - w_ref))
    ratios = [errors[0] / errors[1], errors[1] / errors[2]]
    for ratio in ratios:
        assert ORDER_RANGE[0] < ratio < ORDER_RANGE[1], f"errors {errors}, ratios {ratios}"


# ----------------------------------------------------------------------------
# Forced motion against scipy.


def _ground_below_hips(state: TruthState, params: Params):
    hips = np.asarray(state.p) + np.asarray(hip_offsets(params)) @ np.asarray(state.rotation).T
    hips[:, 2] = 0.0
    return hips


def test_forced_trajectory_matches_scipy(division):
    params = Params()
    # A diagonal stance with unbalanced forces: over 0.5 s roll rate grows from
    # 0.4 to ~1.9 rad/s and pitch from −0.1 to −0.24 rad, staying within reach.
    state = _state(p=(0.1, -0.05, 0.45), euler=(0.05, -0.1, 0.3), v=(0.1, 0.0, 0.02), w=(0.4, -0.3, 0.5))
    offsets = np.array([[0.03, -0.01, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [-0.02, 0.01, 0.0]])
    footholds = _ground_below_hips(state, params) + offsets
    forces = np.array([[20.0, -2.0, 165.0], [7.0, 3.0, 0.0], [1.0, 2.0, 3.0], [-15.0, 3.0, 160.0]])
    contact = np.array([1.0, 0.0, 0.0, 1.0])  # FR and HL in stance; FL/HR forces must be ignored
    t_end = 0.5
    out = _run(division, state, footholds, forces, contact, t_end, params, 500)
    assert int(out.reach_events) == 0 and not bool(out.fallen) and int(out.n_steps) == 500
    p, r, v, w = _reference(state, footholds, forces, contact, params, t_end)
    np.testing.assert_allclose(out.state.p, p, rtol=0, atol=SCIPY_TOL)
    np.testing.assert_allclose(out.state.rotation, r, rtol=0, atol=SCIPY_TOL)
    np.testing.assert_allclose(out.state.v, v, rtol=0, atol=SCIPY_TOL)
    np.testing.assert_allclose(out.state.w, w, rtol=0, atol=SCIPY_TOL)
    # The motion is far from trivial (the test would notice a wrong torque).
    assert np.linalg.norm(w - np.asarray(state.w)) > 1.0


def test_vector_field_matches_numpy():
    params = Params()
    state = _state(p=(0.1, 0.2, 0.4), euler=(0.3, -0.2, 1.0), v=(1.0, 0.5, -0.2), w=(0.4, -1.1, 0.7))
    rng = np.random.default_rng(0)
    footholds, forces = rng.normal(size=(4, 3)), rng.normal(size=(4, 3)) * 50
    active = np.array([1.0, 1.0, 0.0, 1.0])
    d = vector_field(state, footholds, forces, active, params)
    r = np.asarray(state.rotation)
    on = active.astype(bool)
    inertia = np.asarray(params.inertia)
    tau_b = r.T @ np.cross(footholds[on] - np.asarray(state.p), forces[on]).sum(axis=0)
    w = np.asarray(state.w)
    np.testing.assert_allclose(d.p, state.v, rtol=0, atol=1e-14)
    np.testing.assert_allclose(d.v, forces[on].sum(axis=0) / params.mass + G, rtol=0, atol=1e-12)
    np.testing.assert_allclose(d.w, (tau_b - np.cross(w, inertia * w)) / inertia, rtol=0, atol=1e-12)
    # q̇ maps to Ṙ = R [ω]×: dR/dq · q̇ equals R [ω]×.
    r_dot = jax.jvp(lambda q: TruthState(state.p, q, state.v, state.w).rotation, (state.q,), (d.q,))[1]
    np.testing.assert_allclose(r_dot, r @ _np_skew(w), rtol=0, atol=1e-12)


# ----------------------------------------------------------------------------
# Closed forms.


def test_free_fall_closed_form(division):
    params = Params()
    p0, v0 = np.array([0.1, -0.2, 1.0]), np.array([0.5, 0.2, 1.0])
    state = _state(p=p0, euler=(0.2, -0.1, 0.5), v=v0, w=(0.3, -0.4, 0.2))
    t = 0.3
    out = _run(division, state, NO_FEET, NO_FEET, NO_CONTACT, t, params, 300)
    np.testing.assert_allclose(out.state.p, p0 + v0 * t + 0.5 * G * t**2, rtol=0, atol=CLOSED_FORM_TOL)
    np.testing.assert_allclose(out.state.v, v0 + G * t, rtol=0, atol=CLOSED_FORM_TOL)
    assert not bool(out.fallen)


def test_constant_force_without_torque_closed_form(division):
    # Four vertical forces on footholds straight below the hips: the levers sum
    # to a vertical vector (hips are symmetric about the CoM) and the motion is
    # vertical, so the net torque stays zero and ṗ̈ = F/m + g exactly.
    params = Params()
    p0, v0 = np.array([0.2, 0.1, 0.45]), np.array([0.0, 0.0, 0.3])
    state = _state(p=p0, euler=(0.0, 0.0, 0.4), v=v0)
    footholds = _ground_below_hips(state, params)
    forces = np.tile([0.0, 0.0, 100.0], (4, 1))
    t = 0.2
    out = _run(division, state, footholds, forces, np.ones(4), t, params, 200)
    a = forces.sum(axis=0) / params.mass + G
    np.testing.assert_allclose(out.state.p, p0 + v0 * t + 0.5 * a * t**2, rtol=0, atol=CLOSED_FORM_TOL)
    np.testing.assert_allclose(out.state.v, v0 + a * t, rtol=0, atol=CLOSED_FORM_TOL)
    np.testing.assert_allclose(out.state.w, 0.0, rtol=0, atol=CLOSED_FORM_TOL)
    assert int(out.reach_events) == 0


def test_push_velocity_jump():
    params = Params()
    state = _state(euler=(0.3, -0.2, 1.2), v=(0.5, 0.0, 0.0), w=(0.1, 0.2, -0.3))
    impulse = np.array([-23.1, 8.25, 0.0])
    pushed = apply_push(state, jnp.asarray(impulse), params)
    np.testing.assert_array_equal(pushed.v, np.asarray(state.v) + impulse / params.mass)
    np.testing.assert_array_equal(pushed.w, state.w)
    np.testing.assert_array_equal(pushed.p, state.p)
    np.testing.assert_array_equal(pushed.q, state.q)
    # An angular impulse changes the world angular momentum by exactly J_ang.
    j_ang = np.array([1.5, -0.5, 2.0])
    spun = apply_push(state, jnp.asarray(impulse), params, angular_impulse=jnp.asarray(j_ang))
    dl = angular_momentum_world(spun, params) - angular_momentum_world(state, params)
    np.testing.assert_allclose(dl, j_ang, rtol=0, atol=1e-14)


def test_energy_and_measure():
    params = Params()
    state = _state(p=(0.1, 0.2, 0.5), euler=(0.2, -0.3, 3.1), v=(1.0, -0.5, 0.2), w=(0.4, 0.5, -0.6))
    inertia = np.asarray(params.inertia)
    ke = 0.5 * 33.0 * (1.0 + 0.25 + 0.04) + 0.5 * np.sum(inertia * np.array([0.16, 0.25, 0.36]))
    np.testing.assert_allclose(energy(state, params), ke, rtol=1e-14)
    np.testing.assert_allclose(energy(state, params, potential=True), ke + 33.0 * 9.81 * 0.5, rtol=1e-14)
    # Yaw 3.1 measured against a previous yaw of −3.1 + 2π·2 unwraps upward.
    x = measure(state, jnp.asarray(-3.1 + 4 * math.pi))
    assert x.shape == (12,)
    np.testing.assert_allclose(x[:3], state.p, rtol=0, atol=0)
    np.testing.assert_allclose(x[3:6], [0.2, -0.3, 3.1 + 2 * math.pi], rtol=0, atol=1e-12)
    np.testing.assert_allclose(x[6:9], state.v, rtol=0, atol=0)
    np.testing.assert_allclose(x[9:], euler_rates(x[3:6], state.w), rtol=0, atol=0)
    np.testing.assert_allclose(measure(state, jnp.asarray(3.0))[5], 3.1, rtol=0, atol=1e-12)
    body = measure(state, jnp.asarray(3.0), "body")
    np.testing.assert_allclose(body[9:], state.w, rtol=0, atol=0)
    np.testing.assert_allclose(body[:9], x[:9] - np.r_[np.zeros(5), 2 * math.pi, np.zeros(3)], rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="angular_rate"):
        measure(state, jnp.asarray(3.0), "world")


# ----------------------------------------------------------------------------
# Reach cut-off.


def test_transmitting_threshold():
    params = Params()
    state = _state(euler=(0.1, 0.0, 0.3))
    hips = np.asarray(state.p) + np.asarray(hip_offsets(params)) @ np.asarray(state.rotation).T
    down = np.array([0.0, 0.0, -1.0])
    footholds = hips + np.array([0.59, 0.61, 0.30, 0.70])[:, None] * down
    got = transmitting(state, jnp.asarray(footholds), jnp.ones(4), params)
    np.testing.assert_array_equal(got, [True, False, True, False])
    got = transmitting(state, jnp.asarray(footholds), jnp.array([0.0, 1.0, 1.0, 0.0]), params)
    np.testing.assert_array_equal(got, [False, False, True, False])


def test_out_of_reach_foot_transmits_nothing(division):
    params = Params()
    p0 = np.array([0.0, 0.0, 0.45])
    state = _state(p=p0)
    footholds = _ground_below_hips(state, params)
    footholds[0, 0] += 1.0  # FR foot 1.1 m from its hip
    forces = np.tile([10.0, 5.0, 300.0], (4, 1))
    contact = np.array([1.0, 0.0, 0.0, 0.0])
    t = 0.1
    out = _run(division, state, footholds, forces, contact, t, params, 100)
    np.testing.assert_allclose(out.state.p, p0 + 0.5 * G * t**2, rtol=0, atol=CLOSED_FORM_TOL)
    np.testing.assert_allclose(out.state.w, 0.0, rtol=0, atol=0)
    assert int(out.reach_events) == 1
    np.testing.assert_array_equal(out.reach_cut, [True, False, False, False])


def test_foot_leaving_reach_is_cut_off_and_counted(division):
    params = Params()
    state = _state(v=(3.0, 0.0, 0.0))
    footholds = _ground_below_hips(state, params)
    fz = 100.0
    forces = np.tile([0.0, 0.0, fz], (4, 1))
    contact = np.array([0.0, 1.0, 1.0, 0.0])  # diagonal FL + HR: no initial torque
    t, n = 0.2, 200
    out = _run(division, state, footholds, forces, contact, t, params, n)
    assert int(out.reach_events) == 2 and not bool(out.fallen)
    np.testing.assert_array_equal(out.reach_cut, [False, True, True, False])
    # Force acted only for part of the division: between free fall and full force.
    vz = float(out.state.v[2])
    assert G[2] * t + 0.1 < vz < G[2] * t + 2 * fz / params.mass * t - 0.1
    # Reach is lost when the hip is 0.6 m from the foot: horizontal travel
    # √(0.6² − 0.45²) ≈ 0.397 m at ~3 m/s, i.e. ~0.13 s of force.
    t_contact = (vz - G[2] * t) / (2 * fz / params.mass)
    assert 0.1 < t_contact < 0.16, t_contact


# ----------------------------------------------------------------------------
# Falls and robustness.


def test_fall_by_height_freezes_state(division):
    params = Params()
    z0 = 0.2
    state = _state(p=(0.0, 0.0, z0))
    h = 1e-3
    out = _run(division, state, NO_FEET, NO_FEET, NO_CONTACT, 0.3, params, 300)
    assert bool(out.fallen)
    k = int(out.n_steps)
    t_fall = math.sqrt(2 * (z0 - params.fall_height) / 9.81)  # ≈ 0.101 s
    assert k == math.ceil(t_fall / h)
    np.testing.assert_allclose(out.state.p[2], z0 - 0.5 * 9.81 * (k * h) ** 2, rtol=0, atol=CLOSED_FORM_TOL)
    assert float(out.state.p[2]) < params.fall_height
    # A later division on a fallen rollout changes nothing.
    again = _run(division, out.state, NO_FEET, NO_FEET, NO_CONTACT, 0.3, params, 300, fallen=True)
    assert tree_allclose(again.state, out.state) and bool(again.fallen) and int(again.n_steps) == 0


@pytest.mark.parametrize("axis", [0, 1])
def test_fall_by_roll_or_pitch(division, axis):
    params = _params(gravity=(0.0, 0.0, 0.0))
    euler, w = np.zeros(3), np.zeros(3)
    euler[axis], w[axis] = 0.9, 2.0  # principal-axis spin: the angle grows as 0.9 + 2t
    state = _state(p=(0.0, 0.0, 0.45), euler=euler, w=w)
    out = _run(division, state, NO_FEET, NO_FEET, NO_CONTACT, 0.1, params, 100)
    assert bool(out.fallen)
    angle = float(rot_to_euler(out.state.rotation)[axis])
    assert params.fall_angle < angle <= params.fall_angle + 2.0 * 1e-3 + 1e-12
    assert int(out.n_steps) < 100


def test_already_fallen_state_is_unchanged(division):
    params = Params()
    state = _state(euler=(1.2, 0.0, 0.0), v=(1.0, 0.0, 0.0), w=(1.0, 0.0, 0.0))
    assert bool(is_fallen(state, params))
    out = _run(division, state, NO_FEET, NO_FEET, NO_CONTACT, 0.1, params, 100)
    assert bool(out.fallen) and int(out.n_steps) == 0
    assert tree_allclose(out.state, state)
    assert not bool(is_fallen(_state(), params))


def test_nan_injection_is_rejected(division):
    params = Params()
    state = _state(v=(0.5, 0.0, 0.0), w=(0.1, 0.2, 0.3))
    footholds = _ground_below_hips(state, params)
    forces = np.tile([0.0, 0.0, 80.0], (4, 1))
    first = _run(division, state, footholds, forces, np.ones(4), 0.05, params, 50)
    assert not bool(first.fallen)
    bad = forces.copy()
    bad[2, 1] = np.nan
    out = _run(division, first.state, footholds, bad, np.ones(4), 0.05, params, 50)
    assert bool(out.fallen) and int(out.n_steps) == 0
    assert all(np.all(np.isfinite(x)) for x in _np(out.state))
    assert tree_allclose(out.state, first.state)
    # NaN on a foot that is not in contact (or out of reach) has no effect.
    contact = np.array([1.0, 1.0, 0.0, 1.0])
    clean = forces.copy()
    clean[2] = 0.0
    ok = _run(division, first.state, footholds, bad, contact, 0.05, params, 50)
    ref = _run(division, first.state, footholds, clean, contact, 0.05, params, 50)
    assert not bool(ok.fallen) and tree_allclose(ok.state, ref.state)
    far = footholds.copy()
    far[2] = np.nan
    nan_foot = _run(division, first.state, far, bad, np.ones(4), 0.05, params, 50)
    assert not bool(nan_foot.fallen) and tree_allclose(nan_foot.state, ref.state)
    assert int(nan_foot.reach_events) == 1
    # A non-finite duration is rejected too.
    nan_t = _run(division, first.state, footholds, forces, np.ones(4), np.nan, params, 50)
    assert bool(nan_t.fallen) and tree_allclose(nan_t.state, first.state)


def test_zero_duration_is_identity(division):
    params = Params()
    state = _state(euler=(0.1, 0.2, 0.3), v=(0.5, 0.1, 0.0), w=(0.3, -0.2, 0.1))
    footholds = _ground_below_hips(state, params)
    out = _run(division, state, footholds, np.tile([0.0, 0.0, 80.0], (4, 1)), np.ones(4), 0.0, params, 10)
    for got, want in zip(out.state, state):
        np.testing.assert_array_equal(got, want)
    assert int(out.n_steps) == 0 and not bool(out.fallen)


def test_rk4_step_derivative_in_h_at_zero_is_vector_field():
    params = Params()
    state = _state(euler=(0.1, 0.2, 0.3), v=(0.5, 0.1, 0.0), w=(0.3, -0.2, 0.1))
    footholds = jnp.asarray(_ground_below_hips(state, params))
    forces = jnp.tile(jnp.array([5.0, 0.0, 80.0]), (4, 1))
    step = jax.jit(lambda h: rk4_step(state, footholds, forces, jnp.ones(4), h, params))
    d_dh = jax.jacfwd(step)(jnp.asarray(0.0))
    rate = vector_field(state, footholds, forces, jnp.ones(4), params)
    assert tree_allclose(d_dh, rate, atol=1e-12)
    for got, want in zip(step(jnp.asarray(0.0)), state):
        np.testing.assert_array_equal(got, want)


def test_gradient_through_division_matches_finite_differences(division):
    params = Params()
    state = _state(v=(0.3, 0.0, 0.0), w=(0.1, -0.2, 0.05))
    footholds = jnp.asarray(_ground_below_hips(state, params))

    @jax.jit
    def final_pitch_and_height(f_fr):
        forces = jnp.tile(jnp.array([0.0, 0.0, 80.0]), (4, 1)).at[0].set(f_fr)
        out = simulate_division(state, footholds, forces, jnp.ones(4), jnp.asarray(0.1), params, n_substeps=20)
        return out.state.p[2] + rot_to_euler(out.state.rotation)[1]

    f0 = jnp.array([10.0, -5.0, 90.0])
    grad = jax.grad(final_pitch_and_height)(f0)
    assert np.all(np.isfinite(grad)) and np.linalg.norm(grad) > 0
    np.testing.assert_allclose(grad, central_difference(final_pitch_and_height, f0), rtol=1e-6, atol=1e-9)


def test_vmap_over_batch_matches_single_calls(division):
    rng = np.random.default_rng(3)
    bodies = ((33.0, (0.5, 2.9, 2.9)), (30.0, (0.6, 2.5, 2.7)), (36.0, (0.4, 3.1, 3.0)))
    plist = [_params(mass=m, inertia=i) for m, i in bodies]
    states = [
        _state(p=(0.0, 0.0, 0.45), euler=(0.1, 0.0, 0.2), v=(0.5, 0.0, 0.0), w=(0.2, 0.1, 0.0)),
        _state(p=(1.0, 0.5, 0.40), euler=(-0.2, 0.1, 2.0), v=(0.0, 0.3, 0.1), w=(0.0, -0.3, 0.5)),
        _state(p=(0.0, 0.0, 0.20), euler=(0.0, 0.0, 0.0), v=(0.0, 0.0, -1.0), w=(0.0, 0.0, 0.0)),  # falls
    ]
    footholds = [_ground_below_hips(s, p) + 0.02 * rng.normal(size=(4, 3)) for s, p in zip(states, plist)]
    footholds[1][2, 0] += 0.8  # one foot out of reach
    forces = [np.tile([0.0, 0.0, 80.0], (4, 1)) + rng.normal(size=(4, 3)) for _ in states]
    contacts = [np.array([1.0, 0.0, 0.0, 1.0]), np.ones(4), np.zeros(4)]
    durations = [0.05, 0.08, 0.3]
    singles = [
        _run(division, s, f, u, c, d, p, 60)
        for s, f, u, c, d, p in zip(states, footholds, forces, contacts, durations, plist)
    ]

    def stack(*xs):
        return jnp.stack([jnp.asarray(x, float) for x in xs])

    batch_division = jax.jit(jax.vmap(lambda *a: simulate_division(*a, n_substeps=60)))
    batched = batch_division(
        jax.tree_util.tree_map(stack, *states),
        stack(*footholds),
        stack(*forces),
        stack(*contacts),
        stack(*durations),
        jax.tree_util.tree_map(stack, *plist),
    )
    for k, single in enumerate(singles):
        one = jax.tree_util.tree_map(lambda x, k=k: x[k], batched)
        assert tree_allclose(one, single, atol=BATCH_TOL), k
    np.testing.assert_array_equal(batched.fallen, [False, False, True])
    np.testing.assert_array_equal(batched.reach_events, [0, 1, 0])
    # The zero-duration member (padding) is unchanged under vmap too.
    zero = batch_division(
        jax.tree_util.tree_map(stack, *states),
        stack(*footholds),
        stack(*forces),
        stack(*contacts),
        jnp.zeros(3),
        jax.tree_util.tree_map(stack, *plist),
    )
    assert tree_allclose(zero.state, jax.tree_util.tree_map(stack, *states))


def test_truth_state_constructor():
    state = _state(p=(1.0, 2.0, 3.0), euler=(0.3, -0.4, 2.0), v=(0.1, 0.2, 0.3), w=(0.4, 0.5, 0.6))
    np.testing.assert_allclose(state.rotation, euler_to_rot(jnp.array([0.3, -0.4, 2.0])), rtol=0, atol=1e-14)
    np.testing.assert_allclose(jnp.linalg.norm(state.q), 1.0, rtol=0, atol=1e-15)
    assert state.q.shape == (4,) and state.p.dtype == jnp.float64
    ints = truth_state([0, 0, 1], [0, 0, 0], [0, 0, 0], [0, 0, 0])
    assert all(jnp.issubdtype(x.dtype, jnp.floating) for x in ints)
    with pytest.raises(ValueError, match="p must have shape"):
        truth_state([0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0])
    with pytest.raises(ValueError, match="v must be finite"):
        truth_state([0, 0, 1], [0, 0, 0], [np.nan, 0, 0], [0, 0, 0])
