"""The closed loop of paper Sec. IV-A (SPEC §2, §8) as one compiled program.

At the start of every gait phase the controller

1. measures the truth state, ``x̂ = measure(state, yaw_prev)`` (yaw unwrapped
   against the previous measurement, SPEC §3);
2. builds the horizon problem (the next N phases, K divisions per stance
   phase) with the commands sampled at the stage midpoints and the desired
   yaw continued from the previous solve's desired yaw (SPEC §5);
3. solves it from the configured seed (Table III cases A–D, or the previous
   plan shifted by one phase);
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

import dataclasses
import functools
import math
import time as _time
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from jaxmpc._gaits import MAX_PHASES, Gait, GaitTable, gait_table, get_gait, horizon
from jaxmpc._params import Params, Weights, hip_offsets
from jaxmpc._problem import Problem, build_problem_traced, seed_guess
from jaxmpc._rotations import rot_to_euler
from jaxmpc._simulator import ANGULAR_RATES, TruthState, apply_push, measure, simulate_division, truth_state
from jaxmpc._solver import Guess, SolverOptions, Status, batch_chunk, map_batch, required_sizes, solve

__all__ = [
    "Commands",
    "LoopConfig",
    "PhaseRecord",
    "Pushes",
    "Rollout",
    "RolloutStats",
    "Scenario",
    "SEEDS",
    "closed_loop",
    "closed_loop_batch",
    "constant_commands",
    "make_pushes",
    "ramp_commands",
    "resolve_config",
    "simulate",
    "simulate_batch",
    "stack_scenarios",
    "standing_start",
    "summary",
    "time_solves",
]

Array = jax.Array

#: Seeds of the solve at every phase: Table III cases (inputs seeded with
#: zero/zero, f_ref/zero, f_ref/r_ref with R = 0, f_ref/r_ref with the
#: scenario's R) or ``"warm"``: the previous plan shifted by one phase (case D
#: for the first solve and for the newly entering phase).
SEEDS = ("A", "B", "C", "D", "warm")
_LOGS = ("full", "summary")
_FAILURE_MODES = ("reference", "iterate")
# Push and end-of-run times closer than this to a phase start count as at it.
_TIME_TOL = 1e-9


# ---------------------------------------------------------------------------
# Configuration and per-rollout data
# ---------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class LoopConfig:
    """Static configuration of the closed loop (frozen, hashable: a ``jit`` static argument).

    Attributes:
        n_phases: horizon N in phases (paper: 2; gallops 3).
        divisions: K divisions per stance phase.
        duration: simulated time, s.  A rollout stops (is frozen) at the first
            phase start at or after ``duration``.
        n_iterations: phases in the scan; ``None``: the fewest that reach
            ``duration`` for every gait of the scenario (set by
            :func:`resolve_config`).
        substep: largest RK4 sub-step of the truth model, s (SPEC §2: ≤ 1 ms).
        n_substeps: RK4 sub-steps per division; ``None``: from the longest
            division of the gait(s) and ``substep``.
        solver: :class:`~jaxmpc._solver.SolverOptions`; ``max_slots`` /
            ``max_footholds`` left ``None`` are sized for the gait(s) by
            :func:`resolve_config` (max over all phases).
        seed: one of :data:`SEEDS`.  Cases ``"A"``–``"C"`` also set R = 0 in
            the solve, as Table III does.
        on_failure: ``"reference"`` (run ``u_ref`` after a failed solve) or
            ``"iterate"`` (run the last iterate if finite, else ``u_ref``).
        log: ``"full"`` (a :class:`PhaseRecord` per phase, stacked) or
            ``"summary"`` (only :class:`RolloutStats`, the final state and
            ``save_fn``'s output: nothing of size ``n`` is kept).
        log_plans: with ``log="full"``, also keep every applied plan (X, U).
        save_fn: optional ``fn(record: PhaseRecord) -> pytree`` evaluated at
            every phase; its outputs are stacked into ``Rollout.saved``
            (diffrax's ``SaveAt(fn=…)``).  Must be hashable (a module-level
            function).
        settle_time: speed errors are averaged from this time on, s.
        angular_rate: what the MPC's ``ω`` is measured as: ``"euler"`` (the
            Euler-angle rates ``Θ̇``, consistent with the model's ``Θ̇ = ω``
            of eqs. 7–8) or ``"body"`` (the body rate, SPEC §3's original wording);
            see :func:`~jaxmpc.measure`.
    """

    n_phases: int = 2
    divisions: int = 4
    duration: float = 2.0
    n_iterations: int | None = None
    substep: float = 1e-3
    n_substeps: int | None = None
    solver: SolverOptions = SolverOptions()
    seed: str = "D"
    on_failure: str = "reference"
    log: str = "full"
    log_plans: bool = True
    save_fn: Callable | None = None
    settle_time: float = 1.0
    angular_rate: str = "euler"

    def __post_init__(self):
        for name in ("n_phases", "divisions"):
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < 1:
                raise ValueError(f"LoopConfig.{name} must be a positive integer, got {value!r}")
        for name in ("n_iterations", "n_substeps"):
            value = getattr(self, name)
            if value is not None and (not isinstance(value, (int, np.integer)) or isinstance(value, bool)
                                      or value < 1):
                raise ValueError(f"LoopConfig.{name} must be None or a positive integer, got {value!r}")
        for name in ("duration", "substep"):
            value = getattr(self, name)
            if not isinstance(value, (int, float, np.floating, np.integer)) or not math.isfinite(value) \
                    or value <= 0:
                raise ValueError(f"LoopConfig.{name} must be positive and finite, got {value!r}")
        if not isinstance(self.settle_time, (int, float, np.floating, np.integer)) or \
                not math.isfinite(self.settle_time) or self.settle_time < 0:
            raise ValueError(f"LoopConfig.settle_time must be non-negative, got {self.settle_time!r}")
        if self.angular_rate not in ANGULAR_RATES:
            raise ValueError(f"LoopConfig.angular_rate must be one of {ANGULAR_RATES}, got {self.angular_rate!r}")
        if self.seed not in SEEDS:
            raise ValueError(f"LoopConfig.seed must be one of {SEEDS}, got {self.seed!r}")
        if self.log not in _LOGS:
            raise ValueError(f"LoopConfig.log must be one of {_LOGS}, got {self.log!r}")
        if self.on_failure not in _FAILURE_MODES:
            raise ValueError(f"LoopConfig.on_failure must be one of {_FAILURE_MODES}, got {self.on_failure!r}")
        if not isinstance(self.solver, SolverOptions):
            raise ValueError(f"LoopConfig.solver must be a SolverOptions, got {type(self.solver).__name__}")
        if self.save_fn is not None and not callable(self.save_fn):
            raise ValueError("LoopConfig.save_fn must be callable or None")

    @property
    def n_stages(self) -> int:
        """T = N·K stages of the horizon."""
        return self.n_phases * self.divisions

    @property
    def resolved(self) -> bool:
        """Whether every size the compiled loop needs is fixed."""
        return (self.n_iterations is not None and self.n_substeps is not None
                and self.solver.max_slots is not None and self.solver.max_footholds is not None)


class Commands(NamedTuple):
    """A command schedule, piecewise linear in time and held outside the knots.

    Attributes:
        times: (M,) knot times, s, non-decreasing (M ≥ 1).
        values: (M, 3) ``(v_x, v_y, ψ̇)`` at the knots: forward and lateral
            speed in the desired-yaw frame (m/s) and yaw rate (rad/s).

    Sampled at the midpoint of every horizon stage (the problem holds a
    command constant over a stage, so the desired yaw and position integrate
    a ramp exactly while it is linear over the stage).  Differentiable in
    ``values`` (and ``times``).
    """

    times: Array
    values: Array


class Pushes(NamedTuple):
    """Scheduled pushes at the CoM (SPEC §2).

    Attributes:
        times: (P,) s; push k is applied at the first phase start at or after
            ``times[k]`` (right after that phase's solve); ``inf``: never.
        impulse: (P, 3) world-frame linear impulses J, N s.
        angular: (P, 3) world-frame angular impulses, N m s.
    """

    times: Array
    impulse: Array
    angular: Array


class Scenario(NamedTuple):
    """Everything that may differ between the rollouts of a batch (a pytree).

    Attributes:
        state: initial :class:`~jaxmpc.TruthState`.
        footholds: (4, 3) initial world footholds (used by feet that start
            in stance without touching down), m.
        gait: the :class:`~jaxmpc.GaitTable` (a gait name or
            :class:`~jaxmpc.Gait` is accepted by :func:`simulate`); a batch
            may stack tables of different gaits.
        commands: :class:`Commands`.
        pushes: :class:`Pushes`.
        truth: :class:`~jaxmpc.Params` of the truth model.
        model: :class:`~jaxmpc.Params` the controller believes (model
            mismatch when different from ``truth``).
        weights: :class:`~jaxmpc.Weights` of the MPC cost.
    """

    state: TruthState
    footholds: Array
    gait: GaitTable
    commands: Commands
    pushes: Pushes
    truth: Params
    model: Params
    weights: Weights


class PhaseRecord(NamedTuple):
    """What happened in one phase (stacked to (n, …) in ``Rollout.log``).

    Per phase:
        time: () phase start time, s.
        phase: () int32 gait phase index.
        running: () bool, the rollout was neither fallen nor finished at the
            phase start (otherwise everything below is frozen or unused).
        measured: (12,) measured state x̂ (yaw unwrapped), before the push.
        yaw_desired: () desired yaw ψ_d,0 of the solve, rad.
        footholds: (4, 3) world footholds during the phase (after touchdown).
        contact: (4,) bool stance mask of the phase.
        push: (3,) linear impulse applied at this phase start, N s.
        plan_X: (T+1, 12) applied plan's states, or None (``log_plans=False``).
        plan_U: (T, 24) applied plan's inputs, or None.
        iterations, status, objective, violation: () solver statistics
            (0 while not running).
        failed: () bool, the solve failed and the fallback ran.
    Per division (K,):
        division_time: (K,) division end times, s.
        states: :class:`~jaxmpc.TruthState` of (K, …) at the division ends.
        forces: (K, 4, 3) applied world forces, N.
        desired_velocity: (K, 3) desired world velocity at the division ends.
        speed_error: (K,) ``‖v_xy‖ − ‖v_d,xy‖`` at the division ends, m/s.
        reach_events: (K,) int32 stance feet cut off by reach.
        fallen: (K,) bool, fallen by the division end.
    """

    time: Array
    phase: Array
    running: Array
    measured: Array
    yaw_desired: Array
    footholds: Array
    contact: Array
    push: Array
    plan_X: Array | None
    plan_U: Array | None
    iterations: Array
    status: Array
    objective: Array
    violation: Array
    failed: Array
    division_time: Array
    states: TruthState
    forces: Array
    desired_velocity: Array
    speed_error: Array
    reach_events: Array
    fallen: Array


class RolloutStats(NamedTuple):
    """Accumulated over a rollout (always computed; nothing grows with its length).

    Attributes:
        fallen: () bool.
        fall_time: () s, end of the sub-step at which it fell (inf if never).
        time: () s simulated (the last phase end reached).
        solves: () int32 solves while running.
        failures: () int32 failed solves (fallback applied).
        iterations: () sum of solver iterations.
        iterations_sq: () sum of squared iterations.
        max_iterations: () int32.
        max_abs_roll, max_abs_pitch: () rad, over the division ends.
        reach_events: () int32 stance feet cut off by reach (per division).
        speed_error: () Σ |‖v_xy‖ − ‖v_d,xy‖| over the division ends at or
            after ``settle_time`` (before any fall), m/s.
        velocity_error: () Σ ‖v_xy − v_d,xy‖ over the same samples, m/s.
        samples: () int32 number of those samples.
        tracking_cost: () ∫ ‖v − v_d‖² dt over the whole rollout (rectangle
            rule on the division ends), m² s⁻¹ — smooth, for tuning.
    """

    fallen: Array
    fall_time: Array
    time: Array
    solves: Array
    failures: Array
    iterations: Array
    iterations_sq: Array
    max_iterations: Array
    max_abs_roll: Array
    max_abs_pitch: Array
    reach_events: Array
    speed_error: Array
    velocity_error: Array
    samples: Array
    tracking_cost: Array


class Rollout(NamedTuple):
    """Result of :func:`simulate` / :func:`closed_loop` (leading batch axis under vmap).

    Attributes:
        stats: :class:`RolloutStats`.
        final: final :class:`~jaxmpc.TruthState`.
        initial: initial :class:`~jaxmpc.TruthState` (for plots).
        log: :class:`PhaseRecord` stacked over the n phases, or None
            (``log="summary"``).
        saved: ``save_fn`` outputs stacked over the phases, or None.
        wall_seconds: wall time of the compiled closed-loop call (compile
            excluded), set by :func:`simulate` with ``timing="total"``.
        solve_seconds: (solves,) wall time of each solve re-run alone, set by
            :func:`simulate` with ``timing="per_solve"`` (see :func:`time_solves`).
    """

    stats: RolloutStats
    final: TruthState
    initial: TruthState
    log: PhaseRecord | None
    saved: Any
    wall_seconds: Any = None
    solve_seconds: Any = None


# ---------------------------------------------------------------------------
# Helpers to build scenarios
# ---------------------------------------------------------------------------


def constant_commands(forward: float = 0.0, lateral: float = 0.0, yaw_rate: float = 0.0) -> Commands:
    """Constant commands as a one-knot :class:`Commands`."""
    return Commands(times=np.zeros(1), values=np.array([[forward, lateral, yaw_rate]], dtype=np.float64))


def ramp_commands(times, values) -> Commands:
    """Piecewise-linear commands through knots ``(times[k], values[k])``.

    Args:
        times: (M,) non-decreasing knot times, s.
        values: (M, 3) ``(v_x, v_y, ψ̇)``, or (M,) forward speeds.
    """
    times = np.asarray(times, dtype=np.float64)
    values = np.asarray(values, dtype=np.float64)
    if values.ndim == 1:
        values = np.stack([values, np.zeros_like(values), np.zeros_like(values)], axis=-1)
    return Commands(times=times, values=values)


def make_pushes(times=(), impulses=(), angular=None) -> Pushes:
    """A push schedule: ``times`` (P,) s, ``impulses`` (P, 3) N s, ``angular`` (P, 3) N m s."""
    times = np.asarray(times, dtype=np.float64).reshape(-1)
    impulses = np.asarray(impulses, dtype=np.float64).reshape(-1, 3)
    angular = np.zeros_like(impulses) if angular is None else np.asarray(angular, dtype=np.float64).reshape(-1, 3)
    return Pushes(times=times, impulse=impulses, angular=angular)


def standing_start(gait: str | Gait, speed: float = 0.0, params: Params | None = None, *,
                   lateral: float = 0.0, yaw_rate: float = 0.0, initial_speed: float | None = None,
                   model: Params | None = None, weights: Weights | None = None,
                   pushes: Pushes | None = None, commands: Commands | None = None) -> Scenario:
    """A :class:`Scenario` level at z0 with the feet under the hips.

    Args:
        gait: library gait name or :class:`~jaxmpc.Gait`.
        speed: commanded forward speed, m/s (constant commands).
        params: truth parameters (default Table II); also the model's unless
            ``model`` is given.
        lateral: commanded lateral speed, m/s.
        yaw_rate: commanded yaw rate, rad/s.
        initial_speed: initial forward velocity, m/s (default: ``speed``).
        model: the controller's parameters (model mismatch).
        weights: cost weights (default Table I).
        pushes: push schedule (default: none).
        commands: a command schedule overriding ``speed``/``lateral``/``yaw_rate``.

    Raises:
        ValueError: for an unknown gait.
    """
    table = gait_table(get_gait(gait))
    params = Params() if params is None else params
    model = params if model is None else model
    weights = Weights() if weights is None else weights
    v0 = speed if initial_speed is None else initial_speed
    state = truth_state(np.array([0.0, 0.0, float(params.z0)]), np.zeros(3), np.array([float(v0), 0.0, 0.0]),
                        np.zeros(3))
    hips = np.asarray(hip_offsets(params))
    footholds = np.asarray(hips, dtype=np.float64).copy()
    footholds[:, 2] = 0.0
    commands = constant_commands(speed, lateral, yaw_rate) if commands is None else commands
    pushes = make_pushes() if pushes is None else pushes
    return Scenario(state=state, footholds=footholds, gait=table, commands=commands, pushes=pushes,
                    truth=params, model=model, weights=weights)


def stack_scenarios(scenarios) -> Scenario:
    """Stack single scenarios into a batch (commands and pushes padded to a common size).

    Command schedules are padded by repeating their last knot, push schedules
    with never-applied pushes (time inf).
    """
    scenarios = [_normalise(s) for s in scenarios]
    if not scenarios:
        raise ValueError("stack_scenarios needs at least one scenario")
    m = max(np.shape(s.commands.times)[0] for s in scenarios)
    p = max(np.shape(s.pushes.times)[0] for s in scenarios)
    padded = []
    for s in scenarios:
        t, v = np.asarray(s.commands.times), np.asarray(s.commands.values)
        k = m - t.shape[0]
        cmd = Commands(np.concatenate([t, np.repeat(t[-1:], k)]), np.concatenate([v, np.repeat(v[-1:], k, 0)]))
        pt, pj, pa = (np.asarray(x) for x in s.pushes)
        k = p - pt.shape[0]
        push = Pushes(np.concatenate([pt, np.full(k, np.inf)]), np.concatenate([pj, np.zeros((k, 3))]),
                      np.concatenate([pa, np.zeros((k, 3))]))
        padded.append(s._replace(commands=cmd, pushes=push))
    return jax.tree_util.tree_map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *padded)


# ---------------------------------------------------------------------------
# Pure-JAX pieces of the loop
# ---------------------------------------------------------------------------


def _interp(t, times, values):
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


def _safe_norm(x):
    """Euclidean norm over the last axis with a finite gradient at zero."""
    sq = jnp.sum(x * x, axis=-1)
    pos = sq > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)


def _rot2(a, v):
    c, s = jnp.cos(a), jnp.sin(a)
    return jnp.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], axis=-1)


def _phase_time(table: GaitTable, cycle, phase):
    return cycle * jnp.asarray(table.period) + jnp.asarray(table.start)[phase]


def _effective_weights(weights: Weights, seed: str) -> Weights:
    if seed in ("A", "B", "C"):  # Table III: R = 0 in cases A–C
        return dataclasses.replace(weights, R=jnp.zeros_like(jnp.asarray(weights.R)))
    return weights


def _stages_in_first_phase(hz):
    return jnp.sum(hz.horizon_phase == 0).astype(jnp.int32)


def _shift(plan: Guess, n0) -> Guess:
    """Move a plan's stages forward by ``n0`` (the stages of the phase just run)."""
    T = plan.U.shape[0]
    src = jnp.clip(jnp.arange(T) + n0, 0, T - 1)
    src_x = jnp.clip(jnp.arange(T + 1) + n0, 0, T)
    return Guess(X=plan.X[src_x], U=plan.U[src])


def _reference_plan(problem: Problem) -> Guess:
    """The reference policy as a plan: states at x_d (x̂_0 measured), inputs u_ref."""
    return Guess(X=problem.xd.at[0].set(problem.x0), U=problem.uref)


def _initial_guess(problem: Problem, hz, config: LoopConfig, shifted: Guess, has_prev):
    """The solver seed of ``config.seed`` (a :class:`Guess`)."""
    seed = config.seed
    if seed == "A":
        return Guess(*seed_guess(problem, forces=False, footholds=False))
    if seed == "B":
        return Guess(*seed_guess(problem, forces=True, footholds=False))
    ref = _reference_plan(problem)
    if seed in ("C", "D"):
        return ref
    # warm: stages of the horizon's first N-1 phases come from the previous
    # plan (one phase later in it); the newly entering phase and the first
    # solve use case D.
    keep = has_prev & (hz.horizon_phase >= 0) & (hz.horizon_phase < config.n_phases - 1)
    keep_x = jnp.concatenate([keep, jnp.zeros(1, bool)])
    return Guess(X=jnp.where(keep_x[:, None], shifted.X, ref.X), U=jnp.where(keep[:, None], shifted.U, ref.U))


def _build(measured, footholds, table, phase, t, yaw_d, scenario: Scenario, config: LoopConfig):
    """The horizon problem at a phase start and its horizon."""
    hz = horizon(table, phase, n_phases=config.n_phases, divisions=config.divisions)
    dtype = measured.dtype
    nodes = hz.t_nodes.astype(dtype)
    stage_t = t + 0.5 * (nodes[:-1] + nodes[1:])  # midpoints: exact integral of a linear ramp
    cmds = _interp(stage_t, scenario.commands.times, scenario.commands.values).astype(dtype)
    weights = _effective_weights(scenario.weights, config.seed)
    problem = build_problem_traced(measured, footholds, table, phase, cmds, yaw_d, scenario.model, weights,
                                   n_phases=config.n_phases, divisions=config.divisions)
    return problem, hz


def _solve_phase(problem: Problem, init: Guess, config: LoopConfig):
    """Solve and choose the plan to run: the solution, or the fallback after a failure."""
    sol = solve(problem, config.solver, init)
    finite = jnp.all(jnp.isfinite(sol.X)) & jnp.all(jnp.isfinite(sol.U))
    failed = (sol.status != Status.SUCCESS) | ~finite
    use = ~failed if config.on_failure == "reference" else finite
    ref = _reference_plan(problem)
    plan = Guess(X=jnp.where(use, sol.X, ref.X), U=jnp.where(use, sol.U, ref.U))
    return sol, plan, failed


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
    shifted: Guess  # previous applied plan shifted by one phase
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
    cmd = _interp(t, scenario.commands.times, scenario.commands.values).astype(dtype)
    v_xy = _rot2(yaw_d, cmd[:2])
    z0 = jnp.asarray(scenario.model.z0, dtype)
    zero = jnp.zeros((), dtype)
    x = jnp.stack([measured[0], measured[1], z0, zero, zero, yaw_d, v_xy[0], v_xy[1], zero, zero, zero, cmd[2]])
    hips = hip_offsets(scenario.model).astype(dtype)
    feet_xy = measured[None, :2] + _rot2(yaw_d, hips[:, :2])
    feet = jnp.concatenate([feet_xy, jnp.zeros((4, 1), dtype)], axis=-1)
    return x, feet


def _division_loop(state, footholds, contact, forces, t0, seg, running, fallen0, problem, hz, n_first,
                   scenario: Scenario, config: LoopConfig):
    """Run the K segments of the phase in progress; per-division outputs and accumulators."""
    K = config.divisions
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
        yaw_d = _interp(t_end - t0, hz.t_nodes.astype(dtype), problem.xd[:, 5:6])[0]
        cmd = _interp(t_end, scenario.commands.times, scenario.commands.values)
        v_d = jnp.concatenate([_rot2(yaw_d, cmd[:2]), jnp.zeros(1, dtype)])
        v = res.state.v
        speed_err = _safe_norm(v[:2]) - _safe_norm(v_d[:2])
        vel_err = _safe_norm(v[:2] - v_d[:2])
        euler = rot_to_euler(res.state.rotation)
        out = dict(t_end=t_end, state=res.state, force=f, v_d=v_d, speed_err=speed_err, vel_err=vel_err,
                   sq_err=jnp.sum((v - v_d) ** 2), reach=jnp.where(running, res.reach_events, 0).astype(jnp.int32),
                   fallen=fallen, roll=jnp.abs(euler[0]), pitch=jnp.abs(euler[1]))
        return (res.state, fallen, fall_time), out

    init = (state, fallen0, jnp.full((), jnp.inf, dtype))
    (state, fallen, fall_time), outs = lax.scan(body, init, jnp.arange(K))
    return state, fallen, fall_time, outs


class _PreSolve(NamedTuple):
    # what the phase step computes before the solve and needs after it
    t: Array
    running: Array
    measured: Array
    problem: Problem
    init: Guess
    hz: Any  # the horizon's structure (arrays)
    n_first: Array


def _step(carry: _Carry, scenario: Scenario, config: LoopConfig):
    pre = _before_solve(carry, scenario, config)
    sol, plan, failed = _solve_phase(pre.problem, pre.init, config)
    return _after_solve(carry, scenario, config, pre, sol, plan, failed)


def _before_solve(carry: _Carry, scenario: Scenario, config: LoopConfig) -> _PreSolve:
    table = scenario.gait
    state, stats = carry.state, carry.stats
    dtype = state.p.dtype
    t = _phase_time(table, carry.cycle, carry.phase).astype(dtype)
    running = ~stats.fallen & (t < config.duration - _TIME_TOL)

    # 1–3: measure, build, solve.  A rollout that is not running solves a
    # benign nominal problem instead (its result is unused): a fallen state
    # would make the solver iterate to its cap, and under vmap every member
    # waits for the slowest.
    measured = measure(state, carry.yaw_prev, config.angular_rate)
    x_solve, feet_solve = _idle_inputs(measured, t, carry.yaw_d, scenario)
    x_solve = jnp.where(running, measured, x_solve)
    feet_solve = jnp.where(running, carry.footholds, feet_solve)
    problem, hz = _build(x_solve, feet_solve, table, carry.phase, t, carry.yaw_d, scenario, config)
    init = _initial_guess(problem, hz, config, carry.shifted, carry.has_prev)
    return _PreSolve(t=t, running=running, measured=measured, problem=problem, init=init, hz=hz,
                     n_first=_stages_in_first_phase(hz))


def _after_solve(carry: _Carry, scenario: Scenario, config: LoopConfig, pre: _PreSolve, sol, plan, failed):
    table = scenario.gait
    state, stats = carry.state, carry.stats
    dtype = state.p.dtype
    t, running, measured, problem, hz, n_first = pre.t, pre.running, pre.measured, pre.problem, pre.hz, pre.n_first

    # Touchdown: feet landing now take the plan's foothold; the others keep theirs.
    r0 = plan.U[0].reshape(4, 2, 3)[:, 0, :]
    landing = (plan.X[0, :3][None, :] + r0).at[:, 2].set(0.0)
    touchdown = jnp.asarray(table.touchdown)[carry.phase] & running
    footholds = jnp.where(touchdown[:, None], landing, carry.footholds)
    contact = jnp.asarray(table.contact)[carry.phase]

    # 4: pushes due at this phase start, right after the solve.
    pushes = scenario.pushes
    due = ~carry.pushed & (t >= pushes.times - _TIME_TOL) & running
    impulse = jnp.sum(jnp.where(due[:, None], pushes.impulse, 0.0), axis=0).astype(dtype)
    angular = jnp.sum(jnp.where(due[:, None], pushes.angular, 0.0), axis=0).astype(dtype)
    state = apply_push(state, impulse, scenario.truth, angular_impulse=angular)
    pushed = carry.pushed | due

    # 5: run the phase.
    phase_duration = jnp.asarray(table.duration)[carry.phase].astype(dtype)
    seg = phase_duration / config.divisions
    forces = plan.U.reshape(-1, 4, 2, 3)[:, :, 1, :]
    new_state, fallen, fall_time, outs = _division_loop(state, footholds, contact, forces, t, seg, running,
                                                        stats.fallen, problem, hz, n_first, scenario, config)

    # Accumulate statistics over the running part.
    run_i = running.astype(jnp.int32)
    its = sol.iterations.astype(dtype)
    settled = running & ~outs["fallen"] & (outs["t_end"] >= config.settle_time - _TIME_TOL)
    stats = RolloutStats(
        fallen=fallen,
        fall_time=jnp.where(jnp.isfinite(stats.fall_time), stats.fall_time, fall_time),
        time=jnp.where(running, t + phase_duration, stats.time),
        solves=stats.solves + run_i,
        failures=stats.failures + (running & failed).astype(jnp.int32),
        iterations=stats.iterations + jnp.where(running, its, 0.0),
        iterations_sq=stats.iterations_sq + jnp.where(running, its * its, 0.0),
        max_iterations=jnp.maximum(stats.max_iterations, jnp.where(running, sol.iterations, 0)),
        max_abs_roll=jnp.maximum(stats.max_abs_roll, jnp.max(jnp.where(running, outs["roll"], 0.0))),
        max_abs_pitch=jnp.maximum(stats.max_abs_pitch, jnp.max(jnp.where(running, outs["pitch"], 0.0))),
        reach_events=stats.reach_events + jnp.sum(outs["reach"], dtype=jnp.int32),
        speed_error=stats.speed_error + jnp.sum(jnp.where(settled, jnp.abs(outs["speed_err"]), 0.0)),
        velocity_error=stats.velocity_error + jnp.sum(jnp.where(settled, outs["vel_err"], 0.0)),
        samples=stats.samples + jnp.sum(settled).astype(jnp.int32),
        tracking_cost=stats.tracking_cost + jnp.where(running, seg * jnp.sum(outs["sq_err"]), 0.0),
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
        shifted=jax.tree_util.tree_map(keep, _shift(plan, n_first), carry.shifted),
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
        failed=failed & running, division_time=outs["t_end"], states=outs["state"], forces=outs["force"],
        desired_velocity=outs["v_d"], speed_error=outs["speed_err"], reach_events=outs["reach"],
        fallen=outs["fallen"],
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
    carry = _initial_carry(scenario, config)

    def body(c, _):
        c, record = _step(c, scenario, config)
        return c, _outputs(record, config)

    carry, (log, saved) = lax.scan(body, carry, None, length=config.n_iterations)
    return Rollout(stats=carry.stats, final=carry.state, initial=_initial_state(scenario), log=log, saved=saved)


def _initial_state(scenario: Scenario) -> TruthState:
    return jax.tree_util.tree_map(jnp.asarray, scenario.state)


def _outputs(record, config: LoopConfig):
    log = record if config.log == "full" else None
    saved = config.save_fn(record) if config.save_fn is not None else None
    return log, saved


def _initial_carry(scenario: Scenario, config: LoopConfig) -> _Carry:
    state = _initial_state(scenario)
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
        shifted=Guess(X=jnp.zeros((T + 1, 12), dtype), U=jnp.zeros((T, 24), dtype)),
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
    :func:`~jaxmpc.map_batch`, ``chunk`` problems in lock step.

    Args:
        scenario: a :class:`Scenario` with one leading batch axis.
        config: a resolved :class:`LoopConfig`.
        chunk: solves vmapped together (≥ the batch: the whole batch).

    Returns:
        A :class:`Rollout` with a leading batch axis.
    """
    if not config.resolved:
        raise ValueError("closed_loop_batch needs a resolved LoopConfig (see resolve_config)")
    carry = jax.vmap(lambda sc: _initial_carry(sc, config))(scenario)

    def body(c, _):
        pre = jax.vmap(lambda cc, sc: _before_solve(cc, sc, config))(c, scenario)
        sol, plan, failed = map_batch(lambda a: _solve_phase(a[0], a[1], config), (pre.problem, pre.init), chunk)
        c, record = jax.vmap(lambda cc, sc, pp, so, pl, fa: _after_solve(cc, sc, config, pp, so, pl, fa))(
            c, scenario, pre, sol, plan, failed)
        return c, jax.vmap(lambda r: _outputs(r, config))(record)

    carry, (log, saved) = lax.scan(body, carry, None, length=config.n_iterations)
    # The scan stacks phases first; a Rollout batch has the rollout axis first.
    log, saved = jax.tree_util.tree_map(lambda a: jnp.swapaxes(a, 0, 1), (log, saved))
    return Rollout(stats=carry.stats, final=carry.state, initial=jax.vmap(_initial_state)(scenario), log=log,
                   saved=saved)


# ---------------------------------------------------------------------------
# Validation, resolution and the compiled entry points
# ---------------------------------------------------------------------------


def _is_traced(tree) -> bool:
    return any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(tree))


def _normalise(scenario: Scenario) -> Scenario:
    """Accept a gait name or Gait in ``scenario.gait``; raise ValueError for anything else."""
    if not isinstance(scenario, Scenario):
        raise ValueError(f"scenario must be a jaxmpc Scenario, got {type(scenario).__name__}")
    if isinstance(scenario.gait, (str, Gait)):
        scenario = scenario._replace(gait=gait_table(get_gait(scenario.gait)))
    elif not isinstance(scenario.gait, GaitTable):
        raise ValueError(f"scenario.gait must be a gait name, Gait or GaitTable, got {type(scenario.gait).__name__}")
    if not isinstance(scenario.state, TruthState):
        raise ValueError(f"scenario.state must be a TruthState, got {type(scenario.state).__name__}")
    for name, cls in (("commands", Commands), ("pushes", Pushes), ("truth", Params), ("model", Params),
                      ("weights", Weights)):
        if not isinstance(getattr(scenario, name), cls):
            raise ValueError(f"scenario.{name} must be a {cls.__name__}, got {type(getattr(scenario, name)).__name__}")
    return scenario


def _check(name, value, suffix, batch, *, finite=True, positive=False, nonneg=False, allow_inf=False):
    if isinstance(value, jax.core.Tracer):
        if tuple(value.shape) != batch + suffix:
            raise ValueError(f"{name} must have shape {batch + suffix}, got {tuple(value.shape)}")
        return
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be numeric") from None
    if arr.shape != batch + suffix:
        raise ValueError(f"{name} must have shape {batch + suffix}, got {arr.shape}")
    if finite and not allow_inf and not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite (got NaN or inf)")
    if np.any(np.isnan(arr)):
        raise ValueError(f"{name} must not be NaN")
    if positive and np.any(arr <= 0):
        raise ValueError(f"{name} must be positive")
    if nonneg and np.any(arr < 0):
        raise ValueError(f"{name} must be non-negative")


def _validate(scenario: Scenario, batch: tuple[int, ...]) -> None:
    s = scenario
    for field, shape in (("p", (3,)), ("q", (4,)), ("v", (3,)), ("w", (3,))):
        _check(f"scenario.state.{field}", getattr(s.state, field), shape, batch)
    if not _is_traced(s.state.q):
        norm = np.linalg.norm(np.asarray(s.state.q, dtype=np.float64), axis=-1)
        if np.any(np.abs(norm - 1) > 1e-6):
            raise ValueError("scenario.state.q must be a unit quaternion")
    _check("scenario.footholds", s.footholds, (4, 3), batch)
    g = s.gait
    _check("scenario.gait.duration", g.duration, (MAX_PHASES,), batch, nonneg=True)
    _check("scenario.gait.start", g.start, (MAX_PHASES,), batch, nonneg=True)
    _check("scenario.gait.period", g.period, (), batch, positive=True)
    _check("scenario.gait.stance", g.stance, (4,), batch, positive=True)
    _check("scenario.gait.offsets", g.offsets, (4,), batch, nonneg=True)
    for name in ("contact", "touchdown"):
        if np.shape(getattr(g, name)) != batch + (MAX_PHASES, 4):
            raise ValueError(f"scenario.gait.{name} must have shape {batch + (MAX_PHASES, 4)}")
    n = np.asarray(g.n_phases)
    if n.shape != batch or np.any(n < 1) or np.any(n > MAX_PHASES):
        raise ValueError(f"scenario.gait.n_phases must be in [1, {MAX_PHASES}] with shape {batch}")
    times = s.commands.times
    m = np.shape(times)[len(batch):]
    if len(m) != 1 or m[0] < 1:
        raise ValueError(f"scenario.commands.times must have shape {batch} + (M,) with M ≥ 1, got {np.shape(times)}")
    _check("scenario.commands.times", times, m, batch)
    _check("scenario.commands.values", s.commands.values, m + (3,), batch)
    if not _is_traced(times) and np.any(np.diff(np.asarray(times, dtype=np.float64), axis=-1) < 0):
        raise ValueError("scenario.commands.times must be non-decreasing")
    p = np.shape(s.pushes.times)[len(batch):]
    if len(p) != 1:
        raise ValueError(f"scenario.pushes.times must have shape {batch} + (P,), got {np.shape(s.pushes.times)}")
    _check("scenario.pushes.times", s.pushes.times, p, batch, allow_inf=True, nonneg=True)
    _check("scenario.pushes.impulse", s.pushes.impulse, p + (3,), batch)
    _check("scenario.pushes.angular", s.pushes.angular, p + (3,), batch)
    for which in ("truth", "model"):
        prm = getattr(s, which)
        for name in ("mass", "body_width", "body_length", "lmax", "lmax_mpc", "mu", "z0", "fall_height",
                     "fall_angle"):
            _check(f"scenario.{which}.{name}", getattr(prm, name), (), batch, positive=True)
        _check(f"scenario.{which}.inertia", prm.inertia, (3,), batch, positive=True)
        _check(f"scenario.{which}.gravity", prm.gravity, (3,), batch)
        _check(f"scenario.{which}.arm_lag", prm.arm_lag, (), batch, nonneg=True)
    for name, shape in (("Q", (12,)), ("R", (24,)), ("QT", (12,))):
        if getattr(s.weights, name) is not None:
            _check(f"scenario.weights.{name}", getattr(s.weights, name), shape, batch, nonneg=True)


def _unique_tables(table: GaitTable, batch: tuple[int, ...]) -> list[GaitTable]:
    leaves = [np.asarray(x) for x in table]
    flat = [x.reshape((-1,) + x.shape[len(batch):]) for x in leaves]
    count = flat[0].shape[0]
    seen, out = set(), []
    for b in range(count):
        row = GaitTable(*(x[b] for x in flat))
        key = b"".join(np.ascontiguousarray(x).tobytes() for x in row)
        if key not in seen:
            seen.add(key)
            out.append(row)
    return out


def _phases_to_reach(table: GaitTable, duration: float) -> int:
    n = int(table.n_phases)
    dur = np.asarray(table.duration, dtype=np.float64)
    period = float(table.period)
    full = max(int(math.floor(duration / period)) - 1, 0)
    t, count = full * period, full * n
    while t < duration - _TIME_TOL:
        t += dur[count % n]
        count += 1
    return max(count, 1)


def resolve_config(config: LoopConfig, scenario: Scenario) -> LoopConfig:
    """Fill the sizes ``config`` leaves open from the concrete gait table(s).

    * ``n_iterations``: the most phases any rollout's gait needs to reach
      ``duration``;
    * ``n_substeps``: ``ceil(longest phase / K / substep)`` (every division,
      flight segments included, then has sub-steps ≤ ``substep``);
    * ``solver.max_slots`` / ``max_footholds``: :func:`~jaxmpc._solver.required_sizes`
      maximised over the problems built at every phase of every gait.
    """
    scenario = _normalise(scenario)
    if config.resolved:
        return config
    if _is_traced(scenario.gait):
        raise ValueError("cannot size the loop from a traced gait table: pass a resolved LoopConfig")
    batch = np.shape(scenario.gait.n_phases)
    tables = _unique_tables(scenario.gait, batch)
    changes = {}
    if config.n_iterations is None:
        changes["n_iterations"] = max(_phases_to_reach(t, float(config.duration)) for t in tables)
    if config.n_substeps is None:
        longest = max(float(np.max(t.duration)) for t in tables) / config.divisions
        changes["n_substeps"] = max(1, int(math.ceil(longest / config.substep - 1e-9)))
    solver = config.solver
    if solver.max_slots is None or solver.max_footholds is None:
        slots, holds = 1, 1
        for t in tables:
            s, h = _sizes_for_gait(t, config.n_phases, config.divisions)
            slots, holds = max(slots, s), max(holds, h)
        solver = dataclasses.replace(solver, max_slots=solver.max_slots or slots,
                                     max_footholds=solver.max_footholds or holds)
        changes["solver"] = solver
    return dataclasses.replace(config, **changes)


def _sizes_for_gait(table: GaitTable, n_phases: int, divisions: int) -> tuple[int, int]:
    """Slot sizes over all phases of one gait, from concrete problems built at each phase."""
    n = int(table.n_phases)
    x0 = np.zeros(12)
    x0[2] = Params().z0
    phases = np.arange(n, dtype=np.int32)
    problems = _build_at_phases(jnp.asarray(x0), GaitTable(*(jnp.asarray(x) for x in table)), jnp.asarray(phases),
                                n_phases=n_phases, divisions=divisions)
    return required_sizes(problems)


def _build_at_phases_impl(x0, table, phases, n_phases, divisions):
    feet = jnp.zeros((4, 3), x0.dtype)
    fn = lambda ph: build_problem_traced(x0, feet, table, ph, jnp.zeros(3, x0.dtype), 0.0, Params(),  # noqa: E731
                                         Weights(), n_phases=n_phases, divisions=divisions)
    return jax.vmap(fn)(phases)


_build_at_phases = jax.jit(_build_at_phases_impl, static_argnames=("n_phases", "divisions"))
_closed_loop_jit = jax.jit(closed_loop, static_argnames=("config",))


_closed_loop_batch_jit = jax.jit(closed_loop_batch, static_argnames=("config", "chunk"))

_TIMINGS = ("none", "total", "per_solve")


def _prepare(scenario: Scenario, config: LoopConfig, batched: bool):
    if not isinstance(config, LoopConfig):
        raise ValueError(f"config must be a LoopConfig, got {type(config).__name__}")
    scenario = _normalise(scenario)
    batch = np.shape(scenario.gait.n_phases)
    if batched and len(batch) != 1:
        raise ValueError(f"simulate_batch needs a scenario with one leading batch axis, got gait batch {batch}")
    if not batched and batch != ():
        raise ValueError("simulate needs a single scenario; use simulate_batch for a batch")
    _validate(scenario, batch)
    config = resolve_config(config, scenario)
    return scenario, config


def _run_timed(fn, scenario, config, timing):
    if timing not in _TIMINGS:
        raise ValueError(f"timing must be one of {_TIMINGS}, got {timing!r}")
    out = fn(scenario, config=config)
    wall = None
    if timing == "total":
        jax.block_until_ready(out)
        start = _time.perf_counter()
        out = jax.block_until_ready(fn(scenario, config=config))  # compiled: no trace, no compile
        wall = _time.perf_counter() - start
    return out._replace(wall_seconds=wall)


def simulate(scenario: Scenario, config: LoopConfig = LoopConfig(), *, timing: str = "none") -> Rollout:
    """Run one closed-loop rollout (validated and compiled; see :func:`closed_loop`).

    Args:
        scenario: a single :class:`Scenario` (``gait`` may be a name).
        config: :class:`LoopConfig`; open sizes are resolved from the gait.
        timing: ``"none"``; ``"total"``: run the compiled loop a second time
            and record its wall time in ``Rollout.wall_seconds``;
            ``"per_solve"``: afterwards re-run every solve alone and record
            its wall time in ``Rollout.solve_seconds`` (:func:`time_solves`;
            needs ``log="full"`` with ``log_plans=True``).

    Raises:
        ValueError: before anything is compiled, for an unknown gait, bad
            shapes, non-positive durations, a NaN state or bad options.
    """
    if timing not in _TIMINGS:
        raise ValueError(f"timing must be one of {_TIMINGS}, got {timing!r}")
    scenario, config = _prepare(scenario, config, batched=False)
    out = _run_timed(_closed_loop_jit, scenario, config, "none" if timing == "per_solve" else timing)
    if timing == "per_solve":
        out = out._replace(solve_seconds=time_solves(scenario, out, config))
    return out


def simulate_batch(scenario: Scenario, config: LoopConfig = LoopConfig(), *, timing: str = "none",
                   chunk: int | str | None = "auto") -> Rollout:
    """Run a batch of rollouts in one compiled program.

    Args:
        scenario: a :class:`Scenario` whose leaves have one leading batch axis
            (:func:`stack_scenarios`).
        config: :class:`LoopConfig` shared by the batch.
        timing: ``"none"`` or ``"total"`` (wall time of the whole batch).
        chunk: solves run in lock step (vmapped) at each phase; chunks run in
            sequence (``lax.map``), while the truth model and everything else
            is vmapped over the whole batch (:func:`closed_loop_batch`).
            ``None``: the whole batch vmapped; ``"auto"`` (default): 1 on the
            CPU, where each solve then stops at its own iteration count, the
            whole batch on an accelerator (:func:`jaxmpc.batch_chunk`).
            Results do not depend on it.

    Returns:
        A :class:`Rollout` with a leading batch axis on every array.
    """
    if timing not in _TIMINGS or timing == "per_solve":
        raise ValueError(f"timing must be 'none' or 'total' for a batch, got {timing!r}")
    scenario, config = _prepare(scenario, config, batched=True)
    chunk = batch_chunk(chunk, int(np.shape(scenario.gait.n_phases)[0]))
    return _run_timed(functools.partial(_closed_loop_batch_jit, chunk=chunk), scenario, config, timing)


# ---------------------------------------------------------------------------
# Timing pass and summary
# ---------------------------------------------------------------------------


def _replay_impl(scenario: Scenario, log: PhaseRecord, config: LoopConfig):
    """Rebuild every logged problem and its seed exactly as the loop did."""
    table = scenario.gait
    T = config.n_stages

    def one(measured, footholds, phase, t, yaw_d, prev_X, prev_U, prev_phase, has_prev):
        problem, hz = _build(measured, footholds, table, phase, t, yaw_d, scenario, config)
        prev_hz = horizon(table, prev_phase, n_phases=config.n_phases, divisions=config.divisions)
        shifted = _shift(Guess(prev_X, prev_U), _stages_in_first_phase(prev_hz))
        return problem, _initial_guess(problem, hz, config, shifted, has_prev)

    n = log.time.shape[0]
    prev_X = jnp.concatenate([jnp.zeros((1, T + 1, 12), log.plan_X.dtype), log.plan_X[:-1]])
    prev_U = jnp.concatenate([jnp.zeros((1, T, 24), log.plan_U.dtype), log.plan_U[:-1]])
    prev_phase = jnp.concatenate([log.phase[:1], log.phase[:-1]])
    has_prev = jnp.arange(n) > 0
    return jax.vmap(one)(log.measured, log.footholds, log.phase, log.time, log.yaw_desired, prev_X, prev_U,
                         prev_phase, has_prev)


_replay = jax.jit(_replay_impl, static_argnames=("config",))
_solve_jit = jax.jit(solve, static_argnames=("options",))


def time_solves(scenario: Scenario, rollout: Rollout, config: LoopConfig, *, repeats: int = 1) -> np.ndarray:
    """Dedicated timing pass: wall time of every solve of a rollout, re-run alone.

    Each problem the loop solved (while running) is rebuilt from the log with
    the same seed and solved by one compiled (unbatched) ``solve``; the time
    of each call, ``block_until_ready`` included, is the minimum over
    ``repeats``.  Compilation happens before the first timed call.

    Returns:
        (solves,) seconds.
    """
    scenario, config = _prepare(scenario, config, batched=False)
    log = rollout.log
    if log is None or log.plan_X is None:
        raise ValueError("time_solves needs a rollout simulated with log='full' and log_plans=True")
    problems, guesses = _replay(scenario, log, config=config)
    running = np.flatnonzero(np.asarray(log.running))
    items = [(jax.tree_util.tree_map(lambda x: x[i], problems), jax.tree_util.tree_map(lambda x: x[i], guesses))
             for i in running]
    items = jax.block_until_ready(items)
    if items:
        jax.block_until_ready(_solve_jit(items[0][0], options=config.solver, init=items[0][1]))
    times = np.empty(len(items))
    for k, (problem, guess) in enumerate(items):
        best = np.inf
        for _ in range(max(1, repeats)):
            start = _time.perf_counter()
            jax.block_until_ready(_solve_jit(problem, options=config.solver, init=guess))
            best = min(best, _time.perf_counter() - start)
        times[k] = best
    return times


def summary(rollout: Rollout) -> dict:
    """Closed-loop measures of SPEC §11 from a rollout (single or batched).

    Keys: ``fallen``, ``fall_time`` (s, inf if not fallen), ``time`` (s
    simulated), ``mean_speed_error`` (mean ``|‖v_xy‖ − ‖v_d‖|`` over the
    division ends after ``settle_time``, m/s), ``mean_velocity_error`` (mean
    ``‖v_xy − v_d‖``, same samples), ``max_abs_roll``, ``max_abs_pitch`` (rad),
    ``reach_events``, ``solves``, ``failures``, ``iterations`` (dict mean /
    std / max), ``solve_ms`` (dict mean / std / median / source).

    ``solve_ms`` comes from ``Rollout.solve_seconds`` when present (the
    dedicated timing pass: each solve re-run alone; source ``"per_solve"``),
    else from ``Rollout.wall_seconds`` divided by the number of solves (the
    whole closed loop, truth simulation included, over the solves of the
    batch; std and median are then NaN; source ``"total/solves"``), else NaN
    (source ``"none"``).  Batched rollouts give per-rollout arrays.
    """
    s = jax.tree_util.tree_map(np.asarray, rollout.stats)
    solves = s.solves.astype(np.float64)
    per = np.maximum(solves, 1)
    mean_it = s.iterations / per
    std_it = np.sqrt(np.maximum(s.iterations_sq / per - mean_it**2, 0.0))
    samples = np.maximum(s.samples, 1)

    def scalar(x):
        x = np.asarray(x)
        return x.item() if x.ndim == 0 else x

    if rollout.solve_seconds is not None:
        ms = 1e3 * np.asarray(rollout.solve_seconds)
        solve_ms = {"mean": float(np.mean(ms)), "std": float(np.std(ms)), "median": float(np.median(ms)),
                    "source": "per_solve"}
    elif rollout.wall_seconds is not None:
        solve_ms = {"mean": 1e3 * float(rollout.wall_seconds) / max(float(np.sum(solves)), 1.0),
                    "std": math.nan, "median": math.nan, "source": "total/solves"}
    else:
        solve_ms = {"mean": math.nan, "std": math.nan, "median": math.nan, "source": "none"}
    return {
        "fallen": scalar(s.fallen),
        "fall_time": scalar(s.fall_time),
        "time": scalar(s.time),
        "mean_speed_error": scalar(np.where(s.samples > 0, s.speed_error / samples, np.nan)),
        "mean_velocity_error": scalar(np.where(s.samples > 0, s.velocity_error / samples, np.nan)),
        "max_abs_roll": scalar(s.max_abs_roll),
        "max_abs_pitch": scalar(s.max_abs_pitch),
        "reach_events": scalar(s.reach_events),
        "solves": scalar(s.solves),
        "failures": scalar(s.failures),
        "iterations": {"mean": scalar(mean_it), "std": scalar(std_it), "max": scalar(s.max_iterations)},
        "solve_ms": solve_ms,
    }
