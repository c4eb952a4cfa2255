"""Running a solver over a batch: members in lock step (vmapped) or one after another.

On the CPU XLA runs batched small operations at a low fraction of peak and a
vmapped ``while_loop`` runs every member for as many iterations as its
slowest one; on an accelerator the batch is the parallelism.  Shared by the
solver's and the closed loop's batched entry points.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

__all__ = ["QUEUE_SLOTS", "Queue", "batch_chunk", "broadcast_unbatched", "map_batch", "select_members"]

#: Members iterated in lock step by ``chunk="queue"`` (:mod:`jaxmpc._compaction`).  On the CPU a
#: lock-step iteration costs less per member at a few members than at 64, whose (64, n, n)
#: intermediates leave the caches (``benchmarks/batched.py``: the iteration per member at this
#: width and at 64; the queue's throughput).
QUEUE_SLOTS = 8


class Queue(NamedTuple):
    """A resolved ``chunk="queue"``: ``slots`` members in lock step, refilled from the batch as they converge."""

    slots: int


def broadcast_unbatched(axis_size: int, tree, batched):
    """``tree`` with every leaf that ``batched`` (the same structure of bools) marks unbatched broadcast to a
    leading ``axis_size`` axis: a ``custom_vmap`` rule's arguments made one batch."""
    return jax.tree_util.tree_map(lambda x, b: x if b else jnp.broadcast_to(x, (axis_size,) + jnp.shape(x)),
                                  tree, batched)


def batch_chunk(chunk, batch_size: int) -> int:
    """Resolve a ``chunk`` argument: how many batch members run in lock step (vmapped).

    ``"queue"`` resolves to a :class:`Queue`: ``QUEUE_SLOTS`` members in lock
    step, each slot refilled from the batch when its member stops
    (:mod:`jaxmpc._compaction`), so that no member waits for the slowest.

    ``"auto"`` is 1 on the CPU and the whole batch on an accelerator.  On the
    CPU the problems are small, XLA runs batched small operations at a low
    fraction of peak, and a vmapped ``while_loop`` runs every member for as
    many iterations as its slowest one; one member at a time (``lax.map``)
    lets each stop at its own iteration count, which is the faster of the two
    on the CPU today (``benchmarks/RESULTS.md``, solver benchmark §(b)).  On a
    GPU the batch is the parallelism, so it is vmapped whole.
    """
    if chunk == "queue":
        return Queue(max(1, min(QUEUE_SLOTS, int(batch_size))))
    if chunk == "auto":
        return 1 if jax.default_backend() == "cpu" else max(int(batch_size), 1)
    if chunk is None:
        return max(int(batch_size), 1)
    if isinstance(chunk, bool) or not isinstance(chunk, (int, np.integer)) or chunk < 1:
        raise ValueError("chunk must be a positive integer, None (vmap the whole batch), 'queue' or 'auto', "
                         f"got {chunk!r}")
    return int(chunk)


def map_batch(fn, xs, chunk: int):
    """``fn`` over the leading axis of the pytree ``xs``: ``chunk`` members at a time vmapped, chunks in sequence."""
    size = jax.tree_util.tree_leaves(xs)[0].shape[0]
    if chunk >= size and chunk > 1:
        return jax.vmap(fn)(xs)
    return lax.map(fn, xs, batch_size=None if chunk == 1 else chunk)


def select_members(mask, a, b):
    """Member by member (leading axis) of two pytrees of batches: ``a`` where ``mask`` holds, else ``b``."""
    return jax.tree_util.tree_map(lambda x, y: jnp.where(mask.reshape((-1,) + (1,) * (x.ndim - 1)), x, y), a, b)
