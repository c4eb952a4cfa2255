"""Tests of the closed loop (paper Sec. IV-A; SPEC §2, §8).

Every single rollout here uses one configuration and one set of array shapes
(two command knots, one push slot), so the compiled loop is shared by all of
them (and by tests/test_plots.py when run in the same session); the batch and
the gradient each compile once more.

Tolerances:
    SPEED_TOL, VELOCITY_TOL: mean |speed error| and mean velocity error
        after the first second of the 1 m/s trot, m/s.  Measured 0.0011 and
        0.0036 (an independent implementation of the SPEC gets ~0.002 speed
        error; the brief's bound is 0.05); the floors are ~2.5x the
        measurements, room for round-off to move a solve's active set, not
        for a controller that tracks worse.
    MIDPOINT_SPEED_TOL: the same with the midpoint arm; measured 0.0002
        (0.00044 velocity error), floor 3x.
    PUSH_SPEED_TOL: 1.5 s after the paper's push the trot is back within
        this of its command at the phase starts (measured: ~0.01 m/s).
    BATCH_TOL: the brief's bound for batch vs single rollouts in float64,
        relative and absolute (vmap only reorders reductions: states agree
        to ~1e-14, forces of ~200 N to ~1e-13 N).  Round-off can move a
        solver stopping test across its tolerance, so a member may take a
        different number of iterations to the same solution (seen: 7 vs 9,
        plans equal to 2e-13 N); iteration counts are therefore compared
        only loosely, and the plans after such a solve still agree to
        ~3e-9 N (relative 1e-11).
    WARM_PLAN_TOL, WARM_STATE_TOL: warm-started loops against the case-D
        loop on the steady trot (plans, N and m; final positions, m); the
        measurements are in test_primal_dual_warm_start_runs_the_same_loop.
    GRAD_RTOL: implicit-VJP gradient of the closed loop vs central
        differences (step ∛eps·max(1, |x|)).  Measured relative errors:
        3.5e-9 on Q[6] and 5.1e-6 on R[5] (the R[5] difference is the finite
        difference's own truncation: a 1e-3 step already moves it 20%); the
        floor is 3x the larger (the brief allowed 10%).
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from helpers import central_difference, tree_allclose
from jaxmpc._experiments import _replay_jit, closed_loop_jit, prepare, resolve_config, simulate, simulate_batch, \
    summary
from jaxmpc._loop import closed_loop, interp
from jaxmpc._seeds import empty_cycle, from_cycle, initial_guess, moved_plan, reference_plan, remember, \
    shift_plan, stages_in_first_phase
from jaxmpc._scenario import LoopConfig, Rollout, make_pushes, ramp_commands, stack_scenarios, standing_start
from jaxmpc._gaits import gait_table, horizon
from jaxmpc._problem import build_problem, translated
from jaxmpc._params import Params, Weights
from jaxmpc._simulator import TruthState
from jaxmpc._solver import solve
from jaxmpc._solver_types import Guess, SolverOptions

SPEED_TOL = 0.003
VELOCITY_TOL = 0.008
MIDPOINT_SPEED_TOL = 0.0006
PUSH_SPEED_TOL = 0.05
YAW_TOL = 0.1  # rad: a turning trot lags its desired yaw by a few degrees (measured: ~0.02)
BATCH_TOL = 1e-9
WARM_PLAN_TOL = 1e-4  # N, m; see test_primal_dual_warm_start_runs_the_same_loop
WARM_STATE_TOL = 2e-9  # m
GRAD_RTOL = 1.5e-5

PAPER_PUSH = (-23.1, 8.25, 0.0)  # N s, Sec. IV-C
CONFIG = LoopConfig(duration=3.0)  # trot, N = 2, K = 4, the default seed ("cycle"), full logs
# Solver statistics that round-off may change without changing the solution (see BATCH_TOL).
ITERATION_LEAVES = ("iterations", "iterations_sq", "max_iterations")


def _scenario(speed, *, push_time=np.inf, push=(0.0, 0.0, 0.0), ramp_to=None, yaw_rate=0.0, truth=None):
    """A trot scenario with two command knots (ramp over 1–2 s) and one push slot (one compiled shape)."""
    end = speed if ramp_to is None else ramp_to
    commands = ramp_commands([1.0, 2.0], [[speed, 0.0, 0.0], [end, 0.0, yaw_rate]])
    return standing_start("trot", speed, truth, pushes=make_pushes([push_time], [push]), commands=commands)


def _phase_start_speed(rollout: Rollout, after: float):
    log = rollout.log
    t = np.asarray(log.time)
    keep = np.asarray(log.running) & (t >= after)
    return np.asarray(log.measured)[keep, 6]


@pytest.fixture(scope="module")
def trot():
    return simulate(_scenario(1.0), CONFIG)


@pytest.fixture(scope="module")
def pushed():
    return simulate(_scenario(0.5, push_time=1.0, push=PAPER_PUSH), CONFIG)


@pytest.fixture(scope="module")
def batch_scenarios():
    heavy = dataclasses.replace(Params(), mass=36.0)  # truth 9% heavier than the model
    return [
        _scenario(0.5, push_time=1.25, push=PAPER_PUSH, ramp_to=0.8),  # pushed in the other phase
        _scenario(0.5, push_time=1.0, push=(10.0, 0.0, 0.0), yaw_rate=0.5, truth=heavy),  # turning
        _scenario(0.5, push_time=1.0, push=(0.0, 400.0, 0.0)),  # 12 m/s sideways: falls
    ]


@pytest.fixture(scope="module")
def batch(batch_scenarios):
    # The whole batch vmapped (chunk=None), so batch-vs-single compares two different programs.
    return simulate_batch(stack_scenarios(batch_scenarios), CONFIG, chunk=None)


# ----------------------------------------------------------------------------


def test_trot_tracks_speed(trot):
    s = summary(trot)
    assert not s["fallen"]
    assert s["time"] == pytest.approx(CONFIG.duration)
    assert s["solves"] == 12  # 3 s of 0.25 s phases
    assert s["mean_speed_error"] <= SPEED_TOL
    assert s["mean_velocity_error"] <= VELOCITY_TOL
    assert s["failures"] == 0  # measured: every solve converges
    # SPEC §3: the trot settles nose-down (positive pitch), not level.
    assert 0.0 < np.mean(np.asarray(trot.log.measured)[4:, 4]) < 0.25
    assert np.all(np.isfinite(np.asarray(trot.log.states.p)))


def test_log_is_consistent(trot):
    log = trot.log
    K = CONFIG.divisions
    t = np.asarray(log.time)
    assert np.allclose(t, 0.25 * np.arange(12))
    assert np.allclose(np.asarray(log.division_time)[:, -1], t + 0.25)
    # Feet touching down take the plan's foothold p̂_0 + r̂_0 (z = 0); others keep theirs.
    X, U = np.asarray(log.plan_X), np.asarray(log.plan_U)
    planned = X[:, None, 0, :3] + U[:, 0].reshape(-1, 4, 2, 3)[:, :, 0, :]
    contact = np.asarray(log.contact)
    feet = np.asarray(log.footholds)
    assert np.allclose(feet[contact][:, 2], 0.0)
    assert np.allclose(feet[contact][:, :2], planned[contact][:, :2])
    # Stance footholds stay world-fixed: the applied forces act on the planned feet only.
    forces = np.asarray(log.forces)
    assert np.all(forces[~np.repeat(contact[:, None], K, axis=1)] == 0.0)
    # Trot phases alternate the diagonal pairs.
    assert np.array_equal(contact[0], [True, False, False, True])
    assert np.array_equal(contact[1], [False, True, True, False])


def test_push_recovers(pushed):
    s = summary(pushed)
    log = pushed.log
    assert not s["fallen"]
    k = int(np.flatnonzero(np.asarray(log.time) == 1.0)[0])
    assert np.allclose(np.asarray(log.push)[k], PAPER_PUSH)
    assert np.count_nonzero(np.any(np.asarray(log.push) != 0, axis=-1)) == 1  # once
    # Applied right after the solve: the measurement of that phase is pre-push…
    assert abs(float(log.measured[k, 6]) - 0.5) < 0.05
    # …and the first division of the phase already moves with v + J/m.
    assert float(log.states.v[k, 0, 0]) < 0.5 - 0.5 * 23.1 / 33.0
    assert s["max_abs_roll"] > 0.1  # the push did something
    speeds = _phase_start_speed(pushed, after=2.5)
    assert np.all(np.abs(speeds - 0.5) <= PUSH_SPEED_TOL)


def test_no_recompile_for_new_data(trot, pushed):
    size = closed_loop_jit._cache_size()
    again = simulate(_scenario(0.7), CONFIG)
    assert closed_loop_jit._cache_size() == size
    assert not summary(again)["fallen"]


def test_midpoint_arm_levels_the_trot(trot):
    """SPEC §3: the midpoint arm (``Params.arm_lag = 0.5``) removes most of the nose-down pitch.

    ``arm_lag`` is data, so the same compiled loop runs it.  Measured at 1 m/s
    (3 s, pitch at phase starts after 1 s): paper arm ≈ 0.1 rad, midpoint ≈ 0.01.
    """
    size = closed_loop_jit._cache_size()
    scenario = _scenario(1.0)
    scenario = scenario._replace(model=dataclasses.replace(scenario.model, arm_lag=0.5))
    mid = simulate(scenario, CONFIG)
    assert closed_loop_jit._cache_size() == size
    s = summary(mid)
    assert not s["fallen"] and s["mean_speed_error"] <= MIDPOINT_SPEED_TOL

    def steady_pitch(r):
        keep = np.asarray(r.log.time) >= 1.0
        return float(np.mean(np.asarray(r.log.measured)[keep, 4]))

    paper = steady_pitch(trot)
    assert 0.04 < paper < 0.25  # the lever-arm artefact's nose-down pitch (SPEC §3)
    assert abs(steady_pitch(mid)) < 0.3 * paper


def _split_iterations(rollout: Rollout):
    """(rollout without the solver iteration counts, those counts)."""
    counts = {k: np.asarray(getattr(rollout.stats, k)) for k in ITERATION_LEAVES}
    counts["log"] = np.asarray(rollout.log.iterations)
    stats = rollout.stats._replace(**{k: None for k in ITERATION_LEAVES})
    rest = rollout._replace(stats=stats, log=rollout.log._replace(iterations=None), wall_seconds=None,
                            solve_seconds=None)
    return rest, counts


def test_batch_equals_single(batch, batch_scenarios):
    for b, sc in enumerate(batch_scenarios):
        alone, alone_its = _split_iterations(simulate(sc, CONFIG))
        member, member_its = _split_iterations(jax.tree_util.tree_map(lambda x: np.asarray(x)[b], batch))
        assert tree_allclose(member, alone, rtol=BATCH_TOL, atol=BATCH_TOL), \
            f"batch member {b} differs from its single rollout"
        assert np.array_equal(member.log.status, alone.log.status)
        assert np.mean(member_its["log"] != alone_its["log"]) <= 0.25  # mostly identical


def test_mapped_batch_equals_vmapped(batch, batch_scenarios):
    """The default on the CPU (one rollout after another, lax.map) gives the vmapped batch's rollouts."""
    mapped = simulate_batch(stack_scenarios(batch_scenarios), CONFIG)
    a, _ = _split_iterations(jax.tree_util.tree_map(np.asarray, mapped))
    b, _ = _split_iterations(jax.tree_util.tree_map(np.asarray, batch))
    assert tree_allclose(a, b, rtol=BATCH_TOL, atol=BATCH_TOL)
    with pytest.raises(ValueError, match="chunk"):
        simulate_batch(stack_scenarios(batch_scenarios), CONFIG, chunk=0)


def test_queued_batch_equals_vmapped(batch, batch_scenarios):
    """The queued lock step (``chunk="queue"``; the fallen rollout's later solves skipped) gives the
    vmapped batch's rollouts, iteration counts included."""
    queued = simulate_batch(stack_scenarios(batch_scenarios), CONFIG, chunk="queue")
    a, a_its = _split_iterations(jax.tree_util.tree_map(np.asarray, queued))
    b, b_its = _split_iterations(jax.tree_util.tree_map(np.asarray, batch))
    assert tree_allclose(a, b, rtol=BATCH_TOL, atol=BATCH_TOL)
    running = np.asarray(batch.log.running)
    np.testing.assert_array_equal(a_its["log"][running], b_its["log"][running])


def test_batch_follows_time_varying_commands(batch):
    s = summary(batch)
    log = jax.tree_util.tree_map(np.asarray, batch.log)
    # Member 0: pushed at the start of phase 1, ramped 0.5 → 0.8 m/s; back on its command.
    assert not s["fallen"][0]
    assert abs(log.measured[0, -1, 6] - 0.8) <= PUSH_SPEED_TOL
    # Member 1: turning at a yaw rate ramped 0 → 0.5 rad/s, truth 9% heavier than the model.
    assert not s["fallen"][1]
    yaw_d = log.yaw_desired[1, -1]
    assert yaw_d == pytest.approx(0.25 + 0.5 * 0.75, rel=1e-9)  # ∫ψ̇ dt up to the last phase start
    assert abs(log.measured[1, -1, 5] - yaw_d) <= YAW_TOL
    assert abs(np.hypot(*log.measured[1, -1, 6:8]) - 0.5) <= PUSH_SPEED_TOL


def test_fallen_rollout_is_frozen(batch):
    s = summary(batch)
    assert list(s["fallen"]) == [False, False, True]
    assert 1.0 < float(s["fall_time"][2]) < 1.5
    for leaf in jax.tree_util.tree_leaves(batch.log):
        arr = np.asarray(leaf)
        if arr.dtype.kind == "f":
            assert np.all(np.isfinite(arr)), "a fallen member leaked non-finite values"
    log = jax.tree_util.tree_map(lambda x: np.asarray(x)[2], batch.log)
    after = np.asarray(log.division_time) > float(s["fall_time"][2]) + 0.07
    p = np.asarray(log.states.p)[after]
    assert len(p) > 10 and np.all(p == p[-1]), "the fallen state is not frozen"
    assert not np.any(np.asarray(log.running)[np.asarray(log.time) > float(s["fall_time"][2])])
    # The fallen member stops counting solves; the others ran all 12.
    assert list(s["solves"][:2]) == [12, 12] and s["solves"][2] < 12


# The MPC's reach (23) cut to 5 cm: no stance can keep its foot that close to the hip
# while the body moves, so every solve ends at the iteration cap (measured: all 8
# solves before the fall MAX_ITERATIONS, 50 iterations; the reference policy alone
# falls at 1.87 s).  Data, not configuration: the trot's compiled loop runs it.
UNREACHABLE = 0.05


def test_failed_solves_run_the_reference_policy(trot):
    """``on_failure="reference"`` (the default): a solve that fails is counted and the
    phase runs the reference policy (x_d with x̂_0 measured, u_ref), never NaN."""
    from jaxmpc._solver_types import Status

    assert CONFIG.on_failure == "reference"
    size = closed_loop_jit._cache_size()
    sc = _scenario(1.0)
    sc = sc._replace(model=dataclasses.replace(sc.model, lmax_mpc=UNREACHABLE))
    r = simulate(sc, CONFIG)
    assert closed_loop_jit._cache_size() == size
    s = summary(r)
    log = jax.tree_util.tree_map(np.asarray, r.log)
    running = log.running
    assert s["solves"] == np.count_nonzero(running) >= 4
    assert s["failures"] == s["solves"]
    assert np.array_equal(log.failed, running)
    assert np.all(log.status[running] == Status.MAX_ITERATIONS)
    # The plans' multipliers (logged with the default seed, which starts from them) are NaN after a failure:
    # the seed that would start from them starts cold instead.
    multipliers = (log.plan_friction_multiplier, log.plan_reach_multiplier)
    assert all(np.all(np.isnan(m[running])) for m in multipliers)
    for leaf in jax.tree_util.tree_leaves(log._replace(plan_friction_multiplier=None, plan_reach_multiplier=None)):
        if leaf.dtype.kind == "f":
            assert np.all(np.isfinite(leaf))
    # The applied plan is the reference policy: its first state is the measurement and,
    # in the first phase (whose inputs are known: the standing start), X = x_d and U = u_ref.
    np.testing.assert_array_equal(log.plan_X[running][:, 0], log.measured[running])
    ref = build_problem(log.measured[0], np.asarray(sc.footholds), "trot", 0, (1.0, 0.0, 0.0),
                        yaw_d0=float(log.yaw_desired[0]), params=sc.model, weights=sc.weights)
    np.testing.assert_allclose(log.plan_U[0], np.asarray(ref.uref), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(log.plan_X[0, 1:], np.asarray(ref.xd)[1:], rtol=1e-12, atol=1e-12)
    # The truth model ran those forces, held over the phase's divisions.
    K = CONFIG.divisions
    forces = log.plan_U[0].reshape(-1, 4, 2, 3)[:K, :, 1, :]
    np.testing.assert_array_equal(log.forces[0], forces)
    # The same scenario with the default reach converges and runs its solution instead.
    good = jax.tree_util.tree_map(np.asarray, trot.log)
    assert summary(trot)["failures"] == 0 and np.all(good.status[good.running] == Status.SUCCESS)
    assert np.max(np.abs(good.plan_U[0] - log.plan_U[0])) > 1.0


def test_gradient_matches_finite_differences():
    sc = standing_start("trot", 1.0, initial_speed=0.7)  # a transient to track
    config = resolve_config(LoopConfig(duration=0.75, log="summary"), sc)

    def cost(Q, R, values, mass):
        s = sc._replace(weights=dataclasses.replace(sc.weights, Q=Q, R=R),
                        commands=sc.commands._replace(values=values),
                        model=dataclasses.replace(sc.model, mass=mass))
        return closed_loop(s, config).stats.tracking_cost

    args = (jnp.asarray(Weights().Q), jnp.asarray(Weights().R), jnp.asarray(sc.commands.values),
            jnp.asarray(33.0))
    value_and_grad = jax.jit(jax.value_and_grad(cost, argnums=(0, 1, 2, 3)))
    value, grads = value_and_grad(*args)
    assert np.isfinite(float(value)) and float(value) > 0
    for g in grads:
        assert np.all(np.isfinite(np.asarray(g)))
    gQ, gR = np.asarray(grads[0]), np.asarray(grads[1])

    def fd(which, k):
        def f(x):
            a = list(args)
            a[which] = a[which].at[k].set(x)
            return value_and_grad(*a)[0]

        return float(central_difference(f, args[which][k]))

    for which, k, g in ((0, 6, gQ[6]), (1, 5, gR[5])):  # Q on v_x; R on f_z of FR
        ref = fd(which, k)
        assert abs(ref) > 0, "finite difference vanished: pick a weight that matters"
        assert np.sign(g) == np.sign(ref)
        assert abs(g - ref) <= GRAD_RTOL * abs(ref), (which, k, g, ref)


def test_seeds_and_warm_start():
    table = gait_table("trot")
    x0 = np.array([0.0, 0.0, 0.45, 0, 0, 0, 1.0, 0, 0, 0, 0, 0])
    feet = np.asarray(standing_start("trot").footholds)
    p0 = build_problem(x0, feet, "trot", 0, (1.0, 0.0, 0.0))
    p1 = build_problem(x0, feet, "trot", 1, (1.0, 0.0, 0.0))
    rng = np.random.default_rng(0)
    plan = Guess(X=jnp.asarray(rng.normal(size=(9, 12))), U=jnp.asarray(rng.normal(size=(8, 24))),
                 friction_multiplier=jnp.asarray(rng.uniform(size=(8, 4, 4))),
                 reach_multiplier=jnp.asarray(rng.uniform(size=(8, 4))))

    @jax.jit  # one small compile instead of hundreds of eager dispatches
    def seeds(p0, p1, plan):
        hz0, hz1 = (horizon(table, k, n_phases=2, divisions=4) for k in (0, 1))
        shifted = shift_plan(plan, stages_in_first_phase(hz0))
        warm = initial_guess(p1, hz1, LoopConfig(seed="warm"), shifted, jnp.asarray(True))
        dual = initial_guess(p1, hz1, LoopConfig(seed="warm_dual"), shifted, jnp.asarray(True))
        first = initial_guess(p1, hz1, LoopConfig(seed="warm_dual"), shifted, jnp.asarray(False))
        none = jax.tree_util.tree_map(lambda m: jnp.full_like(m, jnp.nan), shifted)._replace(X=shifted.X, U=shifted.U)
        fallback = initial_guess(p1, hz1, LoopConfig(seed="warm_dual"), none, jnp.asarray(True))
        a, b = (initial_guess(p0, hz0, LoopConfig(seed=c), shifted, jnp.asarray(True)) for c in ("A", "B"))
        return warm, dual, first, fallback, a, b, reference_plan(p0)

    warm, dual, first, fallback, a, b, ref = seeds(p0, p1, plan)
    # The first phase of the new horizon is the second of the old; the new last phase is seeded as case D.
    assert np.array_equal(warm.U[:4], plan.U[4:]) and np.array_equal(warm.X[:4], plan.X[4:8])
    assert np.array_equal(warm.U[4:], p1.uref[4:]) and np.array_equal(warm.X[4:], p1.xd[4:])
    assert warm.friction_multiplier is None and warm.reach_multiplier is None  # "warm": the plan only
    # "warm_dual": the same plan, and the multipliers of the stages it keeps; zero (presumed inactive) for the
    # new phase.
    assert np.array_equal(dual.U, warm.U) and np.array_equal(dual.X, warm.X)
    assert np.array_equal(dual.friction_multiplier[:4], plan.friction_multiplier[4:])
    assert np.array_equal(dual.reach_multiplier[:4], plan.reach_multiplier[4:])
    assert np.all(dual.friction_multiplier[4:] == 0.0) and np.all(dual.reach_multiplier[4:] == 0.0)
    assert np.array_equal(first.U, p1.uref)  # no previous plan: case D, no multipliers
    assert np.all(np.isnan(first.friction_multiplier)) and np.all(np.isnan(first.reach_multiplier))
    # After a fallback the plan has no multipliers (NaN): every row starts cold, the new phase's too.
    assert np.all(np.isnan(fallback.friction_multiplier)) and np.all(np.isnan(fallback.reach_multiplier))
    u = lambda g: np.asarray(g.U).reshape(8, 4, 2, 3)  # noqa: E731
    assert np.all(u(a) == 0.0)
    assert np.all(u(b)[:, :, 0] == 0.0) and np.array_equal(u(b)[:, :, 1], u(ref)[:, :, 1])


def test_cycle_seed_moves_the_last_solution_at_the_phase():
    """``seed="cycle"``: the solution at the solve's gait phase one cycle earlier where it starts no worse than
    case D (moved rigidly to the new x̂_0), else case D with cold multipliers; and the rigid motion itself."""
    x0 = np.array([0.3, -0.2, 0.45, 0.01, 0.02, 0.4, 1.0, 0.2, 0.0, 0.1, 0.2, 0.3])
    feet = np.asarray(standing_start("trot").footholds)
    problem = build_problem(x0, feet, "trot", 1, (1.0, 0.0, 0.0))
    options = SolverOptions()
    config = LoopConfig(seed="cycle")
    rng = np.random.default_rng(1)

    @jax.jit
    def seeds(problem):
        sol = solve(problem, options)
        plan = Guess(X=sol.X, U=sol.U, friction_multiplier=sol.friction_multiplier,
                     reach_multiplier=sol.reach_multiplier)
        bad = plan._replace(U=plan.U + 50.0 * jnp.asarray(rng.normal(size=(8, 24))))  # forces off by ~50 N
        empty = empty_cycle(8, plan.X.dtype, config)
        memory = remember(empty, 1, problem, plan, jnp.asarray(True))
        return plan, (from_cycle(memory, 1, problem, options), from_cycle(memory, 0, problem, options),
                      from_cycle(remember(empty, 1, problem, plan, jnp.asarray(False)), 1, problem, options),
                      from_cycle(remember(empty, 1, problem, bad, jnp.asarray(True)), 1, problem, options))

    plan, (same, other_phase, after_failure, worse) = seeds(problem)
    # The same problem one cycle later (no motion): its own solution, multipliers too.
    assert all(np.array_equal(a, b) for a, b in zip(same, plan))
    # No solution at this phase, the phase fell back to the reference policy, or the plan starts worse than
    # case D: case D, every row cold.
    ref = reference_plan(problem)
    for g in (other_phase, after_failure, worse):
        assert np.array_equal(g.X, ref.X) and np.array_equal(g.U, ref.U)
        assert np.all(np.isnan(g.friction_multiplier)) and np.all(np.isnan(g.reach_multiplier))

    # The rigid motion, checked point by point: x̂_0 lands on the new measurement's position and yaw; every
    # position keeps its distance and bearing (turned) from it; world vectors turn; the rest is unchanged.
    turn = 0.7
    x1 = x0.copy()
    x1[[0, 1, 5]] = [2.0, 1.5, x0[5] + turn]
    g = Guess(X=jnp.asarray(rng.normal(size=(9, 12))).at[0].set(x0), U=jnp.asarray(rng.normal(size=(8, 24))),
              friction_multiplier=jnp.asarray(rng.uniform(size=(8, 4, 4))),
              reach_multiplier=jnp.asarray(rng.uniform(size=(8, 4))))
    moved = moved_plan(g, jnp.asarray(x0[[0, 1, 5]]), jnp.asarray(x1[[0, 1, 5]]))
    c, s_ = np.cos(turn), np.sin(turn)
    rot = np.array([[c, -s_], [s_, c]])
    X, U = np.asarray(g.X), np.asarray(g.U).reshape(8, 4, 2, 3)
    mX, mU = np.asarray(moved.X), np.asarray(moved.U).reshape(8, 4, 2, 3)
    np.testing.assert_allclose(mX[0, [0, 1, 5]], x1[[0, 1, 5]], rtol=0, atol=1e-12)
    np.testing.assert_allclose(mX[:, :2] - x1[None, :2], (X[:, :2] - x0[None, :2]) @ rot.T, rtol=0, atol=1e-12)
    np.testing.assert_allclose(mX[:, 6:8], X[:, 6:8] @ rot.T, rtol=0, atol=1e-12)
    np.testing.assert_allclose(mX[:, 5], X[:, 5] + turn, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(mX[:, [2, 3, 4, 8, 9, 10, 11]], X[:, [2, 3, 4, 8, 9, 10, 11]])
    np.testing.assert_allclose(mU[..., :2], U[..., :2] @ rot.T, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(mU[..., 2], U[..., 2])
    np.testing.assert_array_equal(moved.friction_multiplier, g.friction_multiplier)
    np.testing.assert_array_equal(moved.reach_multiplier, g.reach_multiplier)


@pytest.fixture(scope="module")
def case_d():
    """The steady trot with every solve seeded as Table III case D (the paper's seed; no warm start)."""
    return simulate(_scenario(1.0), dataclasses.replace(CONFIG, seed="D"))


@pytest.mark.parametrize("seed", ["warm_dual", "cycle"])
def test_primal_dual_warm_start_runs_the_same_loop(case_d, seed):
    """``seed="warm_dual"`` or ``"cycle"`` changes where each solve starts, not what it converges to; the log
    replays it."""
    scenario, config = _scenario(1.0), dataclasses.replace(CONFIG, seed=seed)
    dual = simulate(scenario, config)
    log = dual.log
    assert int(dual.stats.failures) == 0 and not bool(dual.stats.fallen)
    # On the steady trot every solve converges to the tolerance (1e-6) from either start to the
    # same optimum, so the applied plans, and with them the whole rollout, agree with the case-D
    # loop's to about that: starts differ in where the stopping test catches the iterates.
    # Measured against case D: plans 1.1e-5 ("warm_dual"), 1.5e-6 ("cycle") and 2.2e-5 ("warm");
    # final positions 1.6e-10, 3.0e-11 and 4.7e-10 m.  The bounds are about 5x the largest.  (Right
    # after a hard push they need not agree: the problem is not convex and another start can find
    # another local optimum.)
    np.testing.assert_allclose(log.plan_U, case_d.log.plan_U, rtol=0, atol=WARM_PLAN_TOL)
    np.testing.assert_allclose(dual.final.p, case_d.final.p, rtol=0, atol=WARM_STATE_TOL)
    # The plans' multipliers are logged; the first phase has none before it, the others are seeded with them.
    assert log.plan_friction_multiplier.shape == (12, 8, 4, 4) and log.plan_reach_multiplier.shape == (12, 8, 4)
    assert np.all(np.isfinite(log.plan_friction_multiplier)) and np.all(np.asarray(log.plan_friction_multiplier) >= 0)
    # The replay that time_solves times rebuilds each seed as the loop did: the same solves, iteration for iteration.
    scenario, config = prepare(scenario, config, batched=False)
    problems, guesses = _replay_jit(scenario, log, config=config)
    again = jax.jit(lambda P, G: jax.lax.map(lambda a: solve(a[0], config.solver, a[1]), (P, G)))(problems, guesses)
    assert np.array_equal(np.asarray(again.iterations), np.asarray(log.iterations))
    np.testing.assert_allclose(again.U, log.plan_U, rtol=0, atol=1e-12)
    # What the seeds save (12 solves): case D 91 iterations, "warm_dual" 71, "cycle" 48; "cycle" starts
    # its second gait cycle's solves from the first's solutions and its steady ones converge in 3.
    assert int(np.sum(log.iterations)) <= {"warm_dual": 75, "cycle": 52}[seed]


def test_solves_do_not_depend_on_where_the_robot_walks(trot):
    """The loop's solves moved 1 km away take the same iterations to the same plans (moved back).

    The problem is invariant under horizontal translation, and every solve runs centred on its measured
    position (jaxmpc._solver).  Uncentred, the cost's round-off grows with the distance from the origin and,
    near a solution, decides whether the line search takes the full Newton step: at 1 km one of these 12
    solves took an iteration more (measured).  Moving the data 1 km away and back rounds its positions by
    ~1e-13 m, so the plans need only agree to what that moves them: benchmarks/round_off.py measures centred
    plans within 5e-9 of the origin's for 300 cold trot problems moved 1 km; these agreed bit for bit.
    """
    scenario, config = prepare(_scenario(1.0), CONFIG, batched=False)
    problems, guesses = _replay_jit(scenario, trot.log, config=config)
    offset = jnp.array([1000.0, -700.0])
    far = jax.vmap(lambda p: translated(p, -offset))(problems)
    far_guesses = guesses._replace(X=guesses.X.at[..., :2].add(offset))
    run = jax.jit(lambda P, G: jax.lax.map(lambda a: solve(a[0], config.solver, a[1]), (P, G)))
    near, away = run(problems, guesses), run(far, far_guesses)
    assert np.array_equal(np.asarray(away.iterations), np.asarray(near.iterations))
    np.testing.assert_allclose(away.U, near.U, rtol=0, atol=1e-8)
    np.testing.assert_allclose(np.asarray(away.X[..., :2]) - np.asarray(offset), near.X[..., :2], rtol=0, atol=1e-9)
    np.testing.assert_allclose(away.X[..., 2:], near.X[..., 2:], rtol=0, atol=1e-9)


def test_command_schedule_interpolation():
    times, values = jnp.array([1.0, 2.0, 2.0, 3.0]), jnp.array([[0.0], [1.0], [5.0], [7.0]])
    t = jnp.array([0.0, 1.0, 1.5, 2.0, 2.5, 3.0, 9.0])
    interp_jit = jax.jit(interp)
    assert np.allclose(interp_jit(t, times, values)[:, 0], [0.0, 0.0, 0.5, 5.0, 6.0, 7.0, 7.0])
    grad = jax.jit(jax.grad(lambda v: jnp.sum(interp_jit(t, times, v))))(values)
    assert np.all(np.isfinite(grad))
    assert np.allclose(interp_jit(t, jnp.array([0.5]), jnp.array([[2.0]]))[:, 0], 2.0)


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda: standing_start("gallop", 1.0), "unknown gait"),
        (lambda: simulate(standing_start("trot", 1.0)._replace(footholds=np.zeros((3, 3))), CONFIG), "footholds"),
        (lambda: simulate(standing_start("trot", 1.0)._replace(
            state=TruthState(p=np.array([0.0, np.nan, 0.45]), q=np.array([1.0, 0, 0, 0]), v=np.zeros(3),
                             w=np.zeros(3))), CONFIG), "state.p"),
        (lambda: LoopConfig(duration=-1.0), "duration"),
        (lambda: LoopConfig(seed="E"), "seed"),
        (lambda: LoopConfig(divisions=0), "divisions"),
        (lambda: LoopConfig(angular_rate="world"), "angular_rate"),
        (lambda: simulate(standing_start("trot", 1.0, commands=ramp_commands([2.0, 1.0], [0.5, 1.0])), CONFIG),
         "non-decreasing"),
        (lambda: simulate(standing_start("trot", 1.0, pushes=make_pushes([-1.0], [[1.0, 0, 0]])), CONFIG),
         "pushes.times"),
        (lambda: simulate(standing_start("trot", 1.0)._replace(gait="canter"), CONFIG), "unknown gait"),
        (lambda: simulate(standing_start("trot", 1.0)._replace(
            truth=dataclasses.replace(Params(), gravity=np.zeros(3))), CONFIG), "truth.gravity"),
        (lambda: simulate(standing_start("trot", 1.0)._replace(model=dataclasses.replace(Params(), arm_lag=2.0)),
                          CONFIG), "model.arm_lag"),
        (lambda: simulate_batch(standing_start("trot", 1.0), CONFIG), "batch"),
        (lambda: simulate(standing_start("trot", 1.0), CONFIG, timing="sometimes"), "timing"),
        (lambda: simulate_batch(stack_scenarios([standing_start("trot", 1.0)]), CONFIG, devices="all"), "devices"),
        (lambda: simulate_batch(stack_scenarios([standing_start("trot", 1.0)]), CONFIG, devices=[0, 1]), "devices"),
        (lambda: simulate_batch(stack_scenarios([standing_start("trot", 1.0)]), CONFIG, devices=[]), "devices"),
    ],
)
def test_bad_inputs_raise(make, message):
    with pytest.raises(ValueError, match=message):
        make()


def test_progress_runs_the_same_loop_in_pieces(trot, capsys):
    """``simulate(..., progress=True)`` runs the phases in host-side pieces with a bar: the same rollout, exactly."""
    pieces = simulate(_scenario(1.0), CONFIG, progress=True)
    assert "simulating" in capsys.readouterr().err  # tqdm's bar
    ours, theirs = jax.tree_util.tree_leaves(pieces), jax.tree_util.tree_leaves(trot)
    assert len(ours) == len(theirs)
    for a, b in zip(ours, theirs):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(ValueError, match="progress"):
        simulate(standing_start("trot", 1.0), CONFIG, progress="yes")
