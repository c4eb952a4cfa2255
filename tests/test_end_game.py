"""The interior point's end game (``jaxmpc._interior_point``, ``_ENDGAME_THETA``) on a problem where it matters.

A perturbed bound problem of the convergence study whose iterates, with the
plain damped Gauss–Newton fallback, slide along a valley of negative
curvature at full steps (the barrier already at its floor, ∇²L not positive
definite) until the iteration cap.  With the end-game blend the solver
converges, to the optimum IPOPT finds (the independent peer of
``benchmarks/peers.py``).

A second bound problem of the study (seed 20602) where the blend, barely
positive definite, gives directions that can move ~1e-7 of the way: with
those taken the iterates alternate such steps with recoveries until the cap;
with the step test (``_BLEND_MIN_STEP``: Gauss–Newton instead) the solver
converges to IPOPT's optimum.

Tolerances:
    OBJ_RTOL: both solvers stop at tolerances 1e-6 on a cost of ~5e3; their
        objectives agreed to 1.2e-8 relative (measured: jaxmpc 26 iterations,
        IPOPT 16), 1e-6 leaves margin for either's stopping point while
        failing on another local optimum; the crawling iterate ends 1.6e-3
        above at the cap of 50. Seed 20602: 4.7e-8 apart (jaxmpc 29
        iterations with the step test, IPOPT 24); without the step test
        the cap stops 3.1e-2 above.
"""

import pathlib
import sys

import jax
import numpy as np
import pytest

import jaxmpc
from jaxmpc import _interior_point

from helpers import solve_traced_afresh

ROOT = pathlib.Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # benchmarks/ is a source folder, not an installed package
    sys.path.insert(0, str(ROOT))

OBJ_RTOL = 1e-6


def _converges_to_ipopt_unless(monkeypatch, p, constant, value):
    """``p`` converges to IPOPT's optimum; with ``_interior_point.<constant> = value`` it reaches the cap above it."""
    peers = pytest.importorskip("benchmarks.peers")
    sol = solve_traced_afresh(p)
    assert int(sol.status) == jaxmpc.Status.SUCCESS, (int(sol.status), int(sol.iterations))
    ref = peers.solve_ipopt(jax.tree_util.tree_map(np.asarray, p))
    assert ref.success
    np.testing.assert_allclose(float(sol.objective), ref.objective, rtol=OBJ_RTOL)
    monkeypatch.setattr(_interior_point, constant, value)
    without = solve_traced_afresh(p)
    assert int(without.status) == jaxmpc.Status.MAX_ITERATIONS
    assert float(without.objective) > ref.objective * (1 + 100 * OBJ_RTOL)


def test_end_game_blend_converges_where_gauss_newton_crawls(monkeypatch):
    # The study's problem 84 of seed 5000 (benchmarks/solve.py's make_problems draw).  Without the end game
    # (the fallback always Gauss–Newton) it crawls to the cap.
    p = jaxmpc.scenario_problem("bound", 1.162774215455675, -0.9048273731449115, 0, seed=5084,
                                n_phases=2, divisions=4)
    _converges_to_ipopt_unless(monkeypatch, p, "_ENDGAME_COMPLEMENTARITY", -1.0)


def test_end_game_blend_that_cannot_move_gives_way_to_gauss_newton(monkeypatch):
    # Problem 602 of benchmarks/solve.py's convergence study (e) for the bound.  Taking every blend that
    # factorises, however short its step, it reaches the cap.
    p = jaxmpc.scenario_problem("bound", 0.3769999571373678, -0.9702704998842785, 1, seed=20602,
                                n_phases=2, divisions=4)
    _converges_to_ipopt_unless(monkeypatch, p, "_BLEND_MIN_STEP", 0.0)
