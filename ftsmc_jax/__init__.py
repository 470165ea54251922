"""ftsmc-jax: batch, differentiable simulation of robot arms under the fixed-time sliding-mode
controller with adaptive RBF compensation of Ma et al., Processes 2026, 14(2), 278.

The public API is re-exported here; each idea of the paper lives in its own module.
"""
from .arm import Arm, ArmTerms, chain_terms, paper_arm, total_energy, two_link_terms
from .bounds import (bounds_report, exact_reaching_time, exact_sliding_time, exact_total_bound,
                     paper_network_bound, paper_reaching_bound, paper_sliding_bound,
                     paper_total_bound)
from .builders import Setup, build_scenario, build_setup, build_system
from .closed_loop import LoopState, Outputs, Scenario, System, closed_loop_rhs, initial_state
from .config import ConfigError, resolve_config
from .controllers import FTSMC, FTSMCRBF, NTSMC, Command, Controller, Measurement
from .forces import ForceParams, external_force, sample_force, trajectory_key
from .grid import TimeGrid, time_grid
from .metrics import MetricConfig, Metrics, metrics_from_samples
from .network import RBFNetwork
from .plant import PlantErrors
from .reference import Reference, reference
from .rollout import (Rollout, Trajectory, batch_simulator, make_simulator, stack_scenarios,
                      tracking_cost)
from .steppers import rk4_step
from .surface import Gains, reaching_law, sliding_surface
from .xla_options import compiler_options, jit

__version__ = "0.1.0"

__all__ = [
    "Arm",
    "ArmTerms",
    "chain_terms",
    "paper_arm",
    "total_energy",
    "two_link_terms",
    "bounds_report",
    "exact_reaching_time",
    "exact_sliding_time",
    "exact_total_bound",
    "paper_network_bound",
    "paper_reaching_bound",
    "paper_sliding_bound",
    "paper_total_bound",
    "LoopState",
    "Outputs",
    "Scenario",
    "System",
    "closed_loop_rhs",
    "initial_state",
    "ConfigError",
    "Setup",
    "build_scenario",
    "build_setup",
    "build_system",
    "resolve_config",
    "Command",
    "Controller",
    "FTSMC",
    "FTSMCRBF",
    "Measurement",
    "NTSMC",
    "ForceParams",
    "external_force",
    "sample_force",
    "trajectory_key",
    "TimeGrid",
    "rk4_step",
    "time_grid",
    "MetricConfig",
    "Metrics",
    "metrics_from_samples",
    "RBFNetwork",
    "PlantErrors",
    "Reference",
    "reference",
    "Rollout",
    "Trajectory",
    "batch_simulator",
    "make_simulator",
    "stack_scenarios",
    "tracking_cost",
    "Gains",
    "reaching_law",
    "sliding_surface",
    "compiler_options",
    "jit",
]
