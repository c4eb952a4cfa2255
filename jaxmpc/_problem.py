"""The PR-MPC direct-collocation problem, eqs. (11)–(25) (SPEC §6–§7).

Decision variables are the paper's: states ``X = (x̂_0 … x̂_T)`` of shape
(T+1, 12) and inputs ``U = (û_0 … û_{T-1})`` of shape (T, 24).  A
:class:`Problem` is a pytree of arrays only — gait structure enters as
per-stage ``Δt`` and contact masks — so one compiled solver serves every gait
and phase, and problems stack into batches.

Cost (11), (15)–(17): ``Σ_{i<T} a_i (x̃_iᵀ Q x̃_i + ũ_iᵀ R ũ_i) + x̃_Tᵀ Q_T x̃_T``
with ``x̃ = x_d − x̂``, ``ũ = u_ref − û`` and ``a_i = [Δt_i > 0]`` (padding stages
are inert).

Constraints, per stage i and foot j (masked where they do not apply):

* initial state ``x̂_0 = x_meas``; dynamics (9)–(10), eq. (12);
* stance: ground (22) ``p_z,i + r_z,ij = 0``, reach (23)
  ``‖r_ij − R_z(ψ_d,i) p_h,j‖ ≤ l_max,MPC``, friction pyramid (24)
  ``|f_x|, |f_y| ≤ μ f_z``;
* swing: ``f_ij = 0``;
* continuity (25) within a stance: ``p_{i+1} + r_{i+1,j} = p_i + r_ij``;
* a foot already down keeps its foothold: ``p_0 + r_0j = p_j``.

Equalities are returned as residuals that vanish when satisfied, inequalities
as ``g ≤ 0``; both in SI units (m, rad, m/s, rad/s, N).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxmpc._gaits import Gait, GaitTable, gait_table, get_gait, horizon
from jaxmpc._model import discrete_dynamics, split_input
from jaxmpc._params import Params, Weights, hip_offsets, validate_params, validate_weights
from jaxmpc._references import desired_trajectory, reference_inputs
from jaxmpc._rotations import rot_z
from jaxmpc._validation import check_array, check_int, check_type

__all__ = [
    "EqualityResiduals",
    "InequalityResiduals",
    "Problem",
    "build_problem",
    "build_problem_traced",
    "dynamics_defects",
    "equality_residuals",
    "inequality_residuals",
    "max_violation",
    "objective",
    "problem_shapes",
    "seed_guess",
    "translated",
    "validate_problem",
]


class Problem(NamedTuple):
    """One PR-MPC problem as arrays (T stages, T+1 nodes).

    Attributes:
        x0: (12,) measured state x̂_0.
        xd: (T+1, 12) desired states.
        uref: (T, 24) reference inputs (18)–(21).
        Q: (12,) diagonal state weights.
        R: (24,) diagonal input weights.
        QT: (12,) diagonal terminal weights.
        dt: (T,) stage durations Δt_i, s (0 for padding).
        contact: (T, 4) bool stance masks.
        link: (T-1, 4) bool continuity (25) masks.
        psi_d: (T,) desired yaw per stage, used in the reach constraint (23), rad.
        hips: (4, 3) hip offsets p_h,j in the body frame, m.
        footholds: (4, 3) current world foot positions, m.
        fixed: (4,) bool, feet already on the ground (foothold kept).
        mass: () model mass, kg.
        inertia: (3,) model principal moments, kg m².
        gravity: (3,) m/s².
        mu: () friction coefficient.
        lmax: () reach l_max,MPC, m.
        pref: (T, 4, 3) reference footholds (world; NaN for swing), or None.
        commands: (T, 3) commands (v_x, v_y, ψ̇) per stage, or None.
        t_nodes: (T+1,) node times, s, or None.
        touchdown_rel: (T, 4) touchdown time of each stage's stance, s, or None.
        phase_id: (T,) gait phase per stage (-1 padding), or None.
        arm_lag: () lever-arm timing of the dynamics (``Params.arm_lag``;
            0 = eq. (9) as printed), or None for 0.
    """

    x0: jnp.ndarray
    xd: jnp.ndarray
    uref: jnp.ndarray
    Q: jnp.ndarray
    R: jnp.ndarray
    QT: jnp.ndarray
    dt: jnp.ndarray
    contact: jnp.ndarray
    link: jnp.ndarray
    psi_d: jnp.ndarray
    hips: jnp.ndarray
    footholds: jnp.ndarray
    fixed: jnp.ndarray
    mass: jnp.ndarray
    inertia: jnp.ndarray
    gravity: jnp.ndarray
    mu: jnp.ndarray
    lmax: jnp.ndarray
    pref: jnp.ndarray | None = None
    commands: jnp.ndarray | None = None
    t_nodes: jnp.ndarray | None = None
    touchdown_rel: jnp.ndarray | None = None
    phase_id: jnp.ndarray | None = None
    arm_lag: jnp.ndarray | None = None

    @property
    def n_stages(self) -> int:
        """T, the (static) number of stages."""
        return self.dt.shape[-1]


class EqualityResiduals(NamedTuple):
    """Equality residuals (zero when satisfied), masked where inactive.

    Attributes:
        initial: (12,) ``x̂_0 − x_meas``.
        dynamics: (T, 12) ``x̂_{i+1} − f(x̂_i, û_i, Δt_i)``, eq. (12).
        ground: (T, 4) ``p_z,i + r_z,ij`` on stance feet, eq. (22).
        continuity: (T-1, 4, 3) ``p_{i+1} + r_{i+1,j} − p_i − r_ij``, eq. (25).
        foothold: (4, 3) ``p_0 + r_0j − p_j`` for feet already down.
        swing_force: (T, 4, 3) forces of swing feet.
    """

    initial: jnp.ndarray
    dynamics: jnp.ndarray
    ground: jnp.ndarray
    continuity: jnp.ndarray
    foothold: jnp.ndarray
    swing_force: jnp.ndarray


class InequalityResiduals(NamedTuple):
    """Inequalities ``g ≤ 0`` (0 where inactive).

    Attributes:
        friction: (T, 4, 4) ``(f_x − μf_z, −f_x − μf_z, f_y − μf_z, −f_y − μf_z)``, eq. (24).
        reach: (T, 4) ``‖r_ij − R_z(ψ_d,i) p_h,j‖ − l_max``, m, eq. (23).
    """

    friction: jnp.ndarray
    reach: jnp.ndarray


def objective(problem: Problem, X, U):
    """The PR-MPC cost (11), (15)–(17).

    Args:
        problem: the :class:`Problem`.
        X: (T+1, 12) states.
        U: (T, 24) inputs.

    Returns:
        () objective value.
    """
    xt = problem.xd - X
    ut = problem.uref - U
    active = (problem.dt > 0).astype(X.dtype)
    stage = jnp.sum(xt[:-1] ** 2 * problem.Q[None], axis=-1) + jnp.sum(ut**2 * problem.R[None], axis=-1)
    return jnp.sum(active * stage) + jnp.sum(xt[-1] ** 2 * problem.QT)


def dynamics_defects(problem: Problem, X, U):
    """Defects of the discrete dynamics (9)–(10) as collocation constraints (12).

    Returns:
        (T, 12) ``x̂_{i+1} − A_i x̂_i − B_i ĥ(x̂_i, û_i) − d_i``.
    """
    step = jax.vmap(discrete_dynamics, in_axes=(0, 0, 0, None, None, None, None))
    return X[1:] - step(X[:-1], U, problem.dt, problem.mass, problem.inertia, problem.gravity,
                        arm_lag_of(problem))


def arm_lag_of(problem: Problem):
    """The problem's lever-arm timing (``Problem.arm_lag``; 0 when None)."""
    return 0.0 if problem.arm_lag is None else problem.arm_lag


def _feet(X, U):
    r, f = jax.vmap(split_input)(U)  # (T, 4, 3) each
    return X[:-1, None, :3] + r, r, f  # world foot positions, r, f


def equality_residuals(problem: Problem, X, U) -> EqualityResiduals:
    """All equality constraints of SPEC §7 (masked) as an :class:`EqualityResiduals`."""
    world, r, f = _feet(X, U)
    contact = problem.contact
    link = problem.link[..., None]
    return EqualityResiduals(
        initial=X[0] - problem.x0,
        dynamics=dynamics_defects(problem, X, U),
        ground=jnp.where(contact, world[..., 2], 0.0),
        continuity=jnp.where(link, world[1:] - world[:-1], 0.0),
        foothold=jnp.where(problem.fixed[:, None], world[0] - problem.footholds, 0.0),
        swing_force=jnp.where(contact[..., None], 0.0, f),
    )


def inequality_residuals(problem: Problem, X, U) -> InequalityResiduals:
    """Friction (24) and reach (23) constraints as ``g ≤ 0`` (masked)."""
    _, r, f = _feet(X, U)
    fx, fy, fz = f[..., 0], f[..., 1], f[..., 2]
    mu_fz = problem.mu * fz
    friction = jnp.stack([fx - mu_fz, -fx - mu_fz, fy - mu_fz, -fy - mu_fz], axis=-1)
    hips_w = jax.vmap(lambda a: (rot_z(a) @ problem.hips.T).T)(problem.psi_d)  # (T, 4, 3)
    d = r - hips_w
    # sqrt of a sum that is ≥ 0.4² on every sensible point; the +tiny keeps the
    # gradient finite should a caller evaluate at r = hip.
    reach = jnp.sqrt(jnp.sum(d**2, axis=-1) + jnp.finfo(d.dtype).tiny) - problem.lmax
    contact = problem.contact
    return InequalityResiduals(
        friction=jnp.where(contact[..., None], friction, 0.0),
        reach=jnp.where(contact, reach, 0.0),
    )


def max_violation(problem: Problem, X, U):
    """Largest constraint violation, SI units: max |h| over equalities and max(g, 0)."""
    eq = jax.tree_util.tree_leaves(equality_residuals(problem, X, U))
    ineq = jax.tree_util.tree_leaves(inequality_residuals(problem, X, U))
    v_eq = jnp.max(jnp.stack([jnp.max(jnp.abs(e)) for e in eq]))
    v_in = jnp.max(jnp.stack([jnp.max(jnp.maximum(g, 0.0)) for g in ineq]))
    return jnp.maximum(v_eq, v_in)


def translated(problem: Problem, offset) -> Problem:
    """The same problem in a frame moved horizontally by ``offset`` (2,) m: every world position less ``offset``.

    On flat ground the problem is invariant under horizontal translation: the
    cost (11) sees the states through ``x − x_d``, the inputs (18)–(21) and
    the reach (23) the feet relative to the body, and the dynamics (9) depend
    on positions only through those lever arms.  So a solution of the moved
    problem, moved back, is a solution of this one.  World positions are the
    measured and desired positions, the current footholds and the reference
    footholds; the heights stay.
    """
    offset = jnp.asarray(offset, problem.x0.dtype)
    shift = jnp.concatenate([offset, jnp.zeros((1,), offset.dtype)])
    return problem._replace(x0=problem.x0.at[:2].add(-offset), xd=problem.xd.at[:, :2].add(-offset[None]),
                            footholds=problem.footholds - shift[None],
                            pref=None if problem.pref is None else problem.pref - shift[None, None])


def seed_guess(problem: Problem, *, forces: bool = True, footholds: bool = True):
    """Initial guess of Table III: states at ``x_d`` (``x̂_0`` measured).

    Args:
        problem: the :class:`Problem`.
        forces: seed stance forces with ``f_ref`` (else 0).
        footholds: seed foot positions with ``r_ref`` (else 0).

    Returns:
        ``(X, U)``: (T+1, 12) and (T, 24).  Swing forces are always 0.
    """
    X = problem.xd.at[0].set(problem.x0)
    u = problem.uref.reshape(problem.uref.shape[:-1] + (4, 2, 3))
    r = u[..., 0, :] if footholds else jnp.zeros_like(u[..., 0, :])
    f = u[..., 1, :] if forces else jnp.zeros_like(u[..., 1, :])
    f = jnp.where(problem.contact[..., None], f, 0.0)
    U = jnp.stack([r, f], axis=-2).reshape(problem.uref.shape)
    return X, U


def build_problem_traced(x0, footholds, table: GaitTable, phase_index, commands, yaw_d0,
                         params: Params, weights: Weights, *, n_phases: int, divisions: int) -> Problem:
    """Build a :class:`Problem` from arrays (no validation; jit/vmap inside loops).

    Args:
        x0: (12,) measured state (yaw unwrapped).
        footholds: (4, 3) current world foot positions, m.
        table: the gait's :class:`GaitTable`.
        phase_index: () int, the gait phase that starts now.
        commands: (3,) or (T, 3) commands ``(v_x, v_y, ψ̇)``.
        yaw_d0: () desired yaw now, rad (continued from the previous solve).
        params: model :class:`Params` (mass, inertia, reach, friction, z0).
        weights: cost :class:`Weights`.
        n_phases: N (static).
        divisions: K (static).

    Returns:
        The :class:`Problem`.
    """
    x0 = jnp.asarray(x0)
    dtype = x0.dtype
    hz = horizon(table, phase_index, n_phases=n_phases, divisions=divisions)
    T = n_phases * divisions
    commands = jnp.broadcast_to(jnp.asarray(commands, dtype), (T, 3))
    dt = hz.dt.astype(dtype)
    gravity = jnp.asarray(params.gravity, dtype)
    z0 = jnp.asarray(params.z0, dtype)
    mass = jnp.asarray(params.mass, dtype)
    hips = hip_offsets(params).astype(dtype)
    footholds = jnp.asarray(footholds, dtype)
    desired = desired_trajectory(x0[:2], jnp.asarray(yaw_d0, dtype), commands, dt, z0)
    uref, pref = reference_inputs(hz, table, desired, x0[6:9], footholds, hips, mass, z0, gravity)
    return Problem(
        x0=x0,
        xd=desired.xd,
        uref=uref,
        Q=jnp.asarray(weights.Q, dtype),
        R=jnp.asarray(weights.R, dtype),
        QT=jnp.asarray(weights.terminal, dtype),
        dt=dt,
        contact=hz.contact,
        link=hz.link,
        psi_d=desired.yaw[:-1],
        hips=hips,
        footholds=footholds,
        fixed=hz.fixed,
        mass=mass,
        inertia=jnp.asarray(params.inertia, dtype),
        gravity=gravity,
        mu=jnp.asarray(params.mu, dtype),
        lmax=jnp.asarray(params.lmax_mpc, dtype),
        pref=pref,
        commands=commands,
        t_nodes=hz.t_nodes.astype(dtype),
        touchdown_rel=hz.touchdown_rel.astype(dtype),
        phase_id=hz.phase_id,
        arm_lag=jnp.asarray(params.arm_lag, dtype),
    )


def build_problem(x0, footholds, gait: str | Gait, phase_index: int = 0, commands=(0.0, 0.0, 0.0), *,
                  yaw_d0: float | None = None, params: Params | None = None,
                  weights: Weights | None = None, n_phases: int | None = None,
                  divisions: int = 4) -> Problem:
    """Build the PR-MPC problem from a measured state (validated public entry).

    Args:
        x0: (12,) measured control state (p, Θ, ṗ, ω); see
            ``jaxmpc.measure`` to get it from a truth state.
        footholds: (4, 3) current world foot positions, m (used for feet
            already on the ground).
        gait: a library gait name or a :class:`Gait`.
        phase_index: the gait phase that starts now (0 ≤ index < phases).
        commands: (3,) or (T, 3) ``(v_x, v_y, ψ̇)``: body-frame speeds (m/s)
            and yaw rate (rad/s), constant or per stage.
        yaw_d0: desired yaw now (rad); defaults to the measured yaw.
        params: model parameters (default Table II / SPEC §1).
        weights: cost weights (default Table I).
        n_phases: horizon N (default: the gait's).
        divisions: K, divisions per stance phase.

    Returns:
        The :class:`Problem` (arrays in the dtype of ``x0``'s default float).

    Raises:
        ValueError: naming the bad argument, before anything is compiled.
    """
    gait = get_gait(gait)
    params = validate_params(Params() if params is None else params)
    weights = validate_weights(Weights() if weights is None else weights)
    n_phases = check_int("n_phases", gait.n_phases if n_phases is None else n_phases, low=1)
    divisions = check_int("divisions", divisions, low=1)
    table = gait_table(gait)
    # The caller's own phase_index goes on to the builder: its type picks the traced dtype.
    check_int(f"phase_index for gait {gait.name!r}", phase_index, low=0, high=int(table.n_phases) - 1)
    x0 = check_array("x0", x0, (12,))
    footholds = check_array("footholds", footholds, (4, 3))
    cmd = check_array("commands", commands, (3,) if _ndim(commands) < 2 else (n_phases * divisions, 3))
    yaw_d0 = float(x0[5]) if yaw_d0 is None else float(check_array("yaw_d0", yaw_d0, ()))
    dtype = jnp.asarray(0.0).dtype
    return _build_jit(jnp.asarray(x0, dtype), jnp.asarray(footholds, dtype), table, phase_index,
                      jnp.asarray(cmd, dtype), jnp.asarray(yaw_d0, dtype), params, weights,
                      n_phases=n_phases, divisions=divisions)


def _ndim(value) -> int:
    # A ragged sequence has no ndim; call it 1-D so check_array names it.
    try:
        return np.ndim(value)
    except ValueError:
        return 1


_build_jit = jax.jit(build_problem_traced, static_argnames=("n_phases", "divisions"))


def problem_shapes(n_stages: int) -> dict[str, tuple[int, ...]]:
    """The shape of every :class:`Problem` field for ``n_stages`` stages, without batch axes."""
    T = n_stages
    return {
        "x0": (12,), "xd": (T + 1, 12), "uref": (T, 24), "Q": (12,), "R": (24,), "QT": (12,),
        "dt": (T,), "contact": (T, 4), "link": (T - 1, 4), "psi_d": (T,), "hips": (4, 3),
        "footholds": (4, 3), "fixed": (4,), "mass": (), "inertia": (3,), "gravity": (3,), "mu": (),
        "lmax": (), "pref": (T, 4, 3), "commands": (T, 3), "t_nodes": (T + 1,), "touchdown_rel": (T, 4),
        "phase_id": (T,), "arm_lag": (),
    }


# Only fields without a default are checked: the others may be None, and pref
# and touchdown_rel hold NaN for swing stages by design.
_REQUIRED_FIELDS = tuple(f for f in Problem._fields if f not in Problem._field_defaults)


def validate_problem(problem: Problem, *, name: str = "problem") -> None:
    """Check a concrete (possibly batched) :class:`Problem` before it reaches the solver.

    Every required field must have its shape with the batch axes of ``dt``
    in front, and be finite; ``dt`` needs at least 2 stages and must be
    non-negative.  Traced fields have their shapes checked only.

    Raises:
        ValueError: naming the field as ``{name}.{field}``.
    """
    check_type(name, problem, Problem, "jaxmpc.Problem")
    dt_shape = np.shape(problem.dt)
    if len(dt_shape) < 1 or dt_shape[-1] < 2:
        raise ValueError(f"{name}.dt must have at least 2 stages, got shape {dt_shape}")
    batch, shapes = dt_shape[:-1], problem_shapes(dt_shape[-1])
    for field in _REQUIRED_FIELDS:
        # Weights and step lengths ≥ 0; mass, inertia, friction coefficient and reach > 0.
        arr = check_array(f"{name}.{field}", getattr(problem, field), batch + shapes[field],
                          nonneg=field in ("dt", "Q", "R", "QT"), positive=field in ("mass", "inertia", "mu", "lmax"))
        if field == "dt" and not isinstance(arr, jax.core.Tracer) and not np.all(np.any(arr > 0, axis=-1)):
            raise ValueError(f"{name}.dt must have at least one stage with dt > 0 (all are zero)")
