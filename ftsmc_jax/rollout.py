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
import numpy as np

from ._fusion import materialize, shared_values_stored
from ._pytree import pytree_dataclass, tree_stack
from .closed_loop import LoopState, Outputs, Scenario, System, closed_loop_rhs, initial_state
from .grid import TimeGrid
from .metrics import MetricConfig, Metrics, metrics_finalize, metrics_init, metrics_update
from .steppers import DEFAULT_STEPPER
from .surface_chart import chart_step
from .xla_options import jit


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
    instead of every RK4 stage) and stores each stage's state once
    (:func:`_stage_inputs_stored`). ``progress``: optional host callable ``progress(cell)``
    called about ``progress_updates`` times with the grid cell reached (for long runs).
    """
    steady_start = metric_config.steady_start(grid.t_final)
    n_graded = len(grid.graded_h)
    n_uniform = grid.n_cells - grid.graded_cells
    n_steps = n_graded + n_uniform
    n_samples = _samples_before_the_end(grid)
    every = max(1, n_uniform // max(1, progress_updates))
    schedule = _step_schedule(grid)

    def run(system: System, scenario: Scenario) -> Rollout:
        # a batch on one grid: values shared across kernels are stored once (``_fusion``)
        with shared_values_stored():
            return _run(system, scenario)

    stage = _stage_inputs_stored(stepper) if checkpoint else stepper

    def _run(system: System, scenario: Scenario) -> Rollout:
        dtype = scenario.q0.dtype

        def fun(t, x):
            return closed_loop_rhs(system, scenario, t, x)

        def step(x, acc, t, h):
            if system.controller.uses_surface_chart:
                x1, out = chart_step(stage, system, scenario, t, x, h)
            else:
                x1, out = stage(fun, t, x, h)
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

        # One scan over every step, the graded phase's and the uniform phase's: the step is
        # traced and compiled once (twice as a forward and a backward loop under reverse mode)
        # rather than once per phase (its gradient compiles in half the time, BENCHMARKS.md).
        # With ``save``, every step writes its signals into one row of a buffer in the carry:
        # a sample's own row, or a spare last row that is dropped (a write that is never a
        # branch keeps the buffer in place).
        samples = None
        if save:
            samples = jax.tree_util.tree_map(
                lambda a: jnp.zeros((n_samples + 1,) + a.shape, a.dtype), out0)

        def body(carry, _):
            x, acc, samples, i = carry
            t, h, k, row = schedule(i, dtype)
            x, acc, out = step(x, acc, t, h)
            if save:
                samples = jax.tree_util.tree_map(
                    lambda b, o: jax.lax.dynamic_update_index_in_dim(b, o, row, 0), samples, out)
            if progress is not None:
                jax.lax.cond((i >= n_graded) & (k % every == 0),
                             lambda c: jax.debug.callback(progress, c), lambda c: None, k)
            return (x, acc, samples, i + 1), None

        if n_steps:
            (x, acc, samples, _), _ = jax.lax.scan(
                body, (x, acc, samples, jnp.zeros((), jnp.int32)), None, length=n_steps,
                unroll=unroll)

        _, out_final = fun(jnp.asarray(grid.t_final, dtype), x)
        acc = acc.replace(finite=acc.finite & jnp.all(jnp.isfinite(out_final.q))
                          & jnp.all(jnp.isfinite(out_final.tau)))
        metrics = metrics_finalize(acc, steady_start, grid.t_final)

        trajectory = None
        if save:
            outputs = jax.tree_util.tree_map(
                lambda b, o: jnp.concatenate([b[:n_samples], o[None]], axis=0),
                samples, out_final)
            trajectory = Trajectory(t=jnp.asarray(grid.sample_times, dtype), outputs=outputs)
        return Rollout(metrics=metrics, final_state=x, trajectory=trajectory)

    return run


def _stage_inputs_stored(stepper):
    """``stepper`` with the state of each of its stages stored once (``_fusion.materialize``)
    before the right-hand side reads it; the values are the same.

    Why, in reverse mode only: the backward loop recomputes the step and then runs its
    cotangents back through the stages, and XLA's fusion copies each stage's state (the
    previous stage's sums) into the many kernels that read it, so the chains of all earlier
    stages are recomputed inside the later ones. Stored, the value and gradient take 0.68x
    the time (BENCHMARKS.md, optimisation log 37); the forward pass is 1.14x slower with it,
    so the forward programs do not use it."""
    def stepped(rhs, t, y, h):
        return stepper(lambda s, v: rhs(s, jax.tree_util.tree_map(materialize, v)), t, y, h)
    return stepped


def _samples_before_the_end(grid: TimeGrid) -> int:
    """Samples taken at the start of a step: the graded phase's, then every ``save_stride``-th
    uniform step's (the last sample, at ``t_final``, is taken after the loop)."""
    return (len(grid.graded_sample_index)
            + (grid.n_cells - grid.graded_cells) // grid.save_stride)


def _step_schedule(grid: TimeGrid):
    """``schedule(i, dtype) -> (t, h, k, row)`` of step ``i`` of ``grid``: its start time and
    length, its uniform cell ``k`` (the progress counter), and the row of the trajectory
    buffer it writes (its sample's, or ``n_samples``, the spare row).

    Graded steps take their (t, h) from the precomputed arrays. Uniform steps take
    ``t = k dt`` from the integer counter, so long runs accumulate no round-off in t, and
    ``h = dt``; on a grid without a graded phase, h is a constant of the program."""
    n_graded, stride = len(grid.graded_h), grid.save_stride
    n_graded_samples = len(grid.graded_sample_index)
    spare = _samples_before_the_end(grid)
    graded_rows = np.full(max(n_graded, 1), spare, np.int32)
    graded_rows[grid.graded_sample_index] = np.arange(n_graded_samples, dtype=np.int32)

    def schedule(i, dtype):
        dt = jnp.asarray(grid.dt, dtype)
        u = i - n_graded                        # the uniform step's number (< 0: graded)
        k = u + grid.graded_cells
        t, h = k.astype(dtype) * dt, dt
        row = jnp.where(u % stride == 0, n_graded_samples + u // stride, spare)
        if n_graded:
            j = jnp.minimum(i, n_graded - 1)
            graded = u < 0
            # stored once (``_fusion``): fusion would otherwise copy the select and the
            # table lookup into every kernel that reads t or h, for every lane (7 % slower)
            t = materialize(jnp.where(graded, jnp.asarray(grid.graded_t, dtype)[j], t))
            h = materialize(jnp.where(graded, jnp.asarray(grid.graded_h, dtype)[j], h))
            row = jnp.where(graded, jnp.asarray(graded_rows)[j], row)
        return t, h, k, row

    return schedule


def batch_simulator(grid: TimeGrid, metric_config: MetricConfig = MetricConfig(), **kw):
    """``jit(vmap(run))`` over a batch of scenarios (leading axis), one shared system."""
    return jit(jax.vmap(make_simulator(grid, metric_config, **kw), in_axes=(None, 0)))


def stack_scenarios(scenarios) -> Scenario:
    """Stack a list of scenarios into one batched scenario (leading axis)."""
    return tree_stack(scenarios)


def tracking_cost(run, system: System, scenario: Scenario):
    """Integrated squared tracking error summed over joints: the default tuning objective."""
    return jnp.sum(run(system, scenario).metrics.ise)
