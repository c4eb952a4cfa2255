"""Reproduction of the paper's Sec. IV (SPEC §9): every figure and table, and a report.

:func:`reproduce` runs the experiments below, writes their figures and a
Markdown report that puts each claim of the paper beside the number measured
here, and returns the measured numbers as a dictionary.

| experiment | paper item | what is run |
| --- | --- | --- |
| ``gaits`` | Fig. 5 and the gait claims | every library gait at 1 m/s (stand at 0), trot, bound and rotary gallop at 2 m/s, 20 s, paper and midpoint lever arm (SPEC §3), and ω measured as body rate |
| ``cases`` | Table III, Figs. 6–7 | seeds A–D (A–C with R = 0), trot, bound, rotary gallop at 1 m/s; every solve seeded, none warm-started; each solve timed alone |
| ``push`` | Figs. 8–9 | trot at 0, 0.5, 1.0 m/s, ``J = (−23.1, 8.25, 0)`` N s at either phase start |
| ``ramp`` | Fig. 10 | trot from rest, command ramped to 1 m/s over 10 s |
| ``turn`` | Fig. 11 | bound at 2 m/s, yaw-rate commands +1 then −1 rad/s |

Rollouts of one experiment that share a loop layout run as one batched call
(structure is data: a batch mixes gaits, speeds and lever-arm forms).
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from typing import Any, Callable, NamedTuple

import jax
import numpy as np

from jaxmpc._experiments import json_ready, simulate, simulate_batch, summary, time_solves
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

__all__ = ["EXPERIMENTS", "reproduce"]

#: Experiment names, in the order they run.
EXPERIMENTS = ("gaits", "cases", "push", "ramp", "turn")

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


def _gait_runs() -> list[tuple[str, float]]:
    runs = [("stand", 0.0)] + [(g, 1.0) for g in GAITS if g != "stand"]
    return runs + [("trot", 2.0), ("bound", 2.0), ("rotary_gallop", 2.0), ("stand", 1.0)]


def _exp_gaits(sizes: ExperimentSizes, out: str, log: Callable) -> dict:
    runs = _gait_runs()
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
            "variant": arm, "duration": sizes.gaits, "fallen": bool(s["fallen"]),
            "fall_time": float(s["fall_time"]), "mean_speed_error": float(s["mean_speed_error"]),
            "max_abs_roll": float(s["max_abs_roll"]), "max_abs_pitch": float(s["max_abs_pitch"]),
            "mean_pitch": float(np.mean(series["pitch"][settled])) if np.any(settled) else math.nan,
            "reach_events": int(s["reach_events"]), "failures": int(s["failures"]),
            "iterations": float(s["iterations"]["mean"]),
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


def _exp_push(sizes: ExperimentSizes, out: str, log: Callable) -> dict:
    keys, scenarios = [], []
    for speed in (0.0, 0.5, 1.0):
        for phase in (0, 1):
            t_push = sizes.push_time + 0.25 * phase  # trot phases are 0.25 s: a phase-0 or phase-1 start
            keys.append((speed, phase, t_push))
            scenarios.append(standing_start("trot", speed, pushes=make_pushes([t_push], [PAPER_PUSH])))
    rollouts = _batch(scenarios, LoopConfig(duration=sizes.push, seed=PAPER_SEED))
    results = {}
    for (speed, phase, t_push), r in zip(keys, rollouts):
        s = summary(r)
        series = division_series(r)
        after = series["t"] >= t_push
        rec = recovery_time(series["t"], series["speed_error"], t_push)
        results[f"{speed:g}/phase{phase}"] = {
            "speed": speed, "phase": phase, "push_time": t_push, "fallen": bool(s["fallen"]),
            "recovery_s": rec, "recovered": (not s["fallen"]) and rec <= RECOVERY_TIME,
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


def _exp_ramp(sizes: ExperimentSizes, out: str, log: Callable) -> dict:
    commands = ramp_commands([0.0, sizes.ramp_end], [0.0, 1.0])
    scenario = standing_start("trot", 0.0, commands=commands)
    paper, midpoint = _batch([scenario, _with_arm(scenario, LEVER_ARMS["midpoint"])],
                             LoopConfig(duration=sizes.ramp, seed=PAPER_SEED))
    result = _ramp_measures(paper, sizes)
    result["midpoint"] = _ramp_measures(midpoint, sizes)
    log(f"ramp: steady pitch {result['steady_pitch_deg']:.1f} deg, peak roll {result['peak_roll_deg']:.2f} deg")
    plot_series(division_series(paper), ("speed", "desired_speed"), ("pitch", "roll"),
                os.path.join(out, "fig10_ramp.png"), title="trot, command ramped 0 → 1 m/s")
    return {"run": result, "figures": ["fig10_ramp.png"]}


def _turn_schedule(duration: float):
    """Straight, +1 rad/s, straight, −1 rad/s (quarters of ``duration``; 0.25 s ramps)."""
    q = duration / 4
    times = [0.0, q, q + 0.25, 2 * q, 2 * q + 0.25, 3 * q, 3 * q + 0.25]
    rates = [0.0, 0.0, 1.0, 1.0, 0.0, 0.0, -1.0]
    values = [[2.0, 0.0, w] for w in rates]
    settle = 0.25 + 0.5 * (q - 0.25)  # measure over the second half of each turn
    return ramp_commands(times, values), [(q + settle, 2 * q, +1.0), (3 * q + settle, duration, -1.0)]


def _exp_turn(sizes: ExperimentSizes, out: str, log: Callable) -> dict:
    commands, windows = _turn_schedule(sizes.turn)
    scenario = standing_start("bound", 2.0, commands=commands)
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


_RUNNERS = {"gaits": _exp_gaits, "cases": _exp_cases, "push": _exp_push, "ramp": _exp_ramp, "turn": _exp_turn}
# Relative cost, for the progress bar's ETA (measured: the gait table and cases dominate).
_WEIGHT = {"gaits": 6.0, "cases": 6.0, "push": 1.5, "ramp": 1.0, "turn": 1.0}


# ---------------------------------------------------------------------------
# The report
# ---------------------------------------------------------------------------


def _fmt(x, digits=3):
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, float) and math.isinf(x):
        return "—"
    return f"{x:.{digits}g}" if isinstance(x, float) else str(x)


def _outcome(run):
    if run["fallen"]:
        return f"falls at {run['fall_time']:.1f} s"
    return "holds" if run["mean_speed_error"] <= SPEED_TOL else f"no fall, speed error {run['mean_speed_error']:.3f}"


def _body_rate_falls(runs) -> str:
    """The runs that fall with the body rate but hold with Euler rates, with the pitch they hold at."""
    fell = [(g, v) for g, v in _gait_runs()
            if runs[f"{g}@{v:g}/body"]["fallen"] and not runs[f"{g}@{v:g}/paper"]["fallen"]]
    if not fell:
        return "In this run no gait that holds with Euler rates falls with the body rate."
    return ("Runs that fall with the body rate and hold with Euler rates: " + "; ".join(
        f"{g} at {v:g} m/s (falls at {runs[f'{g}@{v:g}/body']['fall_time']:.1f} s; with Euler rates mean "
        f"pitch {_fmt(runs[f'{g}@{v:g}/paper']['mean_pitch'], 2)} rad, max "
        f"{_fmt(runs[f'{g}@{v:g}/paper']['max_abs_pitch'], 2)} rad)" for g, v in fell) + ".")


def _gait_cells(run) -> str:
    """Outcome, speed error, max roll / pitch and mean pitch of a gait run, as table cells."""
    return (f"{_outcome(run)} | {_fmt(run['mean_speed_error'])} | {_fmt(run['max_abs_roll'], 2)} / "
            f"{_fmt(run['max_abs_pitch'], 2)} | {_fmt(run['mean_pitch'], 2)}")


def _table_head(columns) -> list[str]:
    return ["| " + " | ".join(columns) + " |", "|" + " --- |" * len(columns)]


def _report_gaits(res) -> list[str]:
    runs = res["runs"]
    lines = [f"| {g} | {v:g} | {_gait_cells(runs[f'{g}@{v:g}/paper'])} | "
             f"{_gait_cells(runs[f'{g}@{v:g}/midpoint'])} |" for g, v in _gait_runs()]
    n_runs = len(_gait_runs())
    held = {name: sum(not runs[f"{g}@{v:g}/{name}"]["fallen"] for g, v in _gait_runs()) for name in VARIANTS}
    lines += ["", f"Without a fall: {held['paper']} of {n_runs} runs with the paper's arm, "
              f"{held['midpoint']} of {n_runs} with the midpoint arm.", "",
              "What differs and why. Eq. (9) holds each lever arm r fixed over a division while the true "
              "foot is world-fixed, so the true arm shrinks by about v·Δt/2 and every stance adds a nose-down "
              "pitch rate of about Δt·(vΔt/2)·Σf_z/I_yy per division (SPEC §3; "
              "`tests/test_model.py::test_midpoint_arm_removes_most_of_the_lever_arm_artefact` checks it "
              "against the truth model). Gaits that put large forces on few divisions (pronk: 2 m g on four "
              "feet, no stance in flight to correct it) or run fast (2 m/s) accumulate it. The midpoint arm "
              "`r − ṗΔt/2` (`Params(arm_lag=0.5)`) removes most of it; the paper's form stays the library default. "
              "`stand` has every foot down all the time, so it cannot walk at 1 m/s: its 1 m/s row shows "
              "what happens when asked to.", "",
              "### What the MPC's ω is measured as", "",
              "The control model's kinematics are Θ̇ = ω (eqs. 7–8), so the library measures its ω as the "
              "Euler-angle rates Θ̇ of the truth state (`LoopConfig(angular_rate=\"euler\")`, the default; "
              "both columns above). SPEC §3 originally worded it as the body rate ᴮω; the two agree at zero "
              "roll and pitch. Away from zero pitch the body rate's yaw component enters the model as roll rate, "
              "and the loop's roll mode can grow from round-off. " + _body_rate_falls(runs)
              + " The same runs with the body rate (`angular_rate=\"body\"`, paper arm):", ""]
    lines += _table_head(_GAIT_COLUMNS[:2] + ("body rate",) + _GAIT_COLUMNS[3:6])
    lines += [f"| {g} | {v:g} | {_gait_cells(runs[f'{g}@{v:g}/body'])} |" for g, v in _gait_runs()]
    return lines + ["", f"Without a fall: {held['body']} of {n_runs} runs with the body rate.", "",
                    "![footfalls](fig5_footfalls.png)", "", "![footfalls, all gaits](fig5_footfalls_all.png)", ""]


def _report_cases(res) -> list[str]:
    runs = res["runs"]
    lines = []
    for g in CASE_GAITS:
        for case in CASES:
            r = runs[f"{g}/{case}"]
            out = f"falls at {r['fall_time']:.1f} s" if r["fallen"] else "no fall"
            lines.append(f"| {g} | {case} | {out} | {r['solves']} | {r['failures']} | "
                         f"{r['iterations_mean']:.1f} ± {r['iterations_std']:.1f} | "
                         f"{r['solve_ms_mean']:.2f} ± {r['solve_ms_std']:.2f} |")
    fastest = {g: min(CASES, key=lambda c: runs[f"{g}/{c}"]["solve_ms_mean"]) for g in CASE_GAITS}
    steadiest = {g: min(CASES, key=lambda c: runs[f"{g}/{c}"]["solve_ms_std"]) for g in CASE_GAITS}
    return lines + ["", "Fastest case per gait: " + ", ".join(f"{g} {c}" for g, c in fastest.items())
                    + "; least variable: " + ", ".join(f"{g} {c}" for g, c in steadiest.items()) + ".", "",
                    "![case footsteps](fig6_case_footsteps.png)", "",
                    "![case solve times](fig7_case_solve_times.png)", ""]


def _report_push(res) -> list[str]:
    return [f"| {r['speed']:g} | {r['phase']} | {_fmt(r['recovered'])} | {_fmt(r['recovery_s'], 2)} | "
            f"{r['peak_roll']:.2f} | {r['peak_pitch']:.2f} | {r['reach_events']} |" for r in res["runs"].values()
            ] + ["", "![push footsteps](fig8_push_footsteps.png)", "", "![push states](fig9_push_states.png)", ""]


def _report_ramp(res) -> list[str]:
    r = res["run"]
    m = r["midpoint"]
    rows = [("fell", "no", lambda x: _fmt(x["fallen"])),
            ("mean abs speed error after 1 s (m/s)", "—", lambda x: f"{x['mean_speed_error']:.4f}"),
            (f"speed over the last {RAMP_STEADY:g} s (m/s)", "1", lambda x: f"{x['final_speed']:.3f}"),
            ("steady pitch (deg, + nose-down)", "≈ 5", lambda x: f"{x['steady_pitch_deg']:.1f}"),
            ("peak roll (deg)", "≲ 1", lambda x: f"{x['peak_roll_deg']:.2f}"),
            (f"peak roll over the last {RAMP_STEADY:g} s, at 1 m/s (deg)", "—",
             lambda x: f"{x['steady_peak_roll_deg']:.2f}")]
    transient = r["steady_peak_roll_deg"] < 0.9 * r["peak_roll_deg"]
    follows_pitch = m["peak_roll_deg"] < 0.5 * r["peak_roll_deg"]
    return ([f"| {name} | {paper} | {cell(r)} | {cell(m)} |" for name, paper, cell in rows]
            + ["",
               "The steady pitch is the lever-arm artefact of SPEC §3 (compare the midpoint-arm column); the "
               "paper's ≈ 5° is the same effect. "
               f"The peak roll is {'' if transient else 'not '}a transient: the steady 1 m/s trot of the last "
               f"{RAMP_STEADY:g} s rolls up to {r['steady_peak_roll_deg']:.2f}°. With the midpoint arm the peak "
               f"roll is {m['peak_roll_deg']:.2f}°"
               + (", so the roll goes with the nose-down pitch." if follows_pitch else "."), "",
               "![ramp](fig10_ramp.png)", ""])


def _report_turn(res) -> list[str]:
    r = res["run"]
    lines = [f"| {name} | {t['commanded']:+.1f} | {t['mean_yaw_rate']:+.3f} | {t['mean_roll']:+.3f} | "
             f"{t['peak_abs_roll']:.3f} | {_fmt(t['leans_into_turn'])} |" for name, t in r["turns"].items()]
    return lines + ["", f"Fell: {_fmt(r['fallen'])}; mean |speed error| after 1 s {r['mean_speed_error']:.4f} m/s. "
                    "Yaw rate is the world-z rate of the body (differenced yaw at division ends) averaged over the "
                    "second half of each turn.", "", "![turn](fig11_turn.png)", ""]


def provenance() -> str:
    """What produced a report: ``commit <git describe --always --dirty>`` of this checkout.

    Falls back to ``jaxmpc <version>`` where the package is not inside its own git
    checkout (an installed copy, no git): a checkout that merely encloses an
    installed package must not be reported as its commit.
    """
    import subprocess

    from jaxmpc import __version__

    package = os.path.dirname(os.path.realpath(__file__))

    def git(*args):
        done = subprocess.run(("git", "-C", package) + args, capture_output=True, text=True, timeout=10,
                              check=True)
        return done.stdout.strip()

    try:
        top = git("rev-parse", "--show-toplevel")
        if os.path.realpath(os.path.join(top, "jaxmpc")) != package:
            raise RuntimeError("the enclosing checkout is not jaxmpc's")
        return f"commit {git('describe', '--always', '--dirty')}"
    except (OSError, subprocess.SubprocessError, RuntimeError):
        return f"jaxmpc {__version__} (not a git checkout)"


_GAIT_COLUMNS = ("gait", "speed (m/s)", "paper arm (eq. 9)", "speed error", "max roll / pitch (rad)",
                 "mean pitch (rad)", "midpoint arm", "speed error", "max roll / pitch (rad)", "mean pitch (rad)")


class _Section(NamedTuple):
    """A section of the report: what the paper (and SPEC) claim, then the table and text measured here."""

    title: str
    claim: str
    columns: tuple[str, ...]
    body: Callable[[dict], list[str]]  # experiment result -> the table's rows and what follows them


_SECTIONS = {
    "gaits": _Section(
        "Gaits with one weight set (Fig. 5)",
        "Paper: one set of Table I weights stabilises every gait; the issue asks 20 s without a fall at "
        "1 m/s for every gait, and at 2 m/s for trot, bound and rotary gallop, with mean |speed error| "
        f"≤ {SPEED_TOL} m/s after the first second.", _GAIT_COLUMNS, _report_gaits),
    "cases": _Section(
        "Table III: seeds A–D (Figs. 6–7)",
        "Paper: case D (seed f_ref and r_ref, R of Table I) is the fastest and least variable in every "
        "gait; case A fell. SPEC §9 measured IPOPT iterations on the trot: "
        + ", ".join(f"{k} {v}" for k, v in IPOPT_ITERATIONS.items())
        + ", and case A did not fall with IPOPT. Every solve below uses its case's seed (no warm start); "
        f"A–C set R = 0. Solve times: each solve re-run alone, best of {SOLVE_REPEATS} repeats; mean ± std "
        "over the run's solves.",
        ("gait", "case", "outcome", "solves", "failed solves", "iterations mean ± std", "solve ms mean ± std"),
        _report_cases),
    "push": _Section(
        "Push recovery (Figs. 8–9)",
        "Paper: the trot recovers from `J = (−23.1, 8.25, 0)` N s. SPEC §9: with the reach margin it "
        "recovers from 0, 0.5 and 1.0 m/s pushed in either phase, peak roll about 0.5 rad. Recovered "
        f"means no fall and |speed error| below {RECOVERY_SPEED} m/s from at most {RECOVERY_TIME:g} s "
        "after the push on.",
        ("speed (m/s)", "pushed at phase", "recovered", f"speed error < {RECOVERY_SPEED:g} m/s after (s)",
         "peak roll (rad)", "peak pitch (rad)", "reach events"), _report_push),
    "ramp": _Section(
        "Acceleration to 1 m/s (Fig. 10)",
        "Paper: the trot tracks a ramp to 1 m/s; pitch settles near 5° nose-down, roll within about 1°.",
        ("measure", "paper", "measured", "midpoint arm"), _report_ramp),
    "turn": _Section(
        "Turning bound at 2 m/s (Fig. 11)",
        "Paper: the bound tracks left and right turns and rolls into them (SPEC §9: up to ~0.3 rad).",
        ("turn", "commanded yaw rate (rad/s)", "mean yaw rate (rad/s)", "mean roll (rad)", "peak roll (rad)",
         "leans into the turn"), _report_turn),
}


def write_report(results: dict, path: str, *, figure_dir: str, header: list[str]) -> str:
    """Write the Markdown report of :func:`reproduce` (figures linked relative to ``path``)."""
    rel = os.path.relpath(figure_dir, os.path.dirname(os.path.abspath(path)) or ".")
    lines = list(header)
    for name in EXPERIMENTS:
        if name in results:
            section = _SECTIONS[name]
            block = [f"## {section.title}", "", section.claim, ""] + _table_head(section.columns)
            block += section.body(results[name])
            if rel != ".":
                block = [line.replace("](fig", f"]({rel}/fig") for line in block]
            lines += block
    with open(path, "w") as fh:
        fh.write("\n".join(lines).rstrip() + "\n")
    return path


def reproduce(out: str, *, quick: bool = False, only: tuple[str, ...] | None = None, doc: str | None = None,
              progress: bool = True) -> dict:
    """Run the paper's experiments, write figures and the report, return the numbers.

    Args:
        out: folder for the figures, ``results.json`` and (default) the report.
        quick: short durations (a smoke run; the report says so).
        only: a subset of :data:`EXPERIMENTS`.
        doc: report path (default ``out/reproduction.md``).
        progress: show a progress bar with an ETA (tqdm) on stderr.

    Returns:
        ``{experiment: {...}}`` as written to ``out/results.json``.
    """
    import json
    import platform

    names = EXPERIMENTS if only is None else tuple(only)
    unknown = [n for n in names if n not in EXPERIMENTS]
    if unknown:
        raise ValueError(f"unknown experiments {unknown}; choose from {EXPERIMENTS}")
    os.makedirs(out, exist_ok=True)
    sizes = QUICK if quick else FULL
    from tqdm.auto import tqdm

    bar = tqdm(total=sum(_WEIGHT[n] for n in names), disable=not progress, unit="work",
               bar_format="{l_bar}{bar}| {elapsed}<{remaining}")
    results: dict[str, Any] = {}
    started = time.perf_counter()
    wall = {}
    try:
        for name in names:
            bar.set_description(name)
            t0 = time.perf_counter()
            results[name] = _RUNNERS[name](sizes, out, lambda msg: bar.write(msg) if progress else None)
            wall[name] = time.perf_counter() - t0
            bar.update(_WEIGHT[name])
    finally:
        bar.close()
    import jax as _jax

    from jaxmpc import __version__

    header = [
        "# Reproduction of Sec. IV",
        "",
        "Generated by `jaxmpc reproduce" + (" --quick" if quick else "") + f"` from {provenance()} on "
        + time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()) + "; do not edit by hand. "
        + ("**Quick run: durations are shortened; numbers are a smoke test, not the reproduction.** " if quick
           else "")
        + f"jaxmpc {__version__}, jax {_jax.__version__}, {_jax.default_backend()} "
        f"({os.cpu_count()} logical CPUs, {platform.processor() or platform.machine()}), "
        f"float{64 if _jax.config.jax_enable_x64 else 32}. Wall time per experiment (s): "
        + ", ".join(f"{k} {v:.0f}" for k, v in wall.items()) + f"; total {time.perf_counter() - started:.0f}.",
        "",
        "Defaults everywhere: Table I weights, Table II body, SPEC §4 gait timings, N = 2 (gallops N = 3), "
        "K = 4, RK4 truth at ≤ 1 ms, every solve seeded as Table III case D (no warm start), "
        "paper lever arm unless a column says midpoint, the MPC's ω measured as Euler-angle rates "
        "(eqs. 7–8) unless a table says body rate.",
        "",
    ]
    doc = os.path.join(out, "reproduction.md") if doc is None else doc
    write_report(results, doc, figure_dir=out, header=header)
    with open(os.path.join(out, "results.json"), "w") as fh:
        json.dump(json_ready(results), fh, indent=2, sort_keys=True)
    return results
