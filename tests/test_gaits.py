"""Gaits and horizons (SPEC §4): phases tile the period, masks match timings."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmpc
from jaxmpc._gaits import GAITS, MAX_PHASES, gait_table, horizon, make_gait

# Event times are sums/products of decimal fractions: exact up to round-off.
TIME_TOL = 1e-12

REFERENCES = ["trot_v0.5_N2_K4", "bound_v1.0_N2_K4", "rotary_gallop_v1.0_N3_K4"]


@pytest.mark.parametrize("name", list(GAITS))
def test_phases_tile_period(name):
    gait = GAITS[name]
    table = gait_table(gait)
    n = int(table.n_phases)
    assert 1 <= n <= MAX_PHASES
    assert table.start[0] == 0.0
    np.testing.assert_allclose(np.sum(table.duration[:n]), gait.period, atol=TIME_TOL)
    np.testing.assert_allclose(table.start[1:n], np.cumsum(table.duration[: n - 1]), atol=TIME_TOL)
    assert np.all(table.duration[:n] > 0) and np.all(table.duration[n:] == 0)
    assert not table.contact[n:].any() and not table.touchdown[n:].any()


@pytest.mark.parametrize("name", list(GAITS))
def test_masks_match_offsets_and_durations(name):
    gait = GAITS[name]
    table = gait_table(gait)
    n = int(table.n_phases)
    # Independent check: sample times inside each phase and ask the timing directly.
    for k in range(n):
        for frac in (0.1, 0.5, 0.9):
            t = table.start[k] + frac * table.duration[k]
            for j in range(4):
                in_stance = (t - gait.offsets[j] * gait.period) % gait.period < gait.stance[j]
                assert table.contact[k, j] == in_stance, (name, k, j)
    # Each foot is in stance for exactly T_S,j per period, and touches down once.
    stance_time = (table.contact[:n] * table.duration[:n, None]).sum(axis=0)
    np.testing.assert_allclose(stance_time, gait.stance, atol=TIME_TOL)
    always = np.asarray(gait.stance) >= gait.period
    np.testing.assert_array_equal(table.touchdown[:n].sum(axis=0), np.where(always, 0, 1))


@pytest.mark.parametrize("name", list(GAITS))
@pytest.mark.parametrize("divisions", [1, 4])
def test_horizon_durations_and_padding(name, divisions):
    gait = GAITS[name]
    table = gait_table(gait)
    n = int(table.n_phases)
    N = gait.n_phases
    for phase in range(n):
        hz = horizon(table, phase, n_phases=N, divisions=divisions)
        expect = sum(table.duration[(phase + m) % n] for m in range(N))
        np.testing.assert_allclose(float(jnp.sum(hz.dt)), expect, atol=TIME_TOL)
        np.testing.assert_allclose(np.asarray(hz.t_nodes)[-1], expect, atol=TIME_TOL)
        n_st = int(hz.n_stages)
        dt = np.asarray(hz.dt)
        assert np.all(dt[:n_st] > 0) and np.all(dt[n_st:] == 0)
        # Padding stages are inert: no contact, no continuity, phase -1.
        assert not np.asarray(hz.contact)[n_st:].any()
        assert not np.asarray(hz.link)[max(n_st - 1, 0):].any()
        assert np.all(np.asarray(hz.phase_id)[n_st:] == -1)
        # A flight phase gets one division, a stance phase K.
        for m in range(N):
            p = (phase + m) % n
            k = divisions if table.contact[p].any() else 1
            assert np.sum(np.asarray(hz.horizon_phase) == m) == k
        # Feet already down: in stance now without touching down now.
        np.testing.assert_array_equal(np.asarray(hz.fixed), table.contact[phase] & ~table.touchdown[phase])


@pytest.mark.parametrize("ref", REFERENCES)
def test_horizon_matches_reference(ref, reference):
    d = reference(ref)
    g = make_gait(str(d["gait_name"]), float(d["gait_period"]), d["gait_offsets"], d["gait_stance"])
    hz = horizon(gait_table(g), int(d["phase_index"]), n_phases=int(d["N"]), divisions=int(d["K"]))
    np.testing.assert_allclose(np.asarray(hz.dt), d["dt"], atol=1e-9)
    np.testing.assert_array_equal(np.asarray(hz.contact), d["contact"])
    np.testing.assert_array_equal(np.asarray(hz.link), d["link"])
    np.testing.assert_array_equal(np.asarray(hz.phase_id), d["phase_id"])
    np.testing.assert_allclose(np.asarray(hz.t_nodes), d["t_nodes"], atol=1e-9)
    np.testing.assert_allclose(np.asarray(hz.touchdown_rel), d["touchdown_rel"], atol=1e-9)


def test_horizon_structure_is_data():
    """One compiled horizon serves every gait and phase (vmap over stacked tables)."""
    names = ["trot", "bound_flight", "pronk", "stand"]
    tables = jax.tree_util.tree_map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]),
                                    *[gait_table(n) for n in names])
    fn = jax.jit(jax.vmap(lambda t, p: horizon(t, p, n_phases=2, divisions=4)))
    batched = fn(tables, jnp.array([1, 2, 0, 0]))
    for i, (name, phase) in enumerate(zip(names, [1, 2, 0, 0])):
        single = horizon(gait_table(name), phase, n_phases=2, divisions=4)
        for a, b in zip(jax.tree_util.tree_leaves(single), jax.tree_util.tree_leaves(batched)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b)[i])


def test_user_defined_gait():
    g = make_gait("gallop_mine", 0.5, (0.0, 0.1, 0.5, 0.6), (0.2, 0.2, 0.15, 0.15), n_phases=3)
    table = gait_table(g)
    np.testing.assert_allclose(np.sum(table.duration[: int(table.n_phases)]), 0.5, atol=TIME_TOL)
    assert jaxmpc.get_gait(g) is g


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(period=0.0), "period"),
        (dict(period=-0.5), "period"),
        (dict(offsets=(0, 0.5, 0.5, 1.0)), "offsets"),
        (dict(offsets=(0, 0.5, -0.1, 0)), "offsets"),
        (dict(offsets=(0, 0.5, 0.5)), "offsets"),
        (dict(stance=(0.25, 0.25, 0.0, 0.25)), "stance"),
        (dict(stance=(0.25, -0.1, 0.25, 0.25)), "stance"),
        (dict(stance=(0.25, 0.25, 0.25)), "stance"),
        (dict(stance=0.75), "stance"),
        (dict(n_phases=0), "n_phases"),
    ],
)
def test_bad_gait_raises(kwargs, match):
    args = dict(name="g", period=0.5, offsets=(0, 0.5, 0.5, 0), stance=0.25)
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        make_gait(**args)


def test_unknown_gait_name():
    with pytest.raises(ValueError, match="unknown gait 'gallumph'"):
        jaxmpc.get_gait("gallumph")
