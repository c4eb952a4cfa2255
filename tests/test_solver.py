"""The interior-point solver (issue: solver) against closed forms, references and peers."""

import dataclasses
import zlib

import jax
import jax.extend
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmpc
from jaxmpc import _batching, _condensed, _interior_point, _layout, _rollout
from jaxmpc._problem import arm_lag_of

# IPOPT solved the references to its tolerance 1e-6; the bounds.
REF_OBJ_RTOL = 1e-6
REF_U_ATOL = 1e-4
# The LQ optimum is the solution of one linear system: agreement to round-off
# amplified by the conditioning of the KKT matrix (~1e7 with these weights).
LQ_TOL = 1e-9
# Solves batched or alone run the same iterations; only summation order differs (and the
# Cholesky: LAPACK alone, the blocked one in a batch), amplified where a solution is flat.
VMAP_TOL = 3e-10
VMAP_BATCH = 64

REFERENCES = ["trot_v0.5_N2_K4", "bound_v1.0_N2_K4", "rotary_gallop_v1.0_N3_K4"]
T8 = jaxmpc.SolverOptions(max_slots=16, max_footholds=4)  # fits trot, bound, pace, pronk (N=2, K=4)


@pytest.fixture(scope="module")
def solve8():
    return jax.jit(lambda p: jaxmpc.solve(p, T8))


@pytest.fixture(scope="module")
def solve8_batch():
    return jax.jit(jax.vmap(lambda p: jaxmpc.solve(p, T8)))


def stack(problems):
    return jax.tree_util.tree_map(lambda *a: None if a[0] is None else jnp.stack(a), *problems,
                                  is_leaf=lambda x: x is None)


def _rebuild(d):
    from test_problem import rebuild

    return rebuild(d)


# The unrolled mode (a fixed-length scan of its own iteration: every line-search candidate at once, the Newton
# matrix chosen without comparing directions) must reach the same optimum as the loop it stands in for; on the
# trot and the bound, which share one compiled program (the gallop's would add ~17 s for the same code).
METHODS = {"interior_point": {}, "sqp": {"method": "sqp"}, "unrolled": {"unrolled": True}}
REFERENCE_CASES = [(ref, m) for ref in REFERENCES for m in METHODS if not (m == "unrolled" and "gallop" in ref)]


@pytest.mark.parametrize("ref, method", REFERENCE_CASES)
def test_reference_optimum(ref, method, reference):
    d = reference(ref)
    p = _rebuild(d)
    sol = jaxmpc.solve_problem(p, jaxmpc.SolverOptions(**METHODS[method]))
    assert int(sol.status) == jaxmpc.Status.SUCCESS, jaxmpc.Status(int(sol.status)).message
    np.testing.assert_allclose(float(sol.objective), float(d["sol_obj"]), rtol=REF_OBJ_RTOL)
    np.testing.assert_allclose(np.asarray(sol.U), d["sol_U"], atol=REF_U_ATOL)
    np.testing.assert_allclose(np.asarray(sol.X), d["sol_X"], atol=REF_U_ATOL)
    assert float(sol.violation) <= 1e-8


def test_linear_quadratic_equals_closed_form_kkt(solve8):
    """With rotation frozen (huge inertia) and no active inequality the problem is an
    equality-constrained QP in the paper's variables; its KKT system is solved here
    independently, in numpy, with every constraint of SPEC §7 (redundant rows too)."""
    p = jaxmpc.scenario_problem("trot", 0.8, 0.0, phase_index=1, seed=4)
    p = p._replace(inertia=jnp.full(3, 1e15), mu=jnp.asarray(50.0), lmax=jnp.asarray(50.0))
    sol = solve8(p)
    assert int(sol.status) == 0
    T = p.dt.shape[0]
    nx, nu = 12 * (T + 1), 24 * T
    w0 = jnp.zeros(nx + nu)

    def split(w):
        return w[:nx].reshape(T + 1, 12), w[nx:].reshape(T, 24)

    def eqs(w):
        X, U = split(w)
        # Rotation frozen: the torque rows of (9) are exactly ω̇ = τ/I with I = 1e15, i.e. linear
        # to 1e-15; drop them in favour of their linear limit by replacing inertia in the residual.
        return jnp.concatenate([jnp.ravel(x) for x in jaxmpc.equality_residuals(p, X, U)])

    A, b, H, g = map(np.asarray, jax.jit(lambda w: (  # one program, not one per operation
        jax.jacfwd(eqs)(w), -eqs(w), jax.hessian(lambda v: jaxmpc.objective(p, *split(v)))(w),
        jax.grad(lambda v: jaxmpc.objective(p, *split(v)))(w)))(w0))
    keep = np.abs(A).sum(axis=1) > 0  # masked rows are identically zero
    A, b = A[keep], b[keep]
    # Swing r and padding enter neither cost nor constraints when R is zero there; here R > 0.
    K = np.block([[H, A.T], [A, np.zeros((A.shape[0], A.shape[0]))]])
    rhs = np.concatenate([-g, b])
    w = np.linalg.lstsq(K, rhs, rcond=None)[0][: nx + nu]  # lstsq: the redundant rows of SPEC §7
    X_kkt, U_kkt = w[:nx].reshape(T + 1, 12), w[nx:].reshape(T, 24)
    # The bilinear torque term is scaled by 1/I = 1e-15: treat the residual nonlinearity as noise.
    np.testing.assert_allclose(np.asarray(sol.U), U_kkt, atol=LQ_TOL * max(1.0, np.abs(U_kkt).max()))
    np.testing.assert_allclose(np.asarray(sol.X), X_kkt, atol=LQ_TOL)


def test_vmap_equals_single_solves(solve8, solve8_batch):
    rng = np.random.default_rng(7)
    problems = []
    for k in range(VMAP_BATCH):
        gait = ["trot", "bound", "pace", "pronk"][k % 4]
        problems.append(jaxmpc.scenario_problem(gait, rng.uniform(0, 2.5), rng.uniform(-1.5, 1.5),
                                                phase_index=int(rng.integers(2)), seed=100 + k))
    batch = solve8_batch(stack(problems))
    assert np.all(np.isfinite(np.asarray(batch.X)))
    status = np.asarray(batch.status)
    for k in range(VMAP_BATCH):
        single = solve8(problems[k])
        # Normwise: ‖ΔU‖∞ / ‖U‖∞ (U mixes metres and ~80 N forces).  Measured (the batch taking the
        # branch-free iteration, one problem the branched one): max 9.6e-11 (one member of 64; the
        # others ≤ 6.2e-12, median 1e-14).
        err = float(jnp.max(jnp.abs(batch.U[k] - single.U)) / jnp.max(jnp.abs(single.U)))
        assert err <= VMAP_TOL, (k, err)
        # Iteration counts may differ: a step-acceptance or Hessian-choice test that sits on
        # its threshold can tip either way by round-off (measured: none of these 64 now; 4 of 64,
        # by 2–6, when the batch ran the branched iteration with the blocked Cholesky).
        assert int(batch.status[k]) == int(single.status)
    # These mix high speeds, yaw rates and ±0.3 rad tilts; the issue asks ≥ 99.5 % on the
    # full study (benchmarks/solve.py reports it).  Measured here: 64/64 or 63/64.
    assert np.mean(status == 0) >= 62 / 64, status
    ok = status == 0
    assert float(jnp.max(batch.violation[ok])) <= 1e-6
    assert float(jnp.max(batch.stationarity[ok])) <= 1e-6


def _primitives(jaxpr, out):
    for eqn in jaxpr.eqns:
        out.append((eqn.primitive.name, [v.aval.shape for v in eqn.invars]))
        for sub in jax.extend.core.jaxprs_in_params(eqn.params):
            _primitives(sub, out)
    return out


def test_vmapped_solve_takes_the_branch_free_iteration():
    """Under vmap the loop body is the branch-free iteration: its exact and Gauss–Newton matrices in one
    stacked LAPACK Cholesky per member, the end-game blend in a conditional one (the branched one, vmapped,
    factorises with the blocked Cholesky)."""
    p = jaxmpc.scenario_problem("trot", 1.0, seed=3)
    n = 3 * T8.max_slots + 2 * T8.max_footholds
    batch = stack([p, p])
    single = _primitives(jax.make_jaxpr(lambda q: jaxmpc.solve(q, T8))(p).jaxpr, [])
    batched = _primitives(jax.make_jaxpr(jax.vmap(lambda q: jaxmpc.solve(q, T8)))(batch).jaxpr, [])
    assert ("cholesky", [(2, 2, n, n)]) in batched and ("cholesky", [(2, 1, n, n)]) in batched
    assert not any(name == "cholesky" and len(shape[0]) > 2 for name, shape in single)
    assert ("cholesky", [(n, n)]) in single


@pytest.mark.parametrize("gait", ["trot", "bound", "pace", "pronk", "rotary_gallop"])
def test_perturbed_problems_agree_with_trust_constr(gait):
    """≥ 10 perturbed problems per gait converge; objectives match SciPy trust-constr."""
    from benchmarks.peers import solve_trust_constr

    rng = np.random.default_rng(zlib.crc32(gait.encode()))  # str hash() is salted per process
    n_ph = int(jaxmpc.gait_table(gait).n_phases)
    problems = [jaxmpc.scenario_problem(gait, rng.uniform(0, 2.5), rng.uniform(-1.5, 1.5),
                                        phase_index=int(rng.integers(n_ph)), seed=200 + k) for k in range(10)]
    sol = jaxmpc.solve_problem(stack(problems))
    status = np.asarray(sol.status)
    assert np.all(status == 0), status
    assert float(jnp.max(sol.violation)) <= 1e-6 and float(jnp.max(sol.stationarity)) <= 1e-6
    for k in range(2):  # the independent solver is slow: two per gait
        peer = solve_trust_constr(problems[k])
        # A failed peer is a failed comparison, not a pass (measured: all 10 peers succeed).
        assert peer.success, (gait, k, peer.message)
        np.testing.assert_allclose(float(sol.objective[k]), peer.objective, rtol=1e-5)


def test_bad_chunk_is_rejected():
    p = jaxmpc.scenario_problem("trot", 1.0, seed=1)
    for chunk in (0, -2, 1.5, "fast"):
        with pytest.raises(ValueError, match="chunk"):
            jaxmpc.solve_problem(stack([p, p]), chunk=chunk)
    for slots in (0, 2.0, True):
        with pytest.raises(ValueError, match="slots"):
            jaxmpc.solve_batch(stack([p, p]), slots=slots)


def test_failures_report_status_not_nan(solve8_batch):
    good = jaxmpc.scenario_problem("trot", 1.0, seed=1)
    bad = good._replace(x0=good.x0.at[3].set(jnp.nan))
    sol = solve8_batch(stack([good, bad] + [good] * (VMAP_BATCH - 2)))  # the size test_vmap_equals_single_solves compiled
    status = np.asarray(sol.status)
    assert status[0] == 0 and status[2] == 0 and status[1] == jaxmpc.Status.NONFINITE
    np.testing.assert_array_equal(np.asarray(sol.U[0]), np.asarray(sol.U[2]))
    # MAX_ITERATIONS: see test_statuses_are_per_member (one compiled program for both).
    assert "maximum number of iterations" in jaxmpc.Status.MAX_ITERATIONS.message


def test_layout_overflow_is_reported(solve8):
    p = jaxmpc.scenario_problem("stand", 0.0)  # 32 stance slots; T8 has 16
    assert jaxmpc.required_sizes(p)[0] > T8.max_slots
    sol = solve8(p)
    assert int(sol.status) == jaxmpc.Status.LAYOUT_OVERFLOW
    assert np.all(np.isfinite(np.asarray(sol.U))) and np.all(np.isfinite(np.asarray(sol.X)))


# One batch of six, solved by solve_problem with chunk = 1 (lax.map of single solves)
# and None (one vmap), and by solve_batch at two slots (the queue, with its gradient):
# three compiled programs shared by the tests of statuses, chunking, queues and initial guesses below.
# A cap of 13 iterations (measured): the trots converge in 5–6 from the default seed
# and in 11 from Table III's case-B seed; the fast turning bound needs 16, so it alone
# stops at the cap.  The stand has 32 stance slots, T8 allows 16.
CAPPED = dataclasses.replace(T8, max_iterations=10)
CHUNKS = (1, None, "queue")
BATCH_STATUS = [jaxmpc.Status.SUCCESS, jaxmpc.Status.MAX_ITERATIONS, jaxmpc.Status.LAYOUT_OVERFLOW, jaxmpc.Status.SUCCESS,
                jaxmpc.Status.SUCCESS, jaxmpc.Status.SUCCESS]
# chunk changes only how members are scheduled; vmap reorders reductions (measured:
# U and X agree to 4e-16 relative / 1e-14 absolute between them).
CHUNK_TOL = VMAP_TOL


def _default_guess(p):
    return jaxmpc.Guess(p.xd.at[0].set(p.x0), p.uref)


@pytest.fixture(scope="module")
def six():
    """The six problems of the chunked batch and their guesses."""
    problems = [
        jaxmpc.scenario_problem("trot", 1.0, 0.0, phase_index=0, seed=1),
        jaxmpc.scenario_problem("bound", 2.5, 1.5, phase_index=0, seed=3),  # needs 12 iterations
        jaxmpc.scenario_problem("stand", 0.0),  # too many stance slots
        jaxmpc.scenario_problem("trot", 0.5, 0.0, phase_index=1, seed=2),  # seeded as case B below
        jaxmpc.scenario_problem("trot", 1.5, 0.5, phase_index=0, seed=7),
        jaxmpc.scenario_problem("pace", 1.0, 0.0, phase_index=0, seed=9),
    ]
    guesses = [_default_guess(p) for p in problems]
    guesses[3] = jaxmpc.Guess(*jaxmpc.seed_guess(problems[3], forces=True, footholds=False))
    return problems, guesses


def _queued_loss(x0, problems, init, active, c_u):
    """The batch's objectives plus a linear functional of its forces, solved by ``solve_batch``
    at two slots (no member is left to finish alone)."""
    sol = jaxmpc.solve_batch(problems._replace(x0=x0), CAPPED, init, slots=2, active=active)
    return jnp.sum(sol.objective) + jnp.sum(c_u * sol.U), sol


@pytest.fixture(scope="module")
def queued(six):
    """One compiled program for every queue test: ``solve_batch`` over six members and its
    gradient in x̂_0; ``run(order, active)`` solves the six in that order."""
    problems, guesses = six
    value_and_grad = jax.jit(jax.value_and_grad(_queued_loss, has_aux=True))
    c_u = jnp.asarray(np.random.default_rng(5).normal(size=(len(problems),) + problems[0].uref.shape)) * 0.01

    def run(order=range(len(problems)), active=None):
        order = list(order)
        batch, init = stack([problems[k] for k in order]), stack([guesses[k] for k in order])
        active = jnp.ones(len(order), bool) if active is None else jnp.asarray(active)
        (_, sol), grad = value_and_grad(batch.x0, batch, init, active, c_u[jnp.asarray(order)])
        return sol, grad

    return run, c_u, run()


@pytest.fixture(scope="module")
def chunked(six, queued):
    problems, guesses = six
    batch, init = stack(problems), stack(guesses)
    sols = {c: jaxmpc.solve_problem(batch, CAPPED, init, chunk=c) for c in CHUNKS if c != "queue"}
    sols["queue"] = queued[2][0]
    return problems, guesses, sols


def test_statuses_are_per_member(chunked, solve8):
    """A member that hits the iteration cap and one with more stance slots than ``max_slots``
    report their own status in one batch, vmapped or mapped; the others converge to
    their single-solve solutions, and nothing is NaN."""
    problems, _, sols = chunked
    for c, sol in sols.items():
        status = [jaxmpc.Status(int(k)) for k in np.asarray(sol.status)]
        assert status == BATCH_STATUS, (c, status)
        assert int(sol.iterations[1]) == CAPPED.max_iterations
        for leaf in (sol.X, sol.U, sol.objective, sol.violation, sol.stationarity, sol.complementarity):
            assert np.all(np.isfinite(np.asarray(leaf))), c
        for k in (0, 4, 5):  # default seed: the same iterations as alone
            single = solve8(problems[k])  # alone, with the default cap of 50
            assert int(single.status) == 0 and int(single.iterations) < CAPPED.max_iterations
            err = float(jnp.max(jnp.abs(sol.U[k] - single.U)) / jnp.max(jnp.abs(single.U)))
            assert err <= VMAP_TOL, (c, k, err)
            assert int(sol.iterations[k]) == int(single.iterations)
    # The capped member is a finite but unconverged iterate, short of what the full solve reaches.
    full = solve8(problems[1])
    assert int(full.status) == 0 and int(full.iterations) > CAPPED.max_iterations
    capped = sols[1]
    assert max(float(capped.stationarity[1]), float(capped.violation[1]), float(capped.complementarity[1])) > 1e-6


def test_solve_problem_results_do_not_depend_on_chunk(chunked):
    """The same members' results mapped, vmapped and queued (the queue: ``solve_batch`` at two
    slots, what ``solve_problem`` runs for ``chunk="queue"``)."""
    _, _, sols = chunked
    ref = sols[1]
    for c in CHUNKS[1:]:
        sol = sols[c]
        np.testing.assert_array_equal(np.asarray(sol.status), np.asarray(ref.status))
        np.testing.assert_array_equal(np.asarray(sol.iterations), np.asarray(ref.iterations))
        for name in ("X", "U"):
            a, b = np.asarray(getattr(sol, name)), np.asarray(getattr(ref, name))
            axes = tuple(range(1, a.ndim))
            err = np.max(np.abs(a - b), axis=axes) / np.max(np.abs(b), axis=axes)  # per member, normwise
            assert np.all(err <= CHUNK_TOL), (c, name, err)
        np.testing.assert_allclose(np.asarray(sol.objective), np.asarray(ref.objective), rtol=CHUNK_TOL)


def test_solve_problem_hands_a_queue_to_solve_batch(six):
    """``chunk="queue"`` is the queue at ``QUEUE_SLOTS`` slots (``solve_batch``'s default too), or the
    whole batch when it is smaller, and ``solve_problem`` then runs ``solve_batch``: the same program
    as the queue tests' (compared as traced, not compiled again)."""
    import inspect

    from jaxmpc import _solver

    assert _batching.batch_chunk("queue", 1000) == _batching.Queue(_batching.QUEUE_SLOTS)
    assert inspect.signature(jaxmpc.solve_batch).parameters["slots"].default == _batching.QUEUE_SLOTS
    assert _batching.batch_chunk("queue", _batching.QUEUE_SLOTS - 2) == _batching.Queue(_batching.QUEUE_SLOTS - 2)
    problems, guesses = six
    batch, init = stack(problems), stack(guesses)
    dispatched = jax.make_jaxpr(lambda p, i: _solver._solve_batch(p, i, CAPPED, _batching.Queue(2)))(batch, init)
    direct = jax.make_jaxpr(lambda p, i: jaxmpc.solve_batch(p, CAPPED, i, slots=2))(batch, init)
    assert str(dispatched) == str(direct)


def test_queued_member_does_not_depend_on_its_batch(queued):
    """A member's result is the same bit for bit whichever slot it runs in and whichever members
    run beside it: the six in another order (the capped bound member holds a slot for 13
    iterations in both, the overflowing stand one), and with a member left out."""
    run, _, (first, _) = queued
    order = [4, 1, 0, 5, 3, 2]
    permuted, _ = run(order)
    left_out, _ = run(active=[True] * 4 + [False, True])
    for sol, pairs in ((permuted, list(enumerate(order))), (left_out, [(k, k) for k in (0, 1, 2, 3, 5)])):
        for j, k in pairs:
            for name in ("X", "U", "objective", "iterations", "status", "stationarity"):
                np.testing.assert_array_equal(np.asarray(getattr(sol, name)[j]), np.asarray(getattr(first, name)[k]),
                                              err_msg=f"{name} of member {k}")


def test_queued_solve_skips_inactive_members(queued):
    """``active=False`` members are not iterated: 0 iterations, ``MAX_ITERATIONS``, zero gradient."""
    run, _, _ = queued
    sol, grad = run(active=[True] * 4 + [False, True])
    assert int(sol.iterations[4]) == 0 and int(sol.status[4]) == jaxmpc.Status.MAX_ITERATIONS
    assert [jaxmpc.Status(int(k)) for k in np.asarray(sol.status)][:4] == BATCH_STATUS[:4]
    assert not np.any(np.asarray(grad[4]))


def test_queued_gradient_is_each_members_implicit_gradient(six, queued):
    """The gradient through ``solve_batch`` is, member by member, the one through ``solve`` alone
    (both implicit, at the member's solution); the capped and the overflowing members have none."""
    problems, guesses = six
    _, c_u, (sol, grad) = queued

    def single(x0, p, init, c):
        s = jaxmpc.solve(p._replace(x0=x0), T8, init)
        return s.objective + jnp.sum(c * s.U)

    single_grad = jax.jit(jax.grad(single))
    for k in (0, 3, 4, 5):
        ref = single_grad(problems[k].x0, problems[k], guesses[k], c_u[k])
        assert float(jnp.max(jnp.abs(ref))) > 0
        np.testing.assert_allclose(np.asarray(grad[k]), np.asarray(ref), rtol=1e-8,
                                   atol=1e-8 * float(jnp.max(jnp.abs(ref))), err_msg=f"member {k}")
    assert not np.any(np.asarray(grad[1])) and not np.any(np.asarray(grad[2]))
    assert np.all(np.isfinite(np.asarray(grad)))


def test_initial_guess_is_used(chunked, solve8):
    """A good ``init`` is taken: the case-B seeded member reaches the default seed's optimum
    by another path (11 iterations instead of 6, measured)."""
    problems, guesses, sols = chunked
    alone = solve8(problems[3])  # default seed
    for sol in sols.values():
        assert int(sol.status[3]) == jaxmpc.Status.SUCCESS
        assert int(sol.iterations[3]) > int(alone.iterations)
        np.testing.assert_allclose(float(sol.objective[3]), float(alone.objective), rtol=1e-8)
        np.testing.assert_allclose(np.asarray(sol.U[3]), np.asarray(alone.U), atol=REF_U_ATOL)


def test_warm_multipliers_restart_at_the_solution(solve8):
    """A primal–dual warm start (``Guess`` with the solution's multipliers) resumes where the solve stopped.

    Re-solving a problem from its own solution: with the multipliers the first iterate already passes
    (or nearly passes) every test, and it converges in at most 2 iterations (measured: 1–2 on 16 trot
    problems) to the same optimum; from X and U alone the slacks and multipliers restart central and
    the barrier has to come down again.  Multipliers that are all NaN (no row has a guess) start
    exactly as X and U alone."""
    p = jaxmpc.scenario_problem("trot", 1.2, 0.3, phase_index=1, seed=4)
    first = solve8(p)
    assert int(first.status) == jaxmpc.Status.SUCCESS
    warm = jax.jit(lambda p, i: jaxmpc.solve(p, T8, i))
    primal = warm(p, jaxmpc.Guess(first.X, first.U))
    dual = warm(p, jaxmpc.Guess(first.X, first.U, first.friction_multiplier, first.reach_multiplier))
    none = warm(p, jaxmpc.Guess(first.X, first.U, jnp.full_like(first.friction_multiplier, jnp.nan),
                                jnp.full_like(first.reach_multiplier, jnp.nan)))
    for sol in (primal, dual, none):
        assert int(sol.status) == jaxmpc.Status.SUCCESS
        np.testing.assert_allclose(float(sol.objective), float(first.objective), rtol=1e-9)
    assert int(dual.iterations) <= 2 < int(primal.iterations)
    assert int(none.iterations) == int(primal.iterations)
    np.testing.assert_array_equal(np.asarray(none.z), np.asarray(primal.z))


def test_bad_initial_guess_is_rejected():
    """solve_problem refuses a non-finite or mis-shaped ``init`` before compiling anything."""
    p = jaxmpc.scenario_problem("trot", 1.0, seed=1)
    T = p.dt.shape[0]
    good = _default_guess(p)
    cases = [
        ("init.U", good._replace(U=good.U.at[2, 5].set(jnp.nan))),  # NaN in U
        ("init.X", good._replace(X=good.X[:T])),  # T rows instead of T + 1
        ("init.X", good._replace(X=good.X.at[0, 0].set(jnp.inf))),
        ("init.U", good._replace(U=good.U[:, :12])),
        ("init must be", (good.X, good.U)),  # a plain tuple, not a Guess
        ("init.friction_multiplier", good._replace(friction_multiplier=jnp.ones((T, 4, 3)))),
        ("init.friction_multiplier", good._replace(friction_multiplier=-jnp.ones((T, 4, 4)))),
        ("init.reach_multiplier", good._replace(reach_multiplier=jnp.full((T, 4), jnp.inf))),
        ("init.reach_multiplier", good._replace(reach_multiplier=jnp.ones((T, 4), jnp.int32))),
    ]
    for match, init in cases:
        with pytest.raises(ValueError, match=match):
            jaxmpc.solve_problem(p, T8, init)
    # Batched: the guess must carry the problem's batch axes.
    with pytest.raises(ValueError, match="init.X"):
        jaxmpc.solve_problem(stack([p, p]), T8, jaxmpc.Guess(good.X, stack([good.U, good.U])), chunk=1)


def test_one_compiled_solver_serves_all_gaits_and_phases(solve8):
    before = solve8._cache_size()
    for gait, phase in [("trot", 0), ("trot", 1), ("bound", 1), ("pace", 0), ("pronk", 1)]:
        sol = solve8(jaxmpc.scenario_problem(gait, 1.0, 0.3, phase_index=phase, seed=3))
        assert int(sol.status) == 0
    assert solve8._cache_size() - before <= 1


@jax.jit
def _lagrangian_gradient(z, p, lay, lam_f, lam_r):
    return jax.grad(lambda zz: _rollout.cost(zz, p, lay) + jnp.dot(lam_f, _rollout.friction(zz, p, lay))
                    + jnp.dot(lam_r, _rollout.reach(zz, p, lay)))(z)


_cost_gradient = jax.jit(jax.grad(_rollout.cost))


def test_stationarity_is_the_scaled_kkt_residual(solve8):
    """``Solution.stationarity`` is ``‖∇L‖∞ / max(1, ‖∇f(z*)‖∞, ‖∇f(z₀)‖∞ / 100)``, ∇L by autodiff."""
    in_effect = []
    for gait, speed, yaw, seed in [("trot", 0.5, 0.0, 1), ("trot", 1.5, 0.8, 2), ("bound", 1.0, 0.0, 3)]:
        p = jaxmpc.scenario_problem(gait, speed, yaw, seed=seed)
        sol = solve8(p)
        assert int(sol.status) == jaxmpc.Status.SUCCESS
        lay = _layout.layout(p, T8.max_slots, T8.max_footholds)
        valid = lay.slot_valid
        lam_f = jnp.where(valid[:, None], sol.friction_multiplier[lay.slot_stage, lay.slot_foot], 0.0)
        lam_r = jnp.where(valid, sol.reach_multiplier[lay.slot_stage, lay.slot_foot], 0.0)

        z0 = _layout.encode(jaxmpc.Guess(p.xd.at[0].set(p.x0), p.uref), p, lay)
        grad_l = _lagrangian_gradient(sol.z, p, lay, lam_f.reshape(-1), lam_r)
        grad_f = _cost_gradient(sol.z, p, lay)
        start = float(jnp.max(jnp.abs(_cost_gradient(z0, p, lay)))) / 100
        scale = max(1.0, float(jnp.max(jnp.abs(grad_f))), start)
        in_effect.append(start >= scale)
        # The closed-form and autodiff ∇L differ by round-off of terms of size ‖∇f‖ (~1e-12
        # relative), far below a converged ‖∇L‖ (~1e-7 of the scale).
        np.testing.assert_allclose(float(sol.stationarity), float(jnp.max(jnp.abs(grad_l))) / scale,
                                   rtol=1e-3, atol=1e-12)
    # The start term decides at least one of these (no active constraint: ∇f(z*) → 0).
    assert any(in_effect), in_effect


def _stage_next(x, v, d, problem):
    """x_{i+1} of stage i by the model's (9)–(10), from the solver's stage variables (for jacfwd)."""
    return jaxmpc.discrete_dynamics(x, _rollout.stage_input(x, v, d), d.dt, problem.mass, problem.inertia,
                                    problem.gravity, arm_lag_of(problem))


def _derivatives_autodiff(z, lam, problem, lay) -> _condensed.Derivatives:
    """Reference for the condensed derivatives: forward-over-reverse autodiff through the rollout."""
    S = lay.slot_stage.shape[0]
    jac_fric = jax.jacfwd(_rollout.friction)(jnp.zeros_like(z), problem, lay)

    def lagrangian(zz):
        return _rollout.cost(zz, problem, lay) + jnp.dot(lam[4 * S:], _rollout.reach(zz, problem, lay))

    def first(zz):
        grad = jax.grad(lagrangian)(zz)
        reach = _rollout.reach(zz, problem, lay)
        return (grad, reach), (grad, reach)

    (hess, jac_reach), (grad, reach) = jax.jacfwd(first, has_aux=True)(z)
    g = jnp.concatenate([_rollout.friction(z, problem, lay), reach])
    jac_g = jnp.concatenate([jac_fric, jac_reach], axis=0)
    return _condensed.Derivatives(f=_rollout.cost(z, problem, lay), g=g, grad_l=grad + jac_fric.T @ lam[: 4 * S],
                                  hess_l=hess, jac_g=jac_g, hess_gn=hess)


def test_structured_derivatives_match_autodiff():
    for gait, phase in [("bound_flight", 1)]:  # flight, padding and feet already down in one horizon
        p = jaxmpc.scenario_problem(gait, 1.2, 0.5, phase_index=phase, seed=2)
        lay = _layout.layout(p, 16, 4)
        z = _layout.encode(jaxmpc.Guess(p.xd.at[0].set(p.x0), p.uref), p, lay) + 0.01
        lam = jnp.linspace(0.1, 2.0, 5 * 16)
        a = jax.jit(_condensed.derivatives)(z, lam, p, lay)
        b = jax.jit(_derivatives_autodiff)(z, lam, p, lay)
        for name in ("f", "g", "grad_l", "hess_l", "jac_g"):
            x, y = np.asarray(getattr(a, name)), np.asarray(getattr(b, name))
            np.testing.assert_allclose(x, y, atol=1e-10 * max(1.0, np.abs(y).max()), err_msg=name)


def test_closed_form_stage_jacobians_match_autodiff():
    """A_i, B_i of (9)–(10) in closed form equal jacfwd, away from zero yaw and with the midpoint arm."""
    p = jaxmpc.scenario_problem("rotary_gallop", 1.5, 0.8, phase_index=2, seed=4)
    for lag in (0.0, 0.5):
        q = p._replace(arm_lag=jnp.asarray(lag))
        lay = _layout.layout(q, 16, 6)
        data = _rollout.stage_data(q)
        z = _layout.encode(jaxmpc.Guess(q.xd.at[0].set(q.x0), q.uref), q, lay)
        V = _rollout.stage_variables(z, q, lay)
        Xs = jnp.asarray(np.random.default_rng(0).normal(size=(q.dt.shape[0], 12))) * 0.5
        A, B = jax.jit(_condensed.stage_jacobians)(Xs, V, data, q)
        A2, B2 = jax.jit(jax.vmap(jax.jacfwd(_stage_next, argnums=(0, 1)), in_axes=(0, 0, 0, None)))(Xs, V, data, q)
        np.testing.assert_allclose(np.asarray(A), np.asarray(A2), atol=1e-12)
        np.testing.assert_allclose(np.asarray(B), np.asarray(B2), atol=1e-12)


def test_closed_form_rollout_equals_stepping_the_model():
    """The loop-free rollout equals stepping the model's discrete dynamics (9) stage by stage.

    The solver decodes its free variables into (X, U); here ``jaxmpc.discrete_dynamics``
    (the model, not the solver's code) is stepped from x̂_0 with that U and must
    reproduce X, and U must have the structure SPEC §7 asks of it (stance feet on
    the ground and world-fixed, swing forces zero, kept footholds where they were,
    swing arms at r_ref).  Flight, padding and feet already down in one horizon,
    turning (yaw far from zero), both arm conventions; the free variables are
    perturbed so every force and foothold differs from the reference.
    """

    @jax.jit  # one compile per horizon shape; the arm convention is data
    def decode_and_step(z, q, lay):
        X, U = _rollout.decode(z, q, lay)

        def step(x, inp):  # the model's (9), driven by the decoded inputs
            u, dt = inp
            x1 = jaxmpc.discrete_dynamics(x, u, dt, q.mass, q.inertia, q.gravity, q.arm_lag)
            return x1, x1

        _, Xs = jax.lax.scan(step, q.x0, (U, q.dt))
        Xs = jnp.concatenate([q.x0[None], Xs], axis=0)
        return X, U, Xs, jaxmpc.equality_residuals(q, Xs, U)

    for gait, phase in [("bound_flight", 1), ("rotary_gallop", 2)]:
        base = jaxmpc.scenario_problem(gait, 1.5, 0.8, phase_index=phase, seed=4)
        base = base._replace(x0=base.x0.at[5].set(1.1).at[3:5].set(jnp.array([0.2, -0.25])))
        for lag in (0.0, 0.5):
            q = base._replace(arm_lag=jnp.asarray(lag))
            lay = _layout.layout(q, 16, 6)
            assert not bool(lay.overflow)
            z = _layout.encode(jaxmpc.Guess(q.xd.at[0].set(q.x0), q.uref), q, lay)
            z = z + 0.05 * jnp.asarray(np.random.default_rng(1).normal(size=z.shape))
            X, U, Xs, res = decode_and_step(z, q, lay)
            X, U, Xs = np.asarray(X), np.asarray(U), np.asarray(Xs)
            T = q.dt.shape[0]
            assert np.abs(Xs[:, 5]).min() > 0.5 and np.ptp(Xs[:, 5]) > 0.01  # far from zero yaw, and turning
            # Round-off of two summation orders over ≤ 16 stages of O(1) states.
            np.testing.assert_allclose(X, Xs, atol=1e-12)
            # The inputs: every equality of SPEC §7 holds (ground, continuity, kept footholds,
            # zero swing forces), swing arms are r_ref, and the stance forces are not the reference's.
            for name, r in res._asdict().items():
                assert float(jnp.max(jnp.abs(r))) <= 1e-12, (gait, lag, name)
            contact = np.asarray(q.contact)
            r_u, r_ref = U.reshape(T, 4, 2, 3)[:, :, 0], np.asarray(q.uref).reshape(T, 4, 2, 3)[:, :, 0]
            np.testing.assert_array_equal(r_u[~contact], r_ref[~contact])
            f_u, f_ref = U.reshape(T, 4, 2, 3)[:, :, 1], np.asarray(q.uref).reshape(T, 4, 2, 3)[:, :, 1]
            assert np.all(np.abs(f_u - f_ref)[contact] > 1e-6)
            assert np.any(contact) and np.any(~contact)  # neither check above is vacuous


def test_gauss_newton_part_is_jtwj_of_the_rollout():
    """hess_gn = 2 Jᵀ W J of the weighted residuals (X − x_d, U − u_ref) plus the reach curvature Σ μ/l ∂rᵀ∂r."""
    p = jaxmpc.scenario_problem("bound_flight", 1.2, 0.5, phase_index=1, seed=2)
    lay = _layout.layout(p, 16, 4)
    z = _layout.encode(jaxmpc.Guess(p.xd.at[0].set(p.x0), p.uref), p, lay) + 0.01
    lam = jnp.linspace(0.1, 2.0, 5 * 16)
    active = (p.dt > 0).astype(z.dtype)
    wx = jnp.concatenate([active.at[0].set(0.0)[:, None] * p.Q[None, :], p.QT[None, :]], axis=0)

    def residual(zz):
        X, U = _rollout.decode(zz, p, lay)
        return jnp.concatenate([(jnp.sqrt(wx) * (X - p.xd)).reshape(-1),
                                (jnp.sqrt(active[:, None] * p.R[None, :]) * (U - p.uref)).reshape(-1)])

    def arms(zz):
        X, U = _rollout.decode(zz, p, lay)
        return U.reshape(-1, 4, 2, 3)[lay.slot_stage, lay.slot_foot, 0, :]

    @jax.jit  # one program, not one per operation
    def both(z, lam):
        J = jax.jacfwd(residual)(z)
        G = jax.jacfwd(arms)(z)  # (S, 3, n)
        mu = jnp.where(lay.slot_valid, lam[4 * 16:], 0.0) / p.lmax
        return 2 * J.T @ J + jnp.einsum("s,san,sam->nm", mu, G, G), _condensed.derivatives(z, lam, p, lay).hess_gn

    expected, got = both(z, lam)
    np.testing.assert_allclose(np.asarray(got), np.asarray(expected), atol=1e-10 * float(jnp.abs(expected).max()))


def test_structured_barrier_matches_dense():
    p = jaxmpc.scenario_problem("trot", 1.0, seed=5)
    lay = _layout.layout(p, 16, 4)
    z = _layout.encode(jaxmpc.Guess(p.xd.at[0].set(p.x0), p.uref), p, lay)
    der = jax.jit(_condensed.derivatives)(z, jnp.ones(80), p, lay)  # one program, not one per operation
    D = jnp.linspace(0.5, 3.0, 80)
    dense = (der.jac_g.T * D[None, :]) @ der.jac_g
    structured = jax.jit(_interior_point.barrier, static_argnums=2)(der.jac_g, D, z.shape[0])
    np.testing.assert_allclose(np.asarray(structured), np.asarray(dense), atol=1e-12)


# Table III cases A–C set R = 0: the problem is then singular along directions the
# cost does not see (the solver keeps it regular with a relative 1e-10 diagonal shift).
# Measured on these 8 trots: every case converges on all 8, in 17–29 iterations (A),
# 9–27 (B), 9–16 (C) and 5–10 (D), violations ≤ 2e-15; the cap of 50 iterations is the
# margin.  So every problem must converge (a single failure is a regression).
CASE_PROBLEMS = 8
CASE_MIN_CONVERGED = {"A": CASE_PROBLEMS, "B": CASE_PROBLEMS, "C": CASE_PROBLEMS, "D": CASE_PROBLEMS}


@pytest.fixture(scope="module")
def solve_seeded():
    return jax.jit(lambda q, g: jaxmpc.solve(q, T8, g))


@pytest.mark.parametrize("case", ["A", "B", "C", "D"])
def test_table_iii_cases_run(case, solve_seeded):
    """Cases A–D (seeds and R of Table III) run on trots: a status, never NaN; timings are in benchmarks/."""
    forces, feet = {"A": (False, False), "B": (True, False), "C": (True, True), "D": (True, True)}[case]
    converged = 0
    for seed in range(11, 11 + CASE_PROBLEMS):
        p = jaxmpc.scenario_problem("trot", 1.0, 0.2 * (seed % 3), seed=seed)
        if case != "D":
            p = p._replace(R=jnp.zeros_like(p.R))
        X, U = jaxmpc.seed_guess(p, forces=forces, footholds=feet)
        sol = solve_seeded(p, jaxmpc.Guess(X, U))
        status = jaxmpc.Status(int(sol.status))
        assert status in (jaxmpc.Status.SUCCESS, jaxmpc.Status.MAX_ITERATIONS), (case, seed, status.message)
        assert np.all(np.isfinite(np.asarray(sol.U))) and np.isfinite(float(sol.objective))
        if status == jaxmpc.Status.SUCCESS:
            converged += 1
            assert float(sol.violation) <= 1e-6
    assert converged >= CASE_MIN_CONVERGED[case], (case, converged)


@pytest.fixture(scope="module")
def grad_problem():
    p = jaxmpc.scenario_problem("trot", 1.0, 0.0, phase_index=0, seed=3)
    opts = dataclasses.replace(T8, tol_stationarity=1e-10, tol_complementarity=1e-10, tol_violation=1e-10,
                               max_iterations=40)
    return p, opts


def _loss(p, opts, Q, R, x0):
    sol = jaxmpc.solve(p._replace(Q=Q, R=R, x0=x0), opts)
    return sol.objective + 0.01 * jnp.sum(sol.U[0, 3:6] ** 2)  # objective and first-stage forces


def test_implicit_gradient_matches_unrolled(grad_problem):
    """Implicit VJP ⟨∇, v⟩ equals a forward-mode derivative through the unrolled iterations."""
    p, opts = grad_problem
    unrolled = dataclasses.replace(opts, unrolled=True, max_iterations=20)
    grads = jax.jit(jax.grad(lambda *a: _loss(p, opts, *a), argnums=(0, 1, 2)))(p.Q, p.R, p.x0)
    rng = np.random.default_rng(0)
    v = [jnp.asarray(rng.normal(size=a.shape)) * s for a, s in zip((p.Q, p.R, p.x0), (10.0, 1e-3, 1e-3))]
    _, jvp = jax.jit(lambda *t: jax.jvp(lambda *a: _loss(p, unrolled, *a), (p.Q, p.R, p.x0), t))(*v)
    implicit = sum(float(jnp.dot(g, t)) for g, t in zip(grads, v))
    np.testing.assert_allclose(implicit, float(jvp), rtol=1e-7)


_FLOAT32_SCRIPT = """
import json, sys
import numpy as np
import jaxmpc
rng = np.random.default_rng(0)
out = []
for k in range(6):
    p = jaxmpc.scenario_problem("trot", rng.uniform(0, 2.0), rng.uniform(-1, 1),
                                phase_index=int(rng.integers(2)), seed=k)
    s = jaxmpc.solve_problem(p)
    out.append([str(p.x0.dtype), int(s.status), float(s.objective), float(s.violation)])
print(json.dumps(out))
"""


def test_float32_converges_to_the_float64_optimum():
    """dtype behaviour: in float32 (x64 off, its own process) the tolerances are raised to
    ``low_precision_tolerance`` and the solves converge to the float64 objective.

    The objectives agree with float64 to the bound below on every problem the test runs.
    """
    import json
    import subprocess
    import sys

    run = subprocess.run([sys.executable, "-c", _FLOAT32_SCRIPT], capture_output=True, text=True, timeout=600,
                         env={**__import__("os").environ, "JAX_ENABLE_X64": "0"})
    assert run.returncode == 0, run.stderr[-2000:]
    res = json.loads(run.stdout.strip().splitlines()[-1])
    rng = np.random.default_rng(0)
    for k, (dtype, status, obj, viol) in enumerate(res):
        assert dtype == "float32"
        assert status == jaxmpc.Status.SUCCESS, (k, status)
        p = jaxmpc.scenario_problem("trot", rng.uniform(0, 2.0), rng.uniform(-1, 1),
                                    phase_index=int(rng.integers(2)), seed=k)
        ref = jaxmpc.solve_problem(p)
        assert int(ref.status) == 0
        # float32 resolves ~1e-7; the objective sums terms up to ~1e4 times larger than its
        # changes near the optimum, so 1e-4 relative is the honest bound.
        assert obj == pytest.approx(float(ref.objective), rel=1e-4)
        assert viol <= 1e-3
    options = jaxmpc.SolverOptions()
    assert options.tolerances(np.float64) == (1e-6, 1e-6, 1e-6)
    assert options.tolerances(np.float32) == (1e-3, 1e-3, 1e-3)
