"""Outputs a refactoring must not change: solver results, a solution gradient, a closed loop.

``data/regression.npz`` was written by ``data/make_regression.py --write``
(public API only) before the solver and closed-loop modules were split; run
``python tests/data/make_regression.py --compare`` to see whether the code
reproduces it bit for bit on this machine.

Tolerances: iteration counts and statuses must be equal; floating-point
outputs agree to ``RTOL`` relative (and ``ATOL`` absolute for entries near
zero).  On the machine that wrote the file, with XLA's default compile
settings, the comparison is exact; the suite's settings (tests/conftest.py)
and another CPU (different vector widths) reorder operations, which moves
results by round-off, as vmap does (tests/test_closed_loop.py BATCH_TOL: ~1e-13
measured, bound 1e-9).
"""

import numpy as np
import pytest

from data import make_regression

RTOL = 1e-9
ATOL = 1e-9


@pytest.fixture(scope="module")
def recorded():
    with np.load(make_regression.PATH, allow_pickle=False) as ref:
        return {k: ref[k] for k in ref.files}


def _check(recorded, values, prefix):
    keys = sorted(k for k in recorded if k.startswith(prefix))
    assert keys, f"no recorded outputs under {prefix!r}"
    assert sorted(k for k in values if k.startswith(prefix)) == keys
    for k in keys:
        a, b = recorded[k], values[k]
        assert a.shape == b.shape and a.dtype == b.dtype, k
        if a.dtype.kind in "biu":
            np.testing.assert_array_equal(b, a, err_msg=k)
        else:
            np.testing.assert_allclose(b, a, rtol=RTOL, atol=ATOL, err_msg=k)


def test_solver_outputs_unchanged(recorded):
    _check(recorded, make_regression._solver_outputs(), "solve/")


def test_solution_gradient_unchanged(recorded):
    _check(recorded, make_regression._gradient_outputs(), "grad/")


def test_closed_loop_unchanged(recorded):
    _check(recorded, make_regression._closed_loop_outputs(), "loop/")
