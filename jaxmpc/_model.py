"""Control-design model: approximate discrete rigid-body dynamics, eqs. (4)–(10).

State ``x̂ = (p, Θ, ṗ, ω) ∈ R¹²``: CoM position (world, m), Z-Y-X Euler angles
``Θ = (roll θ, pitch φ, yaw ψ)`` (rad), CoM velocity (world, m/s) and body
angular velocity ω (rad/s).  Input ``û = (r_1, f_1, …, r_4, f_4) ∈ R²⁴``: foot
positions relative to the CoM (world axes, m) and world-frame foot forces (N),
legs FR, FL, HR, HL.

The model keeps the bilinear wrench (5) and drops what is small when roll and
pitch are small (SPEC §3): the body frame is replaced by the yaw frame in the
torque (4)–(5), the gyroscopic term is dropped (6) and ``Θ̇ = ω`` (7)–(8).
Only stage-wise functions live here; trajectories are built by ``vmap``.
"""

from __future__ import annotations

import jax.numpy as jnp

from jaxmpc._rotations import rot_z

__all__ = [
    "continuous_dynamics",
    "discrete_dynamics",
    "split_input",
    "wrench",
]


def split_input(u):
    """Split an input vector into foot positions and forces.

    Args:
        u: (24,) input (r_1, f_1, …, r_4, f_4).

    Returns:
        ``(r, f)``, each (4, 3): foot positions relative to the CoM (m) and
        world forces (N).
    """
    uf = jnp.reshape(u, (4, 2, 3))
    return uf[:, 0, :], uf[:, 1, :]


def wrench(x, u):
    """Net force and approximate body torque, eq. (5).

    Args:
        x: (12,) state; only the yaw ``x[5]`` is used.
        u: (24,) input.

    Returns:
        ``(f, tau)``: (3,) net world force (N) and (3,) body torque
        ``R_z(ψ)ᵀ Σ r_j × f_j`` (N m).
    """
    r, f = split_input(u)
    tau_world = jnp.sum(jnp.cross(r, f), axis=0)
    return jnp.sum(f, axis=0), rot_z(x[5]).T @ tau_world


def continuous_dynamics(x, u, mass, inertia, gravity):
    """Time derivative of the control-design state, eqs. (5)–(8).

    Args:
        x: (12,) state.
        u: (24,) input.
        mass: () kg.
        inertia: (3,) principal moments, kg m².
        gravity: (3,) gravity vector, m/s².

    Returns:
        (12,) ``ẋ̂ = (ṗ, ω, f/m + g, Ī⁻¹ τ)``.
    """
    f, tau = wrench(x, u)
    return jnp.concatenate([x[6:9], x[9:12], f / mass + gravity, tau / inertia])


def discrete_dynamics(x, u, dt, mass, inertia, gravity, arm_lag=0.0):
    """One step of the discrete model, eqs. (9)–(10).

    ``x̂_{i+1} = A_i x̂_i + B_i ĥ(x̂_i, û_i) + d_i`` with
    ``A_i = [[I₆, Δt I₆], [0, I₆]]``, ``B_i = [[Δt²/2 𝕀⁻¹], [Δt 𝕀⁻¹]]``,
    ``𝕀 = diag(m I₃, Ī)``, ``d_i = [Δt²/2 a_g; Δt a_g]``, ``a_g = (g, 0)``.
    A stage with ``Δt = 0`` (horizon padding) is the identity.

    ``arm_lag`` selects where in the division the lever arms of (5) are
    taken.  The paper's form (``0``) holds ``r_ij`` over the division while
    the true foot is world-fixed, so the arm shrinks by about ``ṗ Δt/2``
    (SPEC §3: a trot settles nose-down in proportion to ``v Δt``).  With
    ``0.5`` the torque uses the midpoint arm ``r_ij − ṗ_i Δt_i/2``, which
    removes most of that artefact; the net force is unchanged.

    Args:
        x: (12,) state.
        u: (24,) input.
        dt: () step Δt_i, s.
        mass: () kg.
        inertia: (3,) principal moments, kg m².
        gravity: (3,) m/s².
        arm_lag: () fraction of Δt at which the arm is taken (0: eq. (9) as
            printed; 0.5: midpoint arm).

    Returns:
        (12,) next state.
    """
    r, forces = split_input(u)
    r = r - (arm_lag * dt) * x[None, 6:9]  # lever arm at t_i + arm_lag·Δt_i (foot world-fixed)
    f, tau = wrench(x, jnp.stack([r, forces], axis=1).reshape(24))
    acc = jnp.concatenate([f / mass + gravity, tau / inertia])  # 𝕀⁻¹ ĥ + a_g
    pos, vel = x[:6], x[6:]
    return jnp.concatenate([pos + dt * vel + 0.5 * dt**2 * acc, vel + dt * acc])
