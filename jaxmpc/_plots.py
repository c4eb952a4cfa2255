"""Plots of closed-loop rollouts: states, footfalls (paper Fig. 5), a GIF of the body, and the
reproduction's figures (SPEC §9: Figs. 6, 7, 10 and 11).

The rollout plots take a :class:`~jaxmpc.Rollout` simulated with
``log="full"`` (``index=`` picks one member of a batched rollout); the
reproduction's figures take what :mod:`jaxmpc._reproduce_experiments` measured from such
rollouts (:func:`trajectory`, :func:`touchdown_footholds` and the time series
built from them).  Every plot writes one file.  Figures are built on
:class:`matplotlib.figure.Figure` with the Agg canvas directly: no pyplot, no
backend switch, no global state.

Conventions as in the library (SPEC §1): SI units, world frame x forward,
y left, z up; Euler angles Z-Y-X ``(roll, pitch, yaw)``; legs FR, FL, HR, HL.
"""

from __future__ import annotations

import os
from typing import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import to_rgb
from matplotlib.figure import Figure

from jaxmpc._files import atomic_write, save_figure
from jaxmpc._params import Params
from jaxmpc._rotations import quat_to_rot, rot_to_euler

__all__ = [
    "plot_states",
    "plot_footfalls",
    "animate_rollout",
    "plot_series",
    "plot_case_footsteps",
    "plot_case_times",
    "rollout_member",
    "trajectory",
    "touchdown_footholds",
]

LEGS = ("FR", "FL", "HR", "HL")
_LEG_COLORS = ("tab:red", "tab:blue", "tab:orange", "tab:green")
_DPI = 100  # of every saved image but the GIF (animate_rollout's dpi=)
_GRID_LW = 0.3  # grid line width, points
_REFERENCE_LW = 0.9  # dashed desired or commanded values, points
_ZERO_LW = 0.6  # the zero line of plot_series' angle panel, points
_FOOTHOLD_ALPHA = 0.6  # opacity of the touchdown markers
_BAR_WIDTH = 0.2  # of one case's bar in plot_case_times; gaits are 1 apart
_BAR_CAPSIZE = 3  # error-bar caps, points


def _figure(**kwargs) -> Figure:
    fig = Figure(**kwargs)
    FigureCanvasAgg(fig)
    return fig


def rollout_member(tree, index):
    """One rollout of a (possibly batched) rollout, as numpy arrays."""
    batched = np.ndim(tree.stats.fallen) > 0
    if batched and index is None:
        raise ValueError("a batched rollout needs index= to pick one member")
    if not batched and index is not None:
        raise ValueError("index= is only for batched rollouts")
    pick = (lambda x: np.asarray(x)[index]) if batched else np.asarray
    return jax.tree_util.tree_map(pick, tree._replace(wall_seconds=None, solve_seconds=None))


def _log(rollout, index):
    r = rollout_member(rollout, index)
    if r.log is None:
        raise ValueError("plots need a rollout simulated with LoopConfig(log='full')")
    return r


# The library's rotations (jax.numpy, one quaternion at a time), over (n, 4) quaternions.
_rotation_matrices = jax.jit(jax.vmap(quat_to_rot))
_euler_angles = jax.jit(jax.vmap(lambda q: rot_to_euler(quat_to_rot(q))))


def _as_numpy(fn, q):
    """``fn`` of (n, 4) quaternions in the default float precision, as a writable numpy array."""
    return np.array(fn(jnp.asarray(np.asarray(q))), dtype=np.float64)


def trajectory(r):
    """Time series at t = 0 and every division end while running.

    Args:
        r: one full-log rollout (numpy arrays, e.g. from :func:`rollout_member`).

    Returns:
        ``(t, p, v, euler, v_d)``: times (s), CoM position (m) and velocity (m/s),
        Z-Y-X Euler angles ``(roll, pitch, yaw)`` (rad, yaw unwrapped) and the
        desired velocity (m/s), one row a sample.
    """
    log = r.log
    run = np.asarray(log.running)
    K = log.division_time.shape[1]
    keep = np.concatenate([[True], np.repeat(run, K)])  # t = 0, then every division while running
    t = np.concatenate([[0.0], log.division_time.reshape(-1)])[keep]
    p = np.concatenate([r.initial.p[None], log.states.p.reshape(-1, 3)])[keep]
    v = np.concatenate([r.initial.v[None], log.states.v.reshape(-1, 3)])[keep]
    q = np.concatenate([r.initial.q[None], log.states.q.reshape(-1, 4)])
    v_d = np.concatenate([log.desired_velocity[:1, 0], log.desired_velocity.reshape(-1, 3)])[keep]
    euler = _as_numpy(_euler_angles, q)[keep]  # all of the log: one shape, one compilation, per loop layout
    euler[:, 2] = np.unwrap(euler[:, 2])
    return t, p, v, euler, v_d


def plot_states(rollout, path, *, index=None, params: Params | None = None, title: str | None = None) -> str:
    """Position, velocity, roll/pitch and yaw against time, with the desired values.

    The desired position integrates the desired velocity from the initial
    CoM (x, y) and holds z0; roll and pitch are desired zero; the desired yaw
    is the solve's ψ_d,0 at each phase start.

    Args:
        rollout: a full-log :class:`~jaxmpc.Rollout`.
        path: output image file (format from the extension, e.g. ``.png``).
        index: member of a batched rollout.
        params: parameters for z0 (default Table II).
        title: figure title.

    Returns:
        ``path``.
    """
    r = _log(rollout, index)
    z0 = float((Params() if params is None else params).z0)
    t, p, v, euler, v_d = trajectory(r)
    dt = np.diff(t, prepend=t[0])
    p_d = p[0, :2] + np.cumsum(v_d[:, :2] * dt[:, None], axis=0)
    run = np.asarray(r.log.running)
    t_ph = np.asarray(r.log.time)[run]
    yaw_d = np.asarray(r.log.yaw_desired)[run]

    fig = _figure(figsize=(11, 8), layout="constrained")
    axes = fig.subplots(3, 2, sharex=True)
    labels = ("x", "y", "z")
    for k, c in enumerate(("tab:blue", "tab:orange", "tab:green")):
        axes[0, 0].plot(t, p[:, k], color=c, label=f"{labels[k]}")
        desired = p_d[:, k] if k < 2 else np.full_like(t, z0)
        axes[0, 0].plot(t, desired, color=c, ls="--", lw=_REFERENCE_LW)
        axes[0, 1].plot(t, v[:, k], color=c, label=f"v{labels[k]}")
        axes[0, 1].plot(t, v_d[:, k], color=c, ls="--", lw=_REFERENCE_LW)
    axes[0, 0].set_ylabel("position (m)")
    axes[0, 1].set_ylabel("velocity (m/s)")
    speed = np.hypot(v[:, 0], v[:, 1])
    axes[1, 0].plot(t, speed, label="‖v_xy‖")
    axes[1, 0].plot(t, np.hypot(v_d[:, 0], v_d[:, 1]), ls="--", label="desired")
    axes[1, 0].set_ylabel("speed (m/s)")
    axes[1, 1].plot(t, p[:, 2], label="z")
    axes[1, 1].axhline(z0, ls="--", color="k", lw=0.8, label="z0")
    axes[1, 1].set_ylabel("height (m)")
    axes[2, 0].plot(t, euler[:, 0], label="roll")
    axes[2, 0].plot(t, euler[:, 1], label="pitch")
    axes[2, 0].axhline(0.0, ls="--", color="k", lw=0.8)
    axes[2, 0].set_ylabel("angle (rad)")
    axes[2, 1].plot(t, euler[:, 2], label="yaw")
    axes[2, 1].step(t_ph, yaw_d, where="post", ls="--", label="desired yaw ψ_d,0")
    axes[2, 1].set_ylabel("yaw (rad)")
    for ax in axes.flat:
        ax.grid(True, lw=_GRID_LW)
        ax.legend(fontsize=7, loc="best")
    for ax in axes[-1]:
        ax.set_xlabel("time (s)")
    if bool(r.stats.fallen):
        for ax in axes.flat:
            ax.axvline(float(r.stats.fall_time), color="r", lw=1.0)
    if title:
        fig.suptitle(title)
    save_figure(fig, path, _DPI)
    return os.fspath(path)


def touchdown_footholds(r):
    """(leg, x, y) of every touchdown while running, relative to the CoM in the heading frame."""
    log = r.log
    contact = np.asarray(log.contact, dtype=bool)
    run = np.asarray(log.running, dtype=bool)
    prev = np.concatenate([np.zeros((1, 4), bool), contact[:-1]])
    out = []
    for n in np.flatnonzero(run):
        com = np.asarray(log.measured[n, :3])
        yaw = float(log.measured[n, 5])
        c, s = np.cos(yaw), np.sin(yaw)
        for j in range(4):
            if contact[n, j] and not prev[n, j]:
                d = np.asarray(log.footholds[n, j, :2]) - com[:2]
                out.append((j, c * d[0] + s * d[1], -s * d[0] + c * d[1]))
    return out


def _scatter_footholds(ax, points, *, size, labelled):
    """Touchdown footholds ``(leg, x, y)`` as markers of ``size`` (points²), one colour a leg."""
    for j, color in enumerate(_LEG_COLORS):
        pts = np.array([(x, y) for leg, x, y in points if leg == j]).reshape(-1, 2)
        ax.scatter(pts[:, 0], pts[:, 1], s=size, alpha=_FOOTHOLD_ALPHA, color=color,
                   label=LEGS[j] if labelled else None)


def plot_footfalls(rollouts, path, *, labels: Sequence[str] | None = None, params: Params | None = None,
                   index=None) -> str:
    """Footholds relative to the CoM at touchdown, per gait (paper Fig. 5).

    Args:
        rollouts: one full-log rollout, a sequence of them, or a mapping
            ``label -> rollout`` (one panel each).  A batched rollout gives
            one panel per member (or only ``index``).
        path: output image file.
        labels: panel titles for a sequence.
        params: body geometry for the hip markers (default Table II).
        index: member of a batched rollout.

    Returns:
        ``path``.
    """
    if isinstance(rollouts, Mapping):
        labels, items = list(rollouts.keys()), [(r, index) for r in rollouts.values()]
    elif isinstance(rollouts, (list, tuple)) and not hasattr(rollouts, "stats"):  # a Rollout is a tuple too
        items = [(r, index) for r in rollouts]
    elif np.ndim(rollouts.stats.fallen) > 0 and index is None:
        items = [(rollouts, b) for b in range(np.shape(rollouts.stats.fallen)[0])]
    else:
        items = [(rollouts, index)]
    if labels is None:
        labels = [f"rollout {k}" for k in range(len(items))]
    if len(labels) != len(items):
        raise ValueError(f"got {len(labels)} labels for {len(items)} rollouts")
    params = Params() if params is None else params
    hx, hy = float(params.body_length) / 2, float(params.body_width) / 2
    hips = np.array([[hx, -hy], [hx, hy], [-hx, -hy], [-hx, hy]])

    fig = _figure(figsize=(4.2 * len(items), 4.2), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, len(items), squeeze=False)[0])
    for ax, (r, idx), label in zip(axes, items, labels):
        m = _log(r, idx)
        _scatter_footholds(ax, touchdown_footholds(m), size=10, labelled=True)
        ax.scatter(hips[:, 0], hips[:, 1], marker="x", color="k", s=40, label="hips")
        ax.plot([hx, hx, -hx, -hx, hx], [hy, -hy, -hy, hy, hy], color="k", lw=0.6)
        ax.scatter([0.0], [0.0], marker="+", color="k", s=60)
        ax.set_aspect("equal")
        ax.set_xlabel("forward (m)")
        ax.set_ylabel("left (m)")
        ax.set_title(label)
        ax.grid(True, lw=_GRID_LW)
        ax.legend(fontsize=7, loc="upper right")
    save_figure(fig, path, _DPI)
    return os.fspath(path)


def _box_edges(p, R, length, width, height):
    sx, sy, sz = length / 2, width / 2, height / 2
    corners = np.array([[x, y, z] for x in (-sx, sx) for y in (-sy, sy) for z in (-sz, sz)])
    world = p[None, :] + corners @ R.T
    edges = [(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1]
    return world, edges


def animate_rollout(rollout, path, *, index=None, params: Params | None = None, fps: float | None = None,
                    stride: int = 1, speed: float = 1.0, force_scale: float | None = None, body_height: float = 0.1,
                    dpi: int = 60) -> str:
    """A GIF of the body (box), legs, stance feet and force arrows, one frame per division.

    By default it plays at real time (``speed`` 1): the frame rate follows the
    simulated time between frames; the title gives the time and any speed-up.

    Args:
        rollout: a full-log rollout.
        path: output ``.gif`` file (written with Pillow).
        index: member of a batched rollout.
        params: body geometry (default Table II).
        fps: frames per second of the GIF; ``None`` (default): ``speed`` times
            real time.
        stride: keep every ``stride``-th division.
        speed: playback speed-up over real time when ``fps`` is ``None``.
        force_scale: arrow length per newton, m/N (default: 0.3 m for the
            body weight).
        body_height: drawn thickness of the box, m.
        dpi: resolution.

    Returns:
        ``path``.
    """
    if not isinstance(stride, (int, np.integer)) or stride < 1:
        raise ValueError(f"stride must be a positive integer, got {stride!r}")
    r = _log(rollout, index)
    params = Params() if params is None else params
    length, width = float(params.body_length), float(params.body_width)
    if force_scale is None:
        force_scale = 0.3 / (float(params.mass) * float(np.linalg.norm(params.gravity)))
    hx, hy = length / 2, width / 2
    hips_b = np.array([[hx, -hy, 0.0], [hx, hy, 0.0], [-hx, -hy, 0.0], [-hx, hy, 0.0]])
    log = r.log
    run = np.asarray(log.running)
    K = log.division_time.shape[1]
    frames = []
    for n in np.flatnonzero(run):
        for k in range(K):
            frames.append((n, k))
    frames = frames[::stride] or [(0, 0)]
    times = np.asarray([float(log.division_time[n, k]) for n, k in frames])
    if fps is None:
        if not (isinstance(speed, (int, float)) and np.isfinite(speed) and speed > 0):
            raise ValueError(f"speed must be a positive number, got {speed!r}")
        step = float(np.median(np.diff(times))) if len(times) > 1 else 0.05
        fps = speed / max(step, 1e-3)
    elif not (isinstance(fps, (int, float)) and np.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be a positive number or None, got {fps!r}")
    frame_ms = max(int(round(1000.0 / fps)), 20)  # GIF frame durations are whole milliseconds (≥ 20 plays everywhere)
    playback = (float(np.median(np.diff(times))) if len(times) > 1 else 1.0 / fps) / (frame_ms / 1000.0)
    rotations = _as_numpy(_rotation_matrices, [log.states.q[n, k] for n, k in frames])

    import mpl_toolkits.mplot3d  # noqa: F401  (registers the 3d projection)

    fig = _figure(figsize=(6, 4.5))
    ax = fig.add_subplot(projection="3d")
    # The artists are made once and moved every frame (clearing and redrawing the 3-D
    # axes per frame took most of a quick-start run).
    _, edges = _box_edges(np.zeros(3), np.eye(3), length, width, body_height)
    box = ax.plot([], [], [], color="k", lw=1.2)[0]  # all twelve edges, NaN-separated: one artist
    legs = [ax.plot([], [], [], color=_LEG_COLORS[j], lw=2)[0] for j in range(4)]
    feet = [ax.plot([], [], [], "o", color=_LEG_COLORS[j], ms=3)[0] for j in range(4)]
    arrows = ax.plot([], [], [], color="m", lw=1.5)[0]  # the four force arrows, one artist
    # The camera follows the body: axes fixed in a frame that moves with its horizontal
    # position (fixed limits also keep the ticks from being recomputed every frame).
    span = 0.7
    ax.set_xlim(-span, span)
    ax.set_ylim(-span, span)
    ax.set_zlim(0.0, 2 * span * 0.75)
    ax.set_box_aspect((1, 1, 0.75))
    ax.set_xlabel("x − x_body (m)")
    ax.set_ylabel("y − y_body (m)")
    ax.set_zlabel("z (m)")
    ax.locator_params(nbins=4)  # few ticks: no overlapping labels on the small 3-D axes
    pace = "real time" if abs(playback - 1.0) < 0.05 else f"{playback:.2g}× real time"
    title = ax.set_title("")

    def segment(line, a, b):
        line.set_data_3d([a[0], b[0]], [a[1], b[1]], [a[2], b[2]])

    def segments(line, pairs):
        """Many segments as one line: ``a b NaN`` per segment (the line breaks at the NaNs)."""
        pts = np.array([p for a, b in pairs for p in (a, b, np.full(3, np.nan))]).reshape(-1, 3)
        line.set_data_3d(pts[:, 0], pts[:, 1], pts[:, 2])

    def draw(i):
        n, k = frames[i]
        p = np.asarray(log.states.p[n, k])
        centre = np.array([p[0], p[1], 0.0])
        p = p - centre
        R = rotations[i]
        world, _ = _box_edges(p, R, length, width, body_height)
        segments(box, [(world[a], world[b]) for a, b in edges])
        hips = p[None, :] + hips_b @ R.T
        contact = np.asarray(log.contact[n], dtype=bool)
        foot = np.asarray(log.footholds[n]) - centre[None, :]
        forces = np.asarray(log.forces[n, k])
        for j in range(4):
            if contact[j]:
                segment(legs[j], hips[j], foot[j])
                legs[j].set_linestyle("-")
                feet[j].set_data_3d([foot[j][0]], [foot[j][1]], [foot[j][2]])
            else:
                segment(legs[j], hips[j], hips[j] - np.array([0.0, 0.0, 0.2]))
                legs[j].set_linestyle(":")
                feet[j].set_data_3d([], [], [])
        segments(arrows, [(foot[j], foot[j] + forces[j] * force_scale) for j in range(4) if contact[j]])
        title.set_text(f"t = {times[i]:.2f} s ({pace})")
        return ()

    # The axes do not move (the camera follows the body), so they are drawn once: each
    # frame restores that background and draws only the moving lines and the title
    # over it (redrawing the 3-D axes, their panes, ticks and labels was most of the
    # time of a quick-start run).  Frames go straight into Pillow, all on one palette
    # (made below, with the first frame).
    from PIL import Image

    fig.set_dpi(dpi)
    moving = [box, *legs, *feet, arrows, title]
    for artist in moving:
        artist.set_animated(True)  # left out of the background
    draw(0)
    fig.canvas.draw()  # the background, and the 3-D projection the moving lines are drawn with
    background = fig.canvas.copy_from_bbox(fig.bbox)
    images, palette = [], None
    for i in range(len(frames)):
        draw(i)
        fig.canvas.restore_region(background)
        for artist in moving:
            ax.draw_artist(artist)
        rgb = np.asarray(fig.canvas.buffer_rgba())[..., :3]
        if palette is None:
            # One palette for every frame, from the first frame and a strip of every colour
            # drawn: a colour the first frame lacks (no force arrows in a flight phase) keeps
            # an entry of its own.
            colours = [artist.get_color() for artist in moving]
            swatch = np.asarray([to_rgb(c) for c in colours]) * 255
            strip = np.broadcast_to(swatch[np.arange(rgb.shape[1]) % len(colours)], (8,) + rgb.shape[1:])
            palette = Image.fromarray(np.concatenate([rgb, strip]).astype(np.uint8)).convert(
                "P", palette=Image.Palette.ADAPTIVE)
        images.append(Image.fromarray(rgb).quantize(palette=palette, dither=Image.Dither.NONE))
    path = os.fspath(path)
    atomic_write(path, lambda fh: images[0].save(fh, format="GIF", save_all=True, append_images=images[1:],
                                                 duration=frame_ms, loop=0))
    return path


# ---------------------------------------------------------------------------
# Figures of the reproduction (SPEC §9)
# ---------------------------------------------------------------------------


def plot_series(series, top, bottom, path, *, title: str, reference=None) -> str:
    """Two panels against time: ``top`` keys of ``series`` as they are, ``bottom`` keys in degrees (Figs. 10–11).

    Args:
        series: mapping with times ``"t"`` (s) and the keys named in ``top``
            and ``bottom``, e.g. :func:`jaxmpc._reproduce_experiments.division_series`.
        top: keys drawn on the upper panel.
        bottom: keys of angles (rad) drawn on the lower panel, in degrees.
        path: output image file.
        title: figure title.
        reference: ``(t, values, label)`` drawn dashed on the upper panel.

    Returns:
        ``path``.
    """
    fig = _figure(figsize=(9, 5.5), layout="constrained")
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    for key in top:
        ax1.plot(series["t"], series[key], label=key.replace("_", " "))
    if reference is not None:
        ax1.plot(reference[0], reference[1], ls="--", color="k", lw=_REFERENCE_LW, label=reference[2])
    for key in bottom:
        ax2.plot(series["t"], np.degrees(series[key]), label=f"{key} (deg)")
    ax2.axhline(0.0, color="k", lw=_ZERO_LW)
    ax2.set_xlabel("time (s)")
    for ax in (ax1, ax2):
        ax.grid(True, lw=_GRID_LW)
        ax.legend(fontsize=8)
    fig.suptitle(title)
    save_figure(fig, path, _DPI)
    return os.fspath(path)


def plot_case_footsteps(touchdowns, path, *, gaits: Sequence[str], cases: Sequence[str]) -> str:
    """Footholds at touchdown of every Table III case, a row a gait and a column a case (Fig. 6).

    Args:
        touchdowns: ``{(gait, case): [(leg, x, y), ...]}`` as from :func:`touchdown_footholds`.
        path: output image file.
        gaits: the rows, in order.
        cases: the columns, in order.

    Returns:
        ``path``.
    """
    fig = _figure(figsize=(13, 3.3 * len(gaits)), layout="constrained")
    axes = fig.subplots(len(gaits), len(cases), squeeze=False)
    for row, g in enumerate(gaits):
        for col, case in enumerate(cases):
            ax = axes[row, col]
            _scatter_footholds(ax, touchdowns[(g, case)], size=8, labelled=False)
            ax.set_title(f"{g}, case {case}", fontsize=9)
            ax.set_aspect("equal", adjustable="datalim")
            ax.grid(True, lw=_GRID_LW)
    fig.suptitle("footholds relative to the CoM at touchdown (heading frame, m), Table III cases")
    save_figure(fig, path, _DPI)
    return os.fspath(path)


def plot_case_times(results, path, *, gaits: Sequence[str], cases: Sequence[str]) -> str:
    """Solve time, mean ± std, of every Table III case: a group of bars a gait (Fig. 7).

    Args:
        results: ``{"<gait>/<case>": {"solve_ms_mean": ..., "solve_ms_std": ...}}`` (ms).
        path: output image file.
        gaits: the groups, in order.
        cases: the bars of a group, in order.

    Returns:
        ``path``.
    """
    fig = _figure(figsize=(9, 4), layout="constrained")
    ax = fig.subplots()
    centre = (len(cases) - 1) / 2  # the bars of a gait straddle its tick
    for k, case in enumerate(cases):
        means = [results[f"{g}/{case}"]["solve_ms_mean"] for g in gaits]
        stds = [results[f"{g}/{case}"]["solve_ms_std"] for g in gaits]
        ax.bar(np.arange(len(gaits)) + (k - centre) * _BAR_WIDTH, means, _BAR_WIDTH, yerr=stds,
               capsize=_BAR_CAPSIZE, label=f"case {case}")
    ax.set_xticks(np.arange(len(gaits)), gaits)
    ax.set_ylabel("solve time (ms), mean ± std")
    ax.legend()
    ax.grid(True, axis="y", lw=_GRID_LW)
    save_figure(fig, path, _DPI)
    return os.fspath(path)
