"""Where the free variables sit: force and foothold slots from the problem's masks.

After the reformulation (see :mod:`jaxmpc._rollout`) the free variables are
``z = (stance forces / f_s, new footholds)``.  Fixed-size *slots* hold them:
``S`` force slots (stance foot-stages) and ``P`` foothold slots (stances begun
in the horizon).  The layout — which slot is which stage and foot, and which
slots are used — is computed from the problem's contact and continuity masks
(structure as data), so one compiled solver serves every gait and phase with
the same number of stages and slots.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from jaxmpc._problem import Problem
from jaxmpc._solver_types import Guess

__all__ = ["Layout", "by_row_kind", "encode", "force_scale", "layout", "masks", "required_sizes", "row_units",
           "slot_maps", "stance_starts"]


class Layout(NamedTuple):
    """Where the free variables sit in the paper's arrays (fixed-size, traceable).

    Attributes:
        slot_stage, slot_foot: (S,) int32 stage and foot of each force slot.
        slot_valid: (S,) bool.
        hold_stage, hold_foot: (P,) int32 stage and foot where each new stance starts.
        hold_valid: (P,) bool.
        hold_index: (T, 4) int32 foothold slot of each stance stage-foot; −1 for a
            kept foothold (foot already down) or a swing foot.
        overflow: () bool, the problem needs more slots than S or P.
    """

    slot_stage: jnp.ndarray
    slot_foot: jnp.ndarray
    slot_valid: jnp.ndarray
    hold_stage: jnp.ndarray
    hold_foot: jnp.ndarray
    hold_valid: jnp.ndarray
    hold_index: jnp.ndarray
    overflow: jnp.ndarray


def stance_starts(problem: Problem):
    """``(start, new)`` (T, 4) bool: stance begins at stage i; and begins on a foothold still to be chosen.

    A stance that begins at stage 0 on a foot already down (``problem.fixed``)
    keeps its measured foothold: it is a start but not a new foothold.
    """
    contact = problem.contact
    T = contact.shape[0]
    prev = jnp.concatenate([jnp.zeros((1, 4), bool), problem.link], axis=0)
    start = contact & ~prev
    kept = start & (jnp.arange(T)[:, None] == 0) & problem.fixed[None, :]
    return start, start & ~kept


def layout(problem: Problem, max_slots: int, max_footholds: int) -> Layout:
    """Compute the variable layout from the problem's masks (traceable, vmappable)."""
    contact = problem.contact
    T = contact.shape[0]
    start, new = stance_starts(problem)
    flat = jnp.nonzero(contact.reshape(-1), size=max_slots, fill_value=0)[0]
    slot_valid = jnp.arange(max_slots) < jnp.sum(contact)
    hflat = jnp.nonzero(new.reshape(-1), size=max_footholds, fill_value=0)[0]
    hold_valid = jnp.arange(max_footholds) < jnp.sum(new)
    # Padding entries point out of range and are dropped, never overwriting a real one.
    target = jnp.where(hold_valid, hflat, T * 4)
    table = jnp.full((T * 4,), -1, jnp.int32).at[target].set(
        jnp.arange(max_footholds, dtype=jnp.int32), mode="drop").reshape(T, 4)
    # Stage where the stance containing (i, j) began: running max of start stages.
    start_stage = lax.cummax(jnp.where(start, jnp.arange(T)[:, None], -1), axis=0)
    hold_index = jnp.take_along_axis(table, jnp.clip(start_stage, 0, None), axis=0)
    hold_index = jnp.where(contact & (start_stage >= 0), hold_index, -1)
    return Layout(
        slot_stage=(flat // 4).astype(jnp.int32), slot_foot=(flat % 4).astype(jnp.int32), slot_valid=slot_valid,
        hold_stage=(hflat // 4).astype(jnp.int32), hold_foot=(hflat % 4).astype(jnp.int32), hold_valid=hold_valid,
        hold_index=hold_index.astype(jnp.int32),
        overflow=(jnp.sum(contact) > max_slots) | (jnp.sum(new) > max_footholds),
    )


def required_sizes(problem: Problem) -> tuple[int, int]:
    """Smallest ``(max_slots, max_footholds)`` that fit a concrete (possibly batched) problem."""
    contact = np.asarray(problem.contact)
    _, new = jax.vmap(stance_starts)(jax.tree_util.tree_map(
        lambda a: jnp.reshape(a, (-1,) + a.shape[contact.ndim - 2:]) if a is not None else None,
        problem._replace(**{k: None for k in ("pref", "commands", "t_nodes", "touchdown_rel", "phase_id")}),
    )) if contact.ndim > 2 else stance_starts(problem)
    new = np.asarray(new)
    slots = int(contact.reshape(-1, contact.shape[-2] * 4).sum(axis=-1).max())
    holds = int(new.reshape(-1, new.shape[-2] * 4).sum(axis=-1).max())
    return max(slots, 1), max(holds, 1)


def force_scale(problem: Problem):
    """``f_s = m‖g‖/4``: one foot's share of the weight, the unit of the force variables."""
    return problem.mass * jnp.linalg.norm(problem.gravity) / 4


def slot_maps(lay: Layout, T: int, dtype):
    """One-hot maps of the force slots: to stages ``(S, T)``, feet ``(S, 4)`` and footholds ``(S, P)``.

    Slot s is stance stage-foot ``(slot_stage[s], slot_foot[s])``; invalid
    (padding) slots map to nothing.  Products with these maps replace
    gathers and scatters, so every per-slot quantity is a small dense
    contraction.
    """
    P = lay.hold_stage.shape[0]
    valid = lay.slot_valid[:, None]
    to_stage = ((lay.slot_stage[:, None] == jnp.arange(T)[None, :]) & valid).astype(dtype)
    to_foot = (lay.slot_foot[:, None] == jnp.arange(4)[None, :]).astype(dtype)
    hold = lay.hold_index[lay.slot_stage, lay.slot_foot]
    to_hold = ((hold[:, None] == jnp.arange(P)[None, :]) & valid).astype(dtype)
    return to_stage, to_foot, to_hold


def masks(lay: Layout):
    """``(variables (n,), constraints (m,))`` bool: which entries of z and of g(z) are real, not padding."""
    var = jnp.concatenate([jnp.repeat(lay.slot_valid, 3), jnp.repeat(lay.hold_valid, 2)])
    con = jnp.concatenate([jnp.repeat(lay.slot_valid, 4), lay.slot_valid])
    return var, con


def encode(guess: Guess, problem: Problem, lay: Layout):
    """Paper variables → free variables (forces at slots, footholds at stance starts)."""
    T = problem.dt.shape[0]
    u = guess.U.reshape(T, 4, 2, 3)
    f = u[lay.slot_stage, lay.slot_foot, 1, :] / force_scale(problem)
    xy = guess.X[lay.hold_stage, :2] + u[lay.hold_stage, lay.hold_foot, 0, :2]
    return jnp.concatenate([jnp.where(lay.slot_valid[:, None], f, 0.0).reshape(-1),
                            jnp.where(lay.hold_valid[:, None], xy, 0.0).reshape(-1)])


def by_row_kind(friction, reach, slots: int, dtype):
    """(5·slots,) ``friction`` on the 4·slots friction rows (24), then ``reach`` on the slots reach rows (23)."""
    return jnp.concatenate([jnp.full(4 * slots, friction, dtype), jnp.full(slots, reach, dtype)])


def row_units(fs, slots: int):
    """(5·slots,) factor from the scaled constraint rows to SI units: friction rows are in units of f_s."""
    return by_row_kind(fs, 1.0, slots, fs.dtype)
