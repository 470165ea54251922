"""Rollouts: the closed loop integrated over a :class:`~ftsmc_jax.grid.TimeGrid`.

``make_simulator`` returns a pure function ``run(system, scenario)`` for one trajectory; wrap it
in ``jax.vmap`` over scenarios (and ``jax.jit``) for batches — :func:`batch_simulator` does both.
Two modes:

* metrics only (``save=False``): the scan carries the state and a metric accumulator and
  stores nothing per step, so memory does not grow with the horizon;
* trajectories (``save=True``): the signals are also sampled every ``save_stride`` cells.
"""
from __future__ import annotations


import jax
import jax.numpy as jnp

from ._fusion import shared_values_stored
from ._pytree import pytree_dataclass, tree_select, tree_stack
from .closed_loop import LoopState, Outputs, Scenario, System, closed_loop_rhs, initial_state
from .grid import TimeGrid
from .metrics import MetricConfig, Metrics, metrics_finalize, metrics_init, metrics_update
from .steppers import DEFAULT_STEPPER
from .surface_chart import chart_step


@pytree_dataclass
class Trajectory:
    """t: (N,) sample times; outputs: :class:`Outputs` with (N, n) fields."""

    t: jax.Array
    outputs: Outputs


@pytree_dataclass
class Rollout:
    """metrics: per-joint :class:`Metrics`; final_state: the loop state at ``t_final``;
    trajectory: sampled signals, or None in metrics-only mode; steps: the step statistics of
    an error-controlled run (``adaptive.StepStatistics``), None on a fixed grid."""

    metrics: Metrics
    final_state: LoopState
    trajectory: Trajectory | None
    steps: object = None


def make_simulator(grid: TimeGrid, metric_config: MetricConfig = MetricConfig(), *,
                   save: bool = False, unroll: int = 1, checkpoint: bool = False,
                   progress=None, progress_updates: int = 50, stepper=DEFAULT_STEPPER):
    """A pure ``run(system, scenario) -> Rollout`` for one trajectory on ``grid``.

    ``stepper`` integrates each step (the contract is in ``ftsmc_jax.steppers``; RK4 by
    default). Controllers that ``use_surface_chart`` are stepped in the chart.

    ``checkpoint=True`` rematerialises each step in reverse mode (memory ~ state per step
    instead of every RK4 stage). ``progress``: optional host callable ``progress(cell)``
    called about ``progress_updates`` times with the grid cell reached (for long runs).
    """
    steady_start = metric_config.steady_start(grid.t_final)
    n_uniform = grid.n_cells - grid.graded_cells
    stride = grid.save_stride

    def run(system: System, scenario: Scenario) -> Rollout:
        # a batch on one grid: values shared across kernels are stored once (``_fusion``)
        with shared_values_stored():
            return _run(system, scenario)

    def _run(system: System, scenario: Scenario) -> Rollout:
        dtype = scenario.q0.dtype

        def fun(t, x):
            return closed_loop_rhs(system, scenario, t, x)

        def step(x, acc, t, h):
            if system.controller.uses_surface_chart:
                x1, out = chart_step(stepper, system, scenario, t, x, h)
            else:
                x1, out = stepper(fun, t, x, h)
            # out is the signals at (t, x): the metrics' left-point rule over [t, t + h]
            return x1, metrics_update(metric_config, steady_start, acc, t, h, out, x), out

        if checkpoint:
            # Every call of ``step`` is inside a scan, where the remat needs no barrier
            # against common-subexpression elimination (the docstring of jax.checkpoint);
            # without the barriers the backward loop runs 1.17x faster (BENCHMARKS.md)
            step = jax.checkpoint(step, prevent_cse=False)

        x = initial_state(system, scenario)
        _, out0 = fun(jnp.zeros((), dtype), x)
        acc = metrics_init(out0)

        # Graded phase: a scan over the precomputed steps.
        graded_out = None
        if len(grid.graded_h):
            def graded_body(carry, th):
                x, acc, out = step(*carry, th[0], th[1])
                return (x, acc), (out if save else None)

            times = (jnp.asarray(grid.graded_t, dtype), jnp.asarray(grid.graded_h, dtype))
            (x, acc), graded_out = jax.lax.scan(graded_body, (x, acc), times)

        # Uniform phase: t = k dt from an integer counter, so long runs accumulate no
        # round-off in t and carry no per-step input arrays.
        dt = jnp.asarray(grid.dt, dtype)

        every = max(1, n_uniform // max(1, progress_updates))

        def uniform_body(carry, _):
            x, acc, k = carry
            x, acc, out = step(x, acc, k.astype(dtype) * dt, dt)
            if progress is not None:
                jax.lax.cond(k % every == 0, lambda c: jax.debug.callback(progress, c),
                             lambda c: None, k)
            return (x, acc, k + 1), out

        carry = (x, acc, jnp.asarray(grid.graded_cells, jnp.int32))
        block_out = None
        if n_uniform and save:
            def block(carry, _):
                def inner(c, j):
                    loop, sample = c
                    loop, out = uniform_body(loop, None)
                    return (loop, tree_select(j == 0, out, sample)), None

                (carry, sample), _ = jax.lax.scan(inner, (carry, out0),
                                                  jnp.arange(stride), unroll=unroll)
                return carry, sample

            carry, block_out = jax.lax.scan(block, carry, None, length=n_uniform // stride)
        elif n_uniform:
            carry, _ = jax.lax.scan(lambda c, _: (uniform_body(c, None)[0], None), carry,
                                    None, length=n_uniform, unroll=unroll)
        x, acc, _ = carry

        _, out_final = fun(jnp.asarray(grid.t_final, dtype), x)
        acc = acc.replace(finite=acc.finite & jnp.all(jnp.isfinite(out_final.q))
                          & jnp.all(jnp.isfinite(out_final.tau)))
        metrics = metrics_finalize(acc, steady_start, grid.t_final)

        trajectory = None
        if save:
            parts = []
            if graded_out is not None:
                idx = jnp.asarray(grid.graded_sample_index)
                parts.append(jax.tree_util.tree_map(lambda a: a[idx], graded_out))
            if block_out is not None:
                parts.append(block_out)
            parts.append(jax.tree_util.tree_map(lambda a: a[None], out_final))
            outputs = jax.tree_util.tree_map(lambda *a: jnp.concatenate(a, axis=0), *parts)
            trajectory = Trajectory(t=jnp.asarray(grid.sample_times, dtype), outputs=outputs)
        return Rollout(metrics=metrics, final_state=x, trajectory=trajectory)

    return run


def batch_simulator(grid: TimeGrid, metric_config: MetricConfig = MetricConfig(), **kw):
    """``jit(vmap(run))`` over a batch of scenarios (leading axis), one shared system."""
    return jax.jit(jax.vmap(make_simulator(grid, metric_config, **kw), in_axes=(None, 0)))


def stack_scenarios(scenarios) -> Scenario:
    """Stack a list of scenarios into one batched scenario (leading axis)."""
    return tree_stack(scenarios)


def tracking_cost(run, system: System, scenario: Scenario):
    """Integrated squared tracking error summed over joints: the default tuning objective."""
    return jnp.sum(run(system, scenario).metrics.ise)
