"""A tuning run, declared: :class:`TuneConfig` and its TOML form (docs/tuning.md).

::

    [tune]
    gait = "trot"
    speed = 1.0
    start = "ones"            # "table1", "ones" or a weights file
    steps = 40
    learning_rate = 0.1       # of the log-weights
    optimizer = "adam"

    [loss]
    tracking = 1.0
    roll = 1.0

    [train]                   # a sweep's disturbances (docs/sweeps.md), fixed seed
    duration = 2.0
    samples = 8
    seed = 1
    [train.push]
    impulse = { uniform = [0.0, 30.0] }
    direction = { uniform = [0.0, 360.0] }
    time = { uniform = [0.5, 1.0] }

    [validation]              # held out: another seed
    duration = 10.0
    samples = 16
    seed = 2

Unknown keys and impossible values are refused with a ``ValueError`` naming
the key, before anything is compiled.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
from typing import Any

from jaxmpc._files import read_toml
from jaxmpc._gaits import GAITS
from jaxmpc._sweep_config import SweepConfig, sweep_config_from_dict, sweep_config_to_toml
from jaxmpc._tuning_loss import LossSpec
from jaxmpc._validation import check_choice, check_int

__all__ = ["OPTIMIZERS", "STARTS", "TuneConfig", "load_tune_config", "tune_config_from_dict", "tune_config_to_toml"]

#: optax optimisers the tuner offers.
OPTIMIZERS = ("adam", "sgd", "adamw")
#: Named start weights (anything else is a weights file path).
STARTS = ("table1", "ones")
# A set's own keys (its [sweep] keys) and the sweep's disturbance tables it takes as [<set>.<table>].
_SET_SCALARS = ("duration", "samples", "seed", "start")
_SET_TABLES = ("push", "mismatch", "noise")
_SET_KEYS = _SET_SCALARS + _SET_TABLES


def _default_train() -> SweepConfig:
    return SweepConfig(duration=2.0, samples=8, seed=1, chunk=8)


def _default_validation() -> SweepConfig:
    return SweepConfig(duration=5.0, samples=8, seed=2, chunk=8)


@dataclasses.dataclass(frozen=True)
class TuneConfig:
    """A tuning run (frozen, hashable): the same as a tuning TOML file (:func:`load_tune_config`).

    Attributes:
        gait, speed, yaw_rate: what the robot is asked to do (shared by both sets).
        start: ``"table1"`` (the paper's weights), ``"ones"`` (every Q and R
            entry 1.0) or the path of a weights file (``.toml``/``.npz``).
            Zero entries stay zero.
        tie_feet: one set of six R entries for the four feet.
        tune_period: also tune the gait period (a scale factor on every time of
            the gait: Remark 3's gait timing with the duty factors kept).
        period_range: the scale factor stays in ``[low, high]`` (the loop is
            sized for both ends: enough phases, sub-steps ≤ 1 ms).
        tune_duty: also tune the duty factors (one scale factor on every
            stance duration at the same period); only for gaits whose cycle
            starts at a touchdown and where no lift-off coincides with a
            touchdown (flying_trot, bound_flight, pronk): elsewhere moving a lift-off
            adds phases, a change of structure rather than of a number.
        duty_range: its scale factor stays in ``[low, high]``, where the phase
            order of the gait must hold.
        steps: optimiser steps.  learning_rate: of the log-weights (> 0).
        optimizer: one of :data:`OPTIMIZERS` (optax).
        tolerance: the solver's three tolerances during tuning.
        validate_every: evaluate the validation set every this many steps
            (and at the first and last).
        loss: :class:`~jaxmpc.LossSpec`.
        train, validation: :class:`~jaxmpc.SweepConfig` disturbance sets (their
            gait and command are this config's; one batch each).
    """

    gait: str = "trot"
    speed: float = 1.0
    yaw_rate: float = 0.0
    start: str = "table1"
    tie_feet: bool = False
    tune_period: bool = False
    period_range: tuple[float, float] = (0.7, 1.4)
    tune_duty: bool = False
    duty_range: tuple[float, float] = (0.8, 1.2)
    steps: int = 40
    learning_rate: float = 0.1
    optimizer: str = "adam"
    tolerance: float = 1e-6
    validate_every: int = 1
    loss: LossSpec = LossSpec()
    train: SweepConfig = dataclasses.field(default_factory=_default_train)
    validation: SweepConfig = dataclasses.field(default_factory=_default_validation)

    def __post_init__(self):
        check_choice("tune.gait", self.gait, tuple(GAITS))
        _finite("tune.speed", self.speed, -5.0, 5.0)
        _finite("tune.yaw_rate", self.yaw_rate, -3.0, 3.0)
        if not isinstance(self.start, str) or not self.start:
            raise ValueError(f"tune.start must be one of {STARTS} or a weights file path, got {self.start!r}")
        if self.start not in STARTS:  # absolute: a run folder's tune.toml reads back the same file
            object.__setattr__(self, "start", os.path.abspath(self.start))
        if not isinstance(self.tie_feet, bool):
            raise ValueError(f"tune.tie_feet must be true or false, got {self.tie_feet!r}")
        for flag, rng in (("tune_period", "period_range"), ("tune_duty", "duty_range")):
            if not isinstance(getattr(self, flag), bool):
                raise ValueError(f"tune.{flag} must be true or false, got {getattr(self, flag)!r}")
            object.__setattr__(self, rng, _scale_range(f"tune.{rng}", getattr(self, rng)))
        if self.tune_duty:
            _check_duty(self.gait, self.duty_range)
        check_int("tune.steps", self.steps, low=1, high=100_000)
        lr = _finite("tune.learning_rate", self.learning_rate, 0.0, 100.0)
        if lr <= 0:
            raise ValueError(f"tune.learning_rate must be > 0, got {self.learning_rate!r}")
        check_choice("tune.optimizer", self.optimizer, OPTIMIZERS)
        tol = _finite("tune.tolerance", self.tolerance, 0.0, 1e-2)
        if tol <= 0:
            raise ValueError(f"tune.tolerance must be > 0, got {self.tolerance!r}")
        check_int("tune.validate_every", self.validate_every, low=1, high=100_000)
        if not isinstance(self.loss, LossSpec):
            raise ValueError(f"tune.loss must be a jaxmpc LossSpec, got {type(self.loss).__name__}")
        for name in ("train", "validation"):
            s = getattr(self, name)
            if not isinstance(s, SweepConfig):
                raise ValueError(f"{name} must be a jaxmpc SweepConfig, got {type(s).__name__}")
            if (s.gait, s.speed, s.yaw_rate) != (self.gait, self.speed, self.yaw_rate):
                s = dataclasses.replace(s, gait=self.gait, speed=self.speed, yaw_rate=self.yaw_rate)
                object.__setattr__(self, name, s)
            if s.chunk != s.samples:  # one batch: one compiled gradient for every step
                object.__setattr__(self, name, dataclasses.replace(s, chunk=s.samples))
            if s.samples > 4096:
                raise ValueError(f"{name}.samples must be ≤ 4096 (one batch per step), got {s.samples}")


def _scale_range(key: str, value) -> tuple[float, float]:
    """``[low, high]`` of a timing scale factor: finite, in [0.2, 5], containing 1 (the gait as defined)."""
    if not (isinstance(value, (tuple, list)) and len(value) == 2):
        raise ValueError(f"{key} must be [low, high], got {value!r}")
    low, high = (_finite(key, v, 0.2, 5.0) for v in value)
    if not low <= 1.0 <= high:
        raise ValueError(f"{key} must contain 1 (the gait as defined): low ≤ 1 ≤ high, got {list(value)}")
    return low, high


def _check_duty(gait: str, duty_range) -> None:
    """The duty factors of ``gait`` can move over ``duty_range`` without changing its phases (else ValueError)."""
    import jax
    import numpy as np

    from jaxmpc._gaits import gait_table
    from jaxmpc._tuning_loss import lift_off_shift, scale_duty

    table = jax.tree_util.tree_map(np.asarray, gait_table(gait))
    n = int(table.n_phases)
    lift = np.asarray(lift_off_shift(table))[:n] > 0
    touch = np.asarray(table.touchdown)[:n].any(axis=-1)
    if not lift.any():
        raise ValueError(f"tune.tune_duty: the {gait} gait has no lift-offs (no stance to shorten)")
    if lift[0] or np.any(lift & touch):
        raise ValueError(f"tune.tune_duty: in the {gait} gait a lift-off coincides with a touchdown (or starts the "
                         "cycle), so a duty factor change adds phases; tune the period, or pick a gait such as "
                         "flying_trot, bound_flight or pronk")
    for factor in duty_range:
        d = np.asarray(scale_duty(table, np.log(factor)).duration)[:n]
        if np.any(d <= 1e-6):
            raise ValueError(f"tune.duty_range: at {factor:g} the {gait} gait's phase order changes (a phase of "
                             "zero length); narrow the range")


def _finite(key, value, low, high) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{key} must be a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v) or not low <= v <= high:
        raise ValueError(f"{key} must be in [{low}, {high}], got {value!r}")
    return v


_TUNE_KEYS = ("gait", "speed", "yaw_rate", "start", "tie_feet", "tune_period", "period_range", "tune_duty",
              "duty_range", "steps", "learning_rate", "optimizer", "tolerance",
              "validate_every")


def _set_from_dict(name: str, table: Any, tune: dict, base_dir: str | None) -> SweepConfig:
    if not isinstance(table, dict):
        raise ValueError(f"[{name}] must be a table")
    bad = sorted(set(table) - set(_SET_KEYS))
    if bad:
        raise ValueError(f"unknown key {name}.{bad[0]}; allowed in [{name}]: {', '.join(_SET_KEYS)}")
    sweep = {k: table[k] for k in _SET_SCALARS if k in table}
    sweep.update({k: tune[k] for k in ("gait", "speed", "yaw_rate") if k in tune})
    if "samples" in sweep and isinstance(sweep["samples"], int) and not isinstance(sweep["samples"], bool):
        sweep["chunk"] = max(1, min(sweep["samples"], 65536))
    data = {"sweep": sweep, **{k: table[k] for k in _SET_TABLES if k in table}}
    try:
        return sweep_config_from_dict(data, base_dir=base_dir)
    except ValueError as err:
        # The sweep's messages name its own sections: name this set's instead.
        tables = "|".join(_SET_TABLES)
        msg = re.sub(rf"\[({tables})\]", rf"[{name}.\1]", str(err))
        msg = re.sub(rf"(?<![\w.\[])({tables})\.", rf"{name}.\1.", msg)
        msg = re.sub(r"(?<![\w.\[])sweep\.", f"{name}.", msg).replace("[sweep]", f"[{name}]")
        raise ValueError(msg) from None


def tune_config_from_dict(data: dict[str, Any], *, base_dir: str | None = None) -> TuneConfig:
    """A :class:`TuneConfig` from the parsed TOML tables; unknown keys are refused."""
    sections = ("tune", "loss", "train", "validation")
    unknown = sorted(set(data) - set(sections))
    if unknown:
        raise ValueError(f"unknown section [{unknown[0]}]; allowed: {', '.join('[' + s + ']' for s in sections)}")
    tune = data.get("tune", {})
    loss = data.get("loss", {})
    loss_keys = [f.name for f in dataclasses.fields(LossSpec)]
    for name, table, keys in (("tune", tune, _TUNE_KEYS), ("loss", loss, loss_keys)):
        if not isinstance(table, dict):
            raise ValueError(f"[{name}] must be a table")
        bad = sorted(set(table) - set(keys))
        if bad:
            raise ValueError(f"unknown key {name}.{bad[0]}; allowed in [{name}]: {', '.join(keys)}")
    kw = dict(tune)
    probe = TuneConfig(**{k: v for k, v in kw.items() if k in ("gait", "speed", "yaw_rate")})  # their errors first
    del probe
    start = kw.get("start")
    if isinstance(start, str) and start not in STARTS and base_dir is not None and not os.path.isabs(start):
        kw["start"] = os.path.normpath(os.path.join(base_dir, start))
    sets = {name: _set_from_dict(name, data.get(name, {}), tune, base_dir) for name in ("train", "validation")
            if name in data}
    return TuneConfig(loss=LossSpec(**loss), **sets, **kw)


def load_tune_config(path: str | os.PathLike) -> TuneConfig:
    """Read a tuning TOML file (a relative ``start`` path is relative to the file)."""
    path = os.fspath(path)
    data = read_toml(path, "tuning config")
    return tune_config_from_dict(data, base_dir=os.path.dirname(os.path.abspath(path)))


def tune_config_to_toml(c: TuneConfig) -> str:
    """The TOML text of ``c`` (read back by :func:`load_tune_config` to an equal config)."""
    q = json.dumps  # a JSON string is a TOML basic string (control characters escaped)
    lines = ["[tune]", f"gait = {q(c.gait)}", f"speed = {float(c.speed)!r}", f"yaw_rate = {float(c.yaw_rate)!r}",
             f"start = {q(c.start)}", f"tie_feet = {'true' if c.tie_feet else 'false'}",
             f"tune_period = {'true' if c.tune_period else 'false'}",
             f"period_range = [{float(c.period_range[0])!r}, {float(c.period_range[1])!r}]",
             f"tune_duty = {'true' if c.tune_duty else 'false'}",
             f"duty_range = [{float(c.duty_range[0])!r}, {float(c.duty_range[1])!r}]", f"steps = {c.steps}",
             f"learning_rate = {float(c.learning_rate)!r}", f"optimizer = {q(c.optimizer)}",
             f"tolerance = {float(c.tolerance)!r}", f"validate_every = {c.validate_every}", "", "[loss]"]
    lines += [f"{f.name} = {float(getattr(c.loss, f.name))!r}" for f in dataclasses.fields(LossSpec)]
    for name in ("train", "validation"):
        s = getattr(c, name)
        lines += ["", f"[{name}]", f"duration = {float(s.duration)!r}", f"samples = {s.samples}", f"seed = {s.seed}",
                  f"start = {q(s.start)}"]
        text = sweep_config_to_toml(s)
        for section in _SET_TABLES:
            block = text.split(f"[{section}]\n", 1)[1].split("\n\n", 1)[0].strip()
            lines += ["", f"[{name}.{section}]", block]
    return "\n".join(lines) + "\n"
