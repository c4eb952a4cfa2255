"""Problem instances: nominal and randomly perturbed measured states.

Used by the command line (``jaxmpc problem --seed``), the tests and the
benchmarks, so that all of them draw problems from one documented
distribution.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from jaxmpc._gaits import Gait, gait_table, get_gait
from jaxmpc._params import Params, Weights, validate_params
from jaxmpc._problem import Problem, build_problem

__all__ = ["Perturbation", "nominal_footholds", "scenario_problem", "scenario_state"]


@dataclasses.dataclass(frozen=True)
class Perturbation:
    """Half-widths of the uniform perturbation of a measured state.

    Attributes:
        roll: rad.  pitch: rad.
        velocity: m/s, on each horizontal component.
        height: m.
    """

    roll: float = 0.3
    pitch: float = 0.3
    velocity: float = 0.5
    height: float = 0.05


def nominal_footholds(gait: str | Gait, phase_index: int, speed: float, params: Params):
    """Footholds consistent with steady motion at ``speed`` along x, CoM at the origin now.

    A foot that has been down for a time ``s`` since touchdown stands where
    the Raibert term of eq. (18) put it: hip + ``ṗ (T_S/2 − s)``.  Swing feet
    get the point under their hip (unused by the problem).

    Returns:
        (4, 3) world footholds, m.
    """
    gait = get_gait(gait)
    table = gait_table(gait)
    hips = np.array([[s * params.body_length / 2, t * params.body_width / 2, 0.0]
                     for s, t in ((1, -1), (1, 1), (-1, -1), (-1, 1))])
    start = float(table.start[phase_index])
    out = hips.copy()
    for j in range(4):
        since = (start - gait.offsets[j] * gait.period) % gait.period
        if table.contact[phase_index, j] and not table.touchdown[phase_index, j]:
            out[j, 0] += speed * (gait.stance[j] / 2 - since)
    return out


def scenario_state(seed: int | None, speed: float, params: Params,
                   perturbation: Perturbation = Perturbation()):
    """A measured state level at z0 moving at ``speed``; perturbed when ``seed`` is given.

    Returns:
        (12,) numpy state (p, Θ, ṗ, ω).
    """
    x = np.zeros(12)
    x[2] = params.z0
    x[6] = speed
    if seed is not None:
        rng = np.random.default_rng(seed)
        x[3] += rng.uniform(-perturbation.roll, perturbation.roll)
        x[4] += rng.uniform(-perturbation.pitch, perturbation.pitch)
        x[6:8] += rng.uniform(-perturbation.velocity, perturbation.velocity, size=2)
        x[2] += rng.uniform(-perturbation.height, perturbation.height)
    return x


def scenario_problem(gait: str | Gait, speed: float = 0.0, yaw_rate: float = 0.0, phase_index: int = 0,
                     seed: int | None = None, *, params: Params | None = None,
                     weights: Weights | None = None, n_phases: int | None = None, divisions: int = 4,
                     perturbation: Perturbation = Perturbation()) -> Problem:
    """Build the problem ``jaxmpc problem`` writes: steady motion, optionally perturbed.

    Args:
        gait: library name or :class:`Gait`.
        speed: commanded forward speed, m/s.
        yaw_rate: commanded yaw rate, rad/s.
        phase_index: gait phase that starts now.
        seed: random seed for the perturbation (``None``: unperturbed).
        params, weights, n_phases, divisions: as in :func:`jaxmpc.build_problem`.
        perturbation: perturbation half-widths.

    Returns:
        The :class:`Problem`.
    """
    params = validate_params(Params() if params is None else params)
    gait = get_gait(gait)
    if not isinstance(phase_index, (int, np.integer)) or not 0 <= phase_index < int(gait_table(gait).n_phases):
        raise ValueError(f"phase_index must be in [0, {int(gait_table(gait).n_phases)}) for gait "
                         f"{gait.name!r}, got {phase_index!r}")
    for name, value in (("speed", speed), ("yaw_rate", yaw_rate)):
        if not np.isfinite(value):
            raise ValueError(f"{name} must be finite, got {value!r}")
    x0 = scenario_state(seed, speed, params, perturbation)
    feet = nominal_footholds(gait, phase_index, speed, params)
    return build_problem(x0, feet, gait, phase_index, (speed, 0.0, yaw_rate), yaw_d0=0.0, params=params,
                         weights=weights, n_phases=n_phases, divisions=divisions)
