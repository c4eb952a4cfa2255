"""End-to-end sweep benchmark: ``jaxmpc sweep`` on the shipped configs, as a user runs it.

Run from the repository root::

    python benchmarks/sweep.py                   # the trot push sweep at 10^3 and 10^4 rollouts, cold and warm
    python benchmarks/sweep.py --mismatch        # also the model-mismatch sweeps (trot and bound)
    python benchmarks/sweep.py --samples 1000 --out /tmp/sweeps   # a quick look, no RESULTS.md section

Each run is the command line itself (``python -m jaxmpc sweep CONFIG --out DIR
--processes P``) in a fresh process, timed from launch to exit: imports,
compilation, every chunk written, the report.  "Cold" runs start with an empty
compilation cache (``JAXMPC_CACHE_DIR`` a new folder), "warm" ones reuse it.
Peak memory is the largest resident set of any process of the run (getrusage
of a wrapper process's children, one wrapper per run).  Writes the ``sweep`` section of ``benchmarks/RESULTS.md``
and copies each full sweep's ``report.md`` figures under
``benchmarks/sweeps/results/``.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import shutil
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

TROT = ROOT / "benchmarks" / "sweeps" / "trot_push.toml"
MISMATCH = [ROOT / "benchmarks" / "sweeps" / "trot_mismatch.toml", ROOT / "benchmarks" / "sweeps" / "bound_mismatch.toml"]
RESULTS_DIR = ROOT / "benchmarks" / "sweeps" / "results"


def run(config: pathlib.Path, out: pathlib.Path, *, samples: int | None, processes: int, cache: str) -> dict:
    """One ``jaxmpc sweep`` from launch to exit in a fresh process tree."""
    cmd = [sys.executable, "-m", "jaxmpc", "sweep", str(config), "--out", str(out), "--processes", str(processes),
           "--no-progress"] + (["--samples", str(samples)] if samples else [])
    # A wrapper process per run, so that its children's peak resident set is this run's alone.
    wrapper = ("import resource, subprocess, sys; r = subprocess.run(sys.argv[1:]); "
               "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, file=sys.stderr); sys.exit(r.returncode)")
    t0 = time.perf_counter()
    res = subprocess.run([sys.executable, "-c", wrapper, *cmd], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                         text=True, env={**os.environ, "JAXMPC_CACHE_DIR": cache})
    wall = time.perf_counter() - t0
    if res.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{res.stderr[-3000:]}")
    peak = int(res.stderr.strip().splitlines()[-1])  # KiB (Linux), the largest process of the run
    with open(out / "summary.json") as fh:
        summary = json.load(fh)
    n = summary["rollouts"]
    duration = summary["config"]["duration"]
    return {"command": " ".join(["jaxmpc"] + cmd[3:]), "rollouts": n, "wall_s": wall, "rollouts_per_s": n / wall,
            "robot_s_per_s": n * duration / wall, "peak_rss_mib": peak / 1024.0, "summary": summary}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=None, help="one trot run of this many rollouts (no section)")
    ap.add_argument("--processes", type=int, default=2)
    ap.add_argument("--mismatch", action="store_true", help="also run the model-mismatch sweeps")
    ap.add_argument("--out", default=None, help="keep the sweep folders here")
    args = ap.parse_args(argv)
    import jax

    from benchmarks import _machine

    jax.config.update("jax_enable_x64", True)  # as the sweeps themselves run (the command's default), for the table

    started = time.strftime("%Y-%m-%d %H:%M:%S %Z")
    work = pathlib.Path(args.out or tempfile.mkdtemp(prefix="jaxmpc-sweep-bench-"))
    work.mkdir(parents=True, exist_ok=True)
    plan = ([(args.samples, "cold"), (args.samples, "warm")] if args.samples else
            [(1000, "cold"), (None, "cold"), (1000, "warm"), (None, "warm")])
    rows = []
    cache = None
    for k, (samples, state) in enumerate(plan):
        if state == "cold":
            cache = tempfile.mkdtemp(prefix="jaxmpc-cache-")  # an empty compilation cache
        out = work / f"trot_{samples or 'full'}_{state}_{k}"
        r = run(TROT, out, samples=samples, processes=args.processes, cache=cache)
        r.update(state=state, out=out)
        rows.append(r)
        print(f"{r['rollouts']} rollouts ({state}): {r['wall_s']:.1f} s, {r['robot_s_per_s']:.0f} robot-s/s, "
              f"peak {r['peak_rss_mib']:.0f} MiB", file=sys.stderr, flush=True)
    mismatch = []
    if args.mismatch:
        for config in MISMATCH:
            out = work / config.stem
            r = run(config, out, samples=None, processes=args.processes, cache=cache)
            r.update(state="warm" if mismatch else "cold (new gait)", out=out, config=config.name)
            mismatch.append(r)
            print(f"{config.name}: {r['wall_s']:.1f} s, survival {r['summary']['survival']['rate']:.1%}",
                  file=sys.stderr, flush=True)
    if args.samples:
        return 0
    info = _machine.machine_info()
    full = rows[-1]  # the warm full-size run
    lines = ["# Sweeps: `jaxmpc sweep` end to end", "",
             f"Written by `{info['script']}` on {started}, commit `{info['git_commit']}` (git describe --always "
             "--dirty). Do not edit by hand.", "",
             _machine.machine_table(info), "",
             f"The trot push sweep (`benchmarks/sweeps/trot_push.toml`: 1 m/s, 5 s rollouts, one push of 0–60 N s in "
             f"any ground-plane direction at a uniformly random time in 1–3 s), float64, {args.processes} worker "
             "processes pinned one per core (`--processes`), chunks of 256 rollouts. Wall time from launch to exit: "
             "imports, compilation, writing every chunk and the report. Cold: an empty compilation cache; warm: the "
             "cache the cold run before it filled.", "",
             "| rollouts | cache | wall (s) | rollouts/s | robot-s/s | peak memory per process (MiB) | survival [95 %] |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        s = r["summary"]["survival"]
        lines.append(f"| {r['rollouts']} | {r['state']} | {r['wall_s']:.1f} | {r['rollouts_per_s']:.1f} | "
                     f"{r['robot_s_per_s']:.0f} | {r['peak_rss_mib']:.0f} | {s['rate']:.1%} "
                     f"[{s['low']:.1%}, {s['high']:.1%}] |")
    command = full["command"].replace(str(work), "DIR").replace(str(ROOT) + os.sep, "")
    lines += ["", f"Command: `{command}`.", "",
              f"## Recovery region of the {full['rollouts']}-rollout trot sweep", "",
              "Largest impulse survived with probability ≥ 95 % per direction (logistic fit over the pushes "
              "within ±22.5°, 95 % bootstrap interval; `jaxmpc.write_sweep_report`):", "",
              "| direction | J95 (N s) | 95 % interval (N s) | pushes |", "| --- | --- | --- | --- |"]
    for name, j in full["summary"]["impulse_95"].items():
        fmt = lambda x: "> tried" if x is None else f"{x:.1f}"  # noqa: E731  (inf is written as null)
        lines.append(f"| {name} | {fmt(j['estimate'])} | {fmt(j['low'])} – {fmt(j['high'])} | {j['n']} |")
    RESULTS_DIR.mkdir(parents=True, exist_ok=True)
    for r in [full] + mismatch:
        dest = RESULTS_DIR / (r.get("config", "trot_push.toml").replace(".toml", ""))
        shutil.rmtree(dest, ignore_errors=True)
        shutil.copytree(r["out"] / "figures", dest / "figures")
        for name in ("report.md", "summary.json", "sweep.toml", "meta.json"):
            shutil.copy(r["out"] / name, dest / name)
    lines += ["", "Figures and report: `benchmarks/sweeps/results/trot_push/report.md`.", ""]
    if mismatch:
        lines += ["## Model mismatch", "",
                  "Truth mass ×0.8–1.2 and inertia ×0.7–1.3 against the controller's nominal model "
                  "(`benchmarks/sweeps/*_mismatch.toml`), 1 m/s, no push:", "",
                  "| config | rollouts | wall (s) | survival [95 %] | report |", "| --- | --- | --- | --- | --- |"]
        for r in mismatch:
            s = r["summary"]["survival"]
            lines.append(f"| `{r['config']}` | {r['rollouts']} | {r['wall_s']:.1f} | {s['rate']:.1%} "
                         f"[{s['low']:.1%}, {s['high']:.1%}] | `benchmarks/sweeps/results/"
                         f"{r['config'].replace('.toml', '')}/report.md` |")
        lines.append("")
    _machine.write_section(ROOT / "benchmarks" / "RESULTS.md", "sweep", "\n".join(lines))
    # The measured region, also in docs/sweeps.md (the same numbers, written by this script).
    start = lines.index(next(line for line in lines if line.startswith("## Recovery region")))
    region = [f"Measured by `benchmarks/sweep.py` on {started}, commit `{info['git_commit']}`; "
              f"{full['rollouts']} rollouts in {full['wall_s']:.0f} s ({args.processes} processes, warm cache).", ""]
    stop = lines.index(next(line for line in lines if line.startswith("Figures and report")))
    region += lines[start + 2:stop + 1]
    _machine.write_section(ROOT / "docs" / "sweeps.md", "sweep_region", "\n".join(region))
    return 0


if __name__ == "__main__":
    sys.exit(main())
