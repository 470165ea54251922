"""External force on the end effector (docs/model.md §3): f(t) in N, planar (x, y).

Every family is one smooth-or-stepped function of time with per-trajectory parameters:
``f(t) = sum_k a_k sin(w_k t + p_k) + sum_j s_j H(t - t_j)`` per axis. The families differ only
in how the parameters are drawn, so one pure :func:`external_force` serves all of them and a
batch of trajectories of one family has one array shape.

Random families draw from ``fold_in(PRNGKey(seed), index)``: a trajectory's force depends on
its index and the seed, never on the batch it runs in.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from ._fastmath import sincos
from ._pytree import pytree_dataclass

FAMILIES = ("paper", "none", "multisine", "steps", "noise")


@pytree_dataclass
class ForceParams:
    """amplitude, frequency (rad/s), phase: (2, K) sinusoid terms per axis;
    step_time: (J,) s; step_size: (J, 2) N."""

    amplitude: jax.Array
    frequency: jax.Array
    phase: jax.Array
    step_time: jax.Array
    step_size: jax.Array


def _sin(x):
    """sin x. In float64 the vectorised polynomial of ``_fastmath`` (within 0.8 ulp; XLA's CPU
    sine is a scalar libm call, and the multisine's 16 sines per evaluation were a quarter of
    a Monte Carlo step attempt, BENCHMARKS.md log entry 16), exact up to |x| = 1e9 rad, i.e.
    for 1e7 s at the highest frequency a family draws; in float32 its limit (1e5 rad, ~50 min
    at 5 Hz) is too close, so XLA's."""
    return sincos(x)[0] if x.dtype == jnp.float64 else jnp.sin(x)


def external_force(p: ForceParams, t):
    """(2,) force at time t."""
    sines = jnp.sum(p.amplitude * _sin(p.frequency * t + p.phase), axis=1)
    on = (t >= p.step_time).astype(p.step_size.dtype)
    return sines + on @ p.step_size


def _empty(dtype):
    z = jnp.zeros((2, 0), dtype)
    return dict(amplitude=z, frequency=z, phase=z, step_time=jnp.zeros((0,), dtype),
                step_size=jnp.zeros((0, 2), dtype))


def paper_force(amplitude, dtype=jnp.float64) -> ForceParams:
    """The default force ``A [sin t, cos t]`` (the paper gives none; docs/model.md §8.4)."""
    parts = _empty(dtype)
    parts.update(amplitude=jnp.full((2, 1), amplitude, dtype), frequency=jnp.ones((2, 1), dtype),
                 phase=jnp.asarray([[0.0], [math.pi / 2]], dtype))
    return ForceParams(**parts)


def sample_force(kind: str, key, *, amplitude, t_final, components=8,
                 frequency_band=(0.1, 5.0), steps=3, dtype=jnp.float64) -> ForceParams:
    """Draw one trajectory's force parameters.

    * ``paper``: ``A [sin t, cos t]`` (no randomness);
    * ``none``: zero;
    * ``multisine``: ``components`` sines per axis, frequencies log-uniform over
      ``frequency_band`` (Hz), phases uniform, amplitudes uniform then scaled to sum to ``A``
      (so ``|f_axis| <= A``);
    * ``steps``: ``steps`` steps at uniform times in ``[0, t_final]``, sizes uniform in ``[-A, A]``
      per axis;
    * ``noise``: band-limited noise of RMS ``A`` per axis: ``components`` equal-amplitude sines
      at jittered, evenly spaced frequencies across ``frequency_band``, random phases.
    """
    if kind == "paper":
        return paper_force(amplitude, dtype)
    parts = _empty(dtype)
    if kind == "none":
        return ForceParams(**parts)
    k_amp, k_freq, k_phase = jax.random.split(key, 3)
    lo, hi = frequency_band
    shape = (2, components)
    phase = jax.random.uniform(k_phase, shape, dtype, 0.0, 2 * math.pi)
    if kind == "multisine":
        u = jax.random.uniform(k_freq, shape, dtype)
        freq_hz = jnp.exp(math.log(lo) + u * (math.log(hi) - math.log(lo)))
        raw = jax.random.uniform(k_amp, shape, dtype, 1e-3, 1.0)
        amp = amplitude * raw / jnp.sum(raw, axis=1, keepdims=True)
        parts.update(amplitude=amp, frequency=2 * math.pi * freq_hz, phase=phase)
    elif kind == "noise":
        slots = (jnp.arange(components, dtype=dtype)[None, :]
                 + jax.random.uniform(k_freq, shape, dtype)) / components
        freq_hz = lo + (hi - lo) * slots
        amp = jnp.full(shape, amplitude * math.sqrt(2.0 / components), dtype)
        parts.update(amplitude=amp, frequency=2 * math.pi * freq_hz, phase=phase)
    elif kind == "steps":
        parts.update(step_time=jax.random.uniform(k_freq, (steps,), dtype, 0.0, t_final),
                     step_size=jax.random.uniform(k_amp, (steps, 2), dtype, -amplitude, amplitude))
    else:
        raise ValueError(f"unknown force family {kind!r}; expected one of {FAMILIES}")
    return ForceParams(**parts)


def trajectory_key(seed: int, index):
    """The key of trajectory ``index``: ``fold_in(PRNGKey(seed), index)``."""
    return jax.random.fold_in(jax.random.PRNGKey(seed), index)
