"""Statistics of a sweep: survival with Wilson intervals, the recovery region, the 95 %-survival impulse.

Pure NumPy on the columns of :func:`jaxmpc.load_sweep`.  Directions are
degrees counter-clockwise from the body's forward axis (0 forward, 90 left,
180 backward, 270 right), as drawn (``push.direction``).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

__all__ = ["CARDINAL", "WINDOW", "Impulse95", "angle_distance", "impulse_95", "region", "survival", "wilson"]

#: The four directions reported by name, degrees.
CARDINAL = {"forward": 0.0, "left": 90.0, "backward": 180.0, "right": 270.0}
# A two-sided 95 % interval.
_Z95 = 1.959963984540054
_LOGIT_95 = math.log(0.95 / 0.05)
_BOOTSTRAP = 200
#: Half-width of the direction window of J95 and of the per-direction curves, degrees.
WINDOW = 22.5


def wilson(successes, trials, z: float = _Z95):
    """Wilson score interval ``(low, high)`` of a binomial proportion (arrays allowed; nan where trials = 0)."""
    k = np.asarray(successes, np.float64)
    n = np.asarray(trials, np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        p = k / n
        denom = 1 + z**2 / n
        centre = (p + z**2 / (2 * n)) / denom
        half = z * np.sqrt(p * (1 - p) / n + z**2 / (4 * n**2)) / denom
    return np.where(n > 0, centre - half, np.nan), np.where(n > 0, centre + half, np.nan)


def survival(survived) -> dict:
    """Survival rate of a boolean column with its Wilson 95 % interval."""
    s = np.asarray(survived, bool)
    low, high = wilson(s.sum(), s.size)
    return {"n": int(s.size), "survived": int(s.sum()), "rate": float(s.mean()) if s.size else math.nan,
            "low": float(low), "high": float(high)}


def angle_distance(a, b):
    """|a − b| in degrees on the circle (0 to 180)."""
    return np.abs((np.asarray(a) - b + 180.0) % 360.0 - 180.0)


class Region(NamedTuple):
    """Survival binned by push direction (sectors) and impulse."""

    sector_centres: np.ndarray  # (D,) deg
    impulse_edges: np.ndarray  # (B+1,) N s
    trials: np.ndarray  # (D, B)
    survived: np.ndarray  # (D, B)

    @property
    def rate(self):
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(self.trials > 0, self.survived / np.maximum(self.trials, 1), np.nan)


def region(results: dict, *, sectors: int = 16, bins: int = 12) -> Region:
    """Survival per direction sector (centred on 0, 360/sectors, …) and impulse bin."""
    direction = np.asarray(results["push.direction"]) % 360.0
    impulse = np.asarray(results["push.impulse"])
    survived = np.asarray(results["survived"], bool)
    width = 360.0 / sectors
    centres = np.arange(sectors) * width
    sector = np.floor((direction + width / 2) / width).astype(int) % sectors
    top = float(impulse.max()) if impulse.size else 1.0
    edges = np.linspace(0.0, top if top > 0 else 1.0, bins + 1)
    b = np.clip(np.searchsorted(edges, impulse, side="right") - 1, 0, bins - 1)
    trials = np.zeros((sectors, bins), np.int64)
    alive = np.zeros((sectors, bins), np.int64)
    np.add.at(trials, (sector, b), 1)
    np.add.at(alive, (sector, b), survived.astype(np.int64))
    return Region(centres, edges, trials, alive)


def _logistic_fit(x, y, iterations: int = 50):
    """Maximum-likelihood ``P(y) = σ(a + b x)`` by Newton's method (with a tiny ridge: separable data stay finite)."""
    X = np.stack([np.ones_like(x), x], axis=1)
    w = np.zeros(2)
    ridge = 1e-6 * np.eye(2)
    for _ in range(iterations):
        p = 0.5 * (1.0 + np.tanh(0.5 * (X @ w)))  # σ without overflow
        grad = X.T @ (y - p) - ridge @ w
        H = (X * (p * (1 - p))[:, None]).T @ X + ridge
        step = np.linalg.solve(H, grad)
        w = w + step
        if np.max(np.abs(step)) < 1e-10:
            break
    return w


class Impulse95(NamedTuple):
    """The largest impulse survived with probability ≥ 95 % in one direction (logistic fit, bootstrap interval)."""

    direction: float  # deg
    estimate: float  # N s; inf: no fall seen up to the largest impulse tried (``tried``)
    low: float  # 95 % bootstrap interval
    high: float
    n: int  # pushes within the direction's window
    tried: float  # the largest impulse among them


def impulse_95(results: dict, direction: float, *, window: float = WINDOW, seed: int = 0) -> Impulse95:
    """:class:`Impulse95` from the pushes within ``window`` degrees of ``direction``.

    Survival against impulse is fitted with a logistic curve
    ``P = σ(a − b J)``; ``J95 = (a − logit 0.95) / b``.  The interval is the
    2.5–97.5 % range of the same estimate over bootstrap resamples of those
    pushes.  With no fall among them the estimate is ``inf`` (more than
    ``tried``); with every rollout fallen it is 0.
    """
    near = angle_distance(results["push.direction"], direction) <= window
    J = np.asarray(results["push.impulse"])[near].astype(np.float64)
    y = np.asarray(results["survived"], bool)[near].astype(np.float64)
    tried = float(J.max()) if J.size else 0.0

    def estimate(Jb, yb):
        if yb.size == 0:
            return math.nan
        if yb.all():
            return math.inf
        if not yb.any():
            return 0.0
        scale = max(float(Jb.max()), 1e-9)
        a, b = _logistic_fit(Jb / scale, yb)
        if b >= 0:  # survival not decreasing with the impulse: no threshold to report
            return math.inf
        return float(max((_LOGIT_95 - a) / b, 0.0) * scale)

    value = estimate(J, y)
    rng = np.random.default_rng(seed)
    boots = []
    for _ in range(_BOOTSTRAP if J.size else 0):
        k = rng.integers(0, J.size, J.size)
        boots.append(estimate(J[k], y[k]))
    boots = np.asarray(boots, np.float64)
    low, high = (np.percentile(boots, [2.5, 97.5], method="nearest") if boots.size else (math.nan, math.nan))
    return Impulse95(float(direction), value, float(low), float(high), int(J.size), tried)
