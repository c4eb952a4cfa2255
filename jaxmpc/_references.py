"""Reference policies and desired states (paper Sec. III-D, eqs. (18)–(21); SPEC §5).

All functions are pure JAX over one horizon of T stages (T+1 nodes) and are
lifted over batches with ``vmap``.  Commands are ``(v_x, v_y, ψ̇)``: forward and
lateral speed in the desired-yaw frame (m/s) and yaw rate (rad/s), one row per
stage, piecewise constant (ramps and turns are sampled per stage).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxmpc._gaits import GaitTable, Horizon
from jaxmpc._rotations import rot_z, rotate_xy

__all__ = [
    "DesiredTrajectory",
    "desired_trajectory",
    "reference_footholds",
    "reference_forces",
    "reference_inputs",
]


class DesiredTrajectory(NamedTuple):
    """The desired body motion at the T+1 nodes (SPEC §5).

    Attributes:
        xd: (T+1, 12) desired states x_d,i.
        position: (T+1, 3) desired CoM p̄_c(t_i) at height z0, m.
        velocity: (T+1, 3) desired world velocity, m/s.
        yaw: (T+1,) desired yaw ψ_d,i, rad.
        yaw_rate: (T+1,) commanded yaw rate, rad/s.
    """

    xd: jnp.ndarray
    position: jnp.ndarray
    velocity: jnp.ndarray
    yaw: jnp.ndarray
    yaw_rate: jnp.ndarray


def desired_trajectory(p0_xy, yaw0, commands, dt, z0) -> DesiredTrajectory:
    """Integrate the commanded motion exactly over the horizon (SPEC §5).

    Position starts at the measured CoM (x, y) and follows the commanded
    velocity rotated by the desired yaw; with a yaw rate it moves along a
    circular arc, integrated in closed form:
    ``Δp = Δt sinc(ψ̇Δt/2) R_z(ψ + ψ̇Δt/2) v_B``.

    Args:
        p0_xy: (2,) measured CoM position in the plane, m.
        yaw0: () desired yaw now (continued from the previous solve), rad.
        commands: (T, 3) per-stage ``(v_x, v_y, ψ̇)``.
        dt: (T,) stage durations, s.
        z0: () nominal height, m.

    Returns:
        A :class:`DesiredTrajectory`.
    """
    vb, rate = commands[:, :2], commands[:, 2]

    def step(carry, inp):
        pos, yaw = carry
        v_b, w, h = inp
        half = 0.5 * w * h
        disp = h * jnp.sinc(half / jnp.pi) * rotate_xy(yaw + half, v_b)
        return (pos + disp, yaw + w * h), (pos, yaw)

    (pos_t, yaw_t), (pos, yaw) = jax.lax.scan(step, (jnp.asarray(p0_xy), jnp.asarray(yaw0)), (vb, rate, dt))
    pos = jnp.concatenate([pos, pos_t[None]], axis=0)
    yaw = jnp.concatenate([yaw, yaw_t[None]])
    vb_n = jnp.concatenate([vb, vb[-1:]], axis=0)
    rate_n = jnp.concatenate([rate, rate[-1:]])
    vel_xy = rotate_xy(yaw, vb_n)
    n_nodes = pos.shape[0]
    zeros = jnp.zeros(n_nodes)
    position = jnp.stack([pos[:, 0], pos[:, 1], jnp.full(n_nodes, z0)], axis=-1)
    velocity = jnp.stack([vel_xy[:, 0], vel_xy[:, 1], zeros], axis=-1)
    xd = jnp.concatenate(
        [position, jnp.stack([zeros, zeros, yaw], -1), velocity, jnp.stack([zeros, zeros, rate_n], -1)],
        axis=-1,
    )
    return DesiredTrajectory(xd=xd, position=position, velocity=velocity, yaw=yaw, yaw_rate=rate_n)


def reference_footholds(hz: Horizon, table: GaitTable, desired: DesiredTrajectory, v_measured,
                        footholds, hips, z0, gravity):
    """Reference footholds, eq. (18), per stage and foot (world frame).

    ``p_ref,j = PᵀP (p_c,0 + p_h,j + (T_S,j/2) ṗ_d + sqrt(z0/‖g‖)(ṗ_c − ṗ_d))``
    where ``p_c,0``, the hip's yaw and ``ṗ_d`` are the desired ones at the
    foot's touchdown node and ``ṗ_c`` is the measured velocity.  A foot
    already on the ground keeps its current foothold.

    Args:
        hz: the :class:`Horizon`.
        table: the gait's :class:`GaitTable` (stance durations).
        desired: the :class:`DesiredTrajectory`.
        v_measured: (3,) measured CoM world velocity, m/s.
        footholds: (4, 3) current world foot positions, m.
        hips: (4, 3) hip offsets in the body frame, m.
        z0: () nominal height, m.
        gravity: (3,) gravity vector, m/s².

    Returns:
        (T, 4, 3) reference footholds; NaN for swing stages.
    """
    node = jnp.clip(hz.touchdown_node, 0, None)  # (T, 4)
    p_c0 = desired.position[node][..., :2]  # (T, 4, 2)
    v_d = desired.velocity[node][..., :2]
    hip_w = rotate_xy(desired.yaw[node], jnp.broadcast_to(hips[:, :2], node.shape + (2,)))
    gain = jnp.sqrt(z0 / jnp.linalg.norm(gravity))
    ts = jnp.asarray(table.stance)[None, :, None]
    p_xy = p_c0 + hip_w + 0.5 * ts * v_d + gain * (v_measured[None, None, :2] - v_d)
    p = jnp.concatenate([p_xy, jnp.zeros(p_xy.shape[:-1] + (1,), p_xy.dtype)], axis=-1)
    p = jnp.where(hz.fixed[None, :, None], footholds[None], p)
    return jnp.where(hz.contact[..., None], p, jnp.nan)


def reference_forces(hz: Horizon, table: GaitTable, desired: DesiredTrajectory, mass, gravity):
    """Reference forces, eq. (21) with SPEC §5's centripetal direction.

    On each stance foot ``f_ref = (m T_P / Σ_j T_S,j) (ψ̇_d R_z(90°) ṗ_d, ‖g‖)``:
    the horizontal part is ``v ψ̇_d n`` with ``n`` the unit vector 90° left
    of the desired velocity (toward the turn centre; the paper's
    ``(cos ψ_d, sin ψ_d)`` points along the heading — SPEC §5 deviation).
    Swing feet get zero.

    Returns:
        (T, 4, 3) reference forces, N.
    """
    scale = mass * jnp.asarray(table.period) / jnp.sum(jnp.asarray(table.stance))
    v = desired.velocity[:-1]
    rate = desired.yaw_rate[:-1]
    lateral = rate[:, None] * jnp.stack([-v[:, 1], v[:, 0]], axis=-1)  # ψ̇ R_z(90°) ṗ_d
    g = jnp.linalg.norm(gravity)
    f = scale * jnp.concatenate([lateral, jnp.broadcast_to(g, lateral.shape[:1] + (1,))], axis=-1)
    return jnp.where(hz.contact[..., None], f[:, None, :], 0.0)


def reference_inputs(hz: Horizon, table: GaitTable, desired: DesiredTrajectory, v_measured,
                     footholds, hips, mass, z0, gravity):
    """Reference controls ``u_ref`` of eqs. (18)–(21) (SPEC §5).

    Stance feet: ``r_ref = p_ref − p̄_c(t_i)``, eqs. (19)–(20), with the
    desired CoM at height z0.  Swing feet: the hip, rotated by the desired
    yaw, projected to the ground (``r_z = −z0``), and zero force.

    Returns:
        ``(uref, pref)``: (T, 24) reference inputs and (T, 4, 3) reference
        footholds (NaN for swing).
    """
    pref = reference_footholds(hz, table, desired, v_measured, footholds, hips, z0, gravity)
    r_stance = pref - desired.position[:-1, None, :]
    hip_w = jax.vmap(lambda a: (rot_z(a) @ hips.T).T)(desired.yaw[:-1])  # (T, 4, 3)
    r_swing = hip_w.at[..., 2].set(-z0)
    r = jnp.where(hz.contact[..., None], r_stance, r_swing)
    f = reference_forces(hz, table, desired, mass, gravity)
    uref = jnp.concatenate([r, f], axis=-1).reshape(r.shape[0], 24)
    return uref, pref
