"""Gradient-based tuning of the FTSMC gains (``ftsmc tune``; installed as ``ftsmc_tuning``):
feasible-by-construction parametrization with an exact settling-time budget (``parametrize``),
the batch tracking cost (``objective``), the optax loop with checkpoints and a random-search
baseline (``tuner``), and the run as a typed spec, ``run_tune(TuneSpec(...), out_dir)``
(``study``)."""
from .objective import CostWeights, make_cost, scenario_batch, surrogate_setup
from .parametrize import (Parametrization, RawGains, enforce_budget, feasible_gains,
                          joint_bound, perturbed_gains)
from .study import TuneResult, TuneSpec, run_tune
from .tuner import Tuner, TunerOptions

__all__ = ["CostWeights", "make_cost", "scenario_batch", "surrogate_setup", "Parametrization",
           "RawGains", "enforce_budget", "feasible_gains", "joint_bound", "perturbed_gains",
           "TuneResult", "TuneSpec", "run_tune", "Tuner", "TunerOptions"]
