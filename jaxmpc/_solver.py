"""Primal-dual interior-point solver for the PR-MPC problem (eqs. 9–25).

**Reformulation** (the solver's business; results speak the paper's
variables).  Every equality of SPEC §7 is eliminated exactly:

* states follow from the dynamics (9)–(10) by a forward rollout from x̂_0;
* each stance of foot j within the horizon has one world foothold
  ``(x, y, 0)``; then the ground (22), continuity (25) and kept-foothold
  constraints hold by construction, with ``r_ij = p_j − p̂_i`` — this also
  removes the redundant rows of SPEC §7 instead of failing on them;
* swing forces are zero; a swing foot's ``r`` acts on nothing and sits at its
  optimum ``r_ref``; padding stages carry nothing.

What remains is a small dense NLP in ``z = (stance forces / f_s, new
footholds)`` (``f_s = m‖g‖/4`` scales forces to O(1)) with the friction
pyramid (24) (linear in z) and reach (23) as inequalities ``g(z) ≤ 0``.
Fixed-size *slots* hold the variables and their masks come from the
problem's contact and continuity masks (structure as data): one compiled
solver serves every gait and phase with the same number of stages.

**Algorithm.**  Mehrotra predictor–corrector primal-dual interior point on
``min f(z) s.t. g(z) + s = 0, s ≥ 0``.  Newton matrix
``M = ∇²L + J_gᵀ diag(λ/s) J_g`` with the exact Lagrangian Hessian (condensed
from per-stage derivatives), factorised by one dense Cholesky per
iteration and reused for predictor and corrector.  Where ``∇²L`` is not
positive definite (far from a solution the bilinear ``r × f`` terms can make
it indefinite), or where its direction runs straight into the bounds, the
Gauss–Newton matrix (``∇²L`` less the costate-weighted dynamics curvature,
positive semi-definite and scaled like the problem) gives the direction.
Steps are accepted by a one-point filter (reduce the infeasibility or pass
an Armijo test on the barrier objective).  Interior point rather than
augmented Lagrangian: the iteration count barely depends on how many
friction/reach constraints are active, which keeps a batch in step (a vmapped
loop runs as long as its slowest member); exact Hessian rather than
Gauss–Newton: 4–7 iterations instead of 10–25 on these problems.

**Batching.**  The loop is a ``lax.while_loop`` bounded by
``max_iterations`` whose updates are masked by a per-problem ``done`` flag:
under ``vmap`` every member stops changing once converged.  ``unrolled=True``
uses a fixed-length ``lax.scan`` instead, which reverse-mode differentiates
through the iterations (for checking the implicit gradients).

**Differentiation.**  By default the solution map ``problem → z*`` has a
``custom_vjp``: at the converged point, the cotangent is pulled back through
the linearised KKT conditions, which reduce to the same Newton matrix ``M``
(active constraints enter through ``λ/s → ∞``, inactive ones through
``λ/s → 0``).  Gradients then flow through the rollout ``z* → (X, U)``.
"""

from __future__ import annotations

import dataclasses
import enum
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from jaxmpc import _linalg
from jaxmpc._model import discrete_dynamics
from jaxmpc._problem import Problem, arm_lag_of, max_violation, objective
from jaxmpc._rotations import rot_z

__all__ = ["Guess", "Layout", "SolverOptions", "Solution", "Status", "layout", "required_sizes", "solve",
           "solve_problem"]


class Status(enum.IntEnum):
    """Outcome of a solve; ``Status(k).message`` reads as a sentence."""

    SUCCESS = 0
    MAX_ITERATIONS = 1
    NONFINITE = 2
    LAYOUT_OVERFLOW = 3

    @property
    def message(self) -> str:
        return _MESSAGES[self]


_MESSAGES = {
    Status.SUCCESS: "Converged: violation, stationarity and complementarity are within tolerance.",
    Status.MAX_ITERATIONS: "The maximum number of iterations was reached before convergence.",
    Status.NONFINITE: "A non-finite value appeared; the last finite iterate is returned.",
    Status.LAYOUT_OVERFLOW: "The problem has more stance slots than SolverOptions.max_slots/max_footholds allow.",
}


@dataclasses.dataclass(frozen=True)
class SolverOptions:
    """Solver configuration (frozen and hashable: a static argument of ``jit``).

    Attributes:
        max_iterations: iteration cap of the bounded loop.
        tol_violation: max constraint violation at exit, SI units (m, N).
        tol_stationarity: scaled stationarity ``‖∇_z L‖∞ / max(1, ‖∇_z f‖∞)``.
        tol_complementarity: average complementarity ``sᵀλ / m``.
        max_slots: force slots (stance foot-stages) S; ``None``: 4·T, which always fits.
        max_footholds: foothold slots (stances begun in the horizon) P; ``None``: 4·T.
        step_fraction: smallest fraction-to-boundary τ (τ = max(τ_min, 1 − μ)).
        unrolled: fixed-length loop differentiated through its iterations
            (for checks) instead of implicit differentiation at the solution.
        verbose: print per-iteration progress with ``jax.debug.print``.
        low_precision_tolerance: dtype behaviour.  In a dtype with fewer than
            53 mantissa bits (float32, bfloat16) each tolerance above is
            raised to at least this value: float32 resolves ~1e-7 relative,
            forces are ~80 N and the cost ~1e3, so 1e-6 in SI units is out of
            reach, and driving slacks to 1e-7 makes λ/s swamp the Newton
            matrix (its Cholesky then fails).  float64 is unaffected.
    """

    max_iterations: int = 50
    tol_violation: float = 1e-6
    tol_stationarity: float = 1e-6
    tol_complementarity: float = 1e-6
    max_slots: int | None = None
    max_footholds: int | None = None
    step_fraction: float = 0.995
    unrolled: bool = False
    verbose: bool = False
    low_precision_tolerance: float = 1e-3

    def tolerances(self, dtype) -> tuple[float, float, float]:
        """``(violation, stationarity, complementarity)`` tolerances in use for ``dtype``."""
        tols = (self.tol_violation, self.tol_stationarity, self.tol_complementarity)
        if jnp.finfo(dtype).nmant >= 52:
            return tols
        return tuple(max(t, self.low_precision_tolerance) for t in tols)


class Layout(NamedTuple):
    """Where the free variables sit in the paper's arrays (fixed-size, traceable).

    Attributes:
        slot_stage, slot_foot: (S,) int32 stage and foot of each force slot.
        slot_valid: (S,) bool.
        hold_stage, hold_foot: (P,) int32 stage and foot where each new stance starts.
        hold_valid: (P,) bool.
        hold_index: (T, 4) int32 foothold slot of each stance stage-foot; −1 for a
            kept foothold (foot already down) or a swing foot.
        overflow: () bool, the problem needs more slots than S or P.
    """

    slot_stage: jnp.ndarray
    slot_foot: jnp.ndarray
    slot_valid: jnp.ndarray
    hold_stage: jnp.ndarray
    hold_foot: jnp.ndarray
    hold_valid: jnp.ndarray
    hold_index: jnp.ndarray
    overflow: jnp.ndarray


class Guess(NamedTuple):
    """An initial guess in the paper's variables (e.g. a shifted previous solution).

    Attributes:
        X: (T+1, 12) states (only used through the footholds ``p̂_i + r_ij``).
        U: (T, 24) inputs.
    """

    X: jnp.ndarray
    U: jnp.ndarray


class Solution(NamedTuple):
    """Result of :func:`solve` (with leading batch axes under ``vmap``).

    Attributes:
        X: (T+1, 12) optimal states.
        U: (T, 24) optimal inputs.
        objective: () cost (11).
        iterations: () int32 Newton iterations.
        violation: () max constraint violation, SI units (paper variables).
        stationarity: () scaled KKT stationarity at exit.
        complementarity: () average complementarity ``sᵀλ/m`` at exit.
        status: () int32 :class:`Status` (``Status(int(s)).message``).
        friction_multiplier: (T, 4, 4) multipliers of (24), per newton of f_s.
        reach_multiplier: (T, 4) multipliers of (23) (squared form / 2 l_max).
        z: (n,) free variables at exit (for warm starts and inspection).
    """

    X: jnp.ndarray
    U: jnp.ndarray
    objective: jnp.ndarray
    iterations: jnp.ndarray
    violation: jnp.ndarray
    stationarity: jnp.ndarray
    complementarity: jnp.ndarray
    status: jnp.ndarray
    friction_multiplier: jnp.ndarray
    reach_multiplier: jnp.ndarray
    z: jnp.ndarray


# ---------------------------------------------------------------------------
# Layout and the reformulated problem
# ---------------------------------------------------------------------------


def _stance_starts(problem: Problem):
    contact = problem.contact
    T = contact.shape[0]
    prev = jnp.concatenate([jnp.zeros((1, 4), bool), problem.link], axis=0)
    start = contact & ~prev
    kept = start & (jnp.arange(T)[:, None] == 0) & problem.fixed[None, :]
    return start, start & ~kept


def layout(problem: Problem, max_slots: int, max_footholds: int) -> Layout:
    """Compute the variable layout from the problem's masks (traceable, vmappable)."""
    contact = problem.contact
    T = contact.shape[0]
    start, new = _stance_starts(problem)
    flat = jnp.nonzero(contact.reshape(-1), size=max_slots, fill_value=0)[0]
    slot_valid = jnp.arange(max_slots) < jnp.sum(contact)
    hflat = jnp.nonzero(new.reshape(-1), size=max_footholds, fill_value=0)[0]
    hold_valid = jnp.arange(max_footholds) < jnp.sum(new)
    # Padding entries point out of range and are dropped, never overwriting a real one.
    target = jnp.where(hold_valid, hflat, T * 4)
    table = jnp.full((T * 4,), -1, jnp.int32).at[target].set(
        jnp.arange(max_footholds, dtype=jnp.int32), mode="drop").reshape(T, 4)
    # Stage where the stance containing (i, j) began: running max of start stages.
    start_stage = lax.cummax(jnp.where(start, jnp.arange(T)[:, None], -1), axis=0)
    hold_index = jnp.take_along_axis(table, jnp.clip(start_stage, 0, None), axis=0)
    hold_index = jnp.where(contact & (start_stage >= 0), hold_index, -1)
    return Layout(
        slot_stage=(flat // 4).astype(jnp.int32), slot_foot=(flat % 4).astype(jnp.int32), slot_valid=slot_valid,
        hold_stage=(hflat // 4).astype(jnp.int32), hold_foot=(hflat % 4).astype(jnp.int32), hold_valid=hold_valid,
        hold_index=hold_index.astype(jnp.int32),
        overflow=(jnp.sum(contact) > max_slots) | (jnp.sum(new) > max_footholds),
    )


def required_sizes(problem: Problem) -> tuple[int, int]:
    """Smallest ``(max_slots, max_footholds)`` that fit a concrete (possibly batched) problem."""
    contact = np.asarray(problem.contact)
    _, new = jax.vmap(_stance_starts)(jax.tree_util.tree_map(
        lambda a: jnp.reshape(a, (-1,) + a.shape[contact.ndim - 2:]) if a is not None else None,
        problem._replace(**{k: None for k in ("pref", "commands", "t_nodes", "touchdown_rel", "phase_id")}),
    )) if contact.ndim > 2 else _stance_starts(problem)
    new = np.asarray(new)
    slots = int(contact.reshape(-1, contact.shape[-2] * 4).sum(axis=-1).max())
    holds = int(new.reshape(-1, new.shape[-2] * 4).sum(axis=-1).max())
    return max(slots, 1), max(holds, 1)


# Stage loops are lax.scans; unrolling them fuses more but multiplies compile time.
_UNROLL = 1


def _force_scale(problem: Problem):
    return problem.mass * jnp.linalg.norm(problem.gravity) / 4


def _decode(z, problem: Problem, lay: Layout):
    """Free variables → (X, U): the rollout of (9) with every equality eliminated."""
    S = lay.slot_stage.shape[0]
    T = problem.dt.shape[0]
    fz = z[: 3 * S].reshape(S, 3) * _force_scale(problem)
    holds = z[3 * S:].reshape(-1, 2)
    F = jnp.zeros((T, 4, 3), z.dtype).at[lay.slot_stage, lay.slot_foot].add(
        jnp.where(lay.slot_valid[:, None], fz, 0.0))
    foot_xy = jnp.where((lay.hold_index >= 0)[..., None], holds[jnp.clip(lay.hold_index, 0, None)],
                        problem.footholds[None, :, :2])
    foot = jnp.concatenate([foot_xy, jnp.zeros((T, 4, 1), z.dtype)], axis=-1)
    r_ref = problem.uref.reshape(T, 4, 2, 3)[:, :, 0, :]

    def stage(x, inp):
        foot_i, f_i, r_ref_i, contact_i, dt_i = inp
        r = jnp.where(contact_i[:, None], foot_i - x[None, :3], r_ref_i)
        u = jnp.stack([r, f_i], axis=1).reshape(24)
        x_next = discrete_dynamics(x, u, dt_i, problem.mass, problem.inertia, problem.gravity,
                                   arm_lag_of(problem))
        return x_next, (x_next, u)

    _, (X, U) = lax.scan(stage, problem.x0, (foot, F, r_ref, problem.contact, problem.dt), unroll=_UNROLL)
    return jnp.concatenate([problem.x0[None], X], axis=0), U


def _encode(guess: Guess, problem: Problem, lay: Layout):
    """Paper variables → free variables (forces at slots, footholds at stance starts)."""
    T = problem.dt.shape[0]
    u = guess.U.reshape(T, 4, 2, 3)
    f = u[lay.slot_stage, lay.slot_foot, 1, :] / _force_scale(problem)
    xy = guess.X[lay.hold_stage, :2] + u[lay.hold_stage, lay.hold_foot, 0, :2]
    return jnp.concatenate([jnp.where(lay.slot_valid[:, None], f, 0.0).reshape(-1),
                            jnp.where(lay.hold_valid[:, None], xy, 0.0).reshape(-1)])


def _cost(z, problem, lay):
    X, U = _decode(z, problem, lay)
    return objective(problem, X, U)


def _friction(z, problem, lay):
    """Friction pyramid (24) on the force slots, in units of f_s (linear in z)."""
    S = lay.slot_stage.shape[0]
    f = z[: 3 * S].reshape(S, 3)
    mu_fz = problem.mu * f[:, 2]
    g = jnp.stack([f[:, 0] - mu_fz, -f[:, 0] - mu_fz, f[:, 1] - mu_fz, -f[:, 1] - mu_fz], axis=-1)
    return jnp.where(lay.slot_valid[:, None], g, -1.0).reshape(-1)


def _reach(z, problem, lay):
    """Reach (23) in squared form ``(‖r − R_z p_h‖² − l²) / 2l`` (≈ metres near the bound)."""
    X, U = _decode(z, problem, lay)
    r = U.reshape(-1, 4, 2, 3)[lay.slot_stage, lay.slot_foot, 0, :]
    hip = jax.vmap(lambda a, h: rot_z(a) @ h)(problem.psi_d[lay.slot_stage], problem.hips[lay.slot_foot])
    g = (jnp.sum((r - hip) ** 2, axis=-1) - problem.lmax**2) / (2 * problem.lmax)
    return jnp.where(lay.slot_valid, g, -1.0)


def _constraints(z, problem, lay):
    return jnp.concatenate([_friction(z, problem, lay), _reach(z, problem, lay)])


# ---------------------------------------------------------------------------
# Interior point
# ---------------------------------------------------------------------------


class _Derivatives(NamedTuple):
    f: jnp.ndarray  # () objective
    g: jnp.ndarray  # (m,) constraints
    grad_l: jnp.ndarray  # (n,) ∇_z L = ∇f + J_gᵀ λ
    hess_l: jnp.ndarray  # (n, n) ∇²_z L
    jac_g: jnp.ndarray  # (m, n)
    hess_gn: jnp.ndarray  # (n, n) ∇²L without the dynamics curvature (positive semi-definite)


# Per-stage view (trajax style): stage i has state x_i and its own variables
# v_i = (f_i1..f_i4 (world, N), foot_i1..foot_i4 (world xy, m)) ∈ R²⁰, an affine
# image v_i = E_i z + c_i of the free variables.  The physics is written once
# per stage and lifted over stages with vmap.


class _StageData(NamedTuple):
    dt: jnp.ndarray  # ()
    active: jnp.ndarray  # () 1 for real stages, 0 for padding
    contact: jnp.ndarray  # (4,)
    r_ref: jnp.ndarray  # (4, 3)
    xd: jnp.ndarray  # (12,)
    uref: jnp.ndarray  # (24,)
    hips_w: jnp.ndarray  # (4, 3) hips rotated by the desired yaw
    node_weight: jnp.ndarray  # () 0 at node 0 (x̂_0 is fixed), else active


def _stage_input(x, v, d: _StageData):
    f = v[:12].reshape(4, 3)
    foot = v[12:].reshape(4, 2)
    r_stance = jnp.concatenate([foot - x[None, :2], jnp.broadcast_to(-x[2], (4, 1))], axis=-1)
    r = jnp.where(d.contact[:, None], r_stance, d.r_ref)
    return jnp.stack([r, f], axis=1).reshape(24)


def _stage_cost(x, v, d: _StageData, problem: Problem):
    u = _stage_input(x, v, d)
    return d.node_weight * jnp.sum(problem.Q * (d.xd - x) ** 2) + d.active * jnp.sum(problem.R * (d.uref - u) ** 2)


def _stage_next(x, v, d: _StageData, problem: Problem):
    return discrete_dynamics(x, _stage_input(x, v, d), d.dt, problem.mass, problem.inertia, problem.gravity,
                             arm_lag_of(problem))


def _stage_reach(x, v, d: _StageData, problem: Problem):
    r = _stage_input(x, v, d).reshape(4, 2, 3)[:, 0, :]
    return (jnp.sum((r - d.hips_w) ** 2, axis=-1) - problem.lmax**2) / (2 * problem.lmax)


def _stage_data(problem: Problem) -> _StageData:
    T = problem.dt.shape[0]
    active = (problem.dt > 0).astype(problem.x0.dtype)
    hips_w = jax.vmap(lambda a: (rot_z(a) @ problem.hips.T).T)(problem.psi_d)
    return _StageData(dt=problem.dt, active=active, contact=problem.contact,
                      r_ref=problem.uref.reshape(T, 4, 2, 3)[:, :, 0, :], xd=problem.xd[:-1], uref=problem.uref,
                      hips_w=hips_w, node_weight=active.at[0].set(0.0))


def _selection(problem: Problem, lay: Layout):
    """Stage variables as a selection of z: ``v_i[a] = w_ia z[idx_ia] + c_ia``.

    Returns:
        ``(idx, w, c)``: (T, 20) int32 indices into z (n = "none": dropped),
        (T, 20) weights (f_s for forces, 1 for footholds, 0 where unused) and
        (T, 20) constants (kept footholds).
    """
    T = problem.dt.shape[0]
    S, P = lay.slot_stage.shape[0], lay.hold_stage.shape[0]
    n = 3 * S + 2 * P
    dtype = problem.x0.dtype
    # Force slot of each (stage, foot); −1 for swing.
    slot_of = jnp.full((T * 4,), -1, jnp.int32).at[
        jnp.where(lay.slot_valid, lay.slot_stage * 4 + lay.slot_foot, T * 4)].set(
        jnp.arange(S, dtype=jnp.int32), mode="drop").reshape(T, 4)
    f_idx = jnp.where(slot_of[..., None] >= 0, 3 * slot_of[..., None] + jnp.arange(3)[None, None, :], n)  # (T, 4, 3)
    h_idx = jnp.where(lay.hold_index[..., None] >= 0, 3 * S + 2 * lay.hold_index[..., None] + jnp.arange(2)[None, None, :], n)
    idx = jnp.concatenate([f_idx.reshape(T, 12), h_idx.reshape(T, 8)], axis=-1).astype(jnp.int32)
    w = jnp.where(idx < n, 1.0, 0.0).astype(dtype)
    w = w.at[:, :12].multiply(_force_scale(problem))
    kept = problem.contact & (lay.hold_index < 0)
    c_foot = jnp.where(kept[..., None], problem.footholds[None, :, :2], 0.0).reshape(T, 8)
    c = jnp.concatenate([jnp.zeros((T, 12), dtype), c_foot], axis=-1)
    return idx, w, c


def _derivatives(z, lam, problem, lay) -> _Derivatives:
    """Objective, constraints and exact reduced derivatives by condensing per-stage derivatives.

    Forward rollout, backward costates ``λ_i = ℓ_x + A_iᵀλ_{i+1} + c_xᵀμ_i``,
    forward sensitivities ``Z_{i+1} = A_i Z_i + B_i E_i`` and the reduced
    Hessian ``Σ_i G_iᵀ ∇²(ℓ_i + λ_{i+1}ᵀφ_i + μ_iᵀc_i) G_i`` with ``G_i = [Z_i; E_i]``.
    """
    T = problem.dt.shape[0]
    S = lay.slot_stage.shape[0]
    n = z.shape[0]
    data = _stage_data(problem)
    idx, w, c = _selection(problem, lay)
    z_pad = jnp.concatenate([z, jnp.zeros(1, z.dtype)])  # index n reads 0
    V = w * z_pad[idx] + c
    def forward(x, inp):
        x_next = _stage_next(x, inp[0], inp[1], problem)
        return x_next, x_next

    _, X = lax.scan(forward, problem.x0, (V, data), unroll=_UNROLL)
    X = jnp.concatenate([problem.x0[None], X], axis=0)
    Xs = X[:-1]
    # Stage derivatives, lifted over stages.
    jac_phi = jax.vmap(jax.jacfwd(_stage_next, argnums=(0, 1)), in_axes=(0, 0, 0, None))(Xs, V, data, problem)
    A, B = jac_phi  # (T, 12, 12), (T, 12, 20)
    cost_i = jax.vmap(_stage_cost, in_axes=(0, 0, 0, None))(Xs, V, data, problem)
    lx, lv = jax.vmap(jax.grad(_stage_cost, argnums=(0, 1)), in_axes=(0, 0, 0, None))(Xs, V, data, problem)
    reach = jax.vmap(_stage_reach, in_axes=(0, 0, 0, None))(Xs, V, data, problem)  # (T, 4)
    cx, cv = jax.vmap(jax.jacfwd(_stage_reach, argnums=(0, 1)), in_axes=(0, 0, 0, None))(Xs, V, data, problem)
    # Reach multipliers per (stage, foot) from the slots.
    mu = jnp.zeros((T, 4), z.dtype).at[lay.slot_stage, lay.slot_foot].add(
        jnp.where(lay.slot_valid, lam[4 * S:], 0.0))
    terminal = lambda x: jnp.sum(problem.QT * (problem.xd[-1] - x) ** 2)  # noqa: E731
    # Backward costates.
    def backward(lam1, inp):
        lx_i, a_i, cx_i, mu_i = inp
        return lx_i + a_i.T @ lam1 + cx_i.T @ mu_i, lam1

    # costate[i] = λ_{i+1}, the multiplier of stage i's dynamics.
    _, costate = lax.scan(backward, jax.grad(terminal)(X[-1]), (lx, A, cx, mu), reverse=True, unroll=_UNROLL)
    grad_v = lv + jnp.einsum("tab,ta->tb", B, costate) + jnp.einsum("tjb,tj->tb", cv, mu)
    grad = jnp.zeros(n + 1, z.dtype).at[idx].add(w * grad_v)[:n]

    def stage_lagrangian(x, v, d, lam1, mu_i):
        return _stage_cost(x, v, d, problem) + jnp.dot(lam1, _stage_next(x, v, d, problem)) + jnp.dot(
            mu_i, _stage_reach(x, v, d, problem))

    def joint(w, d, lam1, mu_i):
        return stage_lagrangian(w[:12], w[12:], d, lam1, mu_i)

    def convex(w, d, mu_i):
        # Stage cost and reach are convex quadratics of (x_i, v_i): no curvature is lost here
        # but that of the dynamics (bilinear r × f, yaw), weighted by the costates.
        return _stage_cost(w[:12], w[12:], d, problem) + jnp.dot(mu_i, _stage_reach(w[:12], w[12:], d, problem))

    W = jnp.concatenate([Xs, V], axis=-1)
    K_full = jax.vmap(jax.hessian(joint))(W, data, costate, mu)  # (T, 32, 32)
    K_gn = jax.vmap(jax.hessian(convex))(W, data, mu)
    K = jnp.stack([K_full, K_gn])  # (2, T, 32, 32): both Hessians assembled in one pass
    # Forward sensitivities Z_i = dx_i/dz.
    BE = jax.vmap(lambda b, i, ww: jnp.zeros((12, n + 1), z.dtype).at[:, i].add(b * ww[None, :])[:, :n])(B, idx, w)
    def sensitivity(z_i, inp):
        a_i, be_i = inp
        return a_i @ z_i + be_i, z_i

    Z_T, Zi = lax.scan(sensitivity, jnp.zeros((12, n), z.dtype), (A, BE), unroll=_UNROLL)  # Zi[i] = dx_i/dz
    Z = jnp.concatenate([Zi, Z_T[None]], axis=0)
    Kxx, Kxv, Kvv = K[..., :12, :12], K[..., :12, 12:], K[..., 12:, 12:]
    H = jnp.einsum("tan,ktab,tbm->knm", Zi, Kxx, Zi) + (Z[-1].T @ (2 * problem.QT[:, None] * Z[-1]))[None]
    # Cross terms Zᵢᵀ K_xv Eᵢ and Eᵢᵀ K_vv Eᵢ by scatter: Eᵢ selects (scaled) entries of z.
    C = jnp.einsum("tan,ktab->ktnb", Zi, Kxv) * w[None, :, None, :]  # (2, T, n, 20)
    cross = jnp.zeros((2, n, n + 1), z.dtype)
    cross = cross.at[:, jnp.arange(n)[None, :, None], idx[:, None, :]].add(C)[..., :n]
    vv = Kvv * w[None, :, :, None] * w[None, :, None, :]
    H_vv = jnp.zeros((2, n + 1, n + 1), z.dtype).at[:, idx[:, :, None], idx[:, None, :]].add(vv)[:, :n, :n]
    H = H + cross + jnp.swapaxes(cross, -1, -2) + H_vv
    # Reach rows: J = c_x Z + c_v E, gathered at the slots.
    cvE = jax.vmap(lambda b, i, ww: jnp.zeros((4, n + 1), z.dtype).at[:, i].add(b * ww[None, :])[:, :n])(cv, idx, w)
    jac_reach_all = jnp.einsum("tja,tan->tjn", cx, Zi) + cvE
    jac_reach = jac_reach_all[lay.slot_stage, lay.slot_foot]
    reach_g = jnp.where(lay.slot_valid, reach[lay.slot_stage, lay.slot_foot], -1.0)
    jac_reach = jnp.where(lay.slot_valid[:, None], jac_reach, 0.0)
    jac_fric = jax.jacfwd(_friction)(jnp.zeros_like(z), problem, lay)  # constant: linear in z
    g = jnp.concatenate([_friction(z, problem, lay), reach_g])
    jac_g = jnp.concatenate([jac_fric, jac_reach], axis=0)
    f = jnp.sum(cost_i) + terminal(X[-1]) + jnp.sum(problem.Q * (problem.xd[0] - problem.x0) ** 2) * data.active[0]
    return _Derivatives(f=f, g=g, grad_l=grad + jac_fric.T @ lam[: 4 * S], hess_l=H[0], jac_g=jac_g, hess_gn=H[1])


def _derivatives_autodiff(z, lam, problem, lay) -> _Derivatives:
    """Reference implementation: forward-over-reverse through the rollout (for tests)."""
    S = lay.slot_stage.shape[0]
    jac_fric = jax.jacfwd(_friction)(jnp.zeros_like(z), problem, lay)

    def lagrangian(zz):
        return _cost(zz, problem, lay) + jnp.dot(lam[4 * S:], _reach(zz, problem, lay))

    def first(zz):
        grad = jax.grad(lagrangian)(zz)
        reach = _reach(zz, problem, lay)
        return (grad, reach), (grad, reach)

    (hess, jac_reach), (grad, reach) = jax.jacfwd(first, has_aux=True)(z)
    g = jnp.concatenate([_friction(z, problem, lay), reach])
    jac_g = jnp.concatenate([jac_fric, jac_reach], axis=0)
    return _Derivatives(f=_cost(z, problem, lay), g=g, grad_l=grad + jac_fric.T @ lam[: 4 * S], hess_l=hess,
                        jac_g=jac_g, hess_gn=hess)


def _factor(der: _Derivatives, s, lam, var_mask, differentiable: bool = False):
    """Cholesky of the Newton matrix with as much of the exact Hessian as keeps it positive definite.

    ``∇²L = H_gn + H_dyn``: ``H_gn`` (cost and reach curvature) is positive
    semi-definite and scaled like the problem; ``H_dyn`` (costate-weighted
    curvature of the bilinear ``r × f`` dynamics) makes ∇²L indefinite far from
    a solution.  The matrix used is ``H_gn + θ H_dyn`` with the largest θ of
    ``_THETAS`` that factorises: θ = 1 (Newton) near a solution, a descent
    direction without a guessed shift elsewhere.

    ``differentiable`` selects the plain-JAX factorisation (reverse-mode
    differentiable, for the unrolled mode) over the LAPACK/blocked dispatch.

    Returns:
        differentiable: ``(factor, theta)`` with θ ∈ {0, 1} chosen;
        otherwise ``((exact_factor, gauss_newton_factor), exact_ok)`` — the
        caller picks the direction (see ``_step``).
    """
    pad = jnp.diag(jnp.where(var_mask, 0.0, 1.0))  # padding variables: unit diagonal
    barrier = (der.jac_g.T * (lam / s)[None, :]) @ der.jac_g
    base = der.hess_gn + pad + barrier
    # A relative 1e-10 on the diagonal keeps the θ = 0 matrix regular in directions
    # the cost ignores (the R = 0 cases of Table III).
    base = base + 1e-10 * jnp.diag(jnp.abs(jnp.diag(base)) + 1.0)
    h_dyn = der.hess_l - der.hess_gn
    if differentiable:
        # Pick θ without differentiating the trial factorisations (a failed one is
        # NaN, which would leak into the gradient through the selection), then
        # factorise the chosen matrix once.
        ok = jnp.all(jnp.isfinite(_linalg.cholesky(lax.stop_gradient(base + h_dyn)).L))
        theta = jnp.where(ok, 1.0, 0.0).astype(s.dtype)
        return _linalg.cholesky(base + theta * h_dyn), theta
    f_exact = _linalg.factor(base + h_dyn)
    f_gn = _linalg.factor(base)
    return (f_exact, f_gn), jnp.all(jnp.isfinite(f_exact.L))


class _State(NamedTuple):
    # primal-dual iterate
    z: jnp.ndarray  # (n,) free variables
    s: jnp.ndarray  # (m,) slacks, g + s = 0
    lam: jnp.ndarray  # (m,) inequality multipliers
    # termination, frozen once done (masked updates under vmap)
    k: jnp.ndarray  # () int32 iterations taken
    done: jnp.ndarray  # () bool
    status: jnp.ndarray  # () int32 Status
    # measures at z
    stationarity: jnp.ndarray
    complementarity: jnp.ndarray


def _masks(lay: Layout):
    var = jnp.concatenate([jnp.repeat(lay.slot_valid, 3), jnp.repeat(lay.hold_valid, 2)])
    con = jnp.concatenate([jnp.repeat(lay.slot_valid, 4), lay.slot_valid])
    return var, con


_LINE_SEARCH_STEPS = 6
# Below this primal infeasibility (scaled units) steps must decrease the barrier objective.
_THETA_MIN = 1e-4


def _max_step(v, dv):
    ratio = jnp.where(dv < 0, -v / jnp.where(dv < 0, dv, -1.0), jnp.inf)
    return jnp.minimum(1.0, jnp.min(ratio))


def _step(state: _State, problem: Problem, lay: Layout, options: SolverOptions, max_iter: int) -> _State:
    z, s, lam = state.z, state.s, state.lam
    var_mask, con_mask = _masks(lay)
    der = _derivatives(z, lam, problem, lay)
    m = jnp.maximum(jnp.sum(con_mask), 1)
    grad_f = der.grad_l - der.jac_g.T @ lam
    scale = jnp.maximum(1.0, jnp.max(jnp.abs(grad_f)))
    if jnp.finfo(z.dtype).nmant < 52:
        # In low precision ∇L carries the round-off of the terms it sums: the
        # condensed cost gradient (of the size of the cost per unit of z) and
        # J_gᵀλ, which cancel at a solution.  Scale by them, not by their sum.
        scale = jnp.maximum(scale, jnp.maximum(jnp.abs(der.f), jnp.max(jnp.abs(der.jac_g.T @ lam))))
    stat = jnp.max(jnp.abs(der.grad_l)) / scale
    # Violation in SI units: friction rows are in units of f_s.
    fs = _force_scale(problem)
    S = lay.slot_stage.shape[0]
    viol_rows = jnp.maximum(der.g, 0.0) * jnp.concatenate([jnp.full(4 * S, fs), jnp.ones(S, fs.dtype)])
    viol = jnp.max(jnp.where(con_mask, viol_rows, 0.0))
    mu = jnp.sum(jnp.where(con_mask, s * lam, 0.0)) / m
    tol_v, tol_s, tol_c = options.tolerances(z.dtype)
    converged = (viol <= tol_v) & (stat <= tol_s) & (mu <= tol_c)

    r_p = der.g + s
    def direction(L, solve_linear):
        def newton(r_c):
            rhs = -der.grad_l - der.jac_g.T @ ((lam * r_p - r_c) / s)
            dz = solve_linear(L, rhs)
            ds = -r_p - der.jac_g @ dz
            return dz, ds, (-r_c - lam * ds) / s

        # Mehrotra predictor-corrector.
        dz_a, ds_a, dl_a = newton(s * lam)
        ap, ad = _max_step(s, ds_a), _max_step(lam, dl_a)
        mu_aff = jnp.sum(jnp.where(con_mask, (s + ap * ds_a) * (lam + ad * dl_a), 0.0)) / m
        sigma = jnp.clip((mu_aff / mu) ** 3, 0.0, 1.0)
        # Never aim below a tenth of the tolerance: slacks collapsing to 1e-20 would
        # make λ/s overflow the Newton matrix (as IPOPT's μ_min).
        mu_t = jnp.maximum(sigma * mu, 0.1 * tol_c)
        dz, ds, dl = newton(s * lam + ds_a * dl_a - mu_t)
        # Fraction to the boundary τ = max(τ_min, 1 − μ): near the solution steps approach 1.
        tau = jnp.maximum(options.step_fraction, 1.0 - mu)
        ap, ad = jnp.minimum(tau * _max_step(s, ds), 1.0), jnp.minimum(tau * _max_step(lam, dl), 1.0)
        return dz, ds, dl, ap, ad, mu_t

    if options.unrolled:
        L, exact = _factor(der, s, lam, var_mask, differentiable=True)
        dz, ds, dl, ap, ad, mu_t = direction(L, _linalg.cho_solve)
    else:
        (f_exact, f_gn), exact = _factor(der, s, lam, var_mask)
        d_exact = direction(f_exact, _linalg.solve)
        d_gn = direction(f_gn, _linalg.solve)
        # The exact-Hessian direction can be positive definite only thanks to the barrier
        # term and then runs straight into the bounds (step ≈ 0): take Gauss–Newton then.
        exact = exact & (d_exact[3] >= jnp.minimum(0.5, d_gn[3]))
        dz, ds, dl, ap, ad, mu_t = jax.tree_util.tree_map(lambda a, b: jnp.where(exact, a, b), d_exact, d_gn)
    lam_new = jnp.where(con_mask, lam + ad * dl, 0.0)
    # Step acceptance (a one-point filter, after IPOPT's): with θ = ‖g + s‖₁ the primal
    # infeasibility and ψ = f − μ Σ log s the barrier objective, accept the longest of
    # the candidate steps that reduces θ, or — once nearly feasible — passes an Armijo
    # test on ψ.  An ℓ1 merit with its penalty above the (large) reach multipliers
    # rejected good Newton steps near active reach constraints (Maratos effect).
    def measures(zz, ss):
        gg = _constraints(zz, problem, lay)
        theta = jnp.sum(jnp.where(con_mask, jnp.abs(gg + ss), 0.0))
        psi = _cost(zz, problem, lay) - mu_t * jnp.sum(jnp.where(con_mask, jnp.log(jnp.where(con_mask, ss, 1.0)), 0.0))
        return theta, psi

    alphas = ap * 0.5 ** jnp.arange(_LINE_SEARCH_STEPS, dtype=z.dtype)
    theta_a, psi_a = jax.vmap(lambda a: measures(z + a * dz, jnp.where(con_mask, s + a * ds, 1.0)))(alphas)
    theta0 = jnp.sum(jnp.where(con_mask, jnp.abs(r_p), 0.0))
    psi0 = der.f - mu_t * jnp.sum(jnp.where(con_mask, jnp.log(jnp.where(con_mask, s, 1.0)), 0.0))
    slope = (der.grad_l - der.jac_g.T @ lam) @ dz - mu_t * jnp.sum(jnp.where(con_mask, ds / s, 0.0))
    feasible = theta0 <= _THETA_MIN
    armijo = psi_a <= psi0 + 1e-4 * alphas * jnp.minimum(slope, 0.0)
    lenient = (theta_a <= (1 - 1e-5) * theta0) | (psi_a <= psi0 - 1e-5 * theta0)
    ok = jnp.where(feasible & (slope < 0), armijo, lenient | armijo) & jnp.isfinite(psi_a)
    first = jnp.argmax(ok)
    ap = jnp.where(jnp.any(ok), alphas[first], alphas[-1])
    z_new = z + ap * dz
    s_new = jnp.where(con_mask, s + ap * ds, 1.0)
    finite = jnp.all(jnp.isfinite(z_new)) & jnp.all(jnp.isfinite(s_new)) & jnp.all(jnp.isfinite(lam_new))
    last = state.k >= max_iter
    stop = converged | last | ~finite
    move = ~state.done & ~stop
    if options.verbose:
        jax.debug.print("iter {k:2d}  f {f:.9e}  viol {v:.2e}  stat {st:.2e}  comp {c:.2e}  step {ap:.3f}/{ad:.3f}"
                        "  {h}", k=state.k, f=der.f, v=viol, st=stat, c=mu, ap=ap, ad=ad, h=exact)
    status = jnp.where(converged, Status.SUCCESS, jnp.where(~finite, Status.NONFINITE, Status.MAX_ITERATIONS))
    return _State(
        z=jnp.where(move, z_new, z), s=jnp.where(move, s_new, s), lam=jnp.where(move, lam_new, lam),
        k=state.k + move.astype(jnp.int32), done=state.done | stop,
        status=jnp.where(state.done, state.status, status).astype(jnp.int32),
        stationarity=jnp.where(state.done, state.stationarity, stat),
        complementarity=jnp.where(state.done, state.complementarity, mu),
    )


def _initial_state(z0, problem, lay):
    _, con_mask = _masks(lay)
    g = _constraints(z0, problem, lay)
    # Slacks at least 0.01 (units f_s for friction, ~m for reach) with unit
    # multipliers: a central start that the Mehrotra corrector leaves quickly.
    s0 = jnp.where(con_mask, jnp.maximum(-g, 1e-2), 1.0)
    lam0 = jnp.where(con_mask, 1.0, 0.0)
    zero = jnp.zeros((), z0.dtype)
    return _State(z=z0, s=s0, lam=lam0, k=jnp.zeros((), jnp.int32), done=jnp.asarray(False),
                  status=jnp.asarray(Status.MAX_ITERATIONS, jnp.int32), stationarity=zero, complementarity=zero)


def _run(z0, problem, lay, options: SolverOptions) -> _State:
    state = _initial_state(z0, problem, lay)
    max_iter = options.max_iterations
    if options.unrolled:
        # lax.cond, not a masked update, skips finished iterations: their
        # (unused) derivatives may be non-finite and would poison the gradient.
        def body(st, _):
            return lax.cond(st.done, lambda x: x, lambda x: _step(x, problem, lay, options, max_iter), st), None

        state, _ = lax.scan(body, state, None, length=max_iter + 1)
        return state
    return lax.while_loop(lambda st: ~st.done, lambda st: _step(st, problem, lay, options, max_iter), state)


def _solve_implicit(options, z0, problem, lay):
    return _run(z0, problem, lay, options)


_solve_implicit = jax.custom_vjp(_solve_implicit, nondiff_argnums=(0,))


def _fwd(options, z0, problem, lay):
    state = _run(z0, problem, lay, options)
    return state, (state, problem, lay)


def _bwd(options, res, cot):
    state, problem, lay = res
    z, s, lam = state.z, state.s, state.lam
    var_mask, _ = _masks(lay)
    der = _derivatives(z, lam, problem, lay)
    (f_exact, _), _ = _factor(der, s, lam, var_mask)
    w = _linalg.solve(f_exact, jnp.where(var_mask, cot.z, 0.0))
    D = lam / s
    jac_g = der.jac_g
    S = lay.slot_stage.shape[0]

    # dz/dθ = −M⁻¹ ∂θ[∇_z L(z*, λ*; θ) + J_gᵀ D g(z*; θ)] with J_g, D frozen at the solution.
    def residual(prob):
        def lagrangian(zz):
            return _cost(zz, prob, lay) + jnp.dot(lam[: 4 * S], _friction(zz, prob, lay)) + jnp.dot(
                lam[4 * S:], _reach(zz, prob, lay))

        return jax.grad(lagrangian)(z) + jac_g.T @ (D * _constraints(z, prob, lay))

    _, vjp = jax.vjp(residual, problem)
    (p_bar,) = vjp(-w)
    p_bar = jax.tree_util.tree_map(
        lambda x, t: None if x is None else (x if jnp.issubdtype(t.dtype, jnp.inexact) else None),
        p_bar, problem, is_leaf=lambda x: x is None)
    return None, p_bar, None


_solve_implicit.defvjp(_fwd, _bwd)


def solve(problem: Problem, options: SolverOptions = SolverOptions(), init: Guess | None = None) -> Solution:
    """Solve one PR-MPC problem (pure JAX: jit with ``options`` static, vmap for batches).

    Args:
        problem: the :class:`~jaxmpc.Problem`.
        options: :class:`SolverOptions`.
        init: a :class:`Guess` in the paper's variables (e.g. a Table III seed
            from :func:`jaxmpc.seed_guess` or a shifted previous solution);
            default: case D, ``f_ref`` and ``r_ref``.

    Returns:
        A :class:`Solution`.  A failed member reports its status; it never
        turns the batch into NaN.
    """
    T = problem.dt.shape[0]
    lay = layout(problem, options.max_slots or 4 * T, options.max_footholds or 4 * T)
    if init is None:
        init = Guess(problem.xd.at[0].set(problem.x0), problem.uref)
    z0 = _encode(Guess(jnp.asarray(init.X), jnp.asarray(init.U)), problem, lay)
    z0 = lax.stop_gradient(z0)
    lay = jax.tree_util.tree_map(lax.stop_gradient, lay)
    if options.unrolled:
        state = _run(z0, problem, lay, options)
    else:
        state = _solve_implicit(options, z0, problem, lay)
    X, U = _decode(state.z, problem, lay)
    S = lay.slot_stage.shape[0]
    lam_f = jnp.zeros((T, 4, 4), X.dtype).at[lay.slot_stage, lay.slot_foot].add(
        jnp.where(lay.slot_valid[:, None], state.lam[: 4 * S].reshape(S, 4), 0.0))
    lam_r = jnp.zeros((T, 4), X.dtype).at[lay.slot_stage, lay.slot_foot].add(
        jnp.where(lay.slot_valid, state.lam[4 * S:], 0.0))
    status = jnp.where(lay.overflow, Status.LAYOUT_OVERFLOW, state.status).astype(jnp.int32)
    return Solution(X=X, U=U, objective=objective(problem, X, U), iterations=state.k,
                    violation=max_violation(problem, X, U), stationarity=state.stationarity,
                    complementarity=state.complementarity, status=status, friction_multiplier=lam_f,
                    reach_multiplier=lam_r, z=state.z)


_solve_jit = jax.jit(solve, static_argnames=("options",))


def solve_problem(problem: Problem, options: SolverOptions | None = None, init: Guess | None = None) -> Solution:
    """Validated, compiled entry point for a concrete problem (batched along leading axes).

    Sizes the slots tightly when ``options`` leaves them open, checks shapes and
    finiteness before compiling, and vmaps over any leading batch axes.

    Raises:
        ValueError: for malformed problems (wrong shapes, NaN data).
    """
    _validate_problem(problem)
    options = SolverOptions() if options is None else options
    if options.max_slots is None or options.max_footholds is None:
        slots, holds = required_sizes(problem)
        options = dataclasses.replace(options, max_slots=options.max_slots or slots,
                                      max_footholds=options.max_footholds or holds)
    batch = np.shape(problem.x0)[:-1]
    fn = lambda p, g: _solve_jit(p, options=options, init=g)  # noqa: E731
    for _ in batch:
        fn = jax.vmap(fn)
    return fn(problem, init)


def _validate_problem(problem: Problem) -> None:
    if not isinstance(problem, Problem):
        raise ValueError(f"problem must be a jaxmpc.Problem, got {type(problem).__name__}")
    dt = np.asarray(problem.dt)
    if dt.ndim < 1 or dt.shape[-1] < 2:
        raise ValueError(f"problem.dt must have at least 2 stages, got shape {dt.shape}")
    T = dt.shape[-1]
    batch = dt.shape[:-1]
    shapes = {"x0": (12,), "xd": (T + 1, 12), "uref": (T, 24), "Q": (12,), "R": (24,), "QT": (12,),
              "contact": (T, 4), "link": (T - 1, 4), "psi_d": (T,), "hips": (4, 3), "footholds": (4, 3),
              "fixed": (4,), "mass": (), "inertia": (3,), "gravity": (3,), "mu": (), "lmax": ()}
    for name, shape in shapes.items():
        value = np.asarray(getattr(problem, name))
        if value.shape != batch + shape:
            raise ValueError(f"problem.{name} must have shape {batch + shape}, got {value.shape}")
        if value.dtype.kind == "f" and not np.all(np.isfinite(value)):
            raise ValueError(f"problem.{name} must be finite (got NaN or inf)")
    if np.any(dt < 0):
        raise ValueError("problem.dt must be non-negative")
