"""Why every solve runs centred on its measured position: the cost's round-off grows with the distance from the origin.

    python benchmarks/round_off.py [--problems 300]

Perturbed trot problems (the convergence section's draws: speeds U(0, 2.5) m/s,
yaw rates U(−1.5, 1.5) rad/s, random phase), float64, moved horizontally by
0, 10, 100 and 1,000 m (``jaxmpc._problem.translated``, which moves every world
position of a problem and nothing else):

1. the round-off of the cost at each problem's solution: for 16 random steps
   ``d`` far below round-off (relative size 1e-13, so that the second-order
   term is ~1e-18 of the cost), the residual ``f(z + d) − f(z) − ∇f·d`` over
   ``ε|f|``.  Near a solution the line search's Armijo test compares
   decreases of this size (its allowance is 10 ε|ψ|).
2. the same problems solved from the case-D seed uncentred (the interior point
   on the moved problem as given) and as ``solve`` does (centred on x̂₀): how
   many solves take another iteration count than at the origin, and how far
   their plans move (U, after moving back).

Writes the ``round_off`` section of ``benchmarks/RESULTS.md``.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

OFFSETS = (0.0, 10.0, 100.0, 1000.0)  # m, along (1, −0.7)
STEPS, STEP_SIZE = 16, 1e-13


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--problems", type=int, default=300)
    args = ap.parse_args(argv)
    import jax
    import jax.numpy as jnp

    jax.config.update("jax_enable_x64", True)
    import jaxmpc
    from benchmarks import _machine
    from benchmarks.solve import STUDY_GAITS, n_phases_of, sized_options, stack
    from jaxmpc import _layout, _solver
    from jaxmpc._interior_point import run
    from jaxmpc._problem import translated
    from jaxmpc._rollout import cost_and_constraints

    started = time.strftime("%Y-%m-%d %H:%M %Z")
    info = _machine.machine_info()
    gait, n = "trot", args.problems
    rng = np.random.default_rng(11 + STUDY_GAITS.index(gait))
    problems = []
    for k in range(n):
        speed, yaw_rate = float(rng.uniform(0.0, 2.5)), float(rng.uniform(-1.5, 1.5))
        phase = int(rng.integers(n_phases_of(gait)))
        problems.append(jaxmpc.scenario_problem(gait, speed, yaw_rate, phase, seed=20000 + k, n_phases=2,
                                                divisions=4))
    options = sized_options(problems)
    P = stack(problems)

    def moved(offset):
        d = jnp.asarray([offset, -0.7 * offset])
        return jax.vmap(lambda p: translated(p, -d))(P), d

    def residuals(p, X, U, key):
        lay = _layout.layout(p, options.max_slots, options.max_footholds)
        z = _layout.encode(jaxmpc.Guess(X, U), p, lay)

        def f(zz):
            return cost_and_constraints(zz, p, lay)[0]

        g = jax.grad(f)(z)
        d = STEP_SIZE * jax.random.normal(key, (STEPS,) + z.shape) * (1.0 + jnp.abs(z))
        r = jax.vmap(lambda dd: f(z + dd) - f(z) - g @ dd)(d)
        return jnp.abs(r) / (jnp.finfo(z.dtype).eps * jnp.abs(f(z)))

    def uncentred(p):
        lay, z0, lam0 = _solver._start(p, options, None)
        return _solver._finish(run(z0, p, lay, options, lam0), p, lay, options, jnp.zeros(2, p.x0.dtype))

    residual_fn = jax.jit(jax.vmap(residuals))
    solvers = {"uncentred": jax.jit(lambda Q: jax.lax.map(uncentred, Q)),
               "centred (solve)": jax.jit(lambda Q: jax.lax.map(lambda p: _solver.solve(p, options), Q))}
    keys = jax.random.split(jax.random.PRNGKey(0), n)
    noise_rows, solve_rows, base = [], [], {}
    for offset in OFFSETS:
        Q, d = moved(offset)
        sols = {name: jax.block_until_ready(fn(Q)) for name, fn in solvers.items()}
        r = np.asarray(residual_fn(Q, sols["centred (solve)"].X, sols["centred (solve)"].U, keys)).ravel()
        noise_rows.append((offset, *np.percentile(r, [50, 99, 99.9, 100])))
        for name, sol in sols.items():
            it, U = np.asarray(sol.iterations), np.asarray(sol.U)
            if offset == 0.0:
                base[name] = (it, U)
            it0, U0 = base[name]
            solve_rows.append((offset, name, float(it.mean()), int(np.sum(it != it0)), float(np.max(np.abs(U - U0))),
                               int(np.sum(np.asarray(sol.status) == 0))))
        print(f"[round_off] {offset:g} m: cost residual p99.9 {noise_rows[-1][3]:.1f} eps|f|; "
              + "; ".join(f"{nm}: {c} iteration counts differ, plans {du:.1e}" for o, nm, _, c, du, _ in solve_rows
                          if o == offset), file=sys.stderr, flush=True)

    lines = ["# Round-off and where the robot is", "",
             f"Written by `{info['script']}` on {started}, commit `{info['git_commit']}` (git describe --always "
             "--dirty). Do not edit by hand.", "", _machine.machine_table(info), "",
             f"{n} perturbed trot problems (N = 2, K = 4; the convergence section's draws), float64, moved "
             "horizontally by the given distance along (1, −0.7) (`jaxmpc._problem.translated`: every world position "
             "of the problem, nothing else).", "",
             f"Round-off of the cost at each problem's solution: for {STEPS} random steps d of relative size "
             f"{STEP_SIZE:g} (far below round-off), the residual f(z + d) − f(z) − ∇f·d over ε|f|; percentiles over "
             "all problems and steps. The line search's Armijo test allows 10 ε|ψ| of round-off.", "",
             "| moved by (m) | median | p99 | p99.9 | max |", "| --- | --- | --- | --- | --- |"]
    lines += [f"| {o:g} | {a:.2f} | {b:.2f} | {c:.2f} | {m:.2f} |" for o, a, b, c, m in noise_rows]
    lines += ["", "The same problems solved from the case-D seed, one after another: uncentred (the interior point on "
              "the moved problem as given) and centred on x̂₀ as `solve` does; iteration counts and plans (U) "
              "against the same solver's at the origin.", "",
              "| moved by (m) | solver | mean iterations | iteration counts differing from the origin's | "
              "max abs plan difference | SUCCESS |", "| --- | --- | --- | --- | --- | --- |"]
    lines += [f"| {o:g} | {nm} | {m:.3f} | {c} of {n} | {du:.1e} | {s} of {n} |" for o, nm, m, c, du, s in solve_rows]
    lines.append("")
    text = "\n".join(lines)
    _machine.write_section(ROOT / "benchmarks" / "RESULTS.md", "round_off", text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
