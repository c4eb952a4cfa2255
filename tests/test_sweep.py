"""Monte-Carlo sweeps: configuration, deterministic draws, chunked/multi-process/resumed execution, analysis.

Every sweep here is the same small trot push sweep (1.5 s rollouts) with
the same chunk size, so the in-process runs share one compiled program and
the command-line runs share one entry of the persistent compilation cache;
only the unchunked run compiles a second batch size.

Tolerances: a rollout's results are compared exactly between chunks of the
same size, processes and resumes (the same program on the same inputs), and
to ``BATCH_RTOL`` between different chunk sizes (a different batch size is a
different program: tests/test_closed_loop.py BATCH_TOL); discrete outcomes
(survived, solves, failures) must be equal.
"""

import dataclasses
import os
import signal
import subprocess
import sys
import time
import tomllib

import numpy as np
import pytest

from jaxmpc import _sweep
from jaxmpc._sweep_analysis import impulse_95, survival, wilson
from jaxmpc._sweep_config import (Dist, Mismatch, PushSpec, SweepConfig, load_sweep_config, sweep_config_from_dict,
                                  sweep_config_to_toml)
from jaxmpc._scenario import LoopConfig
from jaxmpc._sweep_draws import draw, draw_disturbances, loop_config
from jaxmpc._sweep_report import write_report

BATCH_RTOL = 1e-9
CHUNK = 4
SMALL = SweepConfig(gait="trot", speed=1.0, duration=1.5, samples=10, seed=7, chunk=CHUNK,
                    push=PushSpec(impulse=Dist("uniform", (0.0, 60.0)), direction=Dist("uniform", (0.0, 360.0)),
                                  time=Dist("uniform", (0.5, 1.0))))
EXACT = ("index", "survived", "solves", "failures", "iterations_max")


def _cli(*args, timeout=600, env=None):
    return subprocess.run([sys.executable, "-m", "jaxmpc", *args], capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, **(env or {})})


def _same(a, b, *, exact=True):
    assert sorted(a) == sorted(b)
    for k in a:
        if exact or a[k].dtype.kind in "biu" or k in EXACT:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
        else:
            np.testing.assert_allclose(a[k], b[k], rtol=BATCH_RTOL, atol=BATCH_RTOL, err_msg=k)


@pytest.fixture(scope="module")
def chunked(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("sweep") / "chunked")
    stats = _sweep.run_sweep(SMALL, out, progress=False)
    return out, stats


# ----------------------------------------------------------------------------
# Configuration


def test_toml_round_trip_and_dataclass_agree(tmp_path):
    text = sweep_config_to_toml(SMALL)
    assert sweep_config_from_dict(tomllib.loads(text)) == SMALL
    path = tmp_path / "s.toml"
    path.write_text(text)
    assert load_sweep_config(path) == SMALL
    assert hash(SMALL) == hash(load_sweep_config(path))
    case_d = dataclasses.replace(SMALL, start="D")
    assert 'start = "D"' in sweep_config_to_toml(case_d)
    assert sweep_config_from_dict(tomllib.loads(sweep_config_to_toml(case_d))) == case_d


@pytest.mark.parametrize("start", ["D", "cycle"])
def test_start_is_the_loops_seed(start):
    assert loop_config(dataclasses.replace(SMALL, start=start)).seed == start
    assert SweepConfig().start == LoopConfig().seed


@pytest.mark.parametrize("text, message", [
    ("[sweep]\nsamplez = 3", "unknown key sweep.samplez"),
    ("[pushes]\nimpulse = 1", "unknown section [pushes]"),
    ("[sweep]\nsamples = 0", "sweep.samples must be an integer in [1"),
    ("[sweep]\ngait = 'gallop'", "sweep.gait must be one of"),
    ("[push]\nimpulse = { uniform = [10, 5] }", "push.impulse: uniform needs low ≤ high"),
    ("[push]\nimpulse = { uniform = [-5, 5] }", "push.impulse must stay in [0.0, inf]"),
    ("[push]\nimpulse = { normal = [10, 5] }", "push.impulse: a normal distribution is unbounded"),
    ("[push]\nimpulse = { gauss = [10, 5] }", "push.impulse distribution must be one of"),
    ("[push]\nimpulse = 10.0\ntime = 9.0", "push.time must be before sweep.duration"),
    ("[push]\nimpulse = 10.0\ntime = 11.0\ntime_unit = 'cycles'", "push.time must be before sweep.duration"),
    ("[mismatch]\nmass = { log_uniform = [0, 2] }", "mismatch.mass: log_uniform needs 0 < low"),
    ("[noise]\nroll = { uniform = [-2, 2] }", "noise.roll must stay in [-1.0, 1.0]"),
    ("[push]\nangular = [1, 2]", "push.angular must be a list of three"),
    ("[sweep]\nstart = 'E'", "sweep.start must be one of"),
])
def test_bad_configs_name_the_key(text, message):
    with pytest.raises(ValueError) as err:
        sweep_config_from_dict(tomllib.loads(text))
    assert message in str(err.value)


def test_cli_refuses_a_bad_config_in_one_line(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("[sweep]\nduration = -1\n")
    res = _cli("sweep", str(path), "--out", str(tmp_path / "o"))
    assert res.returncode == 2
    assert res.stderr.strip().count("\n") == 0 and "sweep.duration" in res.stderr, res.stderr
    assert not (tmp_path / "o").exists()


# ----------------------------------------------------------------------------
# Draws


def test_draws_depend_only_on_seed_and_index():
    everything = draw_disturbances(SMALL, np.arange(SMALL.samples))
    for part in (np.arange(3, 7), np.array([9, 0, 4])):
        some = draw_disturbances(SMALL, part)
        for k in everything:
            np.testing.assert_array_equal(some[k], everything[k][part], err_msg=k)
    other = draw_disturbances(dataclasses.replace(SMALL, seed=8), np.arange(SMALL.samples))
    assert not np.array_equal(other["push.impulse"], everything["push.impulse"])
    # Streams of different keys are independent: impulse and direction are not the same uniforms.
    assert not np.allclose(everything["push.impulse"] / 60.0, everything["push.direction"] / 360.0)


def test_distributions_have_their_moments():
    n = np.arange(200_000)
    u = draw(Dist("uniform", (2.0, 4.0)), 1, "k", n)
    assert 2.0 <= u.min() and u.max() < 4.0 and abs(u.mean() - 3.0) < 0.01
    g = draw(Dist("normal", (1.0, 2.0)), 1, "k", n)
    assert abs(g.mean() - 1.0) < 0.02 and abs(g.std() - 2.0) < 0.02
    lu = draw(Dist("log_uniform", (0.1, 10.0)), 1, "k", n)
    assert abs(np.mean(np.log10(lu)) - 0.0) < 0.01
    c = draw(Dist("choice", (1.0, 5.0, 7.0)), 1, "k", n)
    assert set(np.unique(c)) == {1.0, 5.0, 7.0} and abs(np.mean(c == 5.0) - 1 / 3) < 0.01
    grid = SweepConfig(samples=12, mismatch=Mismatch(mass=Dist("grid", (0.8, 1.2, 3)), inertia=Dist("grid", (1, 2, 2))))
    d = draw_disturbances(grid, np.arange(12))
    np.testing.assert_allclose(d["mismatch.mass"][:6], [0.8, 1.0, 1.2, 0.8, 1.0, 1.2])
    np.testing.assert_allclose(d["mismatch.inertia"][:6], [1, 1, 1, 2, 2, 2])


# ----------------------------------------------------------------------------
# Execution


def test_chunks_are_one_program_and_results_are_per_rollout(chunked):
    out, stats = chunked
    r = _sweep.load_sweep(out)
    np.testing.assert_array_equal(r["index"], np.arange(SMALL.samples))
    assert stats["chunks"] == 3 and stats["compiles"] <= 1  # three chunks (the last padded), one program
    assert r["survived"].dtype == bool and 0 < r["survived"].sum() < SMALL.samples  # both outcomes occur
    pushed = np.isfinite(r["push_applied_time"])
    assert pushed.all() and np.all(r["push_applied_time"] >= r["push.time"] - 1e-9)
    assert np.all(np.isinf(r["fall_time"]) == r["survived"])
    assert np.all(np.isinf(r["recover_time"][~r["survived"]]))


def test_results_do_not_depend_on_chunking(chunked, tmp_path):
    whole = dataclasses.replace(SMALL, chunk=SMALL.samples)
    _sweep.run_sweep(whole, str(tmp_path / "whole"), progress=False)
    _same(_sweep.load_sweep(chunked[0]), _sweep.load_sweep(tmp_path / "whole"), exact=False)


def test_two_processes_and_a_killed_resume_give_the_same_results(chunked, tmp_path):
    path = tmp_path / "s.toml"
    path.write_text(sweep_config_to_toml(SMALL))
    two = tmp_path / "two"
    res = _cli("sweep", str(path), "--out", str(two), "--processes", "2", "--no-progress", "--no-report")
    assert res.returncode == 0, res.stderr[-2000:]
    _same(_sweep.load_sweep(chunked[0]), _sweep.load_sweep(two))

    # A longer sweep of the same draws, killed (SIGKILL) after its first chunk and resumed.
    longer = tmp_path / "longer.toml"
    longer.write_text(sweep_config_to_toml(dataclasses.replace(SMALL, samples=6 * CHUNK)))
    killed = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "jaxmpc", "sweep", str(longer), "--out", str(killed),
                             "--no-progress", "--no-report"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None:
        if killed.is_dir() and list((killed / "chunks").glob("chunk_*.npz")):
            break
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = sorted(p.name for p in (killed / "chunks").glob("chunk_*.npz"))
    assert 1 <= len(done) < 6, done  # killed after its first chunk, before the last
    res = _cli("sweep", "--resume", str(killed), "--no-progress", "--no-report")
    assert res.returncode == 0, res.stderr[-2000:]
    resumed = _sweep.load_sweep(killed)
    np.testing.assert_array_equal(resumed["index"], np.arange(6 * CHUNK))  # nothing lost, nothing twice
    _same(_sweep.load_sweep(chunked[0]), {k: v[:SMALL.samples] for k, v in resumed.items()})


def test_distributed_detects_the_cluster_itself(chunked, tmp_path):
    """``--distributed``: ``jax.distributed.initialize()`` finds coordinator, count and id in the environment.

    Two local processes with the variables a SLURM job step sets (JAX's own
    SLURM detection; the coordinator port follows from the job id).
    """
    import socket

    path = tmp_path / "s.toml"
    path.write_text(sweep_config_to_toml(SMALL))
    out = tmp_path / "slurm"
    with socket.socket() as sock:  # a free port in the range JAX derives from SLURM_JOB_ID
        for port in range(61440 + os.getpid() % 4000, 65536):
            try:
                sock.bind(("127.0.0.1", port))
                break
            except OSError:
                continue
    job = {"SLURM_JOB_ID": str(port - 61440), "SLURM_STEP_NODELIST": "127.0.0.1", "SLURM_NTASKS": "2"}
    procs = [subprocess.Popen([sys.executable, "-m", "jaxmpc", "sweep", str(path), "--out", str(out), "--distributed",
                               "--no-progress", "--no-report"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True, env={**os.environ, **job, "SLURM_PROCID": str(i), "SLURM_LOCALID": str(i)})
             for i in range(2)]
    outs = [p.communicate(timeout=300) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], [e[-2000:] for _, e in outs]
    assert f"{SMALL.samples} of {SMALL.samples} rollouts" in outs[0][0], outs[0][0]
    _same(_sweep.load_sweep(chunked[0]), _sweep.load_sweep(out))


def test_chunks_split_over_a_device_mesh_give_the_same_results(chunked, tmp_path):
    """A host with several accelerators splits each chunk over its device mesh.

    Here two CPU devices are forced in one process, only to exercise the mesh
    path (XLA_FLAGS; not how a CPU host is used: it runs one process per
    core): the chunks of 4 become 2 per device, the short last one padded.
    """
    path = tmp_path / "s.toml"
    path.write_text(sweep_config_to_toml(SMALL))
    mesh = tmp_path / "mesh"
    res = _cli("sweep", str(path), "--out", str(mesh), "--no-progress", "--no-report", timeout=300,
               env={"XLA_FLAGS": f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=2"})
    assert res.returncode == 0, res.stderr[-2000:]
    assert "on 2 devices" in res.stdout, res.stdout
    _same(_sweep.load_sweep(chunked[0]), _sweep.load_sweep(mesh))


def test_out_must_be_new_and_resume_must_match(chunked, tmp_path):
    with pytest.raises(ValueError, match="not an empty folder"):
        _sweep.prepare_folder(SMALL, chunked[0], resume=False)
    with pytest.raises(ValueError, match="differs"):
        _sweep.prepare_folder(dataclasses.replace(SMALL, seed=1), chunked[0], resume=True)
    with pytest.raises(ValueError, match="not a sweep folder"):
        _sweep.load_sweep(tmp_path)


# ----------------------------------------------------------------------------
# Analysis


def test_wilson_interval_matches_scipy():
    from scipy.stats import binomtest

    for k, n in [(0, 10), (7, 10), (95, 100), (1000, 1000), (512, 1000)]:
        ci = binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
        low, high = wilson(k, n)
        np.testing.assert_allclose([low, high], [ci.low, ci.high], rtol=1e-9, atol=1e-12)
    s = survival(np.array([True] * 7 + [False] * 3))
    assert s["rate"] == 0.7 and s["survived"] == 7


def test_impulse_95_recovers_a_known_threshold():
    rng = np.random.default_rng(0)
    n = 4000
    J = rng.uniform(0, 60, n)
    direction = rng.uniform(0, 360, n)
    threshold = np.where(np.abs(((direction - 90) + 180) % 360 - 180) <= 45, 20.0, 40.0)  # left is weaker
    b = 0.5  # logistic slope per N s: P(survive) = σ(b (J95' − J))
    p = 1 / (1 + np.exp(-b * (threshold - J)))
    results = {"push.impulse": J, "push.direction": direction, "survived": rng.uniform(size=n) < p}
    # P = 0.95 at J = threshold − logit(0.95)/b
    for angle, thr in ((0.0, 40.0), (90.0, 20.0)):
        r = impulse_95(results, angle)
        expected = thr - np.log(19.0) / b
        assert r.low <= expected <= r.high, (angle, r, expected)
        assert abs(r.estimate - expected) < 2.0
    never = impulse_95({**results, "survived": np.ones(n, bool)}, 0.0)
    assert np.isinf(never.estimate)


def test_report_and_summary(chunked):
    out, _ = chunked
    path = write_report(out)
    with open(path) as fh:
        text = fh.read()
    assert "Survival:" in text and "Recovery region" in text and "| forward |" in text
    assert f"solves start from `{SMALL.start}`" in text
    for name in ("region.png", "survival_vs_impulse.png", "histograms.png"):
        assert os.path.getsize(os.path.join(out, "figures", name)) > 1000
    import json

    with open(os.path.join(out, "summary.json")) as fh:
        summary = json.load(fh)  # strict JSON: no Infinity
    assert summary["rollouts"] == SMALL.samples
    assert summary["survival"]["survived"] == int(_sweep.load_sweep(out)["survived"].sum())
