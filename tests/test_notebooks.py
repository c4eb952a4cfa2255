"""Every notebook in notebooks/ runs top to bottom at small size, and is stored without outputs.

Each notebook runs in a fresh kernel on this interpreter, with its working
directory set to notebooks/ and small sizes given by environment variables
(the notebooks default to full size); the kernel inherits the suite's
compile settings (``tests/conftest.py``). A cell that raises fails the test with
that cell's traceback. So does a Python warning printed by a cell, the
notebook's counterpart of the suite's ``filterwarnings = error``.
"""

import json
import math
import pathlib
import re
import sys

import nbformat
import pytest
from nbclient import NotebookClient
from scipy.stats import binomtest

NOTEBOOK_DIR = pathlib.Path(__file__).resolve().parents[1] / "notebooks"
NOTEBOOKS = sorted(NOTEBOOK_DIR.glob("*.ipynb"))

# Small sizes for the test run. The duration does not change the compiled
# programs, and compiling them takes most of the time. 16 push-sweep samples are
# one chunk of 16: the push sweep compiles two programs (chunks of 16 and of 3).
SMALL = {"JAXMPC_NB_DURATION": "1.0", "JAXMPC_NB_SAMPLES": "16", "JAXMPC_NB_STEPS": "3", "JAXMPC_NB_TUNE_SAMPLES": "4"}
CELL_TIMEOUT_S = 300

# How warnings.showwarning prints a warning: "file:line: SomeWarning: message".
_PRINTED_WARNING = re.compile(r"^\S.*:\d+: \w*Warning: ", re.MULTILINE)

# After the notebook's own cells, a probe cell (run in the same kernel, never saved to
# the file) prints the numbers the notebook computed as one JSON line; the checks
# below assert them.  Keyed by notebook file name.
_PROBE_TAG = "JAXMPC_NOTEBOOK_NUMBERS "
_PROBES = {
    "01_quickstart.ipynb": """
import json as _json

def _numbers(rollout):
    s = jaxmpc.summary(rollout)
    log = rollout.log
    run = np.asarray(log.running)
    return {"fallen": np.asarray(s["fallen"]).tolist(), "failures": np.asarray(s["failures"]).tolist(),
            "solves": np.asarray(s["solves"]).tolist(), "time": np.asarray(s["time"]).tolist(),
            "status": np.where(run, np.asarray(log.status), 0).tolist(),
            "objective": np.where(run, np.asarray(log.objective), np.nan).tolist(),
            "max_abs_pitch": np.asarray(s["max_abs_pitch"]).tolist(),
            "final_speed": np.hypot(*np.asarray(rollout.final.v)[..., :2].T).tolist(),
            "wall_seconds": float(rollout.wall_seconds)}

print(%r + _json.dumps({"duration": DURATION, "base": _numbers(base), "soft": _numbers(soft),
                         "batch": _numbers(rollouts), "speeds": list(speeds),
                         "mean_pitch": {k: float(series(r)[1].mean()) for k, r in runs.items()},
                         "figures": sorted(p.name for p in OUT.iterdir())}))
""" % _PROBE_TAG,
    "02_push_sweep.ipynb": """
import json as _json

_columns = ("index", "survived", "fall_time", "push_applied_time", "push.impulse", "push.direction", "push.time",
            "solves", "failures")
_mismatch_results = jaxmpc.load_sweep(SWEEP_MISMATCH)
print(%r + _json.dumps({
    "duration": DURATION, "samples": SAMPLES, "chunk": CHUNK, "toml_matches": toml_matches, "stats": stats,
    "wall": wall, "columns": {c: results[c].tolist() for c in _columns},
    "survival": {"k": k, "n": n, "low": low, "high": high}, "summary": summary, "figures": figures,
    "pushes_near": pushes_near, "comparison": comparison, "chunk_independent": chunk_independent,
    "again": {"samples": again.samples, "chunk": again.chunk, "stats": again_stats,
              "index": results_again["index"].tolist()},
    "mismatch": {"stats": mismatch_stats, "summary": mismatch_summary,
                 "figures": sorted(p.name for p in (SWEEP_MISMATCH / "figures").iterdir()),
                 "columns": {c: _mismatch_results[c].tolist()
                             for c in ("index", "push_applied_time", "mismatch.mass", "mismatch.inertia")}},
    "out_files": sorted(p.name for p in OUT.iterdir() if p.is_file())}))
""" % _PROBE_TAG,
    "03_tuning.ipynb": """
import json as _json

print(%r + _json.dumps({
    "steps": STEPS, "samples": SAMPLES, "poor_fallen": bool(poor.stats.fallen),
    "poor_fall_time": float(poor.stats.fall_time), "table1_fallen": bool(table1.stats.fallen),
    "grad": grad_q4, "fd": fd_q4, "train_loss": result.history["train_loss"].tolist(),
    "validation_loss": result.history["validation_loss"].tolist(), "best_step": result.best_step,
    "files": sorted(p.name for p in RUN.iterdir()),
    "tuned_positive": bool(np.all(tuned_weights.Q > 0) and np.all(tuned_weights.R > 0))}))
""" % _PROBE_TAG,
}


def _kernel_for_this_interpreter(root: pathlib.Path) -> str:
    """Register a kernelspec that runs ``sys.executable`` and return its name.

    A user-level ``python3`` kernelspec (``~/.local/share/jupyter``) would
    otherwise shadow the environment's and could run another Python.
    """
    name = "jaxmpc-tests"
    spec = root / "kernels" / name
    spec.mkdir(parents=True)
    (spec / "kernel.json").write_text(json.dumps({
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": "jaxmpc tests",
        "language": "python",
    }))
    return name


def test_notebooks_found():
    assert NOTEBOOKS, f"no notebooks in {NOTEBOOK_DIR}"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_notebook_is_clean(path):
    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    for k, cell in enumerate(nb.cells):
        if cell.cell_type == "code":
            assert cell.outputs == [] and cell.execution_count is None, f"{path.name}: code cell {k} has outputs"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_notebook_runs(path, tmp_path, monkeypatch):
    # JUPYTER_PATH comes first in the kernelspec search path.
    monkeypatch.setenv("JUPYTER_PATH", str(tmp_path / "jupyter"))
    kernel = _kernel_for_this_interpreter(tmp_path / "jupyter")
    for key, value in {**SMALL, "JAXMPC_NB_OUT": str(tmp_path / "out")}.items():
        monkeypatch.setenv(key, value)  # the kernel inherits this environment

    nb = nbformat.read(path, as_version=4)
    if path.name in _PROBES:
        nb.cells.append(nbformat.v4.new_code_cell(_PROBES[path.name]))
    client = NotebookClient(nb, timeout=CELL_TIMEOUT_S, kernel_name=kernel,
                            resources={"metadata": {"path": str(NOTEBOOK_DIR)}})
    client.execute()  # raises CellExecutionError, with the traceback, if a cell raises

    for k, cell in enumerate(nb.cells):
        for out in cell.get("outputs", []):
            if out.output_type == "stream" and out.name == "stderr" and _PRINTED_WARNING.search(out.text):
                pytest.fail(f"{path.name}: code cell {k} printed a warning:\n{out.text}")

    if path.name in _PROBES:
        _CHECKS[path.name](_probe_numbers(nb))


def _probe_numbers(nb) -> dict:
    for out in nb.cells[-1].get("outputs", []):
        if out.output_type == "stream" and out.name == "stdout":
            for line in out.text.splitlines():
                if line.startswith(_PROBE_TAG):
                    return json.loads(line[len(_PROBE_TAG):])
    pytest.fail("the probe cell printed no numbers")


# The quick start's numbers at JAXMPC_NB_DURATION=1 (four 0.25 s trot phases), measured:
# objectives per solve 10.55, 73.04, 70.51, 70.65 (Table I) and 7.89, 21.53, 29.70, 32.66
# (pitch weight 100); final speeds within 2.7e-4 m/s of their commands; mean pitch 0.096
# rad (Table I) and 0.157 rad (pitch weight 100); the batch's 1 m/s member equals the
# single run to 1e-13.
QUICKSTART_OBJECTIVES = {"base": [10.5477, 73.0411, 70.5102, 70.6536], "soft": [7.8938, 21.5342, 29.7041, 32.6628]}
# 1 %: far above round-off and solver-tolerance changes (the batch reproduces the single
# run to 1e-13), far below what a changed weight does (the two runs differ by 1.3-3.4x).
QUICKSTART_OBJECTIVE_RTOL = 0.01
QUICKSTART_SPEED_TOL = 8e-4  # m/s, 3x the measured 2.7e-4
QUICKSTART_BATCH_RTOL = 1e-9  # as tests/test_closed_loop.py's BATCH_TOL


def _check_quickstart(n):
    assert n["duration"] == float(SMALL["JAXMPC_NB_DURATION"])
    phases = round(n["duration"] / 0.25)
    runs = {"base": n["base"], "soft": n["soft"]}
    runs.update({f"batch{k}": {key: (v[k] if isinstance(v, list) else v) for key, v in n["batch"].items()}
                 for k in range(len(n["speeds"]))})
    commanded = {"base": 1.0, "soft": 1.0, **{f"batch{k}": v for k, v in enumerate(n["speeds"])}}
    for name, r in runs.items():
        assert not r["fallen"] and r["failures"] == 0, name
        assert r["solves"] == phases and r["time"] == pytest.approx(n["duration"]), name
        assert r["status"] == [0] * phases, (name, r["status"])  # Status.SUCCESS at every solve
        assert all(math.isfinite(x) and x > 0 for x in r["objective"]), (name, r["objective"])
        assert abs(r["final_speed"] - commanded[name]) <= QUICKSTART_SPEED_TOL, (name, r["final_speed"])
        assert r["wall_seconds"] > 0
    for name, expected in QUICKSTART_OBJECTIVES.items():
        assert runs[name]["objective"] == pytest.approx(expected, rel=QUICKSTART_OBJECTIVE_RTOL), name
    # The batch's 1 m/s member is the first run again (same scenario, same compiled solver).
    k = n["speeds"].index(1.0)
    assert runs[f"batch{k}"]["objective"] == pytest.approx(n["base"]["objective"], rel=QUICKSTART_BATCH_RTOL)
    # Faster trots cost more; a lower pitch weight lets the body pitch further nose-down.
    batch_costs = [sum(runs[f"batch{j}"]["objective"]) for j in range(len(n["speeds"]))]
    assert batch_costs == sorted(batch_costs)
    pitch_base, pitch_soft = n["mean_pitch"]["Table I, Q[4] = 1000"], n["mean_pitch"]["Q[4] = 100"]
    assert 0.0 < pitch_base < pitch_soft < 0.3
    assert n["figures"] == ["batch_footfalls.png", "trot_states.png"]


# The push sweep at JAXMPC_NB_SAMPLES=16, JAXMPC_NB_DURATION=1: pushes at 0.2-0.6 s, applied at the next trot phase
# start (0.25 s phases). Measured (seed 0): 10 of 16 survived; every push up to 29.2 N s survived, every one from
# 41.4 N s fell, and in between the direction decided (38.3 N s forward and 40.6 N s backward survived, 29.6 N s
# towards 45 degrees fell). The bounds below leave room on both sides.
PUSH_SWEEP_PHASE = 0.25  # s, a trot phase
PUSH_SWEEP_SURVIVES_UP_TO = 20.0  # N s
PUSH_SWEEP_FALLS_FROM = 45.0  # N s
PUSH_SWEEP_WILSON_TOL = 1e-12
PUSH_SWEEP_CARDINAL = {"forward": 0.0, "left": 90.0, "backward": 180.0, "right": 270.0}


def _check_push_sweep(n):
    duration, samples = float(SMALL["JAXMPC_NB_DURATION"]), int(SMALL["JAXMPC_NB_SAMPLES"])
    assert n["duration"] == duration and n["samples"] == samples and n["chunk"] == min(256, samples)
    assert n["toml_matches"]  # the hand-written TOML reads back to the Python SweepConfig
    st = n["stats"]
    assert st["rollouts"] == samples and st["chunks"] == -(-samples // n["chunk"]) and st["compiles"] == 1, st
    assert 0 < st["first_chunk_s"] <= st["wall_s"] <= n["wall"]

    c = n["columns"]
    assert c["index"] == list(range(samples))  # one row per rollout, sorted by index
    survived = c["survived"]
    k = sum(survived)
    s = n["survival"]
    assert s["n"] == samples and s["k"] == k
    assert 0.0 <= s["low"] <= k / samples <= s["high"] <= 1.0
    ci = binomtest(k, samples).proportion_ci(method="wilson")
    assert s["low"] == pytest.approx(ci.low, abs=PUSH_SWEEP_WILSON_TOL)
    assert s["high"] == pytest.approx(ci.high, abs=PUSH_SWEEP_WILSON_TOL)
    summary = n["summary"]
    assert summary["rollouts"] == samples and summary["pushed"] == samples
    assert summary["survival"]["n"] == samples and summary["survival"]["survived"] == k
    assert summary["survival"]["rate"] == k / samples
    assert summary["survival"]["low"] == pytest.approx(s["low"], abs=PUSH_SWEEP_WILSON_TOL)
    assert summary["survival"]["high"] == pytest.approx(s["high"], abs=PUSH_SWEEP_WILSON_TOL)

    for i in range(samples):
        J, angle, t, applied, fall = (c[key][i] for key in ("push.impulse", "push.direction", "push.time",
                                                             "push_applied_time", "fall_time"))
        assert 0.0 <= J < 60.0 and 0.0 <= angle < 360.0 and 0.2 * duration <= t < 0.6 * duration, i
        # Applied at the first phase start at or after the push time.
        assert 0.0 <= applied - t < PUSH_SWEEP_PHASE, i
        assert applied / PUSH_SWEEP_PHASE == pytest.approx(round(applied / PUSH_SWEEP_PHASE), abs=1e-9), i
        if survived[i]:
            assert fall == math.inf, i
        else:
            assert applied <= fall <= duration + 1e-9, i  # nothing else disturbs the trot
        if J <= PUSH_SWEEP_SURVIVES_UP_TO:
            assert survived[i], (i, J)
        if J >= PUSH_SWEEP_FALLS_FROM:
            assert not survived[i], (i, J)
        assert c["solves"][i] >= 1 and 0 <= c["failures"][i] <= c["solves"][i], i

    # J95: one entry per direction, over the pushes within 22.5 degrees; no estimate (null) where none fell.
    j95 = summary["impulse_95"]
    assert set(j95) == set(PUSH_SWEEP_CARDINAL) == set(n["pushes_near"])
    for name, angle in PUSH_SWEEP_CARDINAL.items():
        near = [i for i in range(samples) if abs((c["push.direction"][i] - angle + 180.0) % 360.0 - 180.0) <= 22.5]
        r = j95[name]
        assert r["n"] == len(near) == n["pushes_near"][name], name
        assert r["tried"] == (max(c["push.impulse"][i] for i in near) if near else 0.0), name
        if all(survived[i] for i in near):  # no fall: "> tried" (or no pushes at all)
            assert r["estimate"] is None, (name, r)
        else:
            assert r["estimate"] is not None and 0.0 <= r["estimate"], (name, r)
    assert n["figures"] == ["histograms.png", "region.png", "survival_vs_impulse.png"]

    # The first rollouts again in chunks of 3: a second program, the same draws and outcomes.
    a = n["again"]
    assert a["samples"] == min(8, samples) and a["chunk"] == 3 and a["index"] == list(range(a["samples"]))
    assert a["stats"]["compiles"] == 1 and a["stats"]["chunks"] == -(-a["samples"] // 3)
    comparison = n["comparison"]
    assert set(comparison) >= set(c) and n["chunk_independent"]
    for key, cmp in comparison.items():
        assert cmp["holds"], (key, cmp)
        assert cmp["exact"] == (key.startswith(("push.", "mismatch.", "noise.")) or key in (
            "index", "survived", "solves", "failures", "iterations_max")), key
        assert cmp["max_rel_diff"] <= (0.0 if cmp["exact"] else 1e-9), (key, cmp)

    # The mismatch sweep reuses the push sweep's program (same gait, duration and chunk size).
    m = n["mismatch"]
    rollouts = min(samples, 2 * n["chunk"])
    assert m["stats"]["compiles"] == 0 and m["stats"]["rollouts"] == rollouts
    mc = m["columns"]
    assert mc["index"] == list(range(rollouts))
    assert all(math.isnan(t) for t in mc["push_applied_time"])  # no push
    assert all(0.5 <= x < 1.5 for x in mc["mismatch.mass"] + mc["mismatch.inertia"])
    ms = m["summary"]["survival"]
    assert ms["n"] == rollouts and 0.0 <= ms["low"] <= ms["rate"] <= ms["high"] <= 1.0
    assert "impulse_95" not in m["summary"] and m["figures"] == ["histograms.png", "mismatch.png"]
    assert n["out_files"] == ["push_sweep_survival.png", "trot_push.toml"]


# The tuning notebook at JAXMPC_NB_STEPS=3, JAXMPC_NB_TUNE_SAMPLES=4 (solver tolerance 1e-9).
TUNING_GRAD_RTOL = 1e-3  # the bound for the closed-loop gradient; tests/test_tuning.py checks 3e-5


def _check_tuning(n):
    assert n["steps"] == int(SMALL["JAXMPC_NB_STEPS"]) and n["samples"] == int(SMALL["JAXMPC_NB_TUNE_SAMPLES"])
    assert n["poor_fallen"] and 0 < n["poor_fall_time"] < 4.0 and not n["table1_fallen"]
    assert abs(n["grad"] - n["fd"]) <= TUNING_GRAD_RTOL * abs(n["fd"]), (n["grad"], n["fd"])
    loss = n["train_loss"]
    assert len(loss) == n["steps"] + 1 and len(n["validation_loss"]) == n["steps"] + 1
    assert loss[-1] < loss[0]
    assert n["validation_loss"][n["best_step"]] == min(n["validation_loss"])
    for name in ("weights.toml", "report.md", "loss.png", "weights.png", "checkpoint.npz", "summary.json"):
        assert name in n["files"], name
    assert n["tuned_positive"]


_CHECKS = {"01_quickstart.ipynb": _check_quickstart, "02_push_sweep.ipynb": _check_push_sweep,
           "03_tuning.ipynb": _check_tuning}
