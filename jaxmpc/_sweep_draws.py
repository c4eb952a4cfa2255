"""Deterministic disturbance draws of a sweep, and the batch of scenarios they make.

Rollout ``i``'s draw of every distribution is a pure function of
``(seed, distribution key, component, i)``: a counter-based hash
(splitmix64, three rounds) gives its uniform numbers, so a rollout's
disturbance never depends on the chunk it runs in, the number of processes,
the resume point or the JAX dtype.  Normal variates use Box–Muller on two such
uniforms; grids enumerate the rollout index (the first declared grid varies
fastest).
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from jaxmpc._experiments import resolve_config
from jaxmpc._files import read_npz, read_toml
from jaxmpc._gaits import get_gait
from jaxmpc._params import Params, Weights, validate_weights
from jaxmpc._rotations import euler_to_quat
from jaxmpc._scenario import LoopConfig, PhaseRecord, Scenario, make_pushes, standing_start
from jaxmpc._sweep_config import Dist, SweepConfig

__all__ = ["draw", "draw_disturbances", "load_weights", "loop_config", "phase_speed_error", "scenarios"]

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)
# Components per distribution key: noise.velocity draws x and y separately.
_COMPONENTS = {"noise.velocity": 2}


def _splitmix(x: np.ndarray) -> np.ndarray:
    with np.errstate(over="ignore"):
        z = x + _GOLDEN
        z = (z ^ (z >> np.uint64(30))) * _MIX1
        z = (z ^ (z >> np.uint64(27))) * _MIX2
        return z ^ (z >> np.uint64(31))


def _stream(key: str) -> np.uint64:
    """A fixed 64-bit id of a distribution key (FNV-1a: stable across runs and platforms)."""
    h = np.uint64(0xCBF29CE484222325)
    with np.errstate(over="ignore"):
        for b in key.encode():
            h = (h ^ np.uint64(b)) * np.uint64(0x100000001B3)
    return h


def _uniform(seed: int, key: str, index: np.ndarray) -> np.ndarray:
    """Uniform [0, 1) of each rollout index, from (seed, key, index) alone."""
    base = _splitmix(_splitmix(np.array([seed], np.uint64)) ^ _stream(key))
    z = _splitmix(base ^ _splitmix(np.asarray(index, np.uint64)))
    return (z >> np.uint64(11)).astype(np.float64) * 2.0**-53


def draw(dist: Dist, seed: int, key: str, index: np.ndarray, grid_stride: int = 1) -> np.ndarray:
    """Values of ``dist`` for the rollouts ``index`` (float64, shape of ``index``)."""
    index = np.asarray(index, np.int64)
    p = dist.params
    if dist.kind == "constant":
        return np.full(index.shape, float(p[0]))
    if dist.kind == "grid":
        n = int(p[2])
        k = (index // grid_stride) % n
        return np.full(index.shape, float(p[0])) if n == 1 else p[0] + (p[1] - p[0]) * k / (n - 1)
    u = _uniform(seed, key, index)
    if dist.kind == "uniform":
        return p[0] + (p[1] - p[0]) * u
    if dist.kind == "log_uniform":
        return np.exp(np.log(p[0]) + (np.log(p[1]) - np.log(p[0])) * u)
    if dist.kind == "choice":
        values = np.asarray(p, np.float64)
        return values[np.minimum((u * len(values)).astype(np.int64), len(values) - 1)]
    # normal: Box–Muller on two independent uniforms (1 − u ∈ (0, 1] keeps the log finite)
    u2 = _uniform(seed, key + "#2", index)
    return p[0] + p[1] * np.sqrt(-2.0 * np.log1p(-u)) * np.cos(2.0 * np.pi * u2)


def draw_disturbances(config: SweepConfig, index: np.ndarray) -> dict[str, np.ndarray]:
    """Every distribution of ``config`` drawn for the rollouts ``index``: one array per key (component)."""
    out = {}
    stride = 1
    for key, dist in config.dists().items():
        n = _COMPONENTS.get(key, 1)
        for c in range(n):
            name = key if n == 1 else f"{key}.{'xy'[c]}"
            out[name] = draw(dist, config.seed, name, index, stride)
        stride *= dist.grid_size
    return out


def load_weights(path: str | None) -> Weights:
    """Cost weights from a ``.npz`` or ``.toml`` file with ``Q`` (12,), ``R`` (24,), optional ``QT`` (12,)."""
    if path is None:
        return Weights()
    # The same readers as every other input file: one-line errors naming the file, never unpickling.
    data = read_toml(path, "weights file") if path.endswith(".toml") else read_npz(path, "weights file")
    bad = sorted(set(data) - {"Q", "R", "QT"})
    if bad or "Q" not in data or "R" not in data:
        raise ValueError(f"weights file {path!r} must hold Q (12) and R (24), optionally QT (12); "
                         f"got keys {sorted(data)}")
    arrays = {k: np.asarray(v, dtype=np.float64) for k, v in data.items()}
    return validate_weights(Weights(**arrays))


def phase_speed_error(record: PhaseRecord):
    """What a sweep keeps of each phase (``LoopConfig.save_fn``): enough for the time to recover."""
    return {"time": record.time, "running": record.running,
            "speed_error": jnp.max(jnp.abs(record.speed_error)), "fallen": record.fallen[-1],
            "pushed": jnp.any(record.push != 0)}


def loop_config(config: SweepConfig) -> LoopConfig:
    """The resolved closed-loop configuration of a sweep (summary log: memory does not grow with duration)."""
    gait = get_gait(config.gait)
    loop = LoopConfig(n_phases=gait.n_phases, divisions=4, duration=float(config.duration), seed=config.start,
                      log="summary", save_fn=phase_speed_error)
    return resolve_config(loop, standing_start(gait, config.speed))


def scenarios(config: SweepConfig, index: np.ndarray, weights: Weights | None = None) -> Scenario:
    """The batch of scenarios of rollouts ``index`` (leaves with a leading axis of ``len(index)``)."""
    index = np.asarray(index, np.int64)
    n = index.shape[0]
    d = draw_disturbances(config, index)
    gait = get_gait(config.gait)
    model = Params()
    weights = load_weights(config.weights) if weights is None else weights
    base = standing_start(gait, config.speed, model, yaw_rate=config.yaw_rate, weights=weights,
                          pushes=make_pushes([0.0], [[0.0, 0.0, 0.0]]))
    batch = lambda a: np.repeat(np.asarray(a)[None], n, axis=0)  # noqa: E731

    # Initial state: the standing start plus noise (yaw 0: the body's forward axis is world x).
    p = batch(base.state.p).astype(np.float64)
    p[:, 2] += d["noise.height"]
    v = batch(base.state.v).astype(np.float64)
    v[:, 0] += d["noise.velocity.x"]
    v[:, 1] += d["noise.velocity.y"]
    euler = np.stack([d["noise.roll"], d["noise.pitch"], np.zeros(n)], axis=-1)
    q = np.asarray(euler_to_quat(euler.T)).T if np.any(euler) else batch(base.state.q)  # elementwise: (3, n) → (4, n)
    state = base.state._replace(p=p, q=q.astype(np.float64), v=v, w=batch(base.state.w))

    # The push: ground-plane impulse by magnitude and direction, then vertical and angular parts.
    angle = np.deg2rad(d["push.direction"])
    impulse = np.stack([d["push.impulse"] * np.cos(angle), d["push.impulse"] * np.sin(angle),
                        d["push.vertical"]], axis=-1)[:, None, :]
    angular = np.stack([d["push.angular.roll"], d["push.angular.pitch"], d["push.angular.yaw"]], axis=-1)[:, None]
    t_push = d["push.time"] * (float(gait.period) if config.push.time_unit == "cycles" else 1.0)
    pushes = base.pushes._replace(times=t_push[:, None], impulse=impulse, angular=angular)

    # Model mismatch: the truth body's mass and inertia scaled, the controller's model nominal.
    truth = dataclasses.replace(model, mass=d["mismatch.mass"] * model.mass,
                                inertia=d["mismatch.inertia"][:, None] * np.asarray(model.inertia)[None])
    truth = _batched_params(truth, n)
    return Scenario(state=state, footholds=batch(base.footholds), gait=type(base.gait)(*(batch(x) for x in base.gait)),
                    commands=type(base.commands)(*(batch(x) for x in base.commands)), pushes=pushes, truth=truth,
                    model=_batched_params(model, n), weights=_batched_weights(weights, n))


def _batched_params(params: Params, n: int) -> Params:
    fields = {}
    for f in dataclasses.fields(Params):
        value = np.asarray(getattr(params, f.name), np.float64)
        scalar_shape = np.shape(getattr(Params(), f.name))
        fields[f.name] = value if value.shape == (n,) + scalar_shape else np.repeat(value[None], n, axis=0)
    return dataclasses.replace(params, **fields)


def _batched_weights(weights: Weights, n: int) -> Weights:
    return dataclasses.replace(weights, **{k: np.repeat(np.asarray(getattr(weights, k), np.float64)[None], n, axis=0)
                                           for k in ("Q", "R", "QT") if getattr(weights, k) is not None})
