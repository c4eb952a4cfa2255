"""The peer solvers of benchmarks/peers.py reproduce the independent reference solutions.

The peers re-transcribe SPEC §3, §6, §7 without using jaxmpc's problem or
solver code; jaxmpc's tests use them to check its solver on perturbed problems.
"""

import pathlib
import sys

import numpy as np
import pytest

import jaxmpc

ROOT = pathlib.Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # benchmarks/ is a source folder, not an installed package
    sys.path.insert(0, str(ROOT))

from benchmarks import peers  # noqa: E402

REFERENCE_DIR = ROOT / "tests" / "data" / "reference"

REFERENCES = ["trot_v0.5_N2_K4", "bound_v1.0_N2_K4", "rotary_gallop_v1.0_N3_K4"]

# Tolerances.
OBJ_RTOL = 1e-6  # the reference was solved by IPOPT at tol 1e-6; both peers land within ~1e-12 of it
VIOLATION = 1e-9  # trust-constr ends with a Newton polish: violations are round-off (SI units)
SLSQP_RTOL = 1e-5  # SLSQP's ftol is a stopping test on f, not a KKT tolerance: 1e-7 to 1e-6 seen
PEER_RTOL = 1e-6  # IPOPT (tol 1e-6, bounds relaxed by 1e-8) vs the polished KKT point: 1e-8 seen

# Perturbed problems (gait, speed, yaw rate, phase, seed); the gallop phases
# 1, 2, 4, 5 start with a foot already down (kept foothold).
SCENARIOS = [
    ("trot", 1.0, 0.5, 0, 1),
    ("trot", 2.0, -1.0, 1, 2),
    ("bound", 2.0, 1.0, 0, 3),
    ("bound", 0.5, -0.5, 1, 4),
    ("pace", 2.5, -1.5, 0, 5),
    ("pronk", 1.0, -0.8, 0, 6),
    ("pronk", 1.5, 0.0, 1, 7),
    ("rotary_gallop", 1.0, 0.5, 1, 8),
    ("rotary_gallop", 2.0, -1.2, 4, 9),
    ("rotary_gallop", 0.0, 0.0, 5, 11),
]


def _load(stem):
    pf = jaxmpc.load_problem(REFERENCE_DIR / f"{stem}.npz")
    return pf.problem, pf.solution


@pytest.mark.parametrize("stem", REFERENCES)
def test_peer_functions_match_library_on_reference(stem):
    # Two transcriptions of the same SPEC agree on the reference solution.
    problem, sol = _load(stem)
    assert peers.objective(problem, sol["X"], sol["U"]) == pytest.approx(float(sol["obj"]), rel=1e-12)
    assert peers.objective(problem, sol["X"], sol["U"]) == pytest.approx(
        float(jaxmpc.objective(problem, sol["X"], sol["U"])), rel=1e-12)
    assert peers.max_violation(problem, sol["X"], sol["U"]) < 1e-12
    X, U = peers.seed(problem)
    Xj, Uj = jaxmpc.seed_guess(problem)
    np.testing.assert_allclose(X, np.asarray(Xj), atol=0)
    np.testing.assert_allclose(U, np.asarray(Uj), atol=0)


@pytest.mark.parametrize("stem", REFERENCES)
def test_trust_constr_reproduces_reference(stem):
    problem, sol = _load(stem)
    res = peers.solve_trust_constr(problem)
    assert res.success, res.message
    assert res.objective == pytest.approx(float(sol["obj"]), rel=OBJ_RTOL)
    assert res.violation < VIOLATION
    assert float(jaxmpc.max_violation(problem, res.X, res.U)) < VIOLATION
    assert res.X.shape == sol["X"].shape and res.U.shape == sol["U"].shape


@pytest.mark.parametrize("stem", REFERENCES)
def test_ipopt_reproduces_reference(stem):
    pytest.importorskip("casadi", reason="casadi (IPOPT), a test dependency, is not installed")
    problem, sol = _load(stem)
    res = peers.solve_ipopt(problem)
    assert res.success, res.message
    assert res.objective == pytest.approx(float(sol["obj"]), rel=OBJ_RTOL)
    assert res.violation < 1e-6
    assert res.time_s > 0 and res.iterations > 0


def test_slsqp_reproduces_reference():
    problem, sol = _load("bound_v1.0_N2_K4")  # 31 SLSQP iterations (the trot takes 62)
    res = peers.solve_slsqp(problem)
    assert res.success, res.message
    assert res.objective == pytest.approx(float(sol["obj"]), rel=SLSQP_RTOL)
    assert res.violation < 1e-6


@pytest.mark.parametrize("case", SCENARIOS, ids=lambda c: f"{c[0]}-ph{c[3]}-s{c[4]}")
def test_trust_constr_on_perturbed_problems(case):
    problem = jaxmpc.scenario_problem(*case)
    res = peers.solve_trust_constr(problem)
    assert res.success, res.message
    assert res.violation < VIOLATION
    assert float(jaxmpc.max_violation(problem, res.X, res.U)) < VIOLATION
    assert res.objective == pytest.approx(float(jaxmpc.objective(problem, res.X, res.U)), rel=1e-12)
    np.testing.assert_allclose(res.X[0], np.asarray(problem.x0), atol=0)
    # casadi (IPOPT) is a test dependency: without it the comparison is reported as skipped, not passed.
    pytest.importorskip("casadi", reason="casadi (IPOPT) is needed to compare trust-constr with IPOPT")
    ref = peers.solve_ipopt(problem)
    assert ref.success, ref.message
    assert res.objective == pytest.approx(ref.objective, rel=PEER_RTOL)


def test_ipopt_nlp_is_built_once_per_structure():
    pytest.importorskip("casadi", reason="casadi (IPOPT), a test dependency, is not installed")
    a = jaxmpc.scenario_problem("rotary_gallop", 1.0, 0.2, 1, seed=1)
    b = jaxmpc.scenario_problem("rotary_gallop", 2.0, -0.4, 1, seed=2)
    c = jaxmpc.scenario_problem("rotary_gallop", 1.0, 0.2, 2, seed=1)
    assert peers.ipopt_solver(a) is peers.ipopt_solver(b)
    assert peers.ipopt_solver(a) is not peers.ipopt_solver(c)
    ra, rb = peers.solve_ipopt(a), peers.solve_ipopt(b)
    assert ra.success and rb.success
    assert ra.objective != pytest.approx(rb.objective, rel=1e-3)  # parameters really changed
