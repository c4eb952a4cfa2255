"""The interior point's end game (``jaxmpc._interior_point``, ``_ENDGAME_THETA``) on a problem where it matters.

A perturbed bound problem of the convergence study whose iterates, with the
plain damped Gauss–Newton fallback, slide along a valley of negative
curvature at full steps (the barrier already at its floor, ∇²L not positive
definite) until the iteration cap.  With the end-game blend the solver
converges, to the optimum IPOPT finds (the independent peer of
``benchmarks/peers.py``).

Tolerances:
    OBJ_RTOL: both solvers stop at tolerances 1e-6 on a cost of ~5e3; their
        objectives agreed to 1.2e-8 relative (measured: jaxmpc 26 iterations,
        IPOPT 16), 1e-6 leaves margin for either's stopping point while
        failing on another local optimum; the crawling iterate ends 1.6e-3
        above at the cap of 50.
"""

import pathlib
import sys

import jax
import numpy as np
import pytest

import jaxmpc
from jaxmpc import _interior_point

ROOT = pathlib.Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # benchmarks/ is a source folder, not an installed package
    sys.path.insert(0, str(ROOT))

OBJ_RTOL = 1e-6


def _problem():
    # The study's problem 84 of seed 5000 (benchmarks/solve.py's make_problems draw).
    return jaxmpc.scenario_problem("bound", 1.162774215455675, -0.9048273731449115, 0, seed=5084,
                                   n_phases=2, divisions=4)


def _solve(problem, options):
    # A fresh jit per call: the module constant is read when the solver is traced.
    return jax.jit(lambda p: jaxmpc.solve(p, options))(problem)


def test_end_game_blend_converges_where_gauss_newton_crawls(monkeypatch):
    peers = pytest.importorskip("benchmarks.peers")
    p = _problem()
    slots, holds = jaxmpc.required_sizes(p)
    options = jaxmpc.SolverOptions(max_slots=slots, max_footholds=holds)
    sol = _solve(p, options)
    assert int(sol.status) == jaxmpc.Status.SUCCESS, (int(sol.status), int(sol.iterations))
    ref = peers.solve_ipopt(jax.tree_util.tree_map(np.asarray, p))
    assert ref.success
    np.testing.assert_allclose(float(sol.objective), ref.objective, rtol=OBJ_RTOL)
    # Without the end game (the fallback always Gauss–Newton) the same problem reaches the cap.
    monkeypatch.setattr(_interior_point, "_ENDGAME_COMPLEMENTARITY", -1.0)
    crawl = _solve(p, options)
    assert int(crawl.status) == jaxmpc.Status.MAX_ITERATIONS
    assert float(crawl.objective) > ref.objective * (1 + 100 * OBJ_RTOL)
