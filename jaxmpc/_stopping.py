"""The interior point's stopping tests: stationarity, violation and complementarity at an iterate.

The three tolerances are :class:`~jaxmpc.SolverOptions`'; how each measure is
scaled, and why, is said in :func:`measures` and at the constants below
(docs/solver.md, "Measures (at exit)", for what a user reads).  The same tests
stop the interior point and the SQP mode.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from jaxmpc._condensed import Derivatives
from jaxmpc._layout import Layout, force_scale, masks, row_units
from jaxmpc._problem import Problem
from jaxmpc._solver_types import SolverOptions

__all__ = ["Measures", "measures"]

# No row's s_i λ_i above this multiple of the complementarity tolerance (IPOPT tests the largest): with the
# average alone a row just outside the active set kept λ ~ 1e-2, which a check with multipliers on active rows
# only (benchmarks/kkt.py, every solver's) reads as a stationarity of a few 1e-6 (tests/test_stopping.py).
_ROW_COMPLEMENTARITY = 10.0
# Stationarity is relative to the larger of ‖∇f‖∞ at the iterate and ‖∇f‖∞ at the start
# over this: IPOPT's gradient-based objective scaling (nlp_scaling_max_gradient = 100)
# applies the latter.  With no active constraint ∇f → 0, and the first alone would make
# the test absolute (‖∇L‖∞ ≤ 1e-6 on costs of ~1e3 with start gradients ~1e5).
_GRADIENT_SCALE = 100.0


class Measures(NamedTuple):
    """The stopping tests at an iterate (SolverOptions' three tolerances)."""

    stationarity: jnp.ndarray  # () scaled ‖∇_z L‖∞
    violation: jnp.ndarray  # () max violation, SI units
    complementarity: jnp.ndarray  # () average complementarity
    converged: jnp.ndarray  # () bool: all three within tolerance, no row's s λ over _ROW_COMPLEMENTARITY × tolerance
    start_gradient: jnp.ndarray  # () ‖∇f‖∞ at the start / _GRADIENT_SCALE
    rows: jnp.ndarray  # () number of real constraint rows (at least 1)
    scale: jnp.ndarray  # () the stationarity's scale
    grad_f: jnp.ndarray  # (n,) ∇f = ∇_z L − J_gᵀ λ


def measures(der: Derivatives, products, lam, state, problem: Problem, lay: Layout,
             options: SolverOptions) -> Measures:
    """Stationarity, violation and complementarity (the average of ``products``, per row ``s λ``) at ``der``'s point.

    ``state``: the iterate's record, of which only ``k`` (iterations taken; the
    start gradient is measured at 0) and ``start_gradient`` are read.
    """
    _, con_mask = masks(lay)
    z = state.z
    m = jnp.maximum(jnp.sum(con_mask), 1)
    grad_f = der.grad_l - der.jac_g.T @ lam
    fs = force_scale(problem)
    S = lay.slot_stage.shape[0]
    viol_rows = jnp.where(con_mask, jnp.maximum(der.g, 0.0) * row_units(fs, S), 0.0)
    # The three maxima in one reduction (rows padded with zeros: all three are of non-negative entries).
    width = max(z.shape[0], viol_rows.shape[0])
    pad = lambda v: jnp.pad(v, (0, width - v.shape[0]))  # noqa: E731
    grad_f_max, grad_l_max, viol = jnp.max(jnp.stack([pad(jnp.abs(grad_f)), pad(jnp.abs(der.grad_l)), pad(viol_rows)]),
                                           axis=-1)
    start_gradient = jnp.where(state.k == 0, grad_f_max / _GRADIENT_SCALE, state.start_gradient)
    scale = jnp.maximum(jnp.maximum(1.0, grad_f_max), start_gradient)
    if jnp.finfo(z.dtype).nmant < 52:
        # In low precision ∇L carries the round-off of the terms it sums: the
        # condensed cost gradient (of the size of the cost per unit of z) and
        # J_gᵀλ, which cancel at a solution.  Scale by them, not by their sum.
        scale = jnp.maximum(scale, jnp.maximum(jnp.abs(der.f), jnp.max(jnp.abs(der.jac_g.T @ lam))))
    stat = grad_l_max / scale
    real = jnp.where(con_mask, products, 0.0)
    mu = jnp.sum(real) / m
    tol_v, tol_s, tol_c = options.tolerances(z.dtype)
    converged = (viol <= tol_v) & (stat <= tol_s) & (mu <= tol_c) & (jnp.max(real) <= _ROW_COMPLEMENTARITY * tol_c)
    return Measures(stationarity=stat, violation=viol, complementarity=mu, converged=converged,
                    start_gradient=start_gradient, rows=m, scale=scale, grad_f=grad_f)
