"""Shared test helpers: tree comparison, central finite differences, and solves traced afresh."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def tree_allclose(a, b, *, rtol: float = 0.0, atol: float = 0.0) -> bool:
    """True when two pytrees have the same structure and close leaves."""
    la, ta = jax.tree_util.tree_flatten(a)
    lb, tb = jax.tree_util.tree_flatten(b)
    if ta != tb:
        return False
    return all(np.allclose(np.asarray(x), np.asarray(y), rtol=rtol, atol=atol) for x, y in zip(la, lb))


def central_difference(fn, x, *, eps: float | None = None):
    """Central finite-difference gradient of a scalar ``fn`` at ``x`` (float64 only).

    ε defaults to ∛eps · max(1, |x|), the step that balances truncation
    (O(ε²)) against round-off (O(eps/ε)) for a central difference.
    """
    x = jnp.asarray(x)
    assert x.dtype == jnp.float64, "finite differences need float64"
    flat = x.reshape(-1)
    grad = np.zeros(flat.shape)
    for k in range(flat.size):
        h = eps if eps is not None else np.cbrt(np.finfo(np.float64).eps) * max(1.0, abs(float(flat[k])))
        e = jnp.zeros_like(flat).at[k].set(h)
        grad[k] = (float(fn((flat + e).reshape(x.shape))) - float(fn((flat - e).reshape(x.shape)))) / (2 * h)
    return grad.reshape(x.shape)


def solve_traced_afresh(problem):
    """``jaxmpc.solve`` of one problem (slots sized tightly) under a new jit: a test that patches one of
    ``jaxmpc._interior_point``'s module constants sees it, since they are read when the solver is traced."""
    import jaxmpc

    slots, holds = jaxmpc.required_sizes(problem)
    options = jaxmpc.SolverOptions(max_slots=slots, max_footholds=holds)
    return jax.jit(lambda p: jaxmpc.solve(p, options))(problem)
