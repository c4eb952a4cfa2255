"""Truth model: the single rigid body in SE(3) of SPEC §2, paper eqs. (1)–(3).

Notation (SPEC §1, §2), SI units throughout:

- ``p`` (3,) CoM position in the world frame, m; ``v = ṗ`` (3,) its velocity, m/s.
- ``q`` (4,) unit quaternion ``(w, x, y, z)`` of the body → world rotation
  ``R = R(q)``; ``w`` (3,) body-frame angular velocity ``ω_B``, rad/s.
- Feet ``j = 0..3`` (FR, FL, HR, HL) touch the ground at world-fixed footholds
  ``p_j`` (4, 3), m, and push with world-frame forces ``f_j`` (4, 3), N.
  ``active`` (4,) marks the feet that transmit force; forces of the others are
  ignored (never multiplied, so a NaN on an inactive foot does not leak).
- Hips sit at ``p_c + R p_h,j`` with ``p_h`` from :func:`jaxmpc._params.hip_offsets`.

Dynamics (3), with gravity the vector ``g = params.gravity`` (pointing down)::

    ṗ = v
    q̇ = ½ q ⊗ (0, ω_B)                      (equivalent to Ṙ = R [ω_B]×)
    v̇ = Σ_j f_j / m + g
    ω̇_B = Ī⁻¹ (τ_B − ω_B × Ī ω_B),   τ_B = Rᵀ Σ_j (p_j − p_c) × f_j

with ``Ī = diag(params.inertia)``.  The integrator is classic RK4 on
``(p, q, v, ω)`` with the quaternion renormalised after each step, so ``R``
stays on SO(3) to round-off; inside the RK4 stages ``R(q)`` is formed from the
normalised quaternion.  Inputs are held constant over a step (zero-order hold).

A division (one stage of the MPC plan, SPEC §2) is integrated with a fixed
number of RK4 sub-steps in a ``lax.scan``.  The reach cut-off is evaluated at
each sub-step start and held over the sub-step, which keeps every RK4 vector
field smooth.  A fallen rollout (SPEC §2) is frozen and a step producing a
non-finite state is rejected, so a batch never becomes NaN.

All functions are pure and jit/vmap-compatible; they validate nothing (the
public entry points do).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from jaxmpc._params import Params, hip_offsets
from jaxmpc._validation import check_array
from jaxmpc._rotations import (
    euler_rates,
    euler_to_quat,
    quat_mul,
    quat_normalize,
    quat_to_rot,
    rot_to_euler,
    unwrap_angle,
)

__all__ = [
    "TruthState",
    "truth_state",
    "vector_field",
    "rk4_step",
    "transmitting",
    "is_fallen",
    "DivisionResult",
    "simulate_division",
    "apply_push",
    "measure",
    "energy",
    "angular_momentum_world",
]

Array = jax.Array


class TruthState(NamedTuple):
    """State of the truth rigid body (paper eq. (1)); also used for its derivative.

    Attributes:
        p: (3,) CoM position in the world frame, m.
        q: (4,) unit quaternion ``(w, x, y, z)``, body → world.
        v: (3,) CoM velocity in the world frame, m/s.
        w: (3,) angular velocity in the body frame ``ω_B``, rad/s.
    """

    p: Array
    q: Array
    v: Array
    w: Array

    @property
    def rotation(self) -> Array:
        """(3, 3) rotation matrix ``R`` (body → world) of ``q``."""
        return quat_to_rot(self.q)


def _as_float(x) -> Array:
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.result_type(float))
    return x


def truth_state(p, euler, v, w) -> TruthState:
    """Build a :class:`TruthState` from Z-Y-X Euler angles.

    Args:
        p: (3,) CoM world position, m.
        euler: (3,) ``(roll, pitch, yaw)``, rad, ``R = Rz(yaw) Ry(pitch) Rx(roll)``.
        v: (3,) CoM world velocity, m/s.
        w: (3,) body-frame angular velocity, rad/s.

    Returns:
        The state, with ``q = euler_to_quat(euler)``.

    Raises:
        ValueError: for a concrete argument that is not a finite real (3,) vector
            (a traced one, inside jit or vmap, has its shape checked only).
    """
    p, euler, v, w = (check_array(name, x, (3,)) for name, x in (("p", p), ("euler", euler), ("v", v), ("w", w)))
    return TruthState(
        p=_as_float(p), q=euler_to_quat(_as_float(euler)), v=_as_float(v), w=_as_float(w)
    )


def _mask(x) -> Array:
    """A (4,) 0/1 or boolean mask as booleans (non-zero means on)."""
    return jnp.asarray(x) != 0


def vector_field(state: TruthState, footholds, forces, active, params: Params) -> TruthState:
    """Time derivative of the truth state, paper eq. (3).

    Args:
        state: current state (``q`` need not be exactly unit: ``R`` is formed
            from the normalised quaternion, and ``q̇`` is linear in ``q``).
        footholds: (4, 3) world foot positions ``p_j``, m.
        forces: (4, 3) world-frame foot forces ``f_j``, N.
        active: (4,) mask (0/1 or bool) of feet that transmit their force.
        params: body parameters (``mass``, ``inertia``, ``gravity``).

    Returns:
        A :class:`TruthState` of derivatives ``(ṗ, q̇, v̇, ω̇_B)``.
    """
    on = _mask(active)[:, None]  # (4, 1)
    f = jnp.where(on, forces, 0.0)  # (4, 3)
    lever = jnp.asarray(footholds) - state.p[None, :]  # (4, 3), p_j − p_c
    tau_world = jnp.sum(jnp.where(on, jnp.cross(lever, f), 0.0), axis=0)
    tau_body = state.rotation.T @ tau_world
    inertia = jnp.asarray(params.inertia)
    w = state.w
    w_dot = (tau_body - jnp.cross(w, inertia * w)) / inertia
    v_dot = jnp.sum(f, axis=0) / params.mass + jnp.asarray(params.gravity)
    q_dot = 0.5 * quat_mul(state.q, jnp.concatenate([jnp.zeros_like(w[:1]), w]))
    return TruthState(p=state.v, q=q_dot, v=v_dot, w=w_dot)


def _axpy(state: TruthState, rate: TruthState, h) -> TruthState:
    return jax.tree_util.tree_map(lambda x, k: x + h * k, state, rate)


def rk4_step(state: TruthState, footholds, forces, active, h, params: Params) -> TruthState:
    """One classic RK4 step of eq. (3) with inputs held constant.

    The quaternion is renormalised after the step.  ``h = 0`` returns the
    input state exactly (the renormalisation is bypassed in value but not in
    gradient, so ``∂/∂h`` at ``h = 0`` is still the vector field).

    Args:
        state: state at the step start (unit ``q``).
        footholds: (4, 3) world foot positions, m.
        forces: (4, 3) world-frame forces, N.
        active: (4,) mask of feet transmitting force.
        h: () step, s (may be 0).
        params: body parameters.

    Returns:
        The state after ``h`` seconds.
    """

    def f(s):
        return vector_field(s, footholds, forces, active, params)

    k1 = f(state)
    k2 = f(_axpy(state, k1, h / 2))
    k3 = f(_axpy(state, k2, h / 2))
    k4 = f(_axpy(state, k3, h))
    rate = jax.tree_util.tree_map(lambda a, b, c, d: (a + 2 * b + 2 * c + d) / 6, k1, k2, k3, k4)
    new = _axpy(state, rate, h)
    q = quat_normalize(new.q)
    q = jnp.where(h == 0, state.q + (q - lax.stop_gradient(q)), q)
    return new._replace(q=q)


def transmitting(state: TruthState, footholds, contact, params: Params) -> Array:
    """Which feet transmit force: in contact and within reach (SPEC §2).

    Args:
        state: current state.
        footholds: (4, 3) world foot positions ``p_j``, m.
        contact: (4,) planned contact mask (0/1 or bool).
        params: parameters (``lmax``, hip geometry).

    Returns:
        (4,) bool, ``contact[j] and ‖p_c + R p_h,j − p_j‖ ≤ lmax``.  A
        non-finite foothold never transmits.
    """
    hips = state.p[None, :] + hip_offsets(params) @ state.rotation.T  # (4, 3)
    d = hips - jnp.asarray(footholds)
    dist2 = jnp.sum(d * d, axis=-1)
    lmax = jnp.asarray(params.lmax)
    return _mask(contact) & (dist2 <= lmax * lmax)


def _all_finite(state: TruthState) -> Array:
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in state]))


def is_fallen(state: TruthState, params: Params) -> Array:
    """Fall test of SPEC §2.

    Args:
        state: current state.
        params: parameters (``fall_height`` m, ``fall_angle`` rad).

    Returns:
        () bool: CoM height below ``fall_height``, ``|roll|`` or ``|pitch|``
        (Z-Y-X Euler angles of ``R``) above ``fall_angle``, or any non-finite
        entry in the state.
    """
    euler = rot_to_euler(state.rotation)
    low = state.p[2] < params.fall_height
    tilted = (jnp.abs(euler[0]) > params.fall_angle) | (jnp.abs(euler[1]) > params.fall_angle)
    return low | tilted | ~_all_finite(state)


class DivisionResult(NamedTuple):
    """Outcome of :func:`simulate_division`.

    Attributes:
        state: state at the end of the division (or where it froze).
        fallen: () bool, fallen at or before the end (sticky).
        reach_events: () int32, number of stance feet cut off by reach at
            least once during the division.
        reach_cut: (4,) bool, per foot: cut off by reach at least once.
        n_steps: () int32, sub-steps actually integrated (not frozen,
            rejected, or of zero length).
    """

    state: TruthState
    fallen: Array
    reach_events: Array
    reach_cut: Array
    n_steps: Array


def simulate_division(
    state: TruthState,
    footholds,
    forces,
    contact,
    duration,
    params: Params,
    *,
    n_substeps: int,
    fallen=False,
) -> DivisionResult:
    """Integrate one division with constant footholds, forces and contact plan.

    ``n_substeps`` RK4 steps of ``h = duration / n_substeps`` run in a
    ``lax.scan``.  At each sub-step start the feet that transmit are
    re-evaluated (:func:`transmitting`) and held for that sub-step.  Once the
    rollout has fallen (on entry, through ``fallen``, or during the division)
    the state is frozen; a step whose result is not finite is rejected (the
    state is kept and ``fallen`` set).

    Args:
        state: state at the division start.
        footholds: (4, 3) world foot positions, m.
        forces: (4, 3) world-frame forces, N (zero-order hold).
        contact: (4,) planned contact mask (0/1 or bool).
        duration: () division length, s (may be 0: the state is unchanged).
        params: parameters.
        n_substeps: static number of RK4 sub-steps (≥ 1).
        fallen: () bool, already fallen on entry.

    Returns:
        A :class:`DivisionResult`.
    """
    duration = jnp.asarray(duration)
    h = duration / n_substeps
    contact_on = _mask(contact)
    fallen0 = jnp.asarray(fallen, dtype=bool) | is_fallen(state, params)

    def body(carry, _):
        s, down, cut, steps = carry
        active = transmitting(s, footholds, contact_on, params)
        cut = cut | (contact_on & ~active & ~down)
        new = rk4_step(s, footholds, forces, active, h, params)
        ok = _all_finite(new)
        accept = ~down & ok
        s = jax.tree_util.tree_map(lambda old, nxt: jnp.where(accept, nxt, old), s, new)
        down = down | ~ok | is_fallen(s, params)
        steps = steps + (accept & (h != 0)).astype(jnp.int32)
        return (s, down, cut, steps), None

    init = (state, fallen0, jnp.zeros(4, dtype=bool), jnp.zeros((), dtype=jnp.int32))
    (state, down, cut, steps), _ = lax.scan(body, init, None, length=n_substeps)
    return DivisionResult(
        state=state,
        fallen=down,
        reach_events=jnp.sum(cut, dtype=jnp.int32),
        reach_cut=cut,
        n_steps=steps,
    )


def apply_push(state: TruthState, impulse, params: Params, angular_impulse=None) -> TruthState:
    """Apply an instantaneous push at the CoM (SPEC §2).

    Args:
        state: state just before the push.
        impulse: (3,) linear impulse ``J`` in the world frame, N s.
        params: parameters (``mass``, ``inertia``).
        angular_impulse: optional (3,) angular impulse in the world frame,
            N m s.

    Returns:
        The state with ``v + J/m`` and, if given, ``ω_B + Ī⁻¹ Rᵀ J_ang``.
    """
    v = state.v + jnp.asarray(impulse) / params.mass
    w = state.w
    if angular_impulse is not None:
        w = w + (state.rotation.T @ jnp.asarray(angular_impulse)) / jnp.asarray(params.inertia)
    return state._replace(v=v, w=w)


ANGULAR_RATES = ("euler", "body")


def measure(state: TruthState, previous_yaw, angular_rate: str = "euler") -> Array:
    """Control-model state ``x̂`` measured from the truth state (SPEC §3).

    The control model's rotational kinematics are ``Θ̇ = ω`` (paper eqs. 7–8),
    so by default its ``ω`` is measured as the Euler-angle rates ``Θ̇``
    (:func:`~jaxmpc.rotations.euler_rates`), which makes the model's
    first-stage ``Θ̇`` exact.  ``"body"`` feeds the body rate ``ᴮω`` instead
    (SPEC §3's original wording): the two agree at zero roll and pitch, but at the
    pitch a pronk or a 2 m/s trot reaches with the paper's lever arm
    (0.2–0.6 rad) the body rate's yaw component enters the model as roll rate,
    and the closed loop's roll mode grows from round-off until it falls
    (``docs/reproduction.md``).

    Args:
        state: truth state.
        previous_yaw: () yaw of the previous measurement, rad (the returned yaw
            is unwrapped to lie within π of it).
        angular_rate: ``"euler"`` (``Θ̇``) or ``"body"`` (``ᴮω``).

    Returns:
        (12,) ``(p, Θ, v, ω)``: world position m, Z-Y-X ``(roll, pitch, yaw)``
        of ``R`` rad, world velocity m/s, angular rate rad/s as chosen.
    """
    if angular_rate not in ANGULAR_RATES:
        raise ValueError(f"angular_rate must be one of {ANGULAR_RATES}, got {angular_rate!r}")
    euler = rot_to_euler(state.rotation)
    yaw = unwrap_angle(euler[2], previous_yaw)
    rate = euler_rates(euler, state.w) if angular_rate == "euler" else state.w
    return jnp.concatenate([state.p, euler[:2], yaw[None], state.v, rate])


def energy(state: TruthState, params: Params, *, potential: bool = False) -> Array:
    """Mechanical energy of the body.

    Args:
        state: truth state.
        params: parameters (``mass``, ``inertia``, ``gravity``).
        potential: also add the gravitational potential ``−m g·p`` (zero at
            the world origin).

    Returns:
        () ``½ m ‖v‖² + ½ ωᵀ Ī ω`` (+ potential), J.
    """
    inertia = jnp.asarray(params.inertia)
    e = 0.5 * params.mass * jnp.sum(state.v * state.v) + 0.5 * jnp.sum(inertia * state.w * state.w)
    if potential:
        e = e - params.mass * jnp.sum(jnp.asarray(params.gravity) * state.p)
    return e


def angular_momentum_world(state: TruthState, params: Params) -> Array:
    """Angular momentum about the CoM in the world frame.

    Args:
        state: truth state.
        params: parameters (``inertia``).

    Returns:
        (3,) ``R Ī ω_B``, N m s (constant when no force acts).
    """
    return state.rotation @ (jnp.asarray(params.inertia) * state.w)
