"""The batching-safe Cholesky of jaxmpc/_linalg.py against numpy/scipy.

Checked directly (the solver tests only see it through whole solves): the
blocked factor and solve against LAPACK on random SPD matrices, sizes that are
and are not a multiple of the block; :func:`factor`/:func:`solve` under vmap
(blocked path) against the single call (LAPACK path), including a factor made
outside the batch; the branch-free iteration's stacked pair (one LAPACK call,
or the blocked fallback) under vmap; NaN, not an error, for a matrix that
is not positive definite; the LAPACK factor reading the upper triangle, and the
transposed product.

Tolerances:
    FACTOR_RTOL: the test matrices are A Aᵀ + n·I (condition number ≤ ~5), so
        two Cholesky orderings agree to a few ulps of ‖L‖ (measured ≤ 2e-15);
        1e-12 leaves three orders of margin for the summation order while
        still failing on any wrong entry.
    SOLVE_RTOL: the same for x = M⁻¹ b, normwise (measured ≤ 1e-15).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

from jaxmpc import _linalg

FACTOR_RTOL = 1e-12
SOLVE_RTOL = 1e-12
BLOCK = _linalg._BLOCK
SIZES = [1, 5, BLOCK, 13, 3 * BLOCK, 30]  # below, at, between and at multiples of the block


def _spd(n, seed):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, n))
    return A @ A.T + n * np.eye(n), rng.normal(size=n)


def _close(a, b, rtol):
    a, b = np.asarray(a), np.asarray(b)
    assert a.shape == b.shape
    err = np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300)
    assert err <= rtol, err


@pytest.fixture(scope="module")
def blocked():
    # jit once per shape: the Python loops of the blocked algorithm unroll at trace time.
    return jax.jit(_linalg.cholesky), jax.jit(_linalg.cho_solve)


@pytest.mark.parametrize("n", SIZES)
def test_blocked_cholesky_equals_lapack(n, blocked):
    chol, cho_solve = blocked
    M, b = _spd(n, n)
    fac = chol(jnp.asarray(M))
    L = np.asarray(fac.L)
    assert L.shape == (n, n) and fac.inv_diag.shape == (-(-n // BLOCK), BLOCK, BLOCK)
    assert np.all(np.triu(L, 1) == 0.0)
    _close(L, np.linalg.cholesky(M), FACTOR_RTOL)
    _close(L @ L.T, M, FACTOR_RTOL)
    # The stored inverses are those of L's diagonal blocks (padded with the identity).
    size = fac.inv_diag.shape[0] * BLOCK
    Lp = np.eye(size)
    Lp[:n, :n] = L
    for k in range(fac.inv_diag.shape[0]):
        s = slice(k * BLOCK, (k + 1) * BLOCK)
        _close(np.asarray(fac.inv_diag[k]) @ Lp[s, s], np.eye(BLOCK), FACTOR_RTOL)
    x = cho_solve(fac, jnp.asarray(b))
    _close(x, scipy.linalg.cho_solve((np.linalg.cholesky(M), True), b), SOLVE_RTOL)
    _close(M @ np.asarray(x), b, SOLVE_RTOL)


def test_factor_and_solve_under_vmap_equal_single_calls():
    n, batch = 13, 3
    Ms, bs = zip(*(_spd(n, 100 + k) for k in range(batch)))
    Ms, bs = jnp.asarray(np.stack(Ms)), jnp.asarray(np.stack(bs))
    single = jax.jit(lambda M, b: _linalg.solve(_linalg.factor(M), b))
    batched = jax.jit(jax.vmap(lambda M, b: (_linalg.factor(M), _linalg.solve(_linalg.factor(M), b))))
    facs, xs = batched(Ms, bs)
    assert np.any(np.asarray(facs.inv_diag) != 0)  # the vmap rule ran the blocked algorithm
    for k in range(batch):
        ref = np.linalg.solve(np.asarray(Ms[k]), np.asarray(bs[k]))
        _close(single(Ms[k], bs[k]), ref, SOLVE_RTOL)
        _close(xs[k], ref, SOLVE_RTOL)
        _close(facs.L[k], np.linalg.cholesky(np.asarray(Ms[k])), FACTOR_RTOL)
        assert np.all(np.asarray(_linalg.factor(Ms[k]).inv_diag) == 0)  # alone: LAPACK, no inverses
    # One factor made outside the batch, many right-hand sides: the solve rebuilds the blocked factor.
    fac0 = _linalg.factor(Ms[0])
    xs0 = jax.jit(jax.vmap(_linalg.solve, in_axes=(None, 0)))(fac0, bs)
    for k in range(batch):
        _close(xs0[k], np.linalg.solve(np.asarray(Ms[0]), np.asarray(bs[k])), SOLVE_RTOL)
    # A batched factor and one shared right-hand side.
    xs1 = jax.jit(jax.vmap(lambda M, b: _linalg.solve(_linalg.factor(M), b), in_axes=(0, None)))(Ms, bs[0])
    for k in range(batch):
        _close(xs1[k], np.linalg.solve(np.asarray(Ms[k]), np.asarray(bs[0])), SOLVE_RTOL)


def test_not_positive_definite_gives_nan_not_an_error(blocked):
    chol, _ = blocked
    n = 13
    M, _ = _spd(n, 3)
    w, V = np.linalg.eigh(M)
    bad = (V * np.where(np.arange(n) == 0, -1.0, w)) @ V.T  # one negative eigenvalue, symmetric
    assert np.linalg.eigvalsh(bad)[0] < 0
    assert np.any(np.isnan(np.asarray(chol(jnp.asarray(bad)).L)))
    assert np.any(np.isnan(np.asarray(_linalg.factor(jnp.asarray(bad)).L)))  # LAPACK path
    # Under vmap only the bad member is NaN; its neighbours are untouched.
    facs = jax.jit(jax.vmap(_linalg.factor))(jnp.asarray(np.stack([M, bad, M])))
    L = np.asarray(facs.L)
    assert np.any(np.isnan(L[1]))
    assert np.all(np.isfinite(L[0])) and np.array_equal(L[0], L[2])
    _close(L[0], np.linalg.cholesky(M), FACTOR_RTOL)


@pytest.mark.parametrize("lapack", [True, False], ids=["one LAPACK call", "several CPU devices: blocked"])
def test_stacked_factor_and_solve_under_vmap(lapack, monkeypatch):
    """A stack of matrices per member (the branch-free iteration factorises three so), here (2, n, n),
    vmapped over members, one factor call; one matrix not positive definite, so NaN there only."""
    monkeypatch.setattr(_linalg, "_lapack_batches_safely", lambda: lapack)
    n, batch = 13, 3
    Ms, bs = zip(*(_spd(n, 200 + k) for k in range(batch)))
    w, V = np.linalg.eigh(Ms[0])
    bad = (V * np.where(np.arange(n) == 0, -1.0, w)) @ V.T
    pairs = jnp.asarray(np.stack([np.stack([M, M if k else bad]) for k, M in enumerate(Ms)]))  # (batch, 2, n, n)

    def member(pair, b):
        fac = _linalg.stacked_factor(pair)
        return fac, jax.vmap(lambda f: _linalg.stacked_solve(f, b))(fac)

    facs, xs = jax.jit(jax.vmap(member))(pairs, jnp.asarray(np.stack(bs)))
    assert (facs.inv_diag.shape[-1] == 0) == lapack
    assert np.any(np.isnan(np.asarray(facs.L[0, 1]))) and np.all(np.isnan(np.asarray(xs[0, 1])))
    for k in range(batch):
        for j in range(2):
            if k == 0 and j == 1:
                continue
            ref = np.asarray(pairs[k, j])
            _close(facs.L[k, j], np.linalg.cholesky(ref), FACTOR_RTOL)
            _close(xs[k, j], np.linalg.solve(ref, bs[k]), SOLVE_RTOL)


def test_lapack_cholesky_reads_the_upper_triangle_only():
    """What the factorisations use: the upper triangle decides (the lower one is not symmetrised in), the factor
    is LAPACK's lower one, and a matrix that is not positive definite gives NaN."""
    n = 13
    M, _ = _spd(n, 5)
    junk = np.triu(M) + np.tril(np.full((n, n), 1e6), -1)  # garbage below the diagonal
    _close(_linalg.lapack_cholesky(jnp.asarray(junk)), np.linalg.cholesky(M), FACTOR_RTOL)
    w, V = np.linalg.eigh(M)
    bad = (V * np.where(np.arange(n) == 0, -1.0, w)) @ V.T
    assert np.any(np.isnan(np.asarray(_linalg.lapack_cholesky(jnp.asarray(bad)))))
    L = jax.jit(jax.vmap(_linalg.lapack_cholesky))(jnp.asarray(np.stack([junk, bad])))
    _close(L[0], np.linalg.cholesky(M), FACTOR_RTOL)
    assert np.any(np.isnan(np.asarray(L[1])))


def test_transposed_product_equals_numpy_and_differentiates():
    """``transposed_product(a, b) = aᵀ b``, alone, under vmap and in its derivative (against numpy's product and
    the derivative written out)."""
    rng = np.random.default_rng(9)
    a, b = rng.normal(size=(2, 7, 5)), rng.normal(size=(2, 7, 4))
    _close(_linalg.transposed_product(jnp.asarray(a[0]), jnp.asarray(b[0])), a[0].T @ b[0], 1e-14)
    _close(jax.jit(jax.vmap(_linalg.transposed_product))(jnp.asarray(a), jnp.asarray(b)),
           np.einsum("bkn,bkm->bnm", a, b), 1e-14)
    c = rng.normal(size=(5, 4))
    # d/da Σ c ⊙ (aᵀ b) = b cᵀ
    grad = jax.grad(lambda x: jnp.sum(jnp.asarray(c) * _linalg.transposed_product(x, jnp.asarray(b[0]))))(
        jnp.asarray(a[0]))
    _close(grad, b[0] @ c.T, 1e-14)
