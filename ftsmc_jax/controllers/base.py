"""The seam every control law plugs into.

A controller is a frozen pytree dataclass (its gains are leaves, so they can be traced,
vmapped and differentiated; modes are static) with:

* ``init_state(q0, dq0)``: its own state at t = 0 (a pytree; ``()`` when it has none),
  integrated by the rollout together with the arm;
* ``command(m, state) -> Command``: the torque it asks for from the :class:`Measurement` at one
  instant, the rate of its own state, and the signals it reports (its surface ``S``, its
  disturbance estimate);
* ``kinks(signals)``: values whose zero crossings are where the law is not smooth in time (a
  ``sat`` corner, a fractional power at zero); error control ends its steps there (none by
  default);
* class attributes that the rest of the program asks instead of comparing names:
  ``uses_surface_chart`` (its torque has a part ``M0 v_s`` with ``v_s = -d/dt b(e)``, for the
  ``chart_potential`` ``b``; the rollout then integrates in the surface chart that cancels it
  exactly, docs/model.md §6), ``obeys_reaching_law`` (on the ideal plant its ``S`` obeys the
  paper's reaching law (9) exactly: the fixed-time study compares reaching times with the exact
  integral of (9)), ``has_fixed_time_gains`` (it holds the ``Gains`` of (8)-(9) as
  ``gains``, which the tuner tunes and the bounds (14), (19), (27) are about) and
  ``grades_kinks`` (error control takes the steps at its kinks graded,
  ``ftsmc_jax.time_warp``: measured to help where the kinks are the Hoelder points of (8)-(9)).

The controller is evaluated inside every integrator stage, so the loop is one ODE.
Adding a controller: one module with its class, its ``build(cfg, dtype)`` and its config
section, plus one entry in ``ftsmc_jax.controllers.REGISTRY`` (docs/extending.md).
"""
from __future__ import annotations

from typing import ClassVar

import jax
import jax.numpy as jnp

from .._pytree import pytree_dataclass
from ..arm import ArmTerms


@pytree_dataclass
class Measurement:
    """What a control law sees at time t (each (n,) unless said):
    q, dq: joint angles and rates; q_ref, dq_ref, ddq_ref: the reference and its two
    derivatives; e = q - q_ref, de = dq - dq_ref; nominal: the nominal model's M0, C0, G0 at
    (q, dq) (the controller's model of the arm); t: () time."""

    t: jax.Array
    q: jax.Array
    dq: jax.Array
    q_ref: jax.Array
    dq_ref: jax.Array
    ddq_ref: jax.Array
    e: jax.Array
    de: jax.Array
    nominal: ArmTerms


@pytree_dataclass
class Command:
    """What a control law returns (each (n,) unless said).

    torque: the commanded torque without its singular part; singular_torque: ``M0 v_s``, the
    part that the surface chart cancels (zeros for a controller without chart; the torque
    applied is ``torque + singular_torque``, clipped by the actuator limit); S: the surface the
    controller drives to zero (reported as the signal ``S``); disturbance_estimate: what it
    compensates for (zeros without a network); state_rate: the time derivative of its own
    state (same structure as the state)."""

    torque: jax.Array
    singular_torque: jax.Array
    S: jax.Array
    disturbance_estimate: jax.Array
    state_rate: object


class Controller:
    """Base of the control laws: the defaults of the seam (no state, no chart)."""

    name: ClassVar[str] = ""
    uses_surface_chart: ClassVar[bool] = False
    obeys_reaching_law: ClassVar[bool] = False
    has_fixed_time_gains: ClassVar[bool] = False
    grades_kinks: ClassVar[bool] = False

    def init_state(self, q0, dq0):
        """The controller's own state at t = 0: none by default."""
        return ()

    def command(self, m: Measurement, state) -> Command:
        raise NotImplementedError

    def kinks(self, signals):
        """(k,) values, from the reported signals at one instant, whose zero crossings are
        where the law is not smooth in time (error control lands its steps on them): none by
        default."""
        return jnp.zeros((0,), signals.q.dtype)

    def chart_potential(self, e):
        """``b(e)`` with ``v_s = -d/dt b(e)`` (only where ``uses_surface_chart``)."""
        raise NotImplementedError(f"{type(self).__name__} does not use the surface chart")
