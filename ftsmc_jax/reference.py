"""Reference joint trajectories (docs/model.md §3).

One family covers the paper's reference and its variants:
``q_d(t) = offset + amplitude * sin(frequency * t + phase) + step_size * H(t - step_time)``.
The paper's reference is ``[0.14 sin(0.5 t), 0.14 cos(0.5 t)]`` (phase pi/2 on joint 2). The
step experiment of Figs. 8-9 adds +0.05 rad at t = 20 s to both joints (our choice,
docs/model.md §8.9); its derivatives ignore the step's Dirac impulse, as a controller fed a
step command does.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from ._fastmath import sincos
from ._fusion import materialize, time_per_lane, traced_once
from ._pytree import pytree_dataclass


@pytree_dataclass
class Reference:
    """amplitude, frequency (rad/s), phase, offset, step_size: (n,); step_time: ()."""

    amplitude: jax.Array
    frequency: jax.Array
    phase: jax.Array
    offset: jax.Array
    step_time: jax.Array
    step_size: jax.Array


def paper_reference(dtype=jnp.float64) -> Reference:
    return Reference(amplitude=jnp.asarray([0.14, 0.14], dtype),
                     frequency=jnp.asarray([0.5, 0.5], dtype),
                     phase=jnp.asarray([0.0, math.pi / 2], dtype),
                     offset=jnp.zeros(2, dtype), step_time=jnp.asarray(0.0, dtype),
                     step_size=jnp.zeros(2, dtype))


@traced_once
def reference(ref: Reference, t):
    """(q_d, q_d', q_d'') at time t, each (n,)."""
    arg = ref.frequency * t + ref.phase
    if time_per_lane() and arg.dtype == jnp.float64:
        # Each lane at its own time (a study's queue): XLA's sine is a scalar libm call per
        # lane and stage, the vectorised polynomial is not (exact to |arg| = 1e9 rad; float32
        # keeps XLA's, as the force does, its polynomial's limit being 1e5 rad). Stored once,
        # as the arm's angles are, so fusion does not copy the polynomial into each reader.
        # Measured (BENCHMARKS.md, optimisation log 33): one attempt of 64 lanes 1.16x faster.
        both = materialize(jnp.stack(sincos(arg)))
        s, c = both[0], both[1]
    else:
        s, c = jnp.sin(arg), jnp.cos(arg)
    stepped = jnp.where(t >= ref.step_time, ref.step_size, jnp.zeros_like(ref.step_size))
    qd = ref.offset + ref.amplitude * s + stepped
    dqd = ref.amplitude * ref.frequency * c
    ddqd = -ref.amplitude * ref.frequency**2 * s
    # Stored once (``_fusion``): on a shared time grid these are one value per step for the
    # whole batch, and without this XLA recomputes the sines for every lane that reads them.
    out = materialize(jnp.stack([qd, dqd, ddqd]))
    return out[0], out[1], out[2]
