"""Steppers: how one step of the closed loop is integrated.

The contract, for every stepper::

    stepper(rhs, t, y, h) -> (y1, aux)

* ``rhs(t, y) -> (dy, aux)``: the time derivative of the state pytree ``y`` and the signals
  at ``(t, y)`` (an :class:`~ftsmc_jax.closed_loop.Outputs`);
* ``y1``: the state at ``t + h``, a pytree of the same structure as ``y``;
* ``aux``: the signals at the step's *start* ``(t, y)``, i.e. the aux of the first call
  ``rhs(t, y)``. The in-loop metrics integrate by the left-point rule over the step (ISE,
  IAE, effort, total variation, event times), and the saved samples are the signals at the
  sample times, so a stepper must never return the aux of another stage.

A stepper is pure and traceable (it runs inside ``lax.scan``, ``vmap`` and ``grad``) and
knows nothing of the controller, the surface chart, the grid or the metrics: the rollout
(``ftsmc_jax.rollout``) chooses the times and step sizes, maps to and from the surface chart
around the step (``ftsmc_jax.surface_chart.chart_step``) and accumulates the metrics. Pass one
to ``make_simulator(..., stepper=...)``.
"""
from __future__ import annotations

import jax


def rk4_step(rhs, t, y, h):
    """One classical Runge-Kutta step (order 4) of ``y' = rhs(t, y)[0]`` under the contract
    above: the aux of the first stage comes back with the new state, so outputs cost no extra
    evaluation."""
    def axpy(a, dy, base):
        return jax.tree_util.tree_map(lambda b, d: b + a * d, base, dy)

    k1, aux = rhs(t, y)
    k2, _ = rhs(t + 0.5 * h, axpy(0.5 * h, k1, y))
    k3, _ = rhs(t + 0.5 * h, axpy(0.5 * h, k2, y))
    k4, _ = rhs(t + h, axpy(h, k3, y))
    y1 = jax.tree_util.tree_map(
        lambda b, a1, a2, a3, a4: b + (h / 6) * (a1 + 2 * a2 + 2 * a3 + a4), y, k1, k2, k3, k4)
    return y1, aux


#: the default stepper
DEFAULT_STEPPER = rk4_step
