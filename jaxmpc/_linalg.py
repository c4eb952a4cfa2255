"""Dense Cholesky factorisation and solves that batch safely.

Why not plain ``jnp.linalg.cholesky`` under ``vmap``: on the CPU, batched
LAPACK calls run through a parallel batch map on XLA's thread pool, and inside
a vmapped ``lax.while_loop`` (our batched solver) that deadlocked (jax 0.10.2,
batch ≥ 32, seen repeatedly).  So :func:`factor` and :func:`solve` carry a
``custom_vmap`` rule: a single problem uses LAPACK (fastest for one matrix),
a batch uses the blocked algorithm below, written in matmuls and elementwise
operations only, which batches as ordinary XLA code.  Either way a matrix
that is not positive definite shows up as NaN in the factor (the caller
checks), never as an error.

The deadlock needs two batched LAPACK calls in flight at once (both compute
threads inside the batched kernel, each waiting for sub-tasks queued on the
other): the exact and Gauss–Newton factorisations of the branched iteration,
whose two ``lax.cond`` branches vmap runs side by side.  One batched call
at a time does not hang (a single Cholesky per iteration ran on the same
jax).  So :func:`stacked_factor` and :func:`stacked_solve` keep LAPACK under
vmap for a caller that stacks what it factorises into one call and whose
solves depend on that call and on each other (the branch-free iteration: its
exact and Gauss–Newton matrices are one ``(2, n, n)`` stack, the end-game
blend's a later call ordered after their solves).

Two CPU kernel choices sit here too (``benchmarks/kernels.py``):
:func:`transposed_product` for ``aᵀ b`` and :func:`lapack_cholesky`, LAPACK
on the transposed (row-major) matrix and without ``jnp.linalg.cholesky``'s
symmetrising pass.

Blocked algorithm: left-looking with a static block size; each diagonal block
is factorised column by column and its inverse kept, the panel below it is a
matmul with that inverse, and the solves reuse the stored inverses.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax
from jax.custom_batching import custom_vmap

from jaxmpc._batching import broadcast_unbatched

__all__ = ["CholeskyFactor", "cholesky", "cho_solve", "factor", "factorised", "lapack_cho_solve", "lapack_cholesky",
           "solve", "stacked_factor", "stacked_solve", "transposed_product"]

_BLOCK = 8


class CholeskyFactor(NamedTuple):
    """``M = L Lᵀ`` with the inverses of L's diagonal blocks.

    Attributes:
        L: (n, n) lower-triangular factor (NaN if M is not positive definite).
        inv_diag: (n_blocks, b, b) inverses of the diagonal blocks of L.
    """

    L: jnp.ndarray
    inv_diag: jnp.ndarray


def transposed_product(a, b):
    """``aᵀ b`` for (k, n) ``a`` and (k, m) ``b``, with ``aᵀ`` first copied to an (n, k) array.

    Written as ``a.T @ b`` XLA folds the transpose into the product, which then
    contracts the leading axis of both operands; its CPU backend runs that form
    through a generic kernel, not the fast matmul it uses for ``(n, k) @ (k, m)``
    (also batched, under vmap).  The barrier keeps the copy: it costs n·k moves
    against the product's 2·n·k·m operations (``benchmarks/kernels.py`` times
    the iteration without it).
    """
    return lax.optimization_barrier(a.T) @ b


def _small_cholesky(A):
    """Unblocked Cholesky of a small (b, b) block and the inverse of its factor."""
    b = A.shape[0]
    L = jnp.zeros_like(A)
    for j in range(b):
        d = jnp.sqrt(A[j, j] - jnp.dot(L[j, :j], L[j, :j]))
        col = (A[j + 1:, j] - L[j + 1:, :j] @ L[j, :j]) / d
        L = L.at[j, j].set(d).at[j + 1:, j].set(col)
    # Inverse of the triangular factor by forward substitution on the identity.
    inv = jnp.zeros_like(A)
    for j in range(b):
        row = (jnp.eye(b, dtype=A.dtype)[j] - L[j, :j] @ inv[:j]) / L[j, j]
        inv = inv.at[j].set(row)
    return L, inv


def cholesky(M, block: int = _BLOCK) -> CholeskyFactor:
    """Factorise a symmetric positive-definite (n, n) matrix (n padded to a multiple of ``block``)."""
    n = M.shape[0]
    nb = -(-n // block)
    size = nb * block
    if size != n:  # pad with an identity block: factor unchanged on the leading n × n
        M = jnp.block([[M, jnp.zeros((n, size - n), M.dtype)],
                       [jnp.zeros((size - n, n), M.dtype), jnp.eye(size - n, dtype=M.dtype)]])
    L = jnp.zeros_like(M)
    invs = []
    for k in range(nb):
        lo, hi = k * block, (k + 1) * block
        left = L[lo:, :lo]  # (size - lo, lo) already computed columns
        panel = M[lo:, lo:hi] - left @ L[lo:hi, :lo].T
        L11, inv = _small_cholesky(panel[:block])
        L = L.at[lo:hi, lo:hi].set(L11)
        if hi < size:
            L = L.at[hi:, lo:hi].set(panel[block:] @ inv.T)
        invs.append(inv)
    return CholeskyFactor(L=L[:n, :n] if size != n else L, inv_diag=jnp.stack(invs))


def cho_solve(factor: CholeskyFactor, rhs):
    """Solve ``M x = rhs`` for (n,) ``rhs`` with a :class:`CholeskyFactor` of M."""
    L, invs = factor
    n = L.shape[0]
    nb, block = invs.shape[0], invs.shape[1]
    size = nb * block
    if size != n:
        L = jnp.block([[L, jnp.zeros((n, size - n), L.dtype)],
                       [jnp.zeros((size - n, n), L.dtype), jnp.eye(size - n, dtype=L.dtype)]])
        rhs = jnp.concatenate([rhs, jnp.zeros(size - n, rhs.dtype)])
    y = jnp.zeros_like(rhs)
    for k in range(nb):  # forward: L y = rhs
        lo, hi = k * block, (k + 1) * block
        y = y.at[lo:hi].set(invs[k] @ (rhs[lo:hi] - L[lo:hi, :lo] @ y[:lo]))
    x = jnp.zeros_like(rhs)
    for k in reversed(range(nb)):  # backward: Lᵀ x = y
        lo, hi = k * block, (k + 1) * block
        x = x.at[lo:hi].set(invs[k].T @ (y[lo:hi] - L[hi:, lo:hi].T @ x[hi:]))
    return x[:n]


def lapack_cholesky(M):
    """LAPACK's lower Cholesky factor of symmetric (..., n, n) ``M``, read from its upper triangle (NaN where
    not positive definite).

    The factor of ``Mᵀ``, which for a symmetric ``M`` is M's: LAPACK takes its
    operand column-major, and the column-major ``Mᵀ`` is M's own row-major
    storage, so XLA copies nothing and keeps the row-major layout in the
    fusions that form M (given ``M``, it writes those column-major, and every
    one of them then reads its row-major inputs across the grain).  Without
    ``jnp.linalg.cholesky``'s symmetrising pass, ``(M + Mᵀ)/2``: the Newton
    matrices are symmetric by construction up to round-off, and LAPACK reads
    one triangle anyway (``benchmarks/kernels.py``).
    """
    return lax.linalg.cholesky(jnp.swapaxes(M, -1, -2), symmetrize_input=False)


def factorised(fac: CholeskyFactor):
    """Whether the factorisation succeeded (per matrix of a stack): the factor's last diagonal entry is finite.

    Where M is not positive definite LAPACK's factor is NaN throughout, and the
    blocked one from the failing pivot on, which every later diagonal entry
    depends on.  One element, not a reduction over the matrix (an iteration
    runs several of these checks).
    """
    return jnp.isfinite(fac.L[..., -1, -1])


def lapack_cho_solve(L, rhs):
    """Solve ``L Lᵀ x = rhs`` (``rhs`` (..., n)) with LAPACK's triangular solves, given the factor L.

    The solves take ``U = Lᵀ`` (``L y = rhs`` as ``Uᵀ y = rhs``, then ``U x =
    y``): LAPACK reads its operand column-major, and the column-major U is L's
    own row-major storage, so XLA copies nothing (``jax.scipy.linalg.cho_solve``
    on L first copies it to column-major, once per direction).
    """
    U = jnp.swapaxes(L, -1, -2)
    y = lax.linalg.triangular_solve(U, rhs[..., None], left_side=True, lower=False, transpose_a=True)
    return lax.linalg.triangular_solve(U, y, left_side=True, lower=False)[..., 0]


def _lapack_factor(M, block: int = _BLOCK) -> CholeskyFactor:
    n = M.shape[0]
    nb = -(-n // block)
    L = lapack_cholesky(M)
    # Same layout as the blocked factor; the LAPACK solve ignores the inverses.
    return CholeskyFactor(L=L, inv_diag=jnp.zeros((nb, block, block), M.dtype))


def _lapack_batches_safely() -> bool:
    """Whether a lone batched LAPACK call cannot meet another one: this process has one CPU device.

    With several (``--xla_force_host_platform_device_count``) every device runs its
    share at once, and batched LAPACK deadlocked there even one call per iteration.
    """
    return jax.default_backend() != "cpu" or jax.local_device_count() == 1


def stacked_factor(M) -> CholeskyFactor:
    """Cholesky of (..., n, n) SPD matrices in one LAPACK call, also under vmap (NaN where not positive definite).

    Safe in a vmapped loop when it is the one batched LAPACK call in flight: the
    caller stacks everything it factorises into this call (module docstring).
    With several CPU devices in the process it falls back to :func:`cholesky`.
    """
    if _lapack_batches_safely():
        return CholeskyFactor(L=lapack_cholesky(M), inv_diag=jnp.zeros(M.shape[:-2] + (0,), M.dtype))
    lead, n = M.shape[:-2], M.shape[-1]
    fac = jax.vmap(cholesky)(M.reshape((-1, n, n)))
    return jax.tree_util.tree_map(lambda a: a.reshape(lead + a.shape[1:]), fac)


def stacked_solve(fac: CholeskyFactor, rhs):
    """Solve ``M x = rhs`` (n,) with a factor of :func:`stacked_factor` (the same rule)."""
    if fac.inv_diag.shape[-1] == 0:
        return lapack_cho_solve(fac.L, rhs)
    return cho_solve(fac, rhs)


@custom_vmap
def factor(M) -> CholeskyFactor:
    """Cholesky factor of an (n, n) SPD matrix: LAPACK alone, blocked under vmap."""
    return _lapack_factor(M)


@factor.def_vmap
def _factor_vmap(axis_size, in_batched, M):
    del axis_size, in_batched
    out = jax.vmap(cholesky)(M)
    return out, CholeskyFactor(True, True)


@custom_vmap
def solve(fac: CholeskyFactor, rhs):
    """Solve ``M x = rhs`` with :func:`factor`'s result: LAPACK alone, blocked under vmap."""
    return lapack_cho_solve(fac.L, rhs)


@solve.def_vmap
def _solve_vmap(axis_size, in_batched, fac, rhs):
    fac_b, rhs_b = in_batched
    fac, rhs = broadcast_unbatched(axis_size, (fac, rhs), (fac_b, rhs_b))
    if not fac_b.inv_diag:  # factorised outside the batch: rebuild the blocked factor
        fac = jax.vmap(cholesky)(jnp.einsum("bij,bkj->bik", fac.L, fac.L))
    return jax.vmap(cho_solve)(fac, rhs), True
