"""The experiments of the paper's Sec. IV (SPEC §9): scenarios, runs and the measures read from their logs.

Each experiment is a function ``(sizes, out, log) -> dict`` of :data:`RUNNERS`:
it runs its rollouts (those that share a loop layout as one batched call),
writes its figures into ``out`` and returns its numbers, which
:mod:`jaxmpc._reproduce_report` turns into the report.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from typing import Any, Callable, NamedTuple

import jax
import numpy as np

from jaxmpc._experiments import simulate, simulate_batch, summary, time_solves
from jaxmpc._scenario import LoopConfig, Rollout, make_pushes, ramp_commands, stack_scenarios, standing_start
from jaxmpc._gaits import GAITS
from jaxmpc._params import LEVER_ARMS
from jaxmpc._plots import (
    plot_case_footsteps,
    plot_case_times,
    plot_footfalls,
    plot_series,
    plot_states,
    rollout_member,
    touchdown_footholds,
    trajectory,
)

__all__ = ["CASES", "CASE_GAITS", "EXPERIMENTS", "FULL", "IPOPT_ITERATIONS", "PAPER_SEED", "QUICK", "RAMP_STEADY",
           "RECOVERY_SPEED", "RECOVERY_TIME", "RUNNERS", "SOLVE_REPEATS", "SPEED_TOL", "VARIANTS", "WEIGHTS",
           "ExperimentSizes", "division_series", "gait_runs", "recovery_time", "turn_schedule"]

#: Experiment names, in the order they run.
EXPERIMENTS = ("gaits", "cases", "push", "ramp", "turn", "seed")

#: Gait-run variants: (lever arm, what the MPC's ω is measured as).  "body" is
#: SPEC §3's body-rate wording, run beside the default to show why it is not.
VARIANTS = {"paper": ("paper", "euler"), "midpoint": ("midpoint", "euler"), "body": ("paper", "body")}
PAPER_PUSH = (-23.1, 8.25, 0.0)  # N s, Sec. IV-C
RECOVERY_SPEED = 0.1  # m/s: "speed error back under 0.1 m/s" (issue), within RECOVERY_TIME
RECOVERY_TIME = 2.0  # s
SPEED_TOL = 0.05  # m/s: mean |speed error| after the first second, for a gait to "hold"
IPOPT_ITERATIONS = {"A": 28, "B": 26, "C": 19, "D": 6}  # SPEC §9, trot, measured with IPOPT
SOLVE_REPEATS = 3  # each case-experiment solve re-run alone this many times; the best time counts
CASE_GAITS = ("trot", "bound", "rotary_gallop")
CASES = ("A", "B", "C", "D")  # Table III's seeds
PAPER_SEED = "D"  # every other experiment's solves: the paper's setting, not the library's default warm start
RAMP_STEADY = 2.0  # s: the ramp's steady state is measured over its last this many seconds


class ExperimentSizes(NamedTuple):
    """Durations of the experiments, s (full size, or ``quick`` for a smoke run)."""

    gaits: float
    cases: float
    push: float
    push_time: float
    ramp: float
    ramp_end: float
    turn: float


FULL = ExperimentSizes(gaits=20.0, cases=5.0, push=6.0, push_time=2.0, ramp=12.0, ramp_end=10.0, turn=12.0)
QUICK = ExperimentSizes(gaits=2.0, cases=1.0, push=3.0, push_time=1.0, ramp=2.5, ramp_end=2.0, turn=3.0)


def _n_phases(gait: str) -> int:
    return GAITS[gait].n_phases


def _with_arm(scenario, lag: float):
    return scenario._replace(model=dataclasses.replace(scenario.model, arm_lag=float(lag)))


def _split(rollout: Rollout, n: int) -> list[Rollout]:
    """Members of a batched rollout (numpy arrays)."""
    return [rollout_member(rollout, b) for b in range(n)]


def _batch(scenarios, config: LoopConfig) -> list[Rollout]:
    if len(scenarios) == 1:
        return [jax.tree_util.tree_map(np.asarray, simulate(scenarios[0], config)._replace(wall_seconds=None))]
    return _split(simulate_batch(stack_scenarios(scenarios), config), len(scenarios))


# ---------------------------------------------------------------------------
# Measures read from a rollout's log
# ---------------------------------------------------------------------------


def division_series(rollout: Rollout) -> dict[str, np.ndarray]:
    """Per-division time series of one rollout while running.

    Returns:
        ``t`` (s), ``speed_error`` (m/s, ``‖v_xy‖ − ‖v_d‖``), ``velocity_error``
        (m/s, ``‖v_xy − v_d,xy‖``), ``roll``, ``pitch``, ``yaw`` (rad),
        ``yaw_rate`` (world z rate, rad/s, by differencing yaw), ``speed`` (m/s)
        and ``desired_speed`` (m/s), starting at t = 0.
    """
    t, _, v, euler, v_d = trajectory(rollout)
    speed = np.hypot(v[:, 0], v[:, 1])
    desired = np.hypot(v_d[:, 0], v_d[:, 1])
    rate = np.gradient(euler[:, 2], t) if t.size > 1 else np.zeros_like(t)
    return {"t": t, "speed_error": speed - desired, "velocity_error": np.hypot(*(v[:, :2] - v_d[:, :2]).T),
            "roll": euler[:, 0], "pitch": euler[:, 1], "yaw": euler[:, 2], "yaw_rate": rate, "speed": speed,
            "desired_speed": desired}


def _run_measures(s) -> dict:
    """What every closed-loop run of the report records from its ``summary``."""
    return {"fallen": bool(s["fallen"]), "fall_time": float(s["fall_time"]),
            "mean_speed_error": float(s["mean_speed_error"]), "max_abs_roll": float(s["max_abs_roll"]),
            "max_abs_pitch": float(s["max_abs_pitch"]), "reach_events": int(s["reach_events"]),
            "failures": int(s["failures"]), "iterations": float(s["iterations"]["mean"])}


def _recovery(fallen: bool, series: dict, t_push: float) -> tuple[float, bool]:
    """``(recovery time, recovered)`` of a pushed run: no fall and back within RECOVERY_TIME."""
    rec = recovery_time(series["t"], series["speed_error"], t_push)
    return rec, (not fallen) and rec <= RECOVERY_TIME


def recovery_time(t, error, t_push, threshold=RECOVERY_SPEED) -> float:
    """Time after ``t_push`` from which ``|error|`` stays below ``threshold`` (inf if it never does).

    Args:
        t: (n,) sample times, s.
        error: (n,) speed error, m/s.
        t_push: push time, s.
        threshold: m/s.
    """
    t, error = np.asarray(t), np.abs(np.asarray(error))
    after = t >= t_push
    if not np.any(after):
        return math.inf
    bad = np.flatnonzero(after & (error >= threshold))
    if bad.size == 0:
        return 0.0
    last = bad[-1]
    if last + 1 >= t.size:
        return math.inf
    return float(t[last + 1] - t_push)


# ---------------------------------------------------------------------------
# Experiments
# ---------------------------------------------------------------------------


def gait_runs() -> list[tuple[str, float]]:
    runs = [("stand", 0.0)] + [(g, 1.0) for g in GAITS if g != "stand"]
    return runs + [("trot", 2.0), ("bound", 2.0), ("rotary_gallop", 2.0), ("stand", 1.0)]


def _exp_gaits(sizes: ExperimentSizes, out: str, log: Callable) -> dict:
    runs = gait_runs()
    results: dict[str, Any] = {}
    members: dict[tuple, Rollout] = {}
    for n_ph in sorted({_n_phases(g) for g, _ in runs}):
        for rate in sorted({rate for _, rate in VARIANTS.values()}):
            keys = [(g, v, name) for g, v in runs if _n_phases(g) == n_ph
                    for name, (_, r) in VARIANTS.items() if r == rate]
            scenarios = [_with_arm(standing_start(g, v), LEVER_ARMS[VARIANTS[name][0]]) for g, v, name in keys]
            config = LoopConfig(n_phases=n_ph, duration=sizes.gaits, log_plans=False, angular_rate=rate,
                                seed=PAPER_SEED)
            start = time.perf_counter()
            rollouts = _batch(scenarios, config)
            log(f"gaits: {len(keys)} rollouts with N={n_ph}, ω measured as {rate} rates, in one batch, "
                f"{time.perf_counter() - start:.1f} s")
            members.update(zip(keys, rollouts))
    for (g, v, arm), r in members.items():
        s = summary(r)
        series = division_series(r)
        settled = series["t"] >= 1.0
        results[f"{g}@{v:g}/{arm}"] = {
            "gait": g, "speed": v, "arm": VARIANTS[arm][0], "angular_rate": VARIANTS[arm][1],
            "variant": arm, "duration": sizes.gaits, **_run_measures(s),
            "mean_pitch": float(np.mean(series["pitch"][settled])) if np.any(settled) else math.nan,
        }
    fig5 = {g: members[(g, 1.0, "paper")] for g in ("trot", "bound", "rotary_gallop")}
    plot_footfalls(fig5, os.path.join(out, "fig5_footfalls.png"))
    plot_footfalls({f"{g} 1 m/s": members[(g, 1.0, "paper")] for g, v in runs if v == 1.0 and g != "stand"},
                   os.path.join(out, "fig5_footfalls_all.png"))
    return {"runs": results, "figures": ["fig5_footfalls.png", "fig5_footfalls_all.png"]}


def _exp_cases(sizes: ExperimentSizes, out: str, log: Callable) -> dict:
    results: dict[str, Any] = {}
    touchdowns: dict[tuple, list] = {}
    for g in CASE_GAITS:
        for case in CASES:
            scenario = standing_start(g, 1.0)
            config = LoopConfig(n_phases=_n_phases(g), duration=sizes.cases, seed=case)
            r = jax.tree_util.tree_map(np.asarray, simulate(scenario, config))
            times = time_solves(scenario, r, config, repeats=SOLVE_REPEATS)
            its = np.asarray(r.log.iterations)[np.asarray(r.log.running)]
            s = summary(r)
            results[f"{g}/{case}"] = {
                "gait": g, "case": case, "fallen": bool(s["fallen"]), "fall_time": float(s["fall_time"]),
                "mean_speed_error": float(s["mean_speed_error"]), "failures": int(s["failures"]),
                "solves": int(s["solves"]), "iterations_mean": float(np.mean(its)),
                "iterations_std": float(np.std(its)), "solve_ms_mean": 1e3 * float(np.mean(times)),
                "solve_ms_std": 1e3 * float(np.std(times)), "solve_ms_median": 1e3 * float(np.median(times)),
            }
            touchdowns[(g, case)] = touchdown_footholds(r)
            log(f"cases: {g} case {case}: {np.mean(its):.1f} iterations, {1e3 * np.mean(times):.2f} ms per solve"
                + (", fell" if s["fallen"] else ""))
    plot_case_footsteps(touchdowns, os.path.join(out, "fig6_case_footsteps.png"), gaits=CASE_GAITS, cases=CASES)
    plot_case_times(results, os.path.join(out, "fig7_case_solve_times.png"), gaits=CASE_GAITS, cases=CASES)
    return {"runs": results, "figures": ["fig6_case_footsteps.png", "fig7_case_solve_times.png"]}


def _push_runs(sizes: ExperimentSizes):
    """``(keys, scenarios)`` of the push experiment: keys ``(speed, phase, push time)``."""
    keys, scenarios = [], []
    for speed in (0.0, 0.5, 1.0):
        for phase in (0, 1):
            t_push = sizes.push_time + 0.25 * phase  # trot phases are 0.25 s: a phase-0 or phase-1 start
            keys.append((speed, phase, t_push))
            scenarios.append(standing_start("trot", speed, pushes=make_pushes([t_push], [PAPER_PUSH])))
    return keys, scenarios


def _exp_push(sizes: ExperimentSizes, out: str, log: Callable) -> dict:
    keys, scenarios = _push_runs(sizes)
    rollouts = _batch(scenarios, LoopConfig(duration=sizes.push, seed=PAPER_SEED))
    results = {}
    for (speed, phase, t_push), r in zip(keys, rollouts):
        s = summary(r)
        series = division_series(r)
        after = series["t"] >= t_push
        rec, recovered = _recovery(bool(s["fallen"]), series, t_push)
        results[f"{speed:g}/phase{phase}"] = {
            "speed": speed, "phase": phase, "push_time": t_push, "fallen": bool(s["fallen"]),
            "recovery_s": rec, "recovered": recovered,
            "peak_roll": float(np.max(np.abs(series["roll"][after]))),
            "peak_pitch": float(np.max(np.abs(series["pitch"][after]))),
            "reach_events": int(s["reach_events"]),
        }
    log(f"push: {sum(v['recovered'] for v in results.values())}/{len(results)} recovered")
    pick = rollouts[keys.index((1.0, 0, sizes.push_time))]
    plot_states(pick, os.path.join(out, "fig9_push_states.png"), title="trot 1 m/s, pushed (−23.1, 8.25, 0) N s")
    plot_footfalls({f"{k[0]:g} m/s, phase {k[1]}": r for k, r in zip(keys, rollouts)},
                   os.path.join(out, "fig8_push_footsteps.png"))
    return {"runs": results, "figures": ["fig8_push_footsteps.png", "fig9_push_states.png"]}


def _ramp_measures(r: Rollout, sizes: ExperimentSizes) -> dict:
    s = summary(r)
    series = division_series(r)
    late = series["t"] >= sizes.ramp - RAMP_STEADY
    settled = series["t"] >= 1.0
    return {
        "fallen": bool(s["fallen"]), "mean_speed_error": float(np.mean(np.abs(series["speed_error"][settled]))),
        "final_speed": float(np.mean(series["speed"][late])),
        "steady_pitch_deg": float(np.degrees(np.mean(series["pitch"][late]))),
        "peak_roll_deg": float(np.degrees(np.max(np.abs(series["roll"])))),
        "steady_peak_roll_deg": float(np.degrees(np.max(np.abs(series["roll"][late])))),
    }


def _ramp_scenario(sizes: ExperimentSizes):
    return standing_start("trot", 0.0, commands=ramp_commands([0.0, sizes.ramp_end], [0.0, 1.0]))


def _exp_ramp(sizes: ExperimentSizes, out: str, log: Callable) -> dict:
    scenario = _ramp_scenario(sizes)
    paper, midpoint = _batch([scenario, _with_arm(scenario, LEVER_ARMS["midpoint"])],
                             LoopConfig(duration=sizes.ramp, seed=PAPER_SEED))
    result = _ramp_measures(paper, sizes)
    result["midpoint"] = _ramp_measures(midpoint, sizes)
    log(f"ramp: steady pitch {result['steady_pitch_deg']:.1f} deg, peak roll {result['peak_roll_deg']:.2f} deg")
    plot_series(division_series(paper), ("speed", "desired_speed"), ("pitch", "roll"),
                os.path.join(out, "fig10_ramp.png"), title="trot, command ramped 0 → 1 m/s")
    return {"run": result, "figures": ["fig10_ramp.png"]}


def turn_schedule(duration: float):
    """Straight, +1 rad/s, straight, −1 rad/s (quarters of ``duration``; 0.25 s ramps)."""
    q = duration / 4
    times = [0.0, q, q + 0.25, 2 * q, 2 * q + 0.25, 3 * q, 3 * q + 0.25]
    rates = [0.0, 0.0, 1.0, 1.0, 0.0, 0.0, -1.0]
    values = [[2.0, 0.0, w] for w in rates]
    settle = 0.25 + 0.5 * (q - 0.25)  # measure over the second half of each turn
    return ramp_commands(times, values), [(q + settle, 2 * q, +1.0), (3 * q + settle, duration, -1.0)]


def _turn_scenario(sizes: ExperimentSizes):
    return standing_start("bound", 2.0, commands=turn_schedule(sizes.turn)[0])


def _exp_turn(sizes: ExperimentSizes, out: str, log: Callable) -> dict:
    commands, windows = turn_schedule(sizes.turn)
    scenario = _turn_scenario(sizes)
    r = jax.tree_util.tree_map(np.asarray, simulate(scenario, LoopConfig(duration=sizes.turn, seed=PAPER_SEED)))
    s = summary(r)
    series = division_series(r)
    turns = {}
    for t0, t1, rate in windows:
        w = (series["t"] >= t0) & (series["t"] <= t1)
        roll = float(np.mean(series["roll"][w])) if np.any(w) else math.nan
        turns["left" if rate > 0 else "right"] = {
            "commanded": rate, "mean_yaw_rate": float(np.mean(series["yaw_rate"][w])) if np.any(w) else math.nan,
            "mean_roll": roll, "peak_abs_roll": float(np.max(np.abs(series["roll"][w]))) if np.any(w) else math.nan,
            # Leaning into the turn: the side toward the centre goes down; positive roll
            # raises the left side, so a left turn leans in with negative roll.
            "leans_into_turn": bool(-np.sign(rate) * roll > 0),
        }
    result = {"fallen": bool(s["fallen"]), "mean_speed_error": float(s["mean_speed_error"]), "turns": turns}
    log("turn: " + ", ".join(f"{k} {v['mean_yaw_rate']:+.2f} rad/s, roll {v['mean_roll']:+.3f}"
                             for k, v in turns.items()))
    plot_series(series, ("yaw_rate",), ("roll",), os.path.join(out, "fig11_turn.png"),
                title="bound 2 m/s, yaw-rate commands +1 / −1 rad/s",
                reference=(np.asarray(commands.times), np.asarray(commands.values)[:, 2], "commanded yaw rate"))
    return {"run": result, "figures": ["fig11_turn.png"]}


def _seed_measures(r: Rollout, t_push: float | None = None) -> dict:
    out = _run_measures(summary(r))
    if t_push is not None:
        out["recovered"] = _recovery(out["fallen"], division_series(r), t_push)[1]
    return out


def _exp_seed(sizes: ExperimentSizes, out: str, log: Callable) -> dict:
    """The gait (paper arm), push, ramp and turn runs with case D's seed and with the library's default.

    The default (``LoopConfig().seed``: the solution at the same gait phase one
    cycle earlier, moved, where it scores no worse than case D) is a warm start
    of the same problems: this experiment shows whether it changes any of the
    report's conclusions, and what it saves in iterations.
    """
    del out
    default = LoopConfig().seed
    groups = []  # (run names, scenarios, LoopConfig keywords, push times)
    for n_ph in sorted({_n_phases(g) for g, _ in gait_runs()}):
        runs = [(g, v) for g, v in gait_runs() if _n_phases(g) == n_ph]
        groups.append(([f"{g} at {v:g} m/s" for g, v in runs], [standing_start(g, v) for g, v in runs],
                       dict(n_phases=n_ph, duration=sizes.gaits, log_plans=False), [None] * len(runs)))
    keys, scenarios = _push_runs(sizes)
    groups.append(([f"push, trot at {v:g} m/s, phase {p}" for v, p, _ in keys], scenarios,
                   dict(duration=sizes.push), [t for _, _, t in keys]))
    groups.append((["ramp, trot 0 → 1 m/s"], [_ramp_scenario(sizes)], dict(duration=sizes.ramp), [None]))
    groups.append((["turn, bound at 2 m/s"], [_turn_scenario(sizes)], dict(duration=sizes.turn), [None]))
    runs: dict[str, dict] = {}
    for names, scenarios, config, pushes in groups:
        for seed in dict.fromkeys((PAPER_SEED, default)):  # once if the default were case D itself
            rollouts = _batch(scenarios, LoopConfig(**config, seed=seed))
            for name, r, t_push in zip(names, rollouts, pushes):
                runs.setdefault(name, {})[seed] = _seed_measures(r, t_push)
        log(f"seed: {names[0]} … {names[-1]}: iterations per solve "
            + ", ".join(f"{runs[n][PAPER_SEED]['iterations']:.2f} → {runs[n][default]['iterations']:.2f}"
                        for n in names[:3]) + (" …" if len(names) > 3 else ""))
    return {"runs": runs, "paper_seed": PAPER_SEED, "default_seed": default}


RUNNERS = {"gaits": _exp_gaits, "cases": _exp_cases, "push": _exp_push, "ramp": _exp_ramp, "turn": _exp_turn,
           "seed": _exp_seed}
# Relative cost, for the progress bar's ETA (measured: the gait table and cases dominate).
WEIGHTS = {"gaits": 6.0, "cases": 6.0, "push": 1.5, "ramp": 1.0, "turn": 1.0, "seed": 4.0}
