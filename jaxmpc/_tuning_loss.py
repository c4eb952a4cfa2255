"""A differentiable closed-loop loss of the MPC's cost weights (the tuner's objective, docs/tuning.md).

The loss of one rollout is a weighted sum of smooth terms over its division
ends (:class:`LossSpec`):

* ``tracking``: ``∫ ‖v − v_d‖² dt / duration`` (``RolloutStats.tracking_cost``);
* ``roll``, ``pitch``: mean of ``(angle / scale)²``; ``height``: mean of
  ``((z − z0) / scale)²`` — a differentiable stand-in for falling: a fallen
  rollout is frozen at its fall state, so the rest of its time keeps that
  excursion;
* ``effort``: mean of ``Σ_j ‖f_j‖² / (m g)²`` over the applied forces;
* ``mpc_cost``: mean objective (11)–(12) of the solves, over its value at
  the start weights (optional).

The batch loss is the mean over rollouts.  It is differentiated with respect
to the logs of the diagonal weights (:class:`TuneParams`), so the weights stay
positive, through the RK4 truth model (eqs. 1–3) and through every solve by
the solver's implicit differentiation; a solve that did not converge pulls
back a zero cotangent (it ran the reference policy) and is counted in the
auxiliary output.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxmpc._loop import closed_loop_batch
from jaxmpc._params import Weights
from jaxmpc._rotations import quat_to_rot, rot_to_euler
from jaxmpc._scenario import LoopConfig, PhaseRecord, Scenario
from jaxmpc._validation import check_type

__all__ = ["LossSpec", "TuneParams", "batch_loss", "lift_off_shift", "params_from_weights", "scale_duty",
           "scale_period", "tuning_record", "weights_from_params"]


@dataclasses.dataclass(frozen=True)
class LossSpec:
    """Weights and scales of the closed-loop loss (frozen, hashable; see the module docstring).

    Attributes:
        tracking: weight of the mean squared velocity error, (m/s)⁻².
        roll, pitch: weights of the mean squared roll and pitch over ``angle_scale``.
        height: weight of the mean squared height error over ``height_scale``.
        effort: weight of the mean squared force over ``(m g)²``.
        mpc_cost: weight of the solves' mean objective (relative to its scale).
        angle_scale: rad.  height_scale: m.  mpc_cost_scale: objective units.
    """

    tracking: float = 1.0
    roll: float = 1.0
    pitch: float = 1.0
    height: float = 1.0
    effort: float = 0.0
    mpc_cost: float = 0.0
    angle_scale: float = 0.1
    height_scale: float = 0.05
    mpc_cost_scale: float = 1.0

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"loss.{f.name} must be a finite number, got {v!r}")
            if f.name.endswith("scale") and v <= 0:
                raise ValueError(f"loss.{f.name} must be > 0, got {v!r}")
            if not f.name.endswith("scale") and v < 0:
                raise ValueError(f"loss.{f.name} must be ≥ 0, got {v!r}")


class TuneParams(NamedTuple):
    """What the tuner optimises: logs of the diagonal weights of eq. (15), optionally of the gait period.

    Attributes:
        log_q: (12,) ``log Q`` (the terminal weight follows Q, SPEC §6).
        log_r: (24,) ``log R``, or (6,) when the four feet share one set.
        log_period: ``None``, or () the log of the gait period's scale factor
            (0: the gait as defined).  The period enters the problem only
            through the division times (Remark 3): every phase start and
            duration, the period and the stance durations scale together, so
            the duty factors and the phase structure stay as they are.
        log_duty: ``None``, or () the log of a scale factor on every stance
            duration at a fixed period (the duty factors; :func:`scale_duty`).
    """

    log_q: jnp.ndarray
    log_r: jnp.ndarray
    log_period: jnp.ndarray | None = None
    log_duty: jnp.ndarray | None = None


def scale_period(table, log_period):
    """The :class:`~jaxmpc.GaitTable` (batched or not) with every time scaled by ``exp(log_period)``."""
    if log_period is None:
        return table
    k = jnp.exp(log_period)
    return table._replace(start=table.start * k, duration=table.duration * k, period=table.period * k,
                          stance=table.stance * k)


def lift_off_shift(table):
    """Per phase row: the stance duration of the feet that lift off at its start (0 where none does), s.

    A row starts with a lift-off where a foot in stance in the previous phase
    (cyclically) is not in stance in this one.
    """
    contact = jnp.asarray(table.contact)
    k = jnp.broadcast_to(jnp.arange(contact.shape[-2]), contact.shape[:-1])  # same rank as n: no rank promotion
    n = jnp.asarray(table.n_phases)[..., None]
    prev = jnp.where(k == 0, n - 1, k - 1)
    before = jnp.take_along_axis(contact, jnp.broadcast_to(prev[..., None], contact.shape), axis=-2)
    lifting = before & ~contact & (k < n)[..., None]
    return jnp.max(jnp.where(lifting, jnp.asarray(table.stance)[..., None, :], 0.0), axis=-1)


def scale_duty(table, log_duty):
    """The table with every stance duration scaled by ``exp(log_duty)`` at the same period (duty factors).

    Touchdowns keep their times (offsets are fractions of the period); each
    lift-off moves with its foot's stance, so every phase start moves by
    ``(exp(log_duty) − 1)·T_S`` of the feet lifting off there.  Valid while the
    event order holds (:func:`~jaxmpc._tuning_config` checks its range).
    """
    if log_duty is None:
        return table
    k = jnp.exp(log_duty)
    start = table.start + lift_off_shift(table) * (k - 1.0)
    n = jnp.asarray(table.n_phases)[..., None]
    idx = jnp.broadcast_to(jnp.arange(start.shape[-1]), start.shape)
    after = jnp.concatenate([start[..., 1:], jnp.zeros_like(start[..., :1])], axis=-1)
    end = jnp.where(idx == n - 1, jnp.asarray(table.period)[..., None], after)
    duration = jnp.where(idx < n, end - start, 0.0)
    return table._replace(start=jnp.where(idx < n, start, 0.0), duration=duration, stance=table.stance * k)


def weights_from_params(params: TuneParams, free: TuneParams | None = None) -> Weights:
    """The :class:`~jaxmpc.Weights` of ``params`` (R tiled over the feet when it has 6 entries).

    ``free`` (booleans of the same shapes) marks the tuned entries; the others
    are zero (Table I's zero weights on the horizontal position stay zero).
    """
    Q, R = jnp.exp(params.log_q), jnp.exp(params.log_r)
    if free is not None:  # (free.log_period, when present, is True: nothing to mask)
        Q, R = jnp.where(free.log_q, Q, 0.0), jnp.where(free.log_r, R, 0.0)
    if R.shape[-1] == 6:
        R = jnp.tile(R, 4)
    return Weights(Q=Q, R=R, QT=None)


def params_from_weights(weights: Weights, tie_feet: bool = False, period: bool = False,
                        duty: bool = False) -> tuple[TuneParams, TuneParams]:
    """``(params, free)``: logs of the positive entries of ``weights`` and which they are (zeros stay zero).

    ``tie_feet``: one set of six R entries for the four feet (they must be equal in ``weights``).
    ``period``, ``duty``: also tune the gait period, the duty factors (their logs start at 0).
    """
    Q, R = np.asarray(weights.Q, np.float64), np.asarray(weights.R, np.float64)
    if weights.QT is not None and not np.array_equal(np.asarray(weights.QT), Q):
        raise ValueError("tuning ties the terminal weight to Q (QT = None); the start weights have a different QT")
    if np.any(Q < 0) or np.any(R < 0) or not (np.all(np.isfinite(Q)) and np.all(np.isfinite(R))):
        raise ValueError("start weights must be finite and ≥ 0")
    if tie_feet:
        feet = R.reshape(4, 6)
        if not np.all(feet == feet[:1]):
            raise ValueError("tie_feet: the start weights' R must be the same for the four feet")
        R = feet[0]
    free = TuneParams(log_q=Q > 0, log_r=R > 0)
    if not (free.log_q.any() or free.log_r.any()):
        raise ValueError("start weights: nothing to tune (every entry is zero)")
    logs = TuneParams(log_q=jnp.asarray(np.log(np.where(Q > 0, Q, 1.0))),
                      log_r=jnp.asarray(np.log(np.where(R > 0, R, 1.0))))
    if period:
        logs = logs._replace(log_period=jnp.zeros(()))
    if duty:
        logs = logs._replace(log_duty=jnp.zeros(()))
    return logs, TuneParams(log_q=jnp.asarray(free.log_q), log_r=jnp.asarray(free.log_r),
                            log_period=jnp.asarray(True) if period else None,
                            log_duty=jnp.asarray(True) if duty else None)


def tuning_record(record: PhaseRecord):
    """What the loss keeps of each phase (``LoopConfig.save_fn``): per division roll, pitch, height, effort."""
    q = record.states.q  # (K, 4)
    euler = jax.vmap(lambda qq: rot_to_euler(quat_to_rot(qq)))(q)  # (K, 3)
    return {"time": record.time, "division_time": record.division_time, "roll": euler[:, 0],
            "pitch": euler[:, 1], "height": record.states.p[:, 2],
            "force_sq": jnp.sum(record.forces**2, axis=(-2, -1)), "objective": record.objective,
            "running": record.running, "failed": record.failed}


class LossTerms(NamedTuple):
    """Per-rollout terms (B,) of the loss (unweighted) and what the batch counted."""

    tracking: jnp.ndarray
    roll: jnp.ndarray
    pitch: jnp.ndarray
    height: jnp.ndarray
    effort: jnp.ndarray
    mpc_cost: jnp.ndarray
    fallen: jnp.ndarray  # (B,) bool
    failures: jnp.ndarray  # (B,) int32 solves that did not converge (zero gradient)
    solves: jnp.ndarray  # (B,) int32


def loss_terms(rollout, scenario: Scenario, config: LoopConfig, spec: LossSpec) -> LossTerms:
    """The per-rollout terms of a batch rollout run with ``save_fn=tuning_record``."""
    saved, stats = rollout.saved, rollout.stats
    duration = config.duration
    # Division ends within the duration (the last phase may run past it); a fallen
    # rollout's frozen state keeps counting until the end.
    inside = (saved["division_time"] <= duration + 1e-9).astype(saved["roll"].dtype)  # (B, n, K)
    count = jnp.maximum(jnp.sum(inside, axis=(1, 2)), 1.0)

    def mean(x):
        return jnp.sum(inside * x, axis=(1, 2)) / count

    z0 = scenario.model.z0[:, None, None]  # the controller's model: what the user asks of the robot
    weight = scenario.model.mass * jnp.linalg.norm(scenario.model.gravity, axis=-1)
    ran = saved["running"].astype(saved["objective"].dtype)
    return LossTerms(
        tracking=stats.tracking_cost / duration,
        roll=mean((saved["roll"] / spec.angle_scale) ** 2),
        pitch=mean((saved["pitch"] / spec.angle_scale) ** 2),
        height=mean(((saved["height"] - z0) / spec.height_scale) ** 2),
        effort=mean(saved["force_sq"] / weight[:, None, None] ** 2),
        mpc_cost=jnp.sum(ran * saved["objective"], axis=1) / jnp.maximum(jnp.sum(ran, axis=1), 1.0)
        / spec.mpc_cost_scale,
        fallen=stats.fallen, failures=stats.failures, solves=stats.solves)


def combine(terms: LossTerms, spec: LossSpec):
    """Per-rollout loss (B,) from its terms."""
    return (spec.tracking * terms.tracking + spec.roll * terms.roll + spec.pitch * terms.pitch
            + spec.height * terms.height + spec.effort * terms.effort + spec.mpc_cost * terms.mpc_cost)


def batch_loss(params: TuneParams, free: TuneParams, scenario: Scenario, config: LoopConfig, spec: LossSpec,
               chunk: int = 1):
    """Mean closed-loop loss of the batch ``scenario`` with the weights of ``params``; returns ``(loss, terms)``.

    ``free``: the tuned entries (:func:`params_from_weights`).  ``config`` must
    be resolved with ``log="summary"`` and ``save_fn=tuning_record``
    (:func:`~jaxmpc.tuning_loop_config`).  Differentiable with respect to ``params``.
    """
    weights = weights_from_params(params, free)
    B = scenario.state.p.shape[0]
    batched = Weights(Q=jnp.broadcast_to(weights.Q, (B, 12)), R=jnp.broadcast_to(weights.R, (B, 24)), QT=None)
    gait = scale_period(scale_duty(scenario.gait, params.log_duty), params.log_period)
    scenario = scenario._replace(weights=batched, gait=gait)
    rollout = closed_loop_batch(scenario, config, chunk)
    terms = loss_terms(rollout, scenario, config, spec)
    return jnp.mean(combine(terms, spec)), terms


def loss_config(config: LoopConfig) -> LoopConfig:
    """A resolved ``LoopConfig`` set up for :func:`~jaxmpc.tuning_loss`: summary log and the loss's per-phase record."""
    check_type("config", config, LoopConfig)
    return dataclasses.replace(config, log="summary", save_fn=tuning_record)
