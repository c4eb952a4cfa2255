"""Why float32 is not faster than float64 on this CPU: the same iteration timed and counted in both.

    python benchmarks/float32.py

Two worker processes, one with ``jax_enable_x64`` on and one with it off
(problems then built in float32), each pinned to one core, run the same
measurements on 64 perturbed trot problems:

1. µs per problem of one interior-point iteration (``_interior_point.step``
   from the case-D starting iterate, repeated, one problem after another with
   ``lax.map``), median and min–max of repeated calls after a compiling one;
2. XLA's own account of that program: the number of operations in its
   optimised HLO (each one dispatched per iteration), and ``cost_analysis``'s
   FLOPs and bytes accessed per problem and iteration;
3. a matrix product of the iteration's own size (56 × 56, batch 64) and one
   large enough to run at the machine's peak (2048 × 2048), to show where the
   narrower type pays;
4. whole solves from the case-D seed (``solve_problem``, one after another):
   solves/s, mean iterations and statuses at each dtype's own tolerances.

Writes the ``float32`` section of ``benchmarks/RESULTS.md``.
"""

from __future__ import annotations

import json
import pathlib
import subprocess
import sys
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

BATCH = 64
STEPS = 5
REPEATS = 7


def _median_range(times):
    times = np.asarray(times)
    return float(np.median(times)), float(times.min()), float(times.max())


def worker(x64: bool) -> dict:
    import jax

    jax.config.update("jax_enable_x64", x64)
    import jax.numpy as jnp
    from jax import lax

    import jaxmpc
    from benchmarks.batched import repeated_steps, step_inputs

    args, options = step_inputs("trot", BATCH, 1000)
    program = jax.jit(lambda *a: lax.map(repeated_steps(options, False, STEPS), a)).lower(*args).compile()

    def timed(fn, *a, per=1.0):
        jax.block_until_ready(fn(*a))
        out = []
        for _ in range(REPEATS):
            t0 = time.perf_counter()
            jax.block_until_ready(fn(*a))
            out.append(1e6 * (time.perf_counter() - t0) / per)
        return _median_range(out)

    step_us = timed(program, *args, per=BATCH * STEPS)
    cost = program.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    hlo_ops = sum(1 for line in program.as_text().splitlines() if " = " in line and line.lstrip().startswith("%"))
    # cost_analysis counts a loop body once: the scan over STEPS and the map over BATCH each run it many times.
    flops = float(cost.get("flops", float("nan")))
    bytes_ = float(cost.get("bytes accessed", float("nan")))

    dtype = jnp.float64 if x64 else jnp.float32
    key = jax.random.PRNGKey(0)
    small = jax.random.normal(key, (BATCH, 56, 56), dtype)
    big = jax.random.normal(key, (2048, 2048), dtype)
    mm_small = timed(jax.jit(lambda a: jnp.einsum("bij,bjk->bik", a, a)), small)
    mm_big = timed(jax.jit(lambda a: a @ a), big)

    rng = np.random.default_rng(11)
    problems = [jaxmpc.scenario_problem("trot", rng.uniform(0, 2.0), rng.uniform(-1, 1),
                                        phase_index=int(rng.integers(2)), seed=700 + k) for k in range(BATCH)]
    batch = jax.tree_util.tree_map(lambda *a: None if a[0] is None else np.stack(a), *problems,
                                   is_leaf=lambda x: x is None)
    solve_us = timed(lambda b: jaxmpc.solve_problem(b, chunk=1), batch, per=BATCH)
    sol = jaxmpc.solve_problem(batch, chunk=1)
    return {
        "dtype": str(problems[0].x0.dtype), "step_us": step_us, "hlo_ops": hlo_ops, "flops": flops,
        "bytes": bytes_, "mm_small_gflops": 2 * BATCH * 56**3 / mm_small[0] / 1e3,
        "mm_big_gflops": 2 * 2048**3 / mm_big[0] / 1e3, "solve_us": solve_us,
        "iterations": float(np.mean(np.asarray(sol.iterations))),
        "success": int(np.sum(np.asarray(sol.status) == 0)),
        "tolerances": list(options.tolerances(problems[0].x0.dtype)),
    }


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    from benchmarks import _machine

    if argv[:1] == ["--worker"]:
        _machine.pin_to_one_core()
        print(json.dumps(worker(argv[1] == "float64")))
        return 0

    started = time.strftime("%Y-%m-%d %H:%M %Z")
    info = _machine.machine_info()  # at the start: the commit is the code that runs, whatever is edited meanwhile
    t0 = time.perf_counter()
    results = {}
    for name in ("float64", "float32"):
        print(f"[float32] worker {name}", file=sys.stderr, flush=True)
        out = subprocess.run([sys.executable, __file__, "--worker", name], capture_output=True, text=True,
                             cwd=ROOT, check=True)
        results[name] = json.loads(out.stdout.strip().splitlines()[-1])
    f64, f32 = results["float64"], results["float32"]
    lines = [
        "# float32 against float64", "",
        f"Written by `{info['script']}` on {started} (total {time.perf_counter() - t0:.0f} s), commit "
        f"`{info['git_commit']}` (git describe --always --dirty). Do not edit by hand. Ratios computed by the "
        "script.", "", _machine.machine_table(info), "",
        f"Two worker processes (x64 on; x64 off, problems built in float32), each pinned to one core; trot "
        f"(N = 2, K = 4), {BATCH} perturbed problems. Iteration: `_interior_point.step` from the case-D starting "
        f"iterate, {STEPS} in a row per problem, one problem after another (`lax.map`), µs per problem and "
        f"iteration, median (min–max) of {REPEATS} calls. XLA's operations: instructions in the optimised HLO of "
        "that program; FLOPs and bytes: its `cost_analysis` (a loop body counted once). Matrix products: "
        f"batch {BATCH} of 56 × 56 (the iteration's size) and one 2048 × 2048. Solves: `solve_problem(..., "
        "chunk=1)` from the case-D seed at each dtype's tolerances, µs per solve.", "",
        "| measure | float64 | float32 | float32 ÷ float64 |", "| --- | --- | --- | --- |"]

    def row(label, a, b, fmt="{:.0f}", ratio=True):
        r = f"{b / a:.2f}" if ratio and a else "—"
        lines.append(f"| {label} | {fmt.format(a)} | {fmt.format(b)} | {r} |")

    lines.append(f"| iteration µs, median (min–max) | {f64['step_us'][0]:.0f} ({f64['step_us'][1]:.0f}–"
                 f"{f64['step_us'][2]:.0f}) | {f32['step_us'][0]:.0f} ({f32['step_us'][1]:.0f}–{f32['step_us'][2]:.0f})"
                 f" | {f32['step_us'][0] / f64['step_us'][0]:.2f} |")
    row("XLA operations in the program", f64["hlo_ops"], f32["hlo_ops"])
    row("XLA FLOPs (loop bodies once)", f64["flops"], f32["flops"], "{:.3g}")
    row("XLA bytes accessed (loop bodies once)", f64["bytes"], f32["bytes"], "{:.3g}")
    row("matmul 56 × 56, batch 64, GFLOP/s", f64["mm_small_gflops"], f32["mm_small_gflops"], "{:.1f}")
    row("matmul 2048 × 2048, GFLOP/s", f64["mm_big_gflops"], f32["mm_big_gflops"], "{:.1f}")
    row("whole solve µs (median)", f64["solve_us"][0], f32["solve_us"][0])
    row("iterations per solve (mean)", f64["iterations"], f32["iterations"], "{:.2f}")
    row(f"SUCCESS of {BATCH}", f64["success"], f32["success"], ratio=False)
    lines.append(f"| tolerances (violation, stationarity, complementarity) | {f64['tolerances']} | "
                 f"{f32['tolerances']} | — |")
    lines += ["", f"Throughput float32 ÷ float64 (whole solves): {f64['solve_us'][0] / f32['solve_us'][0]:.2f}."]
    _machine.write_section(ROOT / "benchmarks" / "RESULTS.md", "float32", "\n".join(lines))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
