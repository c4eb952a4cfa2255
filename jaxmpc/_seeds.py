"""Where each closed-loop solve starts: the seeds of ``LoopConfig.seed`` (Table III cases A–D and warm starts).

- ``"A"``–``"D"``: Table III's seeds (cases A–C also set R = 0 in the solve).
- ``"warm"``: the previous plan shifted by one phase; the newly entering
  phase, and the first solve, from case D.
- ``"warm_dual"``: the same with the previous solution's multipliers of
  (23)–(24).
- ``"cycle"``: the solution of the solve at the same gait phase one gait
  cycle earlier, with its multipliers, moved to the new measurement
  (translated horizontally and turned by the change of yaw), where its
  inputs score an objective no higher than case D's on the new problem;
  case D otherwise, and where there is none (the first cycle, or that phase
  ran the reference policy after a failed solve).

Why ``"cycle"``: the control model of eq. (9) holds the lever arms over a
division while the true foot is world-fixed (SPEC §3), so the state measured
at a phase start is not the one the previous plan predicted, above all in
pitch and pitch rate; the shifted plan's forces, run from the measured state,
are then far from the new optimum.  The truth's motion is periodic, though: a
steady gait meets the same measured state (up to where it is and which way it
faces) at the same gait phase of every cycle, and its horizon has the same
contact pattern, so the problem, and its solution, repeat
(``benchmarks/closed_loop.py``: iterations per solve of each seed).  Not after
a push: there the remembered plan's forces, run from the pushed state, score
worse than the reference policy of (18)–(21), whose footholds follow the
measured velocity, and starting from them the solve can end in a worse local
optimum (the problem is not convex): near the edge of recovery, sideways
pushes that the case-D seed recovered from made the robot fall.  The
objective decides, with no threshold to tune (``benchmarks/seeds.py``: the
rollouts near the edge of recovery with each seed).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxmpc._gaits import MAX_PHASES
from jaxmpc._params import Weights
from jaxmpc._problem import Problem, seed_guess
from jaxmpc._rotations import rotate_xy
from jaxmpc._scenario import LoopConfig
from jaxmpc._solver import seed_objective
from jaxmpc._solver_types import Guess, SolverOptions

__all__ = ["CyclePlans", "effective_weights", "empty_cycle", "empty_plan", "from_cycle", "initial_guess",
           "moved_plan", "reference_plan", "remember", "shift_plan", "stages_in_first_phase", "with_multipliers"]

Array = jax.Array


def with_multipliers(config: LoopConfig) -> bool:
    """Whether the loop's plans carry their solution's multipliers (the seeds that start from them)."""
    return config.seed in ("warm_dual", "cycle")


def effective_weights(weights: Weights, seed: str) -> Weights:
    """The cost weights a solve uses: Table III's cases A–C set R = 0."""
    if seed in ("A", "B", "C"):
        return dataclasses.replace(weights, R=jnp.zeros_like(jnp.asarray(weights.R)))
    return weights


def stages_in_first_phase(hz):
    return jnp.sum(hz.horizon_phase == 0).astype(jnp.int32)


def shift_plan(plan: Guess, n0) -> Guess:
    """Move a plan's stages (and its multipliers, if it has any) forward by ``n0``: the phase just run."""
    T = plan.U.shape[0]
    src = jnp.clip(jnp.arange(T) + n0, 0, T - 1)
    src_x = jnp.clip(jnp.arange(T + 1) + n0, 0, T)
    stage = lambda a: None if a is None else a[src]  # noqa: E731
    return Guess(X=plan.X[src_x], U=plan.U[src], friction_multiplier=stage(plan.friction_multiplier),
                 reach_multiplier=stage(plan.reach_multiplier))


def reference_plan(problem: Problem) -> Guess:
    """The reference policy as a plan: states at x_d (x̂_0 measured), inputs u_ref."""
    return Guess(X=problem.xd.at[0].set(problem.x0), U=problem.uref)


def empty_plan(T, dtype, config: LoopConfig) -> Guess:
    """The carry's plan before the first solve (unused: ``has_prev`` is False), shaped as the loop's plans."""
    plan = Guess(X=jnp.zeros((T + 1, 12), dtype), U=jnp.zeros((T, 24), dtype))
    if with_multipliers(config):
        plan = plan._replace(friction_multiplier=jnp.full((T, 4, 4), jnp.nan, dtype),
                             reach_multiplier=jnp.full((T, 4), jnp.nan, dtype))
    return plan


def initial_guess(problem: Problem, hz, config: LoopConfig, shifted: Guess, has_prev):
    """The solver seed of ``config.seed`` (a :class:`Guess`), but ``"cycle"``'s (:func:`from_cycle`)."""
    seed = config.seed
    if seed == "cycle":
        raise ValueError("the seed 'cycle' is from_cycle's")
    if seed == "A":
        return Guess(*seed_guess(problem, forces=False, footholds=False))
    if seed == "B":
        return Guess(*seed_guess(problem, forces=True, footholds=False))
    ref = reference_plan(problem)
    if seed in ("C", "D"):
        return ref
    # warm: stages of the horizon's first N-1 phases come from the previous
    # plan (one phase later in it); the newly entering phase and the first
    # solve use case D.  The stages kept are the same gait phases as in the
    # previous horizon, so their stance feet, and with them the rows of (23)–(24)
    # whose multipliers "warm_dual" carries over, are the same too.
    keep = has_prev & (hz.horizon_phase >= 0) & (hz.horizon_phase < config.n_phases - 1)
    keep_x = jnp.concatenate([keep, jnp.zeros(1, bool)])
    X = jnp.where(keep_x[:, None], shifted.X, ref.X)
    U = jnp.where(keep[:, None], shifted.U, ref.U)
    if seed == "warm":
        return Guess(X=X, U=U)
    # The entering phase's rows have no multiplier to carry over.  They start as rows presumed
    # inactive (0, which the interior point lifts to its warm floor), not at a cold start's
    # solution-sized 100 and 300: in a gait most rows are inactive, and those rows' large s λ
    # would set the average complementarity the barrier comes down from again, as if cold
    # (benchmarks/closed_loop.py, "primal-dual warm start").  The first solve, and one after a
    # fallback (whose plan has no multipliers), start their rows cold: NaN.
    carried = jnp.any(jnp.isfinite(shifted.reach_multiplier))
    entering = has_prev & carried & (hz.horizon_phase == config.n_phases - 1)

    def rows(prev):
        """Per-stage choices broadcast over a multiplier array's trailing (foot, row) axes."""
        per_stage = lambda a: a.reshape(a.shape + (1,) * (prev.ndim - 1))  # noqa: E731
        return jnp.where(per_stage(keep), prev, jnp.where(per_stage(entering), 0.0, jnp.nan))

    return Guess(X=X, U=U, friction_multiplier=rows(shifted.friction_multiplier),
                 reach_multiplier=rows(shifted.reach_multiplier))


class CyclePlans(NamedTuple):
    """The last solution at each gait phase (seed ``"cycle"``), what the solve one gait cycle later starts from.

    Leading axis: the gait phase of the solve (``MAX_PHASES`` rows).
    """

    plan: Guess  # the solution, with its multipliers
    origin: Array  # (MAX_PHASES, 3) x̂_0's x, y and yaw at that solve
    valid: Array  # (MAX_PHASES,) bool: that phase was solved and ran the solver's plan (not the fallback)


def empty_cycle(T, dtype, config: LoopConfig) -> CyclePlans:
    """No solution yet at any phase."""
    plan = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (MAX_PHASES,) + a.shape), empty_plan(T, dtype, config))
    return CyclePlans(plan=plan, origin=jnp.zeros((MAX_PHASES, 3), dtype), valid=jnp.zeros(MAX_PHASES, bool))


def _origin(x0):
    return jnp.stack([x0[0], x0[1], x0[5]])


def moved_plan(plan: Guess, origin_from, origin_to) -> Guess:
    """``plan`` moved rigidly from ``origin_from`` to ``origin_to`` ((x, y, yaw) each).

    Positions turn about the old origin's vertical by the change of yaw and
    move with it; horizontal velocities, lever arms and forces (world axes)
    turn; yaw shifts; roll, pitch, the Euler rates, heights and multipliers
    are unchanged.  A seed: where the friction pyramid (24) (axis aligned) or
    the cost weights are not invariant under the turn, the moved plan is near
    a solution of the new problem, not one.
    """
    d = origin_to[2] - origin_from[2]
    X = plan.X
    pos = origin_to[None, :2] + rotate_xy(d, X[:, :2] - origin_from[None, :2])
    X = X.at[:, :2].set(pos).at[:, 5].add(d).at[:, 6:8].set(rotate_xy(d, X[:, 6:8]))
    T = plan.U.shape[0]
    U = plan.U.reshape(T, 4, 2, 3)
    U = U.at[..., :2].set(rotate_xy(d, U[..., :2])).reshape(T, 24)
    return plan._replace(X=X, U=U)


def remember(cycle: CyclePlans, phase, problem: Problem, plan: Guess, ok) -> CyclePlans:
    """``cycle`` with phase ``phase``'s row replaced by this solve's ``plan`` (valid where ``ok``)."""
    put = lambda rows, row: rows.at[phase].set(row)  # noqa: E731
    return CyclePlans(plan=jax.tree_util.tree_map(put, cycle.plan, plan), origin=put(cycle.origin,
                                                                                       _origin(problem.x0)),
                      valid=put(cycle.valid, ok))


def from_cycle(cycle: CyclePlans, phase, problem: Problem, options: SolverOptions) -> Guess:
    """The seed ``"cycle"``: phase ``phase``'s solution one cycle earlier moved to ``problem``'s x̂_0 where
    there is one and it starts no worse (:func:`~jaxmpc._solver.seed_objective`) than case D; else case D,
    every row's multiplier cold (NaN)."""
    row = jax.tree_util.tree_map(lambda a: a[phase], cycle)
    moved = moved_plan(row.plan, row.origin, _origin(problem.x0))
    ref = reference_plan(problem)
    ref = ref._replace(friction_multiplier=jnp.full_like(moved.friction_multiplier, jnp.nan),
                       reach_multiplier=jnp.full_like(moved.reach_multiplier, jnp.nan))
    use = row.valid & (seed_objective(problem, options, moved) <= seed_objective(problem, options, ref))
    return jax.tree_util.tree_map(lambda a, b: jnp.where(use, a, b), moved, ref)
