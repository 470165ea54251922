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
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from .adaptive import AdaptiveLoop


def _per_lane(mask, a, b):
    """``where(mask, a, b)`` with the (lanes,) mask broadcast over each leaf's trailing axes."""
    return jax.tree_util.tree_map(
        lambda x, y: jnp.where(mask.reshape(mask.shape + (1,) * (x.ndim - 1)), x, y), a, b)


def _take(tree, index):
    return jax.tree_util.tree_map(lambda a: a[index], tree)


def queue_runner(loop: AdaptiveLoop, lanes: int):
    """``run(system, scenarios) -> (metrics, steps)``, each leaf (queue length, ...): the
    metrics and step statistics of every scenario of the (queue length,)-batched
    ``scenarios``, as ``vmap`` of the plain loop gives them (the metrics-only loop of a study).
    ``lanes`` trajectories run at a time."""

    def run(system, scenarios):
        size = jax.tree_util.tree_leaves(scenarios)[0].shape[0]
        width = min(lanes, size)
        start = jax.vmap(loop.start, in_axes=(None, 0))
        attempt = jax.vmap(lambda sc, c: loop.attempt(system, sc, c)[0])
        going = jax.vmap(loop.going)
        finish = jax.vmap(lambda sc, c: loop.finish(system, sc, c), in_axes=(0, 0))

        def results_of(sc, c):
            rollout = finish(sc, c)
            return rollout.metrics, rollout.steps

        slot = jnp.arange(width, dtype=jnp.int32)          # the queue entry of each lane
        lane_scenarios = _take(scenarios, slot)
        carries = start(system, lane_scenarios)
        empty = jax.tree_util.tree_map(
            lambda a: jnp.zeros((size,) + a.shape[1:], a.dtype),
            jax.eval_shape(results_of, lane_scenarios, carries))
        state = (carries, lane_scenarios, slot, jnp.asarray(width, jnp.int32), empty)

        def refill(state):
            carries, lane_scenarios, slot, taken, results = state
            done = ~going(carries) & (slot < size)
            # finished lanes store their results (the rest write to an index that is dropped)
            where = jnp.where(done, slot, jnp.int32(size))
            results = jax.tree_util.tree_map(lambda buf, v: buf.at[where].set(v, mode="drop"),
                                             results, results_of(lane_scenarios, carries))
            # ... and take the next entries in lane order
            nxt = taken + jnp.cumsum(done, dtype=jnp.int32) - 1
            fresh_slot = jnp.where(nxt < size, nxt, jnp.int32(size))
            fresh_scenarios = _take(scenarios, jnp.minimum(fresh_slot, size - 1))
            fresh = start(system, fresh_scenarios)
            return (_per_lane(done, fresh, carries),
                    _per_lane(done, fresh_scenarios, lane_scenarios),
                    jnp.where(done, fresh_slot, slot),
                    taken + jnp.sum(done, dtype=jnp.int32), results)

        def body(state):
            carries, lane_scenarios, slot, taken, results = state
            # No select is needed to keep finished lanes as they are: an attempt changes
            # nothing in a trajectory that reached t_final or halted, and one that used up its
            # budget is refilled below, before its next attempt (lanes past the end of the
            # queue compute on, unread).
            carries = attempt(lane_scenarios, carries)
            state = (carries, lane_scenarios, slot, taken, results)
            finished = jnp.any(~going(carries) & (slot < size))
            return jax.lax.cond(finished, refill, lambda s: s, state)

        # lanes whose first scenario needs no attempt at all (t_final = 0) are refilled first
        state = refill(state)
        state = jax.lax.while_loop(lambda s: jnp.any(s[2] < size), body, state)
        metrics, steps = state[4]
        return metrics, steps

    return run
