"""Error-controlled trajectories streamed through a fixed set of lanes (docs/model.md §6).

Under ``vmap`` a batch of error-controlled trajectories runs until its slowest lane is done:
every lane pays for the largest step count of the batch. Step counts vary a lot between
scenarios (a 1024-scenario batch over 0.25 s, measured: the batch did 2.06x the attempts its
trajectories needed). Here ``lanes`` lanes work through a queue of scenarios instead: a lane
whose trajectory is done stores its result and starts the next scenario nobody has taken, so
lanes wait for each other only at the end of the queue.

Each trajectory is computed by the same pieces (``adaptive.AdaptiveLoop``) as a plain run,
attempt for attempt. Which lane runs which scenario depends only on the queue and on the step
counts of its trajectories, so the results are a function of the queue's contents alone (a
study keeps its queues fixed by the number of scenarios, ``montecarlo``).

The queue's program is traced with shared values stored once (``_fusion``), as the fixed
grid's is, and with each lane at its own time: the arm's angles and the reference take the
vectorised polynomial sincos in float64, where a plain run of a few lanes keeps XLA's sine
(one attempt's program: 44 sine and 57 cosine calls plain, none queued). So a queued
trajectory agrees with a plain run of the same scenario to rounding, not bit for bit.
Measured (BENCHMARKS.md, optimisation log 31 and 33): one attempt of 64 lanes 4.88 ->
4.20 us for the arm's, and 1.16x faster again for the reference's; ``ftsmc montecarlo --n
2048 --t-final 2`` simulated 1.10x faster for the reference's.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ._fusion import shared_values_stored
from .adaptive import AdaptiveLoop


class _Queue(NamedTuple):
    """The loop's state: per lane its trajectory's carry, its scenario and its queue entry
    (``size`` once the queue is exhausted); the entries taken so far; the results buffer."""

    carries: object
    scenarios: object
    slot: jax.Array
    taken: jax.Array
    results: object


def per_lane(mask, a, b):
    """``where(mask, a, b)`` with the (lanes,) mask broadcast over each leaf's trailing axes."""
    return jax.tree_util.tree_map(
        lambda x, y: jnp.where(mask.reshape(mask.shape + (1,) * (x.ndim - 1)), x, y), a, b)


def take(tree, index):
    return jax.tree_util.tree_map(lambda a: a[index], tree)


def queue_runner(loop: AdaptiveLoop, lanes: int):
    """``run(system, scenarios, count=None) -> (metrics, steps)``, each leaf (queue length,
    ...): the metrics and step statistics of every scenario of the (queue length,)-batched
    ``scenarios``, as ``vmap`` of the plain loop gives them (the metrics-only loop of a study).
    ``lanes`` trajectories run at a time. ``count`` (traced): only the first ``count``
    scenarios are run (the others' results are zeros); none at all costs no attempt."""

    def run(system, scenarios, count=None):
        # at trace time: the module docstring says why
        with shared_values_stored(time_per_lane=True):
            return _run(system, scenarios, count)

    def _run(system, scenarios, count):
        size = jax.tree_util.tree_leaves(scenarios)[0].shape[0]
        bound = jnp.int32(size) if count is None else jnp.minimum(count, size).astype(jnp.int32)
        start = jax.vmap(loop.start, in_axes=(None, 0))
        attempt = jax.vmap(lambda sc, c: loop.attempt(system, sc, c)[0])
        going = jax.vmap(loop.going)
        finish = jax.vmap(lambda sc, c: loop.finish(system, sc, c))

        def results_of(sc, c):
            rollout = finish(sc, c)
            return rollout.metrics, rollout.steps

        def done(q: _Queue):
            """Lanes whose trajectory needs no more attempts and whose result is not stored."""
            return ~going(q.carries) & (q.slot < size)

        def refill(q: _Queue, finished):
            # finished lanes store their results (the rest write to an index that is dropped)
            where = jnp.where(finished, q.slot, jnp.int32(size))
            results = jax.tree_util.tree_map(lambda buf, v: buf.at[where].set(v, mode="drop"),
                                             q.results, results_of(q.scenarios, q.carries))
            # ... and take the next entries in lane order
            nxt = q.taken + jnp.cumsum(finished, dtype=jnp.int32) - 1
            fresh_slot = jnp.where(nxt < bound, nxt, jnp.int32(size))
            fresh_scenarios = take(scenarios, jnp.minimum(fresh_slot, size - 1))
            return _Queue(per_lane(finished, start(system, fresh_scenarios), q.carries),
                          per_lane(finished, fresh_scenarios, q.scenarios),
                          jnp.where(finished, fresh_slot, q.slot),
                          q.taken + jnp.sum(finished, dtype=jnp.int32), results)

        def body(q: _Queue):
            # No select is needed to keep finished lanes as they are: an attempt changes
            # nothing in a trajectory that reached t_final or halted, and one that used up its
            # budget is refilled below, before its next attempt (lanes past the end of the
            # queue compute on, unread).
            q = q._replace(carries=attempt(q.scenarios, q.carries))
            finished = done(q)
            return jax.lax.cond(jnp.any(finished), refill, lambda q, _: q, q, finished)

        width = min(lanes, size)
        slot = jnp.arange(width, dtype=jnp.int32)          # the queue entry of each lane
        first = take(scenarios, slot)
        carries = start(system, first)
        slot = jnp.where(slot < bound, slot, jnp.int32(size))    # lanes with nothing to run
        empty = jax.tree_util.tree_map(lambda a: jnp.zeros((size,) + a.shape[1:], a.dtype),
                                       jax.eval_shape(results_of, first, carries))
        q = _Queue(carries, first, slot, jnp.minimum(jnp.int32(width), bound), empty)
        # lanes whose first scenario needs no attempt at all (t_final = 0) are refilled first
        q = refill(q, done(q))
        q = jax.lax.while_loop(lambda q: jnp.any(q.slot < size), body, q)
        return q.results

    return run


def rerun_where(run, system, scenarios, redo, results):
    """``results`` (``(metrics, steps)`` of the queue-ordered ``scenarios``) with the
    scenarios where ``redo`` (a (queue length,) mask) replaced by ``run(system, ...,
    count)``'s (a :func:`queue_runner`): those scenarios, in queue order, are put first and
    only they are run, so that the cost is theirs alone and the result is a function of the
    queue's contents."""
    order = jnp.argsort((~redo).astype(jnp.int32), stable=True)
    count = jnp.sum(redo.astype(jnp.int32))
    again = take(run(system, take(scenarios, order), count), jnp.argsort(order))
    return per_lane(redo, again, results)
