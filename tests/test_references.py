"""Reference policies (18)–(21) and desired states (SPEC §5)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmpc
from jaxmpc._gaits import GAITS, gait_table, horizon
from jaxmpc._references import desired_trajectory, reference_inputs

# Closed forms evaluated in float64: agreement to round-off.
EXACT = 1e-10

PARAMS = jaxmpc.Params()
G = 9.81


def _build(gait, phase=0, cmd=(0.0, 0.0, 0.0), x0=None, feet=None, yaw_d0=0.0):
    x0 = np.r_[0, 0, PARAMS.z0, np.zeros(9)] if x0 is None else x0
    feet = np.asarray(jaxmpc.hip_offsets(PARAMS)).copy() if feet is None else feet
    feet[:, 2] = 0.0
    return jaxmpc.build_problem(x0, feet, gait, phase, cmd, yaw_d0=yaw_d0)


def test_standing_reference():
    """Stand: footholds under the hips at z = 0, forces summing to m g."""
    p = _build("stand")
    hips = np.asarray(jaxmpc.hip_offsets(PARAMS))
    pref = np.asarray(p.pref)
    np.testing.assert_allclose(pref, np.broadcast_to(hips * [1, 1, 0], pref.shape), atol=EXACT)
    u = np.asarray(p.uref).reshape(-1, 4, 2, 3)
    np.testing.assert_allclose(u[..., 1, :].sum(axis=1), np.broadcast_to([0, 0, PARAMS.mass * G], (u.shape[0], 3)),
                               atol=EXACT)
    # r_ref: hip, z0 below the CoM.
    np.testing.assert_allclose(u[..., 0, :], np.broadcast_to(hips - [0, 0, PARAMS.z0], u[..., 0, :].shape), atol=EXACT)


@pytest.mark.parametrize("name", [n for n in GAITS if n != "stand"])
def test_vertical_impulse_balances_gravity(name):
    """Over one period the reference vertical impulse equals m g T_P (vertical impulse scaling [19])."""
    gait = GAITS[name]
    table = gait_table(gait)
    n = int(table.n_phases)
    impulse = 0.0
    for k in range(n):  # one period = every phase once, taken as horizon phase 0
        p = _build(name, phase=k, cmd=(1.0, 0.0, 0.0))
        hz = horizon(table, k, n_phases=gait.n_phases, divisions=4)
        first = np.asarray(hz.horizon_phase) == 0
        fz = np.asarray(p.uref).reshape(-1, 4, 2, 3)[first, :, 1, 2].sum(axis=1)
        impulse += float(np.sum(fz * np.asarray(p.dt)[first]))
    np.testing.assert_allclose(impulse, PARAMS.mass * G * gait.period, rtol=EXACT)


@pytest.mark.parametrize("rate", [1.0, -1.0])
def test_turning_force_is_centripetal(rate):
    """Turning: the period-averaged horizontal force is m v ψ̇ toward the turn centre."""
    v = 2.0
    gait = GAITS["bound"]
    p = _build("bound", cmd=(v, 0.0, rate))
    u = np.asarray(p.uref).reshape(-1, 4, 2, 3)
    dt = np.asarray(p.dt)
    yaw = np.asarray(p.psi_d)
    f_h = u[..., 1, :2].sum(axis=1)  # (T, 2)
    # Direction: perpendicular to the desired velocity, toward the centre (left for ψ̇ > 0).
    n_left = np.stack([-np.sin(yaw), np.cos(yaw)], -1)
    np.testing.assert_allclose(np.einsum("ti,ti->t", f_h, np.stack([np.cos(yaw), np.sin(yaw)], -1)), 0, atol=EXACT)
    lateral = np.einsum("ti,ti->t", f_h, n_left)
    assert np.all(np.sign(lateral) == np.sign(rate))
    # Average over the horizon (= one period for the bound, N = 2).
    np.testing.assert_allclose(np.sum(lateral * dt) / gait.period, PARAMS.mass * v * rate, rtol=EXACT)


@pytest.mark.parametrize("rate", [0.0, 0.7, -1.5])
def test_desired_trajectory_circular_arc(rate):
    """Desired positions follow the exact circle (or line) of the commanded motion."""
    T = 12
    dt = jnp.full(T, 0.05)
    vx, vy, yaw0 = 1.2, 0.3, 0.4
    cmd = jnp.tile(jnp.array([vx, vy, rate]), (T, 1))
    d = desired_trajectory(jnp.array([0.5, -0.2]), yaw0, cmd, dt, 0.45)
    t = np.arange(T + 1) * 0.05
    # Independent: integrate ṗ = R_z(ψ0 + ψ̇ t) v_B with a fine trapezoid rule.
    fine = np.linspace(0, t[-1], 240001)  # step 2.5 µs divides every node time
    yaw = yaw0 + rate * fine
    vel = np.stack([np.cos(yaw) * vx - np.sin(yaw) * vy, np.sin(yaw) * vx + np.cos(yaw) * vy], -1)
    pos = np.concatenate([np.zeros((1, 2)), np.cumsum(0.5 * (vel[1:] + vel[:-1]) * np.diff(fine)[:, None], 0)])
    idx = np.round(t / fine[-1] * (len(fine) - 1)).astype(int)
    np.testing.assert_allclose(np.asarray(d.position[:, :2]), pos[idx] + [0.5, -0.2], atol=1e-9)
    np.testing.assert_allclose(np.asarray(d.yaw), yaw0 + rate * t, atol=EXACT)
    np.testing.assert_allclose(np.asarray(d.xd[:, 2]), 0.45)
    np.testing.assert_allclose(np.asarray(d.xd[:, 11]), rate)
    speed = np.linalg.norm(np.asarray(d.velocity), axis=-1)
    np.testing.assert_allclose(speed, np.hypot(vx, vy), rtol=EXACT)


def test_time_varying_commands():
    """Per-stage commands (a ramp) are integrated stage by stage."""
    T = 8
    dt = jnp.full(T, 0.0625)
    ramp = jnp.stack([jnp.linspace(0.0, 0.7, T), jnp.zeros(T), jnp.zeros(T)], -1)
    d = desired_trajectory(jnp.zeros(2), 0.0, ramp, dt, 0.45)
    np.testing.assert_allclose(np.asarray(d.position[1:, 0]), np.cumsum(np.asarray(ramp[:, 0]) * 0.0625), atol=EXACT)
    np.testing.assert_allclose(np.asarray(d.velocity[:-1, 0]), np.asarray(ramp[:, 0]), atol=EXACT)


def test_raibert_capture_point_footstep():
    """Eq. (18) by hand for the trot's FR foot touching down now."""
    v_meas = np.array([0.8, -0.1, 0.0])
    x0 = np.r_[1.0, 2.0, PARAMS.z0, 0, 0, 0, v_meas, 0, 0, 0]
    p = _build("trot", cmd=(1.0, 0.0, 0.0), x0=x0)
    k = np.sqrt(PARAMS.z0 / G)
    expect = np.array([1.0 + 0.35 + 0.125 * 1.0 + k * (0.8 - 1.0), 2.0 - 0.1 + k * (-0.1), 0.0])
    np.testing.assert_allclose(np.asarray(p.pref)[0, 0], expect, atol=EXACT)
    # FL touches down a phase later, at the CoM moved by v_d T_S.
    expect_fl = np.array([1.25 + 0.35 + 0.125 + k * (-0.2), 2.0 + 0.1 + k * (-0.1), 0.0])
    np.testing.assert_allclose(np.asarray(p.pref)[4, 1], expect_fl, atol=EXACT)
    # r_ref follows the desired CoM, eqs. (19)–(20).
    r0 = np.asarray(p.uref)[:4, 0:3]
    np.testing.assert_allclose(r0[:, 0], expect[0] - (1.0 + np.arange(4) * 0.0625), atol=EXACT)


def test_fixed_foot_keeps_foothold():
    """A foot already down uses its current foothold as p_ref (SPEC §5)."""
    feet = np.asarray(jaxmpc.hip_offsets(PARAMS)).copy()
    feet[3] = [-0.3, 0.12, 0.0]
    p = _build("rotary_gallop", phase=1, feet=feet, cmd=(1.0, 0.0, 0.0))
    assert bool(p.fixed[3]) and not bool(p.fixed[2])
    pref = np.asarray(p.pref)
    np.testing.assert_allclose(pref[np.asarray(p.contact)[:, 3], 3], np.broadcast_to(feet[3], (4, 3)), atol=EXACT)


def test_reference_inputs_vmap():
    """The reference builder lifts over a batch of measured velocities."""
    table = gait_table("trot")
    hz = horizon(table, 0, n_phases=2, divisions=4)
    d = desired_trajectory(jnp.zeros(2), 0.0, jnp.tile(jnp.array([1.0, 0, 0]), (8, 1)), hz.dt, 0.45)
    hips = jaxmpc.hip_offsets(PARAMS)
    f = jax.vmap(lambda v: reference_inputs(hz, table, d, v, jnp.zeros((4, 3)), hips, 33.0, 0.45,
                                            jnp.array([0, 0, -9.81]))[0])
    vs = jnp.array([[0.5, 0, 0], [1.0, 0.2, 0]])
    out = f(vs)
    for i in range(2):
        single = reference_inputs(hz, table, d, vs[i], jnp.zeros((4, 3)), hips, 33.0, 0.45, jnp.array([0, 0, -9.81]))[0]
        np.testing.assert_allclose(np.asarray(out[i]), np.asarray(single), atol=EXACT)
