"""Tuning benchmark: the cost of a closed-loop gradient, and a tuning run from a poor start.

    python benchmarks/tuning.py                 # both parts; writes the `tuning` section of RESULTS.md
    python benchmarks/tuning.py --only cost     # one part (no RESULTS.md section)

* **cost** — the batch loss (2 s trot at 1 m/s, 8 rollouts with pushes of
  10–30 N s, float64, solver tolerance 1e-6, `jax.checkpoint` per phase):
  compile time of the forward and of the gradient program (`lower().compile()`
  of new function objects), then their run times (compiled first,
  `block_until_ready`, 7 repeats: median and min–max), and the memory of the
  gradient program (XLA's `memory_analysis()`: temporaries + arguments +
  outputs) for 1 and 4 s rollouts with and without the per-phase checkpoint.
* **poor start** — `benchmarks/tuning/poor_start.toml`: every Q and R entry
  1.0 (the unpushed 10 s trot falls: shown), tuned by `jaxmpc.tune`; the
  held-out validation set trots 10 s through pushes. Its folder (report,
  figures, weights) is kept in `benchmarks/tuning/results/poor_start`.
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
import shutil
import sys
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
RESULTS = ROOT / "benchmarks" / "tuning" / "results"
REPEATS = 7


def _setup(duration: float, checkpoint: bool):
    from jaxmpc._params import Weights
    from jaxmpc._sweep_config import Dist, PushSpec, SweepConfig
    from jaxmpc._sweep_draws import scenarios
    from jaxmpc._tuning import _solver_loop
    from jaxmpc._tuning_loss import LossSpec, params_from_weights

    push = PushSpec(impulse=Dist("uniform", (10.0, 30.0)), direction=Dist("uniform", (0.0, 360.0)),
                    time=Dist("uniform", (0.5, min(1.0, duration - 0.1))))
    sweep = SweepConfig(duration=duration, samples=8, seed=3, chunk=8, push=push)
    loop = dataclasses.replace(_solver_loop(sweep, 1e-6), checkpoint=checkpoint)
    params, free = params_from_weights(Weights())
    return params, free, scenarios(sweep, np.arange(8)), loop, LossSpec()


def _fresh(grad: bool):
    """A new jit around a new function object: its compile hits no in-memory cache."""
    import jax

    from jaxmpc._tuning_loss import batch_loss

    def forward(params, free, scenario, config, spec):
        return batch_loss(params, free, scenario, config, spec)

    fn = jax.value_and_grad(forward, has_aux=True) if grad else forward
    return jax.jit(fn, static_argnames=("config", "spec"))


def _timed(compiled, args):
    import jax

    jax.block_until_ready(compiled(*args))
    times = []
    for _ in range(REPEATS):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), float(np.min(times)), float(np.max(times))


def part_cost() -> list[str]:
    params, free, sc, loop, spec = _setup(2.0, True)
    rows = {}
    for name, grad in (("forward (loss)", False), ("gradient (value and grad)", True)):
        fn = _fresh(grad)
        t0 = time.perf_counter()
        compiled = fn.lower(params, free, sc, config=loop, spec=spec).compile()
        compile_s = time.perf_counter() - t0
        med, lo, hi = _timed(lambda *a: compiled(*a), (params, free, sc))
        rows[name] = (compile_s, med, lo, hi)
        print(f"{name}: compile {compile_s:.1f} s, run {1e3 * med:.0f} ms", file=sys.stderr, flush=True)
    fwd, grd = rows["forward (loss)"][1], rows["gradient (value and grad)"][1]
    lines = ["### Cost of one gradient of the batch loss", "",
             "2 s trot at 1 m/s, a batch of 8 rollouts with pushes of 10–30 N s, float64, solver tolerance 1e-6, "
             f"`jax.checkpoint` per phase; run times over {REPEATS} repeats after a first call.", "",
             "| program | compile (s) | run median (ms) | run min–max (ms) |", "| --- | --- | --- | --- |"]
    for name, (c, med, lo, hi) in rows.items():
        lines.append(f"| {name} | {c:.1f} | {1e3 * med:.0f} | {1e3 * lo:.0f}–{1e3 * hi:.0f} |")
    lines += ["", f"**Gradient ÷ forward = {grd / fwd:.2f}×** (median run times; the issue's bound 5×, aim 3×).", "",
              "Memory of the gradient program against rollout length (XLA `memory_analysis()` of the compiled "
              "program: temporaries, arguments and outputs, MiB):", "",
              "| rollout (s) | phases | per-phase checkpoint | memory (MiB) |", "| --- | --- | --- | --- |"]
    for duration in (1.0, 4.0):
        for checkpoint in (False, True):
            p, f, s, lp, sp = _setup(duration, checkpoint)
            m = _fresh(True).lower(p, f, s, config=lp, spec=sp).compile().memory_analysis()
            mib = (m.temp_size_in_bytes + m.argument_size_in_bytes + m.output_size_in_bytes) / 2**20
            lines.append(f"| {duration:g} | {lp.n_iterations} | {'yes' if checkpoint else 'no'} | {mib:.1f} |")
            print(f"memory {duration} s checkpoint={checkpoint}: {mib:.1f} MiB", file=sys.stderr, flush=True)
    return lines


def part_poor_start() -> list[str]:
    from jaxmpc import LoopConfig, Weights, simulate, standing_start
    from jaxmpc._tuning import tune
    from jaxmpc._tuning_config import load_tune_config

    path = ROOT / "benchmarks" / "tuning" / "poor_start.toml"
    config = load_tune_config(path)
    ones = simulate(standing_start("trot", config.speed, weights=Weights(Q=np.ones(12), R=np.ones(24))),
                    LoopConfig(duration=10.0, log="summary")).stats
    out = RESULTS / "poor_start"
    shutil.rmtree(out, ignore_errors=True)
    RESULTS.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    result = tune(config, str(out), progress=True)
    wall = time.perf_counter() - t0
    tuned = simulate(standing_start("trot", config.speed, weights=result.weights),
                     LoopConfig(duration=10.0, log="summary")).stats
    h = result.history
    b = result.best_step
    return ["### From a poor start: every Q and R entry 1.0", "",
            f"`jaxmpc tune benchmarks/tuning/poor_start.toml` ({config.steps} Adam steps, learning rate "
            f"{config.learning_rate} on the log-weights; training: {config.train.samples} rollouts of "
            f"{config.train.duration} s with pushes of 0–15 N s; held-out validation: {config.validation.samples} "
            f"rollouts of {config.validation.duration} s with pushes of 0–15 N s at 2–8 s, another seed). Folder: "
            "`benchmarks/tuning/results/poor_start` (report.md, loss.png, weights.png, weights.toml).", "",
            "| | all ones (start) | tuned (step %d) |" % b, "| --- | --- | --- |",
            f"| unpushed 10 s trot | {'falls at %.2f s' % float(ones.fall_time) if bool(ones.fallen) else 'no fall'} "
            f"| {'falls at %.2f s' % float(tuned.fall_time) if bool(tuned.fallen) else 'no fall'} |",
            f"| held-out 10 s pushed rollouts survived | {h['validation_survived'][0]:.0%} "
            f"({config.validation.samples}) | {h['validation_survived'][b]:.0%} |",
            f"| training loss | {h['train_loss'][0]:.4g} | {h['train_loss'][b]:.4g} |",
            f"| validation loss | {h['validation_loss'][0]:.4g} | {h['validation_loss'][b]:.4g} |", "",
            f"Wall time {wall:.0f} s for {config.steps} steps (the first, compiling the gradient and the "
            f"validation loop: {h['step_s'][0]:.0f} s; median step {np.median(h['step_s'][1:]):.2f} s); "
            f"training solves that did not converge: {int(np.sum(h['train_failures']))}."]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", choices=("cost", "poor_start"), default=None)
    args = ap.parse_args()
    import jax

    jax.config.update("jax_enable_x64", True)
    from benchmarks import _machine

    started = time.strftime("%Y-%m-%d %H:%M %Z")
    parts = []
    if args.only in (None, "cost"):
        parts += part_cost() + [""]
    if args.only in (None, "poor_start"):
        parts += part_poor_start() + [""]
    if args.only:
        print("\n".join(parts))
        return 0
    info = _machine.machine_info()
    lines = ["# Tuning: gradients through the closed loop", "",
             f"Written by `{info['script']}` on {started}, commit `{info['git_commit']}` (git describe --always "
             "--dirty). Do not edit by hand.", "", _machine.machine_table(info), ""] + parts
    _machine.write_section(ROOT / "benchmarks" / "RESULTS.md", "tuning", "\n".join(lines))
    _machine.write_section(ROOT / "docs" / "tuning.md", "tuning_results", "\n".join(parts))
    return 0


if __name__ == "__main__":
    sys.exit(main())
