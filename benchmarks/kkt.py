"""One external KKT check of a candidate solution, applied identically to every solver.

The NLP is the full one in the paper's variables ``w = (X.ravel(), U.ravel())``
(SPEC §7): cost :func:`jaxmpc.objective`, equalities
:func:`jaxmpc.equality_residuals` (initial state, dynamics, ground,
continuity, kept footholds, swing forces) and inequalities
:func:`jaxmpc.inequality_residuals` (friction, reach), masked rows dropped.
Nothing of a solver's own bookkeeping (slacks, multipliers, reduced
variables, status) is read: a point is judged by the problem alone.

* violation: :func:`jaxmpc.max_violation`, SI units (m, N);
* stationarity: least-squares multiplier estimate
  ``min ‖∇f + J_eqᵀ λ_eq + J_actᵀ λ_act‖₂`` over free ``λ_eq`` and
  ``λ_act ≥ 0`` (bounded least squares) for the inequalities within
  :data:`ACTIVE_TOL` of their bound, reported as the ∞-norm of that residual
  divided by ``max(1, ‖∇f(w)‖∞, ‖∇f(w_seed)‖∞ / 100)`` with ``w_seed`` the
  case-D seed — the scaling of ``SolverOptions.tol_stationarity`` (there the
  start point; here always the case-D seed, whatever the solver started from);
* converged: violation ≤ :data:`VIOL_TOL` and stationarity ≤ :data:`STAT_TOL`.

:func:`second_order` adds a second-order sufficient check: the Hessian of the
Lagrangian (those multipliers) reduced to the null space of the equality
Jacobian and of the strongly active inequalities is positive definite.

Evaluated in float64 whatever the candidate's dtype.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import numpy as np

__all__ = ["ACTIVE_TOL", "STAT_TOL", "VIOL_TOL", "KKT", "SecondOrder", "check", "check_many", "second_order"]

VIOL_TOL = 1e-6  # SI units (m, N)
STAT_TOL = 1e-6  # scaled as SolverOptions.tol_stationarity
ACTIVE_TOL = 1e-4  # an inequality is active when g ≥ −ACTIVE_TOL (friction in units of f_s = m‖g‖/4, reach in m)
STRONG_TOL = 1e-8  # strongly active: multiplier above this times the gradient scale


class KKT(NamedTuple):
    """Result of :func:`check`.

    Attributes:
        violation: max constraint violation, SI units.
        stationarity: scaled stationarity (see the module docstring).
        converged: ``violation ≤ VIOL_TOL and stationarity ≤ STAT_TOL``.
        objective: cost (11) at the point.
        active: number of inequalities taken as active.
    """

    violation: float
    stationarity: float
    converged: bool
    objective: float
    active: int


class SecondOrder(NamedTuple):
    """Result of :func:`second_order`.

    Attributes:
        min_eig: smallest eigenvalue of the reduced Hessian of the Lagrangian
            (relative to its largest magnitude); ``inf`` if the null space is empty.
        null_dim: dimension of the null space.
        ok: ``min_eig > 1e-9`` (second-order sufficient condition holds).
    """

    min_eig: float
    null_dim: int
    ok: bool


def _problem64(problem):
    import jax

    def cast(a):
        if a is None:
            return None
        a = np.asarray(a)
        return a.astype(np.float64) if np.issubdtype(a.dtype, np.floating) else a

    return jax.tree_util.tree_map(cast, problem)


@functools.cache
def _functions():
    """Jitted pieces of the full NLP (compiled once per horizon length T)."""
    import jax
    import jax.numpy as jnp

    import jaxmpc

    def split(w, p):
        T = p.dt.shape[0]
        return w[:(T + 1) * 12].reshape(T + 1, 12), w[(T + 1) * 12:].reshape(T, 24)

    def cost(w, p):
        X, U = split(w, p)
        return jaxmpc.objective(p, X, U)

    def eq(w, p):
        X, U = split(w, p)
        return jnp.concatenate([jnp.ravel(a) for a in jaxmpc.equality_residuals(p, X, U)])

    def ineq(w, p):  # friction in units of f_s, reach in m
        X, U = split(w, p)
        g = jaxmpc.inequality_residuals(p, X, U)
        fs = p.mass * jnp.linalg.norm(p.gravity) / 4
        return jnp.concatenate([jnp.ravel(g.friction) / fs, jnp.ravel(g.reach)])

    def masks(p):
        T = p.dt.shape[0]
        c = p.contact
        m_eq = jnp.concatenate([jnp.ones(12 + 12 * T, bool), c.ravel(),
                                jnp.repeat(p.link[..., None], 3, -1).ravel(),
                                jnp.repeat(p.fixed[:, None], 3, -1).ravel(),
                                jnp.repeat(~c[..., None], 3, -1).ravel()])
        m_in = jnp.concatenate([jnp.repeat(c[..., None], 4, -1).ravel(), c.ravel()])
        return m_eq, m_in

    def first_order(w, p):
        X, U = split(w, p)
        Xs, Us = jaxmpc.seed_guess(p)
        w_seed = jnp.concatenate([Xs.ravel(), Us.ravel()])
        m_eq, m_in = masks(p)
        return {"grad": jax.grad(cost)(w, p), "grad_seed": jax.grad(cost)(w_seed, p),
                "J_eq": jax.jacfwd(eq)(w, p), "J_in": jax.jacfwd(ineq)(w, p), "g": ineq(w, p),
                "m_eq": m_eq, "m_in": m_in, "violation": jaxmpc.max_violation(p, X, U), "objective": cost(w, p)}

    def lagrangian_hessian(w, lam_eq, lam_in, p):
        return jax.hessian(lambda v: cost(v, p) + lam_eq @ eq(v, p) + lam_in @ ineq(v, p))(w)

    return {"first_order": jax.jit(first_order), "hessian": jax.jit(lagrangian_hessian)}


def _evaluate(problem, X, U):
    import jax

    with jax.enable_x64(True):
        p = _problem64(problem)
        w = np.concatenate([np.ravel(np.asarray(X, np.float64)), np.ravel(np.asarray(U, np.float64))])
        out = jax.tree_util.tree_map(np.asarray, _functions()["first_order"](w, p))
    return p, w, out


def _multipliers(out):
    """Least-squares multipliers: free for the kept equalities, ≥ 0 for the active inequalities."""
    from scipy.optimize import lsq_linear

    grad = out["grad"]
    eq_rows = np.flatnonzero(out["m_eq"])
    in_rows = np.flatnonzero(out["m_in"] & (out["g"] >= -ACTIVE_TOL))
    A = np.concatenate([out["J_eq"][eq_rows], out["J_in"][in_rows]]).T  # (n, rows)
    n_eq = eq_rows.size
    lam = np.linalg.lstsq(A, -grad, rcond=None)[0]
    if np.any(lam[n_eq:] < 0):
        lo = np.concatenate([np.full(n_eq, -np.inf), np.zeros(in_rows.size)])
        lam = lsq_linear(A, -grad, bounds=(lo, np.full(lo.size, np.inf)), method="trf", tol=1e-14,
                         lsmr_tol="auto", max_iter=2000).x
        lam[n_eq:] = np.maximum(lam[n_eq:], 0.0)
    lam_eq = np.zeros(out["m_eq"].size)
    lam_in = np.zeros(out["m_in"].size)
    lam_eq[eq_rows] = lam[:n_eq]
    lam_in[in_rows] = lam[n_eq:]
    residual = grad + A @ lam
    return lam_eq, lam_in, residual, in_rows.size


def _scale(out) -> float:
    return max(1.0, float(np.abs(out["grad"]).max()), float(np.abs(out["grad_seed"]).max()) / 100.0)


def check(problem, X, U) -> KKT:
    """The external KKT check of ``(X, U)`` for one unbatched ``problem`` (see the module docstring)."""
    _, _, out = _evaluate(problem, X, U)
    viol = float(out["violation"])
    if not (np.all(np.isfinite(out["grad"])) and np.all(np.isfinite(out["J_eq"])) and np.isfinite(viol)):
        return KKT(float("nan"), float("nan"), False, float(out["objective"]), 0)
    _, _, residual, n_act = _multipliers(out)
    stat = float(np.abs(residual).max()) / _scale(out)
    return KKT(viol, stat, bool(viol <= VIOL_TOL and stat <= STAT_TOL), float(out["objective"]), int(n_act))


def check_many(problems, Xs, Us) -> list[KKT]:
    """:func:`check` of each member (``problems`` a list, or a stacked batch with ``Xs``/``Us`` stacked)."""
    import jax

    if hasattr(problems, "dt"):  # a stacked Problem (itself a tuple)
        n = np.shape(Xs)[0]
        problems = [jax.tree_util.tree_map(lambda a, k=k: None if a is None else np.asarray(a)[k], problems)
                    for k in range(n)]
    return [check(p, np.asarray(x), np.asarray(u)) for p, x, u in zip(problems, Xs, Us)]


def second_order(problem, X, U) -> SecondOrder:
    """Second-order sufficient check at ``(X, U)`` with the multipliers of :func:`check`.

    The Hessian of the Lagrangian is reduced to the null space of the equality
    Jacobian and of the active inequalities whose multiplier exceeds
    ``STRONG_TOL`` times the gradient scale; positive definite there means a
    strict local minimum (weakly active inequalities are treated as equalities'
    complement, i.e. the test is on a superset of the critical cone: sufficient).
    """
    import jax

    p, w, out = _evaluate(problem, X, U)
    lam_eq, lam_in, _, _ = _multipliers(out)
    with jax.enable_x64(True):
        H = np.asarray(_functions()["hessian"](w, lam_eq, lam_in, p))
    strong = lam_in > STRONG_TOL * _scale(out)
    A = np.concatenate([out["J_eq"][np.flatnonzero(out["m_eq"])], out["J_in"][strong]])
    _, sv, vt = np.linalg.svd(A, full_matrices=True)
    rank = int(np.sum(sv > 1e-10 * max(sv.max(initial=0.0), 1.0)))
    Z = vt[rank:].T
    if Z.shape[1] == 0:
        return SecondOrder(float("inf"), 0, True)
    Hr = Z.T @ H @ Z
    eig = np.linalg.eigvalsh(0.5 * (Hr + Hr.T))
    rel = float(eig.min() / max(np.abs(eig).max(), 1e-300))
    return SecondOrder(rel, int(Z.shape[1]), bool(rel > 1e-9))
