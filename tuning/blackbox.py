"""Gradient-free baselines on the tuner's own problem, run for a wall-time budget: CMA-ES (the
``cma`` package, Hansen's reference implementation) and random search.

Both see what the gradient method sees: the same feasibility map (``Tuner.gains``: the
fixed-time conditions and the settling-time budget hold for every candidate), the same
training stream (generation ``g`` of CMA-ES is scored on training batch ``g``, the batch of
gradient step ``g``; random-search candidate ``c`` on batch ``c``), and the cost of the plant as
configured (clipped torque if limited, the same risk measure). CMA-ES searches the tuner's
unconstrained parameters (``parametrize.Parametrization``), starting at the starting gains
with step size ``sigma0`` in those units; its answer is the distribution's final mean, not the
best single candidate (which is the best on one batch of 8 scenarios, a noisy pick).

``cma`` was chosen over writing CMA-ES here: its step-size and covariance adaptation, restarts
and numerical safeguards are the standard reference, and a baseline only persuades if it is
the standard one. Its per-generation bookkeeping (~1 ms) is negligible next to the 64
trajectories a generation simulates.

A search records *snapshots* (elapsed wall time, evaluations, simulated trajectory-seconds,
the incumbent gains) so that a figure can show cost against time for every method.
"""
from __future__ import annotations

import dataclasses
import time

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np

from ftsmc_jax._pytree import tree_stack

from .parametrize import EXPONENTS, K_NAMES, RawGains, enforce_budget, perturbed_gains

#: random-search candidates scored together in one vmapped call
RANDOM_SEARCH_GROUP = 4
#: one random draw per gain component, in this order (the random search's key stream)
RAW_NAMES = K_NAMES + EXPONENTS

#: CMA-ES population: one compiled call scores a whole generation on one training batch
CMA_POPULATION = 8
#: initial step size in the unconstrained parameters (log / logit units: ~ a factor
#: e^0.5 on each gain at the start)
CMA_SIGMA0 = 0.5
#: a cost that is not finite (a diverged candidate) is told to CMA-ES as this
_WORST = 1e30


@dataclasses.dataclass(frozen=True)
class Snapshot:
    elapsed_s: float            # wall time since the search started (its compilation included)
    evaluations: int            # candidate evaluations (one batch of scenarios each)
    trajectory_seconds: float   # simulated time: evaluations x batch x horizon
    gains: object               # the incumbent ``Gains``


@dataclasses.dataclass(frozen=True)
class SearchResult:
    method: str
    gains: object               # the answer (``Gains``)
    evaluations: int
    elapsed_s: float
    snapshots: tuple            # of Snapshot, in time order, the last one the answer


def cma_es(tuner, seconds: float | None, seed: int, popsize: int = CMA_POPULATION,
           sigma0: float = CMA_SIGMA0, generations: int | None = None,
           log=None) -> SearchResult:
    """CMA-ES for ``seconds`` of wall time (the generation under way is finished) and/or at
    most ``generations`` generations (a run whose length does not depend on the machine)."""
    import cma      # a dependency of the project; imported here, where it is used

    if seconds is None and generations is None:
        raise ValueError("cma_es: give seconds or generations")

    u0 = tuner.param.raw(tuner.setup.system.gains)
    x0, unravel = jax.flatten_util.ravel_pytree(u0)
    es = cma.CMAEvolutionStrategy(np.asarray(x0, np.float64), sigma0,
                                  {"popsize": popsize, "seed": seed + 1, "verbose": -9})
    per_eval = tuner.trajectory_seconds_per_evaluation
    start, gen, snaps = time.perf_counter(), 0, []

    def gains_of(x):
        return tuner.gains(unravel(jnp.asarray(x, x0.dtype)))

    while (generations is None or gen < generations) and \
            (seconds is None or time.perf_counter() - start < seconds):
        xs = es.ask()
        scores = np.asarray(tuner.cost_of_candidates(tree_stack([gains_of(x) for x in xs]),
                                                     tuner.train_batch(gen)), np.float64)
        es.tell(xs, np.where(np.isfinite(scores), scores, _WORST).tolist())
        gen += 1
        elapsed = time.perf_counter() - start
        snaps.append(Snapshot(elapsed, gen * popsize, gen * popsize * per_eval,
                              gains_of(es.mean)))
        if log:
            log(f"  CMA-ES generation {gen}: best of batch {np.nanmin(scores):.4g} "
                f"({elapsed:.0f} s)")
    if not snaps:
        raise ValueError("cma_es: needs a positive budget")
    return SearchResult("cma_es", snaps[-1].gains, gen * popsize, snaps[-1].elapsed_s,
                        tuple(snaps))


def random_candidates(tuner, key_seed: int):
    """The random-search candidates, one after another: random gains around the start
    (``parametrize.perturbed_gains``: inside the same margins), each made to meet the budget.
    Candidate ``c`` is the same whatever the search's length (one key split per candidate)."""
    g0 = tuner.setup.system.gains
    key = jax.random.PRNGKey(key_seed)
    while True:
        key, *subs = jax.random.split(key, len(RAW_NAMES) + 1)
        eps = RawGains(**{n: jax.random.normal(k, jnp.shape(getattr(g0, n)), g0.k1.dtype)
                          for n, k in zip(RAW_NAMES, subs)})
        g = perturbed_gains(g0, eps)
        if tuner.opts.budget is not None:
            g = enforce_budget(g, tuner.opts.budget, tuner.opts.bound_kind)
        yield g


def random_search(tuner, key_seed: int, *, candidates: int | None = None,
                  seconds: float | None = None, log=None) -> SearchResult:
    """Random search over ``candidates`` candidates, or for ``seconds`` of wall time (the
    group under way is finished), each scored on its own training batch; the answer is the
    best score. ``RANDOM_SEARCH_GROUP`` candidates are scored per call (wider batches run
    faster on XLA CPU); a short last group is padded with repeats."""
    if (candidates is None) == (seconds is None):
        raise ValueError("random_search: give candidates or seconds")
    pool = random_candidates(tuner, key_seed)
    per_eval = tuner.trajectory_seconds_per_evaluation
    start, done, best, snaps = time.perf_counter(), 0, (float("inf"), None), []
    while (done < candidates) if candidates is not None else \
            (time.perf_counter() - start < seconds):
        count = RANDOM_SEARCH_GROUP if candidates is None else \
            min(RANDOM_SEARCH_GROUP, candidates - done)
        group = [next(pool) for _ in range(count)]
        idx = list(range(done, done + count))
        padded = idx + [idx[-1]] * (RANDOM_SEARCH_GROUP - count)
        members = group + [group[-1]] * (RANDOM_SEARCH_GROUP - count)
        scores = np.asarray(tuner.cost_of_gain_group(
            tree_stack(members), tree_stack([tuner.train_batch(c) for c in padded])))
        for c, g, score in zip(idx, group, scores[:count]):
            if np.isfinite(score) and float(score) < best[0]:
                best = (float(score), g)
            if log:
                log(c, candidates, float(score), best[0])
        done += count
        snaps.append(Snapshot(time.perf_counter() - start, done, done * per_eval,
                              best[1] if best[1] is not None else tuner.setup.system.gains))
    gains = best[1] if best[1] is not None else tuner.setup.system.gains
    return SearchResult("random_search", gains, done,
                        snaps[-1].elapsed_s if snaps else 0.0, tuple(snaps))


def thin(snapshots, count: int):
    """At most ``count`` snapshots, evenly spread in time, the last one always kept (what a
    cost-against-time curve is evaluated at)."""
    if len(snapshots) <= count:
        return tuple(snapshots)
    pick = np.unique(np.round(np.linspace(0, len(snapshots) - 1, count)).astype(int))
    return tuple(snapshots[i] for i in pick)
