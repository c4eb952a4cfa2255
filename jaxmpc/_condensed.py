"""Condensed derivatives of the reformulated problem: gradient, Lagrangian Hessian and constraint Jacobian.

The states are a function of the free variables through the rollout of
(9)–(10) (:func:`jaxmpc._rollout.rollout`); the derivatives with respect to z
are condensed from per-stage Jacobians (closed form, :func:`stage_jacobians`)
by forward sensitivities and backward costates — each a few small dense
matmuls with the integration matrices instead of a sequential loop.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from jaxmpc import _linalg
from jaxmpc._gaits import node_times
from jaxmpc._layout import Layout, force_scale, slot_maps
from jaxmpc._problem import Problem, arm_lag_of, objective
from jaxmpc._rollout import (StageData, friction, integration_matrices, rollout, stage_data,
                             stage_input, stage_variables)
from jaxmpc._rotations import rot_z, skew

__all__ = ["Derivatives", "derivatives", "stage_jacobians"]

# [v]× for (..., 3) vectors, batched over any leading axes.
_skew = jnp.vectorize(skew, signature="(3)->(3,3)")


class Derivatives(NamedTuple):
    """What one interior-point iteration needs at ``(z, λ)``."""

    f: jnp.ndarray  # () objective
    g: jnp.ndarray  # (m,) constraints
    grad_l: jnp.ndarray  # (n,) ∇_z L = ∇f + J_gᵀ λ
    hess_l: jnp.ndarray  # (n, n) ∇²_z L
    jac_g: jnp.ndarray  # (m, n)
    hess_gn: jnp.ndarray  # (n, n) ∇²L without the dynamics curvature (positive semi-definite)


def _costate_matrices(dt):
    """``([[U, 0], [D, U]] (2T, 2T), c (T,))``: the closed form of the backward recursion ``λ_i = g_i + A0_iᵀ λ_{i+1}``.

    With ``A0_i = [[I, Δt_i I], [0, I]]`` the angle and rate costates obey
    ``a_i = g_i + a_{i+1}``, ``w_i = h_i + Δt_i a_{i+1} + w_{i+1}`` from the
    terminal ``(a_T, w_T)``; so ``a_{i+1} = a_T + (U g)_i`` and
    ``w_{i+1} = w_T + c_i a_T + (U h)_i + (D g)_i`` with ``U_ij = [j > i]``,
    ``D_ij = [j > i] (t_j − t_{i+1})`` and ``c_i = t_T − t_{i+1}`` (``t`` as in
    :func:`integration_matrices`).  The transpose of the forward closed form:
    small matmuls instead of reversed cumulative sums; the block matrix maps the
    stacked ``(g, h)`` to the stacked ``(U g, D g + U h)``.
    """
    T = dt.shape[0]
    t = node_times(dt)
    after = jnp.arange(T)[None, :] > jnp.arange(T)[:, None]  # j > i
    up = after.astype(dt.dtype)
    dn = jnp.where(after, t[None, :-1] - t[1:, None], 0.0)
    return jnp.block([[up, jnp.zeros_like(up)], [dn, up]]), t[-1] - t[1:]


def stage_jacobians(Xs, V, data: StageData, problem: Problem):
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
    U = jax.vmap(stage_input)(Xs, V, data).reshape(T, 4, 2, 3)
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


class _Slots(NamedTuple):
    """Per-force-slot view of the horizon (slot s = stance stage-foot), built once per evaluation."""

    to_stage: jnp.ndarray  # (S, T) one-hot stage of each slot (zero rows for padding)
    to_foot: jnp.ndarray  # (S, 4) one-hot foot
    to_hold: jnp.ndarray  # (S, P) one-hot foothold
    # The transposes, copied once: sums over slots are then plain (T, S) @ (S, ·) products;
    # written ``to_stage.T @ x`` they contract the leading axis of both operands, which XLA's
    # CPU backend runs through a slow generic kernel (see _linalg.transposed_product).
    of_stage: jnp.ndarray  # (T, S) the slots of each stage
    of_hold: jnp.ndarray  # (P, S) the slots on each foothold
    valid: jnp.ndarray  # (S,) 1 for real slots
    active: jnp.ndarray  # (S,) 1 where the slot's stage is real
    r: jnp.ndarray  # (S, 3) lever arm
    f: jnp.ndarray  # (S, 3) force, N
    uref: jnp.ndarray  # (S, 2, 3) reference (r, f)
    R: jnp.ndarray  # (S, 6) input weights of (r, f)


class _Sensitivities(NamedTuple):
    """The forward sensitivities of the states to z that the derivatives use, and the rate increments.

    The linear acceleration of (5) is ``Σ f / m``: the translation rate
    increments are ``Δt/m`` per newton of each slot's own force, so the
    position and velocity sensitivities are those of one scalar per slot
    (``lin``), the same for the three axes.  Only the position, yaw and velocity
    sensitivities enter the derivatives (the lever arms, the torque's ψ and the
    arm lag's ṗ); roll, pitch and the body rates enter through their rate
    increments alone (the Gauss–Newton part), so they are never integrated.
    """

    lin: jnp.ndarray  # (T+1, 2, S) ∂p̂_i/∂f_s and ∂ṗ_i/∂f_s along f_s's own axis (scaled forces), node-major
    psi: jnp.ndarray  # (T+1, n) ∂ψ_i/∂z
    dv_lin: jnp.ndarray  # (T, S) translation rate increments per scaled newton of slot s, each axis
    dv_xy: jnp.ndarray  # (T, 2, n) roll and pitch rate increments, all terms
    dv_z: jnp.ndarray  # (T, n) yaw rate increments, all terms


def _per_axis(x, n):
    """``y[..., a, (s, b)] = x[..., s] δ_ab`` (..., 3, n) from (..., S): a per-slot scalar on each force's own axis."""
    S = x.shape[-1]
    eye = jnp.eye(3, dtype=x.dtype)
    lead = (1,) * (x.ndim - 1)
    y = (x[..., None, :, None] * eye.reshape(lead + (3, 1, 3))).reshape(x.shape[:-1] + (3, 3 * S))
    return jnp.pad(y, [(0, 0)] * (y.ndim - 1) + [(0, n - 3 * S)])


def _sensitivities(dv_lin, dv_ang, A, dt) -> _Sensitivities:
    """``Z_{i+1} = A_i Z_i + B_i E_i`` without a sequential loop.

    ``dv_lin`` (T, S): the translation rate increments of each slot's force
    (rows 6–8 of ``B_i E_i``, per axis); ``dv_ang`` (T, 3, n): the angular
    ones (rows 9–11).  ``A_i = A0_i + N_i`` with ``A0_i = [[I, Δt I], [0, I]]``
    (integration) and ``N_i = (Δt²/2; Δt)·∂a/∂x``, where (see
    :func:`jaxmpc._rollout.rollout`) ∂a/∂x is zero but for the angular rows in
    the columns p̂, ψ and ṗ, and ∂α_z/∂ψ = 0: the translation sensitivities
    integrate ``B_i E_i`` alone, the yaw ones add the terms in those, roll and
    pitch the terms in all three.
    """
    T = dt.shape[0]
    n = dv_ang.shape[-1]
    k_pos, k_vel, _ = integration_matrices(dt)
    dv_n = A[:, 9:, :]  # (T, 3, 12) Δt ∂α/∂x (columns p̂, ψ, ṗ; the ω block of A is the identity)
    k_node = jnp.stack([k_pos, k_vel], axis=1).reshape(2 * (T + 1), T)  # rows (node, position/rate)
    lin = (k_node @ dv_lin).reshape(T + 1, 2, -1)
    pv = _per_axis(lin[:-1], n)  # (T, 2, 3, n) at the stages
    z_p, z_v = pv[:, 0], pv[:, 1]
    dv_z = dv_ang[:, 2] + jnp.sum(dv_n[:, 2, 0:3, None] * z_p + dv_n[:, 2, 6:9, None] * z_v, axis=1)
    psi = k_pos @ dv_z  # (T+1, n)
    dv_xy = dv_ang[:, :2] + jnp.sum(dv_n[:, :2, 0:3, None] * z_p[:, None] + dv_n[:, :2, 6:9, None] * z_v[:, None],
                                    axis=2) + dv_n[:, :2, 5, None] * psi[:-1, None]
    return _Sensitivities(lin=lin, psi=psi, dv_lin=dv_lin, dv_xy=dv_xy, dv_z=dv_z)


def _costates(lx, A, terminal, dt):
    """``λ_{i+1}`` (T, 12), stage i's multiplier, of ``λ_i = ℓ_x,i + A_iᵀ λ_{i+1}`` from ``λ_T = terminal``.

    The same closed form as :func:`_sensitivities`, in the reverse order: roll,
    pitch and ω_x, ω_y integrate ℓ_x alone, ψ and ω_z add the ``N_iᵀ`` terms in
    those, p̂ and ṗ the ``N_iᵀ`` terms in every angular costate.  ``A_i``'s Θ
    and ω rows equal ``N_i``'s in the columns p̂, ṗ and (rows of roll, pitch,
    ω_x, ω_y) ψ.
    """
    T = dt.shape[0]
    n_th, n_w = A[:, 3:6, :], A[:, 9:12, :]  # (T, 3, 12)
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
    return jnp.concatenate([c_p, c_ang, c_v, c_rate], axis=1)


def _gauss_newton(sens: _Sensitivities, Zs_p, slots: _Slots, lever_weight, data: StageData, problem: Problem, fs):
    """``Σ Jᵀ W J`` over the state rows ``Z_i`` and the stance lever-arm rows ``G_s`` (positive semi-definite).

    ``W_r`` (``lever_weight``, (S, 3)) holds the lever-arm weights (cost and
    reach curvature).  Σ_i Z_iᵀ W_i Z_i goes through the integration: each of
    the six (position, rate) channels c has ``Z_q = K_q δ_c``, ``Z_v = K_v δ_c``
    (δ_c (T, n) its rate increments), so its part is
    ``δ_cᵀ (K_qᵀ W_q K_q + K_vᵀ W_v K_v) δ_c``: one product over the 3T
    angular rows; the three translation channels, whose ``δ_c`` is one scalar
    per slot on its own axis (:class:`_Sensitivities`), give S × S blocks.
    """
    T = data.dt.shape[0]
    n = Zs_p.shape[-1]
    S = slots.valid.shape[0]
    dtype = Zs_p.dtype
    Wx = 2 * jnp.concatenate([data.node_weight[:, None] * problem.Q[None, :], problem.QT[None]], axis=0)  # (T+1, 12)
    Wx = Wx + jnp.pad(slots.of_stage @ lever_weight, ((0, 1), (0, 9)))  # the ∂p̂ᵀ W_r ∂p̂ part of G_sᵀ W_r G_s
    k_pos, k_vel, _ = integration_matrices(data.dt)
    w_c = (jnp.einsum("it,ic,is->cts", k_pos, Wx[:, :6], k_pos)
           + jnp.einsum("it,ic,is->cts", k_vel, Wx[:, 6:], k_vel))  # (6, T, T)
    dv_rot = jnp.concatenate([jnp.swapaxes(sens.dv_xy, 0, 1), sens.dv_z[None]], axis=0)  # (3, T, n)
    H_gn = _linalg.transposed_product(jnp.einsum("cts,csn->ctn", w_c[3:], dv_rot).reshape(3 * T, n),
                                      dv_rot.reshape(3 * T, n))
    # Translation: (δ_s w_c δ_r) on the (s, c), (r, c) force entries, δ = dv_lin's columns.
    tw = _linalg.transposed_product(sens.dv_lin, jnp.swapaxes(w_c[:3], 0, 1).reshape(T, 3 * T))
    tw = tw.reshape(3 * S, T) @ sens.dv_lin  # (S·3, S)
    H_lin = (tw.reshape(S, 3, S)[..., None] * jnp.eye(3, dtype=dtype)[None, :, None, :]).reshape(3 * S, 3 * S)
    H_gn = H_gn + jnp.pad(H_lin, ((0, n - 3 * S), (0, n - 3 * S)))
    # E_footᵀ W_r (−∂p̂): the foothold–state cross terms.
    cross = -(slots.of_hold @ (lever_weight[:, :2, None] * Zs_p[:, :2]).reshape(S, 2 * n)).reshape(-1, n)
    cross = jnp.concatenate([jnp.zeros((3 * S, n), dtype), cross], axis=0)
    diag = jnp.concatenate([(2 * fs**2 * slots.active[:, None] * slots.R[:, 3:]).reshape(-1),
                            (slots.of_hold @ lever_weight[:, :2]).reshape(-1)])
    return H_gn + cross + cross.T + jnp.diag(diag)


def _torque_curvature(costate, Xs, sens: _Sensitivities, Zs_v, Zs_psi, G, slots: _Slots, problem: Problem, fs):
    """The costate-weighted curvature of the torque of (5): ``M`` (n, n) with ``∇²L = H_gn + M + Mᵀ``.

    ``s_i = a·Σ_j ρ_j × f_j`` with ``a = R_z(ψ) w``, ``w = (Δt²/2 λ_Θ + Δt λ_ω)/Ī``,
    ``ρ_j = r_j − arm_lag Δt ṗ``.  ``∂²s/∂ρ∂f = −[a]×``, ``∂²s/∂ψ∂ρ_j = f_j × a'``,
    ``∂²s/∂ψ∂f_j = a' × ρ_j``, ``∂²s/∂ψ² = Σ_j a''·(ρ_j × f_j)``, with
    ``a' = e_z × a`` and ``a'' = e_z × a'``.  M is defined up to its
    antisymmetric part: the force–state curvature sits in its force rows,
    per-slot blocks, and the ψ–ψ and ψ–ρ parts are one ``(T, n)`` product.
    """
    n = Zs_v.shape[-1]
    S = slots.valid.shape[0]
    dt = problem.dt
    to_stage = slots.to_stage
    wv = (0.5 * dt[:, None] ** 2 * costate[:, 3:6] + dt[:, None] * costate[:, 9:12]) / problem.inertia[None, :]
    a = to_stage @ jax.vmap(lambda ang, v: rot_z(ang) @ v)(Xs[:, 5], wv)  # (S, 3)
    zero = jnp.zeros_like(a[:, 0])
    a1 = jnp.stack([-a[:, 1], a[:, 0], zero], axis=-1)
    a2 = jnp.stack([-a[:, 0], -a[:, 1], zero], axis=-1)
    lag = to_stage @ (arm_lag_of(problem) * dt)  # (S,)
    rho = slots.r - lag[:, None] * (to_stage @ Xs[:, 6:9])
    P_rho = G - lag[:, None, None] * Zs_v  # (S, 3, n)
    P_psi = sens.psi[:-1]  # (T, n)
    # Force rows (slot s, component b): Σ_c ([a]×)_bc ∂ρ_c + (a' × ρ)_b ∂ψ, per f_s; the force columns
    # of M transposed (only M + Mᵀ counts), so that each slot's block is a plain (3, 3) @ (3, n) product.
    M_f = fs * (jnp.einsum("sbc,scn->sbn", _skew(a), P_rho)
                + Zs_psi[:, None, :] * jnp.cross(a1, rho)[:, :, None]).reshape(3 * S, n)
    # ρ–ψ and ψ–ψ parts: Σ_s (∂ρ_sᵀ (f_s × a')) ∂ψ_iᵀ + ½ Σ_i h_i ∂ψ_i ∂ψ_iᵀ, as one (T, n) product.
    u = slots.of_stage @ jnp.einsum("scn,sc->sn", P_rho, jnp.cross(slots.f, a1))
    h = slots.of_stage @ jnp.sum(a2 * jnp.cross(rho, slots.f), axis=-1)
    M = _linalg.transposed_product(u + 0.5 * h[:, None] * P_psi, P_psi)
    return M + jnp.pad(M_f, ((0, n - 3 * S), (0, 0)))


def _friction_jacobian(problem: Problem, lay: Layout, n: int, dtype):
    """``∂(24)/∂z`` (4S, n): one (4, 3) block per slot on its own forces (linear, so constant)."""
    S = lay.slot_stage.shape[0]
    # (4, 3): rows of (24) for one slot, ±f_x, ±f_y − μ f_z.  Built from iotas, not an array literal: the
    # interior point's iteration is traced inside a custom_vmap (jaxmpc._interior_point.iteration), which
    # takes no captured array constants (a vmapped lax.cond around the solve would batch them).
    row, col = (lax.broadcasted_iota(jnp.int32, (4, 3), axis) for axis in (0, 1))
    blk = jnp.where(col == row // 2, jnp.where(row % 2 == 0, 1.0, -1.0), 0.0).astype(dtype)
    blk = jnp.where(col == 2, -problem.mu, blk)
    blocks = jnp.where(lay.slot_valid[:, None, None], blk[None], 0.0)  # (S, 4, 3)
    jac_fric = jnp.einsum("sab,st->satb", blocks, jnp.eye(S, dtype=dtype)).reshape(4 * S, 3 * S)
    return jnp.concatenate([jac_fric, jnp.zeros((4 * S, n - 3 * S), dtype)], axis=1)


def derivatives(z, lam, problem, lay) -> Derivatives:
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
    fs = force_scale(problem)
    data = stage_data(problem)
    to_stage, to_foot, to_hold = slot_maps(lay, T, dtype)
    valid = lay.slot_valid.astype(dtype)
    V = stage_variables(z, problem, lay)

    X, U = rollout(V, problem)
    Xs = X[:-1]
    A, B = stage_jacobians(Xs, V, data, problem)
    # B_i's force columns at the slots (S, 12, 3) and foothold columns (S, 12, 2), per newton and metre.
    # Per-slot values of per-(stage, foot) arrays (T, 4, ...): one product with the one-hot of each
    # slot's pair (S, 4T) instead of two contractions.
    to_pair = (((lay.slot_stage * 4 + lay.slot_foot)[:, None] == jnp.arange(4 * T)[None, :])
               & lay.slot_valid[:, None]).astype(dtype)

    def at_slot(a):
        return (to_pair @ a.reshape(4 * T, -1)).reshape((S,) + a.shape[2:])

    B_f = at_slot(jnp.swapaxes(B[:, :, :12].reshape(T, 12, 4, 3), 1, 2))
    B_p = at_slot(jnp.swapaxes(B[:, :, 12:].reshape(T, 12, 4, 2), 1, 2))
    of_stage, of_hold = (lax.optimization_barrier(a.T) for a in (to_stage, to_hold))
    # The rate increments (rows 6–11 of B_i E_i; the position rows follow from them): the linear
    # ones are Δt/m per newton of a slot's own force, along its axis (B's rows 6–8), the angular
    # ones (rows 9–11) the torque's.
    dv_lin = of_stage * (fs * (data.dt * (1.0 / problem.mass)))[:, None]  # (T, S)
    dv_ang = jnp.concatenate([jnp.einsum("st,sab->tasb", to_stage, fs * B_f[:, 9:]).reshape(T, 3, 3 * S),
                              jnp.einsum("st,sk,sac->takc", to_stage, to_hold, B_p[:, 9:]).reshape(T, 3, 2 * P)],
                             axis=-1)
    sens = _sensitivities(dv_lin, dv_ang, A, data.dt)

    # Per-slot quantities in the paper's variables.
    U = U.reshape(T, 4, 2, 3)
    slots = _Slots(to_stage=to_stage, to_foot=to_foot, to_hold=to_hold, of_stage=of_stage, of_hold=of_hold,
                   valid=valid, active=to_stage @ data.active,
                   r=at_slot(U[:, :, 0]), f=at_slot(U[:, :, 1]), uref=at_slot(problem.uref.reshape(T, 4, 2, 3)),
                   R=to_foot @ problem.R.reshape(4, 6))
    act, Rm, r, f = slots.active, slots.R, slots.r, slots.f
    # The state sensitivities at each slot's stage: position and velocity (S, 2, 3, n), yaw (S, n).
    Zs_pv = _per_axis((to_stage @ sens.lin[:-1].reshape(T, -1)).reshape(S, 2, S), n)
    Zs_p, Zs_v = Zs_pv[:, 0], Zs_pv[:, 1]
    Zs_psi = to_stage @ sens.psi[:-1]
    E_foot = jnp.concatenate([jnp.zeros((S, 2, 3 * S), dtype),
                              jnp.einsum("sk,ac->sakc", to_hold, jnp.eye(2, dtype=dtype)).reshape(S, 2, 2 * P)],
                             axis=-1)
    G = jnp.concatenate([E_foot, jnp.zeros((S, 1, n), dtype)], axis=1) - Zs_p  # (S, 3, n) ∂r_s/∂z
    # Reach (23) at the slots.
    lmax = problem.lmax
    d = r - at_slot(data.hips_w)
    reach_g = jnp.where(lay.slot_valid, (jnp.sum(d**2, axis=-1) - lmax**2) / (2 * lmax), -1.0)
    jac_reach = jnp.einsum("sa,san->sn", d / lmax, G)
    mu = lam[4 * S:] * valid
    # Stage gradients of ℓ + μᵀc: through r (stance) and f.
    dl_dr = 2 * act[:, None] * Rm[:, :3] * (r - slots.uref[:, 0]) + mu[:, None] * d / lmax  # (S, 3)
    dl_df = 2 * act[:, None] * Rm[:, 3:] * (f - slots.uref[:, 1])
    lx = 2 * data.node_weight[:, None] * problem.Q[None, :] * (Xs - data.xd)
    lx = lx - jnp.pad(slots.of_stage @ dl_dr, ((0, 0), (0, 9)))
    terminal = 2 * problem.QT * (X[-1] - problem.xd[-1])
    costate = _costates(lx, A, terminal, data.dt)  # costate[i] = λ_{i+1}, stage i's multiplier
    cs = to_stage @ costate  # (S, 12)
    grad = jnp.concatenate([(fs * (dl_df + jnp.einsum("sab,sa->sb", B_f, cs))).reshape(-1),
                            (slots.of_hold @ (dl_dr[:, :2] + jnp.einsum("sac,sa->sc", B_p, cs))).reshape(-1)])

    lever_weight = valid[:, None] * (2 * act[:, None] * Rm[:, :3] + mu[:, None] / lmax)  # (S, 3) W_r
    H_gn = _gauss_newton(sens, Zs_p, slots, lever_weight, data, problem, fs)
    M = _torque_curvature(costate, Xs, sens, Zs_v, Zs_psi, G, slots, problem, fs)
    H = H_gn + M + M.T

    jac_fric = _friction_jacobian(problem, lay, n, dtype)
    g = jnp.concatenate([friction(z, problem, lay), reach_g])
    jac_g = jnp.concatenate([jac_fric, jac_reach], axis=0)
    f_val = objective(problem, X, U.reshape(T, 24))
    return Derivatives(f=f_val, g=g, grad_l=grad + jac_fric.T @ lam[: 4 * S], hess_l=H, jac_g=jac_g, hess_gn=H_gn)
