"""The PR-MPC problem builder, cost and constraints (SPEC §6–§7)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmpc
from jaxmpc._gaits import make_gait

# The reference was built in numpy float64 from the same formulas: agreement
# to round-off; 1e-9 is the bound.
BUILD_TOL = 1e-9
# IPOPT's solution satisfies its constraints to ~1e-14; the issue asks ≤ 1e-8.
VIOLATION_TOL = 1e-8
EXACT = 1e-11

REFERENCES = ["trot_v0.5_N2_K4", "bound_v1.0_N2_K4", "rotary_gallop_v1.0_N3_K4"]
PARAMS = jaxmpc.Params()


def rebuild(d):
    """Rebuild a reference problem from its own inputs (constants, gait, phase, state, commands)."""
    params = jaxmpc.Params(mass=float(d["m"]), inertia=d["inertia"], gravity=d["gravity"], lmax_mpc=float(d["lmax"]),
                           mu=float(d["mu"]), z0=float(d["z0"]), body_width=float(d["W"]), body_length=float(d["L"]))
    gait = make_gait(str(d["gait_name"]), float(d["gait_period"]), d["gait_offsets"], d["gait_stance"])
    weights = jaxmpc.Weights(Q=d["Q"], R=d["R"], QT=d["QT"])
    return jaxmpc.build_problem(d["x0"], d["footholds"], gait, int(d["phase_index"]), d["cmd"],
                                yaw_d0=float(d["psi_d"][0]), params=params, weights=weights,
                                n_phases=int(d["N"]), divisions=int(d["K"]))


@pytest.mark.parametrize("ref", REFERENCES)
def test_rebuilds_reference_problem(ref, reference):
    d = reference(ref)
    p = rebuild(d)
    for key in ("dt", "xd", "uref", "psi_d", "t_nodes", "hips"):
        np.testing.assert_allclose(np.asarray(getattr(p, key)), d[key], atol=BUILD_TOL, rtol=0, err_msg=key)
    np.testing.assert_array_equal(np.asarray(p.contact), d["contact"])
    np.testing.assert_array_equal(np.asarray(p.link), d["link"])
    np.testing.assert_array_equal(np.asarray(p.fixed), d["foothold_fixed"])
    np.testing.assert_allclose(np.asarray(p.pref), d["pref"], atol=BUILD_TOL, equal_nan=True)


@pytest.mark.parametrize("ref", REFERENCES)
def test_reference_solution_objective_and_feasibility(ref, reference):
    d = reference(ref)
    p = rebuild(d)
    X, U = jnp.asarray(d["sol_X"]), jnp.asarray(d["sol_U"])
    np.testing.assert_allclose(float(jaxmpc.objective(p, X, U)), float(d["sol_obj"]), rtol=1e-12)
    assert float(jaxmpc.max_violation(p, X, U)) <= VIOLATION_TOL


def _standing(gait="stand", phase=0):
    """A hand-built feasible point: at rest at z0, feet under the hips, m g/4 per foot."""
    hips = np.asarray(jaxmpc.hip_offsets(PARAMS))
    feet = hips * [1, 1, 0]
    x0 = np.r_[0, 0, PARAMS.z0, np.zeros(9)]
    p = jaxmpc.build_problem(x0, feet, gait, phase, (0.0, 0.0, 0.0))
    T = p.dt.shape[0]
    X = jnp.tile(jnp.asarray(x0), (T + 1, 1))
    r = hips - [0, 0, PARAMS.z0]
    f = np.tile([0, 0, PARAMS.mass * 9.81 / 4], (4, 1))
    U = jnp.tile(jnp.asarray(np.stack([r, f], 1).reshape(24)), (T, 1))
    return p, X, U


def test_constraints_vanish_at_feasible_point():
    p, X, U = _standing()
    eq = jaxmpc.equality_residuals(p, X, U)
    for name, value in eq._asdict().items():
        assert float(jnp.max(jnp.abs(value))) < EXACT, name
    ineq = jaxmpc.inequality_residuals(p, X, U)
    assert float(jnp.max(ineq.friction)) < 0 and float(jnp.max(ineq.reach)) < 0
    assert float(jaxmpc.max_violation(p, X, U)) < EXACT
    # Cost of this point: only the input regularisation away from u_ref (= this point) → 0.
    assert abs(float(jaxmpc.objective(p, X, U))) < EXACT


def test_constraints_violated_by_expected_amount():
    p, X, U = _standing()
    dt = float(p.dt[0])
    m = PARAMS.mass
    # (1) Push FR's force sideways by δ at stage 0: friction violated by δ − μ f_z,
    # the velocity defect of stage 0 is −Δt δ/m and the position defect −Δt²/2 δ/m.
    fz = m * 9.81 / 4
    delta = 40.0
    U1 = U.at[0, 3].set(delta)
    ineq = jaxmpc.inequality_residuals(p, X, U1)
    np.testing.assert_allclose(float(ineq.friction[0, 0, 0]), delta - PARAMS.mu * fz, rtol=EXACT)
    eq = jaxmpc.equality_residuals(p, X, U1)
    np.testing.assert_allclose(float(eq.dynamics[0, 6]), -dt * delta / m, rtol=EXACT)
    np.testing.assert_allclose(float(eq.dynamics[0, 0]), -0.5 * dt**2 * delta / m, rtol=EXACT)
    # Its torque about the CoM: r × f with r = FR hip at −z0, f = (δ, 0, 0).
    tau = np.cross(np.asarray(p.hips[0]) - [0, 0, PARAMS.z0], [delta, 0, 0]) / np.asarray(PARAMS.inertia)
    np.testing.assert_allclose(np.asarray(eq.dynamics[0, 9:12]), -dt * tau, rtol=1e-10, atol=EXACT)
    # (2) Lift HL's foot by 2 cm at stage 3: ground residual 0.02, continuity ±0.02.
    U2 = U.at[3, 20].add(0.02)
    eq = jaxmpc.equality_residuals(p, X, U2)
    np.testing.assert_allclose(float(eq.ground[3, 3]), 0.02, rtol=EXACT)
    np.testing.assert_allclose(float(eq.continuity[2, 3, 2]), 0.02, rtol=EXACT)
    np.testing.assert_allclose(float(eq.continuity[3, 3, 2]), -0.02, rtol=EXACT)
    # Stage 0 of a stand: every foot is already down, so moving one breaks its foothold.
    U3 = U.at[0, 0].add(0.05)
    eq = jaxmpc.equality_residuals(p, X, U3)
    np.testing.assert_allclose(float(eq.foothold[0, 0]), 0.05, rtol=EXACT)
    # (3) Reach: move FR 0.3 m forward: ‖(0.3, 0, −z0)‖ − l_max.
    U4 = U.at[5, 0].add(0.3)
    ineq = jaxmpc.inequality_residuals(p, X, U4)
    np.testing.assert_allclose(float(ineq.reach[5, 0]), np.hypot(0.3, PARAMS.z0) - PARAMS.lmax_mpc, rtol=1e-12)
    assert float(jaxmpc.max_violation(p, X, U4)) > 0.3
    # (4) Initial state: x̂_0 off by 0.1 rad in roll.
    eq = jaxmpc.equality_residuals(p, X.at[0, 3].add(0.1), U)
    np.testing.assert_allclose(float(eq.initial[3]), 0.1, rtol=EXACT)


def test_swing_force_and_padding_are_inert():
    """Swing forces are constrained to 0; padding stages change neither cost nor dynamics."""
    p = jaxmpc.build_problem(np.r_[0, 0, 0.45, 0, 0, 0, 1.0, 0, 0, 0, 0, 0], np.zeros((4, 3)), "bound_flight", 0,
                             (1.0, 0.0, 0.0))
    n = int(np.sum(np.asarray(p.dt) > 0))
    assert n < p.dt.shape[0]  # this horizon has padding
    X, U = jaxmpc.seed_guess(p)
    base = float(jaxmpc.objective(p, X, U))
    # Padding: inputs there do not act, states there are not costed except the terminal.
    U_pad = U.at[n:, :3].add(0.3)
    X_pad = X.at[n:-1].add(1.0)
    assert float(jaxmpc.objective(p, X_pad, U_pad)) == base
    defects = jaxmpc.dynamics_defects(p, X, U_pad)
    np.testing.assert_array_equal(np.asarray(defects[n:]), 0.0)
    # A swing foot's force shows up as a violation.
    swing = np.argwhere(~np.asarray(p.contact)[0])[0, 0]
    eq = jaxmpc.equality_residuals(p, X, U.at[0, 6 * swing + 5].set(7.0))
    assert float(eq.swing_force[0, swing, 2]) == 7.0


def test_seeds_of_table_iii():
    p = jaxmpc.scenario_problem("trot", 1.0, seed=1)
    for forces, feet in [(False, False), (True, False), (True, True)]:
        X, U = jaxmpc.seed_guess(p, forces=forces, footholds=feet)
        np.testing.assert_array_equal(np.asarray(X[0]), np.asarray(p.x0))
        np.testing.assert_array_equal(np.asarray(X[1:]), np.asarray(p.xd[1:]))
        u = np.asarray(U).reshape(-1, 4, 2, 3)
        ur = np.asarray(p.uref).reshape(-1, 4, 2, 3)
        np.testing.assert_array_equal(u[..., 1, :], ur[..., 1, :] if forces else 0.0)
        np.testing.assert_array_equal(u[..., 0, :], ur[..., 0, :] if feet else 0.0)


def test_builder_is_jittable_and_vmaps():
    """The traced builder runs under jit and vmap over phases and states (structure as data)."""
    table = jaxmpc.gait_table("rotary_gallop")

    def build(x0, phase):
        return jaxmpc.build_problem_traced(x0, jnp.zeros((4, 3)), table, phase, jnp.array([1.0, 0, 0]), 0.0,
                                           PARAMS, jaxmpc.Weights(), n_phases=3, divisions=4)

    x0 = jnp.tile(jnp.array([0, 0, 0.45, 0, 0, 0, 1.0, 0, 0, 0, 0, 0]), (3, 1)).at[:, 6].set(jnp.array([0.8, 1.0, 1.2]))
    batched = jax.jit(jax.vmap(build))(x0, jnp.array([0, 2, 5]))
    for i, ph in enumerate([0, 2, 5]):
        single = jaxmpc.build_problem(np.asarray(x0[i]), np.zeros((4, 3)), "rotary_gallop", ph, (1.0, 0, 0), yaw_d0=0.0)
        for a, b in zip(jax.tree_util.tree_leaves(single), jax.tree_util.tree_leaves(batched)):
            np.testing.assert_allclose(np.asarray(b)[i], np.asarray(a), atol=EXACT)


GOOD = dict(x0=np.r_[0, 0, 0.45, np.zeros(9)], footholds=np.zeros((4, 3)), gait="trot", phase_index=0,
            commands=(0.5, 0.0, 0.0))


@pytest.mark.parametrize(
    "change, match",
    [
        (dict(gait="canter"), "unknown gait"),
        (dict(x0=np.zeros(11)), "x0 must have shape"),
        (dict(x0=np.r_[np.nan, np.zeros(11)]), "x0 must be finite"),
        (dict(footholds=np.zeros((3, 3))), "footholds"),
        (dict(footholds=np.full((4, 3), np.inf)), "footholds"),
        (dict(commands=(0.5, 0.0)), "commands"),
        (dict(commands=(np.nan, 0.0, 0.0)), "commands"),
        (dict(phase_index=2), "phase_index"),
        (dict(phase_index=-1), "phase_index"),
    ],
)
def test_bad_input_raises_before_jit(change, match):
    args = dict(GOOD, **change)
    with pytest.raises(ValueError, match=match):
        jaxmpc.build_problem(args.pop("x0"), args.pop("footholds"), args.pop("gait"), **args)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(params=jaxmpc.Params(mass=-1.0)), "params.mass"),
        (dict(params=jaxmpc.Params(inertia=np.ones(2))), "params.inertia"),
        (dict(weights=jaxmpc.Weights(Q=np.ones(11))), "weights.Q"),
        (dict(weights=jaxmpc.Weights(R=-np.ones(24))), "weights.R"),
        (dict(divisions=0), "divisions"),
        (dict(n_phases=0), "n_phases"),
    ],
)
def test_bad_options_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        jaxmpc.build_problem(GOOD["x0"], GOOD["footholds"], "trot", 0, (0.5, 0, 0), **kwargs)


def test_validate_problem():
    """A Problem before solving: shapes with batch axes, finite, dt ≥ 0; optional fields unchecked."""
    from jaxmpc._problem import validate_problem

    p = jaxmpc.build_problem(GOOD["x0"], GOOD["footholds"], "trot", 0, (0.5, 0, 0))
    batch = jax.tree_util.tree_map(lambda *x: jnp.stack(x), p, p)
    bad = [
        ((1, 2), "problem must be a jaxmpc.Problem, got tuple"),
        (p._replace(dt=p.dt[:1]), r"problem.dt must have at least 2 stages, got shape \(1,\)"),
        (p._replace(x0=p.x0[:11]), r"problem.x0 must have shape \(12,\), got \(11,\)"),
        (p._replace(xd=p.xd.at[0, 0].set(jnp.nan)), r"problem.xd must be finite \(got NaN or inf\)"),
        (p._replace(mass=jnp.inf), "problem.mass must be finite"),
        (p._replace(dt=p.dt.at[0].set(-0.1)), "problem.dt must be non-negative"),
        (batch._replace(x0=p.x0), r"problem.x0 must have shape \(2, 12\), got \(12,\)"),
        (p._replace(x0=p.x0 + 0j), "problem.x0 must be real"),
    ]
    validate_problem(p)
    validate_problem(batch)
    validate_problem(p._replace(pref=jnp.full_like(p.pref, jnp.nan)))
    for problem, match in bad:
        with pytest.raises(ValueError, match=match):
            validate_problem(problem)
    with pytest.raises(ValueError, match="candidate.x0 must have shape"):
        validate_problem(p._replace(x0=p.x0[:11]), name="candidate")


def test_terminal_weight_follows_q_by_default():
    """SPEC §6: Q_T = Q.  ``Weights.QT = None`` (default) keeps it so when Q changes."""
    x0 = jnp.array([0.0, 0.0, 0.45] + [0.0] * 9)
    feet = jnp.zeros((4, 3))
    table_i = jaxmpc.Weights()
    assert table_i.QT is None
    p = jaxmpc.build_problem(x0, feet, "trot", weights=table_i)
    np.testing.assert_array_equal(np.asarray(p.QT), np.asarray(table_i.Q))
    q = np.asarray(table_i.Q).copy()
    q[4] = 100.0
    lowered = jaxmpc.build_problem(x0, feet, "trot", weights=jaxmpc.Weights(Q=q))
    np.testing.assert_array_equal(np.asarray(lowered.QT), q)
    own = np.ones(12)
    explicit = jaxmpc.build_problem(x0, feet, "trot", weights=jaxmpc.Weights(QT=own))
    np.testing.assert_array_equal(np.asarray(explicit.QT), own)
    # and the gradient with respect to Q includes the terminal cost
    X = p.xd.at[:, 2].add(0.01)
    U = p.uref

    def cost(qv):
        return jaxmpc.objective(p._replace(Q=qv, QT=qv), X, U)

    g = jax.grad(cost)(jnp.asarray(table_i.Q))
    assert float(g[2]) == pytest.approx(9 * 0.01**2)  # 8 stages + the terminal node
