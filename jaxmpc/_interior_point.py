"""Primal-dual interior point on the reformulated problem ``min f(z) s.t. g(z) + s = 0, s ≥ 0``.

Mehrotra predictor–corrector.  Newton matrix
``M = ∇²L + J_gᵀ diag(λ/s) J_g`` with the exact Lagrangian Hessian (condensed
from per-stage derivatives, :mod:`jaxmpc._condensed`), factorised by one dense
Cholesky per iteration and reused for predictor and corrector.  Where ``∇²L``
is not positive definite (far from a solution the bilinear ``r × f`` terms can
make it indefinite), or where its direction runs straight into the bounds,
the Gauss–Newton matrix (``∇²L`` less the costate-weighted dynamics
curvature, positive semi-definite and scaled like the problem) gives the
direction.  Steps are accepted by a one-point filter (reduce the
infeasibility or pass an Armijo test on the barrier objective).  Interior
point rather than augmented Lagrangian: the iteration count barely depends on
how many friction/reach constraints are active, which keeps a batch in step
(a vmapped loop runs as long as its slowest member); exact Hessian rather
than Gauss–Newton: quadratic rather than linear convergence near the
solution, where the costate-weighted dynamics curvature is not small
(iteration counts per gait: ``benchmarks/RESULTS.md``).

**Batching.**  The loop is a ``lax.while_loop`` bounded by ``max_iterations``
whose updates are masked by a per-problem ``done`` flag: under ``vmap`` every
member stops changing once converged, and the iteration is the branch-free
one (:func:`step`'s ``branch_free``; dispatched by ``custom_vmap``, so one
problem alone keeps the branched one).  ``unrolled=True`` uses a fixed-length
``lax.scan`` instead, which reverse-mode differentiates through the
iterations (for checking the implicit gradients).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax
from jax.custom_batching import custom_vmap

from jaxmpc import _linalg
from jaxmpc._batching import broadcast_unbatched
from jaxmpc._condensed import Derivatives, derivatives
from jaxmpc._layout import Layout, by_row_kind, force_scale, masks, slot_maps
from jaxmpc._problem import Problem
from jaxmpc._rollout import constraints, cost_and_constraints
from jaxmpc._solver_types import SolverOptions, Status
from jaxmpc._stopping import Measures, measures

__all__ = ["Direction", "NewtonMatrices", "State", "advance", "barrier", "first_acceptable", "initial_state",
           "iteration", "newton_matrices", "padding_diagonal", "predictor_corrector", "proximal_weights", "run", "step"]


class Direction(NamedTuple):
    """A primal-dual search direction with its fraction-to-boundary step lengths."""

    dz: jnp.ndarray  # (n,) free variables
    ds: jnp.ndarray  # (m,) slacks
    dl: jnp.ndarray  # (m,) multipliers
    primal_step: jnp.ndarray  # () longest step in (z, s) that keeps s > 0 (times τ)
    dual_step: jnp.ndarray  # () the same for λ
    mu_target: jnp.ndarray  # () barrier parameter the corrector aims at


def barrier(jac_g, D, n):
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
    return fric + _linalg.transposed_product(jr * D[4 * S:][:, None], jr)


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
# Relative diagonal regularisation of the Newton matrix (see newton_matrices).
_REGULARISATION = 1e-10


def proximal_weights(problem: Problem, lay: Layout):
    """Diagonal proximal weights (n,) of the exact-Hessian matrix, in the scaled variables.

    A variable whose R weight gives it curvature c_R ≫ δ gets ≈ 0; one with R = 0
    gets δ = ``_PROX``: a proximal-point (Levenberg–Marquardt) term that picks a
    point of a flat optimal set without moving the optimum.
    """
    T = problem.dt.shape[0]
    dtype = problem.x0.dtype
    to_stage, to_foot, to_hold = slot_maps(lay, T, dtype)
    act = to_stage @ (problem.dt > 0).astype(dtype)
    Rm = to_foot @ problem.R.reshape(4, 6)  # (S, 6): weights of r_j, f_j
    fs = force_scale(problem)
    c_r = jnp.concatenate([(2 * fs**2 * act[:, None] * Rm[:, 3:]).reshape(-1),
                           (to_hold.T @ (2 * act[:, None] * Rm[:, :2])).reshape(-1)])
    var_mask, _ = masks(lay)
    return jnp.where(var_mask, _PROX * (_PROX / (_PROX + c_r)) ** 2, 0.0)


def padding_diagonal(var_mask):
    """``diag(1 − mask)`` (n, n): a unit diagonal on the padding variables, so that every Newton matrix is regular."""
    return jnp.diag(jnp.where(var_mask, 0.0, 1.0))


class NewtonMatrices(NamedTuple):
    """The parts of the Newton matrix ``M = ∇²L + J_gᵀ diag(λ/s) J_g`` at an iterate.

    ``∇²L = H_gn + H_dyn``: ``H_gn`` (cost and reach curvature) is positive
    semi-definite and scaled like the problem; ``H_dyn`` (costate-weighted
    curvature of the bilinear ``r × f`` dynamics) makes ∇²L indefinite far from
    a solution.  The matrix used is ``H_gn + H_dyn + P`` (:meth:`exact`: Newton,
    with the proximal weights ``P`` of :func:`proximal_weights`, zero unless R
    is) where it factorises, else ``H_gn + δI`` (:meth:`gauss_newton`: damped
    Gauss–Newton, ``_GN_DAMPING``): a descent direction without a guessed shift.
    """

    base: jnp.ndarray  # (n, n) H_gn + barrier block, padding and regularisation
    h_dyn: jnp.ndarray  # (n, n) H_dyn
    prox: jnp.ndarray  # (n, n) diag(P)
    damping: jnp.ndarray  # (n, n) δ I on the real variables

    def exact(self):
        return self.base + self.h_dyn + self.prox

    def gauss_newton(self):
        return self.base + self.damping

    def blend(self, theta):
        """θ = 1: :meth:`exact`; θ = 0: :meth:`gauss_newton` (a differentiable selection)."""
        return self.base + theta * (self.h_dyn + self.prox) + (1 - theta) * self.damping


def newton_matrices(der: Derivatives, s, lam, var_mask, prox) -> NewtonMatrices:
    """The :class:`NewtonMatrices` at ``(z, s, λ)`` (``der`` evaluated at z, λ)."""
    base = der.hess_gn + padding_diagonal(var_mask)
    # A relative 1e-10 on the diagonal keeps the θ = 0 matrix regular in directions
    # the cost ignores (the R = 0 cases of Table III).  Relative to the cost curvature,
    # before the barrier: on an active row λ/s grows as 1/μ, and 1e-10 of the barrier
    # block's diagonal would be a shift of order one in the directions tangent to the
    # active set, which bends every Newton direction there and every gradient.
    base = base + _REGULARISATION * jnp.diag(jnp.abs(jnp.diag(base)) + 1.0)
    base = base + barrier(der.jac_g, lam / s, var_mask.shape[0])
    return NewtonMatrices(base=base, h_dyn=der.hess_l - der.hess_gn, prox=jnp.diag(prox),
                          damping=_GN_DAMPING * jnp.diag(var_mask.astype(base.dtype)))


def _factor_differentiable(mats: NewtonMatrices, dtype, end_game):
    """``(Cholesky, θ)`` in plain JAX (reverse-mode differentiable, for the unrolled mode).

    θ = 1 (exact) where that factorises, else ``_ENDGAME_THETA`` in the end
    game where that blend factorises, else 0 (Gauss–Newton).  θ is picked
    without differentiating the trial factorisations (a failed one is NaN,
    which would leak into the gradient through the selection); then the chosen
    matrix is factorised once.
    """
    def factorises(theta):
        return _linalg.factorised(_linalg.cholesky(lax.stop_gradient(mats.blend(theta))))

    late = end_game & factorises(_ENDGAME_THETA)
    theta = jnp.where(factorises(1.0), 1.0, jnp.where(late, _ENDGAME_THETA, 0.0)).astype(dtype)
    return _linalg.cholesky(mats.blend(theta)), theta


class State(NamedTuple):
    """The interior-point iterate and its termination record (masked updates under vmap)."""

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


# Candidate steps of the line search: the fraction-to-boundary step times _BACKTRACK**k.
_LINE_SEARCH_STEPS = 6
_BACKTRACK = 0.5
# Armijo constant of the barrier-objective test, and the relative decrease of θ or ψ
# (in units of θ) that the filter's lenient test asks for (IPOPT's η_φ and γ_θ, γ_φ).
_ARMIJO = 1e-4
_FILTER_MARGIN = 1e-5
# Round-off allowance of the Armijo test, in units of eps·|ψ|.
_ROUND_OFF = 10.0
# The barrier target μ never goes below this fraction of the complementarity tolerance.
_MU_FLOOR = 0.1
# An exact-Hessian direction whose fraction-to-boundary step is shorter than this is
# compared with the Gauss–Newton one.
_EXACT_MIN_STEP = 0.5
# Initial slacks are at least this (units f_s for friction, ~m for reach).
_SLACK_FLOOR = 1e-2
# Cold-start multipliers of the friction (24) and reach (23) rows, in the scaled rows' units.
# Active multipliers at solutions are of this order or larger (the cost is ~1e3–1e4 and its
# gradient ~1e5 in these units), not of order one: from λ = 1 the first iterations spend
# themselves raising λ, and λ/s stays too small for the barrier block to outweigh the
# indefinite dynamics curvature, so the damped Gauss–Newton direction is taken more often
# (benchmarks/iterations.py, "unit multipliers" against "default").
_FRICTION_MULTIPLIER = 100.0
_REACH_MULTIPLIER = 300.0
# A warm-started row's slack and multiplier are at least this.
_WARM_FLOOR = 1e-3
# An exact-Hessian step cut this many times by the line search is replaced by the
# Gauss–Newton one (when that one's accepted step is longer).
_EXACT_MAX_BACKTRACK = 3
# End game: once the average complementarity is within _ENDGAME_COMPLEMENTARITY times its
# tolerance and ∇²L is still not positive definite, the damped Gauss–Newton direction only
# crawls: it sees positive curvature along a valley where the exact Hessian has negative
# curvature, and perturbed bound problems slid down such valleys for 40 iterations at full
# steps towards the optimum IPOPT reached in 16–29.  There the blend
# H_gn + θ(H_dyn + P) + (1 − θ)δI (NewtonMatrices.blend) with θ = _ENDGAME_THETA keeps most
# of the dynamics curvature and is taken where it factorises (benchmarks/iterations.py,
# "no end-game blend" against "default").  A blend direction whose fraction-to-boundary step is below
# _BLEND_MIN_STEP gives way to Gauss–Newton: a barely positive definite blend gave directions of ~1e6
# that could move ~1e-7 of the way, and bound problems alternated such steps with recoveries until the cap.
_ENDGAME_THETA = 0.75
_ENDGAME_COMPLEMENTARITY = 10.0
_BLEND_MIN_STEP = 0.01
# Below this primal infeasibility (scaled units) steps must decrease the barrier objective.
_THETA_MIN = 1e-4
# The lock step's member axis (branch-free iteration under vmap): decisions reduced over the batch.
_MEMBERS = "jaxmpc_members"


def _max_step(v, dv):
    """The longest step ≤ 1 along ``dv`` that keeps ``v`` > 0 (per row of a stack: one reduction for both of
    a direction's step lengths)."""
    ratio = jnp.where(dv < 0, -v / jnp.where(dv < 0, dv, -1.0), jnp.inf)
    return jnp.minimum(1.0, jnp.min(ratio, axis=-1))


def predictor_corrector(newton, s, lam, con_mask, rows, mu, mu_floor, step_fraction) -> Direction:
    """Mehrotra's predictor–corrector direction from ``newton(r_c) → (dz, ds, dλ)`` (one factorisation, two solves).

    ``r_c`` is the complementarity target's residual ``sλ − target``; ``rows``
    the number of real constraint rows, ``mu`` the average complementarity.
    The barrier target never goes below ``mu_floor``: slacks collapsing to
    1e-20 would make λ/s overflow the Newton matrix (as IPOPT's μ_min).
    Fraction to the boundary ``τ = max(step_fraction, 1 − μ)``: near the
    solution steps approach 1.
    """
    dz_a, ds_a, dl_a = newton(s * lam)
    ap, ad = _max_step(jnp.stack([s, lam]), jnp.stack([ds_a, dl_a]))
    mu_aff = jnp.sum(jnp.where(con_mask, (s + ap * ds_a) * (lam + ad * dl_a), 0.0)) / rows
    sigma = jnp.clip((mu_aff / mu) ** 3, 0.0, 1.0)
    mu_t = jnp.maximum(sigma * mu, mu_floor)
    dz, ds, dl = newton(s * lam + ds_a * dl_a - mu_t)
    tau = jnp.maximum(step_fraction, 1.0 - mu)
    ap, ad = jnp.minimum(tau * _max_step(jnp.stack([s, lam]), jnp.stack([ds, dl])), 1.0)
    return Direction(dz=dz, ds=ds, dl=dl, primal_step=ap, dual_step=ad, mu_target=mu_t)


def first_acceptable(acceptable, alphas, usable=True, branched=True):
    """Index of the first of the step lengths ``alphas`` that ``acceptable`` takes (the last one if none is).

    Tried one at a time (a while loop: one problem at a time it stops at the
    first acceptable one), the first one outside the loop; ``usable=False``
    takes the first.  ``branched=False`` (for batches in lock step): no
    ``lax.cond`` around the loop, which vmap would turn into a loop run for
    every member; the loop starts from the first candidate's verdict, so a
    batch in which every member takes its first candidate makes no trip.
    """
    def untried(c):
        return usable & ~c[1] & (c[0] < alphas.shape[0] - 1)

    def next_candidate(c):
        return c[0] + 1, acceptable(alphas[c[0] + 1])

    if not branched:
        return lax.while_loop(untried, next_candidate, (jnp.zeros((), jnp.int32), acceptable(alphas[0])))[0]

    def search(_):
        return lax.while_loop(untried, next_candidate, (jnp.zeros((), jnp.int32), jnp.asarray(False)))[0]

    # The first candidate outside the loop, the loop only where it is refused: near a solution
    # the full step is taken, and a while loop costs more than its one trial.
    return lax.cond(usable & ~acceptable(alphas[0]), search, lambda _: jnp.zeros((), jnp.int32), None)


def _exact_is_good(exact_ok, d_exact: Direction, k_exact):
    """The exact direction is taken without trying Gauss–Newton: it factorised, its fraction-to-the-
    boundary step is not cut short and the line search kept most of it."""
    return exact_ok & (d_exact.primal_step >= _EXACT_MIN_STEP) & (k_exact < _EXACT_MAX_BACKTRACK)


def _choose(exact_ok, good, d_exact: Direction, k_exact, d_gn: Direction, k_gn):
    """``(direction, line-search index, exact?)``: the exact direction where it is good, else the one
    whose accepted step is longer (the branched and the branch-free iterations make the same choice)."""
    exact = good | (exact_ok & (d_exact.primal_step * _BACKTRACK ** k_exact >= d_gn.primal_step * _BACKTRACK ** k_gn))
    pick = lambda a, b: jnp.where(exact, a, b)  # noqa: E731
    return jax.tree_util.tree_map(pick, d_exact, d_gn), pick(k_exact, k_gn), exact


def step(state: State, problem: Problem, lay: Layout, options: SolverOptions, max_iter: int, prox,
         branch_free: bool = False, axis_name=None) -> State:
    """One interior-point iteration; ``prox`` is :func:`proximal_weights` (constant, computed once by ``run``).

    ``branch_free``: the same iterate computed by the same operations for every
    member (for batches in lock step, :mod:`jaxmpc._compaction`): the exact and
    the Gauss–Newton matrices factorised in one LAPACK call and their two
    directions as one stack, the end-game blend's only when some member of
    the batch can take it (``axis_name``), the two line searches (exact,
    fallback) without branches (a candidate is tried for every member while
    one member refuses), and the choices made by selection.
    Otherwise real branches skip what is not needed (one problem at a time).
    """
    z, s, lam = state.z, state.s, state.lam
    var_mask, con_mask = masks(lay)
    der = derivatives(z, lam, problem, lay)
    meas = measures(der, s * lam, lam, state, problem, lay, options)
    m, mu = meas.rows, meas.complementarity
    tol_c = options.tolerances(z.dtype)[2]
    # The end game's complementarity test (_ENDGAME_COMPLEMENTARITY), used by all three iterations below.
    near_end = mu <= _ENDGAME_COMPLEMENTARITY * tol_c

    r_p = der.g + s

    def direction(L, solve_linear) -> Direction:
        def newton(r_c):
            rhs = -der.grad_l - der.jac_g.T @ ((lam * r_p - r_c) / s)
            dz = solve_linear(L, rhs)
            ds = -r_p - der.jac_g @ dz
            return dz, ds, (-r_c - lam * ds) / s

        return predictor_corrector(newton, s, lam, con_mask, m, mu, _MU_FLOOR * tol_c, options.step_fraction)

    # Step acceptance (a one-point filter, after IPOPT's): with θ = ‖g + s‖₁ the primal
    # infeasibility and ψ = f − μ Σ log s the barrier objective, accept the longest of
    # the candidate steps that reduces θ, or — once nearly feasible — passes an Armijo
    # test on ψ.  An ℓ1 merit with its penalty above the (large) reach multipliers
    # rejected good Newton steps near active reach constraints (Maratos effect).
    def theta_and_log_slacks(gg, ss):
        """``(θ, Σ log s)`` over the real rows, in one reduction."""
        rows = jnp.stack([jnp.abs(gg + ss), jnp.log(jnp.where(con_mask, ss, 1.0))])
        return jnp.sum(jnp.where(con_mask, rows, 0.0), axis=-1)

    theta0, log_s = theta_and_log_slacks(der.g, s)
    feasible = theta0 <= _THETA_MIN

    def acceptance(d: Direction):
        dz, ds, ap, mu_t = d.dz, d.ds, d.primal_step, d.mu_target
        psi0 = der.f - mu_t * log_s
        slope = meas.grad_f @ dz - mu_t * jnp.sum(jnp.where(con_mask, ds / s, 0.0))

        def acceptable(a):
            cost, gg = cost_and_constraints(z + a * dz, problem, lay)
            ss = jnp.where(con_mask, s + a * ds, 1.0)
            theta_a, log_ss = theta_and_log_slacks(gg, ss)
            psi_a = cost - mu_t * log_ss
            # Round-off slack (IPOPT does the same): at a solution the predicted decrease is below
            # the round-off of ψ, and an exact test would cut good Newton steps there.
            armijo = (psi_a <= psi0 + _ARMIJO * a * jnp.minimum(slope, 0.0)
                      + _ROUND_OFF * jnp.finfo(psi0.dtype).eps * jnp.abs(psi0))
            lenient = (theta_a <= (1 - _FILTER_MARGIN) * theta0) | (psi_a <= psi0 - _FILTER_MARGIN * theta0)
            return jnp.where(feasible & (slope < 0), armijo, lenient | armijo) & jnp.isfinite(psi_a)

        return acceptable, ap * _BACKTRACK ** jnp.arange(_LINE_SEARCH_STEPS, dtype=z.dtype)

    def line_search(d, usable=True):
        """Index of the first acceptable candidate step (the last one if none is)."""
        return first_acceptable(*acceptance(d), usable=usable)

    def ladder(d):
        """Index of the first acceptable candidate step (the last one if none is), all candidates evaluated at once."""
        acceptable, alphas = acceptance(d)
        ok = jax.vmap(acceptable)(alphas)
        return jnp.where(jnp.any(ok), jnp.argmax(ok), _LINE_SEARCH_STEPS - 1).astype(jnp.int32)

    if branch_free and not options.unrolled:
        mats = newton_matrices(der, s, lam, var_mask, prox)
        at = lambda t, i: jax.tree_util.tree_map(lambda a: a[i], t)  # noqa: E731

        def directions(stack):
            return jax.vmap(lambda f: direction(f, _linalg.stacked_solve))(stack)

        # One LAPACK call for the exact and Gauss–Newton matrices, and solves that depend on it and on each
        # other: the one-batched-call-in-flight rule under which LAPACK does not deadlock (jaxmpc._linalg).
        pair = _linalg.stacked_factor(jnp.stack([mats.exact(), mats.gauss_newton()]))
        exact_ok = _linalg.factorised(pair)[0]
        two = directions(pair)
        # The end-game blend only where a member can take it (∇²L indefinite in the end game, as branched
        # below).  Reduced over the batch (``axis_name``, the lock step's member axis), the test is one
        # real branch for the batch: in most lock-step iterations no member is there, and the blend's
        # factorisation and direction are not computed.  The barrier orders its factorisation after the
        # pair's solves (one batched LAPACK call in flight).
        last = meas.converged | (state.k >= max_iter)
        wants = ~exact_ok & near_end & ~last & ~state.done  # a stopped member's step is discarded
        if axis_name is not None:
            wants = lax.psum(wants.astype(jnp.int32), axis_name) > 0
        wants, two = lax.optimization_barrier((wants, two))

        def blend(_):
            f_b = _linalg.stacked_factor(mats.blend(_ENDGAME_THETA)[None])
            return _linalg.factorised(f_b)[0], at(directions(f_b), 0)

        blend_ok, d_blend = lax.cond(wants, blend, lambda _: (jnp.asarray(False), at(two, 1)), None)
        late = ~exact_ok & near_end & blend_ok & (d_blend.primal_step >= _BLEND_MIN_STEP)  # as branched, below
        # The line searches as the branched version's, without its branches: each direction's first
        # candidate for every member, the later ones while some member refuses (nearly always none);
        # a direction the branched iteration would not search (exact not factorised or good, the
        # iterate final) makes no trip.  Evaluating every candidate at once instead (the unrolled mode's
        # ladder) made the lock step slower than one problem at a time (benchmarks/batched.py).
        d_exact = at(two, 0)
        d_fallback = jax.tree_util.tree_map(lambda b_, g: jnp.where(late, b_, g), d_blend, at(two, 1))
        k_exact = first_acceptable(*acceptance(d_exact), usable=exact_ok & ~last, branched=False)
        good = _exact_is_good(exact_ok, d_exact, k_exact)
        k_fallback = first_acceptable(*acceptance(d_fallback), usable=~good & ~last, branched=False)
        # The selections of the branched version below, as arithmetic.
        d, k_ls, exact = _choose(exact_ok, good, d_exact, k_exact, d_fallback, k_fallback)
    elif options.unrolled:  # reverse-differentiated: all candidates at once
        L, exact = _factor_differentiable(newton_matrices(der, s, lam, var_mask, prox), s.dtype, near_end)
        d = direction(L, _linalg.cho_solve)
        k_ls = ladder(d)
    else:
        mats = newton_matrices(der, s, lam, var_mask, prox)
        f_exact = _linalg.factor(mats.exact())
        exact_ok = _linalg.factorised(f_exact)

        def searched(d_f):
            return d_f, line_search(d_f)

        def skipped(_):
            zero = jnp.zeros((), z.dtype)
            return (Direction(dz=jnp.zeros_like(z), ds=jnp.zeros_like(s), dl=jnp.zeros_like(lam), primal_step=zero,
                              dual_step=zero, mu_target=zero), jnp.zeros((), jnp.int32))

        # Where ∇²L is not positive definite (typically the first iterations of a
        # perturbed problem), no exact direction.  The exact-Hessian matrix can also be
        # positive definite only thanks to the barrier term; its direction then runs into
        # the bounds (fraction-to-boundary step ≈ 0) or is cut by the line search.  Then
        # the damped Gauss–Newton direction is taken where its accepted step is longer.
        # Real branches when solved one at a time; under vmap both sides of each run, so
        # each direction is computed once.
        # The iteration that finds the iterate converged (or the cap reached) only measures:
        # advance keeps the iterate, so it computes no direction.
        last = meas.converged | (state.k >= max_iter)
        d_exact, k_exact = lax.cond(exact_ok & ~last, lambda _: searched(direction(f_exact, _linalg.solve)), skipped,
                                    None)
        good = _exact_is_good(exact_ok, d_exact, k_exact)
        # In the end game the fallback is the blend of NewtonMatrices where it factorises and its direction can
        # move (_BLEND_MIN_STEP), else Gauss–Newton.
        end_game = ~exact_ok & near_end

        def gauss_newton(_):
            return direction(_linalg.factor(mats.gauss_newton()), _linalg.solve)

        def blended(_):
            f_blend = _linalg.factor(mats.blend(_ENDGAME_THETA))
            d_b = direction(f_blend, _linalg.solve)  # NaN where the blend does not factorise: not taken
            moves = _linalg.factorised(f_blend) & (d_b.primal_step >= _BLEND_MIN_STEP)
            return lax.cond(moves, lambda _: d_b, gauss_newton, None)

        d_gn, k_gn = lax.cond(good | last, skipped, lambda _: searched(lax.cond(end_game, blended, gauss_newton, None)),
                              None)
        d, k_ls, exact = _choose(exact_ok, good, d_exact, k_exact, d_gn, k_gn)
    dz, ds, dl, ap, ad = d.dz, d.ds, d.dl, d.primal_step, d.dual_step
    ap = ap * _BACKTRACK ** k_ls.astype(z.dtype)
    lam_new = jnp.where(con_mask, lam + ad * dl, 0.0)
    z_new = z + ap * dz
    s_new = jnp.where(con_mask, s + ap * ds, 1.0)
    if options.verbose:
        jax.debug.print("iter {k:2d}  f {f:.9e}  viol {v:.2e}  stat {st:.2e}  comp {c:.2e}  step {ap:.3f}/{ad:.3f}"
                        "  {h}", k=state.k, f=der.f, v=meas.violation, st=meas.stationarity, c=meas.complementarity,
                        ap=ap, ad=ad, h=exact)
    return advance(state, meas, z_new, s_new, lam_new, max_iter)


def advance(state: State, meas: Measures, z_new, s_new, lam_new, max_iter: int) -> State:
    """The next :class:`State`: the new iterate unless the tests at the current one stop it (masked per member).

    Stops when converged, at ``max_iter`` or when the new iterate is not
    finite; once done, nothing changes (under ``vmap`` every member freezes on
    its own).
    """
    # One reduction: the sum is finite exactly when every entry is (an iterate is far from overflow).
    finite = jnp.isfinite(jnp.sum(jnp.concatenate([z_new, s_new, lam_new])))
    stop = meas.converged | (state.k >= max_iter) | ~finite
    move = ~state.done & ~stop
    status = jnp.where(meas.converged, Status.SUCCESS, jnp.where(~finite, Status.NONFINITE, Status.MAX_ITERATIONS))
    return State(
        z=jnp.where(move, z_new, state.z), s=jnp.where(move, s_new, state.s),
        lam=jnp.where(move, lam_new, state.lam), k=state.k + move.astype(jnp.int32), done=state.done | stop,
        status=jnp.where(state.done, state.status, status).astype(jnp.int32),
        stationarity=jnp.where(state.done, state.stationarity, meas.stationarity),
        complementarity=jnp.where(state.done, state.complementarity, meas.complementarity),
        start_gradient=meas.start_gradient,
    )


def initial_state(z0, problem, lay, lam0=None, cold=None) -> State:
    """The starting iterate at ``z0``: slacks ``max(−g, _SLACK_FLOOR)`` and multipliers of the size of a
    solution's (``_FRICTION_MULTIPLIER``, ``_REACH_MULTIPLIER``), or a primal–dual warm start.

    ``lam0`` (m,): multipliers of a previous solution (NaN where there is
    none); those rows start at slack ``max(−g, _WARM_FLOOR)`` and multiplier
    ``max(λ, _WARM_FLOOR)``.  ``cold``: ``(friction, reach)`` multipliers of
    the other rows instead of ``_FRICTION_MULTIPLIER``, ``_REACH_MULTIPLIER``.
    """
    _, con_mask = masks(lay)
    g = constraints(z0, problem, lay)
    s0 = jnp.where(con_mask, jnp.maximum(-g, _SLACK_FLOOR), 1.0)
    fric, reach = (_FRICTION_MULTIPLIER, _REACH_MULTIPLIER) if cold is None else cold
    lam_start = jnp.where(con_mask, by_row_kind(fric, reach, con_mask.shape[0] // 5, g.dtype), 0.0)
    if lam0 is not None:
        # Near the previous solution's complementarity rather than back at the centre:
        # the barrier does not have to come down again (benchmarks/iterations.py).
        known = con_mask & jnp.isfinite(lam0)
        s0 = jnp.where(known, jnp.maximum(-g, _WARM_FLOOR), s0)
        lam_start = jnp.where(known, jnp.maximum(jnp.where(known, lam0, 0.0), _WARM_FLOOR), lam_start)
    zero = jnp.zeros((), z0.dtype)
    return State(z=z0, s=s0, lam=lam_start, k=jnp.zeros((), jnp.int32), done=jnp.asarray(False),
                  status=jnp.asarray(Status.MAX_ITERATIONS, jnp.int32), stationarity=zero, complementarity=zero,
                  start_gradient=zero)


def run(z0, problem, lay, options: SolverOptions, lam0=None) -> State:
    """Iterate from ``z0`` (and ``lam0``: :func:`initial_state`) until every stopping test holds or
    ``max_iterations`` (bounded, masked loop)."""
    state = initial_state(z0, problem, lay, lam0)
    max_iter = options.max_iterations
    prox = proximal_weights(problem, lay)
    if options.unrolled:
        # lax.cond, not a masked update, skips finished iterations: their
        # (unused) derivatives may be non-finite and would poison the gradient.
        def body(st, _):
            return lax.cond(st.done, lambda x: x, lambda x: step(x, problem, lay, options, max_iter, prox), st), None

        state, _ = lax.scan(body, state, None, length=max_iter + 1)
        return state
    body = iteration(options, max_iter)
    return lax.while_loop(lambda st: ~st.done, lambda st: body(st, problem, lay, prox), state)


def iteration(options: SolverOptions, max_iter: int):
    """:func:`step` as ``(state, problem, lay, prox) → state``: branched for one problem, branch-free under vmap.

    Vmapped, a member-dependent ``lax.cond`` runs both of its branches for
    every member and selects, so the branched iteration would do the work of
    both and compile both; the branch-free one computes the same iterate with
    one fixed set of operations (``benchmarks/batched.py``: its cost per
    member and its compile time against the branched one's in lock step).
    """
    @custom_vmap
    def one(state, problem, lay, prox):
        return step(state, problem, lay, options, max_iter, prox)

    @one.def_vmap
    def _batched(axis_size, in_batched, *args):
        args = broadcast_unbatched(axis_size, args, tuple(in_batched))  # unbatched fields: shared by every member
        out = jax.vmap(lambda st, p, ll, x: step(st, p, ll, options, max_iter, x, branch_free=True,
                                                 axis_name=_MEMBERS), axis_name=_MEMBERS)(*args)
        return out, jax.tree_util.tree_map(lambda _: True, out)

    return one
