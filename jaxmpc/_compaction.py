"""A batch of interior-point solves in a fixed number of slots, refilled from a queue as members converge.

A vmapped ``while_loop`` runs every member for as many iterations as the
slowest one: one member at the iteration cap makes the whole batch pay the
cap (``benchmarks/batched.py`` measures it).  Here the batch runs ``W`` members at a time in lock
step, ``every`` iterations per round; after each round the members that
stopped hand their final iterate to the results and their slots take the next
problems of the queue.  So a member costs about its own iteration count
(rounded up to ``every``), and the slowest member holds one slot, not the
batch.

Each member's iterates depend only on its own data (the iteration is masked
per member and nothing is reduced across the batch), so its result does not
depend on the batch it ran in, on its place in the queue or on its slot: bit
for bit while it runs in lock step at one width (``tests/test_solver.py``).
The members that finish one at a time run the branched iteration unbatched,
which takes the same decisions on the same numbers; there the result can
differ from a lock-step one by round-off.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

from jaxmpc._batching import select_members
from jaxmpc._interior_point import State, initial_state, iteration, proximal_weights
from jaxmpc._solver_types import SolverOptions

__all__ = ["EVERY", "run_queue"]

#: Iterations per round between refills: a member that stops mid-round idles for the rest of it
#: (half a round on average), and each refill costs a gather, a scatter and the new members'
#: starting points, so rounds are short but not one iteration.
EVERY = 2
# The lock-step rounds end once at most width // _TAIL_FRACTION slots are busy and the queue is empty.
_TAIL_FRACTION = 8


def _take(tree, index):
    return jax.tree_util.tree_map(lambda a: a[index], tree)


def run_queue(z0, problem, lay, options: SolverOptions, slots: int, active=None, every: int = EVERY,
              lam0=None) -> State:
    """:func:`jaxmpc._interior_point.run` for a batch (leading axis N of every argument), ``slots`` at a time.

    Args:
        z0, problem, lay: batched starting points, problems and layouts.
        options: :class:`SolverOptions` (static).
        slots: members solved in lock step (≤ N).
        active: optional (N,) bool; an inactive member is never solved and
            gets its starting state (done, status ``MAX_ITERATIONS``, 0 iterations).
        every: iterations per round.
        lam0: optional batched warm multipliers (:func:`jaxmpc._interior_point.initial_state`).

    Returns:
        The final :class:`State` of every member (leading axis N).
    """
    n = z0.shape[0]
    width = max(1, min(int(slots), n))
    max_iter = options.max_iterations
    start = jax.vmap(initial_state)(z0, problem, lay, lam0)
    prox = jax.vmap(proximal_weights)(problem, lay)
    if active is None:
        order, n_active = jnp.arange(n, dtype=jnp.int32), jnp.asarray(n, jnp.int32)
    else:
        # Active members first (stable): the queue visits positions 0 .. n_active − 1 of ``order``.
        order = jnp.argsort(~active, stable=True).astype(jnp.int32)
        n_active = jnp.sum(active).astype(jnp.int32)
        start = start._replace(done=start.done | ~active)
    results = start

    def member(pos):
        return order[jnp.clip(pos, 0, n - 1)]

    pos0 = jnp.arange(width, dtype=jnp.int32)
    pos0 = jnp.where(pos0 < n_active, pos0, n)  # position n: an empty slot
    slot_state = _take(start, member(pos0))
    slot_state = slot_state._replace(done=slot_state.done | (pos0 >= n))

    # Vmapped, the iteration is the branch-free one; a lone member (finish_one) takes the branched one.
    body = iteration(options, max_iter)

    def iterate(_, carry):
        st, p, l, pr = carry
        return jax.vmap(body)(st, p, l, pr), p, l, pr

    def one_round(carry):
        pos, st, res, nxt = carry
        idx = member(pos)
        st, _, _, _ = lax.fori_loop(0, every, iterate, (st, _take(problem, idx), _take(lay, idx), _take(prox, idx)))
        finished = st.done & (pos < n)
        res = jax.tree_util.tree_map(lambda r, a: r.at[jnp.where(finished, idx, n)].set(a, mode="drop"), res, st)
        # Finished slots take the next positions of the queue, in slot order.
        new_pos = jnp.where(finished, nxt + jnp.cumsum(finished, dtype=jnp.int32) - 1, pos)
        new_pos = jnp.where(new_pos < n_active, new_pos, jnp.where(finished, n, new_pos)).astype(jnp.int32)
        refill = finished & (new_pos < n)
        fresh = _take(start, member(new_pos))
        st = select_members(refill, fresh, st)
        return new_pos, st, res, nxt + jnp.sum(refill).astype(jnp.int32)

    # Lock step while the queue lasts and more than ``tail`` slots are busy; the last few
    # members then finish one at a time (an unbatched loop stops at its own iteration
    # count), so the slowest member does not keep ``width`` slots computing.
    tail = width // _TAIL_FRACTION

    def lock_step(c):
        pos, st, _, nxt = c
        return (nxt < n_active) | (jnp.sum((pos < n) & ~st.done) > tail)

    carry = (pos0, slot_state, results, jnp.minimum(jnp.asarray(width, jnp.int32), n_active))
    pos, slot_state, results, _ = lax.while_loop(lock_step, one_round, carry)

    def finish_one(j, res):
        st = _take(slot_state, j)
        idx = member(pos[j])
        p, ll, xx = _take(problem, idx), _take(lay, idx), _take(prox, idx)
        st = lax.while_loop(lambda s: ~s.done, lambda s: body(s, p, ll, xx), st)
        return jax.tree_util.tree_map(lambda r, a: r.at[jnp.where(pos[j] < n, idx, n)].set(a, mode="drop"), res, st)

    return lax.fori_loop(0, width, finish_one, results)
