"""Gradient-based gain tuning with optax, checkpointed so that a resumed run continues with
the identical history, and a random-search baseline at the same simulation budget.

One step: draw the step's training batch (fresh indices per step, or the same batch every
step), evaluate the cost of the current feasible gains and its gradient with respect to the
unconstrained parameters (reverse mode through the checkpointed scan), and apply
``apply_if_finite(chain(clip_by_global_norm, adam))``. Every ``val_every`` steps the gains are
scored on a fixed validation set; the best are kept, and the run stops early after
``patience`` evaluations without improvement.
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from ftsmc_jax._output import write_npz_atomic

from .objective import (CostWeights, balanced_limit_weight, make_cost, scenario_batch,
                        surrogate_setup)
from .parametrize import (EXPONENTS, K_NAMES, Parametrization, RawGains, enforce_budget,
                          feasible_gains, gain_columns, joint_bound, perturbed_gains)

#: random-search candidates scored together in one vmapped call
RANDOM_SEARCH_GROUP = 4
# one random draw per gain component, in this order (the baseline's key stream)
RAW_NAMES = K_NAMES + EXPONENTS
# Scenario streams: disjoint seeds for training, validation and the held-out test.
VALIDATION_SEED_OFFSET = 1_000_003
TEST_SEED_OFFSET = 2_000_003


@dataclasses.dataclass(frozen=True)
class TunerOptions:
    steps: int = 40
    batch: int = 8
    seed: int = 0
    lr: float = 0.1
    clip: float = 1.0
    budget: float | None = None
    bound_kind: str = "paper"
    fresh_batches: bool = True
    val_every: int = 5
    val_batches: int = 2
    patience: int = 4
    weights: CostWeights = CostWeights()
    # per (N m)^2 s above the torque limit (surrogate only); None: balanced (objective.py)
    limit_weight: float | None = None


def make_optimizer(opts: TunerOptions):
    return optax.apply_if_finite(
        optax.chain(optax.clip_by_global_norm(opts.clip), optax.adam(opts.lr)),
        max_consecutive_errors=5)


class Tuner:
    def __init__(self, setup, dist, opts: TunerOptions):
        self.setup, self.dist, self.opts = setup, dist, opts
        self.param = Parametrization(setup.system.gains)
        # reported costs: the plant as configured (clipped torque if limited)
        self.cost_of_gains = jax.jit(make_cost(setup, opts.weights, checkpoint=False))
        self.cost_of_gain_group = jax.jit(jax.vmap(make_cost(setup, opts.weights,
                                                             checkpoint=False)))
        # the gradient: through the unclipped loop with the limit as a penalty (objective.py)
        self.limit_weight = 0.0
        if setup.system.torque_limited:
            self.limit_weight = (opts.limit_weight if opts.limit_weight is not None else
                                 balanced_limit_weight(setup, setup.system.gains,
                                                       self.train_batch(0)))
        surrogate = make_cost(surrogate_setup(setup), opts.weights,
                              limit_weight=self.limit_weight)

        def objective(u, scenarios):
            g = feasible_gains(self.param, u, opts.budget, opts.bound_kind)
            return surrogate(g, scenarios)

        self.value_and_grad = jax.jit(jax.value_and_grad(objective))
        self.optimizer = make_optimizer(opts)

    # ------------------------------------------------------------------ pieces
    def gains(self, u):
        return feasible_gains(self.param, u, self.opts.budget, self.opts.bound_kind)

    def bound(self, g) -> float:
        return float(jnp.max(joint_bound(g, self.opts.bound_kind)))

    def train_batch(self, step: int):
        first = step * self.opts.batch if self.opts.fresh_batches else 0
        return scenario_batch(self.dist, self.setup.system, self.opts.seed, first,
                              self.opts.batch)

    def mean_cost(self, g, seed_offset: int, batches: int) -> float:
        """Mean cost over ``batches`` batches of the stream ``seed + seed_offset`` (batches
        of the training size, so one compiled function serves every evaluation)."""
        return float(np.mean([float(self.cost_of_gains(g, b))
                              for b in self.batches(seed_offset, batches)]))

    def batches(self, seed_offset: int, count: int):
        """The first ``count`` batches (training size) of the stream ``seed + seed_offset``."""
        b = self.opts.batch
        return [scenario_batch(self.dist, self.setup.system, self.opts.seed + seed_offset,
                               k * b, b) for k in range(count)]

    # ------------------------------------------------------------------ state
    def initial_state(self):
        u = self.param.raw(self.setup.system.gains)
        with jax.numpy_dtype_promotion("standard"):
            opt_state = self.optimizer.init(u)
        return {"step": 0, "u": u, "opt_state": opt_state, "history": [],
                "best_val": None, "best_u": u, "since_best": 0, "stopped_early": False}

    def save(self, state, path: Path):
        leaves = jax.tree_util.tree_leaves((state["u"], state["opt_state"], state["best_u"]))
        meta = {k: state[k] for k in ("step", "history", "best_val", "since_best",
                                      "stopped_early")}
        write_npz_atomic(path, meta=np.frombuffer(json.dumps(meta).encode(), np.uint8),
                         **{f"leaf_{i}": np.asarray(x) for i, x in enumerate(leaves)})

    def load(self, path: Path):
        fresh = self.initial_state()
        data = np.load(path)
        treedef = jax.tree_util.tree_structure((fresh["u"], fresh["opt_state"],
                                                fresh["best_u"]))
        leaves = [jnp.asarray(data[f"leaf_{i}"]) for i in range(treedef.num_leaves)]
        u, opt_state, best_u = jax.tree_util.tree_unflatten(treedef, leaves)
        meta = json.loads(bytes(data["meta"]).decode())
        return {**meta, "u": u, "opt_state": opt_state, "best_u": best_u}

    # ------------------------------------------------------------------ the loop
    def run(self, state, checkpoint: Path | None = None, log=None):
        o = self.opts
        while state["step"] < o.steps and not state["stopped_early"]:
            s = state["step"]
            g = self.gains(state["u"])
            loss, grad = self.value_and_grad(state["u"], self.train_batch(s))
            grad_norm = float(jnp.sqrt(sum(jnp.sum(x**2) for x in
                                           jax.tree_util.tree_leaves(grad))))
            row = {"step": s, **gain_columns(g), "loss": float(loss),
                   "grad_norm": grad_norm, "bound": self.bound(g), "val_loss": None}
            if s % o.val_every == 0 or s == o.steps - 1:
                val = self.mean_cost(g, VALIDATION_SEED_OFFSET, o.val_batches)
                row["val_loss"] = val
                if state["best_val"] is None or val < state["best_val"]:
                    state["best_val"], state["best_u"], state["since_best"] = val, state["u"], 0
                else:
                    state["since_best"] += 1
                    state["stopped_early"] = state["since_best"] >= o.patience
            # optax's bias correction mixes a Python float and an int32 count, which strict
            # dtype promotion (e.g. under the test suite) rejects
            with jax.numpy_dtype_promotion("standard"):
                updates, state["opt_state"] = self.optimizer.update(grad, state["opt_state"],
                                                                    state["u"])
            state["u"] = optax.apply_updates(state["u"], updates)
            state["history"].append(row)
            state["step"] = s + 1
            if log:
                log(row, state)
            if checkpoint is not None:
                self.save(state, checkpoint)
        return state

    # ------------------------------------------------------------------ baseline
    def random_search(self, candidates: int, key_seed: int, log=None):
        """Gradient-free baseline: ``candidates`` random gains around the start
        (``parametrize.perturbed_gains``: inside the same margins), each made to meet the same
        budget and scored on the next training batch; returns (best score, best gains)."""
        g0 = self.setup.system.gains
        key = jax.random.PRNGKey(key_seed)
        pool = []
        for _ in range(candidates):
            key, *subs = jax.random.split(key, len(RAW_NAMES) + 1)
            eps = RawGains(**{n: jax.random.normal(k, jnp.shape(getattr(g0, n)), g0.k1.dtype)
                              for n, k in zip(RAW_NAMES, subs)})
            g = perturbed_gains(g0, eps)
            if self.opts.budget is not None:
                g = enforce_budget(g, self.opts.budget, self.opts.bound_kind)
            pool.append(g)
        # Score RANDOM_SEARCH_GROUP candidates per call (each on its own training batch): wider
        # batches run faster on XLA CPU; the short last group is padded with repeats.
        best = (float("inf"), None)
        stack = lambda xs: jax.tree_util.tree_map(lambda *a: jnp.stack(a), *xs)  # noqa: E731
        for first in range(0, candidates, RANDOM_SEARCH_GROUP):
            idx = list(range(first, min(first + RANDOM_SEARCH_GROUP, candidates)))
            padded = idx + [idx[-1]] * (RANDOM_SEARCH_GROUP - len(idx))
            scores = self.cost_of_gain_group(stack([pool[c] for c in padded]),
                                             stack([self.train_batch(c) for c in padded]))
            for c, score in zip(idx, np.asarray(scores)):
                score = float(score)
                if np.isfinite(score) and score < best[0]:
                    best = (score, pool[c])
                if log:
                    log(c, candidates, score, best[0])
        return best
