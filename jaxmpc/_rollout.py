"""The reformulated problem: free variables → the paper's (X, U), cost (11) and inequalities (23)–(24).

Every equality of SPEC §7 is eliminated exactly:

* states follow from the dynamics (9)–(10) by a forward rollout from x̂_0;
* each stance of foot j within the horizon has one world foothold
  ``(x, y, 0)``; then the ground (22), continuity (25) and kept-foothold
  constraints hold by construction, with ``r_ij = p_j − p̂_i`` — this also
  removes the redundant rows of SPEC §7 instead of failing on them;
* swing forces are zero; a swing foot's ``r`` acts on nothing and sits at its
  optimum ``r_ref``; padding stages carry nothing.

What remains is a small dense NLP in ``z = (stance forces / f_s, new
footholds)`` (``f_s = m‖g‖/4`` scales forces to O(1); slots:
:mod:`jaxmpc._layout`) with the friction pyramid (24) (linear in z) and
reach (23) as inequalities ``g(z) ≤ 0``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxmpc._gaits import node_times
from jaxmpc._layout import Layout, force_scale, slot_maps
from jaxmpc._problem import Problem, arm_lag_of, objective
from jaxmpc._rotations import rot_z

__all__ = ["StageData", "constraints", "cost", "cost_and_constraints", "decode", "friction", "integrate",
           "integration_matrices", "reach", "reach_of", "rollout", "stage_data", "stage_input",
           "stage_variables"]


# Per-stage view (trajax style): stage i has state x_i and its own variables
# v_i = (f_i1..f_i4 (world, N), foot_i1..foot_i4 (world xy, m)) ∈ R²⁰, an affine
# image v_i = E_i z + c_i of the free variables.  The physics is written once
# per stage and lifted over stages with vmap.


class StageData(NamedTuple):
    """One stage's data (leading axis T when lifted over the horizon)."""

    dt: jnp.ndarray  # ()
    active: jnp.ndarray  # () 1 for real stages, 0 for padding
    contact: jnp.ndarray  # (4,)
    r_ref: jnp.ndarray  # (4, 3)
    xd: jnp.ndarray  # (12,)
    uref: jnp.ndarray  # (24,)
    hips_w: jnp.ndarray  # (4, 3) hips rotated by the desired yaw
    node_weight: jnp.ndarray  # () 0 at node 0 (x̂_0 is fixed), else active


def stage_input(x, v, d: StageData):
    """The paper's input ``u_i = (r_1, f_1, …, r_4, f_4)`` (24,) of stage i.

    In stance ``r = (p_j, 0) − p̂`` (the foothold on the ground), in swing ``r_ref``.
    """
    f = v[:12].reshape(4, 3)
    foot = v[12:].reshape(4, 2)
    r_stance = jnp.concatenate([foot - x[None, :2], jnp.broadcast_to(-x[2], (4, 1))], axis=-1)
    r = jnp.where(d.contact[:, None], r_stance, d.r_ref)
    return jnp.stack([r, f], axis=1).reshape(24)


def stage_data(problem: Problem) -> StageData:
    """The per-stage data of the whole horizon, (T, ...) leaves."""
    T = problem.dt.shape[0]
    active = (problem.dt > 0).astype(problem.x0.dtype)
    hips_w = jax.vmap(lambda a: (rot_z(a) @ problem.hips.T).T)(problem.psi_d)
    return StageData(dt=problem.dt, active=active, contact=problem.contact,
                      r_ref=problem.uref.reshape(T, 4, 2, 3)[:, :, 0, :], xd=problem.xd[:-1], uref=problem.uref,
                      hips_w=hips_w, node_weight=active.at[0].set(0.0))


def integration_matrices(dt):
    """``(K_q, K_v)`` (T+1, T) with ``q_i = q_0 + t_i q̇_0 + (K_q δ)_i`` and ``q̇_i = q̇_0 + (K_v δ)_i``.

    The closed form of (9)'s ``q_{i+1} = q_i + Δt_i q̇_i + Δt_i/2 δ_i``,
    ``q̇_{i+1} = q̇_i + δ_i`` for rate increments ``δ_i = Δt_i a_i``:
    ``(K_v)_{ik} = [k < i]`` and ``(K_q)_{ik} = [k < i] (t_i − t_k − Δt_k/2)``,
    ``t_i = Σ_{k<i} Δt_k``.  Also returns ``t`` (T+1,).
    """
    T = dt.shape[0]
    t = node_times(dt)
    before = jnp.arange(T)[None, :] < jnp.arange(T + 1)[:, None]  # k < i
    k_pos = jnp.where(before, t[:, None] - t[None, :-1] - 0.5 * dt[None, :], 0.0)
    return k_pos, before.astype(dt.dtype), t


def integrate(pos0, vel0, dv, dt):
    """Positions and rates (T+1, ...) from the rate increments ``dv`` (T, ...): see :func:`integration_matrices`.

    One small matmul (``jnp.cumsum`` lowers to a reduce-window, several times
    slower at these sizes); trailing axes (sensitivities) allowed.
    """
    T = dt.shape[0]
    k_pos, k_vel, t = integration_matrices(dt)
    out = (jnp.concatenate([k_pos, k_vel], axis=0) @ dv.reshape(T, -1)).reshape((2, T + 1) + dv.shape[1:])
    tb = t.reshape((-1,) + (1,) * (dv.ndim - 1))
    pos0, vel0 = (jnp.reshape(a, (1,) * (dv.ndim - jnp.ndim(a)) + jnp.shape(a)) for a in (pos0, vel0))
    return pos0 + tb * vel0 + out[0], vel0 + out[1]


def rollout(V, problem: Problem):
    """The rollout of (9) from ``x̂_0`` given the stage variables ``V`` (T, 20): ``(X (T+1, 12), U (T, 24))``.

    Equal to stepping :func:`jaxmpc.discrete_dynamics` stage by stage, but
    without a sequential loop: in (5)–(10) nothing depends on roll, pitch or the
    body rates, the linear acceleration ``Σf/m + g`` on nothing of the state, and
    the yaw acceleration ``τ_z/I_z`` only on the positions and velocities (``R_z``
    leaves the z torque unchanged).  So the translation, then the yaw, then roll
    and pitch are each a double cumulative sum of known accelerations.
    """
    dt = problem.dt
    T = dt.shape[0]
    data = stage_data(problem)
    x0 = problem.x0
    f = V[:, :12].reshape(T, 4, 3)
    foot = V[:, 12:].reshape(T, 4, 2)
    stance = data.contact[..., None]
    f_net = jnp.sum(f, axis=1)
    p, v = integrate(x0[0:3], x0[6:9], dt[:, None] * (f_net / problem.mass + problem.gravity[None]), dt)
    # World torque Σ_j ρ_j × f_j with ρ_j = r_j − lag Δt ṗ and, in stance, r_j = (p_j, 0) − p̂ (as stage_input).
    r_fixed = jnp.where(stance, jnp.concatenate([foot, jnp.zeros((T, 4, 1), foot.dtype)], axis=-1), data.r_ref)
    f_stance = jnp.sum(jnp.where(stance, f, 0.0), axis=1)
    lag = arm_lag_of(problem) * dt
    tw = (jnp.sum(jnp.cross(r_fixed, f), axis=1) - jnp.cross(p[:-1], f_stance)
          - lag[:, None] * jnp.cross(v[:-1], f_net))
    inv_i = 1.0 / problem.inertia
    psi, wz = integrate(x0[5], x0[11], dt * tw[:, 2] * inv_i[2], dt)
    alpha = inv_i[None] * jnp.einsum("tba,tb->ta", jax.vmap(rot_z)(psi[:-1]), tw)  # Ī⁻¹ R_z(ψ)ᵀ τ
    th, wxy = integrate(x0[3:5], x0[9:11], dt[:, None] * alpha[:, :2], dt)
    X = jnp.concatenate([p, th, psi[:, None], v, wxy, wz[:, None]], axis=1)
    U = jax.vmap(stage_input)(X[:-1], V, data)
    return X, U


def stage_variables(z, problem: Problem, lay: Layout):
    """Stage variables ``v_i`` (T, 20): world forces (N) at the slots, foothold xy (m) of each stance."""
    T = problem.dt.shape[0]
    S, P = lay.slot_stage.shape[0], lay.hold_stage.shape[0]
    to_stage, to_foot, _ = slot_maps(lay, T, z.dtype)
    F = jnp.einsum("st,sj,sb->tjb", to_stage, to_foot, force_scale(problem) * z[: 3 * S].reshape(S, 3))
    holds = z[3 * S:].reshape(P, 2)
    foot = jnp.where((lay.hold_index >= 0)[..., None], holds[jnp.clip(lay.hold_index, 0, None)],
                     problem.footholds[None, :, :2])
    return jnp.concatenate([F.reshape(T, 12), foot.reshape(T, 8)], axis=-1)


def decode(z, problem: Problem, lay: Layout):
    """Free variables → (X, U): the rollout of (9) with every equality eliminated."""
    return rollout(stage_variables(z, problem, lay), problem)


def cost(z, problem, lay):
    X, U = decode(z, problem, lay)
    return objective(problem, X, U)


def friction(z, problem, lay):
    """Friction pyramid (24) on the force slots, in units of f_s (linear in z)."""
    S = lay.slot_stage.shape[0]
    f = z[: 3 * S].reshape(S, 3)
    mu_fz = problem.mu * f[:, 2]
    g = jnp.stack([f[:, 0] - mu_fz, -f[:, 0] - mu_fz, f[:, 1] - mu_fz, -f[:, 1] - mu_fz], axis=-1)
    return jnp.where(lay.slot_valid[:, None], g, -1.0).reshape(-1)


def reach(z, problem, lay):
    """Reach (23) in squared form ``(‖r − R_z p_h‖² − l²) / 2l`` (≈ metres near the bound)."""
    return reach_of(decode(z, problem, lay)[1], problem, lay)


def reach_of(U, problem, lay):
    r = U.reshape(-1, 4, 2, 3)[lay.slot_stage, lay.slot_foot, 0, :]
    hip = jax.vmap(lambda a, h: rot_z(a) @ h)(problem.psi_d[lay.slot_stage], problem.hips[lay.slot_foot])
    g = (jnp.sum((r - hip) ** 2, axis=-1) - problem.lmax**2) / (2 * problem.lmax)
    return jnp.where(lay.slot_valid, g, -1.0)


def constraints(z, problem, lay):
    return jnp.concatenate([friction(z, problem, lay), reach(z, problem, lay)])


def cost_and_constraints(z, problem, lay):
    """(11) and the stacked (24), (23) from one rollout."""
    X, U = decode(z, problem, lay)
    return objective(problem, X, U), jnp.concatenate([friction(z, problem, lay), reach_of(U, problem, lay)])
