"""Tuning benchmark: the cost of a closed-loop gradient, and a tuning run from a poor start.

    python benchmarks/tuning.py                 # every part; each writes its own section of RESULTS.md
    python benchmarks/tuning.py --only cost     # one part

* **cost** — the batch loss (2 s trot at 1 m/s, 8 rollouts with pushes of
  10–30 N s, float64, solver tolerance 1e-6, `jax.checkpoint` per phase):
  compile time of the forward and of the gradient program (`lower().compile()`
  of new function objects), then their run times (compiled first,
  `block_until_ready`, 7 repeats: median and min–max), and the memory of the
  gradient program (XLA's `memory_analysis()`: temporaries + arguments +
  outputs) for 1 and 4 s rollouts with and without the per-phase checkpoint.
* **push recovery** — `benchmarks/tuning/push_recovery.toml` from Table I;
  then 1,000 held-out rollouts with 20 N s pushes
  (`benchmarks/tuning/push_recovery_heldout.toml`) with Table I and with the
  tuned weights: survival with Wilson 95 % intervals and a two-proportion
  test, and the unpushed trot's tracking with each.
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


def _tune_into(config, name: str):
    """Run ``config`` into ``RESULTS/name`` (replaced); returns ``(folder, TuneResult, wall s)``."""
    from jaxmpc._tuning import tune

    out = RESULTS / name
    shutil.rmtree(out, ignore_errors=True)
    RESULTS.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    result = tune(config, str(out), progress=True)
    return out, result, time.perf_counter() - t0


def part_poor_start() -> list[str]:
    from jaxmpc import LoopConfig, Weights, simulate, standing_start
    from jaxmpc._tuning_config import load_tune_config

    path = ROOT / "benchmarks" / "tuning" / "poor_start.toml"
    config = load_tune_config(path)
    ones = simulate(standing_start("trot", config.speed, weights=Weights(Q=np.ones(12), R=np.ones(24))),
                    LoopConfig(duration=10.0, log="summary")).stats
    out, result, wall = _tune_into(config, "poor_start")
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


def _sweep_survival(config_path, weights, work, name):
    """Run the held-out sweep with ``weights`` (a weights file or None: Table I) on 2 processes; (k, n, folder)."""
    import dataclasses as dc
    import subprocess

    from jaxmpc import load_sweep
    from jaxmpc._sweep_config import load_sweep_config, sweep_config_to_toml

    config = dc.replace(load_sweep_config(config_path), weights=weights)
    path = work / f"{name}.toml"
    path.write_text(sweep_config_to_toml(config))
    out = work / name
    subprocess.run([sys.executable, "-m", "jaxmpc", "sweep", str(path), "--out", str(out), "--processes", "2",
                    "--no-progress", "--no-report"], check=True, stdout=subprocess.DEVNULL)
    survived = load_sweep(out)["survived"]
    return int(survived.sum()), int(survived.size)


def _two_proportion_p(k1, n1, k2, n2) -> tuple[float, float]:
    """Pooled two-proportion z statistic and its one-sided p-value for p2 > p1."""
    import math

    p = (k1 + k2) / (n1 + n2)
    se = math.sqrt(p * (1 - p) * (1 / n1 + 1 / n2))
    z = (k2 / n2 - k1 / n1) / se
    return z, 0.5 * math.erfc(z / math.sqrt(2))


def part_push_recovery() -> list[str]:
    import tempfile

    from jaxmpc import LoopConfig, Weights, simulate, standing_start
    from jaxmpc._sweep_analysis import wilson
    from jaxmpc._tuning_config import load_tune_config

    config = load_tune_config(ROOT / "benchmarks" / "tuning" / "push_recovery.toml")
    out, result, wall = _tune_into(config, "push_recovery")
    heldout = ROOT / "benchmarks" / "tuning" / "push_recovery_heldout.toml"
    with tempfile.TemporaryDirectory() as tmp:
        work = pathlib.Path(tmp)
        k1, n1 = _sweep_survival(heldout, None, work, "table1")
        k2, n2 = _sweep_survival(heldout, str(out / "weights.toml"), work, "tuned")
    z, p = _two_proportion_p(k1, n1, k2, n2)
    (l1, h1), (l2, h2) = (tuple(float(x) for x in wilson(k, n)) for k, n in ((k1, n1), (k2, n2)))

    def steady(weights):
        s = simulate(standing_start("trot", config.speed, weights=weights), LoopConfig(duration=5.0, log="summary"))
        return float(s.stats.speed_error / max(int(s.stats.samples), 1)), bool(s.stats.fallen)

    e1, f1 = steady(Weights())
    e2, f2 = steady(result.weights)
    h = result.history
    lines = ["### Push recovery from Table I", "",
             f"`benchmarks/tuning/push_recovery.toml`: {config.steps} Adam steps (learning rate "
             f"{config.learning_rate}) from Table I on {config.train.samples} training rollouts of "
             f"{config.train.duration} s with pushes of 15–25 N s in any direction; {wall:.0f} s. Held out: "
             f"`benchmarks/tuning/push_recovery_heldout.toml`, {n1} rollouts of 5 s with a 20 N s push in a uniformly "
             "random direction at 1–3 s (its own seed), run by `jaxmpc sweep --processes 2` with each weight set.", "",
             "| weights | held-out survived | Wilson 95 % | unpushed 5 s trot: mean speed error (m/s) |",
             "| --- | --- | --- | --- |",
             f"| Table I | {k1}/{n1} = {k1 / n1:.1%} | [{l1:.1%}, {h1:.1%}] | {e1:.4f}{' (fell)' if f1 else ''} |",
             f"| tuned (step {result.best_step}) | {k2}/{n2} = {k2 / n2:.1%} | [{l2:.1%}, {h2:.1%}] | "
             f"{e2:.4f}{' (fell)' if f2 else ''} |", "",
             f"Two-proportion z-test (pooled), tuned > Table I: z = {z:.2f}, one-sided p = {p:.2g} "
             f"({'significant' if p < 0.05 else 'not significant'} at 0.05). Validation set during tuning: "
             f"{h['validation_survived'][0]:.0%} → {h['validation_survived'][result.best_step]:.0%} of "
             f"{config.validation.samples}. Weights beside Table I: "
             "`benchmarks/tuning/results/push_recovery/report.md`."]
    return lines


PARTS = {"cost": part_cost, "poor_start": part_poor_start, "push_recovery": part_push_recovery}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", choices=tuple(PARTS), action="append", default=None,
                    help="run only these parts (repeatable); each writes its own section")
    args = ap.parse_args()
    import jax

    jax.config.update("jax_enable_x64", True)
    from benchmarks import _machine

    info = _machine.machine_info()  # the commit before any part writes its output into the tree
    for name in args.only or PARTS:
        started = time.strftime("%Y-%m-%d %H:%M %Z")
        part = PARTS[name]()
        head = [f"Written by `{info['script']}` on {started}, commit `{info['git_commit']}` (git describe --always "
                "--dirty). Do not edit by hand.", ""]
        machine = ["", "<details><summary>machine</summary>", "", _machine.machine_table(info), "", "</details>"]
        _machine.write_section(ROOT / "benchmarks" / "RESULTS.md", f"tuning_{name}",
                               "\n".join([part[0], ""] + head + part[1:] + machine))
        _machine.write_section(ROOT / "docs" / "tuning.md", f"tuning_{name}", "\n".join(part))
    return 0


if __name__ == "__main__":
    sys.exit(main())
