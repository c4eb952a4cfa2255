"""Tuning Q and R through the closed loop: the gradient, the tuner, its files and its configuration.

One loop (a 1.9 s flying trot at 1 m/s, 4 rollouts, float64, the solver at
tolerance 1e-9, the period and the duty factor tuned beside the weights)
serves the finite-difference checks, the batch with falls and failed solves
and the tuner runs: they differ only in data, so they share one compiled
gradient and one compiled forward loss.

Tolerances:
    GRAD_RTOL: closed-loop gradient of the batch loss in each of the 34
        nonzero log-weights (pushed rollouts) and the two timing factors
        (unpushed) against central differences (step 1e-4 in the log).
        Measured worst relative error 1.1e-5 (median 2e-8) in the weights;
        the floor is about 3x that.  At the default solver tolerance 1e-6 the solutions
        themselves are less accurate and the same check gives 1.1e-4 (worst;
        median 1.5e-6).
"""

import dataclasses
import os
import subprocess
import sys
import tomllib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxmpc import _tuning
from jaxmpc._params import Weights
from jaxmpc._sweep_config import Dist, PushSpec, SweepConfig
from jaxmpc._sweep_draws import load_weights, scenarios
from jaxmpc._tuning_config import TuneConfig, load_tune_config, tune_config_from_dict, tune_config_to_toml
from jaxmpc._tuning_loss import params_from_weights

GRAD_RTOL = 3e-5
TOL = 1e-9
PUSH = PushSpec(impulse=Dist("uniform", (10.0, 30.0)), direction=Dist("uniform", (0.0, 360.0)),
                time=Dist("uniform", (0.5, 1.0)))
# Pushes of 5 or 120 N s: the gradient checks' batch, where the 120 N s pushes knock the robot over.
HARD = dataclasses.replace(PUSH, impulse=Dist("choice", (5.0, 120.0)))
# The flying trot (its lift-offs and touchdowns are apart, so its duty factor moves
# without adding phases) with the period and the duty factor tuned beside the weights:
# one compiled gradient and one compiled loss for every test below that runs a loop.
SMALL = TuneConfig(gait="flying_trot", start="ones", tune_period=True, tune_duty=True, steps=4, learning_rate=0.3,
                   tolerance=TOL, train=SweepConfig(duration=1.9, samples=4, seed=3, chunk=4, push=PUSH),
                   validation=SweepConfig(duration=1.9, samples=4, seed=4, chunk=4, push=PUSH))


def _cli(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "jaxmpc", *args], capture_output=True, text=True, timeout=timeout)


def _setup(weights, push=PUSH):
    params, free = params_from_weights(weights, period=True, duty=True)
    sweep = dataclasses.replace(SMALL.train, push=push)
    train = scenarios(sweep, np.arange(sweep.samples), weights)
    return params, free, train, _tuning.tuning_set(SMALL).config  # the loop sized for the timing ranges


def test_closed_loop_gradient_matches_central_differences():
    params, free, train, loop = _setup(Weights(), HARD)  # Table I: its two zero entries stay fixed
    (loss, terms), grad = _tuning.loss_and_grad(params, free, train, loop, SMALL.loss)
    assert np.isfinite(float(loss))
    fallen = np.asarray(terms.fallen)
    assert np.any(fallen) and not np.all(fallen)  # their frozen fall states are in the loss
    assert int(np.sum(np.asarray(terms.failures))) == 0
    assert float(grad.log_q[0]) == 0.0 and float(grad.log_q[1]) == 0.0  # x, y: weight 0, not tuned

    def f(p):
        return float(_tuning.loss_only(p, free, train, loop, SMALL.loss)[0])

    h = 1e-4
    checked = 0
    for name in ("log_q", "log_r"):
        for k in np.flatnonzero(np.asarray(getattr(free, name))):
            shift = lambda x: params._replace(**{name: getattr(params, name).at[k].add(x)})  # noqa: E731
            fd = (f(shift(h)) - f(shift(-h))) / (2 * h)
            g = float(getattr(grad, name)[k])
            assert abs(g - fd) <= GRAD_RTOL * abs(fd), (name, k, g, fd)
            checked += 1
    assert checked == 34


def test_gradient_of_a_batch_with_a_fall_and_failed_solves_is_finite():
    """Rollouts pushed over, and one whose model's legs are too short for its solves to converge (the
    reach (23) of 0.2 m: infeasible, so they stop at the iteration cap): counted, and the gradient is
    finite (a failed solve pulls back zero: tests/test_gradients.py)."""
    params, free, batch, loop = _setup(Weights(), HARD)
    short = np.where(np.arange(4) == 0, 0.2, batch.model.lmax_mpc)
    batch = batch._replace(model=dataclasses.replace(batch.model, lmax_mpc=short))
    (loss, terms), grad = _tuning.loss_and_grad(params, free, batch, loop, SMALL.loss)
    fallen, failures = np.asarray(terms.fallen), np.asarray(terms.failures)
    assert np.any(fallen) and not np.all(fallen)
    assert failures[0] > 0 and np.all(failures[1:] == 0), failures
    assert int(np.sum(failures)) < int(np.sum(np.asarray(terms.solves)))
    assert np.isfinite(float(loss))
    leaves = [np.asarray(g) for g in jax.tree_util.tree_leaves(grad)]
    assert all(np.all(np.isfinite(g)) for g in leaves)
    assert any(np.any(g != 0) for g in leaves)


def test_gait_timing_gradient_matches_central_differences():
    """Remark 3's gait timing: the period's and the stance durations' scale factors, through every gait time.

    Unpushed rollouts of 1.9 s (no phase start at the end of the run): the loss
    is smooth in the timing there.  A push is applied at the first phase start
    after its time and a fall freezes the state, so with pushes the loss jumps
    where a phase start crosses a push time or a fall moves a sub-step; the
    gradient is that of the piece.  Measured relative errors 5e-8 (period) and
    3e-8 (duty).
    """
    params, free, train, loop = _setup(Weights(), push=PushSpec())
    assert float(params.log_period) == 0.0 and float(params.log_duty) == 0.0
    (_, terms), grad = _tuning.loss_and_grad(params, free, train, loop, SMALL.loss)
    assert not np.any(np.asarray(terms.fallen)) and int(np.sum(np.asarray(terms.failures))) == 0

    h = 1e-4
    for name in ("log_period", "log_duty"):
        def f(x):
            shifted = params._replace(**{name: getattr(params, name) + x})
            return float(_tuning.loss_only(shifted, free, train, loop, SMALL.loss)[0])

        fd = (f(h) - f(-h)) / (2 * h)
        g = float(getattr(grad, name))
        assert abs(g - fd) <= GRAD_RTOL * abs(fd), (name, g, fd)


def test_duty_factor_only_where_it_keeps_the_phases():
    with pytest.raises(ValueError, match="in the trot gait a lift-off coincides with a touchdown"):
        TuneConfig(gait="trot", tune_duty=True)
    with pytest.raises(ValueError, match="tune.duty_range: at 3 the flying_trot gait's phase order changes"):
        TuneConfig(gait="flying_trot", tune_duty=True, duty_range=(0.8, 3.0))
    assert TuneConfig(gait="bound_flight", tune_duty=True).tune_duty
    assert TuneConfig(gait="pronk", tune_duty=True).tune_duty  # lift-offs (row 1) apart from touchdowns (row 0)
    with pytest.raises(ValueError, match="the stand gait has no lift-offs"):
        TuneConfig(gait="stand", tune_duty=True)


def test_relative_start_file_is_kept_absolute(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    config = TuneConfig(start="w.toml")
    assert config.start == str(tmp_path / "w.toml")
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "tune.toml").write_text(tune_config_to_toml(config))
    assert load_tune_config(tmp_path / "run" / "tune.toml") == config  # a resume finds the same file


@pytest.fixture(scope="module")
def tuned(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("tune") / "run")
    return out, _tuning.tune(SMALL, out, progress=False)


def test_tuner_lowers_the_loss_and_writes_its_folder(tuned):
    out, result = tuned
    h = result.history
    assert h["train_loss"].size == SMALL.steps + 1
    # From all-ones weights, 4 Adam steps: measured training 15.3 → 3.18, validation 20.0 → 4.26.
    assert h["train_loss"][-1] < 0.9 * h["train_loss"][0]
    assert h["validation_loss"][-1] < 0.9 * h["validation_loss"][0]
    assert np.all(np.isfinite(h["validation_loss"]))
    for name in ("tune.toml", "meta.json", "checkpoint.npz", "weights.toml", "weights_start.toml", "summary.json",
                 "report.md", "loss.png", "weights.png"):
        assert os.path.isfile(os.path.join(out, name)), name
    back = load_weights(os.path.join(out, "weights.toml"))
    np.testing.assert_array_equal(back.Q, result.weights.Q)
    np.testing.assert_array_equal(back.R, result.weights.R)
    assert np.all(back.Q > 0) and np.all(back.R > 0)
    assert load_tune_config(os.path.join(out, "tune.toml")) == SMALL
    loaded = _tuning.load_tuning(out)
    np.testing.assert_array_equal(loaded["history"]["train_loss"], h["train_loss"])


def test_resume_after_a_stop_gives_the_same_weights(tuned, tmp_path):
    out = str(tmp_path / "stopped")
    first = _tuning.tune(SMALL, out, progress=False, stop_after=1)
    assert first.history["train_loss"].size == 1 and not os.path.isfile(os.path.join(out, "weights.toml"))
    resumed = _tuning.tune(SMALL, out, resume=True, progress=False)
    np.testing.assert_array_equal(resumed.history["train_loss"], tuned[1].history["train_loss"])
    np.testing.assert_array_equal(resumed.weights.Q, tuned[1].weights.Q)
    np.testing.assert_array_equal(resumed.weights.R, tuned[1].weights.R)
    with pytest.raises(ValueError, match="differs"):
        _tuning.tune(dataclasses.replace(SMALL, learning_rate=0.1), out, resume=True, progress=False)
    with pytest.raises(ValueError, match="not an empty folder"):
        _tuning.tune(SMALL, out, progress=False)


def test_toml_round_trip():
    text = tune_config_to_toml(SMALL)
    assert tune_config_from_dict(tomllib.loads(text)) == SMALL
    assert hash(tune_config_from_dict(tomllib.loads(text))) == hash(SMALL)


def test_a_set_chooses_where_its_solves_start():
    config = dataclasses.replace(SMALL, validation=dataclasses.replace(SMALL.validation, start="D"))
    text = tune_config_to_toml(config)
    assert 'start = "D"' in text
    assert tune_config_from_dict(tomllib.loads(text)) == config
    assert _tuning.tuning_set(config, "validation").config.seed == "D"
    assert _tuning.tuning_set(config, "train").config.seed == SweepConfig().start == "cycle"


@pytest.mark.parametrize("text, message", [
    ("[tune]\nstepz = 3", "unknown key tune.stepz"),
    ("[tune]\nlearning_rate = -0.1", "tune.learning_rate must be in"),
    ("[tune]\nlearning_rate = 0", "tune.learning_rate must be > 0"),
    ("[tune]\noptimizer = 'lbfgs'", "tune.optimizer must be one of"),
    ("[tune]\nsteps = 0", "tune.steps"),
    ("[tune]\ngait = 'canter'", "tune.gait must be one of"),
    ("[train]\nsamples = 0", "train.samples must be an integer in [1"),
    ("[validation]\nsamplez = 3", "unknown key validation.samplez"),
    ("[validation]\nstart = 'E'", "validation.start must be one of"),
    ("[train.push]\nimpulse = { uniform = [10, 5] }", "train.push.impulse: uniform needs low ≤ high"),
    ("[train.push]\nforce = 3", "unknown key train.push.force"),
    ("[loss]\nroll = -1", "loss.roll must be ≥ 0"),
    ("[loss]\nangle_scale = 0", "loss.angle_scale must be > 0"),
    ("[tune]\nperiod_range = [1.1, 1.4]", "tune.period_range must contain 1"),
    ("[tune]\ntune_period = 1", "tune.tune_period must be true or false"),
    ("[losses]\nroll = 1", "unknown section [losses]"),
])
def test_bad_configs_name_the_key(text, message):
    with pytest.raises(ValueError) as err:
        tune_config_from_dict(tomllib.loads(text))
    assert message in str(err.value), str(err.value)


def test_command_line_refuses_bad_input_in_one_line(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[tune]\nlearning_rate = -1\n")
    res = _cli("tune", str(bad), "--out", str(tmp_path / "o"))
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert "tune.learning_rate" in res.stderr
    weights = tmp_path / "w.toml"
    weights.write_text("Q = [1, 2]\nR = [1]\n")
    res = _cli("run", "--weights", str(weights), "--out", str(tmp_path / "r"))
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert "--weights" in res.stderr
    res = _cli("run", "--weights", str(tmp_path / "missing.toml"), "--out", str(tmp_path / "r"))
    assert res.returncode == 2 and "--weights" in res.stderr and "missing.toml" in res.stderr


def test_start_weights_must_be_positive_or_zero():
    with pytest.raises(ValueError, match="≥ 0"):
        params_from_weights(Weights(Q=-np.ones(12), R=np.ones(24)))
    with pytest.raises(ValueError, match="nothing to tune"):
        params_from_weights(Weights(Q=np.zeros(12), R=np.zeros(24)))
    params, free = params_from_weights(Weights(), tie_feet=True)
    assert params.log_r.shape == (6,) and bool(jnp.all(free.log_r))
