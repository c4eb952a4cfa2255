"""The reproduction's measures and report (the experiments themselves run in `jaxmpc reproduce`).

Running all the experiments compiles a dozen closed loops, which is too slow for
the suite; the full run's numbers are in docs/reproduction.md.  Here the pieces
that turn rollouts into claims are checked on data with known answers, the
series extraction on a real rollout of the shared test configuration, and the
cheapest experiment (the turning bound, one compiled loop) runs at ``--quick``
size with its conclusions asserted.
"""

import math

import numpy as np
import pytest

from jaxmpc import _reproduce as rp
from jaxmpc import _reproduce_experiments as ex
from jaxmpc import _reproduce_report as rr
from jaxmpc._experiments import simulate
from jaxmpc._scenario import LoopConfig, make_pushes, ramp_commands, standing_start

CONFIG = LoopConfig(duration=3.0)  # as tests/test_closed_loop.py: one compiled loop for both modules


def test_recovery_time():
    t = np.arange(0.0, 5.0, 0.1)
    err = np.where((t >= 2.0) & (t < 3.05), 0.5, 0.01)  # pushed at 2 s, back under 0.1 from 3.1 s
    assert ex.recovery_time(t, err, 2.0) == pytest.approx(1.1)
    assert ex.recovery_time(t, np.full_like(t, 0.01), 2.0) == 0.0
    assert math.isinf(ex.recovery_time(t, np.where(t >= 2.0, 0.5, 0.0), 2.0))  # never recovers
    assert math.isinf(ex.recovery_time(t, err, 9.0))  # no sample after the push


def test_turn_schedule_windows_lie_inside_the_turns():
    commands, windows = ex.turn_schedule(12.0)
    times, values = np.asarray(commands.times), np.asarray(commands.values)
    for t0, t1, rate in windows:
        assert t0 < t1
        for t in np.linspace(t0, t1, 7):
            assert np.interp(t, times, values[:, 2]) == pytest.approx(rate)
    assert [w[2] for w in windows] == [1.0, -1.0]


def test_division_series_of_a_rollout():
    sc = standing_start("trot", 1.0, pushes=make_pushes([np.inf], [[0.0, 0.0, 0.0]]),
                        commands=ramp_commands([1.0, 2.0], [[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]]))
    r = simulate(sc, CONFIG)
    s = ex.division_series(r)
    n = 12 * CONFIG.divisions + 1  # t = 0 and every division end
    assert all(np.shape(v) == (n,) for v in s.values())
    np.testing.assert_allclose(s["t"][-1], CONFIG.duration)
    np.testing.assert_allclose(s["desired_speed"][1:], 1.0, atol=1e-12)
    np.testing.assert_allclose(s["speed_error"], s["speed"] - s["desired_speed"])
    assert np.max(np.abs(s["speed_error"][s["t"] >= 1.0])) < 0.05
    assert np.max(np.abs(s["yaw_rate"])) < 0.05  # straight line


def _fake_results():
    gait = {"fallen": False, "fall_time": math.inf, "mean_speed_error": 0.002, "max_abs_roll": 0.05,
            "max_abs_pitch": 0.1, "mean_pitch": 0.05, "reach_events": 0, "failures": 0, "iterations": 6.0}
    runs = {}
    for g, v in ex.gait_runs():
        for name in ex.VARIANTS:
            runs[f"{g}@{v:g}/{name}"] = {**gait, "gait": g, "speed": v, "variant": name}
    runs["pronk@1/paper"].update(fallen=True, fall_time=18.4)
    runs["trot@2/body"].update(fallen=True, fall_time=6.9)
    case = {"fallen": False, "fall_time": math.inf, "mean_speed_error": 0.01, "failures": 0, "solves": 20,
            "iterations_mean": 6.0, "iterations_std": 1.0, "solve_ms_mean": 4.0, "solve_ms_std": 0.5,
            "solve_ms_median": 4.0}
    cases = {f"{g}/{c}": {**case, "solve_ms_mean": 4.0 + "DCBA".index(c), "iterations_mean": 6.0 + "BDCA".index(c)}
             for g in ex.CASE_GAITS for c in "ABCD"}
    push = {f"{v:g}/phase{p}": {"speed": v, "phase": p, "push_time": 2.0, "fallen": False, "recovery_s": 0.8,
                                "recovered": True, "peak_roll": 0.5, "peak_pitch": 0.3, "reach_events": 1}
            for v in (0.0, 0.5, 1.0) for p in (0, 1)}
    ramp = {"fallen": False, "mean_speed_error": 0.005, "final_speed": 0.999, "steady_pitch_deg": 6.7,
            "peak_roll_deg": 1.0, "steady_peak_roll_deg": 1.0}
    ramp["midpoint"] = {**ramp, "steady_pitch_deg": -0.5, "peak_roll_deg": 0.4, "steady_peak_roll_deg": 0.4}
    turn = {"fallen": False, "mean_speed_error": 0.003, "turns": {
        "left": {"commanded": 1.0, "mean_yaw_rate": 0.93, "mean_roll": -0.04, "peak_abs_roll": 0.2,
                 "leans_into_turn": True},
        "right": {"commanded": -1.0, "mean_yaw_rate": -0.92, "mean_roll": 0.04, "peak_abs_roll": 0.2,
                  "leans_into_turn": True}}}
    measures = {"fallen": False, "fall_time": math.inf, "mean_speed_error": 0.001, "max_abs_roll": 0.06,
                "max_abs_pitch": 0.14, "failures": 0, "reach_events": 0, "iterations": 6.0}
    early = {**measures, "fallen": True, "fall_time": 0.7, "mean_speed_error": math.nan}  # no speed error
    pushed = {**measures, "recovered": True}
    seed = {"stand at 1 m/s": {"D": early, "cycle": early},
            "trot at 1 m/s": {"D": measures, "cycle": {**measures, "iterations": 4.0}},
            # both recover: the speed errors either side of the gait table's 0.05 m/s do not make a difference
            "push, trot at 0.5 m/s, phase 1": {"D": {**pushed, "mean_speed_error": 0.045},
                                               "cycle": {**pushed, "mean_speed_error": 0.055}},
            "bound at 2 m/s": {"D": measures, "cycle": {**measures, "fallen": True, "fall_time": 3.04}},
            "push, trot at 1 m/s, phase 0": {"D": {**measures, "mean_speed_error": 0.15, "recovered": True},
                                             "cycle": {**measures, "mean_speed_error": 0.15, "recovered": False}}}
    return {"gaits": {"runs": runs}, "cases": {"runs": cases}, "push": {"runs": push}, "ramp": {"run": ramp},
            "turn": {"run": turn}, "seed": {"runs": seed, "paper_seed": "D", "default_seed": "cycle"}}


def test_report_states_the_measured_numbers(tmp_path):
    doc = tmp_path / "docs" / "reproduction.md"
    doc.parent.mkdir()
    figures = tmp_path / "figures"
    rr.write_report(_fake_results(), str(doc), figure_dir=str(figures), header=["# title", ""])
    text = doc.read_text()
    assert "| pronk | 1 | falls at 18.4 s |" in text
    assert "Without a fall: 12 of 13 runs with the paper's arm, 13 of 13 with the midpoint arm." in text
    assert "| trot | 2 | falls at 6.9 s |" in text
    assert "Without a fall: 12 of 13 runs with the body rate." in text
    assert "Fastest case per gait: trot D, bound D, rotary_gallop D" in text
    assert "Fewest iterations per solve: trot B, bound B, rotary_gallop B" in text
    assert "| 6.7 |" in text and "+0.930" in text
    assert "](../figures/fig5_footfalls.png)" in text  # figures linked relative to the report


def test_seed_section_flags_a_changed_conclusion(tmp_path):
    doc = tmp_path / "reproduction.md"
    rr.write_report(_fake_results(), str(doc), figure_dir=str(tmp_path), header=["# title", ""])
    text = doc.read_text()
    assert "| trot at 1 m/s | holds | 0.001 | 0.06 / 0.14 | 6.00 | holds | 0.001 | 0.06 / 0.14 | 4.00 | yes |" in text
    assert "| bound at 2 m/s | holds |" in text and "| falls at 3.0 s |" in text
    assert "| recovers |" in text and "| no fall, does not recover |" in text
    assert text.count("| **no** |") == 2
    assert "The same conclusion in 3 of 5 runs; mean |speed error| differs by at most 0.01 m/s" in text
    assert "6.00 (case D) and 5.60 (the default)" in text


def test_unknown_experiment_is_rejected(tmp_path):
    with pytest.raises(ValueError, match="unknown experiments"):
        rp.reproduce(str(tmp_path), only=("fig12",), progress=False)


def test_report_names_the_runs_the_body_rate_drops(tmp_path):
    doc = tmp_path / "reproduction.md"
    rr.write_report(_fake_results(), str(doc), figure_dir=str(tmp_path), header=["# title", ""])
    text = doc.read_text()
    # trot@2 falls with the body rate only; the paper-arm pronk also falls with Euler rates, so it is not named
    assert "hold with Euler rates: trot at 2 m/s (falls at 6.9 s; with Euler rates mean pitch 0.05 rad" in text
    assert "pronk at 1 m/s" not in text


def test_provenance_names_the_commit_or_the_version(monkeypatch):
    import subprocess

    from jaxmpc import __version__

    assert rr.provenance().startswith(("commit ", f"jaxmpc {__version__}"))

    def no_git(*args, **kwargs):
        raise FileNotFoundError("git")

    monkeypatch.setattr(subprocess, "run", no_git)
    assert rr.provenance() == f"jaxmpc {__version__} (not a git checkout)"


# The turning bound (Fig. 11) at --quick size: one 3 s rollout, the cheapest experiment
# (one compiled loop).  Measured: no fall; mean yaw rates +0.84 and -0.72 rad/s over the
# second half of the +1 and -1 rad/s turns (0.75 s quarters at quick size, so the turn
# is still building up); mean roll -0.12 / +0.03 rad (leaning in); peak |roll| 0.24 rad;
# mean |speed error| 0.0040 m/s.
TURN_MIN_RATE = 0.6  # rad/s: below both measured rates by a margin of ~0.1
TURN_MAX_ROLL = 0.3  # rad: SPEC §9's "up to ~0.3 rad"
TURN_SPEED_TOL = 0.012  # m/s: 3x the measured mean |speed error|


def test_quick_turn_experiment(tmp_path):
    import json

    res = rp.reproduce(str(tmp_path), quick=True, only=("turn",), progress=False)
    assert list(res) == ["turn"]
    run = res["turn"]["run"]
    assert not run["fallen"]
    assert run["mean_speed_error"] <= TURN_SPEED_TOL
    assert set(run["turns"]) == {"left", "right"}
    for name, turn in run["turns"].items():
        rate = turn["commanded"]
        assert turn["leans_into_turn"], (name, turn["mean_roll"])
        assert -np.sign(rate) * turn["mean_roll"] > 0
        # Turns the commanded way, at most a little faster than commanded.
        assert TURN_MIN_RATE <= np.sign(rate) * turn["mean_yaw_rate"] <= 1.1, (name, turn["mean_yaw_rate"])
        assert turn["peak_abs_roll"] <= TURN_MAX_ROLL
    # The results, the figure and the report say the same.
    saved = json.loads((tmp_path / "results.json").read_text())
    assert saved["turn"]["run"]["turns"]["left"]["mean_yaw_rate"] == pytest.approx(
        run["turns"]["left"]["mean_yaw_rate"], rel=1e-12)
    assert (tmp_path / "fig11_turn.png").stat().st_size > 0
    text = (tmp_path / "reproduction.md").read_text()
    assert "Quick run" in text and "## Turning bound at 2 m/s (Fig. 11)" in text
    for turn in run["turns"].values():
        assert f"| {turn['mean_yaw_rate']:+.3f} |" in text
