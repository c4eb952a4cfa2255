"""The solver's public entry points: :func:`solve` (pure JAX) and :func:`solve_problem` (validated, compiled).

The PR-MPC problem (eqs. 9–25) is solved in the reformulated variables
(:mod:`jaxmpc._rollout`, slots :mod:`jaxmpc._layout`) by the interior point
of :mod:`jaxmpc._interior_point`; results speak the paper's variables.  By
default the solution map has a ``custom_vjp`` (:mod:`jaxmpc._implicit`):
``jax.grad`` through :func:`solve` differentiates at the solution, not
through the iterations.

Every problem is solved in a frame centred horizontally on its measured
position (:func:`jaxmpc._problem.translated`; the problem is invariant under
horizontal translation).  The cost's round-off grows with the distance of the
positions from the origin, and near a solution the line search's Armijo test
compares decreases of the size of that round-off, so uncentred, round-off
decided whether some full Newton steps were taken (``benchmarks/round_off.py``).
Centred, a solve takes the same iterates wherever the robot has walked.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from jaxmpc._batching import QUEUE_SLOTS, Queue, batch_chunk, map_batch
from jaxmpc._implicit import converged, solve_implicit, solve_implicit_queue
from jaxmpc._interior_point import run
from jaxmpc._layout import encode, layout, required_sizes
from jaxmpc._problem import Problem, max_violation, objective, translated, validate_problem
from jaxmpc._rollout import cost, decode
from jaxmpc._solver_types import Guess, Solution, SolverOptions, Status
from jaxmpc._validation import check_array, check_type

__all__ = ["idle_solution", "seed_objective", "solve", "solve_batch", "solve_jit", "solve_problem"]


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
    origin, problem, init = _centred(problem, init)
    lay, z0, lam0 = _start(problem, options, init)
    if options.unrolled:
        return _finish(run(z0, problem, lay, options, lam0), problem, lay, options, origin)
    return _finish(solve_implicit(options, z0, problem, lay, lam0), problem, lay, options, origin)


def solve_batch(problem: Problem, options: SolverOptions = SolverOptions(), init: Guess | None = None, *,
                slots: int = QUEUE_SLOTS, active=None) -> Solution:
    """Solve a batch of problems (leading axis of every leaf), ``slots`` at a time refilled as members converge.

    Pure JAX like :func:`solve` (jit with ``options`` and ``slots`` static);
    each member's result is the one :func:`solve` would give it under ``vmap``
    (to round-off) and does not depend on the batch (:mod:`jaxmpc._compaction`).  Reverse
    mode differentiates at each member's solution.

    Args:
        problem: a batch of problems.
        options: :class:`SolverOptions` (``unrolled`` and ``method="sqp"`` fall back to ``vmap(solve)``).
        init: optional batch of :class:`Guess`.
        slots: members iterated in lock step.
        active: optional (batch,) bool; inactive members are not solved (status
            ``MAX_ITERATIONS``, 0 iterations).

    Raises:
        ValueError: for a ``slots`` that is not a positive integer.
    """
    if isinstance(slots, bool) or not isinstance(slots, (int, np.integer)) or slots < 1:
        raise ValueError(f"slots must be a positive integer, got {slots!r}")
    if options.unrolled or options.method != "interior_point":
        return jax.vmap(lambda p, i: solve(p, options, i))(problem, init)
    origin, problem, init = jax.vmap(_centred)(problem, init)
    lay, z0, lam0 = jax.vmap(lambda p, i: _start(p, options, i))(problem, init)
    state = solve_implicit_queue(options, int(slots), z0, problem, lay, active, lam0)
    return jax.vmap(lambda st, p, ll, o: _finish(st, p, ll, options, o))(state, problem, lay, origin)


def _centred(problem: Problem, init: Guess | None):
    """``(origin (2,), problem, init)``: the problem and guess in the frame centred horizontally on x̂_0 (module
    docstring).  The origin carries no derivative: the solution map is the same in every frame."""
    origin = lax.stop_gradient(jnp.asarray(problem.x0)[:2])
    if init is not None:
        init = init._replace(X=jnp.asarray(init.X).at[:, :2].add(-origin[None]))
    return origin, translated(problem, origin), init


def _start(problem: Problem, options: SolverOptions, init: Guess | None):
    """The layout, the starting free variables and the warm multipliers (``None`` without) of one problem."""
    T = problem.dt.shape[0]
    lay = layout(problem, options.max_slots or 4 * T, options.max_footholds or 4 * T)
    if init is None:
        init = Guess(problem.xd.at[0].set(problem.x0), problem.uref)
    z0 = encode(Guess(jnp.asarray(init.X), jnp.asarray(init.U)), problem, lay)
    lam0 = None
    if init.friction_multiplier is not None or init.reach_multiplier is not None:
        # The rows of slot s = (stage, foot): its four friction rows, then its reach row;
        # the inverse of _finish's scatter.  NaN: no guess for the row.
        lam_f, lam_r = init.friction_multiplier, init.reach_multiplier
        lam_f = jnp.full((T, 4, 4), jnp.nan, z0.dtype) if lam_f is None else lam_f
        lam_r = jnp.full((T, 4), jnp.nan, z0.dtype) if lam_r is None else lam_r
        lam_f = jnp.asarray(lam_f, z0.dtype)[lay.slot_stage, lay.slot_foot]  # (S, 4)
        lam_r = jnp.asarray(lam_r, z0.dtype)[lay.slot_stage, lay.slot_foot]  # (S,)
        lam0 = lax.stop_gradient(jnp.concatenate([jnp.where(lay.slot_valid[:, None], lam_f, jnp.nan).reshape(-1),
                                                  jnp.where(lay.slot_valid, lam_r, jnp.nan)]))
    return jax.tree_util.tree_map(lax.stop_gradient, lay), lax.stop_gradient(z0), lam0


def _finish(state, problem: Problem, lay, options: SolverOptions, origin) -> Solution:
    """The :class:`Solution` in the paper's variables from the final iterate, moved back from the centred frame
    (``problem``: the centred one) by ``origin``."""
    T = problem.dt.shape[0]
    if not options.unrolled:
        # A solve that did not converge has no solution map to differentiate: its
        # cotangent is zero (the status flags it), also along the paths that bypass z*
        # (the rollout from x̂_0, the objective), so a batch's gradient is never NaN
        # and never half of a derivative.
        ok = converged(state, lay)
        problem = jax.tree_util.tree_map(
            lambda a: jnp.where(ok, a, lax.stop_gradient(a)) if jnp.issubdtype(a.dtype, jnp.inexact) else a,
            problem)
    X, U = decode(state.z, problem, lay)
    S = lay.slot_stage.shape[0]
    lam_f = jnp.zeros((T, 4, 4), X.dtype).at[lay.slot_stage, lay.slot_foot].add(
        jnp.where(lay.slot_valid[:, None], state.lam[: 4 * S].reshape(S, 4), 0.0))
    lam_r = jnp.zeros((T, 4), X.dtype).at[lay.slot_stage, lay.slot_foot].add(
        jnp.where(lay.slot_valid, state.lam[4 * S:], 0.0))
    status = jnp.where(lay.overflow, Status.LAYOUT_OVERFLOW, state.status).astype(jnp.int32)
    # The footholds among the free variables are world positions too.
    z = state.z + jnp.concatenate([jnp.zeros(3 * S, X.dtype),
                                   jnp.where(lay.hold_valid[:, None], origin[None], 0.0).reshape(-1)])
    return Solution(X=X.at[:, :2].add(origin[None]), U=U, objective=objective(problem, X, U), iterations=state.k,
                    violation=max_violation(problem, X, U), stationarity=state.stationarity,
                    complementarity=state.complementarity, status=status, friction_multiplier=lam_f,
                    reach_multiplier=lam_r, z=z)


def seed_objective(problem: Problem, options: SolverOptions, init: Guess):
    """The objective (11) a solve started from ``init`` starts at: its inputs rolled out from x̂_0 ((9)–(10))."""
    _, problem, init = _centred(problem, init._replace(friction_multiplier=None, reach_multiplier=None))
    lay, z0, _ = _start(problem, options, init)
    return cost(z0, problem, lay)


def idle_solution(problem: Problem, options: SolverOptions, init: Guess | None, plan: Guess) -> Solution:
    """A :class:`Solution` of the shapes and dtypes :func:`solve` gives, for a problem left unsolved.

    ``plan`` as ``X`` and ``U``, zero statistics and multipliers, status
    ``SUCCESS`` (nothing failed).  Only the layout and the encoding are traced,
    not the solver (the closed loop's other branch already traces it once).
    """
    T = problem.dt.shape[0]
    _, z0, _ = jax.eval_shape(lambda: _start(problem, options, init))
    dtype = plan.X.dtype
    zero = jnp.zeros((), dtype)
    return Solution(X=plan.X, U=plan.U, objective=zero, iterations=jnp.zeros((), jnp.int32), violation=zero,
                    stationarity=jnp.zeros((), z0.dtype), complementarity=jnp.zeros((), z0.dtype),
                    status=jnp.asarray(Status.SUCCESS, jnp.int32), friction_multiplier=jnp.zeros((T, 4, 4), dtype),
                    reach_multiplier=jnp.zeros((T, 4), dtype), z=jnp.zeros(z0.shape, z0.dtype))


#: :func:`solve` compiled with ``options`` static: shared by every caller that solves one problem at a time.
solve_jit = jax.jit(solve, static_argnames=("options",))


def _solve_batch(problem, init, options, chunk):
    if isinstance(chunk, Queue):
        return solve_batch(problem, options, init, slots=chunk.slots)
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
            sequence.  ``None`` vmaps the whole batch; ``"queue"``: a few
            (``QUEUE_SLOTS``) in lock step, refilled as they converge (:func:`solve_batch`); ``"auto"``
            (default) picks per backend (:func:`batch_chunk`).  Results do not
            depend on it.

    Raises:
        ValueError: for malformed problems (wrong shapes, NaN data) or a bad ``chunk``.
    """
    validate_problem(problem)
    _validate_guess(init, problem)
    options = SolverOptions() if options is None else options
    if options.max_slots is None or options.max_footholds is None:
        slots, holds = required_sizes(problem)
        options = dataclasses.replace(options, max_slots=options.max_slots or slots,
                                      max_footholds=options.max_footholds or holds)
    batch = np.shape(problem.x0)[:-1]
    if not batch:
        return solve_jit(problem, options=options, init=init)
    size = int(np.prod(batch))
    chunk = batch_chunk(chunk, size)
    flat = lambda a: None if a is None else jnp.reshape(a, (size,) + jnp.shape(a)[len(batch):])  # noqa: E731
    is_none = lambda a: a is None  # noqa: E731
    out = _solve_batch_jit(jax.tree_util.tree_map(flat, problem, is_leaf=is_none),
                           jax.tree_util.tree_map(flat, init, is_leaf=is_none), options=options, chunk=chunk)
    return jax.tree_util.tree_map(lambda a: jnp.reshape(a, batch + a.shape[1:]), out)


def _validate_guess(init: Guess | None, problem: Problem) -> None:
    """An initial guess must match the problem's stages and batch axes and be finite.

    Inside the compiled solver a short ``X`` would be read with clamped
    gathers (silently wrong footholds) and a NaN would surface only as
    ``NONFINITE`` with a NaN solution: both are refused here.
    """
    if init is None:
        return
    check_type("init", init, Guess, "jaxmpc.Guess or None")
    dt = np.asarray(problem.dt)
    T, batch = dt.shape[-1], dt.shape[:-1]
    for name, shape in (("X", (T + 1, 12)), ("U", (T, 24))):
        value = np.asarray(getattr(init, name))
        if value.shape != batch + shape:
            raise ValueError(f"init.{name} must have shape {batch + shape} (the problem has {T} stages), "
                             f"got {value.shape}")
        if value.dtype.kind not in "fiu":
            raise ValueError(f"init.{name} must be real-valued, got dtype {value.dtype}")
        check_array(f"init.{name}", value, batch + shape)
    for name, shape in (("friction_multiplier", (T, 4, 4)), ("reach_multiplier", (T, 4))):
        value = getattr(init, name)
        if value is None:
            continue
        value = np.asarray(value)
        if value.shape != batch + shape:
            raise ValueError(f"init.{name} must have shape {batch + shape} (the problem has {T} stages), "
                             f"got {value.shape}")
        if value.dtype.kind != "f":
            raise ValueError(f"init.{name} must be floating point (NaN marks a row without a guess), "
                             f"got dtype {value.dtype}")
        if np.any(np.isinf(value)) or np.any(value < 0):
            raise ValueError(f"init.{name} must be ≥ 0 or NaN (no guess for the row)")
