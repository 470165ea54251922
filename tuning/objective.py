"""The tuning objective: the mean (or a tail risk, tuning/risk.py) over a batch of scenarios
of a differentiable tracking cost.

Per scenario: ``sum_i ISE_i + w_effort sum_i int tau_i^2 dt + w_variation sum_i TV(tau_i)``
(integrated squared error, torque effort, torque total variation = chattering), from the
metrics the simulator accumulates inside its scan.

Torque limit. The gradient of a loop whose torque is hard-clipped is meaningless here: the
paper's law demands ~1e7 N m at the start, the clipped torque bangs between the limits, and
every RK4 stage that lands in the narrow unclipped band sees a stiffness far beyond the
explicit scheme's stability (measured: reverse-mode gradients of 1e29-1e31 against central
differences of ~1e-6). A smooth saturation does not cure it, because the band's gain is the
law's: with ``tau / (1 + |tau / L|^p)^(1/p)``, p = 1 to 64, the gradient is 1e35 to inf.
Neither does error control, which resolves the band: dopri5 at rtol 1e-8 gives 1e21 on a
default-task scenario whose central differences are 2e-4 (BENCHMARKS.md, "A smooth torque
saturation for the gradient"). So the *gradient* is taken through the unclipped loop with an
exact penalty ``w_limit sum_i int (|tau_i| - limit)_+^2 dt`` (``surrogate_cost``), which has the
same value as the clipped loop wherever the torque stays within the limit; every cost that
is *reported* (validation, held-out, the baseline's) is computed on the clipped plant.
The penalty's weight sets which gains the gradient prefers, and a fixed one is wrong by
orders of magnitude from one task to the next (the starting law may demand 1e7 N m or 60):
by default it is *balanced*: ``w_limit = LIMIT_BALANCE * ISE / int (|tau| - limit)_+^2`` at
the starting gains on the first training batch, so the penalty starts at ``LIMIT_BALANCE``
times the ISE (``balanced_limit_weight``). Measured on the default task (best validation
cost; held-out improvement): fixed 1e-3 1.03e-3 (1.28x), 1e-6 1.03e-3 (1.27x), 1e-11
1.09e-3 (1.04x); balanced x1 (1.2e-10) 7.8e-4 (1.52x), x10 7.6e-4 (1.63x, with lr 0.1).
``LIMIT_BALANCE = 10`` was picked on the validation cost, not on the held-out one.
Scenarios come from a
``ScenarioDistribution`` by index (``fold_in(seed, index)``), so a batch is reproducible from
(seed, first index, size) alone.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from ftsmc_jax.simulator import simulator
from ftsmc_jax.scenarios import ScenarioDistribution, draw_scenario

from .risk import Risk


#: the default penalty starts at this multiple of the ISE (see the module docstring)
LIMIT_BALANCE = 10.0


@dataclasses.dataclass(frozen=True)
class CostWeights:
    effort: float = 0.0      # per (N m)^2 s
    variation: float = 0.0   # per N m of total variation


def scenario_batch(dist: ScenarioDistribution, system, seed: int, first: int, size: int):
    """Scenarios ``first .. first + size - 1`` of the distribution with ``seed``."""
    idx = jnp.arange(first, first + size, dtype=jnp.int32)
    scenarios, _ = jax.vmap(lambda i: draw_scenario(dist, system, seed, i))(idx)
    return scenarios


def make_scenario_costs(setup, weights: CostWeights = CostWeights(), checkpoint: bool = True,
                        limit_weight: float = 0.0):
    """``costs(gains, scenarios) -> (batch,)``: the cost of every scenario, with the simulator
    of ``setup`` (grid, metrics, system; only the gains are replaced). ``checkpoint``
    rematerialises each step in reverse mode (the default gradient strategy: ``ftsmc bench``
    measured it 3.2x faster than forward mode for the 14 gain components)."""
    sim = simulator(setup, checkpoint=checkpoint)

    def per_scenario(m):
        c = jnp.sum(m.ise)
        if limit_weight:
            c = c + limit_weight * jnp.sum(m.torque_excess)
        if weights.effort:
            c = c + weights.effort * jnp.sum(m.effort)
        if weights.variation:
            c = c + weights.variation * jnp.sum(m.torque_variation)
        return c

    def costs(gains, scenarios):
        system = setup.system.with_gains(gains)
        metrics = jax.vmap(sim, in_axes=(None, 0))(system, scenarios).metrics
        return jax.vmap(per_scenario)(metrics)

    return costs


def make_cost(setup, weights: CostWeights = CostWeights(), checkpoint: bool = True,
              limit_weight: float = 0.0, risk: Risk = Risk()):
    """``cost(gains, scenarios) -> ()``: the ``risk`` (tuning/risk.py; default the mean) of
    the per-scenario costs of a batch (``make_scenario_costs``)."""
    costs = make_scenario_costs(setup, weights, checkpoint, limit_weight)
    return lambda gains, scenarios: risk(costs(gains, scenarios))


def balanced_limit_weight(setup, gains, scenarios, balance: float = LIMIT_BALANCE) -> float:
    """``balance * ISE / torque excess`` (batch means, summed over joints) of the unclipped
    loop of ``setup`` at ``gains``: the penalty weight at which the penalty starts at
    ``balance`` times the ISE (0 when the torque never exceeds the limit: no penalty needed)."""
    sur = surrogate_setup(setup)
    sim = simulator(sur)
    system = sur.system.with_gains(gains)
    m = jax.vmap(sim, in_axes=(None, 0))(system, scenarios).metrics
    ise = float(jnp.mean(jnp.sum(m.ise, -1)))
    excess = float(jnp.mean(jnp.sum(m.torque_excess, -1)))
    return balance * ise / excess if excess > 0 else 0.0


def surrogate_setup(setup):
    """The setup whose loop does not clip the torque but whose metrics measure the torque
    above the limit (``torque_excess``): what the gradient is taken through."""
    if not setup.system.torque_limited:
        return setup
    limit = float(setup.system.torque_limit)
    return dataclasses.replace(
        setup, system=setup.system.replace(torque_limited=False),
        metric_config=dataclasses.replace(setup.metric_config, torque_ceiling=limit))
