"""Running closed-loop experiments: sizing the compiled loop, validated entry points, replay and summary.

:func:`simulate` and :func:`simulate_batch` check a concrete scenario
(:func:`~jaxmpc._scenario.validate_scenario`), size the loop for its gait(s)
(:func:`resolve_config`) and run the compiled :func:`~jaxmpc._loop.closed_loop`;
:func:`time_solves` re-runs every solve of a logged rollout alone;
:func:`summary` reduces a rollout to the measures of SPEC §11.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time as _time

import jax
import jax.numpy as jnp
from jax import lax
import numpy as np

from jaxmpc._batching import batch_chunk
from jaxmpc._executables import call
from jaxmpc._gaits import GaitTable, horizon
from jaxmpc._layout import required_sizes
from jaxmpc._loop import build_phase_problem, closed_loop, closed_loop_batch, finish_loop, run_phases, start_loop
from jaxmpc._params import Params, Weights
from jaxmpc._problem import build_problem_traced
from jaxmpc._scenario import TIME_TOL, LoopConfig, PhaseRecord, Rollout, Scenario, normalise_scenario, \
    validate_scenario
from jaxmpc._seeds import empty_cycle, from_cycle, initial_guess, remember, shift_plan, stages_in_first_phase, \
    with_multipliers
from jaxmpc._solver import solve_jit
from jaxmpc._solver_types import Guess
from jaxmpc._validation import check_choice, check_type, is_traced

__all__ = ["batch_programs", "closed_loop_batch_jit", "closed_loop_jit", "json_ready", "prepare", "replay_problems",
           "resolve_config", "simulate", "simulate_batch", "summary", "time_solves"]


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
    while t < duration - TIME_TOL:
        t += dur[count % n]
        count += 1
    return max(count, 1)


def resolve_config(config: LoopConfig, scenario: Scenario) -> LoopConfig:
    """Fill the sizes ``config`` leaves open from the concrete gait table(s).

    * ``n_iterations``: the most phases any rollout's gait needs to reach
      ``duration``;
    * ``n_substeps``: ``ceil(longest phase / K / substep)`` (every division,
      flight segments included, then has sub-steps ≤ ``substep``);
    * ``solver.max_slots`` / ``max_footholds``: :func:`~jaxmpc.required_sizes`
      maximised over the problems built at every phase of every gait.
    """
    scenario = normalise_scenario(scenario)
    if config.resolved:
        return config
    if is_traced(scenario.gait):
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
    problems = call(_build_at_phases, jnp.asarray(x0), GaitTable(*(jnp.asarray(x) for x in table)),
                    jnp.asarray(phases), n_phases=n_phases, divisions=divisions)
    return required_sizes(problems)


def _build_at_phases_impl(x0, table, phases, n_phases, divisions):
    feet = jnp.zeros((4, 3), x0.dtype)
    fn = lambda ph: build_problem_traced(x0, feet, table, ph, jnp.zeros(3, x0.dtype), 0.0, Params(),  # noqa: E731
                                         Weights(), n_phases=n_phases, divisions=divisions)
    return jax.vmap(fn)(phases)


_build_at_phases = jax.jit(_build_at_phases_impl, static_argnames=("n_phases", "divisions"))
closed_loop_jit = jax.jit(closed_loop, static_argnames=("config",))


closed_loop_batch_jit = jax.jit(closed_loop_batch, static_argnames=("config", "chunk"))

_TIMINGS = ("none", "total", "per_solve")


def prepare(scenario: Scenario, config: LoopConfig, batched: bool):
    check_type("config", config, LoopConfig)
    scenario = normalise_scenario(scenario)
    batch = np.shape(scenario.gait.n_phases)
    if batched and len(batch) != 1:
        raise ValueError(f"simulate_batch needs a scenario with one leading batch axis, got gait batch {batch}")
    if not batched and batch != ():
        raise ValueError("simulate needs a single scenario; use simulate_batch for a batch")
    validate_scenario(scenario, batch)
    config = resolve_config(config, scenario)
    return scenario, config


def _run_timed(fn, scenario, config, timing):
    check_choice("timing", timing, _TIMINGS)
    out = fn(scenario, config=config)
    wall = None
    if timing == "total":
        jax.block_until_ready(out)
        start = _time.perf_counter()
        out = jax.block_until_ready(fn(scenario, config=config))  # compiled: no trace, no compile
        wall = _time.perf_counter() - start
    return out._replace(wall_seconds=wall)


_start_loop_jit = jax.jit(start_loop, static_argnames=("config",))
_run_phases_jit = jax.jit(run_phases, static_argnames=("config", "length"))
# Phases per compiled call when simulate shows progress: a few seconds of robot time each.
_PROGRESS_PHASES = 8


def _simulate_with_progress(scenario: Scenario, config: LoopConfig) -> Rollout:
    """The loop in host-side pieces of ``_PROGRESS_PHASES`` phases, with a progress bar and ETA (same rollout)."""
    from tqdm import tqdm

    n = config.n_iterations
    length = min(_PROGRESS_PHASES, n)
    carry = call(_start_loop_jit, scenario, config=config)
    pieces = []
    with tqdm(total=n, unit="phase", desc="simulating", dynamic_ncols=True, leave=False) as bar:
        done = 0
        while done < n:  # the last piece may run past n: phases after the end change nothing, and are cut
            carry, out = call(_run_phases_jit, carry, scenario, config=config, length=length)
            pieces.append(jax.tree_util.tree_map(np.asarray, out))
            done += length
            bar.update(min(length, n - bar.n))
    log, saved = jax.tree_util.tree_map(lambda *xs: np.concatenate(xs)[:n], *pieces)
    return finish_loop(carry, scenario, log, saved)


def simulate(scenario: Scenario, config: LoopConfig = LoopConfig(), *, timing: str = "none",
             progress: bool = False) -> Rollout:
    """Run one closed-loop rollout (validated and compiled; see :func:`closed_loop`).

    Args:
        scenario: a single :class:`Scenario` (``gait`` may be a name).
        config: :class:`LoopConfig`; open sizes are resolved from the gait.
        timing: ``"none"``; ``"total"``: run the compiled loop a second time
            and record its wall time in ``Rollout.wall_seconds``;
            ``"per_solve"``: afterwards re-run every solve alone and record
            its wall time in ``Rollout.solve_seconds`` (:func:`time_solves`;
            needs ``log="full"`` with ``log_plans=True``).
        progress: show a progress bar with the ETA: the loop then runs in
            host-side pieces of a few phases (the same rollout; one more
            compiled program).

    Raises:
        ValueError: before anything is compiled, for an unknown gait, bad
            shapes, non-positive durations, a NaN state or bad options.
    """
    check_choice("timing", timing, _TIMINGS)
    check_type("progress", progress, bool)
    scenario, config = prepare(scenario, config, batched=False)
    if progress and timing == "total":
        raise ValueError("timing='total' times the whole compiled loop: not with progress=True")
    if progress:
        out = _simulate_with_progress(scenario, config)
    else:
        out = _run_timed(functools.partial(call, closed_loop_jit), scenario, config,
                         "none" if timing == "per_solve" else timing)
    if timing == "per_solve":
        out = out._replace(solve_seconds=time_solves(scenario, out, config))
    return out


def simulate_batch(scenario: Scenario, config: LoopConfig = LoopConfig(), *, timing: str = "none",
                   chunk: int | str | None = "auto", devices=None) -> Rollout:
    """Run a batch of rollouts in one compiled program.

    Args:
        scenario: a :class:`Scenario` whose leaves have one leading batch axis
            (:func:`stack_scenarios`).
        config: :class:`LoopConfig` shared by the batch.
        timing: ``"none"`` or ``"total"`` (wall time of the whole batch).
        chunk: solves run in lock step (vmapped) at each phase; chunks run in
            sequence (``lax.map``), while the truth model and everything else
            is vmapped over the whole batch (:func:`closed_loop_batch`).
            ``None``: the whole batch vmapped; ``"queue"``: the solves in
            lock step 64 at a time, each slot refilled as its member converges
            (:func:`jaxmpc.solve_batch`); ``"auto"`` (default): 1 on the
            CPU, where each solve then stops at its own iteration count, the
            whole batch on an accelerator (:func:`jaxmpc.batch_chunk`).
            Results do not depend on it.
        devices: ``None`` (default): the default device; ``"local"``: every
            device of this process (``jax.local_devices()``); or a sequence of
            devices.  With more than one the batch is split over a
            one-axis device mesh (``jax.shard_map``; padded to a multiple of
            the device count, the padding dropped) and ``chunk`` applies to
            each device's share.  Results do not depend on it.

    Returns:
        A :class:`Rollout` with a leading batch axis on every array.
    """
    if timing not in _TIMINGS or timing == "per_solve":
        raise ValueError(f"timing must be 'none' or 'total' for a batch, got {timing!r}")
    devices = _check_devices(devices)
    scenario, config = prepare(scenario, config, batched=True)
    batch = int(np.shape(scenario.gait.n_phases)[0])
    if len(devices) <= 1:
        chunk = batch_chunk(chunk, batch)
        fn = functools.partial(closed_loop_batch_jit, chunk=chunk)
        if devices:
            scenario = jax.device_put(scenario, devices[0])
        return _run_timed(fn, scenario, config, timing)
    share = -(-batch // len(devices))
    pad = share * len(devices) - batch
    if pad:  # repeat the last member: every device runs the same program on `share` rollouts
        scenario = jax.tree_util.tree_map(lambda a: np.concatenate([a, np.repeat(a[-1:], pad, axis=0)]), scenario)
    fn = _sharded_loop(tuple(devices), batch_chunk(chunk, share))
    out = _run_timed(fn, scenario, config, timing)
    if pad:
        out = out._replace(**{f: jax.tree_util.tree_map(lambda a: a[:batch], getattr(out, f))
                              for f in ("stats", "final", "initial", "log", "saved")})
    return out


def _check_devices(devices) -> list:
    if devices is None:
        return []
    if isinstance(devices, str):
        check_choice("devices", devices, ("local",))
        return list(jax.local_devices())
    try:
        devices = list(devices)
    except TypeError:
        raise ValueError(f"devices must be None, 'local' or a sequence of jax devices, got {devices!r}") from None
    if not devices or not all(isinstance(d, jax.Device) for d in devices):
        raise ValueError(f"devices must be None, 'local' or a non-empty sequence of jax devices, got {devices!r}")
    if len(set(devices)) != len(devices):
        raise ValueError("devices: each device at most once")
    return devices


@functools.lru_cache(maxsize=8)
def _sharded_loop(devices: tuple, chunk: int):
    """The batched loop with its batch axis split over ``devices`` (one compiled program, cached per mesh)."""
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    mesh = Mesh(np.asarray(devices), ("rollout",))
    spec = PartitionSpec("rollout")

    def run(scenario, config):
        # Each device runs the ordinary batched loop on its own rollouts: there is no communication.
        body = jax.shard_map(functools.partial(closed_loop_batch, config=config, chunk=chunk), mesh=mesh,
                             in_specs=spec, out_specs=spec, check_vma=False)
        return body(scenario)

    compiled = jax.jit(run, static_argnames=("config",))
    sharding = NamedSharding(mesh, spec)

    def call(scenario, config):
        return compiled(jax.device_put(scenario, sharding), config=config)

    _MESH_PROGRAMS.append(compiled)
    return call


_MESH_PROGRAMS: list = []


def batch_programs() -> int:
    """How many batched closed-loop programs have been compiled so far (one device and device meshes)."""
    return closed_loop_batch_jit._cache_size() + sum(f._cache_size() for f in _MESH_PROGRAMS)


# ---------------------------------------------------------------------------
# Timing pass and summary
# ---------------------------------------------------------------------------


def replay_problems(scenario: Scenario, log: PhaseRecord, config: LoopConfig):
    """Rebuild every logged problem and its seed exactly as the loop did."""
    table = scenario.gait

    def one(measured, footholds, phase, t, yaw_d, prev, prev_phase, has_prev):
        problem, hz = build_phase_problem(measured, footholds, table, phase, t, yaw_d, scenario, config)
        if config.seed == "cycle":  # seeded below, from the log in order
            return problem, None
        prev_hz = horizon(table, prev_phase, n_phases=config.n_phases, divisions=config.divisions)
        shifted = shift_plan(prev, stages_in_first_phase(prev_hz))
        return problem, initial_guess(problem, hz, config, shifted, has_prev)

    def previous(a, fill):  # the plan of the phase before; before the first phase the loop's empty plan
        return None if a is None else jnp.concatenate([jnp.full_like(a[:1], fill), a[:-1]])

    n = log.time.shape[0]
    prev = Guess(X=previous(log.plan_X, 0.0), U=previous(log.plan_U, 0.0),
                 friction_multiplier=previous(log.plan_friction_multiplier, jnp.nan),
                 reach_multiplier=previous(log.plan_reach_multiplier, jnp.nan))
    prev_phase = jnp.concatenate([log.phase[:1], log.phase[:-1]])
    has_prev = jnp.arange(n) > 0
    problems, seeds = jax.vmap(one)(log.measured, log.footholds, log.phase, log.time, log.yaw_desired, prev,
                                    prev_phase, has_prev)
    if config.seed != "cycle":
        return problems, seeds

    # "cycle": the loop's memory of the last solution at each gait phase, replayed in order.
    def remembered(by_phase, a):
        problem, phase, running, plan = a
        seed = from_cycle(by_phase, phase, problem, config.solver)
        # The loop remembers the plans that are the solver's, not the reference policy: exactly those whose
        # multipliers are logged finite (jaxmpc._loop._phase_plan).
        new = remember(by_phase, phase, problem, plan, jnp.all(jnp.isfinite(plan.reach_multiplier)))
        return jax.tree_util.tree_map(lambda x, y: jnp.where(running, x, y), new, by_phase), seed

    plans = Guess(X=log.plan_X, U=log.plan_U, friction_multiplier=log.plan_friction_multiplier,
                  reach_multiplier=log.plan_reach_multiplier)
    start = empty_cycle(log.plan_U.shape[1], log.plan_U.dtype, config)
    _, seeds = lax.scan(remembered, start, (problems, log.phase, log.running, plans))
    return problems, seeds


_replay_jit = jax.jit(replay_problems, static_argnames=("config",))


def time_solves(scenario: Scenario, rollout: Rollout, config: LoopConfig, *, repeats: int = 1) -> np.ndarray:
    """Dedicated timing pass: wall time of every solve of a rollout, re-run alone.

    Each problem the loop solved (while running) is rebuilt from the log with
    the same seed and solved by one compiled (unbatched) ``solve``; the time
    of each call, ``block_until_ready`` included, is the minimum over
    ``repeats``.  Compilation happens before the first timed call.

    Returns:
        (solves,) seconds.
    """
    scenario, config = prepare(scenario, config, batched=False)
    log = rollout.log
    if log is None or log.plan_X is None:
        raise ValueError("time_solves needs a rollout simulated with log='full' and log_plans=True")
    if with_multipliers(config) and log.plan_friction_multiplier is None:
        raise ValueError(f"time_solves with seed={config.seed!r} needs the plans' multipliers in the log: simulate "
                         f"the rollout with the same config (seed={config.seed!r}, log_plans=True)")
    problems, guesses = _replay_jit(scenario, log, config=config)
    running = np.flatnonzero(np.asarray(log.running))
    items = [(jax.tree_util.tree_map(lambda x: x[i], problems), jax.tree_util.tree_map(lambda x: x[i], guesses))
             for i in running]
    items = jax.block_until_ready(items)
    if items:
        jax.block_until_ready(solve_jit(items[0][0], options=config.solver, init=items[0][1]))
    times = np.empty(len(items))
    for k, (problem, guess) in enumerate(items):
        best = np.inf
        for _ in range(max(1, repeats)):
            start = _time.perf_counter()
            jax.block_until_ready(solve_jit(problem, options=config.solver, init=guess))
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


def json_ready(value):
    """A strict-JSON copy of a :func:`summary` (or any nest of dicts, sequences and scalars).

    Booleans and integers keep their type (counts stay integers), other
    numbers become floats — ``None`` (JSON ``null``) where not finite, e.g. the
    ``fall_time`` of a rollout that did not fall: strict parsers reject
    ``Infinity`` — and anything else its ``str``.
    """
    if isinstance(value, dict):
        return {k: json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_ready(v) for v in value]
    if isinstance(value, str):
        return value
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if value is None:
        return None
    try:
        number = float(value)
    except (TypeError, ValueError):
        return str(value)
    return number if math.isfinite(number) else None
