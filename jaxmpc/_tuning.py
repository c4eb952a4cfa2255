"""The tuner: gradient descent on the MPC's log-weights through the closed loop (optax), checkpointed and resumable.

Layout of a tuning folder ``DIR`` (format ``jaxmpc-tune-1``, docs/tuning.md):

* ``tune.toml`` — the :class:`~jaxmpc.TuneConfig`; ``meta.json`` — format,
  package version and commit;
* ``checkpoint.npz`` — after every step: the step count, the parameters, the
  optimiser state and the history so far (written to a temporary name and
  renamed, so a kill leaves the previous step's);
* at the end ``weights.toml`` (the weights of the step with the lowest
  validation loss, read by ``jaxmpc run --weights`` and
  :func:`~jaxmpc.load_weights`), ``weights_start.toml``, ``summary.json``,
  ``report.md`` with ``loss.png`` and ``weights.png``.

A resumed run continues from the checkpoint with the same compiled programs
on the same inputs, so it ends with the same weights as an uninterrupted one.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxmpc._params import Weights
from jaxmpc._experiments import resolve_config
from jaxmpc._scenario import normalise_scenario, standing_start
from jaxmpc._files import atomic_write, check_run_folder, package_version, source_commit
from jaxmpc._sweep_draws import load_weights, loop_config, scenarios
from jaxmpc._tuning_config import TuneConfig, load_tune_config, tune_config_to_toml
from jaxmpc._validation import check_choice
from jaxmpc._tuning_loss import (LossSpec, TuneParams, batch_loss, loss_config, params_from_weights, scale_duty,
                                 scale_period, weights_from_params)

__all__ = ["FORMAT", "TuneResult", "TuningSet", "load_tuning", "loss_and_grad", "loss_only", "start_weights", "tune",
           "tuning_set", "weights_to_toml"]

FORMAT = "jaxmpc-tune-1"
# Per row k (the weights after k steps): scalars, then the parameters themselves.
_HISTORY = ("train_loss", "validation_loss", "validation_survived", "grad_norm", "train_failures", "train_fallen",
            "step_s", "log_q", "log_r", "log_period", "log_duty")


@dataclasses.dataclass(frozen=True)
class TuneResult:
    """What :func:`tune` returns (and ``DIR/summary.json`` holds).

    Attributes:
        weights: the tuned :class:`~jaxmpc.Weights` (lowest validation loss).
        start: the start weights.
        best_step: the step whose weights those are (0: the start).
        history: per step (0 = the start), arrays of :data:`_HISTORY` names;
            validation entries are NaN where it was not evaluated.
        wall_s: wall time of this call; compile_s: of its first step.
        period_scale, duty_scale: the gait period's and the stance durations'
            scale factors at ``best_step`` (1.0 unless tuned).
    """

    weights: Weights
    start: Weights
    best_step: int
    history: dict
    wall_s: float
    compile_s: float
    period_scale: float = 1.0
    duty_scale: float = 1.0


def start_weights(config: TuneConfig) -> Weights:
    """The start weights of ``config.start``: Table I, all ones, or a weights file."""
    if config.start == "table1":
        return Weights()
    if config.start == "ones":
        return Weights(Q=np.ones(12), R=np.ones(24))
    return load_weights(config.start)


def weights_to_toml(weights: Weights) -> str:
    """A weights file (``Q`` (12), ``R`` (24)) as read by :func:`~jaxmpc.load_weights`."""
    def row(a):
        return "[" + ", ".join(repr(float(x)) for x in np.asarray(a, np.float64)) + "]"

    return f"# jaxmpc cost weights, eq. (15): Q on (p, Θ, ṗ, ω), R on (r_j, f_j) per foot\nQ = {row(weights.Q)}\n" \
           f"R = {row(weights.R)}\n"


def _optimizer(config: TuneConfig):
    import optax

    return {"adam": optax.adam, "sgd": optax.sgd, "adamw": optax.adamw}[config.optimizer](config.learning_rate)


def _solver_loop(sweep, tolerance: float, period_range: tuple[float, float] | None = None,
                 duty_range: tuple[float, float] | None = None):
    loop = loss_config(loop_config(sweep))
    solver = dataclasses.replace(loop.solver, tol_violation=tolerance, tol_stationarity=tolerance,
                                 tol_complementarity=tolerance)
    loop = dataclasses.replace(loop, solver=solver, checkpoint=True)
    if period_range is not None or duty_range is not None:
        # Sized for the whole range: the phases to reach the duration at the shortest
        # phases, the sub-steps (≤ LoopConfig.substep) at the longest.
        sizes = []
        for p_factor in period_range or (1.0,):
            for d_factor in duty_range or (1.0,):
                base = normalise_scenario(standing_start(sweep.gait, sweep.speed))
                table = jax.tree_util.tree_map(np.asarray, base.gait)
                table = scale_period(scale_duty(table, np.log(d_factor)), np.log(p_factor))
                scaled = jax.tree_util.tree_map(np.asarray, base._replace(gait=table))
                open_loop = dataclasses.replace(loop, n_iterations=None, n_substeps=None)
                sizes.append(resolve_config(open_loop, scaled))
        loop = dataclasses.replace(loop, n_iterations=max(c.n_iterations for c in sizes),
                                   n_substeps=max(c.n_substeps for c in sizes))
    return loop


class TuningSet(NamedTuple):
    """One set of a tuning run, ready for :func:`~jaxmpc.tuning_loss` (see :func:`tuning_set`)."""

    params: TuneParams  # the start's log-weights
    free: TuneParams  # which entries are tuned
    scenario: object  # the batch of scenarios (a Scenario with a leading batch axis)
    config: object  # the resolved LoopConfig of the loss
    spec: LossSpec


def tuning_set(config: TuneConfig, which: str = "train", start: Weights | None = None) -> TuningSet:
    """The start parameters, the batch and the loop of ``config``'s ``"train"`` or ``"validation"`` set.

    ``tuning_loss(*tuning_set(config))`` is the loss the tuner takes at its start.
    ``start``: the start weights, if already read (:func:`start_weights`).
    """
    check_choice("which", which, ("train", "validation"))
    start = start_weights(config) if start is None else start
    params, free = params_from_weights(start, tie_feet=config.tie_feet, period=config.tune_period,
                                       duty=config.tune_duty)
    sweep = getattr(config, which)
    loop = _solver_loop(sweep, config.tolerance, config.period_range if config.tune_period else None,
                        config.duty_range if config.tune_duty else None)
    return TuningSet(params=params, free=free, scenario=scenarios(sweep, np.arange(sweep.samples), start),
                     config=loop, spec=config.loss)


@functools.partial(jax.jit, static_argnames=("config", "spec"))
def loss_and_grad(params: TuneParams, free: TuneParams, scenario, config, spec: LossSpec):
    """``((loss, terms), gradient)`` of :func:`~jaxmpc.tuning_loss`, jitted: the tuner's own compiled gradient."""
    return jax.value_and_grad(batch_loss, has_aux=True)(params, free, scenario, config, spec)


@functools.partial(jax.jit, static_argnames=("config", "spec"))
def loss_only(params: TuneParams, free: TuneParams, scenario, config, spec: LossSpec):
    """``(loss, terms)`` of :func:`~jaxmpc._tuning_loss.batch_loss` without its gradient."""
    return batch_loss(params, free, scenario, config, spec)


def _flat(tree) -> list[np.ndarray]:
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(tree)]


def _save_checkpoint(out, step, params, opt_state, history) -> None:
    arrays = {"step": np.asarray(step), "log_q": np.asarray(params.log_q), "log_r": np.asarray(params.log_r)}
    for name in ("log_period", "log_duty"):
        if getattr(params, name) is not None:
            arrays[name] = np.asarray(getattr(params, name))
    arrays.update({f"opt_{i}": a for i, a in enumerate(_flat(opt_state))})
    arrays.update({f"history.{k}": np.asarray(v, np.float64) for k, v in history.items()})
    atomic_write(os.path.join(out, "checkpoint.npz"), lambda fh: np.savez(fh, **arrays))


def _load_checkpoint(out, params, opt_state):
    with np.load(os.path.join(out, "checkpoint.npz"), allow_pickle=False) as d:
        step = int(d["step"])
        new = TuneParams(log_q=jnp.asarray(d["log_q"]), log_r=jnp.asarray(d["log_r"]),
                         log_period=jnp.asarray(d["log_period"]) if "log_period" in d.files else None,
                         log_duty=jnp.asarray(d["log_duty"]) if "log_duty" in d.files else None)
        leaves, treedef = jax.tree_util.tree_flatten(opt_state)
        restored = [jnp.asarray(d[f"opt_{i}"], dtype=jnp.asarray(x).dtype) for i, x in enumerate(leaves)]
        history = {k: list(d[f"history.{k}"]) for k in _HISTORY}
    return step, new, jax.tree_util.tree_unflatten(treedef, restored), history


def _prepare(config: TuneConfig, out: str, resume: bool) -> None:
    if not check_run_folder(out, config, "tune.toml", load_tune_config, resume=resume):
        return
    meta = {"format": FORMAT, "jaxmpc_version": package_version(), "commit": source_commit(),
            "jax_version": jax.__version__,
            "created": time.strftime("%Y-%m-%d %H:%M:%S %Z")}
    atomic_write(os.path.join(out, "tune.toml"), lambda fh: fh.write(tune_config_to_toml(config).encode()))
    atomic_write(os.path.join(out, "meta.json"), lambda fh: fh.write(json.dumps(meta, indent=2).encode()))


def tune(config: TuneConfig, out: str | os.PathLike | None = None, *, resume: bool = False, progress: bool = True,
         stop_after: int | None = None) -> TuneResult:
    """Tune the MPC's cost weights by gradient descent through the closed loop.

    Args:
        config: the :class:`~jaxmpc.TuneConfig`.
        out: a new (or empty) folder for checkpoints, the tuned weights and the
            report; ``None``: nothing written (no resume).
        resume: continue the run in ``out`` from its checkpoint.
        progress: show a progress bar with the losses and the ETA.
        stop_after: run at most this many steps in this call (then resume).

    Returns:
        A :class:`TuneResult`.
    """
    if not isinstance(config, TuneConfig):
        raise ValueError(f"config must be a jaxmpc TuneConfig, got {type(config).__name__}")
    start = start_weights(config)
    out = None if out is None else os.fspath(out)
    if out is not None:
        _prepare(config, out, resume)
    elif resume:
        raise ValueError("resume needs the folder of the run (out)")
    params, free, train, train_loop, _ = tuning_set(config, "train", start)
    _, _, val, val_loop, _ = tuning_set(config, "validation", start)
    optimizer = _optimizer(config)
    opt_state = optimizer.init(params)
    history = {k: [] for k in _HISTORY}
    step = 0
    if resume and os.path.isfile(os.path.join(out, "checkpoint.npz")):
        step, params, opt_state, history = _load_checkpoint(out, params, opt_state)

    def validate(p):
        loss, terms = loss_only(p, free, val, val_loop, config.loss)
        return float(loss), float(1.0 - np.mean(np.asarray(terms.fallen)))

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=config.steps, initial=step, unit="step", desc="tune", dynamic_ncols=True)
    t_start = time.perf_counter()
    compile_s = None
    done = len(history["train_loss"])
    budget = config.steps if stop_after is None else min(config.steps, done + max(int(stop_after), 1) - 1)
    # Row k of the history is the weights after k steps (row 0: the start); its gradient is taken there.
    while len(history["train_loss"]) <= budget:
        k = len(history["train_loss"])
        t0 = time.perf_counter()
        (loss, terms), grad = loss_and_grad(params, free, train, train_loop, config.loss)
        loss = float(loss)
        evaluate = k % config.validate_every == 0 or k == config.steps
        v_loss, v_surv = validate(params) if evaluate else (np.nan, np.nan)
        history["log_q"].append(np.asarray(params.log_q))
        history["log_r"].append(np.asarray(params.log_r))
        history["log_period"].append(np.asarray(0.0 if params.log_period is None else params.log_period))
        history["log_duty"].append(np.asarray(0.0 if params.log_duty is None else params.log_duty))
        history["train_loss"].append(loss)
        history["validation_loss"].append(v_loss)
        history["validation_survived"].append(v_surv)
        history["grad_norm"].append(float(jnp.sqrt(sum(jnp.sum(g**2) for g in jax.tree_util.tree_leaves(grad)))))
        history["train_failures"].append(float(np.sum(np.asarray(terms.failures))))
        history["train_fallen"].append(float(np.sum(np.asarray(terms.fallen))))
        if not np.isfinite(loss) or not np.isfinite(history["grad_norm"][-1]):
            raise FloatingPointError(f"tuning step {k}: the training loss or its gradient is not finite (loss "
                                     f"{loss}); the checkpoint keeps the last finite step")
        if k < config.steps:
            updates, opt_state = optimizer.update(grad, opt_state, params)
            params = jax.tree_util.tree_map(lambda p, u: p + u, params, updates)
            if params.log_period is not None:  # projected: the timing scales stay in their ranges
                params = params._replace(log_period=jnp.clip(params.log_period, *np.log(config.period_range)))
            if params.log_duty is not None:
                params = params._replace(log_duty=jnp.clip(params.log_duty, *np.log(config.duty_range)))
            step = k + 1
        history["step_s"].append(time.perf_counter() - t0)
        compile_s = history["step_s"][-1] if compile_s is None else compile_s  # this call's first: compiles
        if out is not None:
            _save_checkpoint(out, step, params, opt_state, history)
        if bar is not None:
            bar.n = step  # updates taken so far (the last row is an evaluation only)
            bar.set_postfix_str(f"train {loss:.4g}" + (f", validation {v_loss:.4g} ({v_surv:.0%} up)"
                                                       if evaluate else ""))
            bar.refresh()
        if k == budget:
            break
    if bar is not None:
        bar.close()
    result = _result(config, start, free, history, time.perf_counter() - t_start, compile_s or 0.0)
    if out is not None and len(history["train_loss"]) == config.steps + 1:
        _finish(out, config, result)
    return result


def _result(config, start, free, history, wall, compile_s) -> TuneResult:
    h = {k: np.asarray(v, np.float64) for k, v in history.items()}
    val = np.where(np.isfinite(h["validation_loss"]), h["validation_loss"], np.inf)
    best = int(np.argmin(val)) if np.isfinite(val).any() else len(val) - 1
    w = weights_from_params(TuneParams(log_q=jnp.asarray(h["log_q"][best]), log_r=jnp.asarray(h["log_r"][best])),
                            free)
    w = Weights(Q=np.asarray(w.Q), R=np.asarray(w.R))
    return TuneResult(weights=w, start=start, best_step=best, history=h, wall_s=wall, compile_s=compile_s,
                      period_scale=float(np.exp(h["log_period"][best])), duty_scale=float(np.exp(h["log_duty"][best])))


def load_tuning(out: str | os.PathLike) -> dict:
    """The history and weights of a tuning folder: ``{"history": {...}, "weights": Weights | None, "meta": {...}}``."""
    out = os.fspath(out)
    try:
        with open(os.path.join(out, "meta.json")) as fh:
            meta = json.load(fh)
    except (OSError, json.JSONDecodeError):
        raise ValueError(f"{out}: not a tuning folder (no readable meta.json)") from None
    if meta.get("format") != FORMAT:
        raise ValueError(f"{out}: tuning format {meta.get('format')!r}, this jaxmpc reads {FORMAT!r}")
    history = {}
    path = os.path.join(out, "checkpoint.npz")
    if os.path.isfile(path):
        with np.load(path, allow_pickle=False) as d:
            history = {k[len("history."):]: d[k] for k in d.files if k.startswith("history.")}
    weights = os.path.join(out, "weights.toml")
    return {"history": history, "weights": load_weights(weights) if os.path.isfile(weights) else None, "meta": meta}


def _finish(out, config, result: TuneResult) -> None:
    from jaxmpc._tuning_report import write_tuning_report

    atomic_write(os.path.join(out, "weights.toml"), lambda fh: fh.write(weights_to_toml(result.weights).encode()))
    atomic_write(os.path.join(out, "weights_start.toml"),
                 lambda fh: fh.write(weights_to_toml(result.start).encode()))
    write_tuning_report(out, config, result)
