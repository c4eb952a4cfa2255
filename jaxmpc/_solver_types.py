"""The solver's vocabulary: options, statuses, the initial guess and the solution.

Below every piece of the solver (layout, condensed derivatives, interior
point, public API), so that they share these types without importing each
other.
"""

from __future__ import annotations

import dataclasses
import enum
import numbers
from typing import NamedTuple

import jax.numpy as jnp

__all__ = ["METHODS", "Guess", "Solution", "SolverOptions", "Status"]

#: The solver methods of :class:`SolverOptions`.
METHODS = ("interior_point", "sqp")


class Status(enum.IntEnum):
    """Outcome of a solve; ``Status(k).message`` reads as a sentence."""

    SUCCESS = 0
    MAX_ITERATIONS = 1
    NONFINITE = 2
    LAYOUT_OVERFLOW = 3

    @property
    def message(self) -> str:
        return _MESSAGES[self]


_MESSAGES = {
    Status.SUCCESS: "Converged: violation, stationarity and complementarity are within tolerance.",
    Status.MAX_ITERATIONS: "The maximum number of iterations was reached before convergence.",
    Status.NONFINITE: "A non-finite value appeared; the last finite iterate is returned.",
    Status.LAYOUT_OVERFLOW: "The problem has more stance slots than SolverOptions.max_slots/max_footholds allow.",
}


@dataclasses.dataclass(frozen=True)
class SolverOptions:
    """Solver configuration (frozen and hashable: a static argument of ``jit``).

    Attributes:
        max_iterations: iteration cap of the bounded loop.
        tol_violation: max constraint violation at exit, SI units (m, N).
        tol_stationarity: scaled stationarity ``‖∇_z L‖∞ / max(1, ‖∇_z f‖∞, ‖∇_z f(z_0)‖∞ / 100)``
            (the last: IPOPT's gradient-based objective scaling at the start).
        tol_complementarity: average complementarity ``sᵀλ / m``; no row's ``s_i λ_i`` may exceed
            10 times it (a multiplier left on a row just outside the active set would read as a
            stationarity error to a check that takes multipliers on active rows only).
        max_slots: force slots (stance foot-stages) S; ``None``: 4·T, which always fits.
        max_footholds: foothold slots (stances begun in the horizon) P; ``None``: 4·T.
        step_fraction: smallest fraction-to-boundary τ (τ = max(τ_min, 1 − μ)).
        unrolled: fixed-length loop differentiated through its iterations
            (for checks) instead of implicit differentiation at the solution.
        verbose: print per-iteration progress with ``jax.debug.print``.
        method: ``"interior_point"`` (default): the primal-dual interior point on
            the nonlinear problem, one Newton step per iteration;
            ``"sqp"``: sequential quadratic programming, each iteration one
            quadratic model of the problem solved by the same interior point
            (``max_iterations`` then counts the quadratic programs; 1 is the
            real-time iteration of a closed loop).  See ``docs/solver.md``.
        qp_iterations: iteration cap of each quadratic program (``"sqp"``).
        low_precision_tolerance: dtype behaviour.  In a dtype with fewer than
            53 mantissa bits (float32, bfloat16) each tolerance above is
            raised to at least this value: float32 resolves ~1e-7 relative,
            forces are ~80 N and the cost ~1e3, so 1e-6 in SI units is out of
            reach, and driving slacks to 1e-7 makes λ/s swamp the Newton
            matrix (its Cholesky then fails).  float64 is unaffected.
    """

    max_iterations: int = 50
    tol_violation: float = 1e-6
    tol_stationarity: float = 1e-6
    tol_complementarity: float = 1e-6
    max_slots: int | None = None
    max_footholds: int | None = None
    step_fraction: float = 0.995
    unrolled: bool = False
    verbose: bool = False
    method: str = "interior_point"
    qp_iterations: int = 30
    low_precision_tolerance: float = 1e-3

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"SolverOptions.method must be one of {', '.join(map(repr, METHODS))}, "
                             f"got {self.method!r}")
        if self.method == "sqp" and self.unrolled:
            raise ValueError("SolverOptions.unrolled is for the interior point; method='sqp' differentiates "
                             "at the solution only")
        for name, least in (("max_iterations", 0), ("qp_iterations", 1)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < least:
                raise ValueError(f"SolverOptions.{name} must be an integer ≥ {least}, got {value!r}")

    def tolerances(self, dtype) -> tuple[float, float, float]:
        """``(violation, stationarity, complementarity)`` tolerances in use for ``dtype``."""
        tols = (self.tol_violation, self.tol_stationarity, self.tol_complementarity)
        if jnp.finfo(dtype).nmant >= 52:
            return tols
        return tuple(max(t, self.low_precision_tolerance) for t in tols)


class Guess(NamedTuple):
    """An initial guess in the paper's variables (e.g. a shifted previous solution).

    Attributes:
        X: (T+1, 12) states (only used through the footholds ``p̂_i + r_ij``).
        U: (T, 24) inputs.
        friction_multiplier: optional (T, 4, 4) multipliers of (24), as
            :class:`Solution` gives them; with ``reach_multiplier`` a
            primal–dual warm start.  NaN marks a row without a guess.
        reach_multiplier: optional (T, 4) multipliers of (23), likewise.

    Without multipliers the interior point starts its slacks and multipliers
    as a cold start does (slacks ≥ 0.01, multipliers 100 on friction rows and
    300 on reach rows, of the order of a solution's), wherever ``X`` and ``U``
    are; with
    them, each row that has one starts at slack ``max(−g, 1e-3)`` and
    multiplier ``max(λ, 1e-3)``, close to the complementarity of the solution
    it came from.
    """

    X: jnp.ndarray
    U: jnp.ndarray
    friction_multiplier: jnp.ndarray | None = None
    reach_multiplier: jnp.ndarray | None = None


class Solution(NamedTuple):
    """Result of :func:`solve` (with leading batch axes under ``vmap``).

    Attributes:
        X: (T+1, 12) optimal states.
        U: (T, 24) optimal inputs.
        objective: () cost (11).
        iterations: () int32 Newton iterations.
        violation: () max constraint violation, SI units (paper variables).
        stationarity: () scaled KKT stationarity at exit.
        complementarity: () average complementarity ``sᵀλ/m`` at exit.
        status: () int32 :class:`Status` (``Status(int(s)).message``).
        friction_multiplier: (T, 4, 4) multipliers of (24), per newton of f_s.
        reach_multiplier: (T, 4) multipliers of (23) (squared form / 2 l_max).
        z: (n,) free variables at exit (for warm starts and inspection).
    """

    X: jnp.ndarray
    U: jnp.ndarray
    objective: jnp.ndarray
    iterations: jnp.ndarray
    violation: jnp.ndarray
    stationarity: jnp.ndarray
    complementarity: jnp.ndarray
    status: jnp.ndarray
    friction_multiplier: jnp.ndarray
    reach_multiplier: jnp.ndarray
    z: jnp.ndarray
