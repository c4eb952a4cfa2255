"""A Monte-Carlo disturbance sweep, declared: :class:`SweepConfig` and its TOML form.

A sweep runs ``samples`` closed-loop rollouts of one gait and command; rollout
``i`` draws its disturbance — a push (impulse magnitude and ground-plane
direction, vertical and angular parts, time), a model mismatch (truth mass
and inertia against the controller's model) and noise on the initial state —
from the distributions declared here, as a function of ``(seed, i)`` alone
(:mod:`jaxmpc._sweep_draws`).

Every value is a :class:`Dist`: a constant, ``uniform``, ``normal``,
``log_uniform``, ``choice`` or a ``grid``.  In TOML a constant is a number and
a distribution a one-key table::

    [sweep]
    gait = "trot"
    speed = 1.0
    duration = 5.0
    samples = 10000
    seed = 0

    [push]
    impulse = { uniform = [0.0, 60.0] }     # N s, in the ground plane
    direction = { uniform = [0.0, 360.0] }  # deg from the body's forward axis, 90 = left
    time = { uniform = [1.0, 3.0] }         # s (or gait cycles with time_unit = "cycles")

Unknown keys and impossible values are refused with a ``ValueError`` that
names the key and what it allows, before anything is compiled.
"""

from __future__ import annotations

import dataclasses
import math
import os
from typing import Any

import numpy as np

from jaxmpc._files import read_toml
from jaxmpc._gaits import GAITS
from jaxmpc._scenario import SEEDS, LoopConfig
from jaxmpc._validation import check_choice, check_int

__all__ = ["DISTRIBUTIONS", "Dist", "Disturbances", "Mismatch", "Noise", "PushSpec", "SweepConfig",
           "load_sweep_config", "sweep_config_to_toml"]

#: Distribution kinds and their parameters.
DISTRIBUTIONS = {
    "constant": ("value",),
    "uniform": ("low", "high"),
    "normal": ("mean", "std"),
    "log_uniform": ("low", "high"),
    "choice": ("values",),
    "grid": ("low", "high", "n"),
}
TIME_UNITS = ("s", "cycles")
# Rollouts per compiled call: large enough to batch the truth model well, small enough
# that a killed chunk loses little and memory stays flat.
DEFAULT_CHUNK = 256


@dataclasses.dataclass(frozen=True)
class Dist:
    """A scalar distribution (frozen, hashable).

    Attributes:
        kind: one of :data:`DISTRIBUTIONS`.
        params: its parameters: ``constant (value,)``, ``uniform (low, high)``,
            ``normal (mean, std)``, ``log_uniform (low, high)`` (0 < low ≤ high),
            ``choice (values…)`` (equally likely), ``grid (low, high, n)``: n
            equally spaced values, enumerated by the rollout index (several grids
            form their product, the first declared varying fastest).
    """

    kind: str = "constant"
    params: tuple = (0.0,)

    def __post_init__(self):
        _validate_dist("Dist", self.kind, self.params)

    @property
    def is_constant(self) -> bool:
        return self.kind == "constant"

    @property
    def grid_size(self) -> int:
        """Number of grid values (1 for anything but a grid)."""
        return int(self.params[2]) if self.kind == "grid" else 1

    def support(self) -> tuple[float, float]:
        """Smallest and largest value it can take (±inf for a normal)."""
        k, p = self.kind, self.params
        if k == "constant":
            return float(p[0]), float(p[0])
        if k in ("uniform", "log_uniform", "grid"):
            return float(p[0]), float(p[1])
        if k == "choice":
            return float(min(p)), float(max(p))
        return (-math.inf, math.inf) if p[1] > 0 else (float(p[0]), float(p[0]))

    def to_toml(self) -> str:
        if self.kind == "constant":
            return repr(float(self.params[0]))
        if self.kind == "choice":
            return "{ choice = [" + ", ".join(repr(float(v)) for v in self.params) + "] }"
        values = [repr(float(v)) for v in self.params[:2]] + ([str(int(self.params[2]))] if self.kind == "grid" else [])
        return "{ " + self.kind + " = [" + ", ".join(values) + "] }"


def constant(value: float) -> Dist:
    return Dist("constant", (float(value),))


def _validate_dist(name: str, kind: str, p: tuple) -> None:
    check_choice(f"{name} kind", kind, DISTRIBUTIONS)
    if not isinstance(p, tuple):
        raise ValueError(f"{name}: parameters must be a tuple, got {type(p).__name__}")
    want = DISTRIBUTIONS[kind]
    if kind == "choice":
        if len(p) < 1:
            raise ValueError(f"{name}: choice needs at least one value")
    elif len(p) != len(want):
        raise ValueError(f"{name}: {kind} takes [{', '.join(want)}], got {list(p)}")
    for v in p:
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not math.isfinite(v):
            raise ValueError(f"{name}: {kind} parameters must be finite numbers, got {list(p)}")
    if kind in ("uniform", "log_uniform", "grid") and p[0] > p[1]:
        raise ValueError(f"{name}: {kind} needs low ≤ high, got {list(p[:2])}")
    if kind == "log_uniform" and p[0] <= 0:
        raise ValueError(f"{name}: log_uniform needs 0 < low, got {p[0]}")
    if kind == "normal" and p[1] < 0:
        raise ValueError(f"{name}: normal needs std ≥ 0, got {p[1]}")
    if kind == "grid" and (float(p[2]) != int(p[2]) or int(p[2]) < 1):
        raise ValueError(f"{name}: grid needs an integer n ≥ 1 values, got {p[2]}")


@dataclasses.dataclass(frozen=True)
class PushSpec:
    """One push per rollout at the CoM (SPEC §2), world frame at the push time.

    Attributes:
        impulse: magnitude of the ground-plane impulse, N s (≥ 0).
        direction: its direction, degrees counter-clockwise from the body's
            forward axis at the start (0 forward, 90 left, 180 backward).
        vertical: vertical impulse, N s (positive up).
        angular: (roll, pitch, yaw) angular impulse about the world axes, N m s.
        time: when, in ``time_unit``; applied at the first phase start at or
            after it.
        time_unit: ``"s"`` or ``"cycles"`` (gait periods, so ``1.5`` is half
            way through the second cycle).
    """

    impulse: Dist = constant(0.0)
    direction: Dist = constant(0.0)
    vertical: Dist = constant(0.0)
    angular: tuple[Dist, Dist, Dist] = (constant(0.0), constant(0.0), constant(0.0))
    time: Dist = constant(1.0)
    time_unit: str = "s"


@dataclasses.dataclass(frozen=True)
class Mismatch:
    """Truth model against the controller's: scale factors of Table II's mass and inertia (> 0)."""

    mass: Dist = constant(1.0)
    inertia: Dist = constant(1.0)


@dataclasses.dataclass(frozen=True)
class Noise:
    """Noise added to the standing start.

    Attributes:
        velocity: on each horizontal velocity component, m/s.
        roll, pitch: initial attitude, rad.
        height: initial CoM height offset, m.
    """

    velocity: Dist = constant(0.0)
    roll: Dist = constant(0.0)
    pitch: Dist = constant(0.0)
    height: Dist = constant(0.0)


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    """A sweep (frozen, hashable): the same as a sweep TOML file (:func:`load_sweep_config`, docs/sweeps.md).

    Attributes:
        gait: a library gait name.
        speed: commanded forward speed, m/s.  yaw_rate: commanded yaw rate, rad/s.
        duration: simulated time of each rollout, s.
        samples: number of rollouts.
        seed: the draws of rollout i depend only on ``(seed, i)``.
        start: where each closed-loop solve starts, one of :data:`jaxmpc.SEEDS`
            (``LoopConfig.seed``: Table III's cases A–D, where A–C also set
            R = 0, or a warm start; default ``LoopConfig``'s).
        chunk: rollouts per compiled call (one program for every chunk).
        push, mismatch, noise: the disturbance distributions.
        weights: optional path of a weights file (``.npz`` or ``.toml`` with
            ``Q`` (12), ``R`` (24), optional ``QT`` (12)); default Table I.
        recover_speed: a pushed rollout has recovered once the speed error
            stays below this, m/s (SPEC §9's 0.1).
    """

    gait: str = "trot"
    speed: float = 1.0
    yaw_rate: float = 0.0
    duration: float = 5.0
    samples: int = 1000
    seed: int = 0
    start: str = LoopConfig().seed
    chunk: int = DEFAULT_CHUNK
    push: PushSpec = PushSpec()
    mismatch: Mismatch = Mismatch()
    noise: Noise = Noise()
    weights: str | None = None
    recover_speed: float = 0.1

    def __post_init__(self):
        validate_sweep_config(self)

    def dists(self) -> dict[str, Dist]:
        """Every distribution by its dotted key, in the fixed order the draws use."""
        p, m, n = self.push, self.mismatch, self.noise
        return {
            "push.impulse": p.impulse, "push.direction": p.direction, "push.vertical": p.vertical,
            "push.angular.roll": p.angular[0], "push.angular.pitch": p.angular[1], "push.angular.yaw": p.angular[2],
            "push.time": p.time, "mismatch.mass": m.mass, "mismatch.inertia": m.inertia,
            "noise.velocity": n.velocity, "noise.roll": n.roll, "noise.pitch": n.pitch, "noise.height": n.height,
        }


# Disturbances as drawn for a set of rollouts (one array per key of SweepConfig.dists).
Disturbances = dict


def _number(key: str, value, *, low=None, high=None, low_open=False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{key} must be a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"{key} must be finite, got {value!r}")
    if low is not None and (v <= low if low_open else v < low):
        raise ValueError(f"{key} must be {'>' if low_open else '≥'} {low}, got {value!r}")
    if high is not None and v > high:
        raise ValueError(f"{key} must be ≤ {high}, got {value!r}")
    return v


# Allowed ranges of each distribution's support: (low, high, low_open).
_RANGES = {
    "push.impulse": (0.0, None, False), "push.direction": (None, None, False), "push.vertical": (None, None, False),
    "push.angular.roll": (None, None, False), "push.angular.pitch": (None, None, False),
    "push.angular.yaw": (None, None, False), "push.time": (0.0, None, False),
    "mismatch.mass": (0.0, None, True), "mismatch.inertia": (0.0, None, True),
    "noise.velocity": (None, None, False), "noise.roll": (-1.0, 1.0, False), "noise.pitch": (-1.0, 1.0, False),
    "noise.height": (-0.2, 0.2, False),
}


def validate_sweep_config(c: SweepConfig) -> None:
    """Refuse impossible sweeps, naming the key (raises ``ValueError``)."""
    check_choice("sweep.gait", c.gait, tuple(GAITS))
    _number("sweep.speed", c.speed, low=-5.0, high=5.0)
    _number("sweep.yaw_rate", c.yaw_rate, low=-3.0, high=3.0)
    _number("sweep.duration", c.duration, low=0.0, high=600.0, low_open=True)
    check_int("sweep.samples", c.samples, low=1, high=10**8)
    check_int("sweep.seed", c.seed, low=0, high=2**63 - 1)
    check_choice("sweep.start", c.start, SEEDS)
    check_int("sweep.chunk", c.chunk, low=1, high=65536)
    _number("sweep.recover_speed", c.recover_speed, low=0.0, low_open=True)
    check_choice("push.time_unit", c.push.time_unit, TIME_UNITS)
    if not (isinstance(c.push.angular, tuple) and len(c.push.angular) == 3):
        raise ValueError("push.angular must be three distributions (roll, pitch, yaw), N m s")
    if c.weights is not None and not isinstance(c.weights, str):
        raise ValueError(f"sweep.weights must be a file path, got {c.weights!r}")
    for key, d in c.dists().items():
        if not isinstance(d, Dist):
            raise ValueError(f"{key} must be a jaxmpc Dist, got {type(d).__name__}")
        _validate_dist(key, d.kind, d.params)
        low, high, low_open = _RANGES[key]
        lo, hi = d.support()
        if d.kind == "normal" and (low is not None or high is not None) and d.params[1] > 0:
            raise ValueError(f"{key}: a normal distribution is unbounded; {key} must stay in "
                             f"{_range_text(low, high, low_open)}: use uniform or a grid")
        if (low is not None and (lo <= low if low_open else lo < low)) or (high is not None and hi > high):
            raise ValueError(f"{key} must stay in {_range_text(low, high, low_open)}, got {d.kind} {list(d.params)}")
    latest = c.push.time.support()[1] * (1.0 if c.push.time_unit == "s" else float(GAITS[c.gait].period))
    pushed = any(d.support() != (0.0, 0.0) for k, d in c.dists().items()
                 if k.startswith("push.") and k not in ("push.direction", "push.time"))
    if latest >= c.duration and pushed:
        raise ValueError(f"push.time must be before sweep.duration ({c.duration} s), got up to {latest:g} s")


def _range_text(low, high, low_open) -> str:
    left = "(" if low_open else "["
    return f"{left}{'-inf' if low is None else low}, {'inf' if high is None else high}]"


# ---------------------------------------------------------------------------
# TOML
# ---------------------------------------------------------------------------

_SECTIONS = {
    "sweep": ("gait", "speed", "yaw_rate", "duration", "samples", "seed", "start", "chunk", "weights",
              "recover_speed"),
    "push": ("impulse", "direction", "vertical", "angular", "time", "time_unit"),
    "mismatch": ("mass", "inertia"),
    "noise": ("velocity", "roll", "pitch", "height"),
}


def _dist(key: str, value) -> Dist:
    if isinstance(value, dict):
        if len(value) != 1:
            raise ValueError(f"{key} must be a number or a one-key table of {tuple(DISTRIBUTIONS)}, got {value!r}")
        kind, params = next(iter(value.items()))
        check_choice(f"{key} distribution", kind, DISTRIBUTIONS)
        params = tuple(params) if isinstance(params, (list, tuple)) else (params,)
        _validate_dist(key, kind, params)
        return Dist(kind, params)
    _number(key, value)
    return constant(value)


def sweep_config_from_dict(data: dict[str, Any], *, base_dir: str | None = None) -> SweepConfig:
    """A :class:`SweepConfig` from the parsed TOML tables; unknown keys are refused."""
    unknown = sorted(set(data) - set(_SECTIONS))
    if unknown:
        raise ValueError(f"unknown section [{unknown[0]}]; allowed: {', '.join('[' + s + ']' for s in _SECTIONS)}")
    for section, keys in _SECTIONS.items():
        table = data.get(section, {})
        if not isinstance(table, dict):
            raise ValueError(f"[{section}] must be a table")
        bad = sorted(set(table) - set(keys))
        if bad:
            raise ValueError(f"unknown key {section}.{bad[0]}; allowed in [{section}]: {', '.join(keys)}")
    sweep = dict(data.get("sweep", {}))
    push = dict(data.get("push", {}))
    kw = {}
    for k in ("impulse", "direction", "vertical", "time"):
        if k in push:
            kw[k] = _dist(f"push.{k}", push[k])
    if "angular" in push:
        ang = push["angular"]
        if not isinstance(ang, list) or len(ang) != 3:
            raise ValueError(f"push.angular must be a list of three values (roll, pitch, yaw), N m s, got {ang!r}")
        kw["angular"] = tuple(_dist(f"push.angular.{a}", v) for a, v in zip(("roll", "pitch", "yaw"), ang))
    if "time_unit" in push:
        kw["time_unit"] = push["time_unit"]
    mismatch = Mismatch(**{k: _dist(f"mismatch.{k}", v) for k, v in data.get("mismatch", {}).items()})
    noise = Noise(**{k: _dist(f"noise.{k}", v) for k, v in data.get("noise", {}).items()})
    weights = sweep.pop("weights", None)
    if weights is not None:
        if not isinstance(weights, str):
            raise ValueError(f"sweep.weights must be a file path, got {weights!r}")
        if base_dir is not None and not os.path.isabs(weights):
            weights = os.path.normpath(os.path.join(base_dir, weights))
    return SweepConfig(push=PushSpec(**kw), mismatch=mismatch, noise=noise, weights=weights, **sweep)


def load_sweep_config(path: str | os.PathLike) -> SweepConfig:
    """Read a sweep TOML file (relative ``weights`` paths are relative to the file)."""
    path = os.fspath(path)
    data = read_toml(path, "sweep config")
    return sweep_config_from_dict(data, base_dir=os.path.dirname(os.path.abspath(path)))


def sweep_config_to_toml(c: SweepConfig) -> str:
    """The TOML text of ``c`` (read back by :func:`load_sweep_config` to an equal config)."""
    lines = ["[sweep]", f"gait = {c.gait!r}".replace("'", '"'), f"speed = {float(c.speed)!r}",
             f"yaw_rate = {float(c.yaw_rate)!r}", f"duration = {float(c.duration)!r}", f"samples = {int(c.samples)}",
             f"seed = {int(c.seed)}", f'start = "{c.start}"', f"chunk = {int(c.chunk)}",
             f"recover_speed = {float(c.recover_speed)!r}"]
    if c.weights is not None:
        lines.append('weights = "' + c.weights.replace("\\", "\\\\").replace('"', '\\"') + '"')
    p = c.push
    lines += ["", "[push]", f"impulse = {p.impulse.to_toml()}", f"direction = {p.direction.to_toml()}",
              f"vertical = {p.vertical.to_toml()}", "angular = [" + ", ".join(d.to_toml() for d in p.angular) + "]",
              f"time = {p.time.to_toml()}", f'time_unit = "{p.time_unit}"']
    lines += ["", "[mismatch]", f"mass = {c.mismatch.mass.to_toml()}", f"inertia = {c.mismatch.inertia.to_toml()}"]
    n = c.noise
    lines += ["", "[noise]", f"velocity = {n.velocity.to_toml()}", f"roll = {n.roll.to_toml()}",
              f"pitch = {n.pitch.to_toml()}", f"height = {n.height.to_toml()}", ""]
    return "\n".join(lines)
