"""The closed loop as one ordinary differential equation (docs/model.md §4).

State: joint angles and rates, and the controller's own state (for the proposed law the
velocity filter that estimates ``q''`` for the network input, and the network weights). The
controller is evaluated inside every integrator stage, so the loop is a continuous-time system
that any ODE solver integrates the same way.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from ._fusion import traced_once
from ._pytree import pytree_dataclass
from .arm import Arm, arm_terms
from .controllers import Controller, Measurement
from .forces import ForceParams, external_force
from .plant import PlantErrors, composite_disturbance, solve_small, true_acceleration
from .reference import Reference, reference
from .surface import Gains


@pytree_dataclass(static=("dynamics", "torque_limited"))
class System:
    """Everything shared by a batch of trajectories (and what the tuner differentiates).

    arm: nominal arm (the controller's model; the true arm adds the scenario's errors);
    reference; controller: the control law in use (a pytree :class:`Controller`, which holds
    its own gains); torque_limit: () N m, used when ``torque_limited``.
    Static: dynamics ("closed-form" | "autodiff"), torque_limited.
    """

    arm: Arm
    reference: Reference
    controller: Controller
    torque_limit: jax.Array
    dynamics: str = "closed-form"
    torque_limited: bool = False

    @property
    def gains(self) -> Gains:
        """The controller's fixed-time gains (controllers with ``has_fixed_time_gains``)."""
        if not self.controller.has_fixed_time_gains:
            raise AttributeError(f"the {self.controller.name} controller has no fixed-time "
                                 "gains")
        return self.controller.gains

    def with_gains(self, gains: Gains) -> "System":
        """The same system with other fixed-time gains (what the tuner changes)."""
        return self.replace(controller=self.controller.replace(gains=gains))


@pytree_dataclass
class Scenario:
    """One trajectory's own data: q0, dq0: (n,) initial state; errors: true-plant model
    errors; force: external force parameters."""

    q0: jax.Array
    dq0: jax.Array
    errors: PlantErrors
    force: ForceParams


@pytree_dataclass
class LoopState:
    """q, dq: (n,) joint angles (rad) and rates (rad/s); controller: the controller's own
    state (its ``init_state``; ``()`` when it has none)."""

    q: jax.Array
    dq: jax.Array
    controller: object


@pytree_dataclass
class Outputs:
    """Signals at one instant, each (n,): q, dq, q_ref, e, de, tau (applied, after the
    actuator limit), tau_command (what the law asks for, before the limit: where it crosses
    the limit the loop has a corner), S (the controller's surface), disturbance (true
    composite w), disturbance_estimate (the controller's compensation, ``W^T psi`` for the
    network; zeros without one)."""

    q: jax.Array
    dq: jax.Array
    q_ref: jax.Array
    e: jax.Array
    de: jax.Array
    tau: jax.Array
    tau_command: jax.Array
    S: jax.Array
    disturbance: jax.Array
    disturbance_estimate: jax.Array


def initial_state(system: System, scenario: Scenario) -> LoopState:
    return LoopState(q=scenario.q0, dq=scenario.dq0,
                     controller=system.controller.init_state(scenario.q0, scenario.dq0))


@pytree_dataclass
class AccelerationParts:
    """q'' split for the surface chart: ``regular`` (everything but the singular term),
    ``singular_command`` (``M0 s``, the singular part of the commanded torque, whether or not
    it is clipped), ``unclipped`` ((n,) 1.0 where the torque is not clipped)."""

    regular: jax.Array
    singular_command: jax.Array
    unclipped: jax.Array


@traced_once
def closed_loop_parts(system: System, scenario: Scenario, t, x: LoopState):
    """:func:`closed_loop_rhs` plus q'' split into the parts the surface chart needs."""
    qd, dqd, ddqd = reference(system.reference, t)
    e, de = x.q - qd, x.dq - dqd
    nominal = arm_terms(system.arm, x.q, x.dq, system.dynamics)
    force = external_force(scenario.force, t)
    command = system.controller.command(
        Measurement(t=t, q=x.q, dq=x.dq, q_ref=qd, dq_ref=dqd, ddq_ref=ddqd, e=e, de=de,
                    nominal=nominal), x.controller)
    # The law's torque comes in two parts, tau = tau_regular + M0 v_singular, kept apart all
    # the way to q'' so that the surface chart cancels the singular one exactly.
    tau_regular, tau_singular = command.torque, command.singular_torque
    singular_command = tau_singular
    tau = tau_command = tau_regular + tau_singular
    unclipped = jnp.ones_like(tau)
    if system.torque_limited:
        unclipped = (jnp.abs(tau) < system.torque_limit).astype(tau.dtype)
        tau = jnp.clip(tau, -system.torque_limit, system.torque_limit)
        tau_regular = jnp.where(unclipped > 0, tau_regular, tau)
        tau_singular = unclipped * tau_singular
    ddq_regular = true_acceleration(nominal, scenario.errors, x.dq, tau_regular, force)
    ddq = ddq_regular + solve_small(nominal.M, tau_singular) / (1 + scenario.errors.mass)
    w = composite_disturbance(nominal, scenario.errors, x.dq, ddq, force)
    dx = LoopState(q=x.dq, dq=ddq, controller=command.state_rate)
    out = Outputs(q=x.q, dq=x.dq, q_ref=qd, e=e, de=de, tau=tau, tau_command=tau_command,
                  S=command.S, disturbance=w,
                  disturbance_estimate=command.disturbance_estimate)
    return dx, out, AccelerationParts(regular=ddq_regular, singular_command=singular_command,
                                       unclipped=unclipped)


def closed_loop_rhs(system: System, scenario: Scenario, t, x: LoopState):
    """Time derivative of the loop state, and the signals at (t, x)."""
    dx, out, _ = closed_loop_parts(system, scenario, t, x)
    return dx, out
