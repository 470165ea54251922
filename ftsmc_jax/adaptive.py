"""Error-controlled integration: the Dormand–Prince 5(4) pair with a PI step-size controller,
per trajectory (docs/model.md §6).

``make_adaptive_simulator`` returns the same pure ``run(system, scenario) -> Rollout`` as
``rollout.make_simulator``, but every trajectory chooses its own steps: each attempt takes one
Dormand–Prince step (order 5, with the embedded order-4 solution for the error estimate),
measures the error norm ``RMS(err / (atol + rtol max(|y0|, |y1|)))`` over the whole state (arm,
velocity filter, network weights), accepts the step when the norm is <= 1 and proposes the next
step by the PI rule of Hairer, Nørsett and Wanner (II.4) / diffrax (``h * safety * norm^-b1 *
norm_prev^b2``). A rejected step is retried from the same state with a smaller step.

What the rollout of the fixed grid does stays the same in kind: the controller is evaluated
in every stage, chart controllers are stepped in the surface chart (chosen at each attempt's
start), and the metrics are accumulated inside the loop, here over each accepted interval
``[t0, t1]`` by the trapezoidal rule with event crossings placed by linear interpolation
(``metrics_update_interval``). Samples every ``save_every`` come from the method's own
4th-order dense output; steps are at most ``save_every`` long, so each step holds at most one
sample.

Loop: a ``lax.while_loop`` over attempts that stops when every trajectory of a batch has
reached ``t_final`` or used ``max_steps`` attempts (``differentiable=False``), or a
``lax.scan`` over exactly ``max_steps`` attempts with masked updates once ``t_final`` is
reached (``differentiable=True``, for reverse-mode gradients; each attempt checkpointed, so
memory is ~ the carry times ``max_steps``). The step-size decisions are treated as constants
(``stop_gradient`` on the error norm): the gradient is that of the solution on the step
sequence taken, which is what a finite difference with the same steps measures.

A trajectory is flagged ``inaccurate`` when it used up ``max_steps`` before ``t_final``, or
when a step had to be accepted at the floor ``h_min`` with its error norm above 1.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from ._pytree import pytree_dataclass, tree_select
from .closed_loop import Scenario, System, closed_loop_rhs, initial_state
from .metrics import (MetricConfig, metrics_finalize, metrics_init, metrics_update_interval)
from .rollout import Rollout, Trajectory
from .surface_chart import enter_chart

# Dormand and Prince (1980), RK5(4)7M; b of order 5 (FSAL: the 7th stage is f(t + h, y1)).
_C = (0.0, 1 / 5, 3 / 10, 4 / 5, 8 / 9, 1.0, 1.0)
_A = ((),
      (1 / 5,),
      (3 / 40, 9 / 40),
      (44 / 45, -56 / 15, 32 / 9),
      (19372 / 6561, -25360 / 2187, 64448 / 6561, -212 / 729),
      (9017 / 3168, -355 / 33, 46732 / 5247, 49 / 176, -5103 / 18656),
      (35 / 384, 0.0, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84))
# b (order 5) minus b* (order 4): the error estimate's weights
_E = (71 / 57600, 0.0, -71 / 16695, 71 / 1920, -17253 / 339200, 22 / 525, -1 / 40)
# Hairer's continuous extension of order 4 (dopri5.f, CONTD5)
_D = (-12715105075 / 11282082432, 0.0, 87487479700 / 32700410799,
      -10690763975 / 1880347072, 701980252875 / 199316789632, -1453857185 / 822651844,
      69997945 / 29380423)


@dataclasses.dataclass(frozen=True)
class Tolerances:
    """Static settings of the error control: rtol, atol (of the error norm), max_steps (step
    attempts per trajectory), h_first (the first attempt), h_min (the floor: a step there is
    accepted and the trajectory flagged), safety and the PI exponents, the limits of one
    change of step (``factor_min``, ``factor_max``)."""

    rtol: float = 1e-8
    atol: float = 1e-10
    max_steps: int = 200_000
    h_first: float = 1e-9
    h_min: float = 1e-14
    safety: float = 0.9
    beta1: float = 0.7 / 5       # integral part (k = order of the error estimate + 1)
    beta2: float = 0.4 / 5       # proportional part
    factor_min: float = 0.2
    factor_max: float = 10.0


@pytree_dataclass
class StepStatistics:
    """Per trajectory: accepted, rejected: () step counts; max_error_norm: () the largest
    error norm of an accepted step; min_step: () the smallest accepted step (s); inaccurate:
    () bool, max_steps used up or a step forced at h_min."""

    accepted: jax.Array
    rejected: jax.Array
    max_error_norm: jax.Array
    min_step: jax.Array
    inaccurate: jax.Array


def _axpy(base, terms):
    """``base + sum_i a_i k_i`` over pytrees (terms: pairs (a_i, k_i) with a_i traced)."""
    def one(b, *ks):
        out = b
        for (a, _), k in zip(terms, ks):
            out = out + a * k
        return out
    return jax.tree_util.tree_map(one, base, *[k for _, k in terms])


def dopri5_step(rhs, t, y, h, k1):
    """One Dormand–Prince step from ``(t, y)`` with first stage ``k1 = rhs(t, y)[0]``.
    Returns ``(y1, error, ks, out1)``: the order-5 solution, the embedded error estimate
    (pytrees), the seven stages and the signals at ``(t + h, y1)``."""
    ks = [k1]
    out1 = None
    for i in range(1, 7):
        yi = _axpy(y, [(h * a, ks[j]) for j, a in enumerate(_A[i]) if a != 0.0])
        ki, out = rhs(t + _C[i] * h, yi)
        ks.append(ki)
        if i == 6:
            y1, out1 = yi, out
    error = _axpy(jax.tree_util.tree_map(jnp.zeros_like, y),
                  [(h * e, ks[j]) for j, e in enumerate(_E) if e != 0.0])
    return y1, error, ks, out1


def dense_output(y0, y1, ks, h, theta):
    """The 4th-order interpolant of a Dormand–Prince step at ``t0 + theta h``."""
    d = _axpy(jax.tree_util.tree_map(jnp.zeros_like, y0),
              [(h * c, ks[j]) for j, c in enumerate(_D) if c != 0.0])

    def one(a, b, k1, k7, dd):
        r2 = b - a
        r3 = h * k1 - r2
        r4 = r2 - h * k7 - r3
        return a + theta * (r2 + (1 - theta) * (r3 + theta * (r4 + (1 - theta) * dd)))
    return jax.tree_util.tree_map(one, y0, y1, ks[0], ks[6], d)


def error_norm(error, y0, y1, tol: Tolerances):
    """RMS over every state component of ``error / (atol + rtol max(|y0|, |y1|))``."""
    parts = jax.tree_util.tree_leaves(jax.tree_util.tree_map(
        lambda e, a, b: (e / (tol.atol + tol.rtol * jnp.maximum(jnp.abs(a), jnp.abs(b))))**2,
        error, y0, y1))
    total = sum(jnp.sum(p) for p in parts)
    count = sum(p.size for p in parts)
    return jnp.sqrt(total / count)


def make_adaptive_simulator(t_final: float, save_every: float,
                            metric_config: MetricConfig = MetricConfig(),
                            tolerances: Tolerances = Tolerances(), *, save: bool = False,
                            differentiable: bool = False):
    """A pure ``run(system, scenario) -> Rollout`` integrated with error control (module
    docstring). The Rollout's ``steps`` holds the :class:`StepStatistics`."""
    steady_start = metric_config.steady_start(t_final)
    n_samples = int(round(t_final / save_every)) + 1
    tol = tolerances

    def run(system: System, scenario: Scenario) -> Rollout:
        x0 = initial_state(system, scenario)
        dtype = scenario.q0.dtype
        f = lambda t, x: closed_loop_rhs(system, scenario, t, x)  # noqa: E731
        _, out0 = f(jnp.zeros((), dtype), x0)
        t_end = jnp.asarray(t_final, dtype)
        h_max = jnp.asarray(save_every, dtype)
        chart = system.controller.uses_surface_chart

        def attempt(carry):
            t, x, h_prop, norm_prev, acc, stats, samples, k_next, tries = carry
            h = jnp.minimum(jnp.minimum(h_prop, h_max), t_end - t)
            if chart:
                rhs, y, leave = enter_chart(system, scenario, t, x)
            else:
                rhs, y, leave = f, x, (lambda t1, y1: y1)
            k1, out_start = rhs(t, y)
            y1, err, ks, out_end = dopri5_step(rhs, t, y, h, k1)
            norm = jax.lax.stop_gradient(error_norm(err, y, y1, tol))
            finite = jnp.isfinite(norm)
            at_floor = h <= tol.h_min
            accept = (finite & (norm <= 1.0)) | at_floor
            # PI proposal after an accepted step; a plain shrink after a rejected one
            safe_norm = jnp.where(finite, jnp.maximum(norm, 1e-10), 1e10)
            grow = tol.safety * safe_norm ** (-tol.beta1) * norm_prev ** tol.beta2
            shrink = tol.safety * safe_norm ** (-1 / 5)
            factor = jnp.clip(jnp.where(accept, grow, jnp.minimum(shrink, 1.0)),
                              tol.factor_min, tol.factor_max)
            h_next = jnp.maximum(h * factor, tol.h_min)
            t1 = t + h
            x1 = leave(t1, y1)
            new_acc = metrics_update_interval(metric_config, steady_start, acc, t, t1,
                                              out_start, out_end, x1)
            new_stats = StepStatistics(
                accepted=stats.accepted + 1, rejected=stats.rejected,
                max_error_norm=jnp.maximum(stats.max_error_norm, jnp.where(finite, norm,
                                                                           jnp.inf)),
                min_step=jnp.minimum(stats.min_step, h),
                inaccurate=stats.inaccurate | (at_floor & ~(finite & (norm <= 1.0))))
            active = t < t_end
            take = active & accept
            new_samples, new_k = samples, k_next
            if save:
                # at most one sample per accepted step (h <= save_every): one entry of the
                # buffer is written (not a select over the whole buffer each attempt)
                ts = k_next.astype(dtype) * save_every
                write = take & (ts > t) & (ts <= t1 * (1 + 1e-12)) & (k_next < n_samples)
                idx = jnp.minimum(k_next, n_samples - 1)
                out_s = rhs(ts, dense_output(y, y1, ks, h, jnp.clip((ts - t) / h, 0.0, 1.0)))[1]
                new_samples = jax.tree_util.tree_map(
                    lambda buf, v: buf.at[idx].set(jnp.where(write, v, buf[idx])), samples,
                    out_s)
                new_k = k_next + write.astype(k_next.dtype)
            t_out = jnp.where(take, jnp.where(t_end - t1 <= 1e-12 * t_final, t_end, t1), t)
            return (t_out, tree_select(take, x1, x), jnp.where(active, h_next, h_prop),
                    jnp.where(take, jnp.maximum(safe_norm, 1e-4), norm_prev),
                    tree_select(take, new_acc, acc), tree_select(take, new_stats, stats.replace(
                        rejected=stats.rejected + (active & ~accept).astype(
                            stats.rejected.dtype))),
                    new_samples, new_k,
                    tries + active.astype(tries.dtype))

        zero_i = jnp.zeros((), jnp.int32)
        stats0 = StepStatistics(accepted=zero_i, rejected=zero_i,
                                max_error_norm=jnp.zeros((), dtype),
                                min_step=jnp.asarray(jnp.inf, dtype),
                                inaccurate=jnp.asarray(False))
        samples0 = None
        if save:
            samples0 = jax.tree_util.tree_map(
                lambda a: jnp.broadcast_to(a, (n_samples,) + a.shape).astype(a.dtype), out0)
        carry = (jnp.zeros((), dtype), x0, jnp.asarray(tol.h_first, dtype),
                 jnp.ones((), dtype), metrics_init(out0), stats0, samples0,
                 jnp.asarray(1, jnp.int32), zero_i)
        if differentiable:
            body = jax.checkpoint(attempt)
            carry, _ = jax.lax.scan(lambda c, _: (body(c), None), carry, None,
                                    length=tol.max_steps)
        else:
            carry = jax.lax.while_loop(
                lambda c: (c[0] < t_end) & (c[8] < tol.max_steps), attempt, carry)
        t, x, _, _, acc, stats, samples, _, _ = carry
        stats = stats.replace(inaccurate=stats.inaccurate | (t < t_end))
        _, out_final = f(t, x)
        acc = acc.replace(finite=acc.finite & jnp.all(jnp.isfinite(out_final.q))
                          & jnp.all(jnp.isfinite(out_final.tau)))
        metrics = metrics_finalize(acc, steady_start, t_final)
        trajectory = None
        if save:
            times = jnp.arange(n_samples, dtype=dtype) * save_every
            trajectory = Trajectory(t=times, outputs=samples)
        return Rollout(metrics=metrics, final_state=x, trajectory=trajectory, steps=stats)

    return run


def tolerances_from_config(cfg: dict) -> Tolerances:
    s = cfg["simulation"]
    return Tolerances(rtol=s["rtol"], atol=s["atol"], max_steps=s["max_steps"],
                      h_first=s["dt_first"])
