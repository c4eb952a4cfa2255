"""Problem exchange format (SPEC §10) and the ``jaxmpc problem`` command."""

import subprocess
import sys

import numpy as np
import pytest

import jaxmpc
from jaxmpc._cli import main

REFERENCES = ["trot_v0.5_N2_K4", "bound_v1.0_N2_K4", "rotary_gallop_v1.0_N3_K4"]


def _assert_same_problem(a, b):
    for name in jaxmpc.Problem._fields:
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None), name
        if x is not None:
            x, y = np.asarray(x), np.asarray(y)
            assert x.dtype == y.dtype and x.shape == y.shape, name
            np.testing.assert_array_equal(x, y, err_msg=name)  # exact, NaN == NaN


def test_round_trip_is_exact(tmp_path):
    p = jaxmpc.scenario_problem("bound_flight", 1.3, 0.4, phase_index=1, seed=7)
    sol = {"X": np.asarray(p.xd), "U": np.asarray(p.uref), "obj": 1.25, "iters": 4}
    path = tmp_path / "p.npz"
    jaxmpc.save_problem(path, p, meta={"gait_name": "bound_flight", "N": 2}, solution=sol)
    back = jaxmpc.load_problem(path)
    _assert_same_problem(p, back.problem)
    assert back.meta["gait_name"] == "bound_flight" and back.meta["N"] == 2
    assert back.meta["format"] == jaxmpc.FORMAT_VERSION
    np.testing.assert_array_equal(back.solution["X"], sol["X"])
    assert back.solution["obj"] == 1.25 and back.solution["iters"] == 4
    # Saving what was loaded reproduces the file's arrays bit for bit.
    path2 = tmp_path / "p2.npz"
    jaxmpc.save_problem(path2, back.problem, meta=back.meta, solution=back.solution)
    with np.load(path, allow_pickle=False) as d1, np.load(path2, allow_pickle=False) as d2:
        assert sorted(d1.files) == sorted(d2.files)
        for k in d1.files:
            np.testing.assert_array_equal(d1[k], d2[k], err_msg=k)


@pytest.mark.parametrize("ref", REFERENCES)
def test_reference_files_load_as_they_are(ref):
    from conftest import REFERENCE_DIR

    f = jaxmpc.load_problem(REFERENCE_DIR / f"{ref}.npz")
    assert f.solution is not None and f.solution["X"].shape == f.problem.xd.shape
    obj = float(jaxmpc.objective(f.problem, f.solution["X"], f.solution["U"]))
    np.testing.assert_allclose(obj, float(f.solution["obj"]), rtol=1e-12)
    assert f.meta["gait_name"] == ref.split("_v")[0]


def _write(path, **arrays):
    np.savez(path, **arrays)
    return path


def test_load_rejects_bad_files(tmp_path):
    from conftest import REFERENCE_DIR

    with np.load(REFERENCE_DIR / "trot_v0.5_N2_K4.npz", allow_pickle=False) as d:
        good = {k: d[k] for k in d.files}
    bad = dict(good)
    del bad["xd"]
    with pytest.raises(ValueError, match="lacks keys: xd"):
        jaxmpc.load_problem(_write(tmp_path / "a.npz", **bad))
    bad = dict(good, uref=good["uref"][:-1])
    with pytest.raises(ValueError, match="'uref' must have shape"):
        jaxmpc.load_problem(_write(tmp_path / "b.npz", **bad))
    x0 = good["x0"].copy()
    x0[3] = np.nan
    with pytest.raises(ValueError, match="'x0' must be finite"):
        jaxmpc.load_problem(_write(tmp_path / "c.npz", **dict(good, x0=x0)))
    # NaN marks swing stages in pref; inf never means anything.
    pref = good["pref"].copy()
    pref[0, 0, 0] = np.inf
    with pytest.raises(ValueError, match="'pref' must be finite where not NaN"):
        jaxmpc.load_problem(_write(tmp_path / "e.npz", **dict(good, pref=pref)))
    with pytest.raises(ValueError, match="'dt' must be non-negative"):
        jaxmpc.load_problem(_write(tmp_path / "f.npz", **dict(good, dt=-good["dt"])))
    # Object arrays would need unpickling: refused.
    np.savez(tmp_path / "d.npz", **dict(good, extra=np.array([{"a": 1}], dtype=object)))
    with pytest.raises(ValueError, match="key .extra. holds Python objects"):
        jaxmpc.load_problem(tmp_path / "d.npz")
    with pytest.raises(ValueError, match="cannot read"):
        jaxmpc.load_problem(tmp_path / "missing.npz")


def test_load_refuses_another_format_version(tmp_path):
    """A file that says it is written in another version of the format is refused, not misread.

    ``FORMAT_VERSION`` is written under ``format``; files without the key (the
    reference layout) load as version 1 (test_reference_files_load_as_they_are).
    """
    p = jaxmpc.scenario_problem("trot", 1.0, seed=1)
    path = tmp_path / "p.npz"
    jaxmpc.save_problem(path, p)
    with np.load(path, allow_pickle=False) as d:
        arrays = {k: d[k] for k in d.files}
    assert str(arrays["format"]) == jaxmpc.FORMAT_VERSION
    jaxmpc.load_problem(path)  # our own version loads
    for other in ("jaxmpc-problem-2", "jaxmpc-problem-0", "something-else"):
        with pytest.raises(ValueError, match="format"):
            jaxmpc.load_problem(_write(tmp_path / f"{other}.npz", **dict(arrays, format=np.asarray(other))))


def test_cli_problem(tmp_path, capsys):
    out = tmp_path / "bound.npz"
    assert main(["problem", "--gait", "bound", "--speed", "1.0", "--yaw-rate", "0.5", "--phase", "1",
                 "--seed", "3", "--out", str(out)]) == 0
    assert "300 variables" in capsys.readouterr().out
    f = jaxmpc.load_problem(out)
    assert f.meta["gait_name"] == "bound" and f.meta["phase_index"] == 1 and f.meta["seed"] == 3
    again = jaxmpc.scenario_problem("bound", 1.0, 0.5, phase_index=1, seed=3)
    _assert_same_problem(again, f.problem)
    # The seed perturbs roll, pitch, velocity and height reproducibly.
    x0 = np.asarray(f.problem.x0)
    assert x0[3] != 0 and x0[4] != 0 and x0[2] != 0.45 and x0[6] != 1.0
    assert main(["problem", "--gait", "gallumph", "--out", str(out)]) == 2
    assert "unknown gait" in capsys.readouterr().err


def test_console_script(tmp_path):
    out = tmp_path / "g.npz"
    res = subprocess.run([sys.executable, "-m", "jaxmpc", "problem", "--gait", "rotary_gallop", "--speed", "1",
                          "--out", str(out)], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert "T=12" in res.stdout
    assert jaxmpc.load_problem(out).problem.dt.shape == (12,)


@pytest.mark.parametrize("method", ["interior_point", "sqp"])
def test_cli_solve_reference(method, tmp_path, capsys):
    """``jaxmpc solve`` with either method reaches the file's IPOPT optimum."""
    from conftest import REFERENCE_DIR

    out = tmp_path / "sol.npz"
    assert main(["solve", str(REFERENCE_DIR / "trot_v0.5_N2_K4.npz"), "--out", str(out), "--method", method]) == 0
    text = capsys.readouterr().out
    assert "SUCCESS" in text and "relative difference" in text and f"({method})" in text
    f = jaxmpc.load_problem(out)
    np.testing.assert_allclose(float(f.solution["obj"]), 17.838173489409222, rtol=1e-6)
    assert f.solution["X"].shape == (9, 12) and int(f.solution["status"]) == 0
