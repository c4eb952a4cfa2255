"""Solution gradients of the solver (implicit differentiation at the solution) against central differences.

The gradient of the optimal *objective* is easy to get right (envelope
theorem); the gradient of the *solution* is not, where inequalities are
active: there the adjoint system carries barrier weights λ/s ~ λ²/μ.  So
every problem here has active friction (24) and reach (23) rows, counted by
multiplier, and the functional is a random linear one of the whole (X*, U*).
"""


import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmpc

# The bound at tolerance 1e-9.  Measured: worst relative error 2e-6 over these
# problems and directions, about the disagreement of central differences at steps
# 1e-5 and 1e-4 (each re-solve stops within the tolerance, not at the exact optimum).
GRAD_RTOL = 1e-4
TOL = 1e-9
# Relative step of the central differences (direction scaled by |parameter|).
FD_STEP = 1e-5
# Active: multiplier above this, per newton of f_s (friction) or per metre (reach).
ACTIVE = 1e-3

OPTIONS = jaxmpc.SolverOptions(max_slots=24, max_footholds=8, tol_violation=TOL, tol_stationarity=TOL,
                           tol_complementarity=TOL, max_iterations=80)

# (gait, speed, yaw rate, seed): each has active friction and active reach rows at its optimum.
ACTIVE_PROBLEMS = [("trot", 2.0, 0.5, 3), ("bound", 1.5, -0.5, 4), ("pace", 0.5, 1.0, 6), ("pronk", 2.0, 0.0, 9)]
# Problem data the docs say gradients flow to, besides the weights and the state.
MODEL_FIELDS = ("dt", "mu", "lmax", "inertia", "mass")
# A problem that converges, and a leg length (m) that makes its reach rows (23) infeasible.
FAST, SHORT_LEG = ("pace", 1.0, 0.0, 9), 0.05


def _functional(problem, c_x, c_u, options=OPTIONS):
    sol = jaxmpc.solve(problem, options)
    return jnp.sum(c_x * sol.X) + jnp.sum(c_u * sol.U)


@pytest.fixture(scope="module")
def compiled():
    value = jax.jit(_functional)
    grad = jax.jit(jax.grad(_functional, allow_int=True))
    solve = jax.jit(lambda p: jaxmpc.solve(p, OPTIONS))
    return value, grad, solve


def _directional_check(compiled, problem, fields, rng):
    """Implicit ⟨∇, v⟩ against a central difference along a random v over ``fields``; returns errors."""
    value, grad, _ = compiled
    T = problem.dt.shape[0]
    c_x = jnp.asarray(rng.normal(size=(T + 1, 12))) * 0.01
    c_u = jnp.asarray(rng.normal(size=(T, 24))) * 0.01
    g = grad(problem, c_x, c_u)
    errors = {}
    for name in fields:
        a = jnp.asarray(getattr(problem, name))
        floor = 1e-2 if name == "x0" else 0.0  # x0 has zero entries whose perturbation matters
        v = jnp.asarray(rng.normal(size=a.shape)) * (jnp.abs(a) + floor)
        plus = problem._replace(**{name: a + FD_STEP * v})
        minus = problem._replace(**{name: a - FD_STEP * v})
        fd = (float(value(plus, c_x, c_u)) - float(value(minus, c_x, c_u))) / (2 * FD_STEP)
        implicit = float(jnp.sum(getattr(g, name) * v))
        errors[name] = (implicit, fd)
    return errors


@pytest.mark.parametrize("case", ACTIVE_PROBLEMS, ids=[c[0] for c in ACTIVE_PROBLEMS])
def test_solution_gradient_with_active_constraints(case, compiled):
    """d(cᵀ(X*, U*))/d(Q, R, x0) equals central differences of re-solves where (23) and (24) are active."""
    gait, speed, yaw, seed = case
    p = jaxmpc.scenario_problem(gait, speed, yaw, seed=seed)
    sol = compiled[2](p)
    assert int(sol.status) == jaxmpc.Status.SUCCESS
    assert int(jnp.sum(sol.friction_multiplier > ACTIVE)) >= 1, "no active friction row"
    assert int(jnp.sum(sol.reach_multiplier > ACTIVE)) >= 1, "no active reach row"
    rng = np.random.default_rng(seed)
    for name, (implicit, fd) in _directional_check(compiled, p, ("Q", "R", "x0"), rng).items():
        assert implicit == pytest.approx(fd, rel=GRAD_RTOL), (gait, name, implicit, fd)


def test_solution_gradient_in_model_data(compiled):
    """Gradients w.r.t. step sizes, friction coefficient, leg length, inertia and mass, with active rows."""
    gait, speed, yaw, seed = ACTIVE_PROBLEMS[1]
    p = jaxmpc.scenario_problem(gait, speed, yaw, seed=seed)
    rng = np.random.default_rng(100)
    for name, (implicit, fd) in _directional_check(compiled, p, MODEL_FIELDS, rng).items():
        assert implicit == pytest.approx(fd, rel=GRAD_RTOL), (name, implicit, fd)


def test_gradient_of_unconverged_solve_is_zero_and_flagged(compiled):
    """A solve that cannot converge (legs too short for the commanded motion) reports a failure status
    and pulls back a zero gradient, through z* and through the rollout alike; nothing is NaN.
    (Per member under vmap: ``jnp.where`` on the member's own status.)"""
    value, grad, solve = compiled
    p = jaxmpc.scenario_problem(*FAST[:3], seed=FAST[3])
    short = p._replace(lmax=jnp.asarray(SHORT_LEG))
    T = p.dt.shape[0]
    c_x, c_u = jnp.full((T + 1, 12), 0.01), jnp.full((T, 24), 0.01)
    assert int(solve(short).status) != jaxmpc.Status.SUCCESS
    assert np.isfinite(float(value(short, c_x, c_u)))
    g_short, g_ok = grad(short, c_x, c_u), grad(p, c_x, c_u)
    for name in ("Q", "R", "x0", "dt", "mu", "lmax", "inertia"):
        assert np.all(np.isfinite(np.asarray(getattr(g_ok, name)))) and np.any(np.asarray(getattr(g_ok, name)) != 0)
        np.testing.assert_array_equal(np.asarray(getattr(g_short, name)), 0.0, err_msg=name)


# Bound problems whose active rows are stiffest (friction and reach active, up to 23
# iterations at TOL).  Measured at TOL: 7–23 iterations, all converged; before the
# Newton matrix's regularisation was made relative to the cost curvature alone, 7 of
# these 8 stopped at the 80-iteration cap at 1e-9 (stationarity up to 2.7e-5).
STIFF_BOUNDS = [(1.0, 0.0, 9), (2.0, 0.0, 9), (2.0, 0.5, 3), (1.5, -0.5, 4), (0.5, 1.0, 6), (1.0, 0.3, 1),
                (2.0, 0.0, 2), (1.0, 0.0, 5)]
STIFF_MAX_ITERATIONS = 30


def test_tight_tolerance_converges_with_active_rows(compiled):
    """At tolerance 1e-9 the Newton directions stay exact on active rows: every stiff bound converges."""
    for speed, yaw, seed in STIFF_BOUNDS:
        sol = compiled[2](jaxmpc.scenario_problem("bound", speed, yaw, seed=seed))
        assert int(sol.status) == jaxmpc.Status.SUCCESS, (speed, yaw, seed, int(sol.iterations))
        assert int(sol.iterations) <= STIFF_MAX_ITERATIONS
        assert float(sol.stationarity) <= TOL
