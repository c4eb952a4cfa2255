"""The interior point's stopping tests against the external KKT check (``benchmarks/kkt.py``).

The benchmarks judge every solver's solutions by one check in the paper's
variables: least-squares multipliers on the rows within 1e-4 of their bound,
stationarity scaled as ``SolverOptions.tol_stationarity``.  A perturbed trot
problem of the convergence study ("(e)" in ``benchmarks/RESULTS.md``) stopped
with its average complementarity below the tolerance while one row just
outside the active set kept a multiplier of about 1e-2: the solver reported
SUCCESS, and the external check read a stationarity of 3.5e-6.  The test on
each row's complementarity (``_ROW_COMPLEMENTARITY``) takes one more
iteration there.

Tolerances: the external check's own (``kkt.VIOL_TOL``, ``kkt.STAT_TOL``,
both 1e-6).  Measured: 1.5e-8 stationarity with the row test, 3.5e-6 without.
"""

import pathlib
import sys

import jax
import numpy as np
import pytest

import jaxmpc
from jaxmpc import _stopping

from helpers import solve_traced_afresh

ROOT = pathlib.Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # benchmarks/ is a source folder, not an installed package
    sys.path.insert(0, str(ROOT))


def _problem():
    # Problem 220 of the trot convergence study (benchmarks/solve.py, sec_convergence's draw).
    return jaxmpc.scenario_problem("trot", 2.339291695486833, -1.0217291201793333, 1, seed=20220,
                                   n_phases=2, divisions=4)


def test_a_converged_solve_passes_the_external_kkt_check(monkeypatch):
    kkt = pytest.importorskip("benchmarks.kkt")
    p = _problem()
    sol = solve_traced_afresh(p)
    assert int(sol.status) == jaxmpc.Status.SUCCESS
    check = kkt.check(jax.tree_util.tree_map(np.asarray, p), np.asarray(sol.X), np.asarray(sol.U))
    assert check.converged, (check.violation, check.stationarity)
    # With the average complementarity alone the same solve stops one iteration earlier, reports
    # SUCCESS, and fails the external check.
    monkeypatch.setattr(_stopping, "_ROW_COMPLEMENTARITY", float("inf"))
    early = solve_traced_afresh(p)
    assert int(early.status) == jaxmpc.Status.SUCCESS
    assert int(early.iterations) < int(sol.iterations)
    loose = kkt.check(jax.tree_util.tree_map(np.asarray, p), np.asarray(early.X), np.asarray(early.U))
    assert not loose.converged, (loose.violation, loose.stationarity)
