"""Gaits and the MPC horizon (paper Sec. III-B, SPEC §4).

A gait is a period ``T_P`` and, per foot (FR, FL, HR, HL), a touchdown
offset (fraction of the period) and a stance duration ``T_S,j`` in seconds.
Phases are the intervals between consecutive touchdown/lift-off events; phase
0 starts at time 0 of the cycle and phases are numbered in time order.

**Structure is data, not shape.**  A gait becomes a :class:`GaitTable` of
fixed-size arrays (``MAX_PHASES`` rows, padded), and a horizon of ``N`` phases
with ``K`` divisions per stance phase (1 per flight phase, Sec. III-B) becomes
a :class:`Horizon` of exactly ``T = N·K`` stages with per-stage ``Δt`` and
contact masks; unused stages have ``Δt = 0`` and no contact.  One compiled
program therefore serves every gait and every phase, and a batch may mix
gaits.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

__all__ = [
    "GAITS",
    "Gait",
    "GaitTable",
    "Horizon",
    "MAX_PHASES",
    "gait_table",
    "get_gait",
    "horizon",
    "make_gait",
    "node_times",
]

#: Rows of a :class:`GaitTable`: 4 touchdowns + 4 lift-offs + the cycle start.
MAX_PHASES = 9

# Event times closer than this (s) are one event: offsets are given to a few
# decimals, so products like 0.6 · 0.4 differ from 0.24 only by round-off.
_EVENT_TOL = 1e-9


@dataclasses.dataclass(frozen=True)
class Gait:
    """A fixed-timing gait (hashable, Python-level description).

    Attributes:
        name: identifier, e.g. ``"trot"``.
        period: gait period T_P, s.
        offsets: 4 touchdown offsets as fractions of the period in [0, 1).
        stance: 4 stance durations T_S,j, s, each in (0, T_P].
        n_phases: default horizon length N in phases (paper: 2, gallops 3).
    """

    name: str
    period: float
    offsets: tuple[float, float, float, float]
    stance: tuple[float, float, float, float]
    n_phases: int = 2


class GaitTable(NamedTuple):
    """A gait as fixed-size arrays (``P = MAX_PHASES`` rows, padded).

    Attributes:
        n_phases: () int32, number of real phases in a cycle.
        start: (P,) phase start times within the cycle, s.
        duration: (P,) phase durations, s (0 for padding rows).
        contact: (P, 4) bool, feet in stance during the phase.
        touchdown: (P, 4) bool, feet touching down at the phase start.
        period: () gait period T_P, s.
        offsets: (4,) touchdown offsets, fraction of the period.
        stance: (4,) stance durations T_S,j, s.
    """

    n_phases: jnp.ndarray
    start: jnp.ndarray
    duration: jnp.ndarray
    contact: jnp.ndarray
    touchdown: jnp.ndarray
    period: jnp.ndarray
    offsets: jnp.ndarray
    stance: jnp.ndarray


class Horizon(NamedTuple):
    """The next N phases as T = N·K stages (SPEC §4).

    Attributes:
        dt: (T,) stage durations Δt_i, s (0 for padding).
        contact: (T, 4) bool stance masks.
        link: (T-1, 4) bool, continuity (25) between stages i and i+1 for foot j.
        phase_id: (T,) int32 gait phase of each stage (-1 for padding).
        horizon_phase: (T,) int32 horizon phase 0…N-1 of each stage (-1 for padding).
        t_nodes: (T+1,) node times relative to now, s.
        touchdown_rel: (T, 4) touchdown time (relative to now, s) of the stance
            each stage belongs to; negative for a stance begun before now; NaN
            for swing.
        touchdown_node: (T, 4) int32 node index of that touchdown; -1 when the
            stance began before now or the foot swings.
        fixed: (4,) bool, feet already on the ground now (their foothold is
            kept, SPEC §7).
        n_stages: () int32, number of real stages.
    """

    dt: jnp.ndarray
    contact: jnp.ndarray
    link: jnp.ndarray
    phase_id: jnp.ndarray
    horizon_phase: jnp.ndarray
    t_nodes: jnp.ndarray
    touchdown_rel: jnp.ndarray
    touchdown_node: jnp.ndarray
    fixed: jnp.ndarray
    n_stages: jnp.ndarray


def make_gait(name: str, period: float, offsets, stance, n_phases: int = 2) -> Gait:
    """Build and validate a user-defined :class:`Gait`.

    Args:
        name: identifier.
        period: T_P > 0, s.
        offsets: 4 touchdown offsets in [0, 1), fraction of the period.
        stance: a scalar or 4 stance durations in (0, T_P], s.
        n_phases: default horizon N ≥ 1.

    Raises:
        ValueError: naming the offending argument.
    """
    try:
        period = float(period)
    except (TypeError, ValueError):
        raise ValueError(f"period must be a number, got {period!r}") from None
    if not math.isfinite(period) or period <= 0:
        raise ValueError(f"period must be positive and finite, got {period!r}")
    off = np.asarray(offsets, dtype=np.float64)
    if off.shape != (4,):
        raise ValueError(f"offsets must have 4 entries (FR, FL, HR, HL), got shape {off.shape}")
    if not np.all(np.isfinite(off)) or np.any(off < 0) or np.any(off >= 1):
        raise ValueError(f"offsets must lie in [0, 1), got {off.tolist()}")
    st = np.broadcast_to(np.asarray(stance, dtype=np.float64), (4,)) if np.ndim(stance) == 0 else np.asarray(stance, dtype=np.float64)
    if st.shape != (4,):
        raise ValueError(f"stance must be a scalar or have 4 entries, got shape {st.shape}")
    if not np.all(np.isfinite(st)) or np.any(st <= 0):
        raise ValueError(f"stance durations must be positive, got {st.tolist()}")
    if np.any(st > period * (1 + 1e-12)):
        raise ValueError(f"stance durations must not exceed the period {period}, got {st.tolist()}")
    if not isinstance(n_phases, (int, np.integer)) or n_phases < 1:
        raise ValueError(f"n_phases must be a positive integer, got {n_phases!r}")
    return Gait(str(name), period, tuple(float(v) for v in off), tuple(float(v) for v in st), int(n_phases))


#: The gait library with the default timings of SPEC §4 (legs FR, FL, HR, HL).
GAITS: dict[str, Gait] = {
    g.name: g
    for g in (
        make_gait("stand", 0.5, (0, 0, 0, 0), 0.5),
        make_gait("trot", 0.5, (0, 0.5, 0.5, 0), 0.25),
        make_gait("flying_trot", 0.4, (0, 0.5, 0.5, 0), 0.16),
        make_gait("pace", 0.35, (0, 0.5, 0, 0.5), 0.175),
        make_gait("bound", 0.4, (0, 0, 0.5, 0.5), 0.20),
        make_gait("bound_flight", 0.4, (0, 0, 0.5, 0.5), 0.12),
        make_gait("pronk", 0.5, (0, 0, 0, 0), 0.25),
        make_gait("rotary_gallop", 0.4, (0.5, 0.6, 0.1, 0), 0.16, n_phases=3),
        make_gait("transverse_gallop", 0.4, (0.6, 0.5, 0.1, 0), 0.16, n_phases=3),
    )
}


def get_gait(gait: str | Gait) -> Gait:
    """Return a library gait by name (or a :class:`Gait` unchanged).

    Raises:
        ValueError: for an unknown name, listing the known ones.
    """
    if isinstance(gait, Gait):
        return gait
    if not isinstance(gait, str) or gait not in GAITS:
        raise ValueError(f"unknown gait {gait!r}; known gaits: {', '.join(GAITS)}")
    return GAITS[gait]


def _events(gait: Gait) -> np.ndarray:
    period = gait.period
    times = [0.0]
    for off, ts in zip(gait.offsets, gait.stance):
        if ts < period - _EVENT_TOL:  # a foot always down has no events
            times.append(off * period)
            times.append((off * period + ts) % period)
    times = np.sort(np.mod(np.asarray(times), period))
    merged = [times[0]]
    for t in times[1:]:
        if t - merged[-1] > _EVENT_TOL and period - t > _EVENT_TOL:
            merged.append(t)
    return np.asarray(merged)


def gait_table(gait: str | Gait) -> GaitTable:
    """Turn a gait into its fixed-size phase table (Sec. III-B).

    Args:
        gait: a library name or a :class:`Gait`.

    Returns:
        A :class:`GaitTable` of numpy-backed arrays (float64 where floating).
    """
    gait = get_gait(gait)
    period = gait.period
    events = _events(gait)
    n = len(events)
    ends = np.append(events[1:], period)
    start = np.zeros(MAX_PHASES)
    duration = np.zeros(MAX_PHASES)
    contact = np.zeros((MAX_PHASES, 4), dtype=bool)
    touchdown = np.zeros((MAX_PHASES, 4), dtype=bool)
    for k in range(n):
        start[k], duration[k] = events[k], ends[k] - events[k]
        mid = 0.5 * (events[k] + ends[k])
        for j, (off, ts) in enumerate(zip(gait.offsets, gait.stance)):
            contact[k, j] = ts >= period - _EVENT_TOL or (mid - off * period) % period < ts
            d = (events[k] - off * period) % period
            touchdown[k, j] = ts < period - _EVENT_TOL and min(d, period - d) < _EVENT_TOL
    return GaitTable(
        n_phases=np.asarray(n, dtype=np.int32),
        start=start,
        duration=duration,
        contact=contact,
        touchdown=touchdown,
        period=np.asarray(period),
        offsets=np.asarray(gait.offsets),
        stance=np.asarray(gait.stance),
    )


def node_times(dt):
    """``t`` (T+1,): node times ``t_i = Σ_{k<i} Δt_k`` of a horizon with step sizes ``dt`` (T,)."""
    return jnp.concatenate([jnp.zeros(1, dt.dtype), jnp.cumsum(dt)])


def horizon(table: GaitTable, phase_index, *, n_phases: int, divisions: int) -> Horizon:
    """Encode the next ``n_phases`` phases from ``phase_index`` as T = N·K stages.

    Pure JAX: ``table`` and ``phase_index`` may be traced (vmap over gaits and
    phases); ``n_phases`` (N) and ``divisions`` (K) are static.

    Args:
        table: the gait's :class:`GaitTable`.
        phase_index: () int, the phase that starts now (taken modulo the
            number of phases).
        n_phases: N, phases in the horizon.
        divisions: K, divisions per stance phase (a flight phase gets 1).

    Returns:
        The :class:`Horizon`.
    """
    n_total = n_phases * divisions
    count = jnp.asarray(table.n_phases)
    ph = jnp.mod(jnp.asarray(phase_index) + jnp.arange(n_phases), count)  # (N,)
    dur = jnp.asarray(table.duration)[ph]
    con = jnp.asarray(table.contact)[ph]
    tdn = jnp.asarray(table.touchdown)[ph]
    k = jnp.where(jnp.any(con, axis=-1), divisions, 1)  # (N,) divisions per phase
    first_stage = jnp.cumsum(k) - k
    t_start = jnp.cumsum(dur) - dur
    n_stages = jnp.sum(k)
    s = jnp.arange(n_total)
    valid = s < n_stages
    hp = jnp.sum(s[:, None] >= first_stage[None, :], axis=-1) - 1  # (T,)
    hp = jnp.clip(hp, 0, n_phases - 1)
    dt = jnp.where(valid, dur[hp] / k[hp], 0.0)
    div = s - first_stage[hp]
    contact = con[hp] & valid[:, None]
    t_nodes = node_times(dt)

    # Touchdown of the stance each stage belongs to: the time since the foot
    # last touched down follows from the gait timing alone.
    period = jnp.asarray(table.period)
    off_t = jnp.asarray(table.offsets) * period
    since = jnp.mod(jnp.asarray(table.start)[ph][:, None] - off_t[None, :], period)  # (N, 4)
    since = jnp.where(tdn, 0.0, since)
    td_phase = t_start[:, None] - since  # (N, 4)
    td_rel = jnp.where(contact, td_phase[hp], jnp.nan)
    fixed = con[0] & ~tdn[0]
    # The node at which a stance in the horizon began: stance continuing
    # across horizon phases keeps the node of the phase where it touched down.
    node_n = []
    current = jnp.full(4, -1, dtype=jnp.int32)
    for n in range(n_phases):
        current = jnp.where(tdn[n], first_stage[n].astype(jnp.int32), jnp.where(con[n], current, -1))
        node_n.append(current)
    node_n = jnp.stack(node_n)  # (N, 4)
    td_node = jnp.where(contact, node_n[hp], -1)
    touch_next = (div[1:] == 0)[:, None] & tdn[hp[1:]]
    link = contact[:-1] & contact[1:] & ~touch_next
    phase_id = jnp.where(valid, ph[hp], -1).astype(jnp.int32)
    return Horizon(
        dt=dt,
        contact=contact,
        link=link,
        phase_id=phase_id,
        horizon_phase=jnp.where(valid, hp, -1).astype(jnp.int32),
        t_nodes=t_nodes,
        touchdown_rel=td_rel,
        touchdown_node=td_node.astype(jnp.int32),
        fixed=fixed,
        n_stages=n_stages.astype(jnp.int32),
    )
