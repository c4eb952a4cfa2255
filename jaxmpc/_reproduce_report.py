"""The report of :func:`jaxmpc._reproduce.reproduce`: each claim of the paper beside the number measured here."""

from __future__ import annotations

import math
import os
from typing import Callable, NamedTuple

from jaxmpc._files import atomic_write
from jaxmpc._reproduce_experiments import (
    CASE_GAITS,
    CASES,
    EXPERIMENTS,
    IPOPT_ITERATIONS,
    RAMP_STEADY,
    RECOVERY_SPEED,
    RECOVERY_TIME,
    SOLVE_REPEATS,
    SPEED_TOL,
    VARIANTS,
    gait_runs,
)

__all__ = ["provenance", "write_report"]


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
    fell = [(g, v) for g, v in gait_runs()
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
             f"{_gait_cells(runs[f'{g}@{v:g}/midpoint'])} |" for g, v in gait_runs()]
    n_runs = len(gait_runs())
    held = {name: sum(not runs[f"{g}@{v:g}/{name}"]["fallen"] for g, v in gait_runs()) for name in VARIANTS}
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
    lines += [f"| {g} | {v:g} | {_gait_cells(runs[f'{g}@{v:g}/body'])} |" for g, v in gait_runs()]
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

    def best(key):
        return ", ".join(f"{g} {min(CASES, key=lambda c: runs[f'{g}/{c}'][key])}" for g in CASE_GAITS)

    # Iteration counts do not depend on the machine's speed; solve times do (and differ between cases by
    # less than they drift between runs where the iteration counts are close).
    return lines + ["", f"Fastest case per gait: {best('solve_ms_mean')}; least variable: {best('solve_ms_std')}. "
                    f"Fewest iterations per solve: {best('iterations_mean')}; least variable: "
                    f"{best('iterations_std')}.", "",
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


def _seed_cells(run) -> str:
    verdict = _outcome(run)
    if "recovered" in run and not run["fallen"]:
        verdict = "recovers" if run["recovered"] else "no fall, does not recover"
    return (f"{verdict} | {_fmt(run['mean_speed_error'])} | {_fmt(run['max_abs_roll'], 2)} / "
            f"{_fmt(run['max_abs_pitch'], 2)} | {run['iterations']:.2f}")


def _verdict(run) -> tuple:
    """What the report concludes from a run, as its cell shows it: fell (and when, to 0.1 s); else recovered from
    its push (a pushed run), or held its speed."""
    if run["fallen"]:
        return ("falls", round(run["fall_time"], 1))
    if "recovered" in run:
        return ("recovers", run["recovered"])
    return ("holds" if run["mean_speed_error"] <= SPEED_TOL else "no fall",)


def _same_conclusion(a, b) -> bool:
    return _verdict(a) == _verdict(b)


def _report_seed(res) -> list[str]:
    runs, paper, default = res["runs"], res["paper_seed"], res["default_seed"]
    lines = [f"| {name} | {_seed_cells(r[paper])} | {_seed_cells(r[default])} | "
             f"{'yes' if _same_conclusion(r[paper], r[default]) else '**no**'} |" for name, r in runs.items()]
    same = sum(_same_conclusion(r[paper], r[default]) for r in runs.values())
    # A run that falls within its first second has no speed error (NaN): the largest difference is over the others.
    gaps = [abs(r[paper]["mean_speed_error"] - r[default]["mean_speed_error"]) for r in runs.values()
            if not (r[paper]["fallen"] or r[default]["fallen"])]
    worst = f"{max(gaps):.2g} m/s" if gaps else "— (every run fell)"
    its = {seed: sum(r[seed]["iterations"] for r in runs.values()) / len(runs) for seed in (paper, default)}
    return lines + ["", f"The same conclusion in {same} of {len(runs)} runs; mean |speed error| differs by at "
                    f"most {worst} over the runs that fell with neither seed; iterations per solve, averaged over "
                    f"the runs: {its[paper]:.2f} (case {paper}) and {its[default]:.2f} (the default).", ""]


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
    "seed": _Section(
        "The library's default seed",
        "Every experiment above seeds each solve as Table III case D, the paper's setting. The library's "
        "default (`LoopConfig().seed`, `\"cycle\"`) starts each solve from the solution at the same gait phase "
        "one gait cycle earlier, moved with the robot, where that scores no worse than case D "
        "(docs/closed_loop.md): a warm start of the same problems. Here the gait (paper arm), push, ramp and "
        "turn runs are run again with both seeds; a conclusion is the run's verdict: holds its speed, or "
        "recovers from its push, or falls (a fall 0.1 s earlier or later is another conclusion).",
        ("run", "case D", "speed error", "max roll / pitch (rad)", "iterations per solve", "default seed",
         "speed error", "max roll / pitch (rad)", "iterations per solve", "same conclusion"), _report_seed),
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
    text = "\n".join(lines).rstrip() + "\n"
    atomic_write(path, lambda fh: fh.write(text.encode()))
    return path
