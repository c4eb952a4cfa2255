"""Record (``--write``) or compare (``--compare``) the regression outputs of tests/test_regression.py.

The outputs are what a refactoring must leave unchanged: solver results and
iteration counts on perturbed problems of every gait, an implicit solution
gradient, and a pushed closed-loop trot (its whole log).  Only the public
API is used, so the file outlives any reorganisation of the modules.

    python tests/data/make_regression.py --write    # tests/data/regression.npz
    python tests/data/make_regression.py --compare  # max |difference| per key; 0 means bit-identical
"""

from __future__ import annotations

import argparse
import os
import pathlib
import sys
import tempfile

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxmpc  # noqa: E402

PATH = pathlib.Path(__file__).resolve().parent / "regression.npz"
GAITS = ("trot", "bound", "pace", "pronk", "rotary_gallop")
SEEDS = (0, 1, 2)
PAPER_PUSH = (-23.1, 8.25, 0.0)  # N s, Sec. IV-C


def _solver_outputs() -> dict[str, np.ndarray]:
    out = {}
    for gait in GAITS:
        problems = [jaxmpc.scenario_problem(gait, speed=1.0, seed=s) for s in SEEDS]
        batch = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *problems)
        sol = jaxmpc.solve_problem(batch)
        for name, value in sol._asdict().items():
            out[f"solve/{gait}/{name}"] = np.asarray(value)
    return out


def _gradient_outputs() -> dict[str, np.ndarray]:
    problem = jaxmpc.scenario_problem("bound", speed=1.5, seed=4)
    options = jaxmpc.SolverOptions(max_slots=jaxmpc.required_sizes(problem)[0],
                                   max_footholds=jaxmpc.required_sizes(problem)[1])
    weights = jnp.linspace(-1.0, 1.0, problem.uref.size).reshape(problem.uref.shape)

    def functional(x0, Q, R):
        sol = jaxmpc.solve(problem._replace(x0=x0, Q=Q, R=R), options)
        return jnp.sum(weights * sol.U) + jnp.sum(sol.X[:, 6])

    grads = jax.jit(jax.grad(functional, argnums=(0, 1, 2)))(problem.x0, problem.Q, problem.R)
    return {f"grad/{k}": np.asarray(g) for k, g in zip(("x0", "Q", "R"), grads)}


def _closed_loop_outputs() -> dict[str, np.ndarray]:
    # The scenario of tests/test_closed_loop.py's ``pushed``, each solve seeded as Table III case D: the
    # default when this file was written (the default is now the solution one gait cycle earlier).
    commands = jaxmpc.ramp_commands([1.0, 2.0], [[0.5, 0.0, 0.0], [0.5, 0.0, 0.0]])
    scenario = jaxmpc.standing_start("trot", 0.5, None, pushes=jaxmpc.make_pushes([1.0], [PAPER_PUSH]),
                                     commands=commands)
    rollout = jaxmpc.simulate(scenario, jaxmpc.LoopConfig(duration=3.0, seed="D"))
    leaves = jax.tree_util.tree_flatten_with_path(rollout)[0]
    return {"loop/" + jax.tree_util.keystr(path): np.asarray(v) for path, v in leaves}


def outputs() -> dict[str, np.ndarray]:
    return {**_solver_outputs(), **_gradient_outputs(), **_closed_loop_outputs()}


def _write(values: dict[str, np.ndarray]) -> None:
    fd, tmp = tempfile.mkstemp(dir=PATH.parent, suffix=".npz")
    os.close(fd)
    np.savez_compressed(tmp, **values)
    os.replace(tmp, PATH)
    print(f"wrote {PATH} ({len(values)} arrays)")


def _compare(values: dict[str, np.ndarray]) -> int:
    with np.load(PATH, allow_pickle=False) as ref:
        keys = sorted(set(ref.files) | set(values))
        worst, identical = 0.0, True
        for k in keys:
            if k not in ref.files or k not in values:
                print(f"{k}: only in {'the file' if k in ref.files else 'this run'}")
                identical = False
                continue
            a, b = np.asarray(ref[k]), values[k]
            same = a.shape == b.shape and a.dtype == b.dtype and np.array_equal(a, b, equal_nan=True)
            identical &= same
            if not same:
                diff = float(np.nanmax(np.abs(a.astype(float) - b.astype(float)))) if a.shape == b.shape else np.inf
                worst = max(worst, diff)
                print(f"{k}: differs, max |difference| {diff:.3e}")
    print(f"{len(keys)} arrays: " + ("bit-identical" if identical else f"max |difference| {worst:.3e}"))
    return 0 if identical else 1


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    mode = parser.add_mutually_exclusive_group(required=True)
    mode.add_argument("--write", action="store_true", help=f"record the outputs in {PATH.name}")
    mode.add_argument("--compare", action="store_true", help=f"compare this code's outputs with {PATH.name}")
    args = parser.parse_args(argv)
    print(f"jaxmpc from {pathlib.Path(jaxmpc.__file__).parent}")
    values = outputs()
    if args.write:
        _write(values)
        return 0
    return _compare(values)


if __name__ == "__main__":
    sys.exit(main())
