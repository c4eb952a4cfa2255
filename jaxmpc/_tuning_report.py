"""The report of a tuning folder: ``DIR/report.md`` with the loss curves and the weights before and after."""

from __future__ import annotations

import json
import os

import numpy as np

from jaxmpc._experiments import json_ready
from jaxmpc._files import atomic_write, save_figure
from jaxmpc._sweep_report import figure

__all__ = ["write_tuning_report"]

_DPI = 100
_Q_NAMES = ("x", "y", "z", "roll", "pitch", "yaw", "vx", "vy", "vz", "wx", "wy", "wz")
_R_NAMES = tuple(f"{foot} {q}" for foot in ("FR", "FL", "HR", "HL")
                 for q in ("rx", "ry", "rz", "fx", "fy", "fz"))


def plot_losses(history: dict, path: str) -> str:
    """Training and validation loss against the step (log scale), with validation survival."""
    fig = figure(figsize=(7, 4))
    ax = fig.add_subplot()
    steps = np.arange(history["train_loss"].size)
    ax.semilogy(steps, history["train_loss"], "o-", ms=3, label="train")
    val = history["validation_loss"]
    ok = np.isfinite(val)
    ax.semilogy(steps[ok], val[ok], "s-", ms=3, label="validation (held out)")
    ax.set_xlabel("step")
    ax.xaxis.get_major_locator().set_params(integer=True)
    ax.set_ylabel("loss")
    ax.grid(True, which="both", alpha=0.3)
    ax2 = ax.twinx()
    ax2.plot(steps[ok], 100 * history["validation_survived"][ok], "g:", label="validation survived")
    ax2.set_ylabel("validation survived, %", color="g")
    ax2.set_ylim(-5, 105)
    lines = ax.get_legend_handles_labels()
    extra = ax2.get_legend_handles_labels()
    ax.legend(lines[0] + extra[0], lines[1] + extra[1], fontsize=8, loc="upper right")
    fig.tight_layout()
    save_figure(fig, path, _DPI)
    return path


def plot_weights(start, tuned, path: str) -> str:
    """Q and R before and after, per entry (log scale; zero entries are not drawn)."""
    fig = figure(figsize=(10, 5.5))
    for row, (name, names, a, b) in enumerate((("Q", _Q_NAMES, start.Q, tuned.Q), ("R", _R_NAMES, start.R, tuned.R))):
        ax = fig.add_subplot(2, 1, row + 1)
        a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
        x = np.arange(a.size)
        ax.bar(x - 0.2, np.where(a > 0, a, np.nan), 0.4, label="start")
        ax.bar(x + 0.2, np.where(b > 0, b, np.nan), 0.4, label="tuned")
        ax.set_yscale("log")
        ax.set_xticks(x)
        ax.set_xticklabels(names, rotation=90 if a.size > 12 else 0, fontsize=7)
        ax.set_ylabel(name)
        ax.grid(True, axis="y", alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path, _DPI)
    return path


def _table(names, a, b) -> list[str]:
    rows = ["| entry | start | tuned | ratio |", "| --- | --- | --- | --- |"]
    for n, x, y in zip(names, np.asarray(a, np.float64), np.asarray(b, np.float64)):
        ratio = f"{y / x:.3g}" if x > 0 else "—"
        rows.append(f"| {n} | {x:.4g} | {y:.4g} | {ratio} |")
    return rows


def write_tuning_report(out: str, config, result) -> str:
    """Write ``out/report.md``, ``loss.png``, ``weights.png`` and ``summary.json``; returns the report's path."""
    h = result.history
    plot_losses(h, os.path.join(out, "loss.png"))
    plot_weights(result.start, result.weights, os.path.join(out, "weights.png"))
    val = h["validation_loss"]
    summary = {
        "steps": int(h["train_loss"].size - 1), "best_step": result.best_step,
        "train_loss": {"start": h["train_loss"][0], "end": h["train_loss"][-1]},
        "validation_loss": {"start": val[0], "best": val[result.best_step]},
        "validation_survived": {"start": h["validation_survived"][0],
                                "best": h["validation_survived"][result.best_step]},
        "train_failures_total": int(np.sum(h["train_failures"])),
        "step_s_median": float(np.median(h["step_s"][1:])) if h["step_s"].size > 1 else float(h["step_s"][0]),
        "first_step_s": float(h["step_s"][0]),
        "period_scale": result.period_scale, "duty_scale": result.duty_scale,
        "weights": {"Q": np.asarray(result.weights.Q).tolist(), "R": np.asarray(result.weights.R).tolist()},
        "start_weights": {"Q": np.asarray(result.start.Q).tolist(), "R": np.asarray(result.start.R).tolist()},
    }
    atomic_write(os.path.join(out, "summary.json"),
                 lambda fh: fh.write(json.dumps(json_ready(summary), indent=2, allow_nan=False).encode()))
    tr, va = config.train, config.validation
    lines = [
        "# Tuning report", "",
        f"{config.gait} at {config.speed} m/s; {config.optimizer} with learning rate {config.learning_rate} on the "
        f"log-weights, {summary['steps']} steps from `{config.start}`; training set {tr.samples} rollouts of "
        f"{tr.duration} s (seed {tr.seed}), held-out validation set {va.samples} rollouts of {va.duration} s "
        f"(seed {va.seed}). Configuration: `tune.toml`.", "",
        "| | start | tuned (step %d) |" % result.best_step, "| --- | --- | --- |",
        f"| training loss | {h['train_loss'][0]:.4g} | {h['train_loss'][result.best_step]:.4g} |",
        f"| validation loss | {val[0]:.4g} | {val[result.best_step]:.4g} |",
        f"| validation survived | {100 * h['validation_survived'][0]:.0f} % | "
        f"{100 * h['validation_survived'][result.best_step]:.0f} % |"]
    if config.tune_period:
        lines.append(f"| gait period scale | 1 | {result.period_scale:.4g} (range {list(config.period_range)}) |")
    if config.tune_duty:
        lines.append(f"| stance duration scale (duty) | 1 | {result.duty_scale:.4g} "
                     f"(range {list(config.duty_range)}) |")
    if config.tune_period or config.tune_duty:
        lines += ["", "The weights were tuned together with the gait timing above: `weights.toml` holds Q and R only "
                  "(`summary.json` the timing), and `jaxmpc run --weights` runs the gait as defined."]
    lines += ["",
              f"Solves that did not converge in training (zero gradient, counted): {summary['train_failures_total']}. "
              f"Wall time per step: {summary['step_s_median']:.2f} s median (the first, compiling: "
              f"{summary['first_step_s']:.1f} s).", "",
              "![loss](loss.png)", "", "![weights](weights.png)", "",
              "The tuned weights are in `weights.toml` (`jaxmpc run --weights weights.toml`); the start in "
              "`weights_start.toml`.", "", "## Q", ""]
    lines += _table(_Q_NAMES, result.start.Q, result.weights.Q)
    lines += ["", "## R", ""]
    lines += _table(_R_NAMES, result.start.R, result.weights.R)
    path = os.path.join(out, "report.md")
    atomic_write(path, lambda fh: fh.write(("\n".join(lines) + "\n").encode()))
    return path
