"""The closed loop as one ordinary differential equation (SPEC 4).

State: joint angles and rates, the velocity filter that estimates ``q''`` for the network
input, and the network weights. The controller is evaluated inside every integrator stage,
so the loop is a continuous-time system that any ODE solver integrates the same way.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from ._powers import sig_pow
from ._pytree import pytree_dataclass
from .arm import Arm, arm_terms
from .controllers import NTSMCGains, fixed_time_torque, ntsmc_torque
from .forces import ForceParams, external_force
from .network import (RBFNetwork, adaptive_law, disturbance_estimate, network_input,
                      rbf_basis)
from .plant import PlantErrors, composite_disturbance, solve_small, true_acceleration
from .reference import Reference, reference
from .surface import (Gains, regular_error_acceleration, singular_error_acceleration,
                      sliding_surface)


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


@pytree_dataclass
class _AccelerationParts:
    """q'' split for the surface chart: ``regular`` (everything but the singular term),
    ``singular_command`` (``M0 s``, the singular part of the commanded torque, whether or not
    it is clipped), ``unclipped`` ((n,) 1.0 where the torque is not clipped)."""

    regular: jax.Array
    singular_command: jax.Array
    unclipped: jax.Array


def _loop(system: System, scenario: Scenario, t, x: LoopState):
    qd, dqd, ddqd = reference(system.reference, t)
    e, de = x.q - qd, x.dq - dqd
    nominal = arm_terms(system.arm, x.q, x.dq, system.dynamics)
    force = external_force(scenario.force, t)
    filtered_acc = (x.dq - x.z) / system.filter_time_constant
    zero = jnp.zeros_like(e)
    dW = jnp.zeros_like(x.W)
    w_hat = zero

    if system.controller == "ntsmc":
        tau_regular, S = ntsmc_torque(system.ntsmc, nominal, e, de, x.dq, ddqd)
        tau_singular = zero
    else:
        g = system.gains
        S = sliding_surface(g, e, de)
        v_regular = regular_error_acceleration(g, e, de, S)
        v_singular = singular_error_acceleration(g, e, de)
        if system.controller == "ftsmc-rbf":
            # e'' is not measured: the network sees the filtered estimate (default) or v.
            v = v_regular + v_singular
            dde = filtered_acc - ddqd if system.acceleration == "filtered" else v
            psi = rbf_basis(system.network, network_input(x.q, e, de, dde))
            w_hat = disturbance_estimate(x.W, psi)
            dW = adaptive_law(system.network, x.W, psi, S, nominal.M)
        # Law (11)/(20) with v split in two: tau = tau_regular + M0 v_singular. The two parts
        # stay separate all the way to q'' so that the chart cancels the singular one
        # exactly (in value and in derivatives: never as a difference of two huge numbers).
        tau_regular = fixed_time_torque(nominal, x.dq, ddqd, v_regular, w_hat)
        tau_singular = nominal.M @ v_singular

    singular_command = tau_singular
    tau = tau_regular + tau_singular
    unclipped = jnp.ones_like(tau)
    if system.torque_limited:
        unclipped = (jnp.abs(tau) < system.torque_limit).astype(tau.dtype)
        tau = jnp.clip(tau, -system.torque_limit, system.torque_limit)
        tau_regular = jnp.where(unclipped > 0, tau_regular, tau)
        tau_singular = unclipped * tau_singular
    ddq_regular = true_acceleration(nominal, scenario.errors, x.dq, tau_regular, force)
    ddq = ddq_regular + solve_small(nominal.M, tau_singular) / (1 + scenario.errors.mass)
    w = composite_disturbance(nominal, scenario.errors, x.dq, ddq, force)
    dx = LoopState(q=x.dq, dq=ddq, z=filtered_acc, W=dW)
    out = Outputs(q=x.q, dq=x.dq, q_ref=qd, e=e, de=de, tau=tau, S=S, disturbance=w,
                  disturbance_estimate=w_hat)
    return dx, out, _AccelerationParts(regular=ddq_regular, singular_command=singular_command,
                                       unclipped=unclipped)


def closed_loop_rhs(system: System, scenario: Scenario, t, x: LoopState):
    """Time derivative of the loop state, and the signals at (t, x)."""
    dx, out, _ = _loop(system, scenario, t, x)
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
#
# With a torque limit the singular part reaches q'' only through the joints whose torque is
# not clipped: it is ``Gamma(q) s`` with ``Gamma = gamma M0^-1 P M0``, ``P = diag(unclipped)``
# (``s = -k2 a1 |e|^(a1-1) e'``), so the chart becomes ``p = q' + Gamma(q) k2 sig(e)^a1`` and
# ``p' = q'' + Gamma k2 a1 |e|^(a1-1) e' + Gamma'(q; q') k2 sig(e)^a1``. P is chosen from the
# torque at the start of each step (all ones: the scalar chart; all zeros: plain coordinates).
def chart_gamma(system: System, scenario: Scenario, torque):
    """The chart for the coming step: the scalar ``gamma`` without a torque limit; with one,
    the (n,) mask of joints whose ``torque`` (at the step's start) is not clipped, times
    gamma."""
    gamma = 1 / (1 + scenario.errors.mass)
    if system.torque_limited:
        return gamma * (jnp.abs(torque) < system.torque_limit).astype(torque.dtype)
    return gamma


def _nominal_mass(system: System, q):
    return arm_terms(system.arm, q, jnp.zeros_like(q), system.dynamics).M


def _chart_matrix(M0, chart):
    """``Gamma(q) = M0(q)^-1 diag(chart) M0(q)`` (chart: gamma-scaled unclipped mask)."""
    return jnp.linalg.solve(M0, chart[:, None] * M0)


def _base(system: System, t, q):
    qd, _, _ = reference(system.reference, t)
    return system.gains.k2 * sig_pow(q - qd, system.gains.alpha1)


def chart_offset(system: System, t, q, chart):
    """``Gamma(q) k2 sig(e)^a1`` (``gamma k2 sig(e)^a1`` without a limit): p = q' + offset."""
    if system.torque_limited:
        return _chart_matrix(_nominal_mass(system, q), chart) @ _base(system, t, q)
    return chart * _base(system, t, q)


def chart_rhs(system: System, scenario: Scenario, chart, t, y: LoopState):
    """:func:`closed_loop_rhs` in the surface chart (``y.dq`` holds p).

    ``p' = q''_regular + Gamma'(q; q') k2 sig(e)^a1 + residual``: the singular part of q'' and
    the chart's correction cancel exactly and are never formed; ``residual`` is the singular
    part on joints whose clipping changed since the step began (zero otherwise)."""
    if not system.torque_limited:
        x = y.replace(dq=y.dq - chart_offset(system, t, y.q, chart))
        dx, out, parts = _loop(system, scenario, t, x)
        return dx.replace(dq=parts.regular), out
    base = _base(system, t, y.q)
    M0 = _nominal_mass(system, y.q)
    Gamma = _chart_matrix(M0, chart)
    x = y.replace(dq=y.dq - Gamma @ base)
    dx, out, parts = _loop(system, scenario, t, x)
    _, dGamma = jax.jvp(lambda qq: _chart_matrix(_nominal_mass(system, qq), chart), (y.q,),
                        (x.dq,))
    gamma = 1 / (1 + scenario.errors.mass)
    changed = gamma * parts.unclipped - chart     # 0 unless a joint's clipping changed
    residual = jnp.linalg.solve(M0, jnp.where(changed != 0, changed * parts.singular_command,
                                              0.0))
    dp = parts.regular + dGamma @ base + residual
    return dx.replace(dq=dp), out
