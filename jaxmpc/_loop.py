"""The closed loop of paper Sec. IV-A (SPEC §2, §8) as one compiled program.

At the start of every gait phase the controller

1. measures the truth state, ``x̂ = measure(state, yaw_prev)`` (yaw unwrapped
   against the previous measurement, SPEC §3);
2. builds the horizon problem (the next N phases, K divisions per stance
   phase) with the commands sampled at the stage midpoints and the desired
   yaw continued from the previous solve's desired yaw (SPEC §5);
3. solves it from the configured seed (:mod:`jaxmpc._seeds`: Table III cases
   A–D, the previous plan shifted by one phase, or the solution at the same
   gait phase one cycle earlier);
4. applies any push that is due (SPEC §2: right after the solve, so the phase
   in progress runs a plan that did not know of it);
5. runs the first phase of the plan on the truth model: feet touching down now
   take the world foothold ``p̂_c,0 + r̂_j,0`` (z = 0) of the plan, feet already
   down keep theirs, and every division holds its planned forces (zero-order
   hold) for ``n_substeps`` RK4 sub-steps of at most ``substep`` seconds.

A flight phase has one division in the plan (zero force); it is simulated as
K equal segments too, which is the same motion and keeps the division loop of
fixed length for every phase.

Shapes (per rollout; ``vmap`` adds a leading batch axis): T = N·K stages,
``n`` = phases simulated (``LoopConfig.n_iterations``), K divisions per phase,
P pushes, M command knots.  Units SI; world frame of SPEC §1.

Everything inside :func:`closed_loop` is pure JAX — no host callbacks and no
``stop_gradient`` on the path from weights, model parameters, commands or the
initial state to the logged trajectory — so ``jax.grad`` of any logged or
accumulated quantity differentiates through the truth simulation and the
solver (whose own VJP is implicit at the solution, or unrolled with
``SolverOptions(unrolled=True)``).  The only non-smooth points are the
physical switches (reach cut-off, fall) and active-set changes of the solver.

A solve is *failed* when its status is not ``Status.SUCCESS`` or its plan is
not finite.  By default (``on_failure="reference"``) the phase then runs the
reference policy of eqs. (18)–(21) (``r_ref``, ``f_ref``) instead, and the
failure is counted; ``on_failure="iterate"`` keeps a finite last iterate.
A fallen rollout (SPEC §2) is frozen; its later solves are not counted, and
nothing it computes can turn the rest of the batch into NaN.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from jaxmpc._batching import Queue, map_batch, select_members
from jaxmpc._gaits import GaitTable, horizon
from jaxmpc._params import hip_offsets
from jaxmpc._problem import Problem, build_problem_traced
from jaxmpc._rotations import rot_to_euler, rotate_xy, safe_norm
from jaxmpc._scenario import TIME_TOL, LoopConfig, PhaseRecord, Rollout, RolloutStats, Scenario
from jaxmpc._seeds import (CyclePlans, effective_weights, empty_cycle, empty_plan, from_cycle, initial_guess,
                           reference_plan, remember, shift_plan, stages_in_first_phase, with_multipliers)
from jaxmpc._simulator import TruthState, apply_push, measure, simulate_division
from jaxmpc._solver import idle_solution, solve, solve_batch
from jaxmpc._solver_types import Guess, Solution, Status

__all__ = ["PhaseSolve", "build_phase_problem", "closed_loop", "closed_loop_batch", "finish_loop", "interp",
           "run_phases", "start_loop"]

Array = jax.Array


def interp(t, times, values):
    """Piecewise-linear interpolation of ``values`` (M, d) at ``t`` (…), held outside the knots.

    Safe for repeated knots (no division by zero in value or gradient).
    """
    times = jnp.asarray(times)
    values = jnp.asarray(values)
    m = times.shape[0]
    if m == 1:
        return jnp.broadcast_to(values[0], jnp.shape(t) + values.shape[1:])
    idx = jnp.clip(jnp.searchsorted(times, t, side="right") - 1, 0, m - 2)
    t0, t1 = times[idx], times[idx + 1]
    span = t1 - t0
    pos = span > 0
    w = jnp.where(pos, jnp.clip((t - t0) / jnp.where(pos, span, 1.0), 0.0, 1.0), 1.0)
    w = w[..., None]
    return (1 - w) * values[idx] + w * values[idx + 1]


def _phase_time(table: GaitTable, cycle, phase):
    return cycle * jnp.asarray(table.period) + jnp.asarray(table.start)[phase]


def build_phase_problem(measured, footholds, table, phase, t, yaw_d, scenario: Scenario, config: LoopConfig):
    """The horizon problem at a phase start and its horizon."""
    hz = horizon(table, phase, n_phases=config.n_phases, divisions=config.divisions)
    dtype = measured.dtype
    nodes = hz.t_nodes.astype(dtype)
    stage_t = t + 0.5 * (nodes[:-1] + nodes[1:])  # midpoints: exact integral of a linear ramp
    cmds = interp(stage_t, scenario.commands.times, scenario.commands.values).astype(dtype)
    weights = effective_weights(scenario.weights, config.seed)
    problem = build_problem_traced(measured, footholds, table, phase, cmds, yaw_d, scenario.model, weights,
                                   n_phases=config.n_phases, divisions=config.divisions)
    return problem, hz


class PhaseSolve(NamedTuple):
    """A phase's solve and the plan the phase runs."""

    solution: Solution
    plan: Guess  # the solution, or the reference policy after a failure
    failed: Array  # () bool: status not SUCCESS, or a non-finite plan
    solved: Array  # () bool: the plan is the solver's (not the reference policy)


def _idle_solution(problem: Problem, init: Guess, config: LoopConfig) -> Solution:
    """What a rollout that is not running gets instead of a solve: the reference plan, zero statistics."""
    return idle_solution(problem, config.solver, init, reference_plan(problem))


def _solve_phase(problem: Problem, init: Guess, running, config: LoopConfig) -> PhaseSolve:
    """Solve and choose the plan to run: the solution, or the fallback after a failure.

    A rollout that is not running (fallen or past its duration) skips the solve:
    its results are unused.  One member at a time (``lax.map``, an unbatched
    loop) the skip is real; under ``vmap`` ``lax.cond`` computes both branches,
    which is why a non-running member is handed a benign problem
    (:func:`_idle_inputs`) rather than its fallen state.
    """
    sol = lax.cond(running, lambda: solve(problem, config.solver, init),
                   lambda: _idle_solution(problem, init, config))
    return _phase_plan(sol, problem, config)


def _solve_phases(problem: Problem, init: Guess, running, config: LoopConfig, chunk) -> PhaseSolve:
    """:func:`_solve_phase` for a batch: ``chunk`` members at a time, or queued (:func:`solve_batch`)."""
    if not isinstance(chunk, Queue):
        return map_batch(lambda a: _solve_phase(*a, config=config), (problem, init, running), chunk)
    sol = solve_batch(problem, config.solver, init, slots=chunk.slots, active=running)
    idle = jax.vmap(lambda p, i: _idle_solution(p, i, config))(problem, init)
    sol = select_members(running, sol, idle)
    return jax.vmap(lambda s, p: _phase_plan(s, p, config))(sol, problem)


def _phase_plan(sol: Solution, problem: Problem, config: LoopConfig) -> PhaseSolve:
    """The plan to run after a solve: the solution, or the reference policy after a failure."""
    finite = jnp.all(jnp.isfinite(sol.X)) & jnp.all(jnp.isfinite(sol.U))
    failed = (sol.status != Status.SUCCESS) | ~finite
    use = ~failed if config.on_failure == "reference" else finite
    ref = reference_plan(problem)
    plan = Guess(X=jnp.where(use, sol.X, ref.X), U=jnp.where(use, sol.U, ref.U))
    if with_multipliers(config):  # the multipliers seed the next solve; after a fallback it has none
        plan = plan._replace(friction_multiplier=jnp.where(use, sol.friction_multiplier, jnp.nan),
                             reach_multiplier=jnp.where(use, sol.reach_multiplier, jnp.nan))
    return PhaseSolve(solution=sol, plan=plan, failed=failed, solved=use)


class _Carry(NamedTuple):
    # truth and contact
    state: TruthState
    footholds: Array  # (4, 3)
    # gait clock
    cycle: Array  # () int32
    phase: Array  # () int32
    # controller memory
    yaw_prev: Array  # () last measured (unwrapped) yaw
    yaw_d: Array  # () desired yaw at the next solve
    shifted: Guess | None  # previous applied plan shifted by one phase (None with seed "cycle": unused)
    by_phase: CyclePlans | None  # seed "cycle": the last solution at each gait phase
    has_prev: Array  # () bool
    pushed: Array  # (P,) bool
    # accumulated
    stats: RolloutStats


def _initial_stats(dtype) -> RolloutStats:
    zero = jnp.zeros((), dtype)
    izero = jnp.zeros((), jnp.int32)
    return RolloutStats(fallen=jnp.zeros((), bool), fall_time=jnp.full((), jnp.inf, dtype), time=zero,
                        solves=izero, failures=izero, iterations=zero, iterations_sq=zero, max_iterations=izero,
                        max_abs_roll=zero, max_abs_pitch=zero, reach_events=izero, speed_error=zero,
                        velocity_error=zero, samples=izero, tracking_cost=zero)


def _idle_inputs(measured, t, yaw_d, scenario: Scenario):
    """A nominal measurement (level at z0, desired velocity) and footholds under the hips."""
    dtype = measured.dtype
    cmd = interp(t, scenario.commands.times, scenario.commands.values).astype(dtype)
    v_xy = rotate_xy(yaw_d, cmd[:2])
    z0 = jnp.asarray(scenario.model.z0, dtype)
    zero = jnp.zeros((), dtype)
    x = jnp.stack([measured[0], measured[1], z0, zero, zero, yaw_d, v_xy[0], v_xy[1], zero, zero, zero, cmd[2]])
    hips = hip_offsets(scenario.model).astype(dtype)
    feet_xy = measured[None, :2] + rotate_xy(yaw_d, hips[:, :2])
    feet = jnp.concatenate([feet_xy, jnp.zeros((4, 1), dtype)], axis=-1)
    return x, feet


class _PreSolve(NamedTuple):
    # what the phase step computes before the solve and needs after it
    t: Array
    running: Array
    measured: Array
    problem: Problem
    init: Guess
    hz: Any  # the horizon's structure (arrays)
    n_first: Array


class _PhaseRun(NamedTuple):
    """What the truth model runs in the phase in progress (after touchdown and pushes)."""

    state: TruthState  # at the phase start, pushed
    footholds: Array  # (4, 3) world footholds during the phase
    contact: Array  # (4,) bool stance mask
    forces: Array  # (T, 4, 3) the plan's world forces, held per division
    seg: Array  # () division length, s


class _Divisions(NamedTuple):
    """Per-division outputs of :func:`_division_loop` (K, ...)."""

    t_end: Array  # division end times, s
    state: TruthState  # truth state at the division ends
    force: Array  # (4, 3) applied forces, N
    v_d: Array  # (3,) desired world velocity
    speed_err: Array  # ‖v_xy‖ − ‖v_d,xy‖, m/s
    vel_err: Array  # ‖v_xy − v_d,xy‖, m/s
    sq_err: Array  # ‖v − v_d‖², m²/s²
    reach: Array  # int32 stance feet cut off by reach
    fallen: Array  # bool, fallen by the division end
    roll: Array  # |roll|, rad
    pitch: Array  # |pitch|, rad


def _division_loop(run: _PhaseRun, pre: _PreSolve, fallen0, scenario: Scenario, config: LoopConfig):
    """Run the K segments of the phase in progress: ``(state, fallen, fall_time, _Divisions)``."""
    K = config.divisions
    t0, running, problem, hz, n_first = pre.t, pre.running, pre.problem, pre.hz, pre.n_first
    footholds, contact, forces, seg = run.footholds, run.contact, run.forces, run.seg
    dtype = t0.dtype
    h = seg / config.n_substeps

    def body(c, k):
        s, fallen, fall_time = c
        stage = (k * n_first) // K  # a flight phase (1 stage) keeps stage 0
        f = forces[stage]
        res = simulate_division(s, footholds, f, contact, seg, scenario.truth, n_substeps=config.n_substeps,
                                fallen=fallen | ~running)
        t_end = t0 + (k + 1) * seg
        new_fall = res.fallen & ~fallen & running
        fall_time = jnp.where(new_fall, t0 + k * seg + res.n_steps.astype(dtype) * h, fall_time)
        fallen = fallen | (res.fallen & running)
        # Desired velocity at the division end: command rotated by the desired yaw.
        yaw_d = interp(t_end - t0, hz.t_nodes.astype(dtype), problem.xd[:, 5:6])[0]
        cmd = interp(t_end, scenario.commands.times, scenario.commands.values)
        v_d = jnp.concatenate([rotate_xy(yaw_d, cmd[:2]), jnp.zeros(1, dtype)])
        v = res.state.v
        speed_err = safe_norm(v[:2]) - safe_norm(v_d[:2])
        vel_err = safe_norm(v[:2] - v_d[:2])
        euler = rot_to_euler(res.state.rotation)
        out = _Divisions(t_end=t_end, state=res.state, force=f, v_d=v_d, speed_err=speed_err, vel_err=vel_err,
                         sq_err=jnp.sum((v - v_d) ** 2),
                         reach=jnp.where(running, res.reach_events, 0).astype(jnp.int32), fallen=fallen,
                         roll=jnp.abs(euler[0]), pitch=jnp.abs(euler[1]))
        return (res.state, fallen, fall_time), out

    init = (run.state, fallen0, jnp.full((), jnp.inf, dtype))
    (state, fallen, fall_time), outs = lax.scan(body, init, jnp.arange(K))
    return state, fallen, fall_time, outs


def _phase_step(carry: _Carry, scenario: Scenario, config: LoopConfig):
    pre = _before_solve(carry, scenario, config)
    return _after_solve(carry, scenario, config, pre, _solve_phase(pre.problem, pre.init, pre.running, config))


def _before_solve(carry: _Carry, scenario: Scenario, config: LoopConfig) -> _PreSolve:
    table = scenario.gait
    state, stats = carry.state, carry.stats
    dtype = state.p.dtype
    t = _phase_time(table, carry.cycle, carry.phase).astype(dtype)
    running = ~stats.fallen & (t < config.duration - TIME_TOL)

    # 1–3: measure, build, solve.  A rollout that is not running solves a
    # benign nominal problem instead (its result is unused): a fallen state
    # would make the solver iterate to its cap, and under vmap every member
    # waits for the slowest.
    measured = measure(state, carry.yaw_prev, config.angular_rate)
    x_solve, feet_solve = _idle_inputs(measured, t, carry.yaw_d, scenario)
    x_solve = jnp.where(running, measured, x_solve)
    feet_solve = jnp.where(running, carry.footholds, feet_solve)
    problem, hz = build_phase_problem(x_solve, feet_solve, table, carry.phase, t, carry.yaw_d, scenario, config)
    if config.seed == "cycle":
        init = from_cycle(carry.by_phase, carry.phase, problem, config.solver)
    else:
        init = initial_guess(problem, hz, config, carry.shifted, carry.has_prev)
    return _PreSolve(t=t, running=running, measured=measured, problem=problem, init=init, hz=hz,
                     n_first=stages_in_first_phase(hz))


def _after_solve(carry: _Carry, scenario: Scenario, config: LoopConfig, pre: _PreSolve, solved: PhaseSolve):
    sol, plan, failed = solved.solution, solved.plan, solved.failed
    table = scenario.gait
    state, stats = carry.state, carry.stats
    dtype = state.p.dtype
    t, running, measured, problem, n_first = pre.t, pre.running, pre.measured, pre.problem, pre.n_first

    # Touchdown: feet landing now take the plan's foothold; the others keep theirs.
    r0 = plan.U[0].reshape(4, 2, 3)[:, 0, :]
    landing = (plan.X[0, :3][None, :] + r0).at[:, 2].set(0.0)
    touchdown = jnp.asarray(table.touchdown)[carry.phase] & running
    footholds = jnp.where(touchdown[:, None], landing, carry.footholds)
    contact = jnp.asarray(table.contact)[carry.phase]

    # 4: pushes due at this phase start, right after the solve.
    pushes = scenario.pushes
    due = ~carry.pushed & (t >= pushes.times - TIME_TOL) & running
    impulse = jnp.sum(jnp.where(due[:, None], pushes.impulse, 0.0), axis=0).astype(dtype)
    angular = jnp.sum(jnp.where(due[:, None], pushes.angular, 0.0), axis=0).astype(dtype)
    state = apply_push(state, impulse, scenario.truth, angular_impulse=angular)
    pushed = carry.pushed | due

    # 5: run the phase.
    phase_duration = jnp.asarray(table.duration)[carry.phase].astype(dtype)
    seg = phase_duration / config.divisions
    forces = plan.U.reshape(-1, 4, 2, 3)[:, :, 1, :]
    new_state, fallen, fall_time, outs = _division_loop(
        _PhaseRun(state=state, footholds=footholds, contact=contact, forces=forces, seg=seg), pre, stats.fallen,
        scenario, config)

    # Accumulate statistics over the running part.
    run_i = running.astype(jnp.int32)
    its = sol.iterations.astype(dtype)
    settled = running & ~outs.fallen & (outs.t_end >= config.settle_time - TIME_TOL)
    stats = RolloutStats(
        fallen=fallen,
        fall_time=jnp.where(jnp.isfinite(stats.fall_time), stats.fall_time, fall_time),
        time=jnp.where(running, t + phase_duration, stats.time),
        solves=stats.solves + run_i,
        failures=stats.failures + (running & failed).astype(jnp.int32),
        iterations=stats.iterations + jnp.where(running, its, 0.0),
        iterations_sq=stats.iterations_sq + jnp.where(running, its * its, 0.0),
        max_iterations=jnp.maximum(stats.max_iterations, jnp.where(running, sol.iterations, 0)),
        max_abs_roll=jnp.maximum(stats.max_abs_roll, jnp.max(jnp.where(running, outs.roll, 0.0))),
        max_abs_pitch=jnp.maximum(stats.max_abs_pitch, jnp.max(jnp.where(running, outs.pitch, 0.0))),
        reach_events=stats.reach_events + jnp.sum(outs.reach, dtype=jnp.int32),
        speed_error=stats.speed_error + jnp.sum(jnp.where(settled, jnp.abs(outs.speed_err), 0.0)),
        velocity_error=stats.velocity_error + jnp.sum(jnp.where(settled, outs.vel_err, 0.0)),
        samples=stats.samples + jnp.sum(settled).astype(jnp.int32),
        tracking_cost=stats.tracking_cost + jnp.where(running, seg * jnp.sum(outs.sq_err), 0.0),
    )

    # Next phase.
    nxt = carry.phase + 1
    wrap = nxt >= jnp.asarray(table.n_phases)
    keep = lambda new, old: jnp.where(running, new, old)  # noqa: E731
    carry_out = _Carry(
        state=new_state,
        footholds=footholds,
        cycle=keep(carry.cycle + wrap.astype(jnp.int32), carry.cycle),
        phase=keep(jnp.where(wrap, 0, nxt), carry.phase).astype(jnp.int32),
        yaw_prev=keep(measured[5], carry.yaw_prev),
        yaw_d=keep(problem.xd[n_first, 5], carry.yaw_d),
        shifted=(None if carry.shifted is None else
                 jax.tree_util.tree_map(keep, shift_plan(plan, n_first), carry.shifted)),
        by_phase=(None if carry.by_phase is None else
                  jax.tree_util.tree_map(keep, remember(carry.by_phase, carry.phase, problem, plan, solved.solved),
                                         carry.by_phase)),
        has_prev=carry.has_prev | running,
        pushed=pushed,
        stats=stats,
    )
    record = PhaseRecord(
        time=t, phase=carry.phase, running=running, measured=measured, yaw_desired=carry.yaw_d,
        footholds=footholds, contact=contact, push=impulse,
        plan_X=plan.X if config.log_plans else None, plan_U=plan.U if config.log_plans else None,
        iterations=jnp.where(running, sol.iterations, 0), status=jnp.where(running, sol.status, 0),
        objective=jnp.where(running, sol.objective, 0.0), violation=jnp.where(running, sol.violation, 0.0),
        failed=failed & running, division_time=outs.t_end, states=outs.state, forces=outs.force,
        desired_velocity=outs.v_d, speed_error=outs.speed_err, reach_events=outs.reach,
        fallen=outs.fallen,
        plan_friction_multiplier=plan.friction_multiplier if config.log_plans else None,
        plan_reach_multiplier=plan.reach_multiplier if config.log_plans else None,
    )
    return carry_out, record


def closed_loop(scenario: Scenario, config: LoopConfig) -> Rollout:
    """The closed loop as a pure function (jit with ``config`` static; vmap over scenarios).

    No validation: ``config`` must be resolved (:func:`resolve_config`) and
    ``scenario.gait`` a :class:`~jaxmpc.GaitTable`.  Use :func:`simulate` /
    :func:`simulate_batch` for checked, compiled calls; call this one inside
    your own ``jit``/``vmap``/``grad``.

    Returns:
        A :class:`Rollout` (``wall_seconds`` and ``solve_seconds`` None).
    """
    if not config.resolved:
        raise ValueError("closed_loop needs a resolved LoopConfig (see resolve_config)")
    carry, (log, saved) = run_phases(start_loop(scenario, config), scenario, config, config.n_iterations)
    return finish_loop(carry, scenario, log, saved)


def start_loop(scenario: Scenario, config: LoopConfig):
    """The loop's state before its first phase (see :func:`run_phases`)."""
    return _initial_carry(scenario, config)


def run_phases(carry, scenario: Scenario, config: LoopConfig, length: int):
    """``length`` phases of the closed loop from ``carry``: ``(carry, (log, saved))`` of those phases.

    :func:`closed_loop` is ``start_loop``, then ``run_phases`` of ``n_iterations``,
    then :func:`finish_loop`; running the phases in pieces gives the same
    rollout (phases after the end of the run change nothing).
    """
    def body(c, _):
        c, record = _phase_step(c, scenario, config)
        return c, _outputs(record, config)

    return lax.scan(jax.checkpoint(body) if config.checkpoint else body, carry, None, length=length)


def finish_loop(carry, scenario: Scenario, log, saved) -> Rollout:
    """The :class:`Rollout` of a loop state and its stacked phase outputs."""
    return Rollout(stats=carry.stats, final=carry.state, initial=_initial_truth(scenario), log=log, saved=saved)


def _initial_truth(scenario: Scenario) -> TruthState:
    return jax.tree_util.tree_map(jnp.asarray, scenario.state)


def _outputs(record, config: LoopConfig):
    log = record if config.log == "full" else None
    saved = config.save_fn(record) if config.save_fn is not None else None
    return log, saved


def _initial_carry(scenario: Scenario, config: LoopConfig) -> _Carry:
    state = _initial_truth(scenario)
    dtype = state.p.dtype
    T = config.n_stages
    yaw0 = rot_to_euler(state.rotation)[2]
    return _Carry(
        state=state,
        footholds=jnp.asarray(scenario.footholds, dtype),
        cycle=jnp.zeros((), jnp.int32),
        phase=jnp.zeros((), jnp.int32),
        yaw_prev=yaw0,
        yaw_d=yaw0,
        shifted=None if config.seed == "cycle" else empty_plan(T, dtype, config),
        by_phase=empty_cycle(T, dtype, config) if config.seed == "cycle" else None,
        has_prev=jnp.zeros((), bool),
        pushed=jnp.zeros(jnp.shape(scenario.pushes.times), bool),
        stats=_initial_stats(dtype),
    )


def closed_loop_batch(scenario: Scenario, config: LoopConfig, chunk: int) -> Rollout:
    """A batch of closed loops: the solves ``chunk`` at a time, everything else vmapped.

    Same results as ``jax.vmap(closed_loop)`` (no validation; see
    :func:`closed_loop`).  The truth model, problem building and logging are
    many small elementwise operations that batch well; the solver's
    iterations do not (a vmapped ``while_loop`` runs as long as its slowest
    member), so every phase's batch of solves runs through
    ``lax.map`` over chunks of ``chunk`` problems in lock step.

    Args:
        scenario: a :class:`Scenario` with one leading batch axis.
        config: a resolved :class:`LoopConfig`.
        chunk: solves vmapped together (≥ the batch: the whole batch), or a
            resolved ``"queue"`` (:func:`jaxmpc.batch_chunk`).

    Returns:
        A :class:`Rollout` with a leading batch axis.
    """
    if not config.resolved:
        raise ValueError("closed_loop_batch needs a resolved LoopConfig (see resolve_config)")
    carry = jax.vmap(lambda sc: _initial_carry(sc, config))(scenario)

    def body(c, _):
        pre = jax.vmap(lambda cc, sc: _before_solve(cc, sc, config))(c, scenario)
        solved = _solve_phases(pre.problem, pre.init, pre.running, config, chunk)
        c, record = jax.vmap(lambda cc, sc, pp, so: _after_solve(cc, sc, config, pp, so))(c, scenario, pre, solved)
        return c, jax.vmap(lambda r: _outputs(r, config))(record)

    carry, (log, saved) = lax.scan(jax.checkpoint(body) if config.checkpoint else body, carry, None,
                                   length=config.n_iterations)
    # The scan stacks phases first; a Rollout batch has the rollout axis first.
    log, saved = jax.tree_util.tree_map(lambda a: jnp.swapaxes(a, 0, 1), (log, saved))
    return Rollout(stats=carry.stats, final=carry.state, initial=jax.vmap(_initial_truth)(scenario), log=log,
                   saved=saved)
