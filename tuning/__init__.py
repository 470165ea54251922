"""Gradient-based tuning of the FTSMC gains (``ftsmc tune``): feasible-by-construction
parametrization with an exact settling-time budget (``parametrize``), the batch tracking cost
(``objective``), the optax loop with checkpoints and a random-search baseline (``tuner``)."""
from .objective import CostWeights, make_cost, scenario_batch, surrogate_setup
from .parametrize import (Parametrization, RawGains, enforce_budget, feasible_gains,
                          joint_bound)
from .tuner import Tuner, TunerOptions

__all__ = ["CostWeights", "make_cost", "scenario_batch", "surrogate_setup", "Parametrization",
           "RawGains", "enforce_budget", "feasible_gains", "joint_bound", "Tuner",
           "TunerOptions"]
