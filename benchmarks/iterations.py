"""What the interior point's iteration count is made of, and which of its settings move it.

    python benchmarks/iterations.py

Iteration counts do not depend on the machine's speed, so this study is exact
where timings on a shared CPU are not.  Every variant runs in its own worker
process (a setting is read when the solver is traced, so each needs its own
compile); two workers at a time.

1. The default solver on 200 perturbed trot and 200 perturbed bound problems
   (speeds U(0, 2.5) m/s, yaw rates U(−1.5, 1.5) rad/s, random phase,
   ``scenario_problem``'s perturbation), cold from the case-D seed: mean, 99th
   percentile and largest iteration count, SUCCESS count, and how many
   iterations start where the exact Newton matrix ∇²L + J_gᵀ diag(λ/s) J_g (+
   proximal term) is not positive definite, so that the damped Gauss–Newton
   direction is taken (the factorisation is repeated outside the solver's step
   to count it).
2. The same problems with one setting changed: the public tolerances, and the
   interior point's internal constants (``jaxmpc._interior_point``'s
   module-level settings, patched in the worker before tracing; a study, not
   an interface): cold-start multipliers, initial slack floor, Gauss–Newton damping, the two tests
   that replace an exact direction by the Gauss–Newton one, the end-game
   blend, and the exact Hessian removed altogether (Gauss–Newton every
   iteration); the fraction to the boundary; and other fallbacks than damped
   Gauss–Newton where ∇²L is indefinite (an inertia-correcting shift as
   IPOPT's, the saddle-free absolute eigenvalues, the positive part of the
   dynamics curvature).
3. Warm starts: 100 trot problems, each solved once, then a similar problem
   (same gait, phase and command, the measured state moved by up to 5 mm,
   0.02 rad, 0.05 m/s, 0.05 rad/s) solved cold, from the first solution's
   ``X`` and ``U`` (``Guess(X, U)``), and from those *and* its multipliers
   (``Guess(X, U, friction_multiplier, reach_multiplier)``, a primal–dual
   warm start); objectives compared with the cold solve's.

Writes the ``iterations`` section of ``benchmarks/RESULTS.md``.
"""

from __future__ import annotations

import concurrent.futures
import json
import pathlib
import subprocess
import sys
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

GAITS = ("trot", "bound")
N_PROBLEMS = 200
N_WARM = 100

# name → (what it changes, SolverOptions fields, _interior_point constants)
VARIANTS = {
    "default": ("the shipped solver", {}, {}),
    "tol 1e-4": ("the three tolerances 1e-4 (default 1e-6)",
                 {"tol_violation": 1e-4, "tol_stationarity": 1e-4, "tol_complementarity": 1e-4}, {}),
    "tol 1e-8": ("the three tolerances 1e-8", {"tol_violation": 1e-8, "tol_stationarity": 1e-8,
                                               "tol_complementarity": 1e-8}, {}),
    "unit multipliers": ("cold-start multipliers 1 (default: 100 on friction rows, 300 on reach rows)", {},
                         {"_FRICTION_MULTIPLIER": 1.0, "_REACH_MULTIPLIER": 1.0}),
    "multipliers ×0.1": ("cold-start multipliers 10 and 30", {}, {"_FRICTION_MULTIPLIER": 10.0,
                                                                   "_REACH_MULTIPLIER": 30.0}),
    "multipliers ×10": ("cold-start multipliers 1,000 and 3,000", {}, {"_FRICTION_MULTIPLIER": 1000.0,
                                                                       "_REACH_MULTIPLIER": 3000.0}),
    "slack floor 0.1": ("initial slacks ≥ 0.1 (default 0.01)", {}, {"_SLACK_FLOOR": 0.1}),
    "slack floor 1e-3": ("initial slacks ≥ 0.001", {}, {"_SLACK_FLOOR": 1e-3}),
    "damping 0.1": ("Gauss–Newton damping δ = 0.1 (default 1)", {}, {"_GN_DAMPING": 0.1}),
    "damping 10": ("Gauss–Newton damping δ = 10", {}, {"_GN_DAMPING": 10.0}),
    "exact step 0.2": ("an exact direction is compared with Gauss–Newton below a step of 0.2 (default 0.5)", {},
                       {"_EXACT_MIN_STEP": 0.2}),
    "exact backtracks 1": ("… or after 1 line-search cut (default 3)", {}, {"_EXACT_MAX_BACKTRACK": 1}),
    "exact backtracks 6": ("… or after 6 cuts (never)", {}, {"_EXACT_MAX_BACKTRACK": 6}),
    "no end-game blend": ("in the end game (complementarity ≤ 10 × tolerance, ∇²L indefinite) the damped "
                          "Gauss–Newton direction, not the blend θ = 0.75", {}, {"_ENDGAME_COMPLEMENTARITY": -1.0}),
    "gauss-newton only": ("no exact Hessian: the damped Gauss–Newton direction every iteration", {},
                          {"_ENDGAME_COMPLEMENTARITY": -1.0}),
    "blend always": ("the blend θ = 0.75 tried wherever ∇²L is indefinite, not only in the end game", {},
                     {"_ENDGAME_COMPLEMENTARITY": float("inf")}),
    "blend 0.5 always": ("… with θ = 0.5", {}, {"_ENDGAME_COMPLEMENTARITY": float("inf"), "_ENDGAME_THETA": 0.5}),
    "multipliers ×3": ("cold-start multipliers 300 and 900", {}, {"_FRICTION_MULTIPLIER": 300.0,
                                                                  "_REACH_MULTIPLIER": 900.0}),
    "fraction 0.99": ("smallest fraction to the boundary τ 0.99 (default 0.995)", {"step_fraction": 0.99}, {}),
    "fraction 0.9999": ("τ 0.9999", {"step_fraction": 0.9999}, {}),
    "shifted exact": ("fallback: the exact matrix shifted, M + δI with δ = 1.5 max(0, −λ_min(M)) + 0.1 (an "
                      "inertia correction, as IPOPT's), instead of damped Gauss–Newton", {}, {}),
    "saddle-free": ("fallback: the exact matrix with its eigenvalues replaced by their absolute values (at least "
                    "1), instead of damped Gauss–Newton", {}, {}),
    "positive dynamics curvature": ("fallback: the Gauss–Newton matrix plus the positive part of the dynamics "
                                    "curvature H_dyn (+ proximal term, damping δ = 1)", {}, {}),
}


def _problems(gait: str, n: int, seed0: int):
    import jax
    import jax.numpy as jnp

    import jaxmpc

    N = jaxmpc.get_gait(gait).n_phases
    rng = np.random.default_rng(seed0)
    out = [jaxmpc.scenario_problem(gait, float(rng.uniform(0.0, 2.5)), float(rng.uniform(-1.5, 1.5)),
                                   int(rng.integers(N)), seed=seed0 + k, n_phases=N, divisions=4)
           for k in range(n)]
    return jax.tree_util.tree_map(lambda *a: jnp.stack(a), *out)


def worker(name: str) -> dict:
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    import jaxmpc
    from jaxmpc import _interior_point as ip

    _, fields, constants = VARIANTS[name]
    for key, value in constants.items():
        assert hasattr(ip, key), key
        setattr(ip, key, value)
    if name == "gauss-newton only":
        ip.NewtonMatrices.exact = lambda self: self.base * jnp.nan  # never factorises: Gauss–Newton is taken
    # Other fallbacks where the exact matrix does not factorise (NewtonMatrices.gauss_newton replaced).
    if name == "shifted exact":
        def fallback(self):
            M = self.exact()
            return M + (1.5 * jnp.maximum(0.0, -jnp.linalg.eigvalsh(M)[0]) + 0.1) * jnp.eye(M.shape[0], dtype=M.dtype)
        ip.NewtonMatrices.gauss_newton = fallback
    if name == "saddle-free":
        def fallback(self):
            w, V = jnp.linalg.eigh(self.exact())
            return (V * jnp.maximum(jnp.abs(w), 1.0)) @ V.T
        ip.NewtonMatrices.gauss_newton = fallback
    if name == "positive dynamics curvature":
        def fallback(self):
            w, V = jnp.linalg.eigh(self.h_dyn + self.prox)
            return self.base + (V * jnp.maximum(w, 0.0)) @ V.T + self.damping
        ip.NewtonMatrices.gauss_newton = fallback
    options = jaxmpc.SolverOptions(**fields)
    out = {}
    for g, gait in enumerate(GAITS):
        P = _problems(gait, N_PROBLEMS, 30000 + 1000 * g)
        sol = jaxmpc.solve_problem(P, options, chunk=1)
        it = np.asarray(sol.iterations)
        row = {"mean": float(it.mean()), "p99": float(np.percentile(it, 99)), "max": int(it.max()),
               "success": int(np.sum(np.asarray(sol.status) == 0)), "n": int(it.size)}
        if name == "default":
            row["indefinite"] = float(np.mean(np.asarray(_indefinite_iterations(P, options))))
        out[gait] = row
    return out


def _indefinite_iterations(P, options):
    """Per problem: the iterations that start where the exact Newton matrix does not factorise."""
    import jax
    import jax.numpy as jnp
    from jax import lax

    from jaxmpc import _interior_point as ip
    from jaxmpc import _linalg, _solver
    from jaxmpc._condensed import derivatives
    from jaxmpc._layout import masks

    def one(p):
        lay, z0, _ = _solver._start(p, options, None)
        prox = ip.proximal_weights(p, lay)
        var_mask, _ = masks(lay)

        def body(c):
            st, count = c
            der = derivatives(st.z, st.lam, p, lay)
            mats = ip.newton_matrices(der, st.s, st.lam, var_mask, prox)
            bad = ~jnp.all(jnp.isfinite(_linalg.factor(mats.exact()).L))
            new = ip.step(st, p, lay, options, options.max_iterations, prox)
            return new, count + (bad & (new.k > st.k)).astype(jnp.int32)

        return lax.while_loop(lambda c: ~c[0].done, body, (ip.initial_state(z0, p, lay), jnp.int32(0)))[1]

    return jax.jit(lambda P: lax.map(one, P))(P)


def warm_worker() -> dict:
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    import jaxmpc

    P = _problems("trot", N_WARM, 40000)
    rng = np.random.default_rng(7)
    x0 = np.asarray(P.x0).copy()
    for lo, hi, size in ((0, 3, 5e-3), (3, 6, 0.02), (6, 9, 0.05), (9, 12, 0.05)):
        x0[:, lo:hi] += rng.uniform(-size, size, (N_WARM, hi - lo))
    Q = P._replace(x0=jnp.asarray(x0))
    prev = jaxmpc.solve_problem(P, chunk=1)
    starts = {"cold": None, "primal": jaxmpc.Guess(prev.X, prev.U),
              "primal-dual": jaxmpc.Guess(prev.X, prev.U, prev.friction_multiplier, prev.reach_multiplier)}
    out = {"first": float(np.mean(np.asarray(prev.iterations)))}
    cold = cold_ok = None
    for label, init in starts.items():
        sol = jaxmpc.solve_problem(Q, init=init, chunk=1)
        it = np.asarray(sol.iterations)
        ok = np.asarray(sol.status) == 0
        obj = np.asarray(sol.objective)
        if cold is None:
            cold, cold_ok = obj, ok
        both = ok & cold_ok  # objectives compared where both solves converged
        gap = np.abs(obj[both] - cold[both]) / np.abs(cold[both])
        out[label] = {"mean": float(it.mean()), "max": int(it.max()), "success": int(ok.sum()), "n": int(it.size),
                      "gap": float(gap.max()), "apart": int(np.sum(gap > 1e-6))}
    return out


def _run(args):
    out = subprocess.run([sys.executable, __file__, "--worker", *args], capture_output=True, text=True, cwd=ROOT)
    if out.returncode:
        raise RuntimeError(f"worker {args} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--worker"]:
        print(json.dumps(warm_worker() if argv[1] == "warm" else worker(argv[1])))
        return 0
    import jax

    jax.config.update("jax_enable_x64", True)  # as in the workers, so that the machine table says so
    from benchmarks import _machine

    started = time.strftime("%Y-%m-%d %H:%M %Z")
    info = _machine.machine_info()  # at the start: the commit is the code that runs
    t0 = time.perf_counter()
    jobs = list(VARIANTS) + ["warm"]
    with concurrent.futures.ThreadPoolExecutor(2) as pool:
        futures = {name: pool.submit(_run, [name]) for name in jobs}
        results = {}
        for name in jobs:
            results[name] = futures[name].result()
            print(f"[iterations] {name}: {json.dumps(results[name])}", file=sys.stderr, flush=True)
    base = results["default"]
    lines = [
        "# What the iteration count is made of", "",
        f"Written by `{info['script']}` on {started} (total {time.perf_counter() - t0:.0f} s), commit "
        f"`{info['git_commit']}` (git describe --always --dirty). Do not edit by hand. Iteration counts do not "
        "depend on the machine's speed.", "", _machine.machine_table(info), "",
        f"{N_PROBLEMS} perturbed trot and {N_PROBLEMS} perturbed bound problems (N = 2, K = 4; speeds U(0, 2.5) m/s, "
        "yaw rates U(−1.5, 1.5) rad/s, random phase, `scenario_problem`'s perturbation), float64, cold from the "
        "case-D seed, `solve_problem(..., chunk=1)`; each variant in its own process. Internal constants are "
        "`jaxmpc._interior_point`'s, patched before tracing (a study, not an interface); the fallback variants "
        "replace `NewtonMatrices.gauss_newton`, so they are taken exactly where damped Gauss–Newton would be.", "",
        "| variant | what changes | trot mean | trot p99 / max | trot SUCCESS | bound mean | bound p99 / max "
        "| bound SUCCESS |", "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for name, (what, _, _) in VARIANTS.items():
        r = results[name]
        cells = []
        for gait in GAITS:
            g = r[gait]
            cells += [f"{g['mean']:.2f}", f"{g['p99']:.0f} / {g['max']}", f"{g['success']}/{g['n']}"]
        lines.append(f"| {name} | {what} | " + " | ".join(cells) + " |")
    lines += ["", "Iterations that start where the exact Newton matrix is not positive definite (so the damped "
              "Gauss–Newton direction is taken), default solver, mean per problem: "
              + ", ".join(f"{gait} {base[gait]['indefinite']:.2f} of {base[gait]['mean']:.2f}" for gait in GAITS)
              + "."]
    w = results["warm"]
    lines += ["", f"Warm starts: {N_WARM} perturbed trot problems solved once ({w['first']:.2f} iterations on "
              "average), then a similar problem each (same gait, phase and command; measured state moved by up "
              "to 5 mm, 0.02 rad, 0.05 m/s, 0.05 rad/s):", "",
              "| start of the second solve | iterations mean | max | SUCCESS | largest objective gap to the cold "
              "solve where both converged (relative) | problems more than 1e-6 apart there |",
              "| --- | --- | --- | --- | --- | --- |"]
    labels = {"cold": "cold, case-D seed", "primal": "the first solution's `X`, `U` (`Guess(X, U)`: slacks and "
              "multipliers restart as a cold start's)", "primal-dual": "… and its multipliers (`Guess(X, U, "
              "friction_multiplier, reach_multiplier)`: slacks max(−g, 1e-3), multipliers max(λ, 1e-3))"}
    for key, label in labels.items():
        r = w[key]
        lines.append(f"| {label} | {r['mean']:.2f} | {r['max']} | {r['success']}/{r['n']} | {r['gap']:.1e} | "
                     f"{r['apart']} |")
    _machine.write_section(ROOT / "benchmarks" / "RESULTS.md", "iterations", "\n".join(lines))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
