"""What a closed-loop run is given: its configuration, its scenarios, and what it returns.

:class:`LoopConfig` is static (a ``jit`` argument); a :class:`Scenario` is a
pytree of arrays (a batch stacks them); :class:`Rollout` holds the result
(:class:`RolloutStats` always, a :class:`PhaseRecord` per phase with
``log="full"``).  Builders make the common scenarios; :func:`validate_scenario`
checks a concrete one at the public boundary (:mod:`jaxmpc._validation`).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable, NamedTuple

import jax
import numpy as np

from jaxmpc._gaits import MAX_PHASES, Gait, GaitTable, gait_table, get_gait
from jaxmpc._params import Params, Weights, check_params, hip_offsets
from jaxmpc._simulator import ANGULAR_RATES, TruthState, truth_state
from jaxmpc._solver_types import SolverOptions
from jaxmpc._validation import check_array, check_choice, check_type, is_traced

__all__ = ["FAILURE_MODES", "LOGS", "SEEDS", "TIME_TOL", "Commands", "LoopConfig", "PhaseRecord", "Pushes", "Rollout",
           "RolloutStats", "Scenario", "constant_commands", "make_pushes", "normalise_scenario", "ramp_commands",
           "stack_scenarios", "standing_start", "validate_scenario"]

Array = jax.Array

#: Seeds of the solve at every phase: Table III cases (inputs seeded with
#: zero/zero, f_ref/zero, f_ref/r_ref with R = 0, f_ref/r_ref with the
#: scenario's R), ``"warm"``: the previous plan shifted by one phase (case D
#: for the first solve and for the newly entering phase), or ``"warm_dual"``:
#: the same with the previous solution's multipliers of (23)–(24) (a
#: primal–dual warm start; the entering phase's rows start as inactive ones),
#: or ``"cycle"`` (the default): the solution at the same gait phase one gait
#: cycle earlier with its multipliers, moved to the new measurement, where it
#: starts no worse than case D (case D otherwise).  See :mod:`jaxmpc._seeds`.
SEEDS = ("A", "B", "C", "D", "warm", "warm_dual", "cycle")
LOGS = ("full", "summary")
FAILURE_MODES = ("reference", "iterate")
# Push and end-of-run times closer than this to a phase start count as at it.
TIME_TOL = 1e-9


# ---------------------------------------------------------------------------
# Configuration, scenario and results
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
        solver: :class:`~jaxmpc.SolverOptions`; ``max_slots`` /
            ``max_footholds`` left ``None`` are sized for the gait(s) by
            :func:`resolve_config` (max over all phases).
        seed: one of :data:`SEEDS` (default ``"cycle"``: the solution at
            the same gait phase one cycle earlier where it starts no worse
            than case D, which converges to the case-D seed's optimum in
            fewer iterations).  Cases ``"A"``–``"C"`` also set R = 0 in the
            solve, as Table III does.
        on_failure: ``"reference"`` (run ``u_ref`` after a failed solve) or
            ``"iterate"`` (run the last iterate if finite, else ``u_ref``).
        log: ``"full"`` (a :class:`PhaseRecord` per phase, stacked) or
            ``"summary"`` (only :class:`RolloutStats`, the final state and
            ``save_fn``'s output: nothing of size ``n`` is kept).
        log_plans: with ``log="full"``, also keep every applied plan (X, U;
            with ``seed="warm_dual"`` or ``"cycle"`` its multipliers too).
        save_fn: optional ``fn(record: PhaseRecord) -> pytree`` evaluated at
            every phase; its outputs are stacked into ``Rollout.saved``
            (diffrax's ``SaveAt(fn=…)``).  Must be hashable (a module-level
            function).
        settle_time: speed errors are averaged from this time on, s.
        angular_rate: what the MPC's ``ω`` is measured as: ``"euler"`` (the
            Euler-angle rates ``Θ̇``, consistent with the model's ``Θ̇ = ω``
            of eqs. 7–8) or ``"body"`` (the body rate, SPEC §3's original wording);
            see :func:`~jaxmpc.measure`.
        checkpoint: recompute each phase in the backward pass instead of
            storing its intermediates (``jax.checkpoint`` of the phase): the
            memory of a gradient then grows with the number of phases by one
            carry each, not by every solve's and sub-step's residuals.
    """

    n_phases: int = 2
    divisions: int = 4
    duration: float = 2.0
    n_iterations: int | None = None
    substep: float = 1e-3
    n_substeps: int | None = None
    solver: SolverOptions = SolverOptions()
    seed: str = "cycle"
    on_failure: str = "reference"
    log: str = "full"
    log_plans: bool = True
    save_fn: Callable | None = None
    settle_time: float = 1.0
    angular_rate: str = "euler"
    checkpoint: bool = False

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
        for name, choices in (("angular_rate", ANGULAR_RATES), ("seed", SEEDS), ("log", LOGS),
                              ("on_failure", FAILURE_MODES)):
            check_choice(f"LoopConfig.{name}", getattr(self, name), choices)
        check_type("LoopConfig.solver", self.solver, SolverOptions)
        check_type("LoopConfig.checkpoint", self.checkpoint, bool)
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
    Per phase, with ``seed="warm_dual"`` or ``"cycle"`` and ``log_plans`` (None otherwise):
        plan_friction_multiplier: (T, 4, 4) the plan's multipliers of (24)
            (NaN after a failed solve: the next seed has none).
        plan_reach_multiplier: (T, 4) the plan's multipliers of (23).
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
    plan_friction_multiplier: Array | None = None
    plan_reach_multiplier: Array | None = None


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
# Building scenarios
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
    scenarios = [normalise_scenario(s) for s in scenarios]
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
# Validation
# ---------------------------------------------------------------------------


def normalise_scenario(scenario: Scenario) -> Scenario:
    """Accept a gait name or Gait in ``scenario.gait``; raise ValueError for anything else."""
    check_type("scenario", scenario, Scenario, "jaxmpc Scenario")
    if isinstance(scenario.gait, (str, Gait)):
        scenario = scenario._replace(gait=gait_table(get_gait(scenario.gait)))
    elif not isinstance(scenario.gait, GaitTable):
        raise ValueError(f"scenario.gait must be a gait name, Gait or GaitTable, got {type(scenario.gait).__name__}")
    for name, cls in (("state", TruthState), ("commands", Commands), ("pushes", Pushes), ("truth", Params),
                      ("model", Params), ("weights", Weights)):
        check_type(f"scenario.{name}", getattr(scenario, name), cls)
    return scenario


def _check(name, value, suffix, batch, **kwargs):
    check_array(name, value, batch + suffix, **kwargs)


def validate_scenario(scenario: Scenario, batch: tuple[int, ...]) -> None:
    s = scenario
    for field, shape in (("p", (3,)), ("q", (4,)), ("v", (3,)), ("w", (3,))):
        _check(f"scenario.state.{field}", getattr(s.state, field), shape, batch)
    if not is_traced(s.state.q):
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
    if not is_traced(times) and np.any(np.diff(np.asarray(times, dtype=np.float64), axis=-1) < 0):
        raise ValueError("scenario.commands.times must be non-decreasing")
    p = np.shape(s.pushes.times)[len(batch):]
    if len(p) != 1:
        raise ValueError(f"scenario.pushes.times must have shape {batch} + (P,), got {np.shape(s.pushes.times)}")
    _check("scenario.pushes.times", s.pushes.times, p, batch, allow_inf=True, nonneg=True)
    _check("scenario.pushes.impulse", s.pushes.impulse, p + (3,), batch)
    _check("scenario.pushes.angular", s.pushes.angular, p + (3,), batch)
    for which in ("truth", "model"):
        check_params(f"scenario.{which}", getattr(s, which), batch)
    for name, shape in (("Q", (12,)), ("R", (24,)), ("QT", (12,))):
        if getattr(s.weights, name) is not None:
            _check(f"scenario.weights.{name}", getattr(s.weights, name), shape, batch, nonneg=True)
