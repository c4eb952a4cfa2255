"""The main job: ``jaxmpc run`` writes a summary, plots and an animation; argument errors of the commands."""

import json
import pathlib

import pytest

from jaxmpc._cli import compilation_cache_dir, main


RUN = ["run", "--gait", "trot", "--speed", "0.5", "--duration", "1.5", "--push", "0.5:-5,2,0"]


def test_run_writes_summary_plots_and_gif(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(RUN + ["--time-solves", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "mean_speed_error" in text and "solve_ms" in text and "timing each of the 6 solves" in text
    s = json.loads((out / "summary.json").read_text())
    for key in ("fallen", "mean_speed_error", "max_abs_roll", "max_abs_pitch", "solves", "solve_ms", "iterations",
                "reach_events"):
        assert key in s, key
    assert s["fallen"] is False and s["solves"] == 6
    assert s["seed"] == "cycle"  # LoopConfig's default
    assert s["solve_ms"]["source"] == "per_solve" and 0 < s["solve_ms"]["median"] < 1e3
    for name in ("states.png", "footfalls.png", "animation.gif"):
        assert (out / name).stat().st_size > 1000, name


def test_run_times_the_solves_only_when_asked(tmp_path, capsys):
    """Without ``--time-solves`` there is no second pass, and the summary says the solves were not timed."""
    out = tmp_path / "run"
    assert main(RUN + ["--no-gif", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "timing each" not in text and "not timed (--time-solves" in text
    s = json.loads((out / "summary.json").read_text())
    assert s["solve_ms"] == {"mean": None, "std": None, "median": None, "source": "none"}
    assert s["solves"] == 6 and not (out / "animation.gif").exists()


def test_a_second_run_loads_its_programs(tmp_path, capsys, monkeypatch):
    """The run's programs are kept whole in the cache folder; a second run compiles none and writes the same summary."""
    from jaxmpc import _executables

    first, second = tmp_path / "first", tmp_path / "second"
    assert main(RUN + ["--no-gif", "--out", str(first)]) == 0
    assert list(pathlib.Path(compilation_cache_dir(), "executables").glob("*.jaxexe"))
    monkeypatch.setattr(_executables, "_store", lambda key, compiled: pytest.fail("compiled again"))
    assert main(RUN + ["--no-gif", "--out", str(second)]) == 0
    capsys.readouterr()
    assert (first / "summary.json").read_text() == (second / "summary.json").read_text()


def test_run_with_the_sqp_solver(tmp_path, capsys):
    """``--method sqp`` runs the loop with SQP (one more compiled loop); the summary says which solver ran."""
    out = tmp_path / "sqp"
    assert main(["run", "--gait", "trot", "--speed", "0.5", "--duration", "1", "--out", str(out), "--no-gif",
                 "--method", "sqp"]) == 0
    assert "sqp solver" in capsys.readouterr().out
    s = _strict_json((out / "summary.json").read_text())
    assert s["method"] == "sqp" and s["fallen"] is False and s["solves"] > 0 and s["failures"] == 0


@pytest.mark.parametrize("argv, match", [
    (["run", "--gait", "gallumph"], "unknown gait"),
    (["run", "--duration", "-1"], "duration"),
    (["run", "--push", "1.0:1,2"], "--push"),
    (["reproduce", "--only", "fig12", "--no-progress"], "unknown experiments"),
    (["run", "--seed", "E"], "--seed"),
])
def test_run_bad_arguments(argv, match, capsys, tmp_path):
    assert main(argv + ["--out", str(tmp_path)]) == 2
    assert match in capsys.readouterr().err


# ----------------------------------------------------------------------------
# First run and bad input: every user error is one line naming the flag or file, exit 2, before any work.


def _strict_json(text):
    def refuse(name):
        raise AssertionError(f"not strict JSON: {name}")

    return json.loads(text, parse_constant=refuse)


def test_run_owns_its_folder_and_writes_strict_json(tmp_path, capsys):
    """The same run as above (its compiled loop is reused), into a folder holding an older GIF, with --no-gif."""
    out = tmp_path / "run"
    out.mkdir()
    (out / "animation.gif").write_bytes(b"stale")
    assert main(["run", "--gait", "trot", "--speed", "0.5", "--duration", "1.5", "--push", "0.5:-5,2,0",
                 "--out", str(out), "--no-gif"]) == 0
    assert not (out / "animation.gif").exists()  # no stale GIF beside the new summary
    s = _strict_json((out / "summary.json").read_text())
    assert s["fall_time"] is None and s["fallen"] is False  # not Infinity
    assert isinstance(s["solves"], int)
    assert s["pushes"] == [{"time": 0.5, "impulse": [-5.0, 2.0, 0.0], "applied_at": 0.5}]


@pytest.mark.parametrize("argv, match", [
    (["run", "--speed", "nan"], "--speed must be a finite number"),
    (["run", "--speed", "40"], "--speed must be in [-5, 5]"),
    (["run", "--yaw-rate", "inf"], "--yaw-rate must be a finite number"),
    (["run", "--duration", "inf"], "--duration must be a finite number > 0"),
    (["run", "--duration", "1e12"], "GiB"),
    (["run", "--duration", "1", "--push", "9:1,0,0"], "--push at 9.0 s: must be in [0, --duration 1.0)"),
    (["run", "--push", "nan:1,0,0"], "--push nan:1.0,0.0,0.0: time and impulse must be finite"),
    (["run", "--weights", "missing.toml"], "--weights"),
    (["run", "--method", "newton"], "--method must be one of ('interior_point', 'sqp'), got 'newton'"),
    (["run", "--lever-arm", "long"], "--lever-arm must be one of ('paper', 'midpoint'), got 'long'"),
    (["run", "--angular-rate", "world"], "--angular-rate must be one of ('euler', 'body'), got 'world'"),
    (["solve", "any.npz", "--method", "newton"], "--method must be one of ('interior_point', 'sqp'), got 'newton'"),
    (["tune", "--resume", "somewhere", "--out", "elsewhere"], "--resume DIR continues DIR: not with --out"),
    (["problem", "--gait", "trot", "--horizon", "0"], "--horizon must be an integer in [1, 8]"),
    (["problem", "--gait", "trot", "--seed", "-3"], "--seed must be an integer in [0,"),
    (["problem", "--gait", "trot", "--phase", "7"], "--phase must be an integer in [0, 1]"),
    (["problem", "--gait", "trot", "--divisions", "0"], "--divisions must be an integer in [1, 64]"),
    (["problem", "--gait", "trot", "--speed", "nan"], "--speed must be a finite number"),
])
def test_flags_are_named_in_one_line(argv, match, capsys, tmp_path):
    argv = argv + (["--out", str(tmp_path / "o.npz")] if argv[0] == "problem" else ["--out", str(tmp_path / "o")])
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert match in err, err
    assert len(err.strip().splitlines()) == 1, err


def test_a_bad_weights_file_keeps_the_previous_results(tmp_path, capsys):
    out = tmp_path / "o"
    out.mkdir()
    (out / "summary.json").write_text("{}")
    assert main(["run", "--weights", str(tmp_path / "missing.toml"), "--out", str(out)]) == 2
    assert (out / "summary.json").read_text() == "{}"


def test_damaged_compressed_file_is_named(tmp_path, capsys):
    import numpy as np

    good = tmp_path / "good.npz"
    assert main(["problem", "--gait", "trot", "--out", str(good)]) == 0
    packed = tmp_path / "packed.npz"
    np.savez_compressed(packed, **dict(np.load(good)))
    raw = bytearray(packed.read_bytes())
    start = raw.find(b"x0.npy") + 40
    raw[start:start + 40] = bytes(40)  # zero part of the deflate stream
    packed.write_bytes(bytes(raw))
    capsys.readouterr()
    assert main(["solve", str(packed)]) == 2
    err = capsys.readouterr().err
    assert "packed.npz" in err and len(err.strip().splitlines()) == 1, err


def test_solve_refuses_bad_iterations_before_reading(tmp_path, capsys):
    assert main(["solve", str(tmp_path / "any.npz"), "--max-iterations", "-5"]) == 2
    assert "--max-iterations must be an integer in [1, 10000]" in capsys.readouterr().err


def test_outputs_are_checked_before_the_work(tmp_path, capsys):
    afile = tmp_path / "afile"
    afile.write_text("x")
    assert main(["run", "--out", str(afile)]) == 2
    assert "--out" in capsys.readouterr().err
    folder = tmp_path / "folder.npz"
    folder.mkdir()
    assert main(["problem", "--gait", "trot", "--out", str(folder)]) == 2
    assert "is a folder" in capsys.readouterr().err
    assert main(["solve", str(tmp_path / "in.npz"), "--out", str(afile / "x.npz")]) == 2  # under a file: no folder
    assert "--out" in capsys.readouterr().err


def test_problem_out_gets_its_extension_and_folder(tmp_path, capsys):
    target = tmp_path / "new" / "qnoext"
    assert main(["problem", "--gait", "trot", "--out", str(target)]) == 0
    assert f"wrote {target}.npz" in capsys.readouterr().out
    assert (tmp_path / "new" / "qnoext.npz").is_file() and not target.exists()
    assert not [p for p in (tmp_path / "new").iterdir() if p.name.startswith(".tmp")]  # atomic: no leftovers


def _damaged(tmp_path):
    """Problem files damaged the ways a user meets them, with what the message must say."""
    import numpy as np

    good = tmp_path / "good.npz"
    assert main(["problem", "--gait", "trot", "--speed", "1.0", "--out", str(good)]) == 0
    raw = good.read_bytes()
    d = dict(np.load(good))
    cases = {}

    def write(name, data, match):
        path = tmp_path / name
        if isinstance(data, bytes):
            path.write_bytes(data)
        else:
            np.savez(path, **data)
        cases[name] = match

    write("empty.npz", b"", "is empty")
    write("truncated.npz", raw[: len(raw) // 2], "damaged or truncated")
    crc = bytearray(raw)
    crc[raw.find(b"x0.npy") + 200] ^= 0xFF
    write("crc.npz", bytes(crc), "is damaged: key 'x0'")
    np.save(tmp_path / "single.npy", np.zeros(3))
    cases["single.npy"] = "single .npy array"
    write("text.npz", b"hello, not a problem", "not an .npz archive")
    write("object.npz", {**d, "note": np.array([{"a": 1}], dtype=object)}, "key 'note' holds Python objects")
    write("complex.npz", {**d, "x0": d["x0"] + 1j}, "key 'x0' must be real")
    contact = d["contact"].astype(float)
    contact[0, 0] = np.nan
    write("nan_contact.npz", {**d, "contact": contact}, "key 'contact' must be finite")
    phase = d["phase_id"].astype(float)
    phase[0] = np.nan
    write("nan_phase.npz", {**d, "phase_id": phase}, "key 'phase_id' must be finite")
    write("negative_mu.npz", {**d, "mu": -np.abs(d["mu"])}, "key 'mu' must be positive")
    write("zero_dt.npz", {**d, "dt": np.zeros_like(d["dt"])}, "key 'dt' must have at least one stage")
    write("zero_mass.npz", {**d, "m": np.zeros_like(d["m"])}, "key 'm' must be positive")
    write("negative_q.npz", {**d, "Q": -np.abs(d["Q"])}, "key 'Q' must be non-negative")
    write("short_dt.npz", {**d, "dt": d["dt"][:-1]}, "key 'dt' has 7 stages but")
    return cases


def test_damaged_problem_files_are_named(tmp_path, capsys):
    capsys.readouterr()
    for name, match in _damaged(tmp_path).items():
        assert main(["solve", str(tmp_path / name)]) == 2, name
        err = capsys.readouterr().err
        assert match in err and len(err.strip().splitlines()) == 1, (name, err)
        assert "allow_pickle" not in err and "unsafe" not in err, (name, err)  # never suggest loading unsafely


def test_help_version_and_float32_anywhere(capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["--help"])
    assert exit_.value.code == 0
    text = capsys.readouterr().out
    assert "``" not in text and ":func:" not in text and "Exit status" in text
    with pytest.raises(SystemExit):
        main(["--version"])
    assert capsys.readouterr().out.startswith("jaxmpc ")
    with pytest.raises(SystemExit):
        main(["solve", "--help"])
    text = capsys.readouterr().out
    assert "quadratic programs) (default: 50)" in text and "--method {interior_point,sqp}" in text
    with pytest.raises(SystemExit):
        main(["run", "--help"])
    text = capsys.readouterr().out
    assert "trot" in text and "rotary_gallop" in text and "(default: 1.0)" in text
    # --float32 after the command is accepted (parsed only: a run here would switch this process to float32)
    with pytest.raises(SystemExit) as exit_:
        main(["run", "--float32", "--help"])
    assert exit_.value.code == 0 and "--float32" in capsys.readouterr().out


def test_ctrl_c_exits_at_once_with_one_line(tmp_path):
    """SIGINT in the middle of the first compile: exit 130 within a second or two, one line, no traceback."""
    import os
    import signal
    import subprocess
    import sys
    import time

    env = {**os.environ, "JAXMPC_CACHE_DIR": "off"}  # a compile to interrupt
    proc = subprocess.Popen([sys.executable, "-m", "jaxmpc", "run", "--duration", "3", "--out", str(tmp_path / "o")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    deadline = time.time() + 120
    line = ""
    while time.time() < deadline and not line.startswith("jaxmpc run:"):
        line = proc.stdout.readline() or line  # the header, printed just before the compile starts
    time.sleep(2.0)  # into the compile (several seconds with the cache off, at the suite's settings too)
    sent = time.time()
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, (proc.returncode, err[-2000:])
    assert time.time() - sent < 5.0
    assert err.strip().splitlines() == ["jaxmpc run: interrupted"], err
    assert not (tmp_path / "o" / "summary.json").exists()
