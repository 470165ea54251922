"""Gradient-based gain tuning with optax, checkpointed so that a resumed run continues with
the identical history (the gradient-free baselines are in tuning/blackbox.py).

One step: draw the step's training batch (fresh indices per step, or the same batch every
step), evaluate the cost of the current feasible gains and its gradient with respect to the
unconstrained parameters (reverse mode through the checkpointed scan), and apply
``apply_if_finite(chain(clip_by_global_norm, adam))``. With a tail risk the step draws
``Risk.screen_size(batch)`` scenarios, ranks them by a forward pass of the same cost and takes
the gradient through the ``batch`` worst only (tail screening, tuning/risk.py): the gradient
of the risk of all of them, at the reverse-pass cost of ``batch``. Every ``val_every`` steps
the gains are scored on a fixed validation set; the best are kept, and the run stops early after
``patience`` evaluations without improvement. A step whose training cost is not finite (a
scenario diverged) sends the iterate back to the best validated gains and halves the step.
"""
from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from ftsmc_jax._output import write_npz_atomic
from ftsmc_jax.simulator import simulator
from ftsmc_jax.xla_options import jit

from .objective import (CostWeights, balanced_limit_weight, make_cost, make_scenario_costs,
                        scenario_batch, surrogate_setup)
from .parametrize import Parametrization, feasible_gains, gain_columns, joint_bound
from .risk import Risk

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
    risk: Risk = Risk()      # how a batch's per-scenario costs become one (tuning/risk.py)
    # with a tail risk: draw Risk.screen_size(batch) scenarios per step, differentiate the
    # batch worst (tuning/risk.py)
    tail_screen: bool = True


def make_optimizer(opts: TunerOptions):
    return optax.apply_if_finite(
        optax.chain(optax.clip_by_global_norm(opts.clip), optax.adam(opts.lr)),
        max_consecutive_errors=5)


class Tuner:
    def __init__(self, setup, dist, opts: TunerOptions):
        self.setup, self.dist, self.opts = setup, dist, opts
        self.param = Parametrization(setup.system.gains)
        # scenarios per training draw (validation_batches scales with it)
        self.screen = opts.risk.screen_size(opts.batch) if opts.tail_screen else opts.batch
        # reported costs: the plant as configured (clipped torque if limited)
        cost = make_cost(setup, opts.weights, checkpoint=False, risk=opts.risk)
        self.cost_of_gains = jit(cost)
        self.scenario_costs = jit(make_scenario_costs(setup, opts.weights,
                                                      checkpoint=False))
        # a group of candidates, each on its own batch (random search) or on one (CMA-ES)
        self.cost_of_gain_group = jit(jax.vmap(cost))
        self.cost_of_candidates = jit(jax.vmap(cost, in_axes=(0, None)))
        # one scenario's saved trajectory (the report's figures and peak torques)
        self.trajectory = jit(simulator(setup, save=True))
        # the gradient: through the unclipped loop with the limit as a penalty (objective.py)
        self.limit_weight = 0.0
        if setup.system.torque_limited:
            # balanced on the first batch of the stream, whatever the risk: the same weight,
            # so the same surrogate, as the mean's (a tail-balanced weight, 4x smaller on the
            # default task, measured no better: BENCHMARKS.md, tail screening)
            self.limit_weight = (opts.limit_weight if opts.limit_weight is not None else
                                 balanced_limit_weight(setup, setup.system.gains,
                                                       scenario_batch(dist, setup.system,
                                                                      opts.seed, 0,
                                                                      opts.batch)))
        sur = surrogate_setup(setup)
        if self.screen > opts.batch:
            # the tail of the screened draw: the batch largest costs with their weights
            # (the rest are 0: Risk.screen_size keeps the tail mass within the batch)
            w = opts.risk.tail_weights(self.screen)
            weights = jnp.asarray(w[:opts.batch] / w.sum(), setup.system.gains.k1.dtype)
            per = make_scenario_costs(sur, opts.weights, limit_weight=self.limit_weight)
            surrogate = lambda g, tail: jnp.sum(weights * per(g, tail))  # noqa: E731
            ranking = make_scenario_costs(sur, opts.weights, checkpoint=False,
                                          limit_weight=self.limit_weight)
            self.screen_costs = jit(lambda u, s: ranking(self.gains(u), s))
        else:
            surrogate = make_cost(sur, opts.weights, limit_weight=self.limit_weight,
                                  risk=opts.risk)

        def objective(u, scenarios):
            g = feasible_gains(self.param, u, opts.budget, opts.bound_kind)
            return surrogate(g, scenarios)

        self.value_and_grad = jit(jax.value_and_grad(objective))
        self.optimizer = make_optimizer(opts)

    # ------------------------------------------------------------------ pieces
    @property
    def trajectory_seconds_per_evaluation(self) -> float:
        """Simulated time of one evaluation (a training draw of scenarios over the horizon;
        a screened gradient step simulates the tail's again, in its reverse pass)."""
        return self.screen * float(self.setup.grid.t_final)

    def gains(self, u):
        return feasible_gains(self.param, u, self.opts.budget, self.opts.bound_kind)

    def bound(self, g) -> float:
        return float(jnp.max(joint_bound(g, self.opts.bound_kind)))

    def train_batch(self, step: int):
        """The scenarios of training step ``step`` (``self.screen`` of them)."""
        first = step * self.screen if self.opts.fresh_batches else 0
        return scenario_batch(self.dist, self.setup.system, self.opts.seed, first, self.screen)

    def step_value_and_grad(self, u, step: int):
        """The training cost at ``u`` on step ``step``'s scenarios and its gradient; with
        tail screening, through the tail that a forward pass ranks (NaN when a screened
        scenario diverged, as the sort over all of them would be)."""
        scenarios = self.train_batch(step)
        if self.screen == self.opts.batch:
            return self.value_and_grad(u, scenarios)
        costs = np.asarray(self.screen_costs(u, scenarios))
        if not np.isfinite(costs).all():
            return jnp.nan, jax.tree_util.tree_map(jnp.zeros_like, u)
        tail = np.argsort(-costs, kind="stable")[:self.opts.batch]
        return self.value_and_grad(u, jax.tree_util.tree_map(lambda a: a[tail], scenarios))

    def set_cost(self, g, seed_offset: int, batches: int) -> float:
        """The cost (the risk of the per-scenario costs, the mean by default) of the set made
        of the first ``batches`` batches of the stream ``seed + seed_offset`` (batches of the
        training size, so one compiled function serves every evaluation)."""
        return self.opts.risk.of_values(np.concatenate(
            [np.asarray(self.scenario_costs(g, b)) for b in self.batches(seed_offset, batches)]))

    @property
    def validation_batches(self) -> int:
        """Batches in the validation set: ``val_batches`` per screened draw's worth of
        scenarios (a tail risk is judged on as many scenarios as it is tuned on)."""
        return self.opts.val_batches * -(-self.screen // self.opts.batch)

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
        # elapsed: wall time (s) at the end of each step, across resumes (not in the history,
        # which a resumed run reproduces exactly)
        return {"step": 0, "u": u, "opt_state": opt_state, "history": [], "elapsed": [],
                "best_val": None, "best_u": u, "since_best": 0, "stopped_early": False,
                "step_scale": 1.0}

    def save(self, state, path: Path):
        leaves = jax.tree_util.tree_leaves((state["u"], state["opt_state"], state["best_u"]))
        meta = {k: state[k] for k in ("step", "history", "elapsed", "best_val", "since_best",
                                      "stopped_early", "step_scale")}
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
        return {"elapsed": [], "step_scale": 1.0, **meta, "u": u, "opt_state": opt_state,
                "best_u": best_u}

    # ------------------------------------------------------------------ the loop
    def run(self, state, checkpoint: Path | None = None, log=None):
        o = self.opts
        before = state["elapsed"][-1] if state["elapsed"] else 0.0
        t0 = time.perf_counter()
        while state["step"] < o.steps and not state["stopped_early"]:
            s = state["step"]
            g = self.gains(state["u"])
            loss, grad = self.step_value_and_grad(state["u"], s)
            grad_norm = float(jnp.sqrt(sum(jnp.sum(x**2) for x in
                                           jax.tree_util.tree_leaves(grad))))
            row = {"step": s, **gain_columns(g), "loss": float(loss),
                   "grad_norm": grad_norm, "bound": self.bound(g), "val_loss": None}
            finite = bool(np.isfinite(float(loss)) and np.isfinite(grad_norm))
            # gains at which a training scenario diverged are not validated (they must not
            # become the best, which a diverged step returns to)
            if finite and (s % o.val_every == 0 or s == o.steps - 1):
                val = self.set_cost(g, VALIDATION_SEED_OFFSET, self.validation_batches)
                row["val_loss"] = val
                if state["best_val"] is None or val < state["best_val"]:
                    state["best_val"], state["best_u"], state["since_best"] = val, state["u"], 0
                else:
                    state["since_best"] += 1
                    state["stopped_early"] = state["since_best"] >= o.patience
            if finite:
                # optax's bias correction mixes a Python float and an int32 count, which
                # strict dtype promotion (e.g. under the test suite) rejects
                with jax.numpy_dtype_promotion("standard"):
                    updates, state["opt_state"] = self.optimizer.update(
                        grad, state["opt_state"], state["u"])
                scale = state["step_scale"]     # Adam's step is linear in its learning rate
                state["u"] = optax.apply_updates(state["u"], jax.tree_util.tree_map(
                    lambda x: x * scale, updates))
            else:
                # A training scenario diverged at these gains (without a torque limit, gains
                # that grow step by step reach the fixed grid's stability edge; measured on
                # the no-limit task at step 10). Skipping the step would leave the iterate
                # there for good: go back to the best validated gains, with half the step.
                state["u"], state["step_scale"] = state["best_u"], state["step_scale"] / 2
            state["history"].append(row)
            state["elapsed"].append(before + time.perf_counter() - t0)
            state["step"] = s + 1
            if log:
                log(row, state)
            if checkpoint is not None:
                self.save(state, checkpoint)
        return state
