"""Sequential quadratic programming on the reformulated problem, each quadratic program by an interior point.

One SQP iteration at ``(z, λ)`` evaluates the condensed derivatives once
(:func:`jaxmpc._condensed.derivatives`: the rollout of (9), sensitivities,
costates and both Hessians, the expensive part of an interior-point
iteration) and solves the quadratic model

    min_d  ∇fᵀ d + ½ dᵀ H d   s.t.   g + J_g d ≤ 0

of (11) with friction (24) (linear, so exact) and reach (23) (linearised),
by the primal-dual interior point of :mod:`jaxmpc._interior_point`
(Mehrotra predictor–corrector) whose iterations reuse ``H`` and ``J_g``: each
costs a Newton matrix ``H + J_gᵀ diag(λ/s) J_g`` and its Cholesky, not a new
evaluation of the problem.  The step along ``d`` (and to the program's slacks
and multipliers) is accepted by the interior point's one-point filter on the
objective, from the full step down.

``H`` is the exact Lagrangian Hessian with the proximal term of
:func:`jaxmpc._interior_point.proximal_weights` where that is positive
definite, else the damped Gauss–Newton matrix (positive definite by
construction): the quadratic program is convex either way.

``max_iterations = 1`` is the real-time iteration of a closed loop: one
quadratic program from the shifted previous plan per control step.  The
stopping tests are those of the interior point, measured at the start of each
iteration (so an iterate is only ever reported converged after its own
evaluation).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from jaxmpc import _linalg
from jaxmpc._condensed import Derivatives, derivatives
# The line search's constants, the damping and the regularisation are the interior point's
# (one filter, one set of numbers).
from jaxmpc._interior_point import (_ARMIJO, _BACKTRACK, _FILTER_MARGIN, _GN_DAMPING, _LINE_SEARCH_STEPS,
                                    _REGULARISATION, _ROUND_OFF, _THETA_MIN, State, advance, barrier, first_acceptable,
                                    initial_state, padding_diagonal, predictor_corrector, proximal_weights)
from jaxmpc._layout import Layout, force_scale, masks, row_units
from jaxmpc._problem import Problem
from jaxmpc._rollout import cost_and_constraints
from jaxmpc._solver_types import SolverOptions
from jaxmpc._stopping import measures

__all__ = ["QuadraticProgram", "run_sqp", "solve_qp"]

# Each quadratic program is solved to this fraction of the problem's tolerances, so that
# its error does not decide when the SQP iteration stops.
_QP_ACCURACY = 0.1
# Slacks and multipliers a quadratic program starts from are at least this (scaled units):
# the previous program's, moved off the boundary enough for the interior point to move.
_QP_WARM_FLOOR = 1e-3
# The barrier target never goes below this fraction of the program's complementarity tolerance.
_MU_FLOOR = 0.1
# Cold-start multipliers of every row (the interior point starts larger ones): the first
# program's Hessian is the Lagrangian's at them, and the reach rows' curvature is weighted
# by λ, so multipliers of a solution's size on rows that turn out inactive would bend the
# first step (from a primal solution, one program would no longer stay there).
_COLD_MULTIPLIER = 1.0


class QuadraticProgram(NamedTuple):
    """The quadratic model at an iterate: ``min ∇fᵀd + ½ dᵀHd s.t. g + J d + s = 0, s ≥ 0``."""

    hess: jnp.ndarray  # (n, n) H, positive definite on the real variables
    grad: jnp.ndarray  # (n,) ∇f
    g: jnp.ndarray  # (m,) constraint values at the iterate
    jac: jnp.ndarray  # (m, n) J_g


class _QPState(NamedTuple):
    d: jnp.ndarray  # (n,) step
    s: jnp.ndarray  # (m,) slacks
    lam: jnp.ndarray  # (m,) multipliers
    k: jnp.ndarray  # () int32 iterations
    done: jnp.ndarray  # () bool


def solve_qp(qp: QuadraticProgram, s0, lam0, var_mask, con_mask, scale, fs, options: SolverOptions, dtype):
    """``(d, s, λ, iterations, converged)`` of the quadratic program by Mehrotra's predictor–corrector.

    ``scale`` is the problem's stationarity scale and ``fs`` the force scale,
    so that the program is solved to ``_QP_ACCURACY`` of the problem's own
    tolerances.
    """
    n = qp.hess.shape[0]
    tol_v, tol_s, tol_c = (_QP_ACCURACY * t for t in options.tolerances(dtype))
    m = jnp.maximum(jnp.sum(con_mask), 1)
    S = con_mask.shape[0] // 5
    si = row_units(fs, S)
    base = qp.hess + padding_diagonal(var_mask)
    base = base + _REGULARISATION * jnp.diag(jnp.abs(jnp.diag(base)) + 1.0)  # as the interior point's
    jac = qp.jac

    def residuals(st: _QPState):
        """``(r_d, r_p, μ, solved)``: dual and primal residuals, complementarity, and the three within tolerance."""
        r_d = jnp.where(var_mask, qp.grad + qp.hess @ st.d + jac.T @ st.lam, 0.0)
        r_p = jnp.where(con_mask, qp.g + jac @ st.d + st.s, 0.0)
        mu = jnp.sum(jnp.where(con_mask, st.s * st.lam, 0.0)) / m
        solved = (jnp.max(jnp.abs(r_d)) <= tol_s * scale) & (jnp.max(jnp.abs(r_p) * si) <= tol_v) & (mu <= tol_c)
        return r_d, r_p, mu, solved

    def body(st: _QPState) -> _QPState:
        r_d, r_p, mu, ok = residuals(st)
        s, lam = st.s, st.lam
        fac = _linalg.factor(base + barrier(jac, lam / s, n))

        def newton(r_c):
            dd = _linalg.solve(fac, -r_d - jac.T @ ((lam * r_p - r_c) / s))
            ds = -r_p - jac @ dd
            return dd, ds, (-r_c - lam * ds) / s

        step = predictor_corrector(newton, s, lam, con_mask, m, mu, _MU_FLOOR * tol_c, options.step_fraction)
        new = _QPState(d=st.d + step.primal_step * step.dz, s=jnp.where(con_mask, s + step.primal_step * step.ds, 1.0),
                       lam=jnp.where(con_mask, lam + step.dual_step * step.dl, 0.0), k=st.k + 1, done=st.done)
        finite = jnp.all(jnp.isfinite(new.d)) & jnp.all(jnp.isfinite(new.s)) & jnp.all(jnp.isfinite(new.lam))
        stop = ok | ~finite
        keep = lambda a, b: jnp.where(stop, b, a)  # noqa: E731
        return _QPState(d=keep(new.d, st.d), s=keep(new.s, s), lam=keep(new.lam, lam),
                        k=jnp.where(stop, st.k, new.k), done=stop | (new.k >= options.qp_iterations))

    start = _QPState(d=jnp.zeros(n, dtype), s=s0, lam=lam0, k=jnp.zeros((), jnp.int32), done=jnp.asarray(False))
    out = lax.while_loop(lambda st: ~st.done, body, start)
    return out.d, out.s, out.lam, out.k, residuals(out)[3]


def _hessian(der: Derivatives, var_mask, prox):
    """The exact Hessian with the proximal term where it is positive definite, else damped Gauss–Newton."""
    exact = der.hess_l + jnp.diag(prox)
    trial = _linalg.factor(exact + padding_diagonal(var_mask))
    exact_ok = jnp.all(jnp.isfinite(trial.L))
    return jnp.where(exact_ok, exact, der.hess_gn + _GN_DAMPING * jnp.diag(var_mask.astype(exact.dtype))), exact_ok


def _measured(state: State, problem: Problem, lay: Layout, options: SolverOptions):
    """The derivatives and the stopping tests at the iterate.

    Complementarity of the problem itself: λ against the constraint values (the
    carried slacks are the last quadratic program's, of the linearised rows).
    """
    der = derivatives(state.z, state.lam, problem, lay)
    return der, measures(der, state.lam * jnp.maximum(-der.g, 0.0), state.lam, state, problem, lay, options)


def _last(state: State, problem: Problem, lay: Layout, options: SolverOptions) -> State:
    """At the cap: only the stopping tests (XLA drops the Hessians, which nothing here uses)."""
    _, meas = _measured(state, problem, lay, options)
    return advance(state, meas, state.z, state.s, state.lam, options.max_iterations)


def _sqp_step(state: State, problem: Problem, lay: Layout, options: SolverOptions, prox) -> State:
    """One SQP iteration: derivatives, stopping tests, the quadratic program and the full step."""
    z, s, lam = state.z, state.s, state.lam
    var_mask, con_mask = masks(lay)
    der, meas = _measured(state, problem, lay, options)
    hess, exact = _hessian(der, var_mask, prox)
    qp = QuadraticProgram(hess=hess, grad=meas.grad_f, g=der.g, jac=der.jac_g)
    floor = jnp.where(state.k == 0, 0.0, _QP_WARM_FLOOR)  # the first program starts from run's central point
    s0 = jnp.where(con_mask, jnp.maximum(s, floor), 1.0)
    lam0 = jnp.where(con_mask, jnp.maximum(lam, floor), 0.0)
    d, s_new, lam_new, qp_k, qp_ok = solve_qp(qp, s0, lam0, var_mask, con_mask, meas.scale, force_scale(problem),
                                              options, z.dtype)
    if options.verbose:
        jax.debug.print("sqp {k:2d}  f {f:.9e}  viol {v:.2e}  stat {st:.2e}  comp {c:.2e}  qp {q:2d} {ok}  exact {h}",
                        k=state.k, f=der.f, v=meas.violation, st=meas.stationarity, c=meas.complementarity, q=qp_k,
                        ok=qp_ok, h=exact)
    alpha = _step_length(der, qp.grad, z, d, con_mask, problem, lay)
    return advance(state, meas, z + alpha * d, s + alpha * (s_new - s), lam + alpha * (lam_new - lam),
                   options.max_iterations)


def _step_length(der: Derivatives, grad_f, z, d, con_mask, problem: Problem, lay: Layout):
    """The longest of 1, ½, … (``_LINE_SEARCH_STEPS``) that the one-point filter of the interior point accepts.

    With ``θ = ‖max(g, 0)‖₁`` and the objective f (no barrier: the quadratic
    program holds the inequalities): from a nearly feasible point along a
    descent direction the Armijo test on f, else a decrease of θ or of f.  From
    a feasible point the step is a descent direction (``d = 0`` is feasible
    for the quadratic program, so ``∇fᵀd ≤ −½ dᵀHd``).  Without it a full
    step far from the solution (after a push) can undo the progress.
    """
    theta0 = jnp.sum(jnp.where(con_mask, jnp.maximum(der.g, 0.0), 0.0))
    slope = grad_f @ d
    feasible = theta0 <= _THETA_MIN

    def acceptable(a):
        f_a, g_a = cost_and_constraints(z + a * d, problem, lay)
        theta_a = jnp.sum(jnp.where(con_mask, jnp.maximum(g_a, 0.0), 0.0))
        armijo = (f_a <= der.f + _ARMIJO * a * jnp.minimum(slope, 0.0)
                  + _ROUND_OFF * jnp.finfo(der.f.dtype).eps * jnp.abs(der.f))
        lenient = (theta_a <= (1 - _FILTER_MARGIN) * theta0) | (f_a <= der.f - _FILTER_MARGIN * theta0)
        return jnp.where(feasible & (slope < 0), armijo, lenient | armijo) & jnp.isfinite(f_a)

    alphas = _BACKTRACK ** jnp.arange(_LINE_SEARCH_STEPS, dtype=z.dtype)
    return alphas[first_acceptable(acceptable, alphas)]


def run_sqp(z0, problem: Problem, lay: Layout, options: SolverOptions, lam0=None) -> State:
    """SQP from ``z0`` (and ``lam0``, as the interior point's :func:`initial_state`) until the stopping tests
    hold or ``max_iterations`` quadratic programs (bounded loop)."""
    state = initial_state(z0, problem, lay, lam0, cold=(_COLD_MULTIPLIER, _COLD_MULTIPLIER))
    prox = proximal_weights(problem, lay)

    def body(st):
        # One problem at a time (lax.map, the CPU's batches) the branch is real: the
        # evaluation at the cap, which only decides the status, skips the Hessians and
        # the quadratic program.  (Under vmap both branches run.)
        return lax.cond(st.k >= options.max_iterations, lambda x: _last(x, problem, lay, options),
                        lambda x: _sqp_step(x, problem, lay, options, prox), st)

    return lax.while_loop(lambda st: ~st.done, body, state)
