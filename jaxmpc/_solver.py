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
Gauss–Newton: quadratic rather than linear convergence near the solution, where
the costate-weighted dynamics curvature is not small (iteration counts per
gait: ``benchmarks/RESULTS.md``).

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

__all__ = ["Guess", "Layout", "SolverOptions", "Solution", "Status", "batch_chunk", "layout", "map_batch",
           "required_sizes", "solve", "solve_problem"]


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
        tol_stationarity: scaled stationarity ``‖∇_z L‖∞ / max(1, ‖∇_z f‖∞, ‖∇_z f(z_0)‖∞ / 100)``
            (the last: IPOPT's gradient-based objective scaling at the start).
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


def _force_scale(problem: Problem):
    return problem.mass * jnp.linalg.norm(problem.gravity) / 4


def _decode(z, problem: Problem, lay: Layout):
    """Free variables → (X, U): the rollout of (9) with every equality eliminated."""
    return _rollout(_stage_variables(z, problem, lay), problem)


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
    return _reach_of(_decode(z, problem, lay)[1], problem, lay)


def _reach_of(U, problem, lay):
    r = U.reshape(-1, 4, 2, 3)[lay.slot_stage, lay.slot_foot, 0, :]
    hip = jax.vmap(lambda a, h: rot_z(a) @ h)(problem.psi_d[lay.slot_stage], problem.hips[lay.slot_foot])
    g = (jnp.sum((r - hip) ** 2, axis=-1) - problem.lmax**2) / (2 * problem.lmax)
    return jnp.where(lay.slot_valid, g, -1.0)


def _constraints(z, problem, lay):
    return jnp.concatenate([_friction(z, problem, lay), _reach(z, problem, lay)])


def _cost_and_constraints(z, problem, lay):
    """(11) and the stacked (24), (23) from one rollout."""
    X, U = _decode(z, problem, lay)
    return objective(problem, X, U), jnp.concatenate([_friction(z, problem, lay), _reach_of(U, problem, lay)])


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


def _stage_data(problem: Problem) -> _StageData:
    T = problem.dt.shape[0]
    active = (problem.dt > 0).astype(problem.x0.dtype)
    hips_w = jax.vmap(lambda a: (rot_z(a) @ problem.hips.T).T)(problem.psi_d)
    return _StageData(dt=problem.dt, active=active, contact=problem.contact,
                      r_ref=problem.uref.reshape(T, 4, 2, 3)[:, :, 0, :], xd=problem.xd[:-1], uref=problem.uref,
                      hips_w=hips_w, node_weight=active.at[0].set(0.0))


def _node_times(dt):
    """``t`` (T+1,): node times ``t_i = Σ_{k<i} Δt_k`` of the horizon."""
    return jnp.concatenate([jnp.zeros(1, dt.dtype), jnp.cumsum(dt)])


def _integration_matrices(dt):
    """``(K_q, K_v)`` (T+1, T) with ``q_i = q_0 + t_i q̇_0 + (K_q δ)_i`` and ``q̇_i = q̇_0 + (K_v δ)_i``.

    The closed form of (9)'s ``q_{i+1} = q_i + Δt_i q̇_i + Δt_i/2 δ_i``,
    ``q̇_{i+1} = q̇_i + δ_i`` for rate increments ``δ_i = Δt_i a_i``:
    ``(K_v)_{ik} = [k < i]`` and ``(K_q)_{ik} = [k < i] (t_i − t_k − Δt_k/2)``,
    ``t_i = Σ_{k<i} Δt_k``.  Also returns ``t`` (T+1,).
    """
    T = dt.shape[0]
    t = _node_times(dt)
    before = jnp.arange(T)[None, :] < jnp.arange(T + 1)[:, None]  # k < i
    k_pos = jnp.where(before, t[:, None] - t[None, :-1] - 0.5 * dt[None, :], 0.0)
    return k_pos, before.astype(dt.dtype), t


def _integrate(pos0, vel0, dv, dt):
    """Positions and rates (T+1, ...) from the rate increments ``dv`` (T, ...): see :func:`_integration_matrices`.

    One small matmul (``jnp.cumsum`` lowers to a reduce-window, several times
    slower at these sizes); trailing axes (sensitivities) allowed.
    """
    T = dt.shape[0]
    k_pos, k_vel, t = _integration_matrices(dt)
    out = (jnp.concatenate([k_pos, k_vel], axis=0) @ dv.reshape(T, -1)).reshape((2, T + 1) + dv.shape[1:])
    tb = t.reshape((-1,) + (1,) * (dv.ndim - 1))
    pos0, vel0 = (jnp.reshape(a, (1,) * (dv.ndim - jnp.ndim(a)) + jnp.shape(a)) for a in (pos0, vel0))
    return pos0 + tb * vel0 + out[0], vel0 + out[1]


def _costate_matrices(dt):
    """``([[U, 0], [D, U]] (2T, 2T), c (T,))``: the closed form of the backward recursion ``λ_i = g_i + A0_iᵀ λ_{i+1}``.

    With ``A0_i = [[I, Δt_i I], [0, I]]`` the angle and rate costates obey
    ``a_i = g_i + a_{i+1}``, ``w_i = h_i + Δt_i a_{i+1} + w_{i+1}`` from the
    terminal ``(a_T, w_T)``; so ``a_{i+1} = a_T + (U g)_i`` and
    ``w_{i+1} = w_T + c_i a_T + (U h)_i + (D g)_i`` with ``U_ij = [j > i]``,
    ``D_ij = [j > i] (t_j − t_{i+1})`` and ``c_i = t_T − t_{i+1}`` (``t`` as in
    :func:`_integration_matrices`).  The transpose of the forward closed form:
    small matmuls instead of reversed cumulative sums; the block matrix maps the
    stacked ``(g, h)`` to the stacked ``(U g, D g + U h)``.
    """
    T = dt.shape[0]
    t = _node_times(dt)
    after = jnp.arange(T)[None, :] > jnp.arange(T)[:, None]  # j > i
    up = after.astype(dt.dtype)
    dn = jnp.where(after, t[None, :-1] - t[1:, None], 0.0)
    return jnp.block([[up, jnp.zeros_like(up)], [dn, up]]), t[-1] - t[1:]


def _rollout(V, problem: Problem):
    """The rollout of (9) from ``x̂_0`` given the stage variables ``V`` (T, 20): ``(X (T+1, 12), U (T, 24))``.

    Equal to stepping :func:`jaxmpc._model.discrete_dynamics` stage by stage, but
    without a sequential loop: in (5)–(10) nothing depends on roll, pitch or the
    body rates, the linear acceleration ``Σf/m + g`` on nothing of the state, and
    the yaw acceleration ``τ_z/I_z`` only on the positions and velocities (``R_z``
    leaves the z torque unchanged).  So the translation, then the yaw, then roll
    and pitch are each a double cumulative sum of known accelerations.
    """
    dt = problem.dt
    T = dt.shape[0]
    data = _stage_data(problem)
    x0 = problem.x0
    f = V[:, :12].reshape(T, 4, 3)
    foot = V[:, 12:].reshape(T, 4, 2)
    stance = data.contact[..., None]
    f_net = jnp.sum(f, axis=1)
    p, v = _integrate(x0[0:3], x0[6:9], dt[:, None] * (f_net / problem.mass + problem.gravity[None]), dt)
    # World torque Σ_j ρ_j × f_j with ρ_j = r_j − lag Δt ṗ and, in stance, r_j = (p_j, 0) − p̂ (as _stage_input).
    r_fixed = jnp.where(stance, jnp.concatenate([foot, jnp.zeros((T, 4, 1), foot.dtype)], axis=-1), data.r_ref)
    f_stance = jnp.sum(jnp.where(stance, f, 0.0), axis=1)
    lag = arm_lag_of(problem) * dt
    tw = (jnp.sum(jnp.cross(r_fixed, f), axis=1) - jnp.cross(p[:-1], f_stance)
          - lag[:, None] * jnp.cross(v[:-1], f_net))
    inv_i = 1.0 / problem.inertia
    psi, wz = _integrate(x0[5], x0[11], dt * tw[:, 2] * inv_i[2], dt)
    alpha = inv_i[None] * jnp.einsum("tba,tb->ta", jax.vmap(rot_z)(psi[:-1]), tw)  # Ī⁻¹ R_z(ψ)ᵀ τ
    th, wxy = _integrate(x0[3:5], x0[9:11], dt[:, None] * alpha[:, :2], dt)
    X = jnp.concatenate([p, th, psi[:, None], v, wxy, wz[:, None]], axis=1)
    U = jax.vmap(_stage_input)(X[:-1], V, data)
    return X, U


def _slot_maps(lay: Layout, T: int, dtype):
    """One-hot maps of the force slots: to stages ``(S, T)``, feet ``(S, 4)`` and footholds ``(S, P)``.

    Slot s is stance stage-foot ``(slot_stage[s], slot_foot[s])``; invalid
    (padding) slots map to nothing.  Products with these maps replace
    gathers and scatters, so every per-slot quantity is a small dense
    contraction.
    """
    P = lay.hold_stage.shape[0]
    valid = lay.slot_valid[:, None]
    to_stage = ((lay.slot_stage[:, None] == jnp.arange(T)[None, :]) & valid).astype(dtype)
    to_foot = (lay.slot_foot[:, None] == jnp.arange(4)[None, :]).astype(dtype)
    hold = lay.hold_index[lay.slot_stage, lay.slot_foot]
    to_hold = ((hold[:, None] == jnp.arange(P)[None, :]) & valid).astype(dtype)
    return to_stage, to_foot, to_hold


def _stage_variables(z, problem: Problem, lay: Layout):
    """Stage variables ``v_i`` (T, 20): world forces (N) at the slots, foothold xy (m) of each stance."""
    T = problem.dt.shape[0]
    S, P = lay.slot_stage.shape[0], lay.hold_stage.shape[0]
    to_stage, to_foot, _ = _slot_maps(lay, T, z.dtype)
    F = jnp.einsum("st,sj,sb->tjb", to_stage, to_foot, _force_scale(problem) * z[: 3 * S].reshape(S, 3))
    holds = z[3 * S:].reshape(P, 2)
    foot = jnp.where((lay.hold_index >= 0)[..., None], holds[jnp.clip(lay.hold_index, 0, None)],
                     problem.footholds[None, :, :2])
    return jnp.concatenate([F.reshape(T, 12), foot.reshape(T, 8)], axis=-1)


def _skew(v):
    """``[v]×`` for (..., 3) vectors: ``_skew(a) @ b = a × b``."""
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    o = jnp.zeros_like(x)
    return jnp.stack([jnp.stack([o, -z, y], -1), jnp.stack([z, o, -x], -1), jnp.stack([-y, x, o], -1)], -2)


def _stage_jacobians(Xs, V, data: _StageData, problem: Problem):
    """``A_i = ∂x_{i+1}/∂x_i`` (T, 12, 12) and ``B_i = ∂x_{i+1}/∂v_i`` (T, 12, 20) of (9)–(10), closed form.

    Only the torque of (5) is nonlinear: ``τ = R_z(ψ)ᵀ Σ_j ρ_j × f_j`` with
    ``ρ_j = r_j − arm_lag Δt ṗ`` and, for a stance foot, ``r_j = (p_j − p̂)``
    (the foothold on the ground), so ``∂τ/∂p̂ = R_zᵀ Σ_stance [f_j]×``,
    ``∂τ/∂ṗ = arm_lag Δt R_zᵀ Σ_j [f_j]×``, ``∂τ/∂ψ = −R_zᵀ (e_z × Σ_j ρ_j × f_j)``,
    ``∂τ/∂f_j = R_zᵀ [ρ_j]×`` and ``∂τ/∂p_j = −R_zᵀ [f_j]×`` (its x, y columns).
    """
    T = Xs.shape[0]
    dtype = Xs.dtype
    dt = data.dt
    cf = data.contact.astype(dtype)[..., None, None]  # (T, 4, 1, 1)
    U = jax.vmap(_stage_input)(Xs, V, data).reshape(T, 4, 2, 3)
    lag = arm_lag_of(problem) * dt
    rho = U[:, :, 0] - lag[:, None, None] * Xs[:, None, 6:9]
    f = U[:, :, 1]
    Rt = jnp.swapaxes(jax.vmap(rot_z)(Xs[:, 5]), -1, -2)  # (T, 3, 3) R_zᵀ
    Fx = _skew(f)  # (T, 4, 3, 3)
    tw = jnp.sum(jnp.cross(rho, f), axis=1)  # (T, 3) world torque
    inv_i = 1.0 / problem.inertia
    d_p = inv_i[None, :, None] * (Rt @ jnp.sum(cf * Fx, axis=1))
    d_v = inv_i[None, :, None] * (Rt @ (lag[:, None, None] * jnp.sum(Fx, axis=1)))
    ez_tw = jnp.stack([-tw[:, 1], tw[:, 0], jnp.zeros_like(tw[:, 0])], axis=-1)
    d_psi = -inv_i[None, :] * jnp.einsum("tab,tb->ta", Rt, ez_tw)
    d_f = inv_i[None, None, :, None] * jnp.einsum("tab,tjbc->tjac", Rt, _skew(rho))  # (T, 4, 3, 3)
    d_foot = -inv_i[None, None, :, None] * jnp.einsum("tab,tjbc->tjac", Rt, cf * Fx)[..., :2]  # (T, 4, 3, 2)
    z3 = jnp.zeros((T, 3, 3), dtype)
    acc_x = jnp.concatenate([
        jnp.zeros((T, 3, 12), dtype),
        jnp.concatenate([d_p, z3[..., :2], d_psi[..., None], d_v, z3], axis=-1)], axis=1)  # (T, 6, 12)
    lin_f = jnp.broadcast_to(jnp.eye(3, dtype=dtype) / problem.mass, (T, 4, 3, 3))
    acc_v = jnp.concatenate([
        jnp.concatenate([jnp.swapaxes(lin_f, 1, 2).reshape(T, 3, 12), jnp.zeros((T, 3, 8), dtype)], axis=-1),
        jnp.concatenate([jnp.swapaxes(d_f, 1, 2).reshape(T, 3, 12), jnp.swapaxes(d_foot, 1, 2).reshape(T, 3, 8)],
                        axis=-1)], axis=1)  # (T, 6, 20)
    w = jnp.concatenate([jnp.broadcast_to(0.5 * dt[:, None] ** 2, (T, 6)), jnp.broadcast_to(dt[:, None], (T, 6))],
                        axis=1)[..., None]  # (T, 12, 1)
    eye6 = jnp.eye(6, dtype=dtype)
    base = jnp.block([[eye6, jnp.zeros((6, 6), dtype)], [jnp.zeros((6, 6), dtype), eye6]])
    shift = jnp.concatenate([jnp.concatenate([jnp.zeros((6, 6), dtype), eye6], axis=1),
                             jnp.zeros((6, 12), dtype)], axis=0)
    A = base[None] + dt[:, None, None] * shift[None] + w * jnp.concatenate([acc_x, acc_x], axis=1)
    B = w * jnp.concatenate([acc_v, acc_v], axis=1)
    return A, B


def _derivatives(z, lam, problem, lay) -> _Derivatives:
    """Objective, constraints and exact reduced derivatives, condensed with dense matmuls.

    Forward rollout of (9); forward sensitivities ``Z_{i+1} = A_i Z_i + B_i E_i``
    (``B_i E_i`` is B_i's columns placed at stage i's own slot and foothold
    variables); backward costates ``λ_i = ℓ_x + A_iᵀλ_{i+1} + c_xᵀμ_i``.

    Everything per foot is computed per force slot (stance stage-foot): swing
    feet carry no force and their ``r`` is the constant ``r_ref``, so they add
    no curvature.  The cost (11)–(12) is a convex quadratic of (X, U), the
    reach (23) a quadratic of r, and U is affine in (x_i, v_i), so the
    Gauss–Newton part is exactly ``Jᵀ W J`` over the state rows ``Z_i`` and the
    stance lever-arm rows ``G_s = ∂r_s/∂z = E_foot,s − ∂p̂_i/∂z``.  Expanding
    ``G_sᵀ W_s G_s`` leaves one dense product: the ``∂p̂ᵀ∂p̂`` part joins the
    state weights, the foothold–state cross terms are a per-foothold sum and
    the rest is diagonal.  The only other curvature is the costate-weighted
    torque of (5), ``wᵀ R_z(ψ)ᵀ Σ_j ρ_j × f_j``, whose second derivatives in
    (ψ, ρ_j, f_j) are written in closed form below; its force columns are
    per-slot blocks and its ψ–ψ and ψ–ρ parts one ``(T, n)`` product.
    """
    T = problem.dt.shape[0]
    S, P = lay.slot_stage.shape[0], lay.hold_stage.shape[0]
    n = z.shape[0]
    dtype = z.dtype
    fs = _force_scale(problem)
    data = _stage_data(problem)
    to_stage, to_foot, to_hold = _slot_maps(lay, T, dtype)
    valid = lay.slot_valid.astype(dtype)
    V = _stage_variables(z, problem, lay)

    X, U = _rollout(V, problem)
    Xs = X[:-1]
    A, B = _stage_jacobians(Xs, V, data, problem)
    # B_i's force columns at the slots (S, 12, 3) and foothold columns (S, 12, 2), per newton and metre.
    B_f = jnp.einsum("st,sj,tajb->sab", to_stage, to_foot, B[:, :, :12].reshape(T, 12, 4, 3))
    B_p = jnp.einsum("st,sj,tajc->sac", to_stage, to_foot, B[:, :, 12:].reshape(T, 12, 4, 2))
    BE = jnp.concatenate([jnp.einsum("st,sab->tasb", to_stage, fs * B_f).reshape(T, 12, 3 * S),
                          jnp.einsum("st,sk,sac->takc", to_stage, to_hold, B_p).reshape(T, 12, 2 * P)], axis=-1)

    # Forward sensitivities Z_{i+1} = A_i Z_i + B_i E_i without a sequential loop.  A_i =
    # A0_i + N_i with A0_i = [[I, Δt I], [0, I]] (integration) and N_i = (Δt²/2; Δt)·∂a/∂x,
    # where (see _rollout) ∂a/∂x is zero but for the angular rows in the columns p̂, ψ
    # and ṗ, and ∂α_z/∂ψ = 0: the translation sensitivities integrate B_i E_i alone,
    # the yaw ones add the terms in those, roll and pitch the terms in all three.
    dv_e = BE[:, 6:, :]  # (T, 6, n) rate increments Δt ∂a/∂z
    dv_n = A[:, 9:, :]  # (T, 3, 12) Δt ∂α/∂x (columns p̂, ψ, ṗ; the ω block of A is the identity)
    dt = data.dt
    z_p, z_v = _integrate(0.0, 0.0, dv_e[:, :3], dt)  # (T+1, 3, n)
    dv_z = dv_e[:, 5] + jnp.sum(dv_n[:, 2, 0:3, None] * z_p[:-1] + dv_n[:, 2, 6:9, None] * z_v[:-1], axis=1)
    z_psi, z_wz = _integrate(0.0, 0.0, dv_z, dt)  # (T+1, n)
    dv_xy = dv_e[:, 3:5] + jnp.sum(dv_n[:, :2, 0:3, None] * z_p[:-1, None] + dv_n[:, :2, 6:9, None] * z_v[:-1, None],
                                   axis=2) + dv_n[:, :2, 5, None] * z_psi[:-1, None]
    z_th, z_wxy = _integrate(0.0, 0.0, dv_xy, dt)  # (T+1, 2, n)
    Z = jnp.concatenate([z_p, z_th, z_psi[:, None], z_v, z_wxy, z_wz[:, None]], axis=1)  # (T+1, 12, n)
    Zi = Z[:-1]

    # Per-slot quantities in the paper's variables.
    U = U.reshape(T, 4, 2, 3)
    at_slot = lambda a: jnp.einsum("st,sj,tj...->s...", to_stage, to_foot, a)  # noqa: E731
    r, f = at_slot(U[:, :, 0]), at_slot(U[:, :, 1])  # (S, 3)
    uref = at_slot(problem.uref.reshape(T, 4, 2, 3))
    Rm = to_foot @ problem.R.reshape(4, 6)  # (S, 6): weights of r_j, f_j
    act = to_stage @ data.active  # (S,) 0 for padding slots
    Zs = jnp.einsum("st,tan->san", to_stage, Zi)  # (S, 12, n) state sensitivity at the slot's stage
    E_foot = jnp.concatenate([jnp.zeros((S, 2, 3 * S), dtype),
                              jnp.einsum("sk,ac->sakc", to_hold, jnp.eye(2, dtype=dtype)).reshape(S, 2, 2 * P)],
                             axis=-1)
    G = jnp.concatenate([E_foot, jnp.zeros((S, 1, n), dtype)], axis=1) - Zs[:, :3]  # (S, 3, n) ∂r_s/∂z
    # Reach (23) at the slots.
    lmax = problem.lmax
    d = r - at_slot(data.hips_w)
    reach_g = jnp.where(lay.slot_valid, (jnp.sum(d**2, axis=-1) - lmax**2) / (2 * lmax), -1.0)
    jac_reach = jnp.einsum("sa,san->sn", d / lmax, G)
    mu = lam[4 * S:] * valid
    # Stage gradients of ℓ + μᵀc: through r (stance) and f.
    dl_dr = 2 * act[:, None] * Rm[:, :3] * (r - uref[:, 0]) + mu[:, None] * d / lmax  # (S, 3)
    dl_df = 2 * act[:, None] * Rm[:, 3:] * (f - uref[:, 1])
    lx = 2 * data.node_weight[:, None] * problem.Q[None, :] * (Xs - data.xd)
    lx = lx - jnp.pad(to_stage.T @ dl_dr, ((0, 0), (0, 9)))

    # Backward costates λ_i = ℓ_x,i + A_iᵀ λ_{i+1} the same way, in the reverse order: roll,
    # pitch and ω_x, ω_y integrate ℓ_x alone, ψ and ω_z add the N_iᵀ terms in those, p̂ and
    # ṗ the N_iᵀ terms in every angular costate.  A_i's Θ and ω rows equal N_i's in the
    # columns p̂, ṗ and (rows of roll, pitch, ω_x, ω_y) ψ.
    n_th, n_w = A[:, 3:6, :], A[:, 9:12, :]  # (T, 3, 12)
    terminal = 2 * problem.QT * (X[-1] - problem.xd[-1])

    k_back, c_last = _costate_matrices(dt)

    def backward(g_pos, g_vel, last_pos, last_vel):
        """``λ_{i+1}`` (i = 0..T−1) of ``λ_i = g_i + A0_iᵀ λ_{i+1}`` for one pair of (angle, rate) rows."""
        g = jnp.concatenate([g_pos, g_vel], axis=0).reshape(2 * T, -1)
        out = (k_back @ g).reshape((2,) + g_pos.shape)
        cb = c_last.reshape((-1,) + (1,) * (g_pos.ndim - 1))
        return last_pos[None] + out[0], last_vel[None] + cb * last_pos[None] + out[1]

    c_th, c_wxy = backward(lx[:, 3:5], lx[:, 9:11], terminal[3:5], terminal[9:11])
    c_psi, c_wz = backward(lx[:, 5] + jnp.sum(n_th[:, :2, 5] * c_th + n_w[:, :2, 5] * c_wxy, axis=1), lx[:, 11],
                           terminal[5], terminal[11])
    c_ang = jnp.concatenate([c_th, c_psi[:, None]], axis=1)
    c_rate = jnp.concatenate([c_wxy, c_wz[:, None]], axis=1)
    n_term = jnp.sum(n_th * c_ang[..., None] + n_w * c_rate[..., None], axis=1)  # (T, 12): N_iᵀ λ_{i+1}
    c_p, c_v = backward(lx[:, 0:3] + n_term[:, 0:3], lx[:, 6:9] + n_term[:, 6:9], terminal[0:3], terminal[6:9])
    costate = jnp.concatenate([c_p, c_ang, c_v, c_rate], axis=1)  # costate[i] = λ_{i+1}, stage i's multiplier
    cs = to_stage @ costate  # (S, 12)
    grad = jnp.concatenate([(fs * (dl_df + jnp.einsum("sab,sa->sb", B_f, cs))).reshape(-1),
                            (to_hold.T @ (dl_dr[:, :2] + jnp.einsum("sac,sa->sc", B_p, cs))).reshape(-1)])

    # Gauss–Newton part.  W_r = lever-arm weights (cost and reach curvature).
    Wr = valid[:, None] * (2 * act[:, None] * Rm[:, :3] + mu[:, None] / lmax)  # (S, 3)
    Wx = 2 * jnp.concatenate([data.node_weight[:, None] * problem.Q[None, :], problem.QT[None]], axis=0)  # (T+1, 12)
    Wx = Wx + jnp.pad(to_stage.T @ Wr, ((0, 1), (0, 9)))  # the ∂p̂ᵀ W_r ∂p̂ part of G_sᵀ W_r G_s
    # Σ_i Z_iᵀ W_i Z_i through the integration: each of the six (position, rate) channels
    # c has Z_q = K_q δ_c, Z_v = K_v δ_c (δ_c (T, n) its rate increments), so its part is
    # δ_cᵀ (K_qᵀ W_q K_q + K_vᵀ W_v K_v) δ_c: one product over 6T rows instead of 12(T+1).
    k_pos, k_vel, _ = _integration_matrices(dt)
    w_c = (jnp.einsum("it,ic,is->cts", k_pos, Wx[:, :6], k_pos)
           + jnp.einsum("it,ic,is->cts", k_vel, Wx[:, 6:], k_vel))  # (6, T, T)
    dv_c = jnp.concatenate([jnp.swapaxes(dv_e[:, :3], 0, 1), jnp.swapaxes(dv_xy, 0, 1), dv_z[None]], axis=0)
    H_gn = jnp.einsum("cts,csn->ctn", w_c, dv_c).reshape(6 * T, n).T @ dv_c.reshape(6 * T, n)
    cross = -jnp.einsum("sk,sa,san->kan", to_hold, Wr[:, :2], Zs[:, :2]).reshape(2 * P, n)  # E_footᵀ W_r (−∂p̂)
    cross = jnp.concatenate([jnp.zeros((3 * S, n), dtype), cross], axis=0)
    diag = jnp.concatenate([(2 * fs**2 * act[:, None] * Rm[:, 3:]).reshape(-1), (to_hold.T @ Wr[:, :2]).reshape(-1)])
    H_gn = H_gn + cross + cross.T + jnp.diag(diag)

    # Torque curvature: s_i = a·Σ_j ρ_j × f_j with a = R_z(ψ) w, w = (Δt²/2 λ_Θ + Δt λ_ω)/Ī,
    # ρ_j = r_j − arm_lag Δt ṗ.  ∂²s/∂ρ∂f = −[a]×, ∂²s/∂ψ∂ρ_j = f_j × a', ∂²s/∂ψ∂f_j = a' × ρ_j,
    # ∂²s/∂ψ² = Σ_j a''·(ρ_j × f_j), with a' = e_z × a and a'' = e_z × a'.
    dt = problem.dt
    wv = (0.5 * dt[:, None] ** 2 * costate[:, 3:6] + dt[:, None] * costate[:, 9:12]) / problem.inertia[None, :]
    a = to_stage @ jax.vmap(lambda ang, v: rot_z(ang) @ v)(Xs[:, 5], wv)  # (S, 3)
    zero = jnp.zeros_like(a[:, 0])
    a1 = jnp.stack([-a[:, 1], a[:, 0], zero], axis=-1)
    a2 = jnp.stack([-a[:, 0], -a[:, 1], zero], axis=-1)
    lag = to_stage @ (arm_lag_of(problem) * dt)  # (S,)
    rho = r - lag[:, None] * (to_stage @ Xs[:, 6:9])
    P_rho = G - lag[:, None, None] * Zs[:, 6:9]  # (S, 3, n)
    P_psi = Zi[:, 5, :]  # (T, n)
    # Force columns (slot s, component b): Σ_c ∂ρ_c ∂f_b (−[a]×)_cb + ∂ψ (a' × ρ)_b, per f_s.
    M_f = fs * (jnp.einsum("scn,scb->nsb", P_rho, -_skew(a))
                + jnp.einsum("sn,sb->nsb", Zs[:, 5], jnp.cross(a1, rho))).reshape(n, 3 * S)
    # ρ–ψ and ψ–ψ parts: Σ_s (∂ρ_sᵀ (f_s × a')) ∂ψ_iᵀ + ½ Σ_i h_i ∂ψ_i ∂ψ_iᵀ, as one (T, n) product.
    u = to_stage.T @ jnp.einsum("scn,sc->sn", P_rho, jnp.cross(f, a1))
    h = to_stage.T @ jnp.sum(a2 * jnp.cross(rho, f), axis=-1)
    M = (u + 0.5 * h[:, None] * P_psi).T @ P_psi
    M = M + jnp.pad(M_f, ((0, 0), (0, n - 3 * S)))
    H = H_gn + M + M.T

    mu_f = problem.mu
    one = jnp.ones_like(mu_f)
    blk = jnp.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, -1.0, 0.0]], dtype)
    blk = blk.at[:, 2].set(-mu_f * one)  # (4, 3): rows of (24) for one slot
    blocks = jnp.where(lay.slot_valid[:, None, None], blk[None], 0.0)  # (S, 4, 3)
    jac_fric = jnp.einsum("sab,st->satb", blocks, jnp.eye(S, dtype=dtype)).reshape(4 * S, 3 * S)
    jac_fric = jnp.concatenate([jac_fric, jnp.zeros((4 * S, n - 3 * S), dtype)], axis=1)
    g = jnp.concatenate([_friction(z, problem, lay), reach_g])
    jac_g = jnp.concatenate([jac_fric, jac_reach], axis=0)
    cost_i = jax.vmap(_stage_cost, in_axes=(0, 0, 0, None))(Xs, V, data, problem)
    f_val = (jnp.sum(cost_i) + jnp.sum(problem.QT * (problem.xd[-1] - X[-1]) ** 2)
             + jnp.sum(problem.Q * (problem.xd[0] - problem.x0) ** 2) * data.active[0])
    return _Derivatives(f=f_val, g=g, grad_l=grad + jac_fric.T @ lam[: 4 * S], hess_l=H, jac_g=jac_g, hess_gn=H_gn)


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


def _barrier(jac_g, D, n):
    """``J_gᵀ diag(D) J_g`` using the structure of the rows.

    The friction rows (24) of slot s touch only that slot's three force
    variables, so their part is block diagonal (S blocks of 3 × 3); only the
    S reach rows are dense.
    """
    m = jac_g.shape[0]
    S = m // 5
    jf = jnp.einsum("sasb->sab", jac_g[: 4 * S, : 3 * S].reshape(S, 4, S, 3))  # (S, 4, 3) diagonal blocks
    blocks = jnp.einsum("sa,sab,sac->sbc", D[: 4 * S].reshape(S, 4), jf, jf)
    fric = jnp.einsum("sbc,st->sbtc", blocks, jnp.eye(S, dtype=D.dtype)).reshape(3 * S, 3 * S)
    fric = jnp.pad(fric, ((0, n - 3 * S), (0, n - 3 * S)))
    jr = jac_g[4 * S:]
    return fric + (jr.T * D[4 * S:][None, :]) @ jr


# Levenberg–Marquardt damping of the Gauss–Newton matrix, δ = 1 in the scaled variables
# (forces / f_s, footholds in m): negligible against the cost curvature except along
# directions the cost barely sees.  With R = 0 (Table III cases A–C) those made the
# Gauss–Newton step huge and every accepted step ≈ 0.
_GN_DAMPING = 1.0
# Proximal weight of the exact-Hessian matrix where the input regularisation R of (11)
# is zero (Table III cases A–C): there the cost is flat along internal forces (a
# stance pair's push along the line between its feet moves no state) and the
# optimum is a manifold, not a point.  ``δ (δ / (δ + c_R))²`` per variable, with c_R
# R's own curvature (scaled variables): δ where R = 0; with Table I's R (case D)
# c_R ≥ 13 (vertical forces), so at most 5e-4 δ, far below the cost curvature.
_PROX = 0.3


def _proximal_weights(problem: Problem, lay: Layout):
    """Diagonal proximal weights (n,) of the exact-Hessian matrix, in the scaled variables.

    A variable whose R weight gives it curvature c_R ≫ δ gets ≈ 0; one with R = 0
    gets δ = ``_PROX``: a proximal-point (Levenberg–Marquardt) term that picks a
    point of a flat optimal set without moving the optimum.
    """
    T = problem.dt.shape[0]
    dtype = problem.x0.dtype
    to_stage, to_foot, to_hold = _slot_maps(lay, T, dtype)
    act = to_stage @ (problem.dt > 0).astype(dtype)
    Rm = to_foot @ problem.R.reshape(4, 6)  # (S, 6): weights of r_j, f_j
    fs = _force_scale(problem)
    c_r = jnp.concatenate([(2 * fs**2 * act[:, None] * Rm[:, 3:]).reshape(-1),
                           (to_hold.T @ (2 * act[:, None] * Rm[:, :2])).reshape(-1)])
    var_mask, _ = _masks(lay)
    return jnp.where(var_mask, _PROX * (_PROX / (_PROX + c_r)) ** 2, 0.0)


def _factor(der: _Derivatives, s, lam, var_mask, prox, differentiable: bool = False, gn_lazy: bool = False):
    """Cholesky of the Newton matrix with as much of the exact Hessian as keeps it positive definite.

    ``∇²L = H_gn + H_dyn``: ``H_gn`` (cost and reach curvature) is positive
    semi-definite and scaled like the problem; ``H_dyn`` (costate-weighted
    curvature of the bilinear ``r × f`` dynamics) makes ∇²L indefinite far from
    a solution.  The matrix used is ``H_gn + H_dyn + P`` (Newton, with the
    proximal weights ``P`` of :func:`_proximal_weights`, zero unless R is) where
    it factorises, else ``H_gn + δI`` (damped Gauss–Newton, ``_GN_DAMPING``): a
    descent direction without a guessed shift.

    ``differentiable`` selects the plain-JAX factorisation (reverse-mode
    differentiable, for the unrolled mode) over the LAPACK/blocked dispatch.

    Returns:
        differentiable: ``(factor, theta)`` with θ ∈ {0, 1} chosen;
        otherwise ``((exact_factor, gauss_newton_factor), exact_ok)`` — the
        caller picks the direction (see ``_step``); with ``gn_lazy`` the
        Gauss–Newton matrix itself, for the caller to factorise if needed.
    """
    pad = jnp.diag(jnp.where(var_mask, 0.0, 1.0))  # padding variables: unit diagonal
    base = der.hess_gn + pad
    # A relative 1e-10 on the diagonal keeps the θ = 0 matrix regular in directions
    # the cost ignores (the R = 0 cases of Table III).  Relative to the cost curvature,
    # before the barrier: on an active row λ/s grows as 1/μ, and 1e-10 of the barrier
    # block's diagonal would be a shift of order one in the directions tangent to the
    # active set, which bends every Newton direction there and every gradient.
    base = base + 1e-10 * jnp.diag(jnp.abs(jnp.diag(base)) + 1.0)
    base = base + _barrier(der.jac_g, lam / s, var_mask.shape[0])
    h_dyn = der.hess_l - der.hess_gn
    damping = _GN_DAMPING * jnp.diag(var_mask.astype(base.dtype))
    prox = jnp.diag(prox)
    if differentiable:
        # Pick θ without differentiating the trial factorisations (a failed one is
        # NaN, which would leak into the gradient through the selection), then
        # factorise the chosen matrix once.
        ok = jnp.all(jnp.isfinite(_linalg.cholesky(lax.stop_gradient(base + h_dyn + prox)).L))
        theta = jnp.where(ok, 1.0, 0.0).astype(s.dtype)
        return _linalg.cholesky(base + theta * (h_dyn + prox) + (1 - theta) * damping), theta
    f_exact = _linalg.factor(base + h_dyn + prox)
    gn = base + damping
    if gn_lazy:
        return (f_exact, gn), jnp.all(jnp.isfinite(f_exact.L))
    f_gn = _linalg.factor(gn)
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
    # ‖∇f‖∞ at the starting point / _GRADIENT_SCALE (set by the first iteration)
    start_gradient: jnp.ndarray


def _masks(lay: Layout):
    var = jnp.concatenate([jnp.repeat(lay.slot_valid, 3), jnp.repeat(lay.hold_valid, 2)])
    con = jnp.concatenate([jnp.repeat(lay.slot_valid, 4), lay.slot_valid])
    return var, con


_LINE_SEARCH_STEPS = 6
# An exact-Hessian step cut this many times by the line search is replaced by the
# Gauss–Newton one (when that one's accepted step is longer).
_EXACT_MAX_BACKTRACK = 3
# Below this primal infeasibility (scaled units) steps must decrease the barrier objective.
_THETA_MIN = 1e-4
# Stationarity is relative to the larger of ‖∇f‖∞ at the iterate and ‖∇f‖∞ at the start
# over this: IPOPT's gradient-based objective scaling (nlp_scaling_max_gradient = 100)
# applies the latter.  With no active constraint ∇f → 0, and the first alone would make
# the test absolute (‖∇L‖∞ ≤ 1e-6 on costs of ~1e3 with start gradients ~1e5).
_GRADIENT_SCALE = 100.0


def _max_step(v, dv):
    ratio = jnp.where(dv < 0, -v / jnp.where(dv < 0, dv, -1.0), jnp.inf)
    return jnp.minimum(1.0, jnp.min(ratio))


def _step(state: _State, problem: Problem, lay: Layout, options: SolverOptions, max_iter: int,
          prox) -> _State:
    """One interior-point iteration; ``prox`` is :func:`_proximal_weights` (constant, computed once by ``_run``)."""
    z, s, lam = state.z, state.s, state.lam
    var_mask, con_mask = _masks(lay)
    der = _derivatives(z, lam, problem, lay)
    m = jnp.maximum(jnp.sum(con_mask), 1)
    grad_f = der.grad_l - der.jac_g.T @ lam
    start_gradient = jnp.where(state.k == 0, jnp.max(jnp.abs(grad_f)) / _GRADIENT_SCALE, state.start_gradient)
    scale = jnp.maximum(jnp.maximum(1.0, jnp.max(jnp.abs(grad_f))), start_gradient)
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

    # Step acceptance (a one-point filter, after IPOPT's): with θ = ‖g + s‖₁ the primal
    # infeasibility and ψ = f − μ Σ log s the barrier objective, accept the longest of
    # the candidate steps that reduces θ, or — once nearly feasible — passes an Armijo
    # test on ψ.  An ℓ1 merit with its penalty above the (large) reach multipliers
    # rejected good Newton steps near active reach constraints (Maratos effect).
    theta0 = jnp.sum(jnp.where(con_mask, jnp.abs(r_p), 0.0))
    feasible = theta0 <= _THETA_MIN

    def log_slacks(ss):
        return jnp.sum(jnp.where(con_mask, jnp.log(jnp.where(con_mask, ss, 1.0)), 0.0))

    def acceptance(d):
        dz, ds, _, ap, _, mu_t = d
        psi0 = der.f - mu_t * log_slacks(s)
        slope = (der.grad_l - der.jac_g.T @ lam) @ dz - mu_t * jnp.sum(jnp.where(con_mask, ds / s, 0.0))

        def acceptable(a):
            cost, gg = _cost_and_constraints(z + a * dz, problem, lay)
            ss = jnp.where(con_mask, s + a * ds, 1.0)
            theta_a = jnp.sum(jnp.where(con_mask, jnp.abs(gg + ss), 0.0))
            psi_a = cost - mu_t * log_slacks(ss)
            # Round-off slack (IPOPT does the same): at a solution the predicted decrease is below
            # the round-off of ψ, and an exact test would cut good Newton steps there.
            armijo = psi_a <= psi0 + 1e-4 * a * jnp.minimum(slope, 0.0) + 10 * jnp.finfo(psi0.dtype).eps * jnp.abs(psi0)
            lenient = (theta_a <= (1 - 1e-5) * theta0) | (psi_a <= psi0 - 1e-5 * theta0)
            return jnp.where(feasible & (slope < 0), armijo, lenient | armijo) & jnp.isfinite(psi_a)

        return acceptable, ap * 0.5 ** jnp.arange(_LINE_SEARCH_STEPS, dtype=z.dtype)

    def line_search(d, usable=True):
        """Index of the first acceptable candidate step (the last one if none is)."""
        acceptable, alphas = acceptance(d)

        def untried(c):
            return usable & ~c[1] & (c[0] < _LINE_SEARCH_STEPS - 1)

        def next_candidate(c):
            return c[0] + 1, acceptable(alphas[c[0] + 1])

        k_ls, _ = lax.while_loop(untried, next_candidate, (jnp.zeros((), jnp.int32), acceptable(alphas[0])))
        return k_ls

    if options.unrolled:  # reverse-differentiated: all candidates at once
        L, exact = _factor(der, s, lam, var_mask, prox, differentiable=True)
        d = direction(L, _linalg.cho_solve)
        acceptable, alphas = acceptance(d)
        ok = jax.vmap(acceptable)(alphas)
        k_ls = jnp.where(jnp.any(ok), jnp.argmax(ok), _LINE_SEARCH_STEPS - 1)
    else:
        (f_exact, gn_matrix), exact_ok = _factor(der, s, lam, var_mask, prox, gn_lazy=True)

        def along(factor):
            def search(_):
                d_f = direction(factor(), _linalg.solve)
                return d_f, line_search(d_f)
            return search

        def skipped(_):
            zero = jnp.zeros((), z.dtype)
            return ((jnp.zeros_like(z), jnp.zeros_like(s), jnp.zeros_like(lam), zero, zero, zero),
                    jnp.zeros((), jnp.int32))

        # Where ∇²L is not positive definite (typically the first iterations of a
        # perturbed problem), no exact direction.  The exact-Hessian matrix can also be
        # positive definite only thanks to the barrier term; its direction then runs into
        # the bounds (fraction-to-boundary step ≈ 0) or is cut by the line search.  Then
        # the damped Gauss–Newton direction is taken where its accepted step is longer.
        # Real branches when solved one at a time; under vmap both sides of each run, so
        # each direction is computed once.
        d_exact, k_exact = lax.cond(exact_ok, along(lambda: f_exact), skipped, None)
        good = exact_ok & (d_exact[3] >= 0.5) & (k_exact < _EXACT_MAX_BACKTRACK)
        d_gn, k_gn = lax.cond(good, skipped, along(lambda: _linalg.factor(gn_matrix)), None)
        exact = good | (exact_ok & (d_exact[3] * 0.5 ** k_exact >= d_gn[3] * 0.5 ** k_gn))
        pick = lambda a, b: jnp.where(exact, a, b)  # noqa: E731
        d, k_ls = jax.tree_util.tree_map(pick, d_exact, d_gn), pick(k_exact, k_gn)
    dz, ds, dl, ap, ad, mu_t = d
    ap = ap * 0.5 ** k_ls.astype(z.dtype)
    lam_new = jnp.where(con_mask, lam + ad * dl, 0.0)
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
        start_gradient=start_gradient,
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
                  status=jnp.asarray(Status.MAX_ITERATIONS, jnp.int32), stationarity=zero, complementarity=zero,
                  start_gradient=zero)


def _run(z0, problem, lay, options: SolverOptions) -> _State:
    state = _initial_state(z0, problem, lay)
    max_iter = options.max_iterations
    prox = _proximal_weights(problem, lay)
    if options.unrolled:
        # lax.cond, not a masked update, skips finished iterations: their
        # (unused) derivatives may be non-finite and would poison the gradient.
        def body(st, _):
            return lax.cond(st.done, lambda x: x, lambda x: _step(x, problem, lay, options, max_iter, prox), st), None

        state, _ = lax.scan(body, state, None, length=max_iter + 1)
        return state
    return lax.while_loop(lambda st: ~st.done, lambda st: _step(st, problem, lay, options, max_iter, prox), state)


def _solve_implicit(options, z0, problem, lay):
    return _run(z0, problem, lay, options)


_solve_implicit = jax.custom_vjp(_solve_implicit, nondiff_argnums=(0,))


def _fwd(options, z0, problem, lay):
    state = _run(z0, problem, lay, options)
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


def _adjoint(der: _Derivatives, s, lam, var_mask, rhs) -> _Adjoint:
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
    pad = jnp.diag(jnp.where(var_mask, 0.0, 1.0))
    factor = _linalg.factor(der.hess_l + pad + _barrier(jac, d_cap, var_mask.shape[0]))

    def precondition(r_w, r_y):  # [[∇²L, Jᵀ], [J, −1/d_cap]]⁻¹ (r_w, r_y)
        w = _linalg.solve(factor, r_w + jac.T @ (d_cap * r_y))
        return _Adjoint(w=w, y=d_cap * (jac @ w - r_y))

    x = precondition(rhs, jnp.zeros_like(s))
    for _ in range(_ADJOINT_REFINEMENTS):
        r_w = rhs - der.hess_l @ x.w - jac.T @ x.y - pad @ x.w
        r_y = -(jac @ x.w - E * x.y)
        dx = precondition(r_w, r_y)
        x = _Adjoint(w=x.w + dx.w, y=x.y + dx.y)
    return x


def _converged(state: _State, lay: Layout):
    """A solve with a solution map to differentiate: converged, and its layout held every slot."""
    return (state.status == Status.SUCCESS) & ~lay.overflow


def _bwd(options, res, cot):
    """Cotangent of the problem data: ``−(∂θ∇L)ᵀ w − (∂θ g)ᵀ y`` with ``(w, y)`` of :func:`_adjoint`.

    Zero where the solve did not converge (its status says so) or the KKT
    matrix is singular there: a batch's gradient is never NaN.
    """
    state, problem, lay = res
    z, s, lam = state.z, state.s, state.lam
    var_mask, _ = _masks(lay)
    der = _derivatives(z, lam, problem, lay)
    # The KKT matrix itself: the proximal term only steers iterates (an R = 0 problem
    # has no unique solution to differentiate).
    adj = _adjoint(der, s, lam, var_mask, jnp.where(var_mask, cot.z, 0.0))
    S = lay.slot_stage.shape[0]

    def conditions(prob):
        def lagrangian(zz):
            return _cost(zz, prob, lay) + jnp.dot(lam[: 4 * S], _friction(zz, prob, lay)) + jnp.dot(
                lam[4 * S:], _reach(zz, prob, lay))

        return jax.grad(lagrangian)(z), _constraints(z, prob, lay)

    _, vjp = jax.vjp(conditions, problem)
    (p_bar,) = vjp((-adj.w, -adj.y))
    usable = _converged(state, lay) & jnp.all(jnp.isfinite(adj.w)) & jnp.all(jnp.isfinite(adj.y))
    p_bar = jax.tree_util.tree_map(
        lambda x, t: None if x is None else (jnp.where(usable, x, jnp.zeros_like(x))
                                             if jnp.issubdtype(t.dtype, jnp.inexact) else None),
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
        # A solve that did not converge has no solution map to differentiate: its
        # cotangent is zero (the status flags it), also along the paths that bypass z*
        # (the rollout from x̂_0, the objective), so a batch's gradient is never NaN
        # and never half of a derivative.
        converged = _converged(state, lay)
        problem = jax.tree_util.tree_map(
            lambda a: jnp.where(converged, a, lax.stop_gradient(a)) if jnp.issubdtype(a.dtype, jnp.inexact) else a,
            problem)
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


def batch_chunk(chunk, batch_size: int) -> int:
    """Resolve a ``chunk`` argument: how many batch members run in lock step (vmapped).

    ``"auto"`` is 1 on the CPU and the whole batch on an accelerator.  On the
    CPU the problems are small, XLA runs batched small operations at a low
    fraction of peak, and a vmapped ``while_loop`` runs every member for as
    many iterations as its slowest one; one member at a time (``lax.map``)
    lets each stop at its own iteration count, which is the faster of the two
    on the CPU today (``benchmarks/RESULTS.md``, solver benchmark §(b)).  On a
    GPU the batch is the parallelism, so it is vmapped whole.
    """
    if chunk == "auto":
        return 1 if jax.default_backend() == "cpu" else max(int(batch_size), 1)
    if chunk is None:
        return max(int(batch_size), 1)
    if isinstance(chunk, bool) or not isinstance(chunk, (int, np.integer)) or chunk < 1:
        raise ValueError(f"chunk must be a positive integer, None (vmap the whole batch) or 'auto', got {chunk!r}")
    return int(chunk)


def map_batch(fn, xs, chunk: int):
    """``fn`` over the leading axis of the pytree ``xs``: ``chunk`` members at a time vmapped, chunks in sequence."""
    size = jax.tree_util.tree_leaves(xs)[0].shape[0]
    if chunk >= size and chunk > 1:
        return jax.vmap(fn)(xs)
    return lax.map(fn, xs, batch_size=None if chunk == 1 else chunk)


def _solve_batch(problem, init, options, chunk):
    return map_batch(lambda a: solve(a[0], options, a[1]), (problem, init), chunk)


_solve_batch_jit = jax.jit(_solve_batch, static_argnames=("options", "chunk"))


def solve_problem(problem: Problem, options: SolverOptions | None = None, init: Guess | None = None, *,
                  chunk: int | str | None = "auto") -> Solution:
    """Validated, compiled entry point for a concrete problem (batched along leading axes).

    Sizes the slots tightly when ``options`` leaves them open, checks shapes and
    finiteness before compiling, and maps over any leading batch axes.

    Args:
        problem: a :class:`~jaxmpc.Problem`, optionally with leading batch axes.
        options: :class:`SolverOptions`.
        init: optional :class:`Guess` (with the same batch axes).
        chunk: batch members solved in lock step (vmapped); chunks run in
            sequence.  ``None`` vmaps the whole batch; ``"auto"`` (default)
            picks per backend (:func:`batch_chunk`).  Results do not depend on it.

    Raises:
        ValueError: for malformed problems (wrong shapes, NaN data) or a bad ``chunk``.
    """
    _validate_problem(problem)
    _validate_guess(init, problem)
    options = SolverOptions() if options is None else options
    if options.max_slots is None or options.max_footholds is None:
        slots, holds = required_sizes(problem)
        options = dataclasses.replace(options, max_slots=options.max_slots or slots,
                                      max_footholds=options.max_footholds or holds)
    batch = np.shape(problem.x0)[:-1]
    if not batch:
        return _solve_jit(problem, options=options, init=init)
    size = int(np.prod(batch))
    chunk = batch_chunk(chunk, size)
    flat = lambda a: None if a is None else jnp.reshape(a, (size,) + jnp.shape(a)[len(batch):])  # noqa: E731
    is_none = lambda a: a is None  # noqa: E731
    out = _solve_batch_jit(jax.tree_util.tree_map(flat, problem, is_leaf=is_none),
                           jax.tree_util.tree_map(flat, init, is_leaf=is_none), options=options, chunk=chunk)
    return jax.tree_util.tree_map(lambda a: jnp.reshape(a, batch + a.shape[1:]), out)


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


def _validate_guess(init: Guess | None, problem: Problem) -> None:
    """An initial guess must match the problem's stages and batch axes and be finite.

    Inside the compiled solver a short ``X`` would be read with clamped
    gathers (silently wrong footholds) and a NaN would surface only as
    ``NONFINITE`` with a NaN solution: both are refused here.
    """
    if init is None:
        return
    if not isinstance(init, Guess):
        raise ValueError(f"init must be a jaxmpc.Guess or None, got {type(init).__name__}")
    dt = np.asarray(problem.dt)
    T, batch = dt.shape[-1], dt.shape[:-1]
    for name, shape in (("X", (T + 1, 12)), ("U", (T, 24))):
        value = np.asarray(getattr(init, name))
        if value.shape != batch + shape:
            raise ValueError(f"init.{name} must have shape {batch + shape} (the problem has {T} stages), "
                             f"got {value.shape}")
        if value.dtype.kind not in "fiu":
            raise ValueError(f"init.{name} must be real-valued, got dtype {value.dtype}")
        if not np.all(np.isfinite(value)):
            raise ValueError(f"init.{name} must be finite (got NaN or inf)")
