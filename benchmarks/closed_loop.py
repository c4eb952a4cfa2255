"""Closed-loop benchmark: simulated robot-seconds per wall second, batch 1 … 1024.

Run from the repository root::

    python benchmarks/closed_loop.py            # full run, writes its section of benchmarks/RESULTS.md
    python benchmarks/closed_loop.py --quick    # batches up to 16, writes <tmp>/RESULTS_closed_loop_quick.md

What is timed: ``jaxmpc.simulate_batch`` on a Monte-Carlo push sweep — trot,
10 s per rollout, commanded speeds spread over 0.5–1.5 m/s, one push per
rollout of up to 10 N s in a random horizontal direction at a random phase
start in 2–8 s — with ``log="summary"`` (what a sweep keeps), compiled first,
``block_until_ready`` after each call, repeated, median and spread reported.

The solver's share: the same batch is run once more with the solver capped at
0 iterations (one evaluation per solve, everything else unchanged); the
difference, scaled by (iterations + 1) / iterations, is the solver's time.
IPOPT in the same loop (the peer): the batch-1 rollout's problems solved by IPOPT
(CasADi, tol 1e-6, case-D seed), plus the loop's non-solver time, gives an
estimate of IPOPT's robot-s/s on one process; ratios compare the same number of
processes (two processes: IPOPT estimated as twice its one-process rate).

Compile: ``lower(...).compile()`` of the row's program, timed on its own
before the first call (tracing, lowering and XLA's compile).

The single- and two-process rows seed every solve as Table III case D (``SEED``),
as IPOPT's solves are seeded.  Two processes: the largest batch split over two
processes pinned to one core each, for case D, for the library's default seed
(the solution at the same gait phase one gait cycle earlier, ``seed="cycle"``),
for the interior point warm-started from the shifted plan and its multipliers
(``seed="warm_dual"``), and for the SQP
mode's capped variants (``benchmarks/sqp.py``; warm from the shifted plan,
the plan of the last iterate used whatever its status), with the loop's
outcomes beside each.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import pathlib
import sys
import tempfile
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

DURATION = 10.0  # s per rollout
FULL_BATCHES = (1, 4, 16, 64, 256, 1024)
QUICK_BATCHES = (1, 4, 16)
SHARE_MAX_BATCH = 256  # the zero-iteration run for the solver share is skipped above this batch
VMAP_MAX_BATCH = 64  # whole-batch vmap rows, for comparison (slower on the CPU; minutes per call above this)
# robot-s/s: the batched solver's target (10 s pushed trots, batch 1,024); the first closed-loop target was 200
# (1,000 rollouts of 10 s in under a minute).
TARGET = 1000.0
MAX_REPEATS = 5
REPEAT_BUDGET_S = 120.0  # stop repeating a batch size once this much time has been spent on it
# The seed of the single- and two-process rows and of IPOPT in the same loop (like for like: IPOPT has no
# warm start from a previous cycle here), Table III case D.
SEED = "D"
# Solver variants of the two-process run: (label, LoopConfig fields, SolverOptions fields).  Case D first (the
# rows above and IPOPT's); the library's default seed, the solution one gait cycle earlier; the interior point
# warm-started from the shifted plan and its multipliers; then the SQP mode capped at 2 iterations and at 1 (a
# real-time iteration), the fast options of docs/solver.md, whose closed-loop outcomes are reported beside their
# speed.
TWO_PROCESS_VARIANTS = (
    ("interior point, case-D seed", dict(seed=SEED), {}),
    ("interior point, solution one gait cycle earlier (the default)", {}, {}),
    ("interior point, primal-dual warm start", dict(seed="warm_dual"), {}),
    ("SQP, 2 iterations, warm", dict(seed="warm", on_failure="iterate"), dict(method="sqp", max_iterations=2)),
    ("SQP, real-time iteration (1), warm", dict(seed="warm", on_failure="iterate"),
     dict(method="sqp", max_iterations=1)),
)


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def sweep(batch: int, seed: int = 0):
    """The benchmark's batch of trot scenarios (speeds, pushes) as one stacked Scenario."""
    import jaxmpc

    rng = np.random.default_rng(seed)
    scenarios = []
    for _ in range(batch):
        speed = rng.uniform(0.5, 1.5)
        angle = rng.uniform(0, 2 * np.pi)
        impulse = rng.uniform(0, 10.0) * np.array([np.cos(angle), np.sin(angle), 0.0])
        t_push = rng.uniform(2.0, 8.0)
        scenarios.append(jaxmpc.standing_start("trot", speed, pushes=jaxmpc.make_pushes([t_push], [impulse])))
    return jaxmpc.stack_scenarios(scenarios)


def _timed(fn, *args):
    import jax

    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    return time.perf_counter() - t0, out


def measure_batch(batch: int, share: bool, chunk: int | None = 1) -> dict:
    """Time one batch size run ``chunk`` rollouts at a time (``None``: all vmapped); optionally the solver's share."""
    import jax

    import jaxmpc
    from jaxmpc._experiments import closed_loop_batch_jit, prepare, replay_problems

    scenario = sweep(batch)
    config = jaxmpc.LoopConfig(duration=DURATION, log="summary", seed=SEED)
    scenario, config = prepare(scenario, config, batched=True)
    chunk_n = batch if chunk is None else chunk
    t0 = time.perf_counter()
    closed_loop_batch_jit.lower(scenario, config=config, chunk=chunk_n).compile()
    compile_s = time.perf_counter() - t0
    fn = lambda s: closed_loop_batch_jit(s, config=config, chunk=chunk_n)  # noqa: E731
    first_s, out = _timed(fn, scenario)  # one run (and a second compile where the call does not reuse the first)
    times = []
    spent = 0.0
    while len(times) < MAX_REPEATS and (len(times) < 3 or spent < REPEAT_BUDGET_S) and spent < 3 * REPEAT_BUDGET_S:
        t, out = _timed(fn, scenario)
        times.append(t)
        spent += t
        if spent > REPEAT_BUDGET_S and len(times) >= 1 and batch >= 256:
            break
    o = outcomes(out.stats)
    times = np.asarray(times)
    med = float(np.median(times))
    res = {
        "batch": batch, "chunk": chunk, "compile_s": compile_s, "first_call_s": first_s, "repeats": len(times),
        "median_s": med, "min_s": float(times.min()), "max_s": float(times.max()),
        "robot_s_per_s": batch * DURATION / med, "fallen": o["fallen"], "solves": o["solves"],
        "failures": o["failures"], "iterations_mean": o["iterations"] / max(o["solves"], 1),
        "max_iterations": o["max_iterations"],
    }
    if share:
        # The same loop with the solver capped at 0 iterations: each solve then costs one
        # loop body (derivatives, Newton matrix, direction, line search) instead of
        # iterations + 1, and everything else (truth model, problem building, scan) is
        # unchanged (fallen rollouts still run their frozen steps).  So the solver's time is
        # (t_loop − t_zero) · (iterations + 1) / iterations, iterations the loop's mean.
        zero_config = dataclasses.replace(config, solver=dataclasses.replace(config.solver, max_iterations=0))
        fz = lambda s: closed_loop_batch_jit(s, config=zero_config, chunk=chunk_n)  # noqa: E731
        _timed(fz, scenario)  # compile
        t_zero = float(np.median([_timed(fz, scenario)[0] for _ in range(3 if batch < 256 else 1)]))
        it = res["iterations_mean"]
        res["zero_iteration_s"] = t_zero
        res["solver_s"] = max(med - t_zero, 0.0) * (it + 1) / max(it, 1e-9)
        res["solver_share"] = res["solver_s"] / med
        if batch == 1:  # the logged problems, for IPOPT in the same loop
            full_config = dataclasses.replace(config, log="full", log_plans=True)
            rollout = jax.block_until_ready(closed_loop_batch_jit(scenario, config=full_config, chunk=chunk_n))
            replay = jax.jit(jax.vmap(lambda sc, lg: replay_problems(sc, lg, full_config)))
            problems, _ = jax.block_until_ready(replay(scenario, rollout.log))
            n = int(np.shape(rollout.log.time)[1])
            res["_problems"] = [jax.tree_util.tree_map(lambda a, k=k: np.asarray(a[0, k]), problems) for k in range(n)]
            res["_running"] = np.asarray(rollout.log.running)[0]
            res["_plans"] = (np.asarray(rollout.log.plan_X)[0], np.asarray(rollout.log.plan_U)[0])
    return res


def outcomes(stats) -> dict:
    """A batch's loop outcomes (``RolloutStats``) as sums and maxima, so that processes' parts add up
    (:func:`_merged`); ``benchmarks/sqp.py`` reads its rows from it too."""
    s = {k: np.asarray(v) for k, v in stats._asdict().items()}
    return {"rollouts": int(s["fallen"].size), "fallen": int(s["fallen"].sum()), "solves": int(s["solves"].sum()),
            "failures": int(s["failures"].sum()), "iterations": float(s["iterations"].sum()),
            "max_iterations": int(s["max_iterations"].max()), "speed_error": float(s["speed_error"].sum()),
            "velocity_error": float(s["velocity_error"].sum()), "samples": int(s["samples"].sum()),
            "tracking": float(s["tracking_cost"].sum()), "roll": float(s["max_abs_roll"].max()),
            "pitch": float(s["max_abs_pitch"].max()), "reach": int(s["reach_events"].sum())}


def _merged(parts: list[dict]) -> dict:
    """:func:`outcomes` of several processes as one batch's."""
    most = ("max_iterations", "roll", "pitch", "compile_s")
    return {k: (max if k in most else sum)(p[k] for p in parts) for k in parts[0]}


def _two_process_worker(core, batch, members, repeats, variant, conn):
    """One pinned process of the two-process run: its share of the sweep, compiled, timed on "go"."""
    os.environ["OPENBLAS_NUM_THREADS"] = "1"
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {core})
    import jax

    jax.config.update("jax_enable_x64", True)
    import jaxmpc
    from jaxmpc._experiments import closed_loop_batch_jit, prepare

    _, loop_kw, solver_kw = TWO_PROCESS_VARIANTS[variant]
    full = sweep(batch)
    scenario = jax.tree_util.tree_map(lambda a: np.asarray(a)[np.asarray(members)], full)
    config = jaxmpc.LoopConfig(duration=DURATION, log="summary", solver=jaxmpc.SolverOptions(**solver_kw),
                               **loop_kw)
    scenario, config = prepare(scenario, config, batched=True)
    t0 = time.perf_counter()
    closed_loop_batch_jit.lower(scenario, config=config, chunk=1).compile()
    compile_s = time.perf_counter() - t0
    out = jax.block_until_ready(closed_loop_batch_jit(scenario, config=config, chunk=1))
    conn.send("ready")
    assert conn.recv() == "go"
    for _ in range(repeats):
        out = jax.block_until_ready(closed_loop_batch_jit(scenario, config=config, chunk=1))
    conn.send({**outcomes(out.stats), "compile_s": compile_s})


def measure_two_processes(batch: int, repeats: int = 2, processes: int = 2, variant: int = 0) -> dict:
    """The sweep of ``batch`` rollouts split over ``processes`` processes pinned to one core each, solved by
    ``TWO_PROCESS_VARIANTS[variant]``."""
    from benchmarks.solve import run_pinned, usable_cores

    cores = usable_cores(processes)
    args = [(cores[i], batch, list(range(i, batch, len(cores))), repeats, variant) for i in range(len(cores))]
    wall, parts = run_pinned(_two_process_worker, args, 3600, "closed-loop")
    per = wall / repeats
    return {"batch": batch, "processes": len(cores), "repeats": repeats, "median_s": per,
            "robot_s_per_s": batch * DURATION / per, "label": TWO_PROCESS_VARIANTS[variant][0], **_merged(parts)}


def ipopt_in_loop(problems, running, loop_s: float, solver_s: float, plans=None) -> dict:
    """IPOPT's robot-s/s if it replaced jaxmpc's solver in the batch-1 loop (same problems): an estimate,
    jaxmpc's loop time less its solver time plus IPOPT's summed solve times.

    Both solvers' solutions of these problems (jaxmpc's: the loop's logged plans) are scored by the same
    external KKT check (``benchmarks/kkt.py``).
    """
    from benchmarks import kkt
    from benchmarks.peers import solve_ipopt

    times, its, ok, ok_own, ok_jx = [], [], 0, 0, 0
    for k, (p, run) in enumerate(zip(problems, running)):
        if not run:
            continue
        r = solve_ipopt(p)
        times.append(r.time_s)
        its.append(r.iterations)
        ok_own += bool(r.success)
        ok += kkt.check(p, r.X, r.U).converged
        if plans is not None:
            ok_jx += kkt.check(p, plans[0][k], plans[1][k]).converged
    ipopt_s = float(np.sum(times))
    loop = loop_s - solver_s + ipopt_s
    return {"solves": len(times), "converged": ok, "converged_own_flag": ok_own,
            "jaxmpc_converged": ok_jx if plans is not None else None, "ipopt_s": ipopt_s,
            "iterations_mean": float(np.mean(its)), "median_ms": 1e3 * float(np.median(times)), "loop_s": loop,
            "robot_s_per_s": DURATION / loop}


def report(results: list[dict], ipopt: dict | None, info: dict, quick: bool, started: str, total_s: float,
           variants: list[dict] | None = None) -> str:
    from benchmarks._machine import machine_table

    lines = [
        "# jaxmpc closed-loop benchmark", "",
        f"Written by `benchmarks/closed_loop.py{' --quick' if quick else ''}` on {started} (total {total_s:.0f} s), "
        f"commit `{info.get('git_commit')}`. Do not edit by hand. Every ratio here is computed and printed by the "
        "script.", "",
        f"Trot, {DURATION:g} s per rollout (40 solves), N = 2, K = 4, 1 ms RK4 truth steps, float64, seed "
        f"{SEED} for every solve (but in the rows of the solver variants that name another), speeds 0.5–1.5 m/s, "
        "one push of up to 10 N s per rollout (a Monte-Carlo push sweep), "
        "`log=\"summary\"`. Wall time of the compiled `simulate_batch` call (compile excluded, reported "
        "separately as the first call, which compiles and runs once), `block_until_ready`, repeated; spread is "
        "min–max over the repeats.", "",
        "## Machine and versions", "",
        "**QUICK RUN — small batches only; not the project's reported figures.**\n" if quick else "",
        machine_table(info).rstrip(), "",
        "## Robot-seconds per wall second", "",
        f"Target: ≥ {TARGET:,.0f} robot-s/s at batch 1,024 (1,024 rollouts of 10 s in about 10 s); the first "
        "closed-loop target was 200 (1,000 rollouts in under a minute).", "",
        "The truth model and problem building are vmapped over the batch; each phase's solves run one after "
        "another (`lax.map`, chunk 1: the default of `simulate_batch` on the CPU, each solve stopping at its own "
        "iteration count) or all vmapped (chunk = batch: every solve runs as long as the slowest).", "",
        "| batch | rollouts in lock step | robot-s/s | wall s median (min–max) | repeats | compile s (lower + "
        "compile, timed) | first call s | solver share | fallen | failed solves | iterations mean (max) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in results:
        share = f"{100 * r['solver_share']:.0f} %" if "solver_share" in r else "not measured"
        mode = "1 (lax.map)" if r.get("chunk") == 1 else ("all (vmap)" if r.get("chunk") is None else str(r["chunk"]))
        lines.append(f"| {r['batch']} | {mode} | {r['robot_s_per_s']:.1f} | {r['median_s']:.3f} ({r['min_s']:.3f}–"
                     f"{r['max_s']:.3f}) | {r['repeats']} | {r['compile_s']:.1f} | "
                     f"{r['first_call_s']:.1f} | {share} | {r['fallen']} | "
                     f"{r['failures']} | {r['iterations_mean']:.2f} ({r['max_iterations']}) |")
    variants = variants or []
    two = variants[0] if variants else None
    if two is not None:
        lines.append(f"| {two['batch']} | {two['processes']} processes pinned to one core each, lax.map in each | "
                     f"{two['robot_s_per_s']:.1f} | {two['median_s']:.3f} (mean) | {two['repeats']} | | | | "
                     f"{two['fallen']} | | |")
    best = max(results + ([two] if two else []), key=lambda r: r["robot_s_per_s"])
    one = next(r for r in results if r["batch"] == 1)
    where = f"batch {best['batch']}" + (f" on {best['processes']} processes" if "processes" in best else "")
    slowest = max(results, key=lambda r: r["compile_s"])
    lines += ["", f"Best of these rows (seed {SEED}): {best['robot_s_per_s']:.1f} robot-s/s at {where} "
              f"({best['robot_s_per_s'] / TARGET:.2f}× the target). Solver share: the same batch run once more with the "
              "solver capped at 0 iterations (one evaluation per solve; the RK4 truth model, problem building and the "
              "scan unchanged); the difference in wall time, scaled by (iterations + 1) / iterations, over the loop's "
              f"wall time. Not measured above batch {SHARE_MAX_BATCH}. Longest compile: "
              f"{slowest['compile_s']:.1f} s (batch {slowest['batch']}, "
              f"{'lax.map' if slowest.get('chunk') == 1 else 'vmap'}).", ""]
    if len(variants) > 1:
        lines += _variant_table(variants)
    if ipopt is not None:
        jx_conv = ipopt.get("jaxmpc_converged")
        lines += ["## Peer in the same loop: IPOPT", "",
                  "The batch-1 rollout's problems solved by IPOPT through CasADi (exact Hessian, tol 1e-6, case-D "
                  "seed, one process) in place of jaxmpc's solver. IPOPT's loop is not run: its loop time is an "
                  "**estimate**, jaxmpc's batch-1 loop time less jaxmpc's solver time (the solver share above) "
                  "plus IPOPT's summed solve times. Converged: the external KKT check (`benchmarks/kkt.py`), the "
                  "same function for both solvers' solutions of these problems (jaxmpc's: the loop's logged "
                  "plans). Each ratio compares the same number of processes.", "",
                  "| solver | processes | solves | converged (KKT check) | iterations mean | solve ms median | "
                  "loop s | robot-s/s | jaxmpc ÷ IPOPT, same processes |",
                  "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
                  f"| jaxmpc, batch 1 (measured) | 1 | {one['solves']} | "
                  f"{jx_conv if jx_conv is not None else '–'}/{ipopt['solves']} | "
                  f"{one['iterations_mean']:.2f} | — | {one['median_s']:.3f} | {one['robot_s_per_s']:.1f} | "
                  f"{one['robot_s_per_s'] / ipopt['robot_s_per_s']:.2f} |",
                  f"| IPOPT, batch 1 (**estimate**: loop time from per-solve times) | 1 | {ipopt['solves']} | "
                  f"{ipopt['converged']}/{ipopt['solves']} (IPOPT's own flag: {ipopt['converged_own_flag']}) | "
                  f"{ipopt['iterations_mean']:.2f} | {ipopt['median_ms']:.2f} | {ipopt['loop_s']:.3f} | "
                  f"{ipopt['robot_s_per_s']:.1f} | 1 |"]
        if two is not None:
            lines += [f"| jaxmpc, batch {two['batch']} on {two['processes']} pinned processes (measured) | "
                      f"{two['processes']} | | | | | | {two['robot_s_per_s']:.1f} | "
                      f"{two['robot_s_per_s'] / (two['processes'] * ipopt['robot_s_per_s']):.2f} |",
                      f"| IPOPT on {two['processes']} processes (**estimate**: {two['processes']} × its one-process "
                      f"rate, i.e. perfect scaling) | {two['processes']} | | | | | | "
                      f"{two['processes'] * ipopt['robot_s_per_s']:.1f} | 1 |"]
        lines.append("")
    return "\n".join(lines) + "\n"


def _differences(v: dict, base: dict) -> str:
    """How a variant's loop outcomes differ from ``base``'s, at the table's printed digits."""
    def printed(r):
        samples, rollouts = max(r["samples"], 1), max(r["rollouts"], 1)
        return {"falls": str(r["fallen"]), "unconverged solves": str(r["failures"]),
                "speed error": f"{r['speed_error'] / samples:.4f}",
                "velocity error": f"{r['velocity_error'] / samples:.4f}",
                "tracking cost": f"{r['tracking'] / rollouts:.4f}", "max roll": f"{r['roll']:.3f}",
                "max pitch": f"{r['pitch']:.3f}", "reach events": str(r["reach"])}
    a, b = printed(v), printed(base)
    same = [k for k in a if a[k] == b[k]]
    other = [f"{k} {a[k]} against {b[k]}" for k in a if a[k] != b[k]]
    return "the same " + ", ".join(same) + (("; " + "; ".join(other)) if other else "")


def _variant_table(variants: list[dict]) -> list[str]:
    """The two-process runs of each solver variant, with the loop's outcomes."""
    base = variants[0]
    lines = ["## Two processes: solver variants", "",
             f"Batch {base['batch']} on {base['processes']} processes pinned to one core each, `lax.map` in each, "
             "each variant compiled in its workers before the timed passes (mean of "
             f"{base['repeats']}). *Compile s*: `lower(...).compile()` of the variant's loop, timed in each worker, "
             "the longer of the two. *Unconverged*: solves whose status is not SUCCESS; for the capped SQP rows that "
             "is by design (`on_failure=\"iterate\"`: the last iterate's plan is used). Errors are means over the "
             "settled samples, tracking cost the mean per rollout, roll and pitch the largest over the batch.", "",
             "| solver | robot-s/s | wall s (mean) | ÷ case D | compile s | fallen | unconverged / solves | iterations "
             "mean (max) | speed error m/s | velocity error m/s | tracking cost | max roll rad | max pitch rad "
             "| reach events |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for v in variants:
        samples = max(v["samples"], 1)
        lines.append(f"| {v['label']} | {v['robot_s_per_s']:.1f} | {v['median_s']:.3f} | "
                     f"{v['robot_s_per_s'] / base['robot_s_per_s']:.2f} | {v.get('compile_s', float('nan')):.1f} | "
                     f"{v['fallen']} | "
                     f"{v['failures']} / {v['solves']} | {v['iterations'] / max(v['solves'], 1):.2f} "
                     f"({v['max_iterations']}) | {v['speed_error'] / samples:.4f} | "
                     f"{v['velocity_error'] / samples:.4f} | {v['tracking'] / max(v['rollouts'], 1):.4f} | "
                     f"{v['roll']:.3f} | {v['pitch']:.3f} | {v['reach']} |")
    default = next(v for v in variants if v["label"].endswith("(the default)"))
    lines += ["", f"The library's default seed: **{default['robot_s_per_s']:.1f} robot-s/s, "
              f"{default['robot_s_per_s'] / TARGET:.2f}× the target** of {TARGET:,.0f} (compile "
              f"{default.get('compile_s', float('nan')):.1f} s); against case D "
              f"{_differences(default, base)}."]
    return lines + [""]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help=f"batches {QUICK_BATCHES}")
    ap.add_argument("--batches", default=None, help="comma-separated batch sizes (overrides the default list)")
    ap.add_argument("--no-ipopt", action="store_true", help="skip the IPOPT-in-the-loop peer")
    ap.add_argument("--no-two-processes", action="store_true", help="skip the two-process row")
    ap.add_argument("--out", default=None, help="results file (default: the closed-loop section of "
                                                "benchmarks/RESULTS.md; with --quick <tmp>/RESULTS_closed_loop_quick.md)")
    args = ap.parse_args(argv)
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    import jax

    jax.config.update("jax_enable_x64", True)
    from benchmarks import _machine

    batches = QUICK_BATCHES if args.quick else FULL_BATCHES
    if args.batches:
        batches = tuple(int(b) for b in args.batches.split(","))
    info = _machine.machine_info()
    started = time.strftime("%Y-%m-%d %H:%M:%S %Z")
    t_all = time.perf_counter()
    results, ipopt = [], None
    for k, b in enumerate(batches):
        el = time.perf_counter() - t_all
        log(f"== [{k + 1}/{len(batches)}] batch {b} (elapsed {el:.0f} s"
            + (f", ETA ≥ {el / k * (len(batches) - k):.0f} s)" if k else ")"))
        r = measure_batch(b, share=b <= SHARE_MAX_BATCH, chunk=1)
        log(f"   {r['robot_s_per_s']:.1f} robot-s/s, median {r['median_s']:.3f} s over {r['repeats']}"
            + (f", solver share {100 * r['solver_share']:.0f} %" if "solver_share" in r else ""))
        if b == 1 and not args.no_ipopt and "_problems" in r:
            try:
                ipopt = ipopt_in_loop(r["_problems"], r["_running"], r["median_s"], r["solver_s"], r.get("_plans"))
                log(f"   IPOPT in the loop: {ipopt['robot_s_per_s']:.2f} robot-s/s")
            except ImportError as err:  # casadi is in the bench extra
                log(f"   IPOPT skipped: {err}")
        r.pop("_problems", None)
        r.pop("_running", None)
        r.pop("_plans", None)
        results.append(r)
    for b in [b for b in batches if 1 < b <= VMAP_MAX_BATCH]:  # the whole batch vmapped, for comparison
        log(f"== batch {b}, all rollouts vmapped")
        r = measure_batch(b, share=False, chunk=None)
        log(f"   {r['robot_s_per_s']:.1f} robot-s/s, median {r['median_s']:.3f} s over {r['repeats']}")
        results.append(r)
    variants = []
    if not args.no_two_processes:
        b2 = max(batches)
        for k, (label, _, _) in enumerate(TWO_PROCESS_VARIANTS):
            log(f"== batch {b2} on two pinned processes [{k + 1}/{len(TWO_PROCESS_VARIANTS)}]: {label}")
            try:
                variants.append(measure_two_processes(b2, variant=k))
                log(f"   {variants[-1]['robot_s_per_s']:.1f} robot-s/s")
            except Exception as err:  # noqa: BLE001  (reported, the rest of the run stands)
                log(f"   two-process run failed: {err!r}")
                if k == 0:
                    break
    text = report(results, ipopt, info, args.quick, started, time.perf_counter() - t_all, variants)
    if args.out:
        out = pathlib.Path(args.out)
        out.write_text(text, encoding="utf-8")
    elif args.quick:
        out = pathlib.Path(tempfile.gettempdir()) / "RESULTS_closed_loop_quick.md"
        out.write_text(text, encoding="utf-8")
    else:
        out = ROOT / "benchmarks" / "RESULTS.md"
        _machine.write_section(out, "closed_loop", text)
    log(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
