"""A batch of 256 pushed trot rollouts in one call equals the same rollouts run alone.

Run from the repository root::

    python benchmarks/batch_equivalence.py [--batch 256] [--members 16]

The batch is the closed-loop benchmark's Monte-Carlo push sweep
(``benchmarks/closed_loop.py``: trot, 10 s, speeds 0.5–1.5 m/s, one push of up
to 10 N s each), run by ``simulate_batch(..., chunk=None)`` as one compiled call with the whole
batch vmapped (the CPU default, one rollout after another, runs the same code
as a single rollout, so it would be the weaker check).
Evenly spaced members are then run alone by ``simulate`` and compared leaf by
leaf: final truth state and every accumulated statistic except the solver
iteration counts (round-off may change how many iterations a member takes to
reach the same solution).  Writes its section of ``benchmarks/RESULTS.md``.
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

TOL = 1e-9  # the bound, float64
ITERATION_LEAVES = ("iterations", "iterations_sq", "max_iterations")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--members", type=int, default=16, help="members re-run alone")
    ap.add_argument("--out", default=None, help="results file (default: its section of benchmarks/RESULTS.md)")
    args = ap.parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", True)
    import jaxmpc
    from benchmarks import _machine
    from benchmarks.closed_loop import DURATION, sweep

    started = time.strftime("%Y-%m-%d %H:%M:%S %Z")
    config = jaxmpc.LoopConfig(duration=DURATION, log="summary")
    batch = sweep(args.batch)
    t0 = time.perf_counter()
    out = jax.block_until_ready(jaxmpc.simulate_batch(batch, config, chunk=None))
    batch_s = time.perf_counter() - t0
    print(f"batch of {args.batch}: {batch_s:.1f} s (compile included)", file=sys.stderr, flush=True)
    picks = np.unique(np.linspace(0, args.batch - 1, args.members).round().astype(int))
    rows, worst = [], 0.0
    for k in picks:
        one = jax.tree_util.tree_map(lambda a: np.asarray(a)[k], batch)
        alone = jaxmpc.simulate(one, config)
        diffs = {}
        for name in ("p", "q", "v", "w"):
            diffs[f"final.{name}"] = float(np.max(np.abs(np.asarray(getattr(out.final, name))[k]
                                                         - np.asarray(getattr(alone.final, name)))))
        for name in out.stats._fields:
            if name in ITERATION_LEAVES:
                continue
            a = np.asarray(getattr(out.stats, name))[k].astype(np.float64)
            b = np.asarray(getattr(alone.stats, name)).astype(np.float64)
            diffs[f"stats.{name}"] = 0.0 if a == b else float(np.abs(a - b))
        top = max(diffs, key=diffs.get)
        worst = max(worst, diffs[top])
        rows.append((int(k), bool(np.asarray(out.stats.fallen)[k]), diffs[top], top))
        print(f"member {k}: max |diff| {diffs[top]:.2e} ({top})", file=sys.stderr, flush=True)
    info = _machine.machine_info()
    lines = ["# Batch equals single: the closed loop under vmap", "",
             f"Written by `{info['script']}` on {started}, commit `{info['git_commit']}` (git describe --always "
             "--dirty). Do not edit by hand.", "",
             f"{args.batch} trot rollouts of {DURATION:g} s with different speeds and pushes (the closed-loop "
             f"benchmark's sweep) in one `simulate_batch(..., chunk=None)` call, the whole batch vmapped "
             f"({batch_s:.0f} s including compilation, "
             f"jax {info['jax']}, float64, {info['cpu_model']}, {info['cores']} cores); {len(picks)} evenly spaced "
             "members re-run alone with `simulate`. Compared: final truth state and every accumulated "
             "statistic except the solver iteration counts.", "",
             "| member | fallen | max abs difference | where |", "| --- | --- | --- | --- |"]
    lines += [f"| {k} | {f} | {d:.2e} | {w} |" for k, f, d, w in rows]
    verdict = "within" if worst <= TOL else "OUTSIDE"
    lines += ["", f"Largest difference {worst:.2e}: {verdict} the {TOL:g} bound.", ""]
    text = "\n".join(lines)
    if args.out:
        pathlib.Path(args.out).write_text(text, encoding="utf-8")
    else:
        _machine.write_section(ROOT / "benchmarks" / "RESULTS.md", "batch_equivalence", text)
    print(f"largest difference {worst:.2e} ({verdict} {TOL:g})", file=sys.stderr)
    return 0 if worst <= TOL else 1


if __name__ == "__main__":
    sys.exit(main())
