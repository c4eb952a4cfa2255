"""Physical parameters and cost weights (SPEC §1, §6; paper Tables I and II).

Notation (SPEC §1): SI units, world frame x forward / y left / z up, ground at
z = 0, leg order 0 FR, 1 FL, 2 HR, 3 HL.  Hips sit at ``(±L/2, ±W/2, 0)`` in the
body frame.

Both classes are frozen dataclasses registered as JAX pytrees: every numeric
field is a leaf, so a batch of rollouts may carry a batch of parameters (model
mismatch sweeps) and gradients flow into the weights (tuning).
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from jaxmpc._validation import check_array, check_type, is_traced

__all__ = ["Params", "Weights", "check_params", "hip_offsets", "validate_params", "validate_weights"]


def _vec(*values: float) -> np.ndarray:
    out = np.array(values, dtype=np.float64)
    out.setflags(write=False)
    return out


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Params:
    """Body, contact and simulation parameters (Table II, SPEC §1–§2).

    Attributes:
        mass: body mass m, kg.
        inertia: (3,) principal moments (Ixx, Iyy, Izz) of the body, kg m².
        gravity: (3,) gravity vector, m/s² (points down: ``(0, 0, -9.81)``).
        body_width: W, m (hip spacing across the body).
        body_length: L, m (hip spacing along the body).
        lmax: leg reach of the truth model, m (Table II).
        lmax_mpc: reach used in the MPC constraint (23), m (SPEC §1 margin).
        mu: friction coefficient of the linearised pyramid (24).
        z0: nominal CoM height, m.
        fall_height: a body below this height has fallen, m (SPEC §2).
        fall_angle: |roll| or |pitch| above this has fallen, rad (SPEC §2).
        arm_lag: where in a division the MPC's lever arms are taken, as a
            fraction of Δt: 0 is eq. (9) as printed (the default), 0.5 the
            midpoint arm ``r − ṗ Δt/2`` of SPEC §3, which removes most of the
            nose-down artefact at speed.  Only the control model reads it.
    """

    mass: float = 33.0
    inertia: np.ndarray = dataclasses.field(default_factory=lambda: _vec(0.50, 2.90, 2.90))
    gravity: np.ndarray = dataclasses.field(default_factory=lambda: _vec(0.0, 0.0, -9.81))
    body_width: float = 0.20
    body_length: float = 0.70
    lmax: float = 0.60
    lmax_mpc: float = 0.56
    mu: float = 0.3
    z0: float = 0.45
    fall_height: float = 0.15
    fall_angle: float = 1.0
    arm_lag: float = 0.0


# Named values of ``Params.arm_lag``: eq. (9) as printed, and the midpoint arm of SPEC §3.
LEVER_ARMS = {"paper": 0.0, "midpoint": 0.5}


def hip_offsets(params: Params):
    """Hip positions in the body frame (SPEC §1).

    Returns:
        (4, 3) array, rows FR, FL, HR, HL: ``(±L/2, ±W/2, 0)``.
    """
    import jax.numpy as jnp

    half_l = jnp.asarray(params.body_length) / 2
    half_w = jnp.asarray(params.body_width) / 2
    sx = jnp.array([1.0, 1.0, -1.0, -1.0])
    sy = jnp.array([-1.0, 1.0, -1.0, 1.0])
    return jnp.stack([sx * half_l, sy * half_w, jnp.zeros(4)], axis=-1)


def _table_i_q() -> np.ndarray:
    # Q_p, Q_Θ, Q_ṗ, Q_ω of Table I.
    return _vec(0, 0, 5000, 500, 1000, 2500, 2500, 2500, 2500, 2.5, 2.5, 300)


def _table_i_r() -> np.ndarray:
    # (R_r, R_f) per foot, repeated for the four feet in input order (r_1, f_1, …).
    return _vec(*np.tile([350.0, 350.0, 350.0, 0.25, 0.25, 0.001], 4))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Weights:
    """Diagonal cost weights of eq. (15) and the terminal cost (SPEC §6).

    Attributes:
        Q: (12,) state weights for (p, Θ, ṗ, ω), Table I.
        R: (24,) input weights for (r_1, f_1, …, r_4, f_4), Table I.
        QT: (12,) terminal weights, or ``None`` (the default): ``Q_T = Q``, as
            SPEC §6 sets it, so that ``dataclasses.replace(w, Q=…)`` changes
            the terminal weight too and a gradient with respect to ``Q``
            includes the terminal cost.
    """

    Q: np.ndarray = dataclasses.field(default_factory=_table_i_q)
    R: np.ndarray = dataclasses.field(default_factory=_table_i_r)
    QT: np.ndarray | None = None

    @property
    def terminal(self):
        """The terminal weights in use: ``QT``, or ``Q`` when ``QT`` is None."""
        return self.Q if self.QT is None else self.QT


def validate_params(params: Params) -> Params:
    """Check a concrete :class:`Params` and raise ``ValueError`` naming the bad field.

    Only concrete (non-traced) parameters are checked; traced ones pass through.
    """
    check_type("params", params, Params, "jaxmpc.Params")
    if is_traced(params):
        return params
    check_params("params", params, ())
    return params


def check_params(name: str, params: Params, batch: tuple[int, ...]) -> None:
    """The bounds of every field of ``params`` with leading axes ``batch``, member by member (``name``
    prefixes the field in the message).  A traced field has only its shape checked."""
    for field in ("mass", "body_width", "body_length", "lmax", "lmax_mpc", "mu", "z0", "fall_height",
                  "fall_angle"):
        check_array(f"{name}.{field}", getattr(params, field), batch, positive=True)
    check_array(f"{name}.inertia", params.inertia, batch + (3,), positive=True)
    g = check_array(f"{name}.gravity", params.gravity, batch + (3,))
    if not is_traced(g) and np.any(np.linalg.norm(g, axis=-1) == 0.0):
        raise ValueError(f"{name}.gravity must be non-zero")
    arm_lag = check_array(f"{name}.arm_lag", params.arm_lag, batch)
    if not is_traced(arm_lag) and not np.all((arm_lag >= 0.0) & (arm_lag <= 1.0)):
        raise ValueError(f"{name}.arm_lag must be in [0, 1], got {params.arm_lag!r}")


def validate_weights(weights: Weights) -> Weights:
    """Check shapes and signs of concrete :class:`Weights`; raise ``ValueError``."""
    check_type("weights", weights, Weights, "jaxmpc.Weights")
    if is_traced(weights):
        return weights
    for name, shape in (("Q", (12,)), ("R", (24,)), ("QT", (12,))):
        value = getattr(weights, name)
        if value is None and name == "QT":
            continue
        check_array(f"weights.{name}", value, shape, nonneg=True)
    return weights
