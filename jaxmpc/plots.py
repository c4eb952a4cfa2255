"""Plots of closed-loop rollouts (public namespace): ``from jaxmpc import plots``.

A submodule rather than top-level names so that ``import jaxmpc`` does not
import matplotlib.
"""

from jaxmpc._plots import animate_rollout as animate_rollout
from jaxmpc._plots import plot_footfalls as plot_footfalls
from jaxmpc._plots import plot_states as plot_states

__all__ = ["animate_rollout", "plot_footfalls", "plot_states"]
