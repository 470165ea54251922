"""The surface chart: the closed loop in coordinates where the singular part of a
controller's commanded acceleration is cancelled exactly (docs/model.md §6).

A controller with ``uses_surface_chart`` commands ``v_s = -d/dt b(e)`` for its
``chart_potential`` ``b`` (the FTSMC law: ``b = k2 sig(e)^a1``, whose derivative
``k2 a1 |e|^(a1-1) e'`` is unbounded where an error component crosses zero). :func:`chart_step`
takes one step of any stepper in the chart and returns to plain coordinates.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from ._fusion import traced_once
from .arm import arm_terms
from .closed_loop import LoopState, Scenario, System, closed_loop_parts, closed_loop_rhs
from .plant import solve_small
from .reference import reference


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
    return solve_small(M0, chart[:, None] * M0)


def _base(system: System, t, q):
    qd, _, _ = reference(system.reference, t)
    return system.controller.chart_potential(q - qd)


def chart_offset(system: System, t, q, chart):
    """``Gamma(q) k2 sig(e)^a1`` (``gamma k2 sig(e)^a1`` without a limit): p = q' + offset."""
    if system.torque_limited:
        return _chart_matrix(_nominal_mass(system, q), chart) @ _base(system, t, q)
    return chart * _base(system, t, q)


@traced_once
def chart_rhs(system: System, scenario: Scenario, chart, t, y: LoopState):
    """:func:`closed_loop_rhs` in the surface chart (``y.dq`` holds p).

    ``p' = q''_regular + Gamma'(q; q') k2 sig(e)^a1 + residual``: the singular part of q'' and
    the chart's correction cancel exactly and are never formed; ``residual`` is the singular
    part on joints whose clipping changed since the step began (zero otherwise)."""
    if not system.torque_limited:
        x = y.replace(dq=y.dq - chart_offset(system, t, y.q, chart))
        dx, out, parts = closed_loop_parts(system, scenario, t, x)
        return dx.replace(dq=parts.regular), out
    base = _base(system, t, y.q)
    M0 = _nominal_mass(system, y.q)
    Gamma = _chart_matrix(M0, chart)
    x = y.replace(dq=y.dq - Gamma @ base)
    dx, out, parts = closed_loop_parts(system, scenario, t, x)
    _, dGamma = jax.jvp(lambda qq: _chart_matrix(_nominal_mass(system, qq), chart), (y.q,),
                        (x.dq,))
    gamma = 1 / (1 + scenario.errors.mass)
    changed = gamma * parts.unclipped - chart     # 0 unless a joint's clipping changed
    residual = solve_small(M0, jnp.where(changed != 0, changed * parts.singular_command, 0.0))
    dp = parts.regular + dGamma @ base + residual
    return dx.replace(dq=dp), out


def chart_maps(system: System, scenario: Scenario, gamma):
    """The loop in the chart ``gamma`` (``chart_gamma``): ``(rhs, enter, leave)`` with
    ``rhs(t, y)`` the loop in the chart, ``enter(t, x)`` a plain state in it and ``leave(t, y)``
    a chart state back in plain coordinates."""
    def rhs(s, v):
        return chart_rhs(system, scenario, gamma, s, v)

    def enter(t, x):
        return x.replace(dq=x.dq + chart_offset(system, t, x.q, gamma))

    def leave(t1, y1):
        return y1.replace(dq=y1.dq - chart_offset(system, t1, y1.q, gamma))

    return rhs, enter, leave


def run_chart(system: System, scenario: Scenario):
    """:func:`chart_maps` of a loop whose chart is the same for the whole run (no torque
    limit: the scalar ``gamma = 1/(1 + dM)``)."""
    if system.torque_limited:
        raise ValueError("with a torque limit the chart follows the clipping step by step "
                         "(enter_chart)")
    return chart_maps(system, scenario, chart_gamma(system, scenario, None))


def enter_chart(system: System, scenario: Scenario, t, x: LoopState):
    """The chart of a step from ``(t, x)``: ``(rhs, y, leave)`` with ``rhs(t, y)`` the loop in
    the chart, ``y`` the state ``x`` in it, and ``leave(t1, y1)`` the plain state of a chart
    state at ``t1`` (the same chart for the whole step)."""
    # with a torque limit the chart depends on which torques are clipped now
    torque = (closed_loop_rhs(system, scenario, t, x)[1].tau if system.torque_limited
              else None)
    rhs, enter, leave = chart_maps(system, scenario, chart_gamma(system, scenario, torque))
    return rhs, enter(t, x), leave


def chart_step(stepper, system: System, scenario: Scenario, t, x: LoopState, h):
    """One step of ``stepper`` (``ftsmc_jax.steppers``) from ``(t, x)`` taken in the surface
    chart: ``x`` is mapped to the chart, stepped, and mapped back with the same chart. The
    signals returned are those at ``(t, x)`` (the stepper's aux)."""
    rhs, y, leave = enter_chart(system, scenario, t, x)
    y1, out = stepper(rhs, t, y, h)
    return leave(t + h, y1), out
