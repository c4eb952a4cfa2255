"""jaxmpc: batched, differentiable policy-regularized MPC of quadruped gaits in JAX.

After Bledt, Wensing and Kim, "Policy-Regularized Model Predictive Control to
Stabilize Diverse Quadrupedal Gaits for the MIT Cheetah".  Equation numbers in
docstrings are the paper's; modelling choices it leaves open are fixed in
``docs/spec.md``.

The public API is ``__all__`` (one line each in ``docs/api.md``) and the
submodules ``jaxmpc.rotations`` and ``jaxmpc.plots``; modules whose names
begin with ``_`` are internal.
"""

from importlib.metadata import PackageNotFoundError as _PackageNotFoundError
from importlib.metadata import version as _version

# Problem: the PR-MPC problem of eqs. (9)–(25)
from jaxmpc._problem import Problem as Problem
from jaxmpc._problem import build_problem as build_problem
from jaxmpc._problem import build_problem_traced as build_problem_traced
from jaxmpc._problem import objective as objective
from jaxmpc._problem import max_violation as max_violation
from jaxmpc._problem import dynamics_defects as dynamics_defects
from jaxmpc._problem import equality_residuals as equality_residuals
from jaxmpc._problem import inequality_residuals as inequality_residuals
from jaxmpc._problem import EqualityResiduals as EqualityResiduals
from jaxmpc._problem import InequalityResiduals as InequalityResiduals
from jaxmpc._problem import seed_guess as seed_guess
from jaxmpc._scenarios import scenario_problem as scenario_problem
from jaxmpc._scenarios import Perturbation as Perturbation
from jaxmpc._references import DesiredTrajectory as DesiredTrajectory
from jaxmpc._references import desired_trajectory as desired_trajectory
from jaxmpc._references import reference_inputs as reference_inputs

# Solver
from jaxmpc._solver import solve as solve
from jaxmpc._solver import solve_batch as solve_batch
from jaxmpc._solver import solve_problem as solve_problem
from jaxmpc._solver_types import SolverOptions as SolverOptions
from jaxmpc._solver_types import Solution as Solution
from jaxmpc._solver_types import Guess as Guess
from jaxmpc._solver_types import Status as Status
from jaxmpc._layout import required_sizes as required_sizes
from jaxmpc._batching import batch_chunk as batch_chunk

# Closed loop: scenarios, the loop, experiments
from jaxmpc._scenario import LoopConfig as LoopConfig
from jaxmpc._scenario import Scenario as Scenario
from jaxmpc._scenario import Commands as Commands
from jaxmpc._scenario import Pushes as Pushes
from jaxmpc._scenario import Rollout as Rollout
from jaxmpc._scenario import RolloutStats as RolloutStats
from jaxmpc._scenario import PhaseRecord as PhaseRecord
from jaxmpc._scenario import SEEDS as SEEDS
from jaxmpc._scenario import constant_commands as constant_commands
from jaxmpc._scenario import ramp_commands as ramp_commands
from jaxmpc._scenario import make_pushes as make_pushes
from jaxmpc._scenario import standing_start as standing_start
from jaxmpc._scenario import stack_scenarios as stack_scenarios
from jaxmpc._loop import closed_loop as closed_loop
from jaxmpc._loop import closed_loop_batch as closed_loop_batch
from jaxmpc._experiments import simulate as simulate
from jaxmpc._experiments import simulate_batch as simulate_batch
from jaxmpc._experiments import resolve_config as resolve_config
from jaxmpc._experiments import time_solves as time_solves
from jaxmpc._experiments import summary as summary

# Sweeps: Monte-Carlo disturbance studies (docs/sweeps.md)
from jaxmpc._sweep_config import SweepConfig as SweepConfig
from jaxmpc._sweep_config import Dist as Dist
from jaxmpc._sweep_config import PushSpec as PushSpec
from jaxmpc._sweep_config import Mismatch as Mismatch
from jaxmpc._sweep_config import Noise as Noise
from jaxmpc._sweep_config import load_sweep_config as load_sweep_config
from jaxmpc._sweep import run_sweep as run_sweep
from jaxmpc._sweep import load_sweep as load_sweep
from jaxmpc._sweep_report import write_report as write_sweep_report

# Tuning Q and R through the closed loop (docs/tuning.md)
from jaxmpc._tuning_config import TuneConfig as TuneConfig
from jaxmpc._tuning_config import load_tune_config as load_tune_config
from jaxmpc._tuning_loss import LossSpec as LossSpec
from jaxmpc._tuning_loss import TuneParams as TuneParams
from jaxmpc._tuning_loss import batch_loss as tuning_loss
from jaxmpc._tuning_loss import loss_config as tuning_loop_config
from jaxmpc._tuning_loss import params_from_weights as params_from_weights
from jaxmpc._tuning_loss import weights_from_params as weights_from_params
from jaxmpc._tuning import tune as tune
from jaxmpc._tuning import TuneResult as TuneResult
from jaxmpc._tuning import tuning_set as tuning_set
from jaxmpc._tuning import loss_and_grad as tuning_loss_and_grad
from jaxmpc._tuning import TuningSet as TuningSet
from jaxmpc._tuning import load_tuning as load_tuning
from jaxmpc._tuning import weights_to_toml as weights_to_toml
from jaxmpc._sweep_draws import load_weights as load_weights

# Truth simulator (eqs. 1–3) and control model (eqs. 4–10)
from jaxmpc._simulator import TruthState as TruthState
from jaxmpc._simulator import truth_state as truth_state
from jaxmpc._simulator import measure as measure
from jaxmpc._simulator import vector_field as vector_field
from jaxmpc._simulator import rk4_step as rk4_step
from jaxmpc._simulator import simulate_division as simulate_division
from jaxmpc._simulator import DivisionResult as DivisionResult
from jaxmpc._simulator import apply_push as apply_push
from jaxmpc._simulator import is_fallen as is_fallen
from jaxmpc._model import continuous_dynamics as continuous_dynamics
from jaxmpc._model import discrete_dynamics as discrete_dynamics
from jaxmpc._model import split_input as split_input
from jaxmpc._model import wrench as wrench

# Gaits and parameters
from jaxmpc._gaits import GAITS as GAITS
from jaxmpc._gaits import Gait as Gait
from jaxmpc._gaits import make_gait as make_gait
from jaxmpc._gaits import get_gait as get_gait
from jaxmpc._gaits import GaitTable as GaitTable
from jaxmpc._gaits import gait_table as gait_table
from jaxmpc._gaits import Horizon as Horizon
from jaxmpc._gaits import horizon as horizon
from jaxmpc._gaits import MAX_PHASES as MAX_PHASES
from jaxmpc._params import Params as Params
from jaxmpc._params import Weights as Weights
from jaxmpc._params import hip_offsets as hip_offsets

# Exchange format
from jaxmpc._exchange import FORMAT_VERSION as FORMAT_VERSION
from jaxmpc._exchange import ProblemFile as ProblemFile
from jaxmpc._exchange import save_problem as save_problem
from jaxmpc._exchange import load_problem as load_problem
from jaxmpc import rotations as rotations

__all__ = [
    "Problem",
    "build_problem",
    "build_problem_traced",
    "objective",
    "max_violation",
    "dynamics_defects",
    "equality_residuals",
    "inequality_residuals",
    "EqualityResiduals",
    "InequalityResiduals",
    "seed_guess",
    "scenario_problem",
    "Perturbation",
    "DesiredTrajectory",
    "desired_trajectory",
    "reference_inputs",
    "solve",
    "solve_batch",
    "solve_problem",
    "SolverOptions",
    "Solution",
    "Guess",
    "Status",
    "required_sizes",
    "batch_chunk",
    "LoopConfig",
    "Scenario",
    "Commands",
    "Pushes",
    "Rollout",
    "RolloutStats",
    "PhaseRecord",
    "SEEDS",
    "constant_commands",
    "ramp_commands",
    "make_pushes",
    "standing_start",
    "stack_scenarios",
    "closed_loop",
    "closed_loop_batch",
    "simulate",
    "simulate_batch",
    "resolve_config",
    "time_solves",
    "summary",
    "SweepConfig",
    "Dist",
    "PushSpec",
    "Mismatch",
    "Noise",
    "load_sweep_config",
    "run_sweep",
    "load_sweep",
    "write_sweep_report",
    "TuneConfig",
    "load_tune_config",
    "LossSpec",
    "TuneParams",
    "tuning_loss",
    "tuning_loop_config",
    "params_from_weights",
    "weights_from_params",
    "tune",
    "TuneResult",
    "tuning_set",
    "tuning_loss_and_grad",
    "TuningSet",
    "load_tuning",
    "weights_to_toml",
    "load_weights",
    "TruthState",
    "truth_state",
    "measure",
    "vector_field",
    "rk4_step",
    "simulate_division",
    "DivisionResult",
    "apply_push",
    "is_fallen",
    "continuous_dynamics",
    "discrete_dynamics",
    "split_input",
    "wrench",
    "GAITS",
    "Gait",
    "make_gait",
    "get_gait",
    "GaitTable",
    "gait_table",
    "Horizon",
    "horizon",
    "MAX_PHASES",
    "Params",
    "Weights",
    "hip_offsets",
    "FORMAT_VERSION",
    "ProblemFile",
    "save_problem",
    "load_problem",
]

try:
    __version__ = _version("jaxmpc")
except _PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0+unknown"
