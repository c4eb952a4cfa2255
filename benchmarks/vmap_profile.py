"""Where a lock-step (vmapped) iteration spends its time, by XLA operation, against one problem at a time.

    python benchmarks/vmap_profile.py

The interior-point iteration (``step``) of 64 different trot problems at their
case-D starting point, this process pinned to one core, float64:

1. µs per member of one iteration at lock-step widths 1, 2, 4, 8, 16 and 64
   (the branch-free iteration, ``jax.vmap`` over the width, ``lax.map`` over
   the groups) and one problem at a time (the branched iteration); and the
   same for the iteration's derivatives alone (``_condensed.derivatives``:
   the same code in both modes, no branch, no factorisation), which separates
   what batching saves on XLA's per-operation cost from what the branch-free
   iteration adds;
2. XLA's own per-operation trace (``--xla_cpu_enable_xprof_traceme``, read
   from ``jax.profiler``'s Perfetto trace) of the width-64 lock step and of one
   at a time, summed by kind of operation per member, and the lock step's
   largest operations with their shapes.  The operation counts are exact; the
   spans overlap where XLA runs operations concurrently and carry the
   tracing's own cost, so the timings of part 1 (no profiler) are the
   measurement, the spans a rough split of it.

Writes the ``vmap_profile`` section of ``benchmarks/RESULTS.md``.
"""

from __future__ import annotations

import collections
import glob
import gzip
import json
import os
import pathlib
import re
import sys
import tempfile
import time

# XLA reads its flags once, at the first compile: before jax is imported.
os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_cpu_enable_xprof_traceme=true").strip()

import numpy as np  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

BATCH = 64
WIDTHS = (1, 2, 4, 8, 16, 64)
REPEATS, STEPS = 5, 5
TOP = 15
CONTROL = "loops and branches (contain the others; not summed)"


def _kind(name: str) -> str:
    """A thunk's kind from XLA's name for it."""
    base = re.sub(r"\.\d+$", "", name)
    if base.startswith(("dot", "ynn_fusion", "xnn_fusion")) or "dot" in base:
        return "matrix products (dot, XNNPACK dot fusions)"
    if base.startswith(("custom-call", "lapack", "cholesky", "triangular")):
        return "LAPACK and other custom calls"
    if base in ("while", "conditional", "call", "copy-start", "copy-done") or base.startswith(("while", "cond")):
        return CONTROL
    parts = set(base.replace("-", "_").split("_"))
    moves = {"concatenate", "pad", "slice", "bitcast", "copy", "transpose", "dynamic", "update", "gather",
             "broadcast", "reshape", "iota"}
    arithmetic = {"multiply", "add", "subtract", "divide", "reduce", "select", "exponential", "log", "sqrt", "abs",
                  "maximum", "minimum", "compare", "and", "or"}
    if parts & moves and not parts & arithmetic:
        return "data movement (concatenate, pad, slice, copy, transpose)"
    if "reduce" in parts:
        return "reductions"
    return "elementwise and select fusions"


def main() -> int:
    import jax
    import jax.numpy as jnp
    from jax import lax

    jax.config.update("jax_enable_x64", True)
    from benchmarks import _machine
    from jaxmpc import _condensed
    from benchmarks.batched import repeated_steps, step_inputs

    _machine.pin_to_one_core()
    started = time.strftime("%Y-%m-%d %H:%M %Z")
    info = _machine.machine_info()  # at the start: the commit is the code that runs
    args, options = step_inputs("trot", BATCH, 1000)

    def in_groups(a, width):
        """``a``'s members as ``BATCH // width`` groups of ``width`` (a new leading axis)."""
        return jax.tree_util.tree_map(lambda x: x.reshape((BATCH // width, width) + x.shape[1:]), a)

    def program(width):
        """``width`` members in lock step (vmap), the groups one after another; ``None``: the branched
        iteration one problem at a time."""
        if width is None:
            return jax.jit(lambda *a: lax.map(repeated_steps(options, False, STEPS), a))

        def grouped(*a):
            out = lax.map(lambda g: jax.vmap(repeated_steps(options, True, STEPS))(g), in_groups(a, width))
            return out.reshape((BATCH,) + out.shape[2:])
        return jax.jit(grouped)

    def derivatives_program(width):
        """The derivatives alone, ``STEPS`` evaluations in a row per member; ``None``: one problem at a time."""
        def one(a):
            st, p, ll, _ = a

            def body(c, _):
                # Each evaluation depends on the last (z moved by 0 × its result), so none is hoisted or merged.
                d = _condensed.derivatives(st.z + c, st.lam, p, ll)
                return c + 0.0 * sum(jnp.sum(x) for x in jax.tree_util.tree_leaves(d)), None

            return lax.scan(body, jnp.zeros((), st.z.dtype), None, length=STEPS)[0]

        if width is None:
            return jax.jit(lambda *a: lax.map(one, a))

        def grouped(*a):
            return lax.map(jax.vmap(one), in_groups(a, width)).reshape(BATCH)
        return jax.jit(grouped)

    def timed(compiled):
        jax.block_until_ready(compiled(*args))
        times = []
        for _ in range(REPEATS):
            t0 = time.perf_counter()
            jax.block_until_ready(compiled(*args))
            times.append(1e6 * (time.perf_counter() - t0) / BATCH / STEPS)
        return times

    def traced(compiled):
        with tempfile.TemporaryDirectory() as d:
            with jax.profiler.trace(d, create_perfetto_trace=True):
                for _ in range(REPEATS):
                    jax.block_until_ready(compiled(*args))
            (path,) = glob.glob(f"{d}/**/*.trace.json.gz", recursive=True)
            with gzip.open(path) as fh:
                events = json.load(fh)
        events = events["traceEvents"] if isinstance(events, dict) else events
        per_op = collections.Counter()
        calls = collections.Counter()
        skip = ("ThunkExecutor", "$", "PjitFunction", "CommonPjRt", "PjRt", "Execute")
        for e in events:
            name = e.get("name", "")
            if e.get("ph") == "X" and not name.startswith(skip) and "::" not in name:
                per_op[name] += e.get("dur", 0.0) / REPEATS / BATCH / STEPS  # µs per member and iteration
                calls[name] += 1
        return per_op, calls

    rows, compiled = [], {}
    for width in WIDTHS + (None,):
        label = "one at a time (branched)" if width is None else f"lock step {width} (branch-free)"
        print(f"[vmap_profile] {label}: compiling", file=sys.stderr, flush=True)
        t0 = time.perf_counter()
        c = program(width).lower(*args).compile()
        compile_s = time.perf_counter() - t0
        times = timed(c)
        rows.append((label, float(np.median(times)), min(times), max(times), compile_s))
        compiled[width] = c
        print(f"  {np.median(times):.0f} µs per member and iteration", file=sys.stderr, flush=True)

    der_rows = []
    for width in WIDTHS + (None,):
        label = "one at a time" if width is None else f"lock step {width}"
        print(f"[vmap_profile] derivatives alone, {label}: compiling", file=sys.stderr, flush=True)
        times = timed(derivatives_program(width).lower(*args).compile())
        der_rows.append((label, float(np.median(times)), min(times), max(times)))
        print(f"  {np.median(times):.0f} µs per member and evaluation", file=sys.stderr, flush=True)

    profiles = {w: traced(compiled[w]) for w in (BATCH, None)}
    shapes = {}
    for line in compiled[BATCH].as_text().splitlines():
        m = re.match(r"\s*%([\w.\-]+) = (\S+)", line)
        if m:
            shapes[m.group(1)] = m.group(2)

    lines = ["# Where a lock-step iteration spends its time", "",
             f"Written by `{info['script']}` on {started}, commit `{info['git_commit']}` (git describe --always "
             "--dirty). Do not edit by hand.", "", _machine.machine_table(info), "",
             f"Trot (N = 2, K = 4), float64, {BATCH} different problems at their case-D starting point, "
             f"{STEPS} iterations from there, this process pinned to one core; µs per member and iteration, "
             f"median of {REPEATS} calls after a compiling one.", "",
             "| iteration | µs per member (median) | min–max | compile s |", "| --- | --- | --- | --- |"]
    lines += [f"| {label} | {med:.0f} | {lo:.0f}–{hi:.0f} | {cs:.0f} |" for label, med, lo, hi, cs in rows]
    single = der_rows[-1][1]
    lines += ["", "The iteration's derivatives alone (`_condensed.derivatives`: objective, constraints, gradient, "
              "Jacobian and both Hessians; the same code one at a time and in lock step, no branch), same problems "
              f"and process, µs per member and evaluation, median of {REPEATS} calls; last column: one at a time "
              "over the row (above 1: the row is cheaper per member):", "",
              "| derivatives | µs per member (median) | min–max | one at a time ÷ this |", "| --- | --- | --- | --- |"]
    lines += [f"| {label} | {med:.1f} | {lo:.1f}–{hi:.1f} | {single / med:.2f} |" for label, med, lo, hi in der_rows]
    kinds = sorted({_kind(k) for p, _ in profiles.values() for k in p})
    total = {w: sum(v for k, v in p.items() if _kind(k) != CONTROL) for w, (p, _) in profiles.items()}
    untraced = {w: med for w, (_, med, *_rest) in zip(WIDTHS + (None,), rows)}
    lines += ["", "XLA's per-operation trace of the same calls (the profiler on), summed by kind, µs per member "
              "and iteration, and the number of operations run per iteration (one at a time: per member; lock "
              "step: for the whole batch).  The durations are XLA's per-operation spans: they overlap where its "
              "executor runs independent operations concurrently, and tracing adds its own cost per operation, so "
              f"their sums exceed the untraced times: {total[None]:.0f} µs against {untraced[None]:.0f} µs one at a "
              f"time (hundreds of tiny operations), {total[BATCH]:.0f} against {untraced[BATCH]:.0f} in lock step. "
              "The operation counts are exact; the durations say where the lock step's time goes only roughly.", "",
              f"| kind | one at a time µs | ops | lock step {BATCH} µs | ops |", "| --- | --- | --- | --- | --- |"]
    for kind in kinds:
        cells = []
        for w in (None, BATCH):
            per_op, calls = profiles[w]
            names = [k for k in per_op if _kind(k) == kind]
            n_ops = sum(calls[k] for k in names) / REPEATS / STEPS / (BATCH if w is None else 1)
            cells += [f"{sum(per_op[k] for k in names):.0f}", f"{n_ops:.0f}"]
        lines.append(f"| {kind} | " + " | ".join(cells) + " |")
    lines.append(f"| **all** | {total[None]:.0f} | | {total[BATCH]:.0f} | |")
    per_op, _ = profiles[BATCH]
    lines += ["", f"The lock step's {TOP} largest operations (XLA's names; the shape includes the batch axis):", "",
              "| operation | result | µs per member and iteration | share |", "| --- | --- | --- | --- |"]
    for name, us in per_op.most_common(TOP):
        lines.append(f"| `{name}` | `{shapes.get(name, '?')}` | {us:.1f} | {us / total[BATCH]:.1%} |")
    _machine.write_section(ROOT / "benchmarks" / "RESULTS.md", "vmap_profile", "\n".join(lines))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
