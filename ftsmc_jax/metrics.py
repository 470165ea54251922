"""Per-trajectory, per-joint performance metrics, accumulated inside the time loop.

Definitions (the paper does not define rise and settling time for a tracking error):

* rise time ``t_r``: first time ``|e_i| <= rise_fraction * |e_i(0)|`` (default 10 %: the error
  has covered 90 % of its initial value); inf if never;
* settling time ``t_s``: the end of the last step on which ``|e_i| > settle_fraction *
  max(|e_i(0)|, convergence_band)`` (default 2 %), i.e. from ``t_s`` on the error stays in the
  band; 0 if it never leaves it;
* steady-state error ``e_ss``: mean ``|e_i|`` over the final window of length
  ``min(steady_window, t_final / 4)`` (10 s of the paper's 40 s);
* ISE ``int e_i^2 dt`` and IAE ``int |e_i| dt`` over the whole horizon; torque effort
  ``int tau_i^2 dt``;
* peak ``|tau_i|`` and torque total variation ``sum |tau_i(t_{k+1}) - tau_i(t_k)|``
  (chattering; grows with the number of sign reversals);
* reaching time: first time ``|S_i| <= reaching_band``; inf if never;
* convergence time: end of the last step with ``|e_i| > convergence_band`` (absolute, rad);
* diverged: any non-finite state or signal.

Integrals use the left-point rule on the simulation grid (the signals are those at the start
of each step, which the integrator computes anyway).
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from ._pytree import pytree_dataclass

METRIC_NAMES = ("rise_time", "settling_time", "steady_state_error", "ise", "iae", "effort",
                "peak_torque", "torque_variation", "reaching_time", "convergence_time")


@dataclasses.dataclass(frozen=True)
class MetricConfig:
    """Bands and windows of the metric definitions (static, hashable)."""

    rise_fraction: float = 0.1
    settle_fraction: float = 0.02
    convergence_band: float = 1e-3
    reaching_band: float = 1e-5
    steady_window: float = 10.0
    # torque_excess integrates (|tau| - torque_ceiling)_+^2: a smooth penalty for a torque
    # limit that the loop itself does not clip (used by the tuner; inf: always 0)
    torque_ceiling: float = float("inf")

    def steady_start(self, t_final: float) -> float:
        return t_final - min(self.steady_window, t_final / 4)


@pytree_dataclass
class MetricAccumulator:
    """Running sums and event times, each (n,) but ``finite`` ()."""

    e0: jax.Array
    ise: jax.Array
    iae: jax.Array
    effort: jax.Array
    torque_excess: jax.Array
    steady_abs: jax.Array
    peak_torque: jax.Array
    torque_variation: jax.Array
    previous_torque: jax.Array
    rise_time: jax.Array
    settling_time: jax.Array
    reaching_time: jax.Array
    convergence_time: jax.Array
    finite: jax.Array


@pytree_dataclass
class Metrics:
    """Final metrics, each (n,) per joint (``diverged`` is ())."""

    rise_time: jax.Array
    settling_time: jax.Array
    steady_state_error: jax.Array
    ise: jax.Array
    iae: jax.Array
    effort: jax.Array
    peak_torque: jax.Array
    torque_variation: jax.Array
    reaching_time: jax.Array
    convergence_time: jax.Array
    diverged: jax.Array
    torque_excess: jax.Array


def metrics_init(out0) -> MetricAccumulator:
    """Start from the signals at t = 0 (they give |e(0)| and the first torque)."""
    zero = jnp.zeros_like(out0.e)
    inf = jnp.full_like(zero, jnp.inf)
    return MetricAccumulator(e0=jnp.abs(out0.e), ise=zero, iae=zero, effort=zero,
                             torque_excess=zero, steady_abs=zero,
                             peak_torque=zero, torque_variation=zero,
                             previous_torque=out0.tau,
                             rise_time=inf, settling_time=zero, reaching_time=inf,
                             convergence_time=zero, finite=jnp.asarray(True))


def _all_finite(tree):
    leaves = jax.tree_util.tree_leaves(tree)
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves]))


def metrics_update(cfg: MetricConfig, steady_start, acc: MetricAccumulator, t, h, out,
                   state) -> MetricAccumulator:
    """Fold the signals ``out`` at time ``t`` (step length ``h``) into the accumulator."""
    abs_e = jnp.abs(out.e)
    abs_tau = jnp.abs(out.tau)
    in_window = (t >= steady_start).astype(abs_e.dtype)
    settle_band = cfg.settle_fraction * jnp.maximum(acc.e0, cfg.convergence_band)
    return MetricAccumulator(
        e0=acc.e0,
        ise=acc.ise + h * out.e**2,
        iae=acc.iae + h * abs_e,
        effort=acc.effort + h * out.tau**2,
        torque_excess=(acc.torque_excess if cfg.torque_ceiling == float("inf") else
                       acc.torque_excess
                       + h * jnp.maximum(abs_tau - cfg.torque_ceiling, 0.0) ** 2),
        steady_abs=acc.steady_abs + in_window * h * abs_e,
        peak_torque=jnp.maximum(acc.peak_torque, abs_tau),
        torque_variation=acc.torque_variation + jnp.abs(out.tau - acc.previous_torque),
        previous_torque=out.tau,
        rise_time=jnp.where(jnp.isinf(acc.rise_time) & (abs_e <= cfg.rise_fraction * acc.e0),
                            t, acc.rise_time),
        settling_time=jnp.where(abs_e > settle_band, t + h, acc.settling_time),
        reaching_time=jnp.where(jnp.isinf(acc.reaching_time)
                                & (jnp.abs(out.S) <= cfg.reaching_band), t, acc.reaching_time),
        convergence_time=jnp.where(abs_e > cfg.convergence_band, t + h, acc.convergence_time),
        finite=acc.finite & _all_finite((out, state)),
    )


def _crossing(t0, t1, a0, a1, level):
    """Where the linear interpolant of ``a`` from ``(t0, a0)`` to ``(t1, a1)`` meets ``level``
    (clamped to the interval)."""
    span = a1 - a0
    frac = jnp.where(span != 0, (level - a0) / jnp.where(span != 0, span, 1.0), 1.0)
    return t0 + (t1 - t0) * jnp.clip(frac, 0.0, 1.0)


# 4-point Gauss-Legendre on [0, 1]: exact for the square of a cubic (degree 6)
_GL_NODES = (0.5 - 0.4305681557970263, 0.5 - 0.1699905217924281,
             0.5 + 0.1699905217924281, 0.5 + 0.4305681557970263)
_GL_WEIGHTS = (0.1739274225687269, 0.3260725774312731, 0.3260725774312731,
               0.1739274225687269)


def _hermite_square_integral(h, e0, de0, e1, de1):
    """``int_0^h e(t)^2 dt`` for the cubic Hermite interpolant of ``e`` from its values and
    rates at both ends (order 4, where the trapezoidal rule is order 2)."""
    total = 0.0
    for x, w in zip(_GL_NODES, _GL_WEIGHTS):
        e, _ = _hermite(x, h, e0, de0, e1, de1)
        total = total + w * e**2
    return h * total


def _hermite(x, h, e0, de0, e1, de1):
    """The cubic Hermite interpolant of ``e`` at ``t0 + x h`` and its rate (d/dt)."""
    p = ((2 * x**3 - 3 * x**2 + 1) * e0 + (x**3 - 2 * x**2 + x) * h * de0
         + (-2 * x**3 + 3 * x**2) * e1 + (x**3 - x**2) * h * de1)
    dp = ((6 * x**2 - 6 * x) * e0 + (3 * x**2 - 4 * x + 1) * h * de0
          + (-6 * x**2 + 6 * x) * e1 + (3 * x**2 - 2 * x) * h * de1) / h
    return p, dp


def _hermite_crossing(t0, t1, out0, out1, level):
    """Where ``|e|`` meets ``level`` inside ``[t0, t1]``, on the cubic Hermite interpolant of
    ``e`` (values and rates at both ends, error O(h^4)): three Newton steps from the linear
    interpolant's crossing, kept only where they bring ``|e|`` closer to ``level``."""
    h = t1 - t0
    safe_h = jnp.where(h > 0, h, 1.0)
    a0, a1 = jnp.abs(out0.e), jnp.abs(out1.e)
    span = a1 - a0
    x = jnp.clip(jnp.where(span != 0, (level - a0) / jnp.where(span != 0, span, 1.0), 1.0),
                 0.0, 1.0)
    args = (safe_h, out0.e, out0.de, out1.e, out1.de)
    p, _ = _hermite(x, *args)
    best, miss = x, jnp.abs(jnp.abs(p) - level)
    for _ in range(3):
        p, dp = _hermite(x, *args)
        slope = jnp.sign(p) * dp * safe_h
        x = jnp.clip(x - (jnp.abs(p) - level) / jnp.where(slope != 0, slope, 1.0), 0.0, 1.0)
        p, _ = _hermite(x, *args)
        closer = jnp.abs(jnp.abs(p) - level) < miss
        best, miss = jnp.where(closer, x, best), jnp.where(closer, jnp.abs(jnp.abs(p) - level),
                                                             miss)
    return t0 + h * best


def metrics_update_interval(cfg: MetricConfig, steady_start, acc: MetricAccumulator, t0, t1,
                            out0, out1, state) -> MetricAccumulator:
    """Fold the interval ``[t0, t1]`` of a variable step, with the signals ``out0`` at its
    start and ``out1`` at its end, into the accumulator: the ISE from the cubic Hermite
    interpolant of ``e`` (values and rates at both ends), the other integrals by the
    trapezoidal rule; the error's events (rise, settling, convergence) where the Hermite
    interpolant of ``|e|`` crosses its band, the reaching time where the linear interpolant
    of ``|S|`` does (S's rate is not among the signals; the steps near the surface are short,
    and the reaching time is measured against the exact integral of (9) to 1e-4 s)."""
    h = t1 - t0
    e0, e1 = jnp.abs(out0.e), jnp.abs(out1.e)
    tau0, tau1 = jnp.abs(out0.tau), jnp.abs(out1.tau)
    trap = lambda a, b: 0.5 * h * (a + b)  # noqa: E731
    # the part of the interval inside the steady-state window
    window = jnp.clip((t1 - steady_start) / jnp.where(h > 0, h, 1.0), 0.0, 1.0)
    settle_band = cfg.settle_fraction * jnp.maximum(acc.e0, cfg.convergence_band)
    rise_level = cfg.rise_fraction * acc.e0

    def last_exit(previous, band):
        # still outside at t1: t1; left the band inside the interval: the crossing
        return jnp.where(e1 > band, t1,
                         jnp.where(e0 > band, _hermite_crossing(t0, t1, out0, out1, band),
                                   previous))

    def first_entry(previous, a0, a1, level, crossing):
        entered = jnp.where(a0 <= level, t0, crossing)
        return jnp.where(jnp.isinf(previous) & ((a0 <= level) | (a1 <= level)), entered,
                         previous)

    excess = (acc.torque_excess if cfg.torque_ceiling == float("inf") else
              acc.torque_excess + trap(jnp.maximum(tau0 - cfg.torque_ceiling, 0.0) ** 2,
                                       jnp.maximum(tau1 - cfg.torque_ceiling, 0.0) ** 2))
    return MetricAccumulator(
        e0=acc.e0,
        ise=acc.ise + _hermite_square_integral(h, out0.e, out0.de, out1.e, out1.de),
        iae=acc.iae + trap(e0, e1),
        effort=acc.effort + trap(out0.tau**2, out1.tau**2),
        torque_excess=excess,
        steady_abs=acc.steady_abs + window * trap(e0, e1),
        peak_torque=jnp.maximum(acc.peak_torque, jnp.maximum(tau0, tau1)),
        torque_variation=acc.torque_variation + jnp.abs(out1.tau - out0.tau),
        previous_torque=out1.tau,
        rise_time=first_entry(acc.rise_time, e0, e1, rise_level,
                              _hermite_crossing(t0, t1, out0, out1, rise_level)),
        settling_time=last_exit(acc.settling_time, settle_band),
        reaching_time=first_entry(acc.reaching_time, jnp.abs(out0.S), jnp.abs(out1.S),
                                  cfg.reaching_band,
                                  _crossing(t0, t1, jnp.abs(out0.S), jnp.abs(out1.S),
                                            cfg.reaching_band)),
        convergence_time=last_exit(acc.convergence_time, cfg.convergence_band),
        finite=acc.finite & _all_finite((out1, state)),
    )


def metrics_finalize(acc: MetricAccumulator, steady_start, t_final) -> Metrics:
    return Metrics(rise_time=acc.rise_time, settling_time=acc.settling_time,
                   steady_state_error=acc.steady_abs / (t_final - steady_start),
                   ise=acc.ise, iae=acc.iae, effort=acc.effort, peak_torque=acc.peak_torque,
                   torque_variation=acc.torque_variation, reaching_time=acc.reaching_time,
                   convergence_time=acc.convergence_time, diverged=~acc.finite,
                   torque_excess=acc.torque_excess)


def metrics_from_samples(cfg: MetricConfig, t, outputs) -> Metrics:
    """The same metrics from a sampled trajectory (uniform samples ``t``, signals stacked on
    axis 0), e.g. to recompute a table from saved ``trajectory.npz`` files. Resolution is
    then the sampling interval instead of the integration step."""
    h = t[1] - t[0]
    t_final = float(t[-1])
    steady_start = cfg.steady_start(t_final)
    acc = metrics_init(jax.tree_util.tree_map(lambda x: x[0], outputs))

    def body(acc, xs):
        ti, out = xs
        return metrics_update(cfg, steady_start, acc, ti, h, out, out.q), None

    head = jax.tree_util.tree_map(lambda x: x[:-1], outputs)
    acc, _ = jax.lax.scan(body, acc, (t[:-1], head))
    return metrics_finalize(acc, steady_start, t_final)
