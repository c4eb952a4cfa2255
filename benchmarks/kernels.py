"""Two CPU kernel choices of ``jaxmpc/_linalg.py``, each switched off in turn: what an iteration costs with and without.

    python benchmarks/kernels.py [--rounds 15]

``transposed_product`` (``aᵀ b`` with ``aᵀ`` copied first, for the
Gauss–Newton, torque-curvature and barrier products) against ``a.T @ b``; and
``lapack_cholesky`` (LAPACK on the transposed, symmetric matrix, so that its
column-major operand is the row-major matrix) against ``jnp.linalg.cholesky``
(which symmetrises its input first) and against LAPACK on the matrix itself
(XLA then writes the fusions that form it column-major).  The
interior-point iteration (``step``) of 64 different problems at their case-D
starting point, repeated 5 times per member, this process pinned to one core,
float64: one problem at a time (the branched iteration, ``lax.map``) and 64 in
lock step (the branch-free iteration, ``vmap``).  Every variant is compiled
in this one process (the functions are swapped before tracing) and the
variants are timed in turns, round after round, so that they share the
machine's state; the ratios are per round.  Writes the ``kernels`` section of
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

BATCH, STEPS = 64, 5
GAITS = ("trot", "bound")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=15, help="timed rounds (each variant once per round)")
    args = ap.parse_args(argv)
    if args.rounds < 1:
        ap.error("--rounds must be at least 1")
    import jax
    import jax.numpy as jnp
    from jax import lax

    jax.config.update("jax_enable_x64", True)
    from benchmarks import _machine
    from benchmarks.batched import repeated_steps, step_inputs
    from jaxmpc import _linalg

    _machine.pin_to_one_core()
    started = time.strftime("%Y-%m-%d %H:%M %Z")
    info = _machine.machine_info()  # at the start: the commit is the code that runs
    shipped = (_linalg.transposed_product, _linalg.lapack_cholesky)
    variants = {
        "shipped": shipped,
        "`a.T @ b` for the products": (lambda a, b: a.T @ b, shipped[1]),
        "`jnp.linalg.cholesky` (symmetrising)": (shipped[0], jnp.linalg.cholesky),
        "LAPACK on M itself (column-major upstream)": (shipped[0],
                                                       lambda M: lax.linalg.cholesky(M, symmetrize_input=False)),
        "both as before": (lambda a, b: a.T @ b, jnp.linalg.cholesky),
    }
    modes = {"one at a time (branched, `lax.map`)": False, f"lock step {BATCH} (branch-free, `vmap`)": True}
    rows = []
    for gait in GAITS:
        inputs, options = step_inputs(gait, BATCH, 1000)
        compiled = {}
        try:
            for name, (product, chol) in variants.items():
                _linalg.transposed_product, _linalg.lapack_cholesky = product, chol
                for mode, branch_free in modes.items():
                    one = repeated_steps(options, branch_free, STEPS)
                    fn = (jax.jit(lambda *a, f=one: jax.vmap(f)(a)) if branch_free
                          else jax.jit(lambda *a, f=one: lax.map(f, a)))
                    compiled[name, mode] = fn.lower(*inputs).compile()
        finally:
            _linalg.transposed_product, _linalg.lapack_cholesky = shipped
        outs = {k: np.asarray(c(*inputs)) for k, c in compiled.items()}  # first call, not timed
        times = {k: [] for k in compiled}
        for r in range(args.rounds):
            for k, c in compiled.items():
                t0 = time.perf_counter()
                jax.block_until_ready(c(*inputs))
                times[k].append(1e6 * (time.perf_counter() - t0) / BATCH / STEPS)
            print(f"[kernels] {gait}: round {r + 1}/{args.rounds}", file=sys.stderr, flush=True)
        for mode in modes:
            base = np.asarray(times["shipped", mode])
            for name in variants:
                t = np.asarray(times[name, mode])
                ratio = t / base
                diff = float(np.max(np.abs(outs[name, mode] - outs["shipped", mode])))
                rows.append(f"| {gait} | {mode} | {name} | {np.median(t):.0f} | {t.min():.0f}–{t.max():.0f} | "
                            f"{np.median(ratio):.2f} ({ratio.min():.2f}–{ratio.max():.2f}) | {diff:.1e} |")
    lines = ["# CPU kernel choices: transposed products and the Cholesky's input", "",
             f"Written by `{info['script']}` on {started}, commit `{info['git_commit']}` (git describe --always "
             "--dirty). Do not edit by hand.", "", _machine.machine_table(info), "",
             f"{BATCH} different problems per gait (N = 2, K = 4) at their case-D starting point, {STEPS} "
             "iterations from there per call, float64, this process pinned to one core; µs per member and "
             f"iteration, median and min–max of {args.rounds} rounds (every variant once per round, in turns). "
             "Ratio: the variant's time over the shipped one's in the same round, median and range. Last column: "
             "largest difference of the iterates from the shipped ones (round-off).", "",
             "| gait | iteration | variant | µs per member (median) | min–max | ÷ shipped, per round | "
             "max abs z difference |", "| --- | --- | --- | --- | --- | --- | --- |"] + rows
    text = "\n".join(lines)
    _machine.write_section(ROOT / "benchmarks" / "RESULTS.md", "kernels", text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
