"""The closed loop as one ordinary differential equation (SPEC 4).

State: joint angles and rates, the velocity filter that estimates ``q''`` for the network
input, and the network weights. The controller is evaluated inside every integrator stage,
so the loop is a continuous-time system that any ODE solver integrates the same way.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from ._pytree import pytree_dataclass
from .arm import Arm, arm_terms
from .controllers import NTSMCGains, fixed_time_torque, ntsmc_torque
from .forces import ForceParams, external_force
from .network import (RBFNetwork, adaptive_law, disturbance_estimate, network_input,
                      rbf_basis)
from .plant import PlantErrors, composite_disturbance, true_acceleration
from .reference import Reference, reference
from .surface import Gains, commanded_error_acceleration, sliding_surface


@pytree_dataclass(static=("controller", "acceleration", "dynamics", "torque_limited"))
class System:
    """Everything shared by a batch of trajectories (and what the tuner differentiates).

    arm: nominal arm (the controller's model; the true arm adds the scenario's errors);
    reference; gains: FTSMC gains; ntsmc: comparison-controller gains; network: RBF settings;
    filter_time_constant: () s, of the velocity filter that estimates ``q''``;
    torque_limit: () N m, used when ``torque_limited``.
    Static: controller ("ftsmc-rbf" | "ftsmc" | "ntsmc"), acceleration ("filtered" |
    "commanded": the ``e''`` fed to the network), dynamics ("closed-form" | "autodiff").
    """

    arm: Arm
    reference: Reference
    gains: Gains
    ntsmc: NTSMCGains
    network: RBFNetwork
    filter_time_constant: jax.Array
    torque_limit: jax.Array
    controller: str = "ftsmc-rbf"
    acceleration: str = "filtered"
    dynamics: str = "closed-form"
    torque_limited: bool = False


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
    """q, dq: (n,) joint angles (rad) and rates (rad/s); z: (n,) velocity-filter state;
    W: (nodes, n) network weights."""

    q: jax.Array
    dq: jax.Array
    z: jax.Array
    W: jax.Array


@pytree_dataclass
class Outputs:
    """Signals at one instant, each (n,): q, dq, q_ref, e, de, tau, S (the controller's
    surface; for ntsmc its own surface s), disturbance (true composite w),
    disturbance_estimate (network output ``W^T psi``)."""

    q: jax.Array
    dq: jax.Array
    q_ref: jax.Array
    e: jax.Array
    de: jax.Array
    tau: jax.Array
    S: jax.Array
    disturbance: jax.Array
    disturbance_estimate: jax.Array


def initial_state(system: System, scenario: Scenario) -> LoopState:
    """W(0) = 0 and the filter starts at the measured velocity (z(0) = q'(0))."""
    n = scenario.q0.shape[0]
    nodes = system.network.centers.shape[0]
    return LoopState(q=scenario.q0, dq=scenario.dq0, z=scenario.dq0,
                     W=jnp.zeros((nodes, n), scenario.q0.dtype))


def closed_loop_rhs(system: System, scenario: Scenario, t, x: LoopState):
    """Time derivative of the loop state, and the signals at (t, x)."""
    qd, dqd, ddqd = reference(system.reference, t)
    e, de = x.q - qd, x.dq - dqd
    nominal = arm_terms(system.arm, x.q, x.dq, system.dynamics)
    force = external_force(scenario.force, t)
    filtered_acc = (x.dq - x.z) / system.filter_time_constant
    zero = jnp.zeros_like(e)
    dW = jnp.zeros_like(x.W)
    w_hat = zero

    if system.controller == "ntsmc":
        tau, S = ntsmc_torque(system.ntsmc, nominal, e, de, x.dq, ddqd)
    else:
        S = sliding_surface(system.gains, e, de)
        v = commanded_error_acceleration(system.gains, e, de, S)
        if system.controller == "ftsmc-rbf":
            # e'' is not measured: the network sees the filtered estimate (default) or v.
            dde = filtered_acc - ddqd if system.acceleration == "filtered" else v
            psi = rbf_basis(system.network, network_input(x.q, e, de, dde))
            w_hat = disturbance_estimate(x.W, psi)
            dW = adaptive_law(system.network, x.W, psi, S, nominal.M)
        tau = fixed_time_torque(nominal, x.dq, ddqd, v, w_hat)

    if system.torque_limited:
        tau = jnp.clip(tau, -system.torque_limit, system.torque_limit)
    ddq = true_acceleration(nominal, scenario.errors, x.dq, tau, force)
    w = composite_disturbance(nominal, scenario.errors, x.dq, ddq, force)
    dx = LoopState(q=x.dq, dq=ddq, z=filtered_acc, W=dW)
    out = Outputs(q=x.q, dq=x.dq, q_ref=qd, e=e, de=de, tau=tau, S=S, disturbance=w,
                  disturbance_estimate=w_hat)
    return dx, out
