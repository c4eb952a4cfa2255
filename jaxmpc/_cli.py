"""Command-line interface: ``jaxmpc problem | solve | run | reproduce | sweep | tune``.

The entry point (not the library) switches JAX to float64 unless
``--float32`` is given, and keeps compiled programs in JAX's persistent
compilation cache (``$JAXMPC_CACHE_DIR``, default ``~/.cache/jaxmpc/jax``;
``JAXMPC_CACHE_DIR=off`` turns it off), so a second run skips most compiling;
``run`` also keeps its loop's compiled programs whole in the ``executables``
folder there (:mod:`jaxmpc._executables`), so a second run does not trace them.
"""

from __future__ import annotations

import argparse
import math
import os
import sys

from jaxmpc._cli_flags import choices, flag_int, flag_number
from jaxmpc._params import LEVER_ARMS
from jaxmpc._scenario import SEEDS, LoopConfig
from jaxmpc._simulator import ANGULAR_RATES
from jaxmpc._validation import check_choice


def _gait_help() -> str:
    from jaxmpc._gaits import GAITS

    return "gait name: " + ", ".join(GAITS)


def _npz_destination(flag: str, path: str) -> str:
    """The ``.npz`` path a problem is written to (``.npz`` added if missing), its folder created now."""
    path = path if path.endswith(".npz") else path + ".npz"
    if os.path.isdir(path):
        raise ValueError(f"{flag} {path}: is a folder, not a file")
    _writable_folder(f"{flag} {path}: its folder", os.path.dirname(os.path.abspath(path)))
    return path


def _writable_folder(what: str, folder: str) -> None:
    """Create ``folder`` now (before any work) and check that it can be written; ``what`` names it."""
    try:
        os.makedirs(folder, exist_ok=True)
    except OSError as err:
        raise ValueError(f"{what} cannot be created ({err.strerror or err})") from None
    if not os.access(folder, os.W_OK):
        raise ValueError(f"{what} is not writable")


def _add_problem(sub) -> None:
    p = sub.add_parser("problem", help="build one PR-MPC problem and write it as .npz",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--gait", required=True, help=_gait_help())
    p.add_argument("--speed", type=float, default=0.0, help="commanded forward speed, m/s")
    p.add_argument("--yaw-rate", type=float, default=0.0, help="commanded yaw rate, rad/s")
    p.add_argument("--phase", type=int, default=0, help="gait phase that starts now")
    p.add_argument("--seed", type=int, default=None,
                   help="perturb roll, pitch (±0.3 rad), velocity (±0.5 m/s), height (±0.05 m)")
    p.add_argument("--horizon", type=int, default=None, help="phases N (default: the gait's)")
    p.add_argument("--divisions", type=int, default=4, help="divisions K per stance phase")
    p.add_argument("--out", required=True, help="output .npz file (.npz is added if missing)")


def _cmd_problem(args) -> int:
    import numpy as np

    from jaxmpc._exchange import save_problem
    from jaxmpc._gaits import get_gait
    from jaxmpc._params import Params
    from jaxmpc._scenarios import scenario_problem

    gait = get_gait(args.gait)
    flag_number("--speed", args.speed, -5.0, 5.0)
    flag_number("--yaw-rate", args.yaw_rate, -3.0, 3.0)
    flag_int("--phase", args.phase, 0, gait.n_phases - 1)
    flag_int("--seed", args.seed, 0, 2**32 - 1)
    flag_int("--horizon", args.horizon, 1, 8)
    flag_int("--divisions", args.divisions, 1, 64)
    out = _npz_destination("--out", args.out)
    params = Params()
    n_phases = gait.n_phases if args.horizon is None else args.horizon
    problem = scenario_problem(gait, args.speed, args.yaw_rate, args.phase, args.seed, params=params,
                               n_phases=n_phases, divisions=args.divisions)
    meta = {
        "gait_name": gait.name, "gait_period": gait.period, "gait_offsets": np.asarray(gait.offsets),
        "gait_stance": np.asarray(gait.stance), "phase_index": args.phase, "N": n_phases,
        "K": args.divisions, "z0": params.z0, "W": params.body_width, "L": params.body_length,
        "cmd": np.array([args.speed, 0.0, args.yaw_rate]), "seed": -1 if args.seed is None else args.seed,
    }
    save_problem(out, problem, meta=meta)
    T = problem.dt.shape[0]
    print(f"wrote {out}: gait {gait.name}, phase {args.phase}, N={n_phases}, K={args.divisions}, "
          f"T={T} stages ({int((np.asarray(problem.dt) > 0).sum())} active), "
          f"{(T + 1) * 12 + T * 24} variables")
    return 0


def _add_solve(sub) -> None:
    p = sub.add_parser("solve", help="solve a problem file (ours or the reference layout); exit status 1 if the "
                                     "solve did not converge", formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("file", help="problem .npz")
    p.add_argument("--out", default=None, help="write the problem with its solution (sol_* keys) here")
    p.add_argument("--max-iterations", type=int, default=50,
                   help="iterations at most (interior point: Newton steps; sqp: quadratic programs)")
    _add_method(p)
    p.add_argument("--verbose", action="store_true", help="print every iteration")


def _add_method(p) -> None:
    from jaxmpc._solver_types import METHODS

    p.add_argument("--method", default=METHODS[0], metavar=choices(METHODS),
                   help="solver: the interior point on the nonlinear problem, or SQP with each quadratic program "
                        "solved by the same interior point (docs/solver.md)")


def _cmd_solve(args) -> int:
    import time

    import jax
    import numpy as np

    from jaxmpc._exchange import load_problem, save_problem
    from jaxmpc._layout import required_sizes
    from jaxmpc._solver import solve_jit
    from jaxmpc._solver_types import METHODS, SolverOptions, Status

    flag_int("--max-iterations", args.max_iterations, 1, 10_000)
    check_choice("--method", args.method, METHODS)
    out = None if args.out is None else _npz_destination("--out", args.out)
    f = load_problem(args.file)
    slots, holds = required_sizes(f.problem)
    options = SolverOptions(max_iterations=args.max_iterations, max_slots=slots, max_footholds=holds,
                            verbose=args.verbose, method=args.method)
    fn = solve_jit  # shared with jaxmpc.solve_problem: one compilation per layout
    t0 = time.perf_counter()
    sol = jax.block_until_ready(fn(f.problem, options=options))
    compile_s = time.perf_counter() - t0
    times = []
    for _ in range(20):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(f.problem, options=options))
        times.append(time.perf_counter() - t0)
    status = Status(int(sol.status))
    print(f"objective        {float(sol.objective):.10g}")
    if f.solution is not None and "obj" in f.solution:
        ref = float(f.solution["obj"])
        print(f"file's sol_obj   {ref:.10g}  (relative difference {abs(float(sol.objective) - ref) / abs(ref):.2e})")
    print(f"iterations       {int(sol.iterations)}  ({args.method})")
    print(f"status           {status.name}: {status.message}")
    print(f"max violation    {float(sol.violation):.3e}  (SI units)")
    print(f"stationarity     {float(sol.stationarity):.3e}")
    print(f"complementarity  {float(sol.complementarity):.3e}")
    print(f"solve time       {np.median(times) * 1e3:.3f} ms median of 20 (compile {compile_s:.1f} s)")
    if out:
        meta = dict(f.meta)
        meta.pop("format", None)
        save_problem(out, f.problem, meta=meta, solution={
            "X": sol.X, "U": sol.U, "obj": sol.objective, "iters": sol.iterations,
            "max_violation": sol.violation, "stationarity": sol.stationarity,
            "complementarity": sol.complementarity, "status": sol.status,
            "friction_multiplier": sol.friction_multiplier, "reach_multiplier": sol.reach_multiplier})
        print(f"wrote {out}")
    return 0 if status == Status.SUCCESS else 1


def _add_run(sub) -> None:
    p = sub.add_parser("run", help="closed-loop PR-MPC run: summary table, summary.json, plots and a GIF",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--gait", default="trot", help=_gait_help())
    p.add_argument("--speed", type=float, default=1.0, help="commanded forward speed, m/s")
    p.add_argument("--yaw-rate", type=float, default=0.0, help="commanded yaw rate, rad/s")
    p.add_argument("--duration", type=float, default=5.0, help="simulated time, s")
    p.add_argument("--push", action="append", default=[], metavar="T:JX,JY,JZ",
                   help="impulse (N s) at the first phase start at or after time T (s); repeatable")
    p.add_argument("--lever-arm", default="paper", metavar=choices(LEVER_ARMS),
                   help="lever arms of the MPC model: eq. (9) as printed, or the midpoint arm of SPEC §3")
    p.add_argument("--angular-rate", default="euler", metavar=choices(ANGULAR_RATES),
                   help="what the MPC's ω is measured as: Euler-angle rates (Θ̇ = ω, eqs. 7-8) or the body rate")
    p.add_argument("--weights", default=None, metavar="FILE",
                   help="cost weights file (.toml or .npz with Q (12), R (24); e.g. a tuning's weights.toml); "
                        "default Table I")
    p.add_argument("--seed", default=LoopConfig().seed, metavar=choices(SEEDS),
                   help="how each solve starts: Table III case A-D (the paper's setting: D; A-C also set R = 0), "
                        "or a warm start (warm: the previous plan shifted, warm_dual: with its multipliers, cycle: "
                        "the solution one gait cycle earlier, moved; see docs/closed_loop.md)")
    p.add_argument("--out", default="out", help="output folder (this run's files in it are replaced)")
    p.add_argument("--no-gif", action="store_true", help="skip the animation")
    p.add_argument("--time-solves", action="store_true",
                   help="afterwards time every solve again, alone, for solve_ms in the summary (a second pass)")
    _add_method(p)


# What `jaxmpc run` writes into its folder: a new run first removes them (no stale GIF beside a new summary).
_RUN_FILES = ("summary.json", "states.png", "footfalls.png", "animation.gif")
# The full log of `run` (every phase's record and plan) is kept in memory: refuse runs whose log would not fit.
_LOG_LIMIT_BYTES = 2 * 2**30


def _run_folder(out: str) -> None:
    if os.path.exists(out) and not os.path.isdir(out):
        raise ValueError(f"--out {out}: exists and is not a folder")
    _writable_folder(f"--out {out}", out)
    for name in _RUN_FILES:
        path = os.path.join(out, name)
        if os.path.isfile(path):
            os.unlink(path)


class _stage:
    """A line per stage of a command, with its wall time: ``  label ... done in 2.1 s``."""

    def __init__(self, label: str, bar: bool = False):
        self.label, self.bar = label, bar  # bar: a progress bar (on stderr) comes between the two halves

    def __enter__(self):
        import time

        self.start = time.perf_counter()
        print(f"  {self.label} ...", end="\n" if self.bar else "", flush=True)

    def __exit__(self, kind, value, tb):
        import time

        head = f"  {self.label}:" if self.bar else ""
        print(f"{head} {'done' if kind is None else 'stopped'} in {time.perf_counter() - self.start:.1f} s",
              flush=True)
        return False


def _applied_pushes(rollout, pushes) -> list[dict]:
    """Each ``--push`` with the phase start at which it was applied (``None``: never, it came too late)."""
    import numpy as np

    from jaxmpc._scenario import TIME_TOL

    times = np.asarray(rollout.log.time)
    running = np.asarray(rollout.log.running)
    out = []
    for t, j in pushes:  # the loop applies a push at the first phase start at or after its time
        later = np.flatnonzero(times >= t - TIME_TOL)
        applied = later.size and running[later[0]]
        out.append({"time": t, "impulse": j, "applied_at": float(times[later[0]]) if applied else None})
    return out


def _check_log_size(gait, duration: float) -> None:
    """Refuse a ``--duration`` whose full log would not fit in memory (estimated before compiling)."""
    phases = duration / (gait.period / gait.n_phases) + 1
    T, K = gait.n_phases * 4, 4
    # per phase: the plan (T+1)·12 + T·24, the measured state and footholds, K division records, timing
    floats = (T + 1) * 12 + T * 24 + 64 + K * 48
    need = phases * floats * 8
    if need > _LOG_LIMIT_BYTES:
        raise ValueError(f"--duration {duration:g}: the run's full log would need about {need / 2**30:.3g} GiB "
                         f"(limit {_LOG_LIMIT_BYTES / 2**30:.0f} GiB); run a shorter one, or in Python "
                         "simulate(..., LoopConfig(log=\"summary\")), which keeps only summaries")


def _parse_push(text: str):
    try:
        t, j = text.split(":")
        impulse = [float(v) for v in j.split(",")]
        if len(impulse) != 3:
            raise ValueError
        return float(t), impulse
    except ValueError:
        raise ValueError(f"--push must look like T:JX,JY,JZ (e.g. 2.0:-23.1,8.25,0), got {text!r}") from None


def _cmd_run(args) -> int:
    import dataclasses
    import json

    from jaxmpc._experiments import json_ready, simulate, summary, time_solves
    from jaxmpc._files import atomic_write
    from jaxmpc._scenario import make_pushes, standing_start
    from jaxmpc._gaits import get_gait
    from jaxmpc._solver_types import METHODS, SolverOptions
    from jaxmpc._plots import animate_rollout, plot_footfalls, plot_states

    gait = get_gait(args.gait)
    flag_number("--speed", args.speed, -5.0, 5.0)
    flag_number("--yaw-rate", args.yaw_rate, -3.0, 3.0)
    check_choice("--method", args.method, METHODS)
    check_choice("--lever-arm", args.lever_arm, LEVER_ARMS)
    check_choice("--angular-rate", args.angular_rate, ANGULAR_RATES)
    check_choice("--seed", args.seed, SEEDS)
    if not math.isfinite(args.duration) or args.duration <= 0:
        raise ValueError(f"--duration must be a finite number > 0, got {args.duration}")
    _check_log_size(gait, args.duration)
    pushes = [_parse_push(p) for p in args.push]
    for t, j in pushes:
        if not (math.isfinite(t) and all(math.isfinite(v) for v in j)):
            raise ValueError(f"--push {t}:{','.join(map(str, j))}: time and impulse must be finite")
        if not 0.0 <= t < args.duration:
            raise ValueError(f"--push at {t} s: must be in [0, --duration {args.duration}) s, or it is never applied")
    from jaxmpc._sweep_draws import load_weights

    try:
        weights = load_weights(args.weights)
    except ValueError as err:
        raise ValueError(f"--weights: {err}") from None
    _run_folder(args.out)  # last: it removes this command's older files from the folder
    scenario = standing_start(gait, args.speed, yaw_rate=args.yaw_rate, weights=weights,
                              pushes=make_pushes([t for t, _ in pushes], [j for _, j in pushes]) if pushes else None)
    scenario = scenario._replace(model=dataclasses.replace(scenario.model, arm_lag=LEVER_ARMS[args.lever_arm]))
    config = LoopConfig(n_phases=gait.n_phases, divisions=4, duration=args.duration,
                        angular_rate=args.angular_rate, log_plans=args.time_solves,  # plans: for the timing pass only
                        seed=args.seed, solver=SolverOptions(method=args.method))
    print(f"jaxmpc run: {gait.name} at {args.speed} m/s, yaw rate {args.yaw_rate} rad/s, {args.duration} s, "
          f"{args.lever_arm} lever arm, ω measured as {args.angular_rate} rates, {args.method} solver, "
          f"seed {args.seed}", flush=True)
    with _stage("compiling and simulating (compiled programs are cached for the next run)", bar=True):
        rollout = simulate(scenario, config, progress=sys.stderr.isatty())
    if args.time_solves:
        with _stage(f"timing each of the {int(rollout.stats.solves)} solves again, alone"):
            rollout = rollout._replace(solve_seconds=time_solves(scenario, rollout, config))
    s = json_ready(summary(rollout))
    s["pushes"] = _applied_pushes(rollout, pushes)
    s["method"] = args.method
    s["seed"] = args.seed
    for p in s["pushes"]:
        if p["applied_at"] is None:
            print(f"jaxmpc run: warning: the push at {p['time']} s came after the last phase start and was not "
                  "applied", file=sys.stderr)
    atomic_write(os.path.join(args.out, "summary.json"),
                 lambda fh: fh.write(json.dumps(s, indent=2, sort_keys=True, allow_nan=False).encode()))
    width = max(len(k) for k in s)
    for key in sorted(s):
        value = s[key]
        if key == "pushes":
            value = "; ".join(f"{p['impulse']} N s at {p['time']} s (applied at {p['applied_at']})"
                              for p in value) or "none"
        elif key == "solve_ms" and value["source"] == "none":
            value = "not timed (--time-solves times each solve again, alone)"
        elif isinstance(value, dict):
            value = ", ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in value.items())
        elif isinstance(value, float):
            value = f"{value:.4g}"
        print(f"  {key:<{width}}  {value}")
    with _stage("plotting"):
        plot_states(rollout, os.path.join(args.out, "states.png"), title=f"{gait.name} at {args.speed} m/s")
        plot_footfalls({gait.name: rollout}, os.path.join(args.out, "footfalls.png"))
    if not args.no_gif:
        with _stage("animating (real time)"):
            animate_rollout(rollout, os.path.join(args.out, "animation.gif"))
    print(f"wrote {args.out}/summary.json, states.png, footfalls.png" + ("" if args.no_gif else ", animation.gif"))
    return 0


def _add_reproduce(sub) -> None:
    p = sub.add_parser("reproduce", help="reproduce the paper's Sec. IV: figures, results.json and a report")
    p.add_argument("--out", default="reproduction", help="folder for figures and results.json")
    p.add_argument("--doc", default=None, help="report path (default OUT/reproduction.md)")
    p.add_argument("--quick", action="store_true", help="short durations (smoke run)")
    p.add_argument("--only", action="append", default=None, metavar="NAME",
                   help="run only this experiment (gaits, cases, push, ramp, turn, seed); repeatable")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def _cmd_reproduce(args) -> int:
    from jaxmpc._reproduce import reproduce

    doc = args.doc or f"{args.out}/reproduction.md"
    reproduce(args.out, quick=args.quick, only=tuple(args.only) if args.only else None, doc=doc,
              progress=not args.no_progress)
    print(f"wrote {doc}, {args.out}/results.json and figures in {args.out}")
    return 0


def _config_and_folder(args, what: str, name: str, load, override: str):
    """``(out, config)`` of a ``CONFIG --out DIR`` or ``--resume DIR`` command, with ``--<override>`` applied."""
    import dataclasses

    if (args.config is None) == (args.resume is None):
        raise ValueError(f"give a {what} CONFIG file with --out DIR, or --resume DIR")
    if args.config is not None and args.out is None:
        raise ValueError("--out is required with a CONFIG file")
    if args.resume is not None and args.out is not None:
        raise ValueError("--resume DIR continues DIR: not with --out")
    out = args.out if args.resume is None else args.resume
    config = load(args.config if args.config is not None else os.path.join(out, name))
    value = getattr(args, override)
    if value is not None:
        if args.resume is not None:
            raise ValueError(f"--{override} cannot change a run being resumed")
        if value < 1:
            raise ValueError(f"--{override} must be a positive integer, got {value}")
        config = dataclasses.replace(config, **{override: value})
    return out, config


def _add_sweep(sub) -> None:
    p = sub.add_parser("sweep", help="Monte-Carlo disturbance sweep of closed-loop rollouts (docs/sweeps.md)",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("config", nargs="?", default=None, help="sweep TOML file (not with --resume)")
    p.add_argument("--out", default=None, help="new or empty output folder")
    p.add_argument("--resume", default=None, metavar="DIR", help="continue the sweep in DIR")
    p.add_argument("--samples", type=int, default=None, help="override the config's number of rollouts")
    p.add_argument("--processes", type=int, default=1, help="local worker processes, one pinned per core")
    p.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                   help="jax.distributed coordinator, for a sweep across hosts (with --num-processes, --process-id)")
    p.add_argument("--num-processes", type=int, default=None, help="processes of a multi-host sweep")
    p.add_argument("--process-id", type=int, default=None, help="this process's id in a multi-host sweep")
    p.add_argument("--distributed", action="store_true",
                   help="jax.distributed.initialize() with JAX's own cluster detection (e.g. SLURM) instead of "
                        "--coordinator/--num-processes/--process-id")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--no-report", action="store_true", help="do not write DIR/report.md at the end")


def _cmd_sweep(args) -> int:
    import time

    from jaxmpc._sweep import launch_local, load_sweep, prepare_folder, run_sweep
    from jaxmpc._sweep_config import load_sweep_config

    out, config = _config_and_folder(args, "sweep", "sweep.toml", load_sweep_config, "samples")
    if args.processes < 1:
        raise ValueError(f"--processes must be a positive integer, got {args.processes}")
    multi = (args.coordinator, args.num_processes, args.process_id)
    if any(v is not None for v in multi) and not all(v is not None for v in multi):
        raise ValueError("--coordinator, --num-processes and --process-id go together")
    start = time.perf_counter()
    where = ""
    if args.distributed:
        if args.coordinator is not None or args.processes != 1:
            raise ValueError("--distributed detects the cluster itself: not with --coordinator or --processes")
        import jax

        jax.distributed.initialize()
        args.coordinator = "auto"
        args.num_processes, args.process_id = jax.process_count(), jax.process_index()
    if args.coordinator is not None:
        if args.processes != 1:
            raise ValueError("--processes launches local workers; with --coordinator run one process per call")
        if not 0 <= args.process_id < args.num_processes:
            raise ValueError(f"--process-id must be in [0, {args.num_processes}), got {args.process_id}")
        if not args.distributed:
            import jax

            jax.distributed.initialize(coordinator_address=args.coordinator, num_processes=args.num_processes,
                                       process_id=args.process_id)
        run_sweep(config, out, resume=args.resume is not None or args.process_id != 0,
                  process_id=args.process_id, num_processes=args.num_processes, progress=not args.no_progress)
        if args.process_id != 0:
            return 0
    elif args.processes > 1:
        prepare_folder(config, out, resume=args.resume is not None)
        code = launch_local(out, args.processes, float32=args.float32, progress=not args.no_progress)
        if code:
            print(f"jaxmpc sweep: a worker exited with status {code}; finished chunks are kept: "
                  f"jaxmpc sweep --resume {out}", file=sys.stderr)
            return 1
    else:
        stats = run_sweep(config, out, resume=args.resume is not None, progress=not args.no_progress)
        where = f" on {stats['devices']} devices" if stats["devices"] > 1 else ""
    wall = time.perf_counter() - start
    results = load_sweep(out)
    n = results["index"].size
    print(f"jaxmpc sweep: {n} of {config.samples} rollouts in {out}; survived {results['survived'].mean():.1%}; "
          f"{wall:.1f} s this run{where}")
    if not args.no_report and n == config.samples:
        from jaxmpc._sweep_report import write_report

        print(f"wrote {write_report(out)}")
    return 0


def _add_tune(sub) -> None:
    p = sub.add_parser("tune", help="tune the MPC's Q and R by gradient descent through the closed loop "
                                    "(docs/tuning.md)", formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("config", nargs="?", default=None, help="tuning TOML file (not with --resume)")
    p.add_argument("--out", default=None, help="new or empty output folder")
    p.add_argument("--resume", default=None, metavar="DIR", help="continue the tuning run in DIR from its checkpoint")
    p.add_argument("--steps", type=int, default=None, help="override the config's number of steps")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def _cmd_tune(args) -> int:
    from jaxmpc._tuning import tune
    from jaxmpc._tuning_config import load_tune_config

    out, config = _config_and_folder(args, "tuning", "tune.toml", load_tune_config, "steps")
    print(f"jaxmpc tune: {config.steps} steps, {config.train.samples} training and {config.validation.samples} "
          f"validation rollouts (the first step compiles) ...", flush=True)
    result = tune(config, out, resume=args.resume is not None, progress=not args.no_progress)
    h = result.history
    print(f"jaxmpc tune: training loss {h['train_loss'][0]:.4g} → {h['train_loss'][-1]:.4g}; validation "
          f"{h['validation_loss'][0]:.4g} → {h['validation_loss'][result.best_step]:.4g} (step {result.best_step}), "
          f"survived {h['validation_survived'][0]:.0%} → {h['validation_survived'][result.best_step]:.0%}; "
          f"{result.wall_s:.1f} s this run")
    print(f"wrote {os.path.join(out, 'weights.toml')} and {os.path.join(out, 'report.md')}")
    if config.tune_period or config.tune_duty:
        print(f"jaxmpc tune: note: the tuned gait timing (period ×{result.period_scale:.4g}, stance ×"
              f"{result.duty_scale:.4g}) is in summary.json; weights.toml holds Q and R only, and jaxmpc run "
              "uses the gait as defined")
    return 0


def compilation_cache_dir() -> str | None:
    """Where the command keeps compiled programs (``None``: ``JAXMPC_CACHE_DIR=off``)."""
    value = os.environ.get("JAXMPC_CACHE_DIR", "")
    if value.lower() in ("off", "0", "none", "false"):
        return None
    if value:
        return value
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "jaxmpc", "jax")


def _use_compilation_cache(jax) -> str | None:
    """Switch on JAX's persistent cache; the folder for whole executables (``None``: no cache)."""
    path = compilation_cache_dir()
    if path is None:
        return None
    try:
        os.makedirs(path, exist_ok=True)
    except OSError:
        return None  # an unwritable cache only costs compile time
    jax.config.update("jax_compilation_cache_dir", path)
    # Every program, small ones included (the dozens of small programs that size the loop,
    # too), so that a warm run compiles nothing.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    # The run's few large programs are also kept whole, so that a second run does not even
    # trace and lower them (jaxmpc._executables).
    return os.path.join(path, "executables")


def _exit_on_interrupt(command: str) -> None:
    """Ctrl-C exits at once with status 130 and one line, even in the middle of a compile.

    Python sees a KeyboardInterrupt only when XLA hands control back (a compile
    can take tens of seconds), so the signal handler itself exits.  Every file
    a command writes (figures included) is written atomically: what is on disk
    stays whole.  Not
    for a ``sweep --processes N`` parent, which stops its workers on the
    KeyboardInterrupt (it only waits on them, so that comes at once).
    """
    import signal

    def stop(signum, frame):
        os.write(2, f"jaxmpc {command}: interrupted\n".encode())
        os._exit(130)

    signal.signal(signal.SIGINT, stop)


def main(argv: list[str] | None = None) -> int:
    """Run the ``jaxmpc`` command line."""
    from jaxmpc._files import package_version

    parser = argparse.ArgumentParser(
        prog="jaxmpc", description="Policy-regularized MPC of quadruped gaits (Bledt, Wensing, Kim) in JAX.",
        epilog="Exit status: 0 done; 1 the work ran but did not succeed (solve: not converged); 2 bad arguments or "
               "files (one line on stderr); 130 interrupted. Compiled programs are cached in $JAXMPC_CACHE_DIR "
               "(default ~/.cache/jaxmpc/jax; JAXMPC_CACHE_DIR=off to disable).")
    parser.add_argument("--version", action="version", version=f"jaxmpc {package_version()}")
    parser.add_argument("--float32", action="store_true", help="compute in float32 (default float64)")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _add_problem(sub)
    _add_solve(sub)
    _add_run(sub)
    _add_reproduce(sub)
    _add_sweep(sub)
    _add_tune(sub)
    for p in sub.choices.values():  # --float32 after the command as well (it only ever switches it on)
        p.add_argument("--float32", action="store_true", default=argparse.SUPPRESS,
                       help="compute in float32 (default float64)")
    args = parser.parse_args(argv)
    if argv is None and not (args.command == "sweep" and getattr(args, "processes", 1) > 1):
        _exit_on_interrupt(args.command)
    import jax

    jax.config.update("jax_enable_x64", not args.float32)
    from jaxmpc._executables import kept_in

    try:
        with kept_in(_use_compilation_cache(jax)):
            return {"problem": _cmd_problem, "solve": _cmd_solve, "run": _cmd_run,
                    "reproduce": _cmd_reproduce, "sweep": _cmd_sweep,
                    "tune": _cmd_tune}[args.command](args)
    except ValueError as err:
        print(f"jaxmpc {args.command}: error: {err}", file=sys.stderr)
        return 2
    except FloatingPointError as err:  # the work ran and failed (e.g. a tuning loss that is not finite)
        print(f"jaxmpc {args.command}: failed: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"jaxmpc {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
