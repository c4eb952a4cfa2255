"""Problem exchange format: a self-describing ``.npz`` (SPEC §10).

The layout is that of the independently built reference problems (keys and
meanings in ``docs/exchange_format.md``), so problems written by another
implementation load as they are, and ours load in theirs.  Files are read
with ``allow_pickle=False``: loading never unpickles.
"""

from __future__ import annotations

import os
from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np

from jaxmpc._files import atomic_write, read_npz
from jaxmpc._problem import Problem, problem_shapes
from jaxmpc._validation import check_array

__all__ = ["ProblemFile", "FORMAT_VERSION", "load_problem", "save_problem"]

#: Written under the key ``format``; files without it (the reference layout) load too.
FORMAT_VERSION = "jaxmpc-problem-1"

# Problem field -> file key, where they differ.
_KEY = {"mass": "m", "fixed": "foothold_fixed"}
_REQUIRED = ("x0", "xd", "uref", "Q", "R", "QT", "dt", "contact", "link", "psi_d", "hips",
             "footholds", "foothold_fixed", "m", "inertia", "gravity", "mu", "lmax")
# Optional problem fields; NaN is allowed in the two marked ones (swing stages).
_OPTIONAL = ("pref", "commands", "t_nodes", "touchdown_rel", "phase_id", "arm_lag")
_NAN_OK = {"pref", "touchdown_rel"}
_BOOL = {"contact", "link", "foothold_fixed"}
# Sign conditions: weights and step lengths ≥ 0; mass, inertia, friction and reach > 0.
_NONNEG = {"dt", "Q", "R", "QT"}
_POSITIVE = {"m", "inertia", "mu", "lmax"}


class ProblemFile(NamedTuple):
    """What :func:`load_problem` returns.

    Attributes:
        problem: the :class:`~jaxmpc.Problem`.
        meta: the other keys (gait, phase, N, K, constants such as z0, …) as
            numpy values.
        solution: keys starting with ``sol_`` (``sol_X``, ``sol_U``,
            ``sol_obj``, …) without the prefix, or ``None`` when unsolved.
    """

    problem: Problem
    meta: dict[str, Any]
    solution: dict[str, np.ndarray] | None


def save_problem(path: str | os.PathLike, problem: Problem, *, meta: dict[str, Any] | None = None,
                 solution: dict[str, Any] | None = None) -> str:
    """Write a problem (and optionally its solution) to ``path`` (``.npz`` added if missing); returns the path.

    The file is written to a temporary name and renamed: never half a file.

    Args:
        path: output file.
        problem: the :class:`~jaxmpc.Problem` (unbatched).
        meta: extra keys (e.g. ``gait_name``, ``N``, ``K``, ``z0``, ``cmd``);
            values must be numbers, strings or arrays (no objects).
        solution: solution keys without the ``sol_`` prefix (``X``, ``U``,
            ``obj``, ``iters``, ``max_violation``, …).
    """
    out: dict[str, np.ndarray] = {"format": np.asarray(FORMAT_VERSION)}
    for name, value in problem._asdict().items():
        if value is not None:
            out[_KEY.get(name, name)] = np.asarray(value)
    for key, value in (meta or {}).items():
        out.setdefault(key, np.asarray(value))
    for key, value in (solution or {}).items():
        out["sol_" + key] = np.asarray(value)
    for key, value in out.items():
        if value.dtype == object:
            raise ValueError(f"cannot store key {key!r}: object arrays are not allowed")
    path = os.fspath(path)
    path = path if path.endswith(".npz") else path + ".npz"  # as numpy.savez names it
    atomic_write(path, lambda fh: np.savez(fh, **out))
    return path


def load_problem(path: str | os.PathLike) -> ProblemFile:
    """Read and validate a problem file written by us or in the reference layout.

    Checks that every required key is present, that shapes agree with the
    number of stages ``T = len(dt)`` and that numeric data are finite (NaN is
    allowed only in ``pref`` and ``touchdown_rel``, which mark swing stages).

    Raises:
        ValueError: naming the missing or malformed key.
    """
    arrays = read_npz(os.fspath(path), "problem file")
    if "format" in arrays:
        version = arrays["format"]
        version = version.item() if version.shape == () else version
        if not isinstance(version, str) or version != FORMAT_VERSION:
            raise ValueError(f"problem file {os.fspath(path)!r} has key 'format' = {version!r}; this version of "
                             f"jaxmpc reads {FORMAT_VERSION!r} (or files without the key, the reference layout)")
    missing = [k for k in _REQUIRED if k not in arrays]
    if missing:
        raise ValueError(f"problem file {os.fspath(path)!r} lacks keys: {', '.join(missing)}")
    if arrays["dt"].ndim != 1 or arrays["dt"].size < 2:
        raise ValueError(f"key 'dt' must be a 1-D array of at least 2 stages, got shape {arrays['dt'].shape}")
    T = arrays["dt"].shape[0]
    stages = {k: np.shape(arrays[k])[0] - (k == "xd") for k in ("xd", "uref", "contact") if np.ndim(arrays[k])}
    if stages and len(set(stages.values())) == 1 and T not in stages.values():
        # Every other stage-indexed key agrees on a horizon: dt is the one that is off.
        other = next(iter(stages.values()))
        raise ValueError(f"key 'dt' has {T} stages but {', '.join(stages)} have {other}: dt is inconsistent")
    shapes = problem_shapes(arrays["dt"].shape[0])
    dtype = jnp.asarray(0.0).dtype
    fields = {}
    for name in Problem._fields:
        key = _KEY.get(name, name)
        if key not in arrays:
            continue
        value, label = arrays[key], f"key {key!r}"
        if key in _BOOL or key == "phase_id":
            numbers = check_array(label, value, shapes[name])  # NaN would cast to True / an arbitrary int
            if key in _BOOL and not np.all((numbers == 0) | (numbers == 1)):
                raise ValueError(f"{label} must hold booleans (0 or 1)")
            if key == "phase_id" and not (np.all(numbers == np.round(numbers)) and np.all(numbers >= -1)):
                raise ValueError(f"{label} must hold integers ≥ -1 (-1: padding)")
            fields[name] = jnp.asarray(value.astype(bool if key in _BOOL else np.int32))
        else:
            # check_array would read a string array of digits as numbers; a file must store numbers.
            if not np.issubdtype(value.dtype, np.number):
                raise ValueError(f"{label} must be numeric, got dtype {value.dtype}")
            check_array(label, value, shapes[name], allow_nan=key in _NAN_OK, nonneg=key in _NONNEG,
                        positive=key in _POSITIVE)
            fields[name] = jnp.asarray(value, dtype)
    if not np.any(arrays["dt"] > 0):
        raise ValueError("key 'dt' must have at least one stage with dt > 0 (all are zero)")
    problem = Problem(**fields)
    used = {_KEY.get(n, n) for n in Problem._fields}
    meta = {k: (v.item() if v.shape == () else v) for k, v in arrays.items()
            if k not in used and not k.startswith("sol_")}
    sol = {k[4:]: v for k, v in arrays.items() if k.startswith("sol_")} or None
    return ProblemFile(problem=problem, meta=meta, solution=sol)
