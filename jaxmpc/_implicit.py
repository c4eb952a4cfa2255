"""Implicit differentiation of the solution map ``problem → z*`` at the converged point.

At a solution the cotangent is pulled back through the linearised KKT
conditions (:func:`_adjoint`): ``−(∂θ∇L)ᵀ w − (∂θ g)ᵀ y``.  Active
constraints enter through ``λ/s → ∞``, inactive ones through ``λ/s → 0``.
Gradients then flow through the rollout ``z* → (X, U)``.  A solve that did
not converge has no solution map: its cotangent is zero (its status says so).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxmpc import _linalg
from jaxmpc._compaction import run_queue
from jaxmpc._condensed import Derivatives, derivatives
from jaxmpc._interior_point import State, barrier, padding_diagonal, run
from jaxmpc._layout import Layout, masks
from jaxmpc._problem import Problem
from jaxmpc._rollout import constraints, cost, friction, reach
from jaxmpc._solver_types import SolverOptions, Status
from jaxmpc._sqp import run_sqp

__all__ = ["converged", "solve_implicit", "solve_implicit_queue"]


@functools.partial(jax.custom_vjp, nondiff_argnums=(0,))
def solve_implicit(options: SolverOptions, z0, problem: Problem, lay: Layout, lam0) -> State:
    """:func:`jaxmpc._interior_point.run` (or :func:`jaxmpc._sqp.run_sqp`), reverse-differentiated at its solution.

    Not through its iterations: the solution map is the same whichever method found the solution
    (and from whichever start: ``z0`` and the warm multipliers ``lam0``, or ``None``, get no cotangent).
    """
    return _run(z0, problem, lay, options, lam0)


def _run(z0, problem, lay, options: SolverOptions, lam0) -> State:
    method = run_sqp if options.method == "sqp" else run
    return method(z0, problem, lay, options, lam0)


def _fwd(options, z0, problem, lay, lam0):
    state = _run(z0, problem, lay, options, lam0)
    return state, (state, problem, lay)


# The adjoint's barrier weights λ/s are capped at this multiple of the largest cost
# curvature per unit row norm: on an active row λ/s grows as λ²/μ (1e17 at μ = 1e-10),
# and added to ∇²L it would round the cost curvature to nothing.  The capped matrix is
# only a preconditioner: the refinement steps below solve the uncapped system, each
# shrinking the error by about n / cap.
_ADJOINT_CAP = 1e6
_ADJOINT_REFINEMENTS = 4


class _Adjoint(NamedTuple):
    w: jnp.ndarray  # (n,) adjoint of the free variables
    y: jnp.ndarray  # (m,) adjoint of the inequality multipliers


def _adjoint(der: Derivatives, s, lam, var_mask, rhs) -> _Adjoint:
    """Solve the linearised KKT system ``[[∇²L, J_gᵀ], [J_g, −diag(s/λ)]] (w, y) = (rhs, 0)``.

    It is the derivative of the conditions ``∇L = 0``, ``g + s = 0``, ``sλ = μ``
    at the solution (``dλ = (λ/s)(J_g dz + ∂g)``); eliminating ``y`` gives the
    Newton matrix ``∇²L + J_gᵀ diag(λ/s) J_g``, whose active rows are far too
    stiff to factorise with the cost curvature beside them.  So the matrix is
    factorised with λ/s capped (``_ADJOINT_CAP``) and the two-block system is
    solved by iterative refinement, its residual evaluated in factored form
    (``J_gᵀ y``, ``J_g w − (s/λ) y``: no stiff sums).
    """
    jac = der.jac_g
    D = lam / s
    E = jnp.where(lam > 0, s / jnp.where(lam > 0, lam, 1.0), 0.0)  # 1/D; rows with λ = 0 keep y = 0
    curvature = jnp.maximum(1.0, jnp.max(jnp.abs(jnp.diag(der.hess_gn))))
    rows = jnp.sum(jac**2, axis=1)
    d_cap = jnp.minimum(D, _ADJOINT_CAP * curvature / jnp.where(rows > 0, rows, 1.0))
    factor = _linalg.factor(der.hess_l + padding_diagonal(var_mask) + barrier(jac, d_cap, var_mask.shape[0]))

    def precondition(r_w, r_y):  # [[∇²L, Jᵀ], [J, −1/d_cap]]⁻¹ (r_w, r_y)
        w = _linalg.solve(factor, r_w + jac.T @ (d_cap * r_y))
        return _Adjoint(w=w, y=d_cap * (jac @ w - r_y))

    x = precondition(rhs, jnp.zeros_like(s))
    for _ in range(_ADJOINT_REFINEMENTS):
        r_w = rhs - der.hess_l @ x.w - jac.T @ x.y - jnp.where(var_mask, 0.0, x.w)
        r_y = -(jac @ x.w - E * x.y)
        dx = precondition(r_w, r_y)
        x = _Adjoint(w=x.w + dx.w, y=x.y + dx.y)
    return x


def converged(state: State, lay: Layout):
    """A solve with a solution map to differentiate: converged, and its layout held every slot."""
    return (state.status == Status.SUCCESS) & ~lay.overflow


def _bwd(options, res, cot):
    del options
    return None, _problem_cotangent(*res, cot.z), None, None


def _problem_cotangent(state: State, problem: Problem, lay: Layout, cot_z):
    """Cotangent of the problem data: ``−(∂θ∇L)ᵀ w − (∂θ g)ᵀ y`` with ``(w, y)`` of :func:`_adjoint`.

    Zero where the solve did not converge (its status says so) or the KKT
    matrix is singular there: a batch's gradient is never NaN.
    """
    z, s, lam = state.z, state.s, state.lam
    var_mask, _ = masks(lay)
    der = derivatives(z, lam, problem, lay)
    # The KKT matrix itself: the proximal term only steers iterates (an R = 0 problem
    # has no unique solution to differentiate).
    adj = _adjoint(der, s, lam, var_mask, jnp.where(var_mask, cot_z, 0.0))
    S = lay.slot_stage.shape[0]

    def conditions(prob):
        def lagrangian(zz):
            return cost(zz, prob, lay) + jnp.dot(lam[: 4 * S], friction(zz, prob, lay)) + jnp.dot(
                lam[4 * S:], reach(zz, prob, lay))

        return jax.grad(lagrangian)(z), constraints(z, prob, lay)

    _, vjp = jax.vjp(conditions, problem)
    (p_bar,) = vjp((-adj.w, -adj.y))
    usable = converged(state, lay) & jnp.all(jnp.isfinite(adj.w)) & jnp.all(jnp.isfinite(adj.y))
    p_bar = jax.tree_util.tree_map(
        lambda x, t: None if x is None else (jnp.where(usable, x, jnp.zeros_like(x))
                                             if jnp.issubdtype(t.dtype, jnp.inexact) else None),
        p_bar, problem, is_leaf=lambda x: x is None)
    return p_bar


solve_implicit.defvjp(_fwd, _bwd)


@functools.partial(jax.custom_vjp, nondiff_argnums=(0, 1))
def solve_implicit_queue(options: SolverOptions, slots: int, z0, problem: Problem, lay: Layout, active,
                         lam0) -> State:
    """:func:`jaxmpc._compaction.run_queue` over a batch, reverse-differentiated at each member's solution.

    The solution map of a member does not depend on how its iterates were
    scheduled, so the backward pass is :func:`solve_implicit`'s, vmapped.
    """
    return run_queue(z0, problem, lay, options, slots, active, lam0=lam0)


def _fwd_queue(options, slots, z0, problem, lay, active, lam0):
    state = run_queue(z0, problem, lay, options, slots, active, lam0=lam0)
    return state, (state, problem, lay)


def _bwd_queue(options, slots, res, cot):
    del options, slots
    p_bar = jax.vmap(_problem_cotangent)(*res, cot.z)
    return None, p_bar, None, None, None


solve_implicit_queue.defvjp(_fwd_queue, _bwd_queue)
