"""Solver benchmark of jaxmpc: latency, throughput, dtype, peers, convergence, scaling.

Run from the repository root::

    python benchmarks/solve.py            # full run, writes benchmarks/RESULTS.md
    python benchmarks/solve.py --quick    # smaller run, writes <tmp>/RESULTS_quick.md

Sections (SPEC §11; STYLE §6):

a. single-solve latency of ``jaxmpc.solve`` (jitted, one problem per
   call, every call a different problem), cold from the case-D seed and
   warm-started from the solution of a similar problem;
b. batched throughput (``lax.map``, chunked and whole-batch ``vmap``, two processes);
c. float32 (a subprocess with x64 off) beside float64;
d. IPOPT (one process; two processes pinned one per core) and SLSQP on the
   same problems, objectives and speed compared (jaxmpc and IPOPT on two pinned
   processes each, on the same problems: (b));
e. convergence over perturbed problems of five gaits, objectives against IPOPT;
f. cost per iteration against the horizon N;
g. the seeds of Table III (cases A–D) on the trot;
h. matmul peak GFLOP/s and the fraction the solver achieves;
i. the cost of one iteration's parts (trot, one problem at a time, one core).

Every section runs in its own subprocess with a time limit (the XLA CPU
runtime has been seen to wedge in ``block_until_ready`` on this machine; a
wedged section is killed, retried once and reported, and the rest goes on).
The results file is written entirely by this script: machine, versions,
dtype, batch sizes, thread settings and every table.  Progress lines with an
ETA go to stderr.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import pathlib
import subprocess
import sys
import tempfile
import time
import traceback

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

# ---------------------------------------------------------------------------
# Configuration
# ---------------------------------------------------------------------------

LATENCY_CONFIGS = [("trot", 2, 4), ("bound", 2, 4), ("rotary_gallop", 3, 4)]
STUDY_GAITS = ["trot", "bound", "pace", "pronk", "rotary_gallop"]
# Converged, everywhere in this script: the external KKT check of benchmarks/kkt.py (violation ≤ VIOL_TOL in SI
# units and scaled full-NLP stationarity ≤ STAT_TOL), applied identically to jaxmpc's and IPOPT's solutions.
VIOL_TOL = 1e-6
STAT_TOL = 1e-6
CONVERGED_MEANING = (f"passes the external KKT check (`benchmarks/kkt.py`, the same function for every solver): "
                     f"max violation of the full NLP ≤ {VIOL_TOL:g} (SI units) and its stationarity ≤ {STAT_TOL:g} "
                     "(least-squares multipliers, free for equalities and ≥ 0 for inequalities within 1e-4 of "
                     "their bound; ‖∇L‖∞ ÷ max(1, ‖∇f‖∞, ‖∇f(case-D seed)‖∞ / 100)); solver statuses are "
                     "reported separately")
AGREE_RTOL = 1e-5  # objective agreement target with IPOPT


@dataclasses.dataclass(frozen=True)
class Sizes:
    latency_n: int
    slsqp_n: int
    batches: tuple[int, ...]
    pool: int
    repeats: int
    study_n: int
    horizon_n: int
    horizons: tuple[int, ...]
    cases_n: int
    float32_n: int
    float32_batches: tuple[int, ...]
    peak_n: int
    section_timeout: float


FULL = Sizes(latency_n=120, slsqp_n=30, batches=(1, 16, 64, 256, 1024, 4096), pool=1024, repeats=5,
             study_n=1000, horizon_n=40, horizons=(2, 3, 4, 5, 6), cases_n=100, float32_n=100,
             float32_batches=(1, 16, 64, 256, 1024), peak_n=2048, section_timeout=5400.0)
QUICK = Sizes(latency_n=100, slsqp_n=5, batches=(1, 16, 64, 256), pool=256, repeats=3,
              study_n=30, horizon_n=10, horizons=(2, 3, 4, 5, 6), cases_n=20, float32_n=30,
              float32_batches=(1, 64), peak_n=2048, section_timeout=1800.0)
TINY = Sizes(latency_n=3, slsqp_n=2, batches=(1, 4), pool=4, repeats=1, study_n=4, horizon_n=2, horizons=(2,),
             cases_n=2, float32_n=2, float32_batches=(2,), peak_n=256, section_timeout=900.0)  # smoke test only


# ---------------------------------------------------------------------------
# Small utilities (no JAX)
# ---------------------------------------------------------------------------


class Progress:
    """Progress lines with elapsed time and ETA on stderr (at most ~2 per second)."""

    def __init__(self, label: str, total: int):
        self.label, self.total = label, max(int(total), 1)
        self.t0 = time.perf_counter()
        self.last = -1.0
        self.done = 0

    def step(self, k: int = 1, note: str = "") -> None:
        self.done += k
        now = time.perf_counter()
        if now - self.last < 0.5 and self.done < self.total:
            return
        self.last = now
        el = now - self.t0
        eta = el / self.done * (self.total - self.done) if self.done else float("nan")
        print(f"  [{self.label}] {self.done}/{self.total}  elapsed {_fmt_s(el)}  ETA {_fmt_s(eta)}"
              f"{'  ' + note if note else ''}", file=sys.stderr, flush=True)


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _fmt_s(s: float) -> str:
    if s is None or not math.isfinite(s):
        return "?"
    if s < 60:
        return f"{s:.1f}s"
    if s < 3600:
        return f"{s / 60:.1f}min"
    return f"{s / 3600:.2f}h"


def fmt(x, digits: int = 3) -> str:
    """Compact number formatting for tables."""
    if x is None:
        return "–"
    if isinstance(x, (bool, np.bool_)):
        return "yes" if x else "no"
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    x = float(x)
    if not math.isfinite(x):
        return str(x)
    if x == 0:
        return "0"
    a = abs(x)
    if 1e-3 <= a < 1e5:
        return f"{x:.{digits}g}" if a < 1 else f"{x:,.{max(digits - int(math.log10(a)) - 1, 0)}f}"
    return f"{x:.{max(digits - 1, 1)}e}"


def ms(x) -> str:
    """Seconds as milliseconds, 3 significant digits (no exponent)."""
    if x is None or not math.isfinite(float(x)):
        return "–"
    v = 1e3 * float(x)
    return f"{v:,.0f}" if abs(v) >= 100 else f"{v:.3g}"


def table(headers, rows) -> str:
    out = ["| " + " | ".join(headers) + " |", "|" + "|".join(" --- " for _ in headers) + "|"]
    out += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(out) + "\n"


def stats(values) -> dict:
    v = np.asarray([x for x in values if x is not None and np.isfinite(x)], dtype=float)
    if v.size == 0:
        return {"n": 0, "median": None, "p90": None, "min": None, "max": None, "mean": None, "std": None}
    return {"n": int(v.size), "median": float(np.median(v)), "p90": float(np.percentile(v, 90)),
            "min": float(v.min()), "max": float(v.max()), "mean": float(v.mean()), "std": float(v.std())}


def _json_default(o):
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.bool_):
        return bool(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def rel_diff(a, b) -> float:
    return (float(a) - float(b)) / max(abs(float(b)), 1e-12)


# ---------------------------------------------------------------------------
# JAX-side helpers (imported lazily so that spawned IPOPT workers stay light)
# ---------------------------------------------------------------------------


def _jax():
    import jax
    import jax.numpy as jnp

    import jaxmpc
    from jaxmpc import _batching, _condensed, _interior_point, _layout, _linalg, _rollout

    class S:  # the solver's layers, as the micro-benchmarks below use them
        Guess, SolverOptions, Status = jaxmpc.Guess, jaxmpc.SolverOptions, jaxmpc.Status
        solve, solve_problem, required_sizes = jaxmpc.solve, jaxmpc.solve_problem, jaxmpc.required_sizes
        map_batch = _batching.map_batch
        layout, encode, masks = _layout.layout, _layout.encode, _layout.masks
        cost_and_constraints, derivatives = _rollout.cost_and_constraints, _condensed.derivatives
        initial_state, step, proximal_weights = _interior_point.initial_state, _interior_point.step, \
            _interior_point.proximal_weights
        newton_matrices = _interior_point.newton_matrices
        factor = _linalg.factor

    return jax, jnp, jaxmpc, S


def n_phases_of(gait: str) -> int:
    _, _, jaxmpc, _ = _jax()
    return int(jaxmpc.gait_table(gait).n_phases)


def make_problems(gait: str, n: int, N: int, K: int, *, seed0: int, speed=(0.0, 2.0), yaw=(-1.0, 1.0),
                  label: str = "build"):
    """``n`` perturbed problems (every phase of the gait in turn, speeds and yaw rates drawn).

    Returns:
        (problems, meta): lists; meta rows are dicts (gait, speed, yaw_rate, phase, seed).
    """
    _, _, jaxmpc, _ = _jax()
    rng = np.random.default_rng(seed0)
    nph = n_phases_of(gait)
    problems, meta = [], []
    prog = Progress(f"{label} {gait}", n)
    for k in range(n):
        m = {"gait": gait, "speed": float(rng.uniform(*speed)), "yaw_rate": float(rng.uniform(*yaw)),
             "phase": int(k % nph), "seed": int(seed0 + k), "N": N, "K": K}
        problems.append(jaxmpc.scenario_problem(gait, m["speed"], m["yaw_rate"], m["phase"], seed=m["seed"],
                                                n_phases=N, divisions=K))
        meta.append(m)
        prog.step()
    return problems, meta


def similar_problem(problem, m: dict, rng):
    """The same gait, phase and command from a slightly different measured state."""
    _, _, jaxmpc, _ = _jax()
    x0 = np.asarray(problem.x0, dtype=np.float64).copy()
    x0[0:3] += rng.uniform(-0.005, 0.005, 3)
    x0[3:6] += rng.uniform(-0.02, 0.02, 3)
    x0[6:9] += rng.uniform(-0.05, 0.05, 3)
    x0[9:12] += rng.uniform(-0.05, 0.05, 3)
    cmd = np.asarray(problem.commands[0], dtype=np.float64)
    return jaxmpc.build_problem(x0, np.asarray(problem.footholds, np.float64), m["gait"], m["phase"], cmd,
                                yaw_d0=0.0, n_phases=m["N"], divisions=m["K"])


def stack(problems):
    jax, jnp, _, _ = _jax()
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *problems)


def sized_options(problems, **kw):
    _, _, _, S = _jax()
    slots, holds = S.required_sizes(stack(problems))
    return S.SolverOptions(max_slots=slots, max_footholds=holds, **kw)


def seed_init(problem, forces=True, footholds=True):
    _, _, jaxmpc, S = _jax()
    return S.Guess(*jaxmpc.seed_guess(problem, forces=forces, footholds=footholds))


_SOLVE_JIT = None


def solve_jit():
    global _SOLVE_JIT
    if _SOLVE_JIT is None:
        jax, _, _, S = _jax()
        _SOLVE_JIT = jax.jit(S.solve, static_argnames=("options",))
    return _SOLVE_JIT


def _fresh_solve_jit():
    """A new jit of ``solve`` around a new function object: its lowering and compilation hit no in-memory cache."""
    jax, _, _, S = _jax()

    def fresh(problem, options=None, init=None):
        return S.solve(problem, options=options, init=init)

    return jax.jit(fresh, static_argnames=("options",))


def compile_single(problem, options, init):
    """Lower and compile the single-problem solve on a fresh function (a real compile, never an
    in-memory cache hit; the persistent cache, if configured, is noted in the report); later
    ``timed_solve`` calls use that compiled function.  Returns (compile_s, flops estimate or None)."""
    global _SOLVE_JIT
    _SOLVE_JIT = _fresh_solve_jit()
    t0 = time.perf_counter()
    lowered = solve_jit().lower(problem, options=options, init=init)
    compiled = lowered.compile()
    compile_s = time.perf_counter() - t0
    return compile_s, _flops(compiled, lowered)


def _flops(compiled, lowered=None):
    """XLA's flop count of a compiled (else lowered) computation, or None (reason logged)."""
    for what, obj in (("compiled", compiled), ("lowered", lowered)):
        if obj is None:
            continue
        try:
            ca = obj.cost_analysis()
            if isinstance(ca, (list, tuple)):
                ca = ca[0] if ca else {}
            f = (ca or {}).get("flops")
            if f is not None and f > 0:
                return float(f)
            log(f"  (cost analysis of the {what} computation has no flop count: {f!r})")
        except Exception as err:  # noqa: BLE001  (cost analysis is optional)
            log(f"  (cost analysis of the {what} computation failed: {err!r})")
    return None


def timed_solve(problem, options, init):
    jax, _, _, _ = _jax()
    t0 = time.perf_counter()
    out = solve_jit()(problem, options=options, init=init)
    jax.block_until_ready(out)
    return time.perf_counter() - t0, out


def status_name(code: int) -> str:
    _, _, _, S = _jax()
    try:
        return S.Status(int(code)).name
    except ValueError:
        return str(int(code))


def solution_row(out, problem) -> dict:
    """One jaxmpc solve as a row; ``converged`` is the external KKT check (``kkt_*`` its figures)."""
    from benchmarks import kkt

    k = kkt.check(problem, np.asarray(out.X), np.asarray(out.U))
    return {"objective": float(out.objective), "iterations": int(out.iterations), "status": int(out.status),
            "violation": float(out.violation), "stationarity": float(out.stationarity),
            "kkt_violation": k.violation, "kkt_stationarity": k.stationarity, "converged": k.converged}


def kkt_converged(problems, Xs, Us) -> list[bool]:
    """The external KKT check of each member (problems a list or a stacked batch)."""
    from benchmarks import kkt

    return [k.converged for k in kkt.check_many(problems, np.asarray(Xs), np.asarray(Us))]


def ratio(a, b):
    return a / b if a is not None and b not in (None, 0) else None


def thread_count() -> int | None:
    try:
        return len(os.listdir("/proc/self/task"))
    except OSError:
        return None


# ---------------------------------------------------------------------------
# IPOPT helpers
# ---------------------------------------------------------------------------


def ipopt_available() -> bool:
    try:
        import casadi  # noqa: F401
    except ImportError:
        return False
    return True


def ipopt_sequential(problems, label, guesses=None, keep_solutions=False):
    from benchmarks import peers

    dicts = [peers.problem_arrays(p) for p in problems]
    for d in dicts:  # build every structure's NLP before any clock
        peers.ipopt_solver(d)
    peers.solve_ipopt(dicts[0])
    rows = []
    prog = Progress(label, len(dicts))
    sols = []
    for k, d in enumerate(dicts):
        r = peers.solve_ipopt(d, None if guesses is None else guesses[k])
        rows.append({"objective": r.objective, "iterations": r.iterations, "success": r.success,
                     "time_s": r.time_s, "ipopt_wall_s": r.solver_time_s, "violation": r.violation,
                     "message": r.message})
        sols.append((r.X, r.U))
        prog.step()
    _add_kkt(rows, problems, sols)
    if keep_solutions:
        for row, (X, U) in zip(rows, sols):
            row["_X"], row["_U"] = X, U
    return rows


def _add_kkt(rows, problems, sols) -> None:
    """Score peer solutions with the external KKT check (after the clocks): ``converged`` per row."""
    from benchmarks import kkt

    for row, p, (X, U) in zip(rows, problems, sols):
        k = kkt.check(p, X, U)
        row.update(converged=k.converged, kkt_violation=k.violation, kkt_stationarity=k.stationarity)


def usable_cores(processes: int) -> list[int]:
    cores = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else list(range(processes))
    return cores[:max(1, min(processes, len(cores)))]


def run_pinned(target, worker_args, ready_timeout: float, what: str):
    """Start one spawned process per ``worker_args`` entry, ``target(*args, conn)``; time them from "go".

    Each worker sends "ready" once set up (built, compiled), waits for "go",
    works and sends its result.  Returns ``(wall_s, results)``.
    """
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    workers = []
    for args in worker_args:
        parent, child = ctx.Pipe()
        proc = ctx.Process(target=target, args=(*args, child), daemon=True)
        proc.start()
        workers.append((proc, parent))
    for _, conn in workers:
        if not conn.poll(ready_timeout):
            raise RuntimeError(f"{what} worker did not get ready within {ready_timeout:.0f} s")
        assert conn.recv() == "ready"
    t0 = time.perf_counter()
    for _, conn in workers:
        conn.send("go")
    results = [conn.recv() for _, conn in workers]
    wall = time.perf_counter() - t0
    for proc, _ in workers:
        proc.join(30)
    return wall, results


def ipopt_parallel(problems, label, processes: int = 2, repeats: int = 1):
    """IPOPT in ``processes`` spawned workers, each pinned to one core (as ``run_pinned``/``usable_cores`` pin
    jaxmpc's workers), member k to worker k mod processes; each worker solves its share ``repeats`` times.

    Returns:
        ``(wall_s per pass, worker walls per pass, rows)``; rows of the last pass, scored by the external
        KKT check (``converged``).
    """
    from benchmarks import peers

    cores = usable_cores(processes)
    processes = len(cores)
    dicts = [peers.problem_arrays(p) for p in problems]
    log(f"  [{label}] starting {processes} pinned IPOPT workers on cores {cores}")
    wall, results = run_pinned(peers.ipopt_worker_repeats,
                               [(cores[i], dicts[i::processes], repeats) for i in range(processes)],
                               600, "IPOPT")
    rows, sols = [None] * len(dicts), [None] * len(dicts)
    for i, (_, chunk_rows) in enumerate(results):
        for j, (obj, it, ok, t, X, U) in enumerate(chunk_rows):
            rows[i + j * processes] = {"objective": obj, "iterations": it, "success": ok, "time_s": t}
            sols[i + j * processes] = (X, U)
    _add_kkt(rows, problems, sols)
    for row, (X, U) in zip(rows, sols):
        row["_X"], row["_U"] = X, U  # for cross-starts; dropped before results are stored
    return wall / repeats, [r[0] / repeats for r in results], rows


# ---------------------------------------------------------------------------
# Sections (each runs in a child process and returns {"parts": {...}, "data": {...}})
# ---------------------------------------------------------------------------


def sec_latency(sz: Sizes, gait: str, N: int, K: int) -> dict:
    """(a) single-solve latency, cold and warm; (d) IPOPT and SLSQP on the same problems."""
    jax, _, _, S = _jax()
    label = f"{gait} N={N} K={K}"
    problems, meta = make_problems(gait, sz.latency_n, N, K, seed0=1000, label=f"latency {label}")
    rng = np.random.default_rng(7)
    similar = [similar_problem(p, m, rng) for p, m in zip(problems, meta)]
    options = sized_options(problems + similar)
    inits = [seed_init(p) for p in problems]
    log(f"  [latency {label}] compiling (slots {options.max_slots}, footholds {options.max_footholds})")
    compile_s, flops = compile_single(problems[0], options, inits[0])
    timed_solve(problems[0], options, inits[0])  # first call after compile
    cold, sols = [], []
    prog = Progress(f"latency {label} cold", len(problems))
    for p, g in zip(problems, inits):
        t, out = timed_solve(p, options, g)
        cold.append(dict(solution_row(out, p), time_s=t))
        sols.append(out)
        prog.step()
    # The same cold solves again, each call as soon as the last returns (the rows are checked after
    # all of them): no other work between calls, as a loop of single solves runs.
    times, outs = [], []
    for p, g in zip(problems, inits):
        t, out = timed_solve(p, options, g)
        times.append(t)
        outs.append(out)
    back_to_back = [dict(solution_row(out, p), time_s=t) for out, p, t in zip(outs, problems, times)]
    warm, cold_sim = [], []
    prog = Progress(f"latency {label} warm", len(problems))
    for out, ps in zip(sols, similar):
        t, o = timed_solve(ps, options, S.Guess(out.X, out.U))
        warm.append(dict(solution_row(o, ps), time_s=t))
        t, o = timed_solve(ps, options, seed_init(ps))
        cold_sim.append(dict(solution_row(o, ps), time_s=t))
        prog.step()
    data = {"label": label, "gait": gait, "N": N, "K": K, "T": N * K, "n": len(problems),
            "slots": options.max_slots, "footholds": options.max_footholds, "compile_s": compile_s,
            "flops_body": flops, "threads": thread_count(), "cold": cold, "warm": warm, "cold_similar": cold_sim,
            "back_to_back": back_to_back}
    parts = {"a": _latency_md(data)}
    # (d) peers on the same problems
    try:
        parts["d"], data["peers"] = _peers_block(problems, cold, label, sz)
    except Exception:  # noqa: BLE001
        parts["d"] = f"#### {label}\n\nPeer comparison failed:\n\n```\n{traceback.format_exc()}```\n"
    return {"parts": parts, "data": data}


def _latency_md(d: dict) -> str:
    rows = []
    for name, runs in (("cold (case-D seed)", d["cold"]),
                       ("cold, back to back (the same solves, no work between calls)", d.get("back_to_back", [])),
                       ("cold, similar problems", d["cold_similar"]),
                       ("warm (previous solution of a similar problem)", d["warm"])):
        if not runs:
            continue
        t = stats([r["time_s"] for r in runs])
        it = stats([r["iterations"] for r in runs])
        conv = sum(r["converged"] for r in runs)
        rows.append([name, len(runs), ms(t["median"]), ms(t["p90"]), ms(t["min"]), ms(t["max"]),
                     fmt(it["median"]), fmt(it["mean"]), f"{conv}/{len(runs)}"])
    hdr = ["start", "solves", "median ms", "p90 ms", "min ms", "max ms", "median iters", "mean iters", "converged"]
    statuses = _status_counts(d["cold"])
    return (f"#### {d['label']} (T = {d['T']}, slots S = {d['slots']}, footholds P = {d['footholds']})\n\n"
            f"Compile (lower + compile, excluded below): **{d['compile_s']:.1f} s**. "
            f"Threads in the process: {d['threads']}.\n\n" + table(hdr, rows)
            + f"\nCold-start status counts: {statuses}.\n\n")


def _status_counts(runs) -> str:
    counts: dict[str, int] = {}
    for r in runs:
        counts[status_name(r["status"])] = counts.get(status_name(r["status"]), 0) + 1
    return ", ".join(f"{k} {v}" for k, v in sorted(counts.items()))


def _peers_block(problems, cold, label, sz: Sizes):
    from benchmarks import peers

    data: dict = {}
    lines = [f"#### {label}\n"]
    if not ipopt_available():
        return f"#### {label}\n\ncasadi is not installed: IPOPT comparison skipped.\n\n", data
    ip = ipopt_sequential(problems, f"ipopt {label}")
    data["ipopt"] = ip
    try:
        wall2, walls2, rows2 = ipopt_parallel(problems, f"ipopt2 {label}")
        for r in rows2:
            r.pop("_X", None), r.pop("_U", None)
        data["ipopt2"] = {"wall_s": wall2, "worker_wall_s": walls2}
    except Exception:  # noqa: BLE001
        wall2, rows2 = None, None
        lines.append(f"Two-process IPOPT failed: `{traceback.format_exc().splitlines()[-1]}`\n")
    # SLSQP on a subset
    m = min(sz.slsqp_n, len(problems))
    sl, sl_sols = [], []
    prog = Progress(f"slsqp {label}", m)
    for p in problems[:m]:
        r = peers.solve_slsqp(p)
        sl.append({"objective": r.objective, "iterations": r.iterations, "success": r.success, "time_s": r.time_s,
                   "violation": r.violation})
        sl_sols.append((r.X, r.U))
        prog.step()
    _add_kkt(sl, problems[:m], sl_sols)
    data["slsqp"] = sl
    n = len(problems)

    def rate(runs):  # throughput, one definition everywhere: solves ÷ their summed wall time
        tot = sum(r["time_s"] for r in runs)
        return len(runs) / tot if runs and tot > 0 else None

    def med(runs):
        return stats([r["time_s"] for r in runs])["median"]

    def conv(runs):
        return f"{sum(r['converged'] for r in runs)}/{len(runs)}"

    jx, jx_m = cold, cold[:m]
    jx_rate, ip_rate = rate(jx), rate(ip)
    ip2_rate = n / wall2 if wall2 else None
    jx_t, ip_t, sl_t = (stats([r["time_s"] for r in x]) for x in (jx, ip, sl))
    ip_w = stats([r["ipopt_wall_s"] for r in ip])
    rows = [["jaxmpc (jit, 1 problem/call; XLA may use both cores)", n, 1, ms(jx_t["median"]), ms(jx_t["p90"]),
             fmt(stats([r["iterations"] for r in jx])["mean"]), fmt(jx_rate), conv(jx), "1", "1"],
            ["IPOPT (solver call)", n, 1, ms(ip_t["median"]), ms(ip_t["p90"]),
             fmt(stats([r["iterations"] for r in ip])["mean"]), fmt(ip_rate), conv(ip),
             fmt(ratio(ip_t["median"], jx_t["median"])), fmt(ratio(jx_rate, ip_rate))],
            ["IPOPT, its own t_wall_total", n, 1, ms(ip_w["median"]), ms(ip_w["p90"]), "", "", "", "", ""],
            ["IPOPT, pinned one per core (jaxmpc's like-for-like two-process figure: (b))", n, 2, "", "", "",
             fmt(ip2_rate) if wall2 else "failed",
             conv(rows2) if rows2 else "", "", (fmt(ratio(jx_rate, ip2_rate)) + " (jaxmpc 1 process)") if ip2_rate else ""],
            [f"SLSQP (first {m} problems; ratios against jaxmpc on the same {m})", m, 1, ms(sl_t["median"]),
             ms(sl_t["p90"]), fmt(stats([r["iterations"] for r in sl])["mean"]), fmt(rate(sl)), conv(sl),
             fmt(ratio(sl_t["median"], med(jx_m))) if sl else "", fmt(ratio(rate(jx_m), rate(sl))) if sl else ""]]
    lines.append(table(["solver", "solves", "processes", "median ms", "p90 ms", "mean iters",
                        "solves/s (solves ÷ summed solve time; 2 processes: solves ÷ wall)",
                        "converged (KKT check)", "jaxmpc speed-up: median time ratio",
                        "jaxmpc speed-up: solves/s ratio"], rows))
    lines.append("\nSpeed-ups: the median-time column divides medians by medians, the solves/s column rates by "
                 "rates, both rates defined as solves ÷ total wall time (a mean); no column mixes the two.\n")
    # objective agreement
    both = [(c, i) for c, i in zip(cold, ip) if c["converged"] and i["converged"]]
    rel = [rel_diff(c["objective"], i["objective"]) for c, i in both]
    agree = sum(abs(x) <= AGREE_RTOL for x in rel)
    lower = [x for x in rel if x < -AGREE_RTOL]
    higher = [x for x in rel if x > AGREE_RTOL]
    lines.append(f"\nObjectives: IPOPT converged on {conv(ip)}, jaxmpc on {conv(cold)} (KKT check); where both did "
                 f"({len(both)}): |rel. diff| median {fmt(np.median(np.abs(rel)) if rel else None)}, max "
                 f"{fmt(np.max(np.abs(rel)) if rel else None)}; agree to {AGREE_RTOL:g}: {agree}; "
                 f"jaxmpc lower: {len(lower)}; jaxmpc higher: {len(higher)}"
                 + (f" (by at most {fmt(max(higher))} relative)" if higher else "") + ".\n")
    sl_rel = [rel_diff(s_["objective"], i["objective"]) for s_, i in zip(sl, ip) if s_["converged"] and i["converged"]]
    lines.append(f"SLSQP vs IPOPT: converged {conv(sl)} (KKT check); |rel. diff| median "
                 f"{fmt(np.median(np.abs(sl_rel)) if sl_rel else None)}, max "
                 f"{fmt(np.max(np.abs(sl_rel)) if sl_rel else None)}.\n")
    if rows2 is not None:
        d2 = [abs(rel_diff(a["objective"], b["objective"])) for a, b in zip(rows2, ip)]
        lines.append(f"Two-process IPOPT objectives equal the one-process ones to {fmt(max(d2))} (relative).\n")
    data["summary"] = {"jaxmpc_median_s": jx_t["median"], "ipopt_median_s": ip_t["median"],
                       "jaxmpc_solves_per_s": jx_rate, "ipopt_solves_per_s": ip_rate,
                       "ipopt2_solves_per_s": ip2_rate, "slsqp_median_s": sl_t["median"]}
    log(f"  [{label}] jaxmpc vs IPOPT (one process each): median time ratio "
        f"{fmt(ratio(ip_t['median'], jx_t['median']))}, solves/s ratio {fmt(ratio(jx_rate, ip_rate))}")
    return "\n".join(lines) + "\n", data


def _repeats(sz: Sizes, batch: int) -> int:
    """Timed repeats of a batch: fewer for the largest batches (each call takes tens of seconds)."""
    return sz.repeats if batch <= 256 else min(sz.repeats, 3 if batch <= 1024 else 1)


def time_single_solves(problems, options, label: str):
    """Compile on the first problem, then time one cold (case-D seed) solve per problem.

    Returns:
        ``(compile_s, flops, runs)``: compile time, XLA's flop estimate and one
        ``solution_row`` dict with ``time_s`` per problem.
    """
    inits = [seed_init(p) for p in problems]
    compile_s, flops = compile_single(problems[0], options, inits[0])
    timed_solve(problems[0], options, inits[0])
    runs = []
    prog = Progress(label, len(problems))
    for p, g in zip(problems, inits):
        t, out = timed_solve(p, options, g)
        runs.append(dict(solution_row(out, p), time_s=t))
        prog.step()
    return compile_s, flops, runs


def _batch_solver(options, chunk):
    """jit of the batched solve: ``chunk`` members vmapped at a time (``None``: the whole batch)."""
    jax, _, _, S = _jax()
    if chunk is None:
        return jax.jit(jax.vmap(lambda p, g: S.solve(p, options, g)))
    return jax.jit(lambda P, G: S.map_batch(lambda a: S.solve(a[0], options, a[1]), (P, G), chunk))


def _batch_inputs(problems, B):
    jax, _, jaxmpc, S = _jax()
    P = stack([problems[k % len(problems)] for k in range(B)])
    return P, jax.vmap(lambda p: S.Guess(*jaxmpc.seed_guess(p)))(P)


def _throughput_worker(core, gait, N, K, pool_n, indices, reps, conn):
    """One pinned process of the two-process throughput run: build, compile, report ready, time on "go"."""
    os.environ["OPENBLAS_NUM_THREADS"] = "1"
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {core})
    import jax

    jax.config.update("jax_enable_x64", True)
    problems, _ = make_problems(gait, pool_n, N, K, seed0=5000, label=f"worker {core}")
    options = sized_options(problems)
    P, G = _batch_inputs([problems[k] for k in indices], len(indices))
    fn = _batch_solver(options, 1)
    jax.block_until_ready(fn(P, G))
    conn.send("ready")
    assert conn.recv() == "go"
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(P, G))
        times.append(time.perf_counter() - t0)
    conn.send((times, np.asarray(out.X), np.asarray(out.U)))


def throughput_two_processes(gait, N, K, pool_n, B, reps, problems, processes=2):
    """``B`` solves (member k: pool problem k mod pool_n, to worker k mod processes) split over ``processes``
    pinned processes (one per core).

    Returns:
        ``(wall per batch (mean of reps), converged by the external KKT check, processes)``.
    """
    cores = usable_cores(processes)
    args = [(cores[i], gait, N, K, pool_n, [k % pool_n for k in range(i, B, len(cores))], reps)
            for i in range(len(cores))]
    wall, results = run_pinned(_throughput_worker, args, 1800, "throughput")
    conv = 0
    for (_, X, U), a in zip(results, args):
        conv += sum(kkt_converged([problems[k] for k in a[5]], X, U))
    return wall / reps, conv, len(cores)


# Batches above this are not run vmapped, whole or in chunks of 8: slower than lax.map at every batch
# measured (16–256), and minutes per call at 1024 and above.
_VMAP_MAX_BATCH = 64


def sec_throughput(sz: Sizes, gait: str, N: int, K: int) -> dict:
    """(b) batched throughput: members one after another (``lax.map``), in chunks of 8, and all vmapped."""
    jax, _, _, S = _jax()
    label = f"{gait} N={N} K={K}"
    pool_n = min(sz.pool, max(sz.batches))
    problems, _ = make_problems(gait, pool_n, N, K, seed0=5000, label=f"throughput {label}")
    options = sized_options(problems)
    modes = [("lax.map, chunk 1", 1), ("lax.map, chunks of 8 vmapped", 8), ("vmap whole batch", None)]
    rows, data_rows = [], []
    for B in sz.batches:
        P, G = _batch_inputs(problems, B)
        for mode, chunk in modes:
            if chunk != 1 and B > _VMAP_MAX_BATCH:
                rows.append([B, mode, "", "not run", "", "", "", "", ""])
                continue
            if chunk == 8 and B < 16:
                continue
            try:
                fn = _batch_solver(options, chunk)
                log(f"  [throughput {label}] batch {B}, {mode}: compiling")
                t0 = time.perf_counter()
                lowered = fn.lower(P, G)
                compiled = lowered.compile()
                compile_s = time.perf_counter() - t0
                flops = _flops(compiled, lowered)
                out = jax.block_until_ready(compiled(P, G))
                times = []
                reps = _repeats(sz, B)
                prog = Progress(f"throughput {label} batch {B} {mode}", reps)
                for _ in range(reps):
                    t0 = time.perf_counter()
                    out = jax.block_until_ready(compiled(P, G))
                    times.append(time.perf_counter() - t0)
                    prog.step()
                it = np.asarray(out.iterations)
                conv = np.asarray(kkt_converged([problems[k % pool_n] for k in range(B)], out.X, out.U))
                thr = [B / t for t in times]
                r = {"batch": B, "mode": mode, "chunk": chunk, "compile_s": compile_s, "times": times,
                     "solves_per_s_median": float(np.median(thr)), "solves_per_s_min": float(min(thr)),
                     "solves_per_s_max": float(max(thr)), "max_iterations": int(it.max()),
                     "mean_iterations": float(it.mean()), "converged": int(conv.sum()), "flops_body": flops,
                     "distinct": min(B, pool_n), "processes": 1}
                data_rows.append(r)
                rows.append([B, mode, f"{compile_s:.1f}", ms(np.median(times)), fmt(r["solves_per_s_median"]),
                             f"{fmt(r['solves_per_s_min'])}–{fmt(r['solves_per_s_max'])}", r["max_iterations"],
                             fmt(r["mean_iterations"]), f"{r['converged']}/{B}"])
            except Exception:  # noqa: BLE001
                rows.append([B, mode, "", "failed", traceback.format_exc().splitlines()[-1][:120], "", "", "", ""])
    B2 = max(b for b in sz.batches if b <= pool_n)
    reps = _repeats(sz, B2)
    jx2 = ip2 = None
    try:
        log(f"  [throughput {label}] batch {B2} on two pinned processes (lax.map each)")
        wall, conv, procs = throughput_two_processes(gait, N, K, pool_n, B2, reps, problems)
        jx2 = B2 / wall
        r = {"batch": B2, "mode": f"{procs} processes, lax.map each", "chunk": 1, "solves_per_s_median": jx2,
             "converged": conv, "processes": procs, "wall_per_batch_s": wall, "reps": reps}
        data_rows.append(r)
        rows.append([B2, f"jaxmpc, {r['mode']}", "", ms(wall), fmt(jx2), f"(mean of {reps})", "", "",
                     f"{conv}/{B2}"])
    except Exception:  # noqa: BLE001
        rows.append([B2, "jaxmpc, 2 processes", "", "failed", traceback.format_exc().splitlines()[-1][:120], "", "",
                     "", ""])
    ipopt_line = ""
    if ipopt_available():
        try:  # IPOPT on the same B2 problems, same split, same pinning, same repeats
            log(f"  [throughput {label}] IPOPT, the same {B2} problems on two pinned processes")
            same = [problems[k % pool_n] for k in range(B2)]
            wall_i, _, rows_i = ipopt_parallel(same, f"throughput {label} ipopt2", 2, reps)
            ip2 = B2 / wall_i
            conv_i = sum(r_["converged"] for r_ in rows_i)
            data_rows.append({"batch": B2, "mode": "IPOPT, 2 processes", "solves_per_s_median": ip2,
                              "converged": conv_i, "processes": 2, "wall_per_batch_s": wall_i, "reps": reps,
                              "peer": True})
            rows.append([B2, "IPOPT, 2 processes pinned as jaxmpc's, one problem after another", "", ms(wall_i),
                         fmt(ip2), f"(mean of {reps})", "", fmt(float(np.mean([r_["iterations"] for r_ in rows_i]))),
                         f"{conv_i}/{B2}"])
            ipopt_line = (f"\n**Two processes, same problems: jaxmpc {fmt(jx2)} solves/s ÷ IPOPT {fmt(ip2)} "
                          f"solves/s = {fmt(ratio(jx2, ip2))}×** (both: the same {B2} problems, member k on the "
                          f"process k mod 2, each process pinned to its own core, wall time from one start signal "
                          f"to the last result, mean of {reps} passes).\n" if jx2 else "")
            log(f"  [throughput {label}] two processes: jaxmpc / IPOPT = {fmt(ratio(jx2, ip2))}")
        except Exception:  # noqa: BLE001
            rows.append([B2, "IPOPT, 2 processes", "", "failed", traceback.format_exc().splitlines()[-1][:120], "",
                         "", "", ""])
    md = (f"#### {label} (slots S = {options.max_slots}, footholds P = {options.max_footholds}; "
          f"timed repeats per batch: {', '.join(f'{b}: {_repeats(sz, b)}' for b in sz.batches)})\n\n"
          + table(["batch", "mode", "compile s", "median ms / batch", "solves/s (median)",
                   "solves/s (min–max)", "iterations (slowest member)", "mean iterations",
                   "converged (KKT check)"], rows)
          + ipopt_line + "\n")
    return {"parts": {"b": md}, "data": {"label": label, "rows": data_rows, "threads": thread_count(),
                                         "two_process_ratio": ratio(jx2, ip2)}}


def sec_float32(sz: Sizes) -> dict:
    """(c) float32 in this (x64-off) process: latency, throughput, convergence and accuracy vs IPOPT."""
    jax, jnp, _, S = _jax()
    assert not jax.config.jax_enable_x64
    parts, data = [], {}
    configs = LATENCY_CONFIGS if sz is FULL else LATENCY_CONFIGS[:1]
    for gait, N, K in configs:
        label = f"{gait} N={N} K={K}"
        problems, _ = make_problems(gait, sz.float32_n, N, K, seed0=1000, label=f"float32 {label}")
        assert problems[0].x0.dtype == jnp.float32
        options = sized_options(problems)
        compile_s, _, runs = time_single_solves(problems, options, f"float32 latency {label}")
        t = stats([r["time_s"] for r in runs])
        it = stats([r["iterations"] for r in runs])
        per_it = stats([r["time_s"] / (r["iterations"] + 1) for r in runs])
        acc = ""
        if ipopt_available():
            ip = ipopt_sequential(problems, f"float32 ipopt {label}")
            rel = [abs(rel_diff(r["objective"], i["objective"])) for r, i in zip(runs, ip)
                   if i["converged"] and np.isfinite(r["objective"])]
            acc = (f" Objective vs IPOPT (float64) where IPOPT converged (KKT check, "
                   f"{sum(i['converged'] for i in ip)}/{len(ip)}): |rel. diff| median "
                   f"{fmt(np.median(rel) if rel else None)}, 90th pct "
                   f"{fmt(np.percentile(rel, 90) if rel else None)}.")
        thr_rows = []
        for B in sz.float32_batches:
            try:
                sel = [problems[k % len(problems)] for k in range(B)]
                P = stack(sel)
                G = jax.vmap(lambda p: S.Guess(*_jax()[2].seed_guess(p)))(P)
                batched = _batch_solver(options, None)  # a new function object: a real compile, timed
                t0 = time.perf_counter()
                compiled = batched.lower(P, G).compile()
                b_compile = time.perf_counter() - t0
                out = jax.block_until_ready(compiled(P, G))
                times = []
                for _ in range(_repeats(sz, B)):
                    t0 = time.perf_counter()
                    jax.block_until_ready(compiled(P, G))
                    times.append(time.perf_counter() - t0)
                conv = sum(kkt_converged(sel, out.X, out.U))
                n_ok = int(np.sum(np.asarray(out.status) == 0))
                thr_rows.append([B, "vmap whole batch", f"{b_compile:.1f}", ms(np.median(times)),
                                 fmt(B / np.median(times)), f"{fmt(B / max(times))}–{fmt(B / min(times))}",
                                 int(np.asarray(out.iterations).max()), f"{n_ok}/{B}", f"{conv}/{B}"])
            except Exception:  # noqa: BLE001
                thr_rows.append([B, "vmap whole batch", "", "failed", traceback.format_exc().splitlines()[-1][:120],
                                 "", "", "", ""])
        data[label] = {"runs": runs, "compile_s": compile_s}
        parts.append(
            f"#### float32, {label}\n\nCompile (single solve: lower + compile of a new function object) {compile_s:.1f} s. {len(runs)} single solves: median "
            f"{ms(t['median'])} ms (p90 {ms(t['p90'])} ms), iterations mean {fmt(it['mean'])}, "
            f"time per Newton step median {ms(per_it['median'])} ms; converged (KKT check at {VIOL_TOL:g}, "
            f"evaluated in float64) {sum(r['converged'] for r in runs)}/{len(runs)}; statuses (float32 "
            f"tolerances): {_status_counts(runs)}; median external stationarity "
            f"{fmt(stats([r['kkt_stationarity'] for r in runs])['median'])}, median violation "
            f"{fmt(stats([r['kkt_violation'] for r in runs])['median'])}.{acc}\n\n"
            "Batches: the whole batch vmapped (`jax.jit(jax.vmap(solve))`, one call; every member runs until the "
            "slowest stops). Compile: `lower(...).compile()` of a new function object, timed.\n\n"
            + table(["batch", "batching", "compile s", "median ms / batch", "solves/s (median)", "solves/s (min–max)",
                     "iterations (slowest member)", "status SUCCESS (float32 tolerances)",
                     "converged (KKT check, 1e-6)"], thr_rows) + "\n")
    return {"parts": {"c": "\n".join(parts)}, "data": data}


def sec_convergence(sz: Sizes, gait: str) -> dict:
    """(e) convergence over perturbed problems of one gait, objectives against IPOPT."""
    jax, jnp, jaxmpc, S = _jax()
    N = jaxmpc.get_gait(gait).n_phases
    K = 4
    rng = np.random.default_rng(11 + STUDY_GAITS.index(gait))
    nph = n_phases_of(gait)
    problems, meta = [], []
    prog = Progress(f"convergence {gait} build", sz.study_n)
    for k in range(sz.study_n):
        m = {"gait": gait, "speed": float(rng.uniform(0.0, 2.5)), "yaw_rate": float(rng.uniform(-1.5, 1.5)),
             "phase": int(rng.integers(nph)), "seed": 20000 + k}
        problems.append(jaxmpc.scenario_problem(gait, m["speed"], m["yaw_rate"], m["phase"], seed=m["seed"],
                                                n_phases=N, divisions=K))
        meta.append(m)
        prog.step()
    log(f"  [convergence {gait}] solve_problem on a batch of {len(problems)} (compiles first)")
    t0 = time.perf_counter()
    sol = S.solve_problem(stack(problems))
    jax.block_until_ready(sol)
    batch_s = time.perf_counter() - t0
    from benchmarks import kkt

    rows = []
    checks = kkt.check_many(problems, np.asarray(sol.X), np.asarray(sol.U))
    for k in range(len(problems)):
        rows.append({"objective": float(sol.objective[k]), "iterations": int(sol.iterations[k]),
                     "status": int(sol.status[k]), "violation": checks[k].violation,
                     "stationarity": checks[k].stationarity, "converged": checks[k].converged})
    ip = None
    if ipopt_available():
        try:
            _, _, ip = ipopt_parallel(problems, f"convergence {gait} ipopt")
        except Exception:  # noqa: BLE001
            ip = ipopt_sequential(problems, f"convergence {gait} ipopt", keep_solutions=True)
    n = len(problems)
    conv = sum(r["converged"] for r in rows)
    line = {"gait": gait, "N": N, "n": n, "converged": conv, "batch_s": batch_s,
            "status": _status_counts(rows), "mean_iters": float(np.mean([r["iterations"] for r in rows]))}
    fails = []
    rel = [None] * n
    if ip is not None:
        rel = [rel_diff(r["objective"], i["objective"]) if (r["converged"] and i["converged"]) else None
               for r, i in zip(rows, ip)]
        higher = [x for x in rel if x is not None and x > AGREE_RTOL]
        line.update(ipopt_converged=sum(i["converged"] for i in ip),
                    ipopt_status_ok=sum(bool(i["success"]) for i in ip),
                    agree=sum(1 for x in rel if x is not None and abs(x) <= AGREE_RTOL),
                    lower=sum(1 for x in rel if x is not None and x < -AGREE_RTOL),
                    higher=len(higher), higher_max=max(higher) if higher else None,
                    both=sum(1 for x in rel if x is not None))
    stays_both = sosc_both = 0
    for k, (r, m) in enumerate(zip(rows, meta)):
        x = rel[k]
        differs = x is not None and abs(x) > AGREE_RTOL
        from_ours = from_ipopt = sosc_txt = "–"
        if differs:
            # Start each solver at the other's solution and report whether it stays there (objective unchanged
            # to AGREE_RTOL, converged by the KKT check); then the second-order check at both points.
            from benchmarks import peers

            Xj, Uj = np.asarray(sol.X[k]), np.asarray(sol.U[k])
            Xi, Ui = ip[k]["_X"], ip[k]["_U"]
            a = peers.solve_ipopt(problems[k], (Xj, Uj))
            a_conv = kkt.check(problems[k], a.X, a.U).converged
            b = S.solve_problem(problems[k], init=S.Guess(jnp.asarray(Xi), jnp.asarray(Ui)))
            b_conv = kkt.check(problems[k], np.asarray(b.X), np.asarray(b.U)).converged
            stays_a = a_conv and abs(rel_diff(r["objective"], a.objective)) <= AGREE_RTOL
            stays_b = b_conv and abs(rel_diff(float(b.objective), ip[k]["objective"])) <= AGREE_RTOL
            stays_both += int(stays_a and stays_b)
            so_j, so_i = kkt.second_order(problems[k], Xj, Uj), kkt.second_order(problems[k], Xi, Ui)
            sosc_both += int(so_j.ok and so_i.ok)
            from_ours = f"{fmt(a.objective, 6)} ({'stays' if stays_a else 'moves'})"
            from_ipopt = f"{fmt(float(b.objective), 6)} ({'stays' if stays_b else 'moves'})"
            sosc_txt = f"{fmt(so_j.min_eig)} / {fmt(so_i.min_eig)}"
        if not r["converged"] or differs:
            fails.append([m["phase"], fmt(m["speed"]), fmt(m["yaw_rate"]), m["seed"], status_name(r["status"]),
                          r["iterations"], fmt(r["violation"]), fmt(r["stationarity"]), fmt(r["objective"], 6),
                          fmt(ip[k]["objective"], 6) if ip is not None else "–",
                          (("yes" if ip[k]["converged"] else "no") if ip is not None else "–"),
                          fmt(x) if x is not None else "–", from_ours, from_ipopt, sosc_txt])
    if ip is not None:
        line["stays_both"] = stays_both
        line["sosc_both"] = sosc_both
        for i in ip:
            i.pop("_X", None), i.pop("_U", None)
    md = ""
    if fails:
        md = (f"<details><summary>{gait}: {len(fails)} problems not converged (KKT check) or with objectives "
              f"differing from IPOPT's (scenario_problem(\"{gait}\", speed, yaw_rate, phase, seed), N={N}, "
              f"K={K})</summary>\n\n"
              + table(["phase", "speed", "yaw rate", "seed", "status", "iters", "violation (KKT check)",
                       "stationarity (KKT check)", "objective", "IPOPT objective", "IPOPT converged (KKT check)",
                       "rel. diff", "IPOPT started at jaxmpc's point", "jaxmpc started at IPOPT's point",
                       "reduced-Hessian min eig. (rel.), jaxmpc / IPOPT point"], fails) + "\n</details>\n\n")
    return {"parts": {"e_fail": md}, "data": {"line": line}}


def sec_horizon(sz: Sizes) -> dict:
    """(f) cost per iteration against the horizon N (trot, K = 4)."""
    rows, data = [], []
    for N in sz.horizons:
        try:
            problems, _ = make_problems("trot", sz.horizon_n, N, 4, seed0=3000 + N, label=f"horizon N={N}")
            options = sized_options(problems)
            log(f"  [horizon N={N}] compiling")
            compile_s, flops, runs = time_single_solves(problems, options, f"horizon N={N}")
            t = stats([r["time_s"] for r in runs])
            per = stats([r["time_s"] / (r["iterations"] + 1) for r in runs])
            nvar = 3 * options.max_slots + 2 * options.max_footholds
            d = {"N": N, "T": 4 * N, "slots": options.max_slots, "footholds": options.max_footholds, "nvar": nvar,
                 "compile_s": compile_s, "median_s": t["median"], "per_iter_s": per["median"],
                 "iters": stats([r["iterations"] for r in runs])["mean"], "flops_body": flops,
                 "converged": sum(r["converged"] for r in runs), "n": len(runs)}
            data.append(d)
            rows.append([N, d["T"], d["slots"], d["footholds"], nvar, 5 * options.max_slots, f"{compile_s:.1f}",
                         ms(t["median"]), fmt(d["iters"]), ms(per["median"]),
                         fmt(flops / 1e6) if flops else "–", f"{d['converged']}/{d['n']}"])
        except Exception:  # noqa: BLE001
            rows.append([N, "", "", "", "", "", "", "failed", traceback.format_exc().splitlines()[-1][:120], "",
                         "", ""])
    md = (table(["N", "T", "slots S", "footholds P", "variables 3S+2P", "inequalities 5S", "compile s",
                 "median ms / solve", "mean iters", "median ms / Newton step", "XLA MFLOP / step", "converged"],
                rows)
          + "\nms / Newton step = solve time ÷ (iterations + 1): the loop evaluates one more step than it takes.\n")
    return {"parts": {"f": md}, "data": {"rows": data}}


def sec_cases(sz: Sizes) -> dict:
    """(g) cases A–D of Table III on the trot: seeds and weights, no warm start."""
    _, jnp, _, S = _jax()
    problems, _ = make_problems("trot", sz.cases_n, 2, 4, seed0=7000, label="cases trot")
    options = sized_options(problems)
    cases = [("A", False, False, True), ("B", True, False, True), ("C", True, True, True), ("D", True, True, False)]
    rows, data = [], {}
    compiled = False
    for name, forces, feet, zero_r in cases:
        ps = [p._replace(R=jnp.zeros_like(p.R)) if zero_r else p for p in problems]
        inits = [seed_init(p, forces=forces, footholds=feet) for p in ps]
        if not compiled:
            compile_s, _ = compile_single(ps[0], options, inits[0])
            timed_solve(ps[0], options, inits[0])
            compiled = True
        runs = []
        prog = Progress(f"case {name}", len(ps))
        for p, g in zip(ps, inits):
            t, out = timed_solve(p, options, g)
            runs.append(dict(solution_row(out, p), time_s=t))
            prog.step()
        t = stats([r["time_s"] for r in runs])
        it = stats([r["iterations"] for r in runs])
        ip_txt = ["–", "–", "–"]
        if ipopt_available():
            from benchmarks import peers

            guesses = [peers.seed(p, forces=forces, footholds=feet) for p in ps]
            ip = ipopt_sequential(ps, f"case {name} ipopt", guesses)
            ipt = stats([r["time_s"] for r in ip])
            ipi = stats([r["iterations"] for r in ip])
            ip_txt = [f"{fmt(ipi['mean'])} ± {fmt(ipi['std'])}", f"{ms(ipt['mean'])} ± {ms(ipt['std'])}",
                      f"{sum(r['converged'] for r in ip)}/{len(ip)}"]
        data[name] = {"runs": runs}
        rows.append([name, "f_ref" if forces else "0", "r_ref" if feet else "0", "0" if zero_r else "Table I",
                     f"{fmt(it['mean'])} ± {fmt(it['std'])}", f"{ms(t['mean'])} ± {ms(t['std'])}", ms(t["median"]),
                     f"{sum(r['converged'] for r in runs)}/{len(runs)}", _status_counts(runs)] + ip_txt)
    md = (f"{len(problems)} perturbed trot problems (N=2, K=4), every solve from its case's seed.\n\n"
          + table(["case", "force seed", "foothold seed", "R", "jaxmpc iters mean ± std", "jaxmpc ms mean ± std",
                   "jaxmpc median ms", "jaxmpc converged", "jaxmpc statuses", "IPOPT iters mean ± std",
                   "IPOPT ms mean ± std", "IPOPT converged"], rows)
          + "\nFor comparison (SPEC §9): IPOPT on the paper's steady trot took A 28, B 26, C 19, D 6 iterations.\n")
    return {"parts": {"g": md}, "data": data}


PROFILE_BATCH = 64
PROFILE_REPEATS = 10


def sec_profile(sz: Sizes) -> dict:
    """(i) cost of one iteration's parts (trot), one problem at a time, this process pinned to one core."""
    del sz
    import numpy as np

    jax, jnp, _, S = _jax()
    from jax import lax

    from benchmarks import _machine

    _machine.pin_to_one_core()
    problems, _ = make_problems("trot", PROFILE_BATCH, 2, 4, seed0=1000, label="profile trot")
    P = stack(problems)
    options = sized_options(problems)

    def setup(p):
        lay = S.layout(p, options.max_slots, options.max_footholds)
        z0 = S.encode(S.Guess(p.xd.at[0].set(p.x0), p.uref), p, lay)
        return lay, S.initial_state(z0, p, lay)

    lay, st = jax.jit(jax.vmap(setup))(P)

    def per_problem_us(fn):
        # Each problem runs fn PROFILE_REPEATS times in a scan whose carry perturbs z by a
        # value XLA cannot fold (so nothing is hoisted out of the loop), and every output
        # feeds the carry (so nothing is dead code); problems one after another (lax.map).
        def one(args):
            state, p, l = args

            def body(c, _):
                out = fn(state._replace(z=state.z + c), p, l)
                return 1e-300 * sum(jnp.sum(x.astype(state.z.dtype)) for x in jax.tree_util.tree_leaves(out)), None

            return lax.scan(body, jnp.zeros((), st.z.dtype), None, length=PROFILE_REPEATS)[0]

        f = jax.jit(lambda *a: lax.map(one, a))
        jax.block_until_ready(f(st, P, lay))
        times = []
        for _ in range(7):
            t0 = time.perf_counter()
            jax.block_until_ready(f(st, P, lay))
            times.append(time.perf_counter() - t0)
        return 1e6 * float(np.median(times)) / PROFILE_BATCH / PROFILE_REPEATS, 1e6 * float(np.min(times)) / PROFILE_BATCH / PROFILE_REPEATS

    def newton_matrix(state, p, l):
        der = S.derivatives(state.z, state.lam, p, l)
        mats = S.newton_matrices(der, state.s, state.lam, S.masks(l)[0], S.proximal_weights(p, l))
        return S.factor(mats.exact()).L

    parts = [
        ("rollout (9), objective, constraints (one line-search trial)",
         lambda state, p, l: S.cost_and_constraints(state.z, p, l)),
        ("derivatives: rollout, A_i, B_i, sensitivities, costates, gradient, Hessian",
         lambda state, p, l: S.derivatives(state.z, state.lam, p, l)),
        ("derivatives + Newton matrix + exact Cholesky", newton_matrix),
        ("whole iteration (`step`)", lambda state, p, l: S.step(state, p, l, options, options.max_iterations,
                                                              S.proximal_weights(p, l))),
    ]
    rows = []
    for label, fn in parts:
        log(f"  [profile] {label}")
        med, best = per_problem_us(fn)
        rows.append({"part": label, "median_us": med, "best_us": best})
    md = (f"Trot (N=2, K=4, n = {st.z.shape[-1]} variables, m = {st.s.shape[-1]} inequalities), float64, "
          f"{PROFILE_BATCH} different problems at their case-D starting point, one after another (`lax.map`), "
          f"each part run {PROFILE_REPEATS} times per problem; this process pinned to one core. µs per problem "
          "and call, median and best of 7 runs. Each row is a separately compiled program (XLA fuses "
          "differently), so rows do not add exactly.\n\n"
          + table(["part", "median µs", "best µs"], [[r["part"], fmt(r["median_us"]), fmt(r["best_us"])] for r in rows]))
    return {"parts": {"i": md}, "data": {"rows": rows}}


def sec_peak(sz: Sizes) -> dict:
    """(h) matmul peak (float64 and float32)."""
    from benchmarks import _machine

    out = {}
    for dt in ("float64", "float32"):
        log(f"  [peak] {dt} matmul n={sz.peak_n}")
        out[dt] = _machine.peak_gflops(dt, n=sz.peak_n, repeats=5)
    return {"parts": {}, "data": out}


SECTIONS = {}


def _register():
    for gait, N, K in LATENCY_CONFIGS:
        SECTIONS[f"latency:{gait}"] = (lambda sz, g=gait, n=N, k=K: sec_latency(sz, g, n, k), True)
        SECTIONS[f"throughput:{gait}"] = (lambda sz, g=gait, n=N, k=K: sec_throughput(sz, g, n, k), True)
    SECTIONS["float32"] = (sec_float32, False)
    for gait in STUDY_GAITS:
        SECTIONS[f"convergence:{gait}"] = (lambda sz, g=gait: sec_convergence(sz, g), True)
    SECTIONS["horizon"] = (sec_horizon, True)
    SECTIONS["cases"] = (sec_cases, True)
    SECTIONS["peak"] = (sec_peak, True)
    SECTIONS["profile"] = (sec_profile, True)


_register()


# ---------------------------------------------------------------------------
# Child entry and parent orchestration
# ---------------------------------------------------------------------------


def run_child(name: str, quick: bool, out_path: str, tiny: bool = False) -> int:
    fn, x64 = SECTIONS[name]
    import jax

    jax.config.update("jax_enable_x64", x64)
    sz = TINY if tiny else QUICK if quick else FULL
    t0 = time.perf_counter()
    try:
        res = fn(sz)
        res["ok"] = True
    except Exception:  # noqa: BLE001
        res = {"ok": False, "error": traceback.format_exc(), "parts": {}, "data": {}}
    res["elapsed_s"] = time.perf_counter() - t0
    res["x64"] = bool(jax.config.jax_enable_x64)
    with open(out_path, "w", encoding="utf-8") as fh:
        json.dump(res, fh, default=_json_default)
    return 0


def run_section(name: str, quick: bool, timeout: float, retries: int = 1, tiny: bool = False) -> dict:
    for attempt in range(retries + 1):
        with tempfile.NamedTemporaryFile("w", suffix=".json", delete=False) as fh:
            path = fh.name
        cmd = [sys.executable, str(pathlib.Path(__file__).resolve()), "--child", name, "--child-out", path]
        if quick:
            cmd.append("--quick")
        if tiny:
            cmd.append("--tiny")
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd, stdout=sys.stderr, stderr=sys.stderr, start_new_session=True)
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, 9)
            proc.wait()
            log(f"== {name}: no result after {_fmt_s(timeout)} (killed; attempt {attempt + 1})")
            res = {"ok": False, "error": f"timed out after {timeout:.0f} s (attempt {attempt + 1}); the XLA CPU "
                                         "runtime has been seen to wedge in block_until_ready on this machine",
                   "parts": {}, "data": {}, "elapsed_s": time.perf_counter() - t0}
            os.unlink(path)
            continue
        try:
            with open(path, encoding="utf-8") as fh:
                res = json.load(fh)
        except (OSError, json.JSONDecodeError):
            res = {"ok": False, "error": f"child exited with code {proc.returncode} and wrote no result",
                   "parts": {}, "data": {}, "elapsed_s": time.perf_counter() - t0}
        finally:
            if os.path.exists(path):
                os.unlink(path)
        res["attempts"] = attempt + 1
        return res
    res["attempts"] = retries + 1
    return res


def _machine_md(info: dict, quick: bool, sz: Sizes) -> str:
    rows = [[k, "–" if v is None else str(v)] for k, v in info.items()]
    return (("**QUICK RUN — smaller problem counts; not the project's reported figures.**\n\n" if quick else "")
            + table(["item", "value"], rows)
            + "\nThreads: XLA's CPU client uses one intra-op thread per usable core (above) unless XLA_FLAGS "
              "says otherwise; the thread count each section's process had after its solves is in its table. "
              "IPOPT runs single-threaded (MUMPS, no OpenMP); OpenBLAS (SciPy, jaxlib's LAPACK calls) as "
              "OPENBLAS_NUM_THREADS above (the script sets 1 unless given). float64 unless stated (x64 on); section (c) "
              "runs in a process with x64 off.\n\n"
            + f"Sizes: {dataclasses.asdict(sz)}\n\n")


# Every section's latest full-size result (JSON), from which benchmarks/RESULTS.md is written.
STORE = ROOT / "benchmarks" / "solve_sections.json"


def _load_store() -> dict:
    try:
        with open(STORE, encoding="utf-8") as fh:
            return {n: r for n, r in json.load(fh).items() if n in SECTIONS}
    except (OSError, json.JSONDecodeError):
        return {}


def _kept(res: dict) -> dict:
    """What build_report reads of a section's result: its markdown parts, the run record and the data that
    the flop table (h) and the convergence table (e) use (per-problem lists cut to those fields)."""
    data = res.get("data", {})
    if "cold" in data:  # latency: (h) needs the cold solves' iterations and times
        data = {"label": data.get("label"), "flops_body": data.get("flops_body"),
                "cold": [{"iterations": r["iterations"], "time_s": r["time_s"]} for r in data["cold"]]}
    elif not ("rows" in data or "line" in data or "float64" in data):
        data = {}
    return {**{k: v for k, v in res.items() if k != "data"}, "data": data}


def _save_store(results: dict) -> None:
    """Write STORE atomically (a temporary file in the same folder, then a rename)."""
    with tempfile.NamedTemporaryFile("w", dir=STORE.parent, suffix=".tmp", delete=False, encoding="utf-8") as fh:
        json.dump({n: _kept(results[n]) for n in SECTIONS if n in results}, fh, default=_json_default, indent=0)
        tmp = fh.name
    os.chmod(tmp, 0o644)
    os.replace(tmp, STORE)


def build_report(results: dict, info: dict, quick: bool, sz: Sizes, started: str, total_s: float) -> str:
    out = [f"# jaxmpc solver benchmark\n\nWritten by `benchmarks/solve.py{' --quick' if quick else ''}` on "
           f"{started} (total {_fmt_s(total_s)}). Do not edit by hand.\n\n"
           "Timings are wall times of compiled calls with compilation excluded (reported separately), "
           "`block_until_ready` after each; problems are `jaxmpc.scenario_problem(gait, speed, yaw_rate, phase, "
           "seed)` draws (perturbed roll/pitch ±0.3 rad, horizontal velocity ±0.5 m/s, height ±0.05 m). "
           f"**Converged**, in every table and count below, {CONVERGED_MEANING}.\n\n"
           "Every ratio in this file is computed and printed by this script.\n\n"
           + ("**Some sections are kept from earlier runs** of this script (`--sections` reran the others): "
              "the section run log at the end gives each section's commit and date; the machine table is this "
              "run's.\n\n" if any(r.get("run", {}).get("date") != started for r in results.values()) else "")
           + ("**A persistent JAX compilation cache is configured** (jax_compilation_cache_dir in the table "
              "below): compile times may be cache loads.\n\n" if info.get("jax_compilation_cache_dir") else ""),
           "## Machine and versions\n\n", _machine_md(info, quick, sz)]

    def failures(prefix):
        txt = ""
        for name, res in results.items():
            if name.startswith(prefix) and not res.get("ok"):
                txt += f"**{name} failed** (attempts {res.get('attempts')}):\n\n```\n{res.get('error')}\n```\n\n"
        return txt

    def parts(prefix, key):
        return "".join(res.get("parts", {}).get(key, "") for name, res in results.items() if name.startswith(prefix))

    out.append("## (a) Single-solve latency (float64)\n\nOne problem per call of the jitted `solve`, each call a "
               "different problem; cold starts from the case-D seed (`seed_guess`: states at x_d, f_ref, r_ref). "
               "Warm: the similar problem (same gait/phase/command, measured state moved by up to 5 mm, 0.02 rad, "
               "0.05 m/s, 0.05 rad/s) started from the previous problem's solution. Between two timed calls the "
               "script checks the last solution (the external KKT check, milliseconds of other work), as a "
               "controller does between solves; the back-to-back row times the same cold solves once more with "
               "nothing between calls. Both rows run the same compiled program on the same problems with the same "
               "iterations, so what separates them is not the solver's work but how the call starts: after other "
               "work, or right after the last call.\n\n")
    out.append(parts("latency:", "a") + failures("latency:"))
    out.append("## (b) Batched throughput (float64)\n\nThree ways to run a batch through one compiled program: "
               "`lax.map` one member after another (each stops at its own iteration count; the default of "
               "`solve_problem` and `simulate_batch` on the CPU), `lax.map` over chunks of 8 vmapped members, and "
               "the whole batch vmapped (a vmapped while loop runs until its slowest member stops, so every member "
               "pays the worst member's iterations). The two-process rows split the batch over two processes "
               "pinned to one core each: jaxmpc (`lax.map` in each) and IPOPT on the same problems, split and "
               "pinned the same way, timed the same way; the script prints their ratio under each table. "
               "Compile: `lower(...).compile()` of a new function object, timed.\n\n")
    out.append(parts("throughput:", "b") + failures("throughput:"))
    out.append("## (c) float32\n\nSame solver in a process with x64 off (problems built in float32). In float32 "
               "the solver raises its tolerances to `SolverOptions.low_precision_tolerance`, so the float64 "
               "'converged' count below stays near 0; the statuses say whether the float32 solves converged.\n\n")
    out.append(parts("float32", "c") + failures("float32"))
    out.append("## (d) Peers on the same problems: IPOPT and SLSQP\n\nIPOPT: CasADi, exact Hessian, tol 1e-6, "
               "NLP built once per problem structure (`benchmarks/peers.py`), timed around the solver call; "
               "SLSQP: SciPy with JAX-jitted functions and Jacobians, redundant rows removed (the paper's fmincon "
               "stand-in). Both cold from the case-D seed.\n\n")
    out.append(parts("latency:", "d"))
    out.append("## (e) Convergence over perturbed problems\n\n")
    lines = [r["data"]["line"] for n, r in results.items() if n.startswith("convergence:") and r.get("ok")]
    if lines:
        rows = []
        for ln in lines:
            n_ = ln["n"]
            differ = ln["lower"] + ln["higher"] if "lower" in ln else None
            rows.append([ln["gait"], ln["N"], n_, f"{ln['converged']}/{n_} ({100 * ln['converged'] / n_:.0f}%)",
                         fmt(ln["mean_iters"]), ln["status"],
                         f"{ln['ipopt_converged']}/{n_} (IPOPT's own flag: {ln['ipopt_status_ok']})"
                         if "ipopt_converged" in ln else "–",
                         f"{ln['both']}/{n_}" if "both" in ln else "–", ln.get("agree", "–"),
                         differ if differ is not None else "–", ln.get("lower", "–"),
                         f"{ln['higher']}" + (f" (max {fmt(ln['higher_max'])})" if ln.get("higher_max") else "")
                         if "higher" in ln else "–",
                         ln.get("stays_both", "–"), ln.get("sosc_both", "–"), f"{ln['batch_s']:.1f}"])
        tot = [sum(ln.get(k, 0) or 0 for ln in lines) for k in ("n", "converged", "ipopt_converged", "both")]
        out.append("Speeds U(0, 2.5) m/s, yaw rates U(−1.5, 1.5) rad/s, every phase, K = 4, the gait's N; "
                   "`solve_problem` on the whole batch (default options). Converged: the KKT check (above), "
                   "the same function for both solvers.\n\n"
                   + table(["gait", "N", "problems", "jaxmpc converged", "mean iters", "jaxmpc statuses",
                            "IPOPT converged", "both converged", f"objectives agree ≤ {AGREE_RTOL:g}",
                            "objectives differ", "jaxmpc lower", "jaxmpc higher (max rel. excess)",
                            "of those differing, each solver started at the other's point stays there",
                            "of those differing, second-order sufficient condition at both points",
                            "batch wall s (incl. compile)"], rows)
                   + f"\nAll gaits: jaxmpc converged {tot[1]}/{tot[0]}, IPOPT {tot[2]}/{tot[0]}, both {tot[3]}/"
                   f"{tot[0]}.\n\nWhere both converged and the objectives differ by more than {AGREE_RTOL:g} "
                   "(relative), IPOPT is started at jaxmpc's solution and jaxmpc at IPOPT's; 'stays there' "
                   "counts the problems where both runs converge (KKT check) with the objective unchanged to "
                   f"{AGREE_RTOL:g}. The second-order column counts the problems where, at both points, the "
                   "Hessian of the Lagrangian (least-squares multipliers) reduced to the null space of the "
                   "equality and strongly active inequality Jacobians is positive definite "
                   "(`benchmarks/kkt.py: second_order`): two strict local minima of one nonconvex problem.\n")
    out.append(parts("convergence:", "e_fail") + failures("convergence:"))
    out.append("## (f) Horizon scaling (trot, K = 4, single solves)\n\n")
    out.append(parts("horizon", "f") + failures("horizon"))
    out.append("## (g) Table III seeds, cases A–D (trot)\n\n")
    out.append(parts("cases", "g") + failures("cases"))
    out.append("## (h) Peak and achieved floating-point rate\n\n")
    try:
        out.append(_flops_md(results))
    except Exception:  # noqa: BLE001
        out.append(f"```\n{traceback.format_exc()}```\n")
    out.append(failures("peak"))
    out.append("## (i) Where an iteration spends its time (trot, one core)\n\n")
    out.append(parts("profile", "i") + failures("profile"))
    out.append("## Section run log\n\n" + table(
        ["section", "ok", "attempts", "wall s", "commit", "run started", "CPU"],
        [[n, "yes" if r.get("ok") else "no", r.get("attempts"), f"{r.get('elapsed_s', 0):.0f}",
          r.get("run", {}).get("git_commit", "–"), r.get("run", {}).get("date", "–"),
          r.get("run", {}).get("cpu", "not recorded")] for n, r in results.items()]))
    return "".join(out)


def _flops_md(results) -> str:
    peak = results.get("peak", {}).get("data", {}) if results.get("peak", {}).get("ok") else {}
    p64 = peak.get("float64")
    lines = [f"Matmul peak (jit, n = 2048, best of 5): float64 **{fmt(p64)} GFLOP/s**, float32 "
             f"**{fmt(peak.get('float32'))} GFLOP/s**.\n\n"
             "FLOPs per solve are estimated from XLA's `cost_analysis()` of the compiled solve, which counts a "
             "while-loop body once: F ≈ F_XLA × (iterations + 1) (for a batch: the slowest member's loop count, "
             "which every member pays under vmap). This is an estimate: the code outside the loop is counted once "
             "per step, and XLA does not count custom calls — the single solve factorises with LAPACK (not "
             "counted), a batch with jaxmpc's blocked Cholesky in plain XLA ops (counted), so per-problem counts "
             "differ between the two modes.\n\n"]
    rows = []
    for name, res in results.items():
        d = res.get("data", {})
        if name.startswith("latency:") and res.get("ok") and not d.get("flops_body"):
            rows.append([d.get("label"), "single solve", "n/a (no XLA flop count)", "", "", ""])
        if name.startswith("latency:") and res.get("ok") and d.get("flops_body"):
            it = stats([r["iterations"] for r in d["cold"]])["mean"]
            med = stats([r["time_s"] for r in d["cold"]])["median"]
            f = d["flops_body"] * (it + 1)
            rows.append([d["label"], "single solve", fmt(d["flops_body"] / 1e6), fmt(f / 1e6),
                         fmt(f / med / 1e9), f"{100 * f / med / 1e9 / p64:.2f}%" if p64 else "–"])
        if name.startswith("throughput:") and res.get("ok"):
            for r in d.get("rows", []):
                if r.get("processes", 1) > 1 or r.get("peer"):  # multi-process and peer rows: no XLA count
                    continue
                if not r.get("flops_body"):
                    rows.append([d.get("label"), f"batch {r.get('batch')}", "n/a (no XLA flop count)", "", "", ""])
                if r.get("flops_body"):
                    if r.get("chunk") is None:  # whole batch vmapped: every member pays the slowest loop
                        step = r["flops_body"] / r["batch"]
                        per_solve = step * (r["max_iterations"] + 1)
                    else:  # lax.map: the counted body is one chunk's loop body; members stop on their own
                        step = r["flops_body"] / r["chunk"]
                        per_solve = step * (r["mean_iterations"] + 1)
                    rate = per_solve * r["solves_per_s_median"]
                    rows.append([d["label"], f"batch {r['batch']}, {r.get('mode', 'vmap')}", fmt(step / 1e6),
                                 fmt(per_solve / 1e6), fmt(rate / 1e9),
                                 f"{100 * rate / 1e9 / p64:.2f}%" if p64 else "–"])
    lines.append(table(["problem", "mode", "XLA MFLOP per step (per problem)", "est. MFLOP per solve",
                        "achieved GFLOP/s", "of float64 peak"], rows))
    return "".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="smaller problem counts, batches up to 256")
    ap.add_argument("--tiny", action="store_true", help="smoke test: a few problems per section (implies "
                                                        "--quick's output file; figures meaningless)")
    ap.add_argument("--out", default=None, help="results file (default benchmarks/RESULTS.md; "
                                                "with --quick <tmp>/RESULTS_quick.md)")
    ap.add_argument("--sections", default=None, help="comma-separated subset of: " + ", ".join(SECTIONS))
    ap.add_argument("--section-timeout", type=float, default=None, help="seconds per section process")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--child-out", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        return run_child(args.child, args.quick, args.child_out, args.tiny)

    # Small dense linear algebra (SciPy's SLSQP and trust-constr, jaxlib's LAPACK
    # calls for one problem, IPOPT) runs faster and far less noisily with one
    # OpenBLAS thread on a shared 2-core machine; section processes inherit this.
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    import jax

    jax.config.update("jax_enable_x64", True)
    from benchmarks import _machine

    if args.tiny:
        args.quick = True
    sz = TINY if args.tiny else QUICK if args.quick else FULL
    out = pathlib.Path(args.out) if args.out else (
        pathlib.Path(tempfile.gettempdir()) / "RESULTS_quick.md" if args.quick else ROOT / "benchmarks" / "RESULTS.md")
    names = list(SECTIONS) if not args.sections else [s.strip() for s in args.sections.split(",") if s.strip()]
    unknown = [n for n in names if n not in SECTIONS]
    if unknown:
        ap.error(f"unknown sections: {unknown}")
    timeout = args.section_timeout or sz.section_timeout
    info = _machine.machine_info()
    started = time.strftime("%Y-%m-%d %H:%M:%S %Z")
    log(f"jaxmpc solver benchmark ({'quick' if args.quick else 'full'}): {len(names)} sections -> {out}")
    # benchmarks/RESULTS.md is written from every section's latest result: those run now and,
    # for a --sections run, the others as kept in STORE by earlier runs (each with its own
    # commit and date in the run log), so that a partial rerun does not drop figures.
    default_out = not (args.out or args.quick)
    kept = _load_store() if default_out and args.sections else {}
    results = {}
    t_all = time.perf_counter()
    for k, name in enumerate(names):
        el = time.perf_counter() - t_all
        eta = el / k * (len(names) - k) if k else float("nan")
        log(f"== [{k + 1}/{len(names)}] {name}  (elapsed {_fmt_s(el)}, ETA {_fmt_s(eta)})")
        results[name] = run_section(name, args.quick, timeout, tiny=args.tiny)
        res = results[name]
        res["run"] = {"git_commit": info["git_commit"], "date": started, "cpu": _machine.cpu_label(info)}
        log(f"== {name}: {'ok' if res.get('ok') else 'FAILED'} in {_fmt_s(res.get('elapsed_s', 0))}")
        if not res.get("ok"):
            log(res.get("error", "")[-2000:])
        # Write after every section, so an interrupted run still leaves its figures.
        out.parent.mkdir(parents=True, exist_ok=True)
        shown = {n: results.get(n, kept.get(n)) for n in SECTIONS if n in results or n in kept}
        text = build_report(shown, info, args.quick, sz, started, time.perf_counter() - t_all)
        if not default_out:
            out.write_text(text, encoding="utf-8")
        else:  # benchmarks/RESULTS.md holds one section per benchmark script
            _save_store({**kept, **results})
            _machine.write_section(out, "solve", text)
    log(f"wrote {out} ({_fmt_s(time.perf_counter() - t_all)})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
