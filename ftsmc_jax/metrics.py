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
