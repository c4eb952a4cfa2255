"""Rotations: skew matrices, Euler angles, unit quaternions and the SO(3) exp/log.

Notation (SPEC §1):

- ``R`` is a (3, 3) rotation matrix taking body-frame vectors to the world
  frame, ``x_world = R @ x_body``.
- Euler angles ``Θ = (roll θ, pitch φ, yaw ψ)`` in rad, Z-Y-X convention:
  ``R = Rz(ψ) Ry(φ) Rx(θ)``.  The inverse is unique for ``|φ| < π/2``.
- Quaternions are ``(w, x, y, z)`` (scalar first, Hamilton product), with
  ``q`` and ``-q`` the same rotation.
- A rotation vector ``φ ∈ R³`` (rad) is ``θ n`` with angle ``θ = ‖φ‖`` and unit
  axis ``n``; ``so3_exp(φ) = exp([φ]×)``.
- ``[v]×`` is the skew matrix with ``[v]× b = v × b``.

Every function is pure ``jax.numpy`` on unbatched arrays (use ``jax.vmap``
for batches), jit-compatible and differentiable.  Functions with a removable
singularity at zero rotation (``so3_exp``, ``so3_log``, norms) use the
"double ``where``" trick: the singular expression is evaluated on a safe
dummy input inside its Taylor region, so both the value and the gradient
are finite (and correct) at exactly zero.
"""

from __future__ import annotations

import math

import jax.numpy as jnp

__all__ = [
    "skew",
    "safe_norm",
    "rotate_xy",
    "rot_x",
    "rot_y",
    "rot_z",
    "euler_to_rot",
    "rot_to_euler",
    "quat_mul",
    "quat_to_rot",
    "rot_to_quat",
    "euler_to_quat",
    "quat_normalize",
    "so3_exp",
    "so3_log",
    "unwrap_angle",
]

# Below this squared angle (rad²) so3_exp uses its Taylor series.  The series
# is kept to θ⁸, so its truncation error at the threshold (θ = 0.1) is
# θ¹⁰/11! ≈ 3e-18, below float64 round-off; above it the closed forms have
# no cancellation (see so3_exp), and their autodiff derivatives lose at most
# eps/θ² ≈ 2e-14 absolute.
_EXP_TAYLOR_SQ = 1e-2
# Below this squared half-angle sine so3_log uses its series for θ/sin(θ/2).
_LOG_TAYLOR_SQ = 1e-4


def _safe_sqrt_positive(x2, positive):
    """``sqrt(x2)`` where ``positive``, else 0, with finite gradients everywhere."""
    safe = jnp.where(positive, x2, jnp.ones_like(x2))
    return jnp.where(positive, jnp.sqrt(safe), jnp.zeros_like(x2))


def safe_norm(x):
    """Euclidean norm over the last axis, with gradient 0 (not NaN) at ``x = 0``."""
    x2 = jnp.sum(x * x, axis=-1)
    return _safe_sqrt_positive(x2, x2 > 0)


def rotate_xy(a, v):
    """``v`` (..., 2) rotated by the angle ``a`` about z: ``R_z(a)`` on horizontal vectors, elementwise."""
    c, s = jnp.cos(a), jnp.sin(a)
    return jnp.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], axis=-1)


def skew(v):
    """Skew-symmetric matrix of a vector.

    Args:
        v: (3,) vector.

    Returns:
        (3, 3) matrix ``[v]×`` with ``[v]× b = v × b``.
    """
    v = jnp.asarray(v)
    zero = jnp.zeros_like(v[0])
    return jnp.stack(
        [
            jnp.stack([zero, -v[2], v[1]]),
            jnp.stack([v[2], zero, -v[0]]),
            jnp.stack([-v[1], v[0], zero]),
        ]
    )


def _axis_rotation(a, axis: int):
    """Rotation by ``a`` (rad) about coordinate axis ``axis`` (0, 1, 2 = x, y, z), right-handed."""
    c, s = jnp.cos(a), jnp.sin(a)
    one, zero = jnp.ones_like(c), jnp.zeros_like(c)
    j, k = (axis + 1) % 3, (axis + 2) % 3  # the plane rotated: e_j → c e_j + s e_k
    rows = [[zero, zero, zero] for _ in range(3)]
    rows[axis][axis] = one
    rows[j][j], rows[j][k], rows[k][j], rows[k][k] = c, -s, s, c
    return jnp.stack([jnp.stack(r) for r in rows])


def rot_x(a):
    """Rotation about the x axis: (3, 3) ``Rx(a)`` for an angle ``a`` () in rad."""
    return _axis_rotation(a, 0)


def rot_y(a):
    """Rotation about the y axis: (3, 3) ``Ry(a)`` for an angle ``a`` () in rad."""
    return _axis_rotation(a, 1)


def rot_z(a):
    """Rotation about the z axis: (3, 3) ``Rz(a)`` for an angle ``a`` () in rad."""
    return _axis_rotation(a, 2)


def euler_to_rot(euler):
    """Rotation matrix of Z-Y-X Euler angles.

    Args:
        euler: (3,) ``(roll θ, pitch φ, yaw ψ)``, rad.

    Returns:
        (3, 3) ``R = Rz(ψ) Ry(φ) Rx(θ)`` (body → world).
    """
    euler = jnp.asarray(euler)
    return rot_z(euler[2]) @ rot_y(euler[1]) @ rot_x(euler[0])


def rot_to_euler(R):
    """Z-Y-X Euler angles of a rotation matrix (inverse of :func:`euler_to_rot`).

    Pitch is computed as ``atan2(-R20, ‖(R00, R10)‖)``, accurate up to
    ``|φ| → π/2`` (where roll and yaw are no longer separately defined).

    Args:
        R: (3, 3) rotation matrix (body → world).

    Returns:
        (3,) ``(roll θ, pitch φ, yaw ψ)``, rad, with roll and yaw in ``(-π, π]``
        and pitch in ``[-π/2, π/2]``.
    """
    R = jnp.asarray(R)
    roll = jnp.arctan2(R[2, 1], R[2, 2])
    pitch = jnp.arctan2(-R[2, 0], safe_norm(jnp.stack([R[0, 0], R[1, 0]])))
    yaw = jnp.arctan2(R[1, 0], R[0, 0])
    return jnp.stack([roll, pitch, yaw])


def euler_rates(euler, w_body):
    """Z-Y-X Euler-angle rates from the body angular velocity (paper eq. 7).

    The inverse of ``ᴮω = B(Θ) Θ̇``: for ``R = Rz(ψ) Ry(φ) Rx(θ)``,
    ``θ̇ = ω_x + tan φ (sin θ ω_y + cos θ ω_z)``,
    ``φ̇ = cos θ ω_y − sin θ ω_z``, ``ψ̇ = (sin θ ω_y + cos θ ω_z) / cos φ``.
    Near ``|φ| = π/2`` (where roll and yaw are no longer separately defined)
    ``cos φ`` is kept at least 1e-6 in magnitude so the result stays finite.

    Args:
        euler: (3,) ``(roll θ, pitch φ, yaw ψ)``, rad.
        w_body: (3,) body angular velocity ``ᴮω``, rad/s.

    Returns:
        (3,) ``Θ̇ = (θ̇, φ̇, ψ̇)``, rad/s.
    """
    euler, w = jnp.asarray(euler), jnp.asarray(w_body)
    sr, cr = jnp.sin(euler[0]), jnp.cos(euler[0])
    cp = jnp.cos(euler[1])
    cp = jnp.where(jnp.abs(cp) < 1e-6, jnp.where(cp < 0, -1e-6, 1e-6), cp)
    yz = sr * w[1] + cr * w[2]  # body rate about the pitch-rotated z axis
    return jnp.stack([w[0] + jnp.sin(euler[1]) / cp * yz, cr * w[1] - sr * w[2], yz / cp])


def quat_mul(a, b):
    """Hamilton product of two quaternions.

    Args:
        a: (4,) quaternion ``(w, x, y, z)``.
        b: (4,) quaternion ``(w, x, y, z)``.

    Returns:
        (4,) ``a ⊗ b`` (the rotation ``b`` followed by ``a`` for unit inputs).
    """
    a, b = jnp.asarray(a), jnp.asarray(b)
    aw, ax, ay, az = a[0], a[1], a[2], a[3]
    bw, bx, by, bz = b[0], b[1], b[2], b[3]
    return jnp.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def quat_to_rot(q):
    """Rotation matrix of a quaternion.

    The quaternion need not be unit: the formula divides by ``‖q‖²``, so the
    result is orthonormal for any non-zero ``q`` (and the identity for
    ``q = 0``, with finite gradients).  This keeps the RK4 stages, whose
    quaternions drift slightly off the unit sphere, on SO(3).

    Args:
        q: (4,) quaternion ``(w, x, y, z)``.

    Returns:
        (3, 3) rotation matrix (body → world).
    """
    q = jnp.asarray(q)
    w, x, y, z = q[0], q[1], q[2], q[3]
    n2 = jnp.sum(q * q)
    positive = n2 > 0
    s = jnp.where(positive, 2.0 / jnp.where(positive, n2, jnp.ones_like(n2)), jnp.zeros_like(n2))
    return jnp.stack(
        [
            jnp.stack([1 - s * (y * y + z * z), s * (x * y - w * z), s * (x * z + w * y)]),
            jnp.stack([s * (x * y + w * z), 1 - s * (x * x + z * z), s * (y * z - w * x)]),
            jnp.stack([s * (x * z - w * y), s * (y * z + w * x), 1 - s * (x * x + y * y)]),
        ]
    )


def rot_to_quat(R):
    """Unit quaternion of a rotation matrix (Shepperd's method, branch-free).

    All four Shepperd candidates are formed and the one built on the largest
    of ``4w², 4x², 4y², 4z²`` is selected, so no division by a small number
    ever enters the result (accurate for every angle, including near π).
    The four squares sum to 4, so the selected one is at least 1; the others
    are clipped from below before their square root, keeping every branch
    (and its gradient) finite.

    Args:
        R: (3, 3) rotation matrix (body → world).

    Returns:
        (4,) unit quaternion ``(w, x, y, z)``; its largest-magnitude component
        is non-negative (``q`` and ``-q`` are the same rotation).
    """
    R = jnp.asarray(R)
    r00, r11, r22 = R[0, 0], R[1, 1], R[2, 2]
    t = jnp.stack(
        [
            1 + r00 + r11 + r22,  # 4 w²
            1 + r00 - r11 - r22,  # 4 x²
            1 - r00 + r11 - r22,  # 4 y²
            1 - r00 - r11 + r22,  # 4 z²
        ]
    )
    s = 2.0 * jnp.sqrt(jnp.maximum(t, 0.1))  # (4,) = 4 |component|, for the selected one
    a21, a02, a10 = R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]
    b01, b02, b12 = R[0, 1] + R[1, 0], R[0, 2] + R[2, 0], R[1, 2] + R[2, 1]
    candidates = jnp.stack(
        [
            jnp.stack([s[0] / 4, a21 / s[0], a02 / s[0], a10 / s[0]]),
            jnp.stack([a21 / s[1], s[1] / 4, b01 / s[1], b02 / s[1]]),
            jnp.stack([a02 / s[2], b01 / s[2], s[2] / 4, b12 / s[2]]),
            jnp.stack([a10 / s[3], b02 / s[3], b12 / s[3], s[3] / 4]),
        ]
    )
    return quat_normalize(candidates[jnp.argmax(t)])


def euler_to_quat(euler):
    """Unit quaternion of Z-Y-X Euler angles.

    Args:
        euler: (3,) ``(roll θ, pitch φ, yaw ψ)``, rad.

    Returns:
        (4,) ``q = q_z(ψ) ⊗ q_y(φ) ⊗ q_x(θ)``, ``(w, x, y, z)``; same rotation
        as :func:`euler_to_rot`.
    """
    euler = jnp.asarray(euler)
    cr, sr = jnp.cos(euler[0] / 2), jnp.sin(euler[0] / 2)
    cp, sp = jnp.cos(euler[1] / 2), jnp.sin(euler[1] / 2)
    cy, sy = jnp.cos(euler[2] / 2), jnp.sin(euler[2] / 2)
    return jnp.stack(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ]
    )


def quat_normalize(q):
    """Scale a quaternion to unit norm.

    The norm is differentiated safely: gradients are finite everywhere, and
    the zero quaternion maps to the identity ``(1, 0, 0, 0)``.

    Args:
        q: (4,) quaternion ``(w, x, y, z)``.

    Returns:
        (4,) unit quaternion ``q / ‖q‖``.
    """
    q = jnp.asarray(q)
    n2 = jnp.sum(q * q)
    positive = n2 > 0
    n = _safe_sqrt_positive(n2, positive)
    identity = jnp.zeros_like(q).at[0].set(1)
    return jnp.where(positive, q / jnp.where(positive, n, jnp.ones_like(n)), identity)


def so3_exp(phi):
    """Exponential map of SO(3) (Rodrigues' formula).

    ``R = I + A [φ]× + B [φ]×²`` with ``A = sin θ / θ`` and
    ``B = (1 − cos θ)/θ² = ½ (sin(θ/2) / (θ/2))²`` (the second form has no
    cancellation).  For ``θ² < 1e-2`` both use their Taylor series to θ⁸,
    evaluated with the double-``where`` trick, so value and gradient are
    finite and exact at ``φ = 0``.

    Args:
        phi: (3,) rotation vector, rad.

    Returns:
        (3, 3) rotation matrix ``exp([φ]×)``.
    """
    phi = jnp.asarray(phi)
    t2 = jnp.sum(phi * phi)
    small = t2 < _EXP_TAYLOR_SQ
    theta = jnp.sqrt(jnp.where(small, jnp.ones_like(t2), t2))
    half = theta / 2
    a_big = jnp.sin(theta) / theta
    b_big = 0.5 * (jnp.sin(half) / half) ** 2
    a_small = 1 - t2 / 6 * (1 - t2 / 20 * (1 - t2 / 42 * (1 - t2 / 72)))
    b_small = 0.5 - t2 / 24 * (1 - t2 / 30 * (1 - t2 / 56 * (1 - t2 / 90)))
    a = jnp.where(small, a_small, a_big)
    b = jnp.where(small, b_small, b_big)
    k = skew(phi)
    return jnp.eye(3, dtype=k.dtype) + a * k + b * (k @ k)


def so3_log(R):
    """Logarithm map of SO(3), the inverse of :func:`so3_exp` for ``θ < π``.

    Computed through the quaternion: with ``q = rot_to_quat(R)`` flipped to
    ``w ≥ 0``, ``s = ‖q_v‖ = sin(θ/2)`` and ``θ = 2 atan2(s, w)``, the log is
    ``φ = (θ / s) q_v``.  Shepperd's method keeps ``q`` accurate near π, and
    ``atan2`` keeps θ accurate everywhere (no ``arccos``).  For ``s² < 1e-4``
    the factor ``2 atan2(s, w)/s`` uses its series in ``s²/w²`` with the
    double-``where`` trick, so value and gradient are finite at ``R = I``.

    Args:
        R: (3, 3) rotation matrix.

    Returns:
        (3,) rotation vector with ``‖φ‖ ∈ [0, π]``, rad (at exactly π either
        of ``±π n`` may be returned).
    """
    q = rot_to_quat(R)
    q = jnp.where(q[0] < 0, -q, q)
    w, qv = q[0], q[1:]
    s2 = jnp.sum(qv * qv)
    small = s2 < _LOG_TAYLOR_SQ
    s = jnp.sqrt(jnp.where(small, jnp.ones_like(s2), s2))
    factor_big = 2 * jnp.arctan2(s, w) / s
    # In the small branch w = sqrt(1 - s²) ≥ 0.99995; 2 atan(u)/s with u = s/w
    # is (2/w)(1 − u²/3 + u⁴/5 − u⁶/7 + u⁸/9), truncation u¹⁰/11 < 1e-21.
    u2 = s2 / (w * w)
    factor_small = (2 / w) * (1 - u2 * (1 / 3 - u2 * (1 / 5 - u2 * (1 / 7 - u2 / 9))))
    return jnp.where(small, factor_small, factor_big) * qv


def unwrap_angle(angle, reference):
    """Shift an angle by a multiple of 2π to lie closest to a reference.

    Used to unwrap yaw against the previous yaw (SPEC §3).

    Args:
        angle: () angle, rad.
        reference: () reference angle, rad.

    Returns:
        () ``angle + 2πk`` with ``|result − reference| ≤ π``; the derivative
        with respect to ``angle`` is 1.
    """
    two_pi = 2 * math.pi
    return angle + two_pi * jnp.round((reference - angle) / two_pi)
