"""The report of a sweep folder: ``DIR/report.md`` with its figures.

What is shown depends on what the sweep varied: a push sweep gets the
recovery region (polar survival map, survival against impulse per direction,
the 95 %-survival impulse per direction); a model-mismatch sweep the survival
map over mass and inertia scale; every sweep the survival rate, time to
recover, peak roll and pitch and the solver's statistics.
"""

from __future__ import annotations

import json
import math
import os

import numpy as np

from jaxmpc._experiments import json_ready
from jaxmpc._files import atomic_write, save_figure
from jaxmpc._sweep import load_sweep
from jaxmpc._sweep_analysis import CARDINAL, WINDOW, angle_distance, impulse_95, region, survival, wilson
from jaxmpc._sweep_config import load_sweep_config

__all__ = ["figure", "write_report"]

_DPI = 100
_MISMATCH_BINS = 8


def figure(**kwargs):
    # matplotlib on first use: ``import jaxmpc`` stays light.
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(**kwargs)
    FigureCanvasAgg(fig)
    return fig


def _varies(results: dict, key: str) -> bool:
    v = results.get(key)
    return v is not None and v.size > 1 and float(np.ptp(v)) > 0


def plot_region(results: dict, path: str) -> str:
    """Survival against push direction (angle) and impulse (radius): the recovery region."""
    reg = region(results)
    fig = figure(figsize=(5.5, 5))
    ax = fig.add_subplot(projection="polar")
    width = 2 * np.pi / reg.sector_centres.size
    theta_edges = np.deg2rad(reg.sector_centres) - width / 2
    theta_edges = np.append(theta_edges, theta_edges[-1] + width)
    mesh = ax.pcolormesh(theta_edges, reg.impulse_edges, reg.rate.T, cmap="RdYlGn", vmin=0.0, vmax=1.0,
                         shading="flat")
    ax.set_theta_zero_location("N")  # forward up, left to the left
    ax.set_theta_direction(1)
    ax.set_title("survival by push direction and impulse (N s)\nforward up, left to the left", fontsize=9)
    fig.colorbar(mesh, ax=ax, label="survival", shrink=0.8, pad=0.12)  # pad: room for the 270° label
    save_figure(fig, path, _DPI)
    return path


def plot_curves(results: dict, path: str) -> str:
    """Survival against impulse towards each cardinal direction, with Wilson 95 % bands."""
    fig = figure(figsize=(7, 4))
    ax = fig.add_subplot()
    for name, angle in CARDINAL.items():
        near = angle_distance(results["push.direction"], angle) <= WINDOW
        J, s = results["push.impulse"][near], results["survived"][near]
        if not J.size:
            continue
        edges = np.linspace(0.0, max(float(results["push.impulse"].max()), 1e-9), 13)
        b = np.clip(np.searchsorted(edges, J, side="right") - 1, 0, edges.size - 2)
        n = np.bincount(b, minlength=edges.size - 1)
        k = np.bincount(b, weights=s.astype(float), minlength=edges.size - 1)
        mid = 0.5 * (edges[:-1] + edges[1:])
        low, high = wilson(k, n)
        keep = n > 0
        line, = ax.plot(mid[keep], (k / np.maximum(n, 1))[keep], marker="o", ms=3, label=name)
        ax.fill_between(mid[keep], low[keep], high[keep], color=line.get_color(), alpha=0.15)
    ax.axhline(0.95, color="k", lw=0.6, ls="--", label="95 %")
    ax.set_xlabel("push impulse (N s)")
    ax.set_ylabel("survival")
    ax.set_ylim(-0.02, 1.02)
    ax.grid(True, lw=0.3)
    ax.legend(fontsize=8)
    save_figure(fig, path, _DPI)
    return path


def plot_histograms(results: dict, path: str) -> str:
    """Time to recover, peak roll and pitch, and solver iterations across the sweep."""
    fig = figure(figsize=(10, 3.2))
    axes = fig.subplots(1, 4)
    rec = results["recover_time"]
    finite = rec[np.isfinite(rec)]
    panels = [(finite, "time to recover (s)"), (results["peak_roll"], "peak |roll| (rad)"),
              (results["peak_pitch"], "peak |pitch| (rad)"), (results["iterations_mean"], "mean solver iterations")]
    for ax, (values, label) in zip(axes, panels):
        if values.size:
            ax.hist(values, bins=30, color="tab:blue", alpha=0.8)
        ax.set_xlabel(label, fontsize=8)
        ax.tick_params(labelsize=7)
    axes[0].set_ylabel("rollouts", fontsize=8)
    fig.tight_layout()
    save_figure(fig, path, _DPI)
    return path


def plot_mismatch(results: dict, path: str) -> str:
    """Survival over truth mass scale × inertia scale."""
    m, i, s = results["mismatch.mass"], results["mismatch.inertia"], results["survived"].astype(float)
    me = np.linspace(m.min(), m.max() + 1e-12, _MISMATCH_BINS + 1)
    ie = np.linspace(i.min(), i.max() + 1e-12, _MISMATCH_BINS + 1)
    n, _, _ = np.histogram2d(m, i, bins=(me, ie))
    k, _, _ = np.histogram2d(m, i, bins=(me, ie), weights=s)
    fig = figure(figsize=(5, 4))
    ax = fig.add_subplot()
    with np.errstate(invalid="ignore"):
        mesh = ax.pcolormesh(me, ie, (k / n).T, cmap="RdYlGn", vmin=0.0, vmax=1.0)
    fig.colorbar(mesh, ax=ax, label="survival")
    ax.set_xlabel("truth mass / model mass")
    ax.set_ylabel("truth inertia / model inertia")
    save_figure(fig, path, _DPI)
    return path


def _fmt_interval(v, lo, hi) -> str:
    """``J95 [low, high]``; ``> tried`` where no push in that direction made the robot fall."""
    if not math.isfinite(v):
        return "—" if math.isnan(v) else "> tried"
    bound = lambda x: "—" if math.isnan(x) else ("> tried" if math.isinf(x) else f"{x:.1f}")  # noqa: E731
    return f"{v:.1f} [{bound(lo)}, {bound(hi)}]"


def summarize(out: str, results: dict | None = None) -> dict:
    """The report's numbers (also written to ``DIR/summary.json``); ``results``: :func:`load_sweep` of ``out``."""
    results = load_sweep(out) if results is None else results
    config = load_sweep_config(os.path.join(out, "sweep.toml"))
    pushed = np.isfinite(results["push_applied_time"])
    rec = results["recover_time"][pushed]
    summary = {
        "rollouts": int(results["index"].size),
        "survival": survival(results["survived"]),
        "pushed": int(pushed.sum()),
        "recovered": int(np.isfinite(rec).sum()),
        "recover_time_median_s": float(np.median(rec[np.isfinite(rec)])) if np.isfinite(rec).any() else math.nan,
        "peak_roll_median": float(np.median(results["peak_roll"])),
        "peak_pitch_median": float(np.median(results["peak_pitch"])),
        "solver": {"solves": int(results["solves"].sum()), "failures": int(results["failures"].sum()),
                   "iterations_mean": float(np.sum(results["iterations_mean"] * results["solves"])
                                            / max(int(results["solves"].sum()), 1)),
                   "iterations_max": int(results["iterations_max"].max())},
    }
    if _varies(results, "push.impulse") and _varies(results, "push.direction"):
        summary["impulse_95"] = {name: impulse_95(results, angle)._asdict() for name, angle in CARDINAL.items()}
    summary["config"] = {"gait": config.gait, "speed": config.speed, "duration": config.duration,
                         "samples": config.samples, "seed": config.seed, "start": config.start}
    return summary


def write_report(out: str) -> str:
    """Write ``DIR/report.md``, ``DIR/summary.json`` and the figures under ``DIR/figures``; returns the report path."""
    results = load_sweep(out)
    if not results["index"].size:
        raise ValueError(f"{out}: no finished rollouts to report on")
    with open(os.path.join(out, "meta.json")) as fh:
        meta = json.load(fh)
    figures = os.path.join(out, "figures")
    os.makedirs(figures, exist_ok=True)
    s = summarize(out, results)
    sv = s["survival"]
    c = s["config"]
    lines = [f"# Sweep: {c['gait']} at {c['speed']} m/s, {c['duration']} s rollouts", "",
             f"jaxmpc {meta['jaxmpc_version']} (commit {meta['commit']}), jax {meta['jax_version']}; "
             f"created {meta['created']}; seed {c['seed']}; solves start from `{c['start']}`; configuration: "
             "[sweep.toml](sweep.toml).", "",
             f"**Survival: {sv['survived']} of {sv['n']} = {sv['rate']:.1%}** "
             f"(Wilson 95 % interval {sv['low']:.1%}–{sv['high']:.1%}).", "",
             f"Pushed: {s['pushed']}; recovered (|speed error| back under the threshold for good): "
             f"{s['recovered']}; median time to recover {s['recover_time_median_s']:.2f} s. "
             f"Median peak |roll| {s['peak_roll_median']:.3f} rad, |pitch| {s['peak_pitch_median']:.3f} rad.", "",
             f"Solver: {s['solver']['solves']} solves, {s['solver']['failures']} failed (reference policy ran), "
             f"mean {s['solver']['iterations_mean']:.2f} iterations, max {s['solver']['iterations_max']}.", ""]
    if "impulse_95" in s:
        plot_region(results, os.path.join(figures, "region.png"))
        plot_curves(results, os.path.join(figures, "survival_vs_impulse.png"))
        lines += ["## Recovery region", "",
                  "Largest impulse survived with probability ≥ 95 % (logistic fit of survival against impulse over "
                  f"the pushes within ±{WINDOW:g}° of the direction; 95 % bootstrap interval):", "",
                  "| direction | J95 (N s) [95 % interval] | pushes | largest tried (N s) |", "| --- | --- | --- | --- |"]
        for name, r in s["impulse_95"].items():
            lines.append(f"| {name} | {_fmt_interval(r['estimate'], r['low'], r['high'])} | {r['n']} | "
                         f"{r['tried']:.1f} |")
        lines += ["", "![region](figures/region.png)", "", "![curves](figures/survival_vs_impulse.png)", ""]
    if _varies(results, "mismatch.mass") or _varies(results, "mismatch.inertia"):
        plot_mismatch(results, os.path.join(figures, "mismatch.png"))
        lines += ["## Model mismatch", "", "![mismatch](figures/mismatch.png)", ""]
    plot_histograms(results, os.path.join(figures, "histograms.png"))
    lines += ["## Distributions", "", "![histograms](figures/histograms.png)", ""]
    path = os.path.join(out, "report.md")
    atomic_write(path, lambda fh: fh.write("\n".join(lines).encode()))
    atomic_write(os.path.join(out, "summary.json"),
                 lambda fh: fh.write(json.dumps(json_ready(s), indent=2, allow_nan=False).encode()))
    return path
