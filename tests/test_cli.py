"""The main job: ``jaxmpc run`` writes a summary, plots and an animation; argument errors of the commands."""

import json

import pytest

from jaxmpc._cli import main


def test_run_writes_summary_plots_and_gif(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["run", "--gait", "trot", "--speed", "0.5", "--duration", "1.5", "--push", "0.5:-5,2,0",
                 "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "mean_speed_error" in text and "solve_ms" in text
    s = json.loads((out / "summary.json").read_text())
    for key in ("fallen", "mean_speed_error", "max_abs_roll", "max_abs_pitch", "solves", "solve_ms", "iterations",
                "reach_events"):
        assert key in s, key
    assert s["fallen"] is False and s["solves"] == 6
    for name in ("states.png", "footfalls.png", "animation.gif"):
        assert (out / name).stat().st_size > 1000, name


@pytest.mark.parametrize("argv, match", [
    (["run", "--gait", "gallumph"], "unknown gait"),
    (["run", "--duration", "-1"], "duration"),
    (["run", "--push", "1.0:1,2"], "--push"),
    (["reproduce", "--only", "fig12", "--no-progress"], "unknown experiments"),
])
def test_run_bad_arguments(argv, match, capsys, tmp_path):
    assert main(argv + ["--out", str(tmp_path)]) == 2
    assert match in capsys.readouterr().err
