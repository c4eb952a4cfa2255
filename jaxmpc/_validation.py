"""Checks at the public boundary: one set of rules and messages for every entry point.

Every validated entry point (``build_problem``, ``solve_problem``,
``load_problem``, ``simulate``, the parameter and weight configs) checks its
arguments with these primitives before anything is traced or compiled, so a
bad argument is a ``ValueError`` that names it, in the same words
everywhere.  Traced values pass through with their shapes checked only: their
contents are not known until run time, and inside a batch a failure is a
status, not an exception.
"""

from __future__ import annotations

import jax
import numpy as np

__all__ = ["check_array", "check_choice", "check_int", "check_type", "is_traced"]


def is_traced(tree) -> bool:
    """True when any leaf of ``tree`` is a JAX tracer (inside ``jit``, ``vmap`` or ``grad``)."""
    return any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(tree))


def check_type(name: str, value, cls, what: str | None = None) -> None:
    """``value`` must be an instance of ``cls`` (``what`` names it in the message, default ``cls.__name__``)."""
    if not isinstance(value, cls):
        raise ValueError(f"{name} must be a {what or cls.__name__}, got {type(value).__name__}")


def check_array(name: str, value, shape: tuple[int, ...], *, finite: bool = True, allow_inf: bool = False,
                positive: bool = False, nonneg: bool = False, allow_nan: bool = False):
    """A real numeric array of exactly ``shape``; returns it as float64 NumPy (a tracer is returned as is).

    Args:
        name: what the user called it (``"x0"``, ``"problem.dt"``, ``"--speed"``).
        value: array-like, or a tracer (only its shape is checked).
        shape: required shape, batch axes included.
        finite: refuse NaN and ±inf (``allow_inf``: refuse NaN only;
            ``allow_nan``: refuse ±inf only, for arrays where NaN marks
            "not applicable"); ``finite=False`` refuses neither.
        positive, nonneg: sign conditions on every entry (NaN entries pass them).
    """
    if isinstance(value, jax.core.Tracer):
        if tuple(value.shape) != tuple(shape):
            raise ValueError(f"{name} must have shape {tuple(shape)}, got {tuple(value.shape)}")
        return value
    try:
        raw = np.asarray(value)
        complex_ = raw.dtype.kind == "c"
        arr = None if complex_ else raw.astype(np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a numeric array of shape {tuple(shape)}") from None
    if complex_:
        raise ValueError(f"{name} must be real, got complex values")
    if arr.shape != tuple(shape):
        raise ValueError(f"{name} must have shape {tuple(shape)}, got {arr.shape}")
    if finite:
        refuse_nan, refuse_inf = not allow_nan, not allow_inf
        if refuse_nan and refuse_inf and not np.all(np.isfinite(arr)):
            raise ValueError(f"{name} must be finite (got NaN or inf)")
        if refuse_nan and np.any(np.isnan(arr)):
            raise ValueError(f"{name} must not be NaN")
        if refuse_inf and np.any(np.isinf(arr)):
            raise ValueError(f"{name} must be finite where not NaN (got inf)")
    if positive and np.any(arr <= 0):
        raise ValueError(f"{name} must be positive")
    if nonneg and np.any(arr < 0):
        raise ValueError(f"{name} must be non-negative")
    return arr


def check_int(name: str, value, *, low: int | None = None, high: int | None = None) -> int:
    """An integer (not a bool) with ``low ≤ value ≤ high`` where given; returns it as ``int``."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{name} must be an integer, got {value!r}")
    if (low is not None and value < low) or (high is not None and value > high):
        bounds = (f"≥ {low}" if high is None else f"≤ {high}" if low is None else f"in [{low}, {high}]")
        raise ValueError(f"{name} must be an integer {bounds}, got {value!r}")
    return int(value)


def check_choice(name: str, value, choices) -> None:
    """``value`` must be one of ``choices``."""
    if value not in tuple(choices):
        raise ValueError(f"{name} must be one of {tuple(choices)}, got {value!r}")
