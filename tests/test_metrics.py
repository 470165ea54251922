"""Metric definitions against closed forms on signals whose answers are known."""
import math

import jax.numpy as jnp
import numpy as np

from ftsmc_jax import MetricConfig, Outputs, metrics_from_samples


def synthetic(t, e, tau, S):
    z = jnp.zeros_like(e)
    return Outputs(q=e, dq=z, q_ref=z, e=e, de=z, tau=tau, tau_command=tau, S=S, disturbance=z,
                   disturbance_estimate=z)


def test_exponential_error_has_closed_form_metrics():
    h, T, tc = 1e-5, 4.0, 0.25
    t = jnp.arange(int(round(T / h)) + 1, dtype=jnp.float64) * h
    e0 = jnp.asarray([0.2, -0.05])
    e = e0[None, :] * jnp.exp(-t / tc)[:, None]
    tau = jnp.stack([jnp.sin(2 * math.pi * t), 3.0 * jnp.ones_like(t)], axis=1)
    S = 10.0 * e
    cfg = MetricConfig(rise_fraction=0.1, settle_fraction=0.02, convergence_band=1e-3,
                       reaching_band=1e-2, steady_window=1.0)
    m = metrics_from_samples(cfg, t, synthetic(t, e, tau, S))
    np.testing.assert_allclose(m.rise_time, tc * math.log(10), atol=2 * h)
    np.testing.assert_allclose(m.settling_time, tc * math.log(50), atol=2 * h)
    conv = tc * np.log(np.abs(np.asarray(e0)) / 1e-3)
    np.testing.assert_allclose(m.convergence_time, conv, atol=2 * h)
    reach = tc * np.log(10 * np.abs(np.asarray(e0)) / 1e-2)
    np.testing.assert_allclose(m.reaching_time, reach, atol=2 * h)
    ise = np.asarray(e0) ** 2 * tc / 2 * (1 - math.exp(-2 * T / tc))
    iae = np.abs(np.asarray(e0)) * tc * (1 - math.exp(-T / tc))
    np.testing.assert_allclose(m.ise, ise, rtol=1e-4)
    np.testing.assert_allclose(m.iae, iae, rtol=1e-4)
    # mean |e| over the last second: |e0| tc (e^{-3/tc} - e^{-4/tc}) / 1
    ss = np.abs(np.asarray(e0)) * tc * (math.exp(-3 / tc) - math.exp(-4 / tc))
    np.testing.assert_allclose(m.steady_state_error, ss, rtol=1e-3)
    np.testing.assert_allclose(m.peak_torque, [1.0, 3.0], atol=1e-6)
    # total variation of sin(2 pi t) over 4 periods is 16; a constant has none
    np.testing.assert_allclose(m.torque_variation, [16.0, 0.0], atol=1e-3)
    assert not bool(m.diverged)


def test_non_finite_signal_is_flagged_not_raised():
    t = jnp.linspace(0.0, 1.0, 101)
    e = jnp.ones((101, 2)).at[50, 1].set(jnp.nan)
    m = metrics_from_samples(MetricConfig(), t, synthetic(t, e, e, e))
    assert bool(m.diverged)


def test_never_reached_events_are_infinite():
    t = jnp.linspace(0.0, 1.0, 101)
    e = jnp.ones((101, 2))
    m = metrics_from_samples(MetricConfig(), t, synthetic(t, e, e, e))
    assert np.all(np.isinf(np.asarray(m.rise_time)))
    assert np.all(np.isinf(np.asarray(m.reaching_time)))
    np.testing.assert_allclose(m.settling_time, 1.0)
