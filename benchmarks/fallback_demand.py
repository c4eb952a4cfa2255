"""How often an iteration needs its fallback direction: one problem at a time, and some member of a lock step.

    python benchmarks/fallback_demand.py                      # trot, bound, rotary_gallop; 64 problems each
    python benchmarks/fallback_demand.py --gaits trot --batch 256

An interior-point iteration searches along the exact-Hessian direction and,
where that one does not factorise or is not good (cut short by the bounds or
the line search), also along the fallback (damped Gauss–Newton, or the
end-game blend).  One problem at a time the fallback's direction and line
search run only then (a real branch); in the queued lock step
(``chunk="queue"``, :mod:`jaxmpc._compaction`) the branch-free iteration
computes the fallback's direction for every member, and a real branch around
it could skip it only in the lock-step iterations where **no** member needs
it.  This script counts both, on the same batch of perturbed problems (cold
case-D starts, float64, tolerances 1e-6; ``benchmarks/batched.py``'s
problems).

It counts by wrapping ``jaxmpc._interior_point.first_acceptable`` (the line
search's loop): each traced iteration calls it twice, for the exact direction
and then for the fallback, and the second call's ``usable`` argument says
whether that member's fallback is searched.  A ``jax.debug.callback`` records
it when the call runs: one problem at a time only in the iterations that take
the branch; in lock step once per member of every lock-step iteration.
Writes the ``fallback_demand`` section of ``benchmarks/RESULTS.md`` and of ``docs/solver.md``.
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
DEFAULT_OUT = str(ROOT / "benchmarks" / "RESULTS.md")


# (branched, usable) of each fallback search that ran, per member.  One list for the process: the compiled
# programs keep calling the callback that their first trace put in (a second gait of the same sizes reuses them).
_RECORDS: list = []


def _count_fallback_searches() -> None:
    """Wrap ``first_acceptable`` once, before anything is traced, so that every fallback search records itself."""
    import jax

    from jaxmpc import _interior_point

    original = _interior_point.first_acceptable
    traced = [0]

    def counted(acceptable, alphas, usable=True, branched=True):
        traced[0] += 1
        if traced[0] % 2 == 0:  # the iteration's second line search: the fallback's
            jax.debug.callback(lambda u, b=branched: _RECORDS.append((b, np.asarray(u).copy())), usable)
        return original(acceptable, alphas, usable, branched)

    _interior_point.first_acceptable = counted


def measure(gait: str, batch: int) -> dict:
    import jax

    import jaxmpc
    from benchmarks.batched import _problems
    from jaxmpc._batching import QUEUE_SLOTS

    P, options = _problems(gait, batch, 5000)
    _RECORDS.clear()
    one = jax.block_until_ready(jaxmpc.solve_problem(P, options, chunk=1))
    alone = sum(1 for b, _ in _RECORDS if b)
    iterations = int(np.sum(np.asarray(one.iterations)))
    _RECORDS.clear()
    queued = jax.block_until_ready(jaxmpc.solve_problem(P, options, chunk="queue"))
    lock = np.concatenate([np.ravel(u) for b, u in _RECORDS if not b]).reshape(-1, QUEUE_SLOTS)
    return {"gait": gait, "batch": batch, "iterations": iterations, "alone": alone,
            "same_iterations": bool(np.array_equal(np.asarray(one.iterations), np.asarray(queued.iterations))),
            "lock_iterations": lock.shape[0], "width": QUEUE_SLOTS,
            "none_needs": float(np.mean(~lock.any(axis=1))), "members_need": float(lock.sum(axis=1).mean()),
            "member_share": float(lock.mean())}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--gaits", default="trot,bound,rotary_gallop")
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--out", default=DEFAULT_OUT,
                    help="results file (the default one: docs/solver.md's section is written too)")
    args = ap.parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", True)
    from benchmarks import _machine

    started = time.strftime("%Y-%m-%d %H:%M %Z")
    info = _machine.machine_info()  # at the start: the commit is the code that runs
    _count_fallback_searches()
    rows = []
    for gait in args.gaits.split(","):
        print(f"[fallback_demand] {gait}, {args.batch} problems ...", file=sys.stderr, flush=True)
        rows.append(measure(gait, args.batch))
    width = rows[0]["width"]
    body = [f"{args.batch} perturbed problems per gait (N = 2, K = 4; cold case-D starts, float64, tolerances "
            "1e-6), solved one at a time (`chunk=1`, the branched iteration) and queued "
            f"(`chunk=\"queue\"`, {width} members in lock step, the branch-free iteration). A fallback search: the "
            "iteration searches the fallback direction (damped Gauss–Newton or the end-game blend) because the "
            "exact-Hessian one did not factorise or was not good. Lock-step iterations: those of the queue's "
            "rounds (the last members, finishing alone, take the branched iteration and are not counted).", "",
            "| gait | iterations one at a time | with a fallback search | share | lock-step iterations "
            f"(width {width}) | with no member searching the fallback | members searching it, mean | share of "
            "member-iterations | same iterations per member |",
            "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        body.append(f"| {r['gait']} | {r['iterations']} | {r['alone']} | {r['alone'] / r['iterations']:.2f} | "
                    f"{r['lock_iterations']} | {r['none_needs']:.1%} | {r['members_need']:.2f} | "
                    f"{r['member_share']:.2f} | {'yes' if r['same_iterations'] else 'no'} |")
    body += ["", "One problem at a time the fallback's direction and line search run in the share of iterations "
             "above; in lock step the branch-free iteration computes the fallback's direction for every member "
             "of every lock-step iteration, and a branch around it, taken only where some member searches it, "
             "would skip it in the lock-step iterations of the column \"with no member searching the fallback\"."]
    lines = ["# How often an iteration needs its fallback direction", "",
             f"Written by `{info['script']}` on {started}, commit `{info['git_commit']}` (git describe --always "
             "--dirty). Do not edit by hand.", "", _machine.machine_table(info), "", *body]
    _machine.write_section(args.out, "fallback_demand", "\n".join(lines) + "\n")
    if args.out == DEFAULT_OUT:
        doc = [f"From `benchmarks/fallback_demand.py` at commit `{info['git_commit']}` ({started}; machine and "
               "versions: the `fallback_demand` section of `benchmarks/RESULTS.md`):", "", *body]
        _machine.write_section(ROOT / "docs" / "solver.md", "fallback_demand", "\n".join(doc))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
