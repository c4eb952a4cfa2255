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
reach the same solution).

Each of those members also runs alone a second time with its starting height
moved by one ulp: how far round-off in its own input moves its result.  A
solve that stops at a different iterate when its input changes by round-off
(the same iteration count, plans apart by up to the solver's tolerance) moves
the rest of the rollout by far more than round-off, and then the member's lone
result is itself one of two.
A member passes when its batch result equals one of its two lone results
(start as given, or one ulp up) to the 1e-9 bound.  Writes its section of
``benchmarks/RESULTS.md``.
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
    rows, worst, failing = [], 0.0, []
    for k in picks:
        one = jax.tree_util.tree_map(lambda a: np.asarray(a)[k], batch)
        alone = jaxmpc.simulate(one, config)
        in_batch = jax.tree_util.tree_map(lambda a: np.asarray(a)[k], (out.final, out.stats))
        top, diff = _largest_difference(in_batch, (alone.final, alone.stats))
        nudged = jaxmpc.simulate(_height_one_ulp_up(one), config)
        _, own = _largest_difference((nudged.final, nudged.stats), (alone.final, alone.stats))
        _, to_nudged = _largest_difference(in_batch, (nudged.final, nudged.stats))
        worst = max(worst, diff)
        if min(diff, to_nudged) > TOL:
            failing.append(int(k))
        rows.append((int(k), bool(np.asarray(out.stats.fallen)[k]), diff, top, own, to_nudged))
        print(f"member {k}: max |diff| {diff:.2e} ({top}); alone vs alone, start height + 1 ulp: {own:.2e}; batch vs "
              f"that: {to_nudged:.2e}", file=sys.stderr, flush=True)
    info = _machine.machine_info()
    lines = ["# Batch equals single: the closed loop under vmap", "",
             f"Written by `{info['script']}` on {started}, commit `{info['git_commit']}` (git describe --always "
             "--dirty). Do not edit by hand.", "",
             f"{args.batch} trot rollouts of {DURATION:g} s with different speeds and pushes (the closed-loop "
             f"benchmark's sweep; `LoopConfig`'s default seed, `{config.seed}`) in one "
             "`simulate_batch(..., chunk=None)` call, the whole batch vmapped "
             f"({batch_s:.0f} s including compilation, "
             f"jax {info['jax']}, float64, {info['cpu_model']}, {info['cores']} cores); {len(picks)} evenly spaced "
             "members re-run alone with `simulate`. Compared: final truth state and every accumulated "
             "statistic except the solver iteration counts. Last two columns: the same member alone once more with "
             "its starting height moved by one ulp, against its first lone run (how far round-off in its own input "
             "moves its result) and against the batch.", "",
             "| member | fallen | max abs difference, batch vs alone | where | alone vs alone, start height + 1 ulp "
             "| batch vs alone, start height + 1 ulp |", "| --- | --- | --- | --- | --- | --- |"]
    lines += [f"| {k} | {f} | {d:.2e} | {w} | {o:.2e} | {b:.2e} |" for k, f, d, w, o, b in rows]
    verdict = "within" if worst <= TOL else "OUTSIDE"
    lines += ["", f"Largest difference {worst:.2e}: {verdict} the {TOL:g} bound."]
    beyond = [(k, d, o, b) for k, _, d, _, o, b in rows if d > TOL]
    if beyond:
        lines += ["", "Beyond the bound: " + "; ".join(
            f"member {k} ({d:.2e}; one ulp of its own start height moves it alone by {o:.2e}, and the batch result "
            f"is {b:.2e} from that one)" for k, d, o, b in beyond)
            + ". Where the one-ulp figure is as large, a solve of that rollout stops at a different iterate "
            "within the solver's tolerance when its input changes by round-off: the member's own result is one of "
            "two, and the batch took the other."]
    lines += ["", "Members whose batch result is neither of their two lone results to the bound: "
              f"{len(failing)}" + (f" ({', '.join(map(str, failing))})." if failing else "."), ""]
    text = "\n".join(lines)
    if args.out:
        pathlib.Path(args.out).write_text(text, encoding="utf-8")
    else:
        _machine.write_section(ROOT / "benchmarks" / "RESULTS.md", "batch_equivalence", text)
    print(f"largest difference {worst:.2e} ({verdict} {TOL:g}); batch result neither lone result: "
          f"{failing or 'none'}", file=sys.stderr)
    return 1 if failing else 0


def _largest_difference(a, b):
    """``(where, value)``: the largest absolute difference between two ``(final, stats)`` pairs, the solver
    iteration counts left out."""
    (fa, sa), (fb, sb) = a, b
    diffs = {f"final.{name}": float(np.max(np.abs(np.asarray(getattr(fa, name)) - np.asarray(getattr(fb, name)))))
             for name in ("p", "q", "v", "w")}
    for name in sa._fields:
        if name in ITERATION_LEAVES:
            continue
        x, y = (np.asarray(getattr(t, name)).astype(np.float64) for t in (sa, sb))
        diffs[f"stats.{name}"] = float(np.max(np.where(x == y, 0.0, np.abs(x - y))))  # equal infinities: 0
    top = max(diffs, key=diffs.get)
    return top, diffs[top]


def _height_one_ulp_up(scenario):
    """The scenario with its starting height moved to the next float64 above."""
    p = np.array(scenario.state.p, dtype=np.float64)
    p[2] = np.nextafter(p[2], np.inf)
    return scenario._replace(state=scenario.state._replace(p=p))


if __name__ == "__main__":
    sys.exit(main())
