"""Closed-loop seeds near the edge of recovery: does the default seed recover what case D recovers?

    python benchmarks/seeds.py        # writes the ``seeds`` section of benchmarks/RESULTS.md

The rollouts of the trot push sweep (``benchmarks/sweeps/trot_push.toml``: 1 m/s,
5 s, one push of 0–60 N s in any direction at 1–3 s) whose push lies near the
edge of what the robot recovers from (``BANDS``: around the sideways and the
forward/backward J95 of ``benchmarks/RESULTS.md``'s sweep section), run with
each solver seed of ``SEEDS`` — the same draws, ``simulate_batch`` (solves one
after another), this process pinned to one core.  Reported: survivors, the
rollouts whose outcome (survived or fell) differs from case D's, iterations
per solve, and the wall time of the compiled call (compiled and run once
first, then ``REPEATS`` timed calls, median and min–max).
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
import sys
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

CONFIG = ROOT / "benchmarks" / "sweeps" / "trot_push.toml"
# Push impulses (N s) near the sweep's J95: sideways about 15, forward and backward about 40–49.
BANDS = ((13.0, 19.0), (36.0, 52.0))
SEEDS = ("D", "cycle", "warm_dual")  # the first is the reference
REPEATS = 2


def log(msg: str) -> None:
    print(f"[seeds] {msg}", file=sys.stderr, flush=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--limit", type=int, default=None, help="at most this many rollouts (a quick look)")
    args = ap.parse_args(argv)

    import jax

    jax.config.update("jax_enable_x64", True)
    from benchmarks import _machine

    _machine.pin_to_one_core()
    info = _machine.machine_info()
    started = time.strftime("%Y-%m-%d %H:%M %Z")
    t_all = time.perf_counter()
    from jaxmpc._experiments import simulate_batch
    from jaxmpc._sweep_config import load_sweep_config
    from jaxmpc._sweep_draws import draw_disturbances, loop_config, scenarios

    config = load_sweep_config(CONFIG)
    every = np.arange(config.samples)
    impulse = draw_disturbances(config, every)["push.impulse"]
    index = every[np.any([(impulse >= lo) & (impulse <= hi) for lo, hi in BANDS], axis=0)]
    if args.limit:
        index = index[: args.limit]
    batch = scenarios(config, index)
    rows = []
    for seed in SEEDS:
        loop = dataclasses.replace(loop_config(config), seed=seed)
        log(f"seed {seed}: {index.size} rollouts, compiling and a first run")
        out = jax.block_until_ready(simulate_batch(batch, loop))
        times = []
        for _ in range(REPEATS):
            t0 = time.perf_counter()
            out = jax.block_until_ready(simulate_batch(batch, loop))
            times.append(time.perf_counter() - t0)
        s = jax.tree_util.tree_map(np.asarray, out.stats)
        rows.append(dict(seed=seed, survived=~s.fallen, iterations=float(s.iterations.sum() / max(s.solves.sum(), 1)),
                         failures=int(s.failures.sum()), times=np.asarray(times)))
    ref = rows[0]
    lines = [
        "# Seeds near the edge of recovery", "",
        f"Written by `{info['script']}` on {started} (total {time.perf_counter() - t_all:.0f} s), commit "
        f"`{info['git_commit']}` (git describe --always --dirty). Do not edit by hand.", "",
        _machine.machine_table(info), "",
        f"The {index.size} rollouts of `benchmarks/sweeps/trot_push.toml` (of {config.samples}) whose push impulse "
        f"lies in {' or '.join(f'[{lo:g}, {hi:g}]' for lo, hi in BANDS)} N s (any direction), near the sweep's "
        "J95, each run with every seed: the same draws, `simulate_batch` (solves one after another), float64, "
        f"this process pinned to one core; wall time of the compiled call, median and min–max of {REPEATS}. "
        f"*Differ from {ref['seed']}*: rollouts that survived with one seed and fell with the other.", "",
        f"| seed | survived | differ from {ref['seed']} (survived only with this seed / only with {ref['seed']}) "
        "| failed solves | iterations per solve | wall s median (min–max) |",
        "| --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        only_this = int(np.sum(r["survived"] & ~ref["survived"]))
        only_ref = int(np.sum(~r["survived"] & ref["survived"]))
        t = r["times"]
        lines.append(f"| `{r['seed']}` | {int(r['survived'].sum())} / {index.size} | {only_this + only_ref} "
                     f"({only_this} / {only_ref}) | {r['failures']} | {r['iterations']:.2f} | "
                     f"{np.median(t):.1f} ({t.min():.1f}–{t.max():.1f}) |")
    lines.append("")
    text = "\n".join(lines)
    if args.limit:
        print(text)
        return 0
    _machine.write_section(ROOT / "benchmarks" / "RESULTS.md", "seeds", text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
