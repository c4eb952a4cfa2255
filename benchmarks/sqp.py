"""The SQP mode against the interior point: in the closed loop, and on cold single solves.

    python benchmarks/sqp.py              # batch 64, writes the ``sqp`` section of benchmarks/RESULTS.md
    python benchmarks/sqp.py --batch 16   # smaller, same section

Closed loop: ``benchmarks/closed_loop.py``'s Monte-Carlo push sweep (trot, 10 s
per rollout, speeds 0.5–1.5 m/s, one push of up to 10 N s), ``log="summary"``,
each phase's solves one after another (``lax.map``, the CPU default), this
process pinned to one core.  Each variant is compiled first (the first call,
reported), then the variants are timed in turns (round-robin, so that a change
of the machine's speed hits each alike), ``block_until_ready``, median and
min–max over the rounds.  Outcomes are the loop's own statistics.

Cold solves: 64 perturbed trot problems from the case-D seed, both methods
with the same tolerances, ``solve_problem`` (one after another), timed in turns
the same way; objectives compared member by member.
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
import sys
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

DURATION = 10.0
ROUNDS = 3
COLD = 64

# (label, LoopConfig fields, SolverOptions fields)
VARIANTS = (
    ("interior point, case-D seed", dict(seed="D"), dict()),
    ("interior point, solution one gait cycle earlier (the default)", dict(), dict()),
    ("interior point, warm (shifted plan)", dict(seed="warm"), dict()),
    ("interior point, warm with multipliers (seed warm_dual)", dict(seed="warm_dual"), dict()),
    ("SQP to convergence, warm", dict(seed="warm"), dict(method="sqp")),
    ("SQP, 2 iterations, warm", dict(seed="warm", on_failure="iterate"), dict(method="sqp", max_iterations=2)),
    ("SQP, real-time iteration (1), warm", dict(seed="warm", on_failure="iterate"),
     dict(method="sqp", max_iterations=1)),
    ("SQP, 2 iterations, from one gait cycle earlier", dict(on_failure="iterate"),
     dict(method="sqp", max_iterations=2)),
    ("SQP, real-time iteration (1), from one gait cycle earlier", dict(on_failure="iterate"),
     dict(method="sqp", max_iterations=1)),
)


def log(msg: str) -> None:
    print(f"[sqp] {msg}", file=sys.stderr, flush=True)


def _timed(fn, *args):
    import jax

    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    return time.perf_counter() - t0, out


def closed_loop_rows(batch: int):
    import jax

    import jaxmpc
    from benchmarks.closed_loop import outcomes, sweep
    from jaxmpc._experiments import closed_loop_batch_jit, prepare

    base = sweep(batch)
    runs = []
    for label, loop_kw, solver_kw in VARIANTS:
        config = jaxmpc.LoopConfig(duration=DURATION, log="summary", solver=jaxmpc.SolverOptions(**solver_kw),
                                   **loop_kw)
        scenario, config = prepare(base, config, batched=True)
        fn = jax.jit(lambda s, c=config: closed_loop_batch_jit(s, config=c, chunk=1))
        log(f"closed loop, batch {batch}: {label}: compiling and a first run")
        first, out = _timed(fn, scenario)
        runs.append(dict(label=label, fn=fn, scenario=scenario, first=first, out=out, times=[]))
    for r in range(ROUNDS):
        for run in runs:
            t, run["out"] = _timed(run["fn"], run["scenario"])
            run["times"].append(t)
        log(f"closed loop: round {r + 1}/{ROUNDS} done")
    rows = []
    for run in runs:
        o = outcomes(run["out"].stats)
        times = np.asarray(run["times"])
        samples = max(o["samples"], 1)
        rows.append(dict(
            label=run["label"], first=run["first"], median=float(np.median(times)), lo=float(times.min()),
            hi=float(times.max()), robot=batch * DURATION / float(np.median(times)), fallen=o["fallen"],
            solves=o["solves"], unconverged=o["failures"], iterations=o["iterations"] / max(o["solves"], 1),
            max_iterations=o["max_iterations"], speed=o["speed_error"] / samples,
            velocity=o["velocity_error"] / samples, tracking=o["tracking"] / max(o["rollouts"], 1), roll=o["roll"],
            pitch=o["pitch"], reach=o["reach"]))
    return rows


def cold_rows():
    import jax

    import jaxmpc

    rng = np.random.default_rng(11)
    problems = [jaxmpc.scenario_problem("trot", rng.uniform(0, 2.0), rng.uniform(-1, 1),
                                        phase_index=int(rng.integers(2)), seed=700 + k) for k in range(COLD)]
    batch = jax.tree_util.tree_map(lambda *a: None if a[0] is None else np.stack(a), *problems,
                                   is_leaf=lambda x: x is None)
    slots, holds = jaxmpc.required_sizes(batch)
    base = jaxmpc.SolverOptions(max_slots=slots, max_footholds=holds)
    runs = []
    for label, opts in (("interior point", base), ("SQP", dataclasses.replace(base, method="sqp"))):
        log(f"cold solves: {label}: compiling and a first run")
        first, out = _timed(lambda b, o=opts: jaxmpc.solve_problem(b, o, chunk=1), batch)
        runs.append(dict(label=label, opts=opts, first=first, out=out, times=[]))
    for _ in range(ROUNDS):
        for run in runs:
            t, run["out"] = _timed(lambda b, o=run["opts"]: jaxmpc.solve_problem(b, o, chunk=1), batch)
            run["times"].append(t)
    ref = np.asarray(runs[0]["out"].objective)
    rows = []
    for run in runs:
        out = run["out"]
        times = np.asarray(run["times"])
        ok = np.asarray(out.status) == 0
        rows.append(dict(label=run["label"], first=run["first"], rate=COLD / float(np.median(times)),
                         lo=COLD / float(times.max()), hi=COLD / float(times.min()),
                         iterations=float(np.mean(np.asarray(out.iterations))),
                         max_iterations=int(np.max(np.asarray(out.iterations))), converged=int(ok.sum()),
                         objective_gap=float(np.max(np.abs(np.asarray(out.objective) - ref) / np.abs(ref)))))
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=64, help="rollouts in the closed-loop sweep (default 64)")
    args = parser.parse_args(argv)
    if args.batch < 1:
        parser.error("--batch must be a positive integer")

    import jax

    jax.config.update("jax_enable_x64", True)
    from benchmarks import _machine

    _machine.pin_to_one_core()
    started = time.strftime("%Y-%m-%d %H:%M %Z")
    info = _machine.machine_info()  # at the start: the commit is the code that runs, whatever is edited meanwhile
    t_start = time.perf_counter()
    loop = closed_loop_rows(args.batch)
    cold = cold_rows()
    base = loop[0]
    lines = [
        "# SQP against the interior point", "",
        f"Written by `{info['script']}` on {started} (total {time.perf_counter() - t_start:.0f} s), commit "
        f"`{info['git_commit']}` (git describe --always --dirty). Do not edit by hand. Every ratio here is computed "
        "by the script.", "", _machine.machine_table(info), "",
        "## Closed loop", "",
        f"`benchmarks/closed_loop.py`'s push sweep: trot, {DURATION:.0f} s per rollout, batch {args.batch}, one push of "
        "up to 10 N s per rollout, `log=\"summary\"`, float64, each phase's solves one after another (`lax.map`), "
        f"this process pinned to one core. Wall time of the compiled loop, the variants timed in turns, median and "
        f"min–max of {ROUNDS} rounds; first call = compile and one run. *Unconverged*: solves whose status is not "
        "SUCCESS (for the capped SQP rows that is by design: with `on_failure=\"iterate\"` their plans run; for the "
        "others the reference policy would). Errors are means over the settled samples; roll and pitch the largest "
        "over the batch.", "",
        "| solver | robot-s/s | wall s median (min–max) | ÷ case D | first call s | fallen | unconverged / solves "
        "| iterations mean (max) | speed error m/s | velocity error m/s | tracking cost | max roll rad "
        "| max pitch rad | reach events |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in loop:
        lines.append(
            f"| {r['label']} | {r['robot']:.1f} | {r['median']:.2f} ({r['lo']:.2f}–{r['hi']:.2f}) | "
            f"{base['median'] / r['median']:.2f} | {r['first']:.0f} | {r['fallen']} | {r['unconverged']} / "
            f"{r['solves']} | {r['iterations']:.2f} ({r['max_iterations']}) | {r['speed']:.4f} | {r['velocity']:.4f} "
            f"| {r['tracking']:.4f} | {r['roll']:.3f} | {r['pitch']:.3f} | {r['reach']} |")
    lines += [
        "", "## Cold solves", "",
        f"{COLD} perturbed trot problems (`scenario_problem`, speeds 0–2 m/s, yaw rates ±1 rad/s, either phase), "
        "case-D seed, tolerances 1e-6, `solve_problem(..., chunk=1)` (one after another), the two timed in turns, "
        f"median and min–max of {ROUNDS} rounds. Objective gap: largest relative difference from the interior "
        "point's objective, member by member.", "",
        "| solver | solves/s (median) | min–max | first call s | iterations mean (max) | converged | objective gap |",
        "| --- | --- | --- | --- | --- | --- | --- |"]
    for r in cold:
        lines.append(f"| {r['label']} | {r['rate']:.0f} | {r['lo']:.0f}–{r['hi']:.0f} | {r['first']:.0f} "
                     "| "
                     f"{r['iterations']:.2f} ({r['max_iterations']}) | {r['converged']}/{COLD} | "
                     f"{r['objective_gap']:.1e} |")
    lines.append("")
    lines.append(f"SQP ÷ interior point, cold solves: {cold[1]['rate'] / cold[0]['rate']:.2f}.")
    _machine.write_section(ROOT / "benchmarks" / "RESULTS.md", "sqp", "\n".join(lines))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
