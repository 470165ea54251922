"""The closed loop as one ordinary differential equation (SPEC 4).

State: joint angles and rates, the velocity filter that estimates ``q''`` for the network
input, and the network weights. The controller is evaluated inside every integrator stage,
so the loop is a continuous-time system that any ODE solver integrates the same way.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from ._powers import abs_pow, sig_pow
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
    W: (n, nodes) network weights, stored transposed (the paper's W is nodes x n)."""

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
                     W=jnp.zeros((n, nodes), scenario.q0.dtype))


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


# ----------------------------------------------------------------------------- surface chart
# The FTSMC law puts ``-k2 a1 |e|^(a1-1) e'`` into the joint acceleration: an integrable but
# unbounded singularity each time an error component crosses zero. A fixed-step RK4 that
# samples it near the crossing makes an O(h) velocity error of random size (measured: up to
# 2e-5 rad over 2 s at dt = 1e-4 and, by bad luck, no better at 5e-5). Because the true arm is
# ``(1 + dM) M0``, that singular part of q'' is exactly ``-gamma d/dt[k2 sig(e)^a1]`` with
# ``gamma = 1/(1 + dM)`` whenever the torque is not clipped. Integrating
# ``p = q' + gamma k2 sig(e)^a1`` instead of q' removes it: ``p'`` is Hoelder-continuous. The
# chart is exact (q' is recovered from p and q), so this is the same ODE in other coordinates.
def chart_gamma(system: System, scenario: Scenario, previous_torque):
    """The coefficient of the chart for the coming step (0: plain coordinates)."""
    gamma = 1 / (1 + scenario.errors.mass)
    if system.torque_limited:
        clipped = jnp.any(jnp.abs(previous_torque) >= system.torque_limit)
        gamma = jnp.where(clipped, jnp.zeros_like(gamma), gamma)
    return gamma


def chart_offset(system: System, t, q, gamma):
    """``gamma k2 sig(e)^a1``: p = q' + offset."""
    qd, _, _ = reference(system.reference, t)
    return gamma * system.gains.k2 * sig_pow(q - qd, system.gains.alpha1)


def chart_rhs(system: System, scenario: Scenario, gamma, t, y: LoopState):
    """:func:`closed_loop_rhs` in the surface chart (``y.dq`` holds p)."""
    x = y.replace(dq=y.dq - chart_offset(system, t, y.q, gamma))
    dx, out = closed_loop_rhs(system, scenario, t, x)
    g = system.gains
    dp = dx.dq + gamma * g.k2 * g.alpha1 * abs_pow(out.e, g.alpha1 - 1) * out.de
    return dx.replace(dq=dp), out
