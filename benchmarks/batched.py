"""Batched solves on the CPU: one member at a time, queued lock step, whole batch in lock step.

    python benchmarks/batched.py                 # trot, bound, rotary gallop; batches 16, 64, 256, 1024
    python benchmarks/batched.py --gaits bound --batches 64,256

Three ways of running ``solve_problem`` over one batch of perturbed problems
(cold case-D starts, float64, tolerances 1e-6):

* ``chunk=1``: ``lax.map``, one member after another (each stops at its own
  iteration count; the CPU default of ``chunk="auto"``);
* ``chunk="queue"``: ``QUEUE_SLOTS`` members in lock step with the branch-free iteration,
  each slot refilled from the batch when its member stops
  (``jaxmpc.solve_batch``);
* ``chunk=None``: the whole batch vmapped (every member runs as long as the
  slowest; only at the smaller batches).

Then the cost of one iteration per member: the iteration (``step``) of one
problem at a time against 64 in lock step, branched (``lax.cond``, which vmap
turns into both branches and a selection) and branch-free, and branch-free at
the queue's width (64 problems, ``QUEUE_SLOTS`` at a time).

The modes of one gait run in one process on the same problems: each is
traced, lowered and compiled (``lower(...).compile()``, timed) with JAX's
in-memory caches cleared (a real compile, nothing reused from another
mode) and called once, and the timed calls go in rounds, every mode once
per round, so that the ratio of two modes is taken round by round under
one load (this machine's speed drifts within minutes).  Each step-cost
row (the first gait's) runs in its own process.  Converged: solver status
``SUCCESS``.  Writes the ``batched`` section of ``benchmarks/RESULTS.md``
and of ``docs/solver.md``; progress goes to stderr.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import subprocess
import sys
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from jaxmpc._batching import QUEUE_SLOTS  # noqa: E402

MODES = {"map": 1, "queue": "queue", "vmap": None}
LABELS = {"map": "`lax.map`, one at a time (`chunk=1`)",
          "queue": f"queued lock step, {QUEUE_SLOTS} slots (`chunk=\"queue\"`)",
          "vmap": "whole batch in lock step (`chunk=None`)"}
VMAP_MAX_BATCH = 256  # the whole-batch mode pays the slowest member's iterations for every member
REPEATS = 7
STEP_BATCH, STEP_REPEATS = 64, 5


def _problems(gait: str, n: int, seed0: int):
    from benchmarks.solve import make_problems, sized_options, stack

    problems, _ = make_problems(gait, n, 2, 4, seed0=seed0, label=f"build {n}")
    return stack(problems), sized_options(problems)


def worker_throughput(gait: str, batches: list[int]) -> list[dict]:
    """Every mode on the same problems in this one process, timed in turns.

    Each mode is traced, lowered and compiled (``lower(...).compile()``, timed) with JAX's in-memory
    caches cleared first (nothing of another mode's is reused) and called once; then ``REPEATS`` rounds, each calling
    every mode once, the order rotated by one per round.  Timing in turns gives each round's ratio
    of two modes under the same load: this machine's speed drifts by tens of percent within minutes,
    which separate runs, one mode after another, would read as a difference between the modes.
    """
    import jax

    jax.config.update("jax_enable_x64", True)
    import jaxmpc

    rows = []
    for n in batches:
        P, options = _problems(gait, n, 5000)
        modes = [m for m in MODES if m != "vmap" or n <= VMAP_MAX_BATCH]
        calls, compile_s, outs = {}, {}, {}
        for mode in modes:
            # Compiled ahead of time: the executable outlives the cache clearing before the next mode's.
            jax.clear_caches()
            t0 = time.perf_counter()
            calls[mode] = jax.jit(lambda p, c=MODES[mode]: jaxmpc.solve_problem(p, options, chunk=c)).lower(P).compile()
            compile_s[mode] = time.perf_counter() - t0
            outs[mode] = jax.block_until_ready(calls[mode](P))
        times = {m: [] for m in modes}
        for r in range(REPEATS):
            for mode in modes[r % len(modes):] + modes[:r % len(modes)]:
                t0 = time.perf_counter()
                jax.block_until_ready(calls[mode](P))
                times[mode].append(time.perf_counter() - t0)
        for mode in modes:
            out, med = outs[mode], float(np.median(times[mode]))
            it, status = np.asarray(out.iterations), np.asarray(out.status)
            paired = [a / b for a, b in zip(times["map"], times[mode])]  # > 1: this mode is faster than lax.map
            rows.append({"gait": gait, "mode": mode, "batch": n, "compile_s": compile_s[mode],
                         "median_s": med, "rates": [n / t for t in times[mode]], "paired": paired,
                         "mean_iterations": float(it.mean()), "max_iterations": int(it.max()),
                         "converged": int(np.sum(status == 0)), "objective": np.asarray(out.objective).tolist()})
            print(f"  {gait} {mode} batch {n}: {n / med:.0f} solves/s, {np.median(paired):.2f} × lax.map's",
                  file=sys.stderr, flush=True)
    return rows


def step_inputs(gait: str, n: int, seed0: int):
    """``((state, problems, layouts, proximal weights), options)``: ``n`` perturbed problems (leading batch
    axis) at their case-D starting iterate, as ``_interior_point.step`` takes them."""
    import jax

    import jaxmpc
    from jaxmpc import _interior_point, _layout

    P, options = _problems(gait, n, seed0)

    def setup(p):
        lay = _layout.layout(p, options.max_slots, options.max_footholds)
        z0 = _layout.encode(jaxmpc.Guess(p.xd.at[0].set(p.x0), p.uref), p, lay)
        return lay, _interior_point.initial_state(z0, p, lay), _interior_point.proximal_weights(p, lay)

    lay, st, prox = jax.jit(jax.vmap(setup))(P)
    return (st, P, lay, prox), options


def iteration_body(options, branch_free: bool):
    """One iteration as ``(state, problem, layout, proximal weights) → state``.

    The branch-free iteration as the solver runs it: the loop body (``iteration``), whose batching rule
    runs ``step(..., branch_free=True)`` with the lock step's member axis (so it is branch-free only
    under vmap); the branched one as ``step``.
    """
    from jaxmpc import _interior_point

    if branch_free:
        return _interior_point.iteration(options, options.max_iterations)

    def branched(s, p, ll, xx):
        return _interior_point.step(s, p, ll, options, options.max_iterations, xx)

    return branched


def repeated_steps(options, branch_free: bool, repeats: int):
    """One member's iteration ``repeats`` times in a row (iteration count and ``done`` reset, so every one
    runs in full): a function of ``(state, problem, layout, proximal weights)`` returning ``z``."""
    import jax.numpy as jnp
    from jax import lax

    body_step = iteration_body(options, branch_free)

    def one(args):
        state, p, ll, xx = args

        def body(s, _):
            s = body_step(s, p, ll, xx)
            return s._replace(k=jnp.zeros((), jnp.int32), done=jnp.asarray(False)), None

        return lax.scan(body, state, None, length=repeats)[0].z

    return one


def worker_step(gait: str, mode: str, width: int) -> dict:
    """µs per member and iteration of ``step`` (each member's step repeated STEP_REPEATS times), ``width``
    members at a time in lock step (``lax.map`` over the groups)."""
    import jax
    from jax import lax

    jax.config.update("jax_enable_x64", True)
    from benchmarks import _machine

    _machine.pin_to_one_core()
    (st, P, lay, prox), options = step_inputs(gait, STEP_BATCH, 1000)
    branch_free = mode == "lock step, branch-free"
    one = repeated_steps(options, branch_free, STEP_REPEATS)

    def grouped(*a):
        groups = jax.tree_util.tree_map(lambda x: x.reshape((STEP_BATCH // width, width) + x.shape[1:]), a)
        return lax.map(lambda g: jax.vmap(one)(g), groups)

    f = jax.jit((lambda *a: lax.map(one, a)) if mode == "one at a time" else grouped)
    t0 = time.perf_counter()
    f = f.lower(st, P, lay, prox).compile()
    compile_s = time.perf_counter() - t0

    # XLA's operation count of one bare iteration (no loop around it: a loop body is counted
    # once whatever its trip count), one member or the batch in lock step, per member.
    bare = iteration_body(options, branch_free)

    def first(tree):
        return jax.tree_util.tree_map(lambda a: a[0], tree)

    if mode == "one at a time":
        cost = jax.jit(bare).lower(first(st), first(P), first(lay), first(prox)).cost_analysis()
    else:
        cost = jax.jit(jax.vmap(bare)).lower(st, P, lay, prox).cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    flops = float(cost.get("flops", float("nan"))) / (1 if mode == "one at a time" else STEP_BATCH)
    jax.block_until_ready(f(st, P, lay, prox))
    times = []
    for _ in range(REPEATS):
        t0 = time.perf_counter()
        jax.block_until_ready(f(st, P, lay, prox))
        times.append(time.perf_counter() - t0)
    per = [1e6 * t / STEP_BATCH / STEP_REPEATS for t in times]
    label = mode if mode == "one at a time" else mode.replace("lock step", f"lock step {width}")
    return {"mode": label, "median_us": float(np.median(per)), "min_us": min(per), "max_us": max(per),
            "compile_s": compile_s, "mflop": flops / 1e6}


def _run_worker(args: list[str]):
    out = subprocess.run([sys.executable, __file__, "--worker", *args], check=True, stdout=subprocess.PIPE, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--gaits", default="trot,bound,rotary_gallop")
    ap.add_argument("--batches", default="16,64,256,1024")
    ap.add_argument("--worker", nargs="+", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        kind, *rest = args.worker
        if kind == "throughput":
            result = worker_throughput(rest[0], [int(b) for b in rest[1].split(",")])
        else:
            result = worker_step(rest[0], rest[1], int(rest[2]))
        print(json.dumps(result))
        return 0

    from benchmarks import _machine

    started = time.strftime("%Y-%m-%d %H:%M %Z")
    info = _machine.machine_info()  # at the start: the commit is the code that runs
    batches = [int(b) for b in args.batches.split(",")]
    gaits = [g for g in args.gaits.split(",") if g]
    rows = []
    for gait in gaits:
        print(f"[batched] {gait}: {', '.join(MODES)} at batches {batches}", file=sys.stderr, flush=True)
        rows += _run_worker(["throughput", gait, ",".join(map(str, batches))])
    steps = []
    for mode, width in (("one at a time", 1), ("lock step, branched", STEP_BATCH),
                        ("lock step, branch-free", STEP_BATCH), ("lock step, branch-free", QUEUE_SLOTS)):
        print(f"[batched] step cost: {mode}, width {width}", file=sys.stderr, flush=True)
        steps.append(_run_worker(["step", gaits[0], mode, str(width)]))

    by = {(r["gait"], r["mode"], r["batch"]): r for r in rows}
    table = []
    for gait in gaits:
        table += [f"#### {gait}", "",
                  "| batch | mode | compile s | solves/s (median) | min–max | mean iterations | slowest member | "
                  "converged | ÷ `lax.map` | per round, min–max | objectives apart (relative, largest) |",
                  "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
        for n in batches:
            base = by[(gait, "map", n)]
            for mode in MODES:
                r = by.get((gait, mode, n))
                if r is None:
                    continue
                dev = max(abs(a - b) / max(abs(b), 1.0) for a, b in zip(r["objective"], base["objective"]))
                table.append(f"| {n} | {LABELS[mode]} | {r['compile_s']:.0f} | {n / r['median_s']:,.0f} | "
                             f"{min(r['rates']):,.0f}–{max(r['rates']):,.0f} | {r['mean_iterations']:.2f} | "
                             f"{r['max_iterations']} | {r['converged']}/{n} | {np.median(r['paired']):.2f} | "
                             f"{min(r['paired']):.2f}–{max(r['paired']):.2f} | {dev:.0e} |")
        table.append("")
    queued = [r for r in rows if r["mode"] == "queue"]
    wins = [r for r in queued if np.median(r["paired"]) > 1.0]
    verdict = (f"The queue against `lax.map`, median of the rounds' ratios: faster in {len(wins)} of {len(queued)} "
               f"(gait, batch) pairs; from {min(np.median(r['paired']) for r in queued):.2f} to "
               f"{max(np.median(r['paired']) for r in queued):.2f}.")
    step_table = ["| iteration | µs per member (median) | min–max | XLA MFLOP per member | compile s |",
                  "| --- | --- | --- | --- | --- |"]
    for s in steps:
        step_table.append(f"| {s['mode']} | {s['median_us']:.0f} | {s['min_us']:.0f}–{s['max_us']:.0f} | "
                          f"{s['mflop']:.2f} | {s['compile_s']:.0f} |")
    lines = ["# Batched solves: one at a time, queued lock step, whole batch", "",
             f"Written by `{info['script']}` on {started}, commit `{info['git_commit']}` (git describe --always "
             "--dirty). Do not edit by hand.", "", _machine.machine_table(info), "",
             "N = 2, K = 4, float64, perturbed problems from the case-D seed (the same problems for every mode "
             "of a gait and batch), one process per gait using every core it is given. Each mode is compiled by "
             "`lower(...).compile()` with JAX's in-memory caches cleared (compile: that, timed) and called once; "
             "then "
             f"{REPEATS} rounds, each calling every mode once in rotated order, so that each round's ratio is "
             "taken under one load. solves/s: batch over the median time. ÷ `lax.map`: the median over the rounds "
             "of `lax.map`'s time over this mode's (above 1: faster than one at a time), with the rounds' range. "
             "Converged: status `SUCCESS` (tolerances 1e-6).", "",
             *table, verdict, "",
             f"Cost of one iteration per member ({gaits[0]}, {STEP_BATCH} different problems at their starting "
             f"point, each iteration repeated {STEP_REPEATS} times, the given number in lock step at a time, this "
             "process pinned to one core; XLA's operation count of one "
             "bare iteration as lowered (a `while_loop` body, the branched line search's, counted once), per "
             "member; compile: `lower(...).compile()`):", "", *step_table]
    _machine.write_section(ROOT / "benchmarks" / "RESULTS.md", "batched", "\n".join(lines))
    doc = [f"From `benchmarks/batched.py` at commit `{info['git_commit']}` ({started}; machine, versions and "
           "settings: the `batched` section of `benchmarks/RESULTS.md`):", "", *table, verdict, "", *step_table]
    _machine.write_section(ROOT / "docs" / "solver.md", "batched", "\n".join(doc))
    print("\n".join(table + [verdict, ""] + step_table))
    return 0


if __name__ == "__main__":
    sys.exit(main())
