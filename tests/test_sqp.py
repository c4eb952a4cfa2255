"""The SQP mode (``SolverOptions(method="sqp")``) against the interior point and a duality certificate.

IPOPT's references: ``tests/test_solver.py::test_reference_optimum`` runs both methods.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmpc
from jaxmpc import _condensed, _interior_point, _layout, _rollout, _sqp

T8 = jaxmpc.SolverOptions(max_slots=16, max_footholds=4)
SQP8 = dataclasses.replace(T8, method="sqp")


def _problems(count, seed):
    rng = np.random.default_rng(seed)
    return [jaxmpc.scenario_problem("trot", rng.uniform(0, 2.0), rng.uniform(-1, 1),
                                    phase_index=int(rng.integers(2)), seed=seed + k) for k in range(count)]


def _stack(problems):
    return jax.tree_util.tree_map(lambda *a: None if a[0] is None else jnp.stack(a), *problems,
                                  is_leaf=lambda x: x is None)


@pytest.fixture(scope="module")
def both():
    """The interior point and SQP over the same batch of perturbed trot problems (one after another)."""
    problems = _stack(_problems(8, 300))
    ip = jaxmpc.solve_problem(problems, T8)
    sqp = jaxmpc.solve_problem(problems, SQP8)
    return problems, ip, sqp


def test_sqp_finds_the_interior_points_optimum(both):
    _, ip, sqp = both
    assert np.all(np.asarray(ip.status) == 0) and np.all(np.asarray(sqp.status) == 0), (ip.status, sqp.status)
    # Both stop at tolerance 1e-6 on stationarity: objectives agree far closer than that
    # (measured 3.5e-16 relative), the inputs to the tolerance's effect on them (7.5e-7).
    np.testing.assert_allclose(np.asarray(sqp.objective), np.asarray(ip.objective), rtol=1e-13)
    np.testing.assert_allclose(np.asarray(sqp.U), np.asarray(ip.U), atol=1e-5)
    assert float(jnp.max(sqp.stationarity)) <= 1e-6 and float(jnp.max(sqp.violation)) <= 1e-6
    assert float(jnp.max(sqp.complementarity)) <= 1e-6


@jax.jit
def _first_qp(p):
    """The first quadratic program of the SQP iteration from the case-D seed, and its solution."""
    lay = _layout.layout(p, 16, 4)
    z0 = _layout.encode(jaxmpc.Guess(p.xd.at[0].set(p.x0), p.uref), p, lay)
    state = _interior_point.initial_state(z0, p, lay)
    var_mask, con_mask = _layout.masks(lay)
    der = _condensed.derivatives(z0, state.lam, p, lay)
    hess, _ = _sqp._hessian(der, var_mask, _interior_point.proximal_weights(p, lay))
    qp = _sqp.QuadraticProgram(hess=hess, grad=der.grad_l - der.jac_g.T @ state.lam, g=der.g, jac=der.jac_g)
    d, _, lam, k, ok = _sqp.solve_qp(qp, state.s, state.lam, var_mask, con_mask, jnp.asarray(1.0),
                                     _layout.force_scale(p), T8, z0.dtype)
    return qp, d, lam, k, ok, var_mask, con_mask


@pytest.mark.parametrize("gait, speed, yaw_rate, phase, seed", [("trot", 2.5, 1.5, 0, 1), ("pronk", 2.5, 1.0, 0, 4)])
def test_quadratic_program_is_certified_optimal(gait, speed, yaw_rate, phase, seed):
    """One quadratic program of the SQP iteration (12 and 19 rows active), its optimality proved in numpy.

    For a convex quadratic program any ``λ ≥ 0`` bounds the optimum from below
    (weak duality): ``q* ≥ q(d) + λᵀ(g + J d) − ½ r_dᵀ H⁻¹ r_d`` with
    ``r_d = c + H d + Jᵀλ``.  So a feasible ``d`` is within that gap of the
    optimum, whatever solver produced it.  (SciPy's SLSQP, tried as the peer,
    stops 3e-6 to 1e-5 outside the constraints on these programs.)
    """
    p = jaxmpc.scenario_problem(gait, speed, yaw_rate, phase_index=phase, seed=seed)
    qp, d, lam, k, ok, var_mask, con_mask = _first_qp(p)
    assert bool(ok) and int(k) < T8.qp_iterations

    vm, cm = np.asarray(var_mask), np.asarray(con_mask)
    H = np.asarray(qp.hess)[np.ix_(vm, vm)]
    c = np.asarray(qp.grad)[vm]
    J = np.asarray(qp.jac)[np.ix_(cm, vm)]
    g = np.asarray(qp.g)[cm]
    x, y = np.asarray(d)[vm], np.asarray(lam)[cm]
    assert np.linalg.eigvalsh(H).min() > 0  # convex
    rows = g + J @ x
    assert np.max(rows) <= 1e-10 and np.all(y >= 0)
    assert np.sum(rows > -1e-8) >= 12  # the certificate covers an active set, not an interior point
    q = c @ x + 0.5 * x @ H @ x
    r = c + H @ x + J.T @ y
    gap = -y @ rows + 0.5 * r @ np.linalg.solve(H, r)
    # Measured 4e-12 and 1.2e-11 relative (80 rows at the barrier floor 1e-8 each).
    assert 0 <= gap <= 1e-10 * abs(q), (gap, q)


def test_real_time_iteration_is_one_quadratic_program():
    """``max_iterations=1``: one quadratic program from the guess, honestly reported as not converged."""
    p = _problems(1, 500)[0]
    solve = jax.jit(lambda pp, gg, opts: jaxmpc.solve(pp, opts, gg), static_argnums=2)
    rti = dataclasses.replace(SQP8, max_iterations=1)
    seed = jaxmpc.Guess(p.xd.at[0].set(p.x0), p.uref)  # case D, solve's default
    full = solve(p, seed, SQP8)
    cold = solve(p, seed, rti)
    assert int(full.status) == jaxmpc.Status.SUCCESS
    assert int(cold.iterations) == 1 and int(cold.status) == jaxmpc.Status.MAX_ITERATIONS
    # From a cold start one step already removes most of the cost's excess over the optimum.
    lay = _layout.layout(p, 16, 4)
    start = float(jax.jit(lambda g, q: _rollout.cost(_layout.encode(g, q, lay), q, lay))(seed, p))  # one program
    assert float(cold.objective - full.objective) < 0.2 * (start - float(full.objective))
    # From the solution itself the one step stays there and finds it converged.
    warm = solve(p, jaxmpc.Guess(full.X, full.U), rti)
    assert int(warm.status) == jaxmpc.Status.SUCCESS
    np.testing.assert_allclose(float(warm.objective), float(full.objective), rtol=1e-10)


def test_sqp_gradient_is_the_interior_points():
    """Differentiated at the solution: the same solution map, so the same gradient."""
    p = _problems(1, 600)[0]
    tight = dict(tol_stationarity=1e-10, tol_complementarity=1e-10, tol_violation=1e-10)

    def loss(Q, opts):
        sol = jaxmpc.solve(p._replace(Q=Q), opts)
        return sol.objective + 0.01 * jnp.sum(sol.U[0, 3:6] ** 2)

    g_ip = jax.jit(jax.grad(lambda Q: loss(Q, dataclasses.replace(T8, **tight))))(p.Q)
    g_sqp = jax.jit(jax.grad(lambda Q: loss(Q, dataclasses.replace(SQP8, **tight))))(p.Q)
    np.testing.assert_allclose(np.asarray(g_sqp), np.asarray(g_ip), rtol=1e-6,
                               atol=1e-9 * float(jnp.max(jnp.abs(g_ip))))


@pytest.mark.parametrize("kwargs, word", [
    (dict(method="newton"), "method"),
    (dict(method="sqp", unrolled=True), "unrolled"),
    (dict(qp_iterations=0), "qp_iterations"),
    (dict(max_iterations=-1), "max_iterations"),
    (dict(max_iterations=2.5), "max_iterations"),
])
def test_bad_solver_options_are_rejected(kwargs, word):
    with pytest.raises(ValueError, match=word):
        jaxmpc.SolverOptions(**kwargs)


@pytest.mark.parametrize("seed", ["warm", "cycle"])
def test_real_time_iteration_recovers_from_the_paper_push(seed):
    """The closed loop with one quadratic program per phase, warm from the shifted plan or from one gait cycle
    earlier (Sec. IV-C's push)."""
    push = (-23.1, 8.25, 0.0)  # N s
    scenario = jaxmpc.standing_start("trot", 0.5, pushes=jaxmpc.make_pushes([1.0], [push]))
    config = jaxmpc.LoopConfig(duration=3.0, seed=seed, on_failure="iterate",
                               solver=jaxmpc.SolverOptions(method="sqp", max_iterations=1))
    rollout = jaxmpc.simulate(scenario, config)
    s = jaxmpc.summary(rollout)
    assert not s["fallen"]
    log = rollout.log
    assert np.all(np.asarray(log.iterations)[np.asarray(log.running)] == 1)
    assert np.max(np.abs(np.asarray(log.push))) > 20  # the push was applied
    # The bound of the interior point's loop (tests/test_closed_loop.py::test_push_recovers):
    # back to the commanded 0.5 m/s within 0.05 m/s at the phase starts after 2.5 s.
    t = np.asarray(log.time)
    speeds = np.asarray(log.measured)[(t >= 2.5) & np.asarray(log.running), 6]
    assert speeds.size and np.all(np.abs(speeds - 0.5) <= 0.05), speeds
    if seed == "cycle":
        # No solve converges in one iteration here, yet a phase from the second gait cycle on starts from the
        # iterate the same phase ran one cycle earlier (on_failure="iterate": the solver's plan ran), moved to
        # the new measurement, wherever that starts no worse than case D; the replay that time_solves uses
        # rebuilds those seeds.
        from jaxmpc._experiments import _replay_jit, prepare
        from jaxmpc._seeds import moved_plan, reference_plan
        from jaxmpc._solver import seed_objective

        assert not np.any(np.asarray(log.status) == jaxmpc.Status.SUCCESS)
        sc, cfg = prepare(scenario, config, batched=False)
        problems, seeds = _replay_jit(sc, log, config=cfg)
        # Solved from the replayed seeds, the loop's plans come back: the loop started from those seeds too.
        again = jax.jit(lambda P, G: jax.lax.map(lambda a: jaxmpc.solve(a[0], cfg.solver, a[1]), (P, G)))(problems,
                                                                                                          seeds)
        np.testing.assert_allclose(again.U, log.plan_U, rtol=0, atol=1e-9)
        origin = lambda x: jnp.asarray(x)[jnp.array([0, 1, 5])]  # noqa: E731
        chosen = []
        objective = jax.jit(lambda p, g: seed_objective(p, cfg.solver, g))
        for i in range(2, int(np.sum(np.asarray(log.running)))):
            problem = jax.tree_util.tree_map(lambda a: a[i], problems)
            then = jaxmpc.Guess(X=log.plan_X[i - 2], U=log.plan_U[i - 2])
            moved = moved_plan(then, origin(log.measured[i - 2]), origin(log.measured[i]))
            ref = reference_plan(problem)
            chosen.append(bool(objective(problem, moved) <= objective(problem, ref)))
            if chosen[-1]:
                np.testing.assert_allclose(seeds.U[i], moved.U, rtol=0, atol=1e-12)
                np.testing.assert_array_equal(seeds.reach_multiplier[i], log.plan_reach_multiplier[i - 2])
            else:
                np.testing.assert_array_equal(seeds.U[i], ref.U)
                assert np.all(np.isnan(seeds.reach_multiplier[i]))
        assert 0 < sum(chosen) < len(chosen)  # both kinds of start are checked (measured: 3 of 10 moved)
