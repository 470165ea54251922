"""The benchmark's baselines compute the same trajectories as the simulator, ``ftsmc bench
--json`` prints the figures its contract names, and the compiled loop computes its sines
once (counted in XLA's optimised program, ``experiments/loop_hlo.py``)."""
import json
import subprocess
import sys

import numpy as np
import pytest

from ftsmc_experiments.bench import _setup
from ftsmc_experiments.numpy_loop import NumpyLoop
from ftsmc_jax import make_simulator

import jax
import jax.numpy as jnp


def test_numpy_baseline_matches_the_simulator():
    cfg, setup, scenarios, q0, dq0 = _setup("float64", 20, 4)
    ours = jax.jit(jax.vmap(make_simulator(setup.grid, setup.metric_config), in_axes=(None, 0)))
    final = ours(setup.system, scenarios).final_state
    q_np, dq_np = NumpyLoop(cfg).run(setup.grid, q0, dq0)
    assert np.abs(q_np - np.asarray(final.q)).max() <= 1e-9
    assert np.abs(dq_np - np.asarray(final.dq)).max() <= 1e-7
    # and the trajectories moved: the comparison is not between two initial states
    assert np.abs(q_np - q0).max() > 1e-3


@pytest.mark.slow
def test_bench_json_contract():
    proc = subprocess.run([sys.executable, "-m", "ftsmc_experiments", "bench", "--json",
                           "--batch", "2", "--steps", "5", "--repeats", "1", "--precision",
                           "float64"], capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-2000:]
    report = json.loads(proc.stdout)
    assert {"device", "jax_version", "results", "ratios"} <= set(report)
    names = {r["name"] for r in report["results"]}
    assert {"forward", "value_and_grad", "numpy_vectorised", "python_one_at_a_time",
            "numpy_vectorised_no_chart", "transcendental_ceiling",
            "vectorised_transcendental_ceiling"} <= names
    for ratio in ("forward_vs_transcendental_ceiling", "forward_vs_vectorised_ceiling",
                  "forward_vs_numpy_no_chart"):
        assert report["ratios"][ratio] > 0
    forward = next(r for r in report["results"] if r["name"] == "forward")
    assert {"fusions", "dots", "lane_trig", "sincos_passes"} <= set(forward["per_step"])
    reverse = next(r for r in report["results"] if r.get("strategy") == "reverse")
    assert len(reverse["per_step_of_loops"]) >= 2     # the forward loop and the backward one
    for r in report["results"]:
        assert {"name", "batch", "steps", "precision", "traj_steps_per_s", "compile_s"} <= set(r)
        assert r["traj_steps_per_s"] > 0
    assert report["ratios"]["default_gradient"] in ("reverse", "forward")
    for r in report["results"]:
        if "max_abs_diff_rad" in r:
            assert r["max_abs_diff_rad"] <= 1e-9


def test_ceiling_kernel_does_the_counted_work_in_one_pass():
    # The ceiling is only a ceiling if XLA neither drops nor merges any of the counted
    # functions: count them in the optimised program of one step.
    import jax
    import jax.numpy as jnp

    from ftsmc_experiments.ceiling import MINIMAL_WORK, transcendental_step

    hlo = jax.jit(transcendental_step).lower(jnp.linspace(0.1, 1.0, 8)).compile().as_text()

    def count(op):
        return hlo.count(f" {op}(")

    assert count("sine") + count("cosine") == MINIMAL_WORK["trig"]
    assert count("log") == MINIMAL_WORK["log"]
    assert count("exponential") == MINIMAL_WORK["exp"]
    assert hlo.count("fusion(") <= 2   # one elementwise pass (the call and its definition)
    # with the project's own functions: no libm call, one polynomial pass per sincos
    fast = jax.jit(lambda x: transcendental_step(x, "vectorised")).lower(
        jnp.linspace(0.1, 1.0, 8)).compile().as_text()
    assert sum(fast.count(f" {op}(") for op in ("sine", "cosine", "log", "exponential")) == 0
    # each sincos and each exp rounds its argument's reduction once
    assert fast.count(" round-nearest-even(") == MINIMAL_WORK["trig"] // 2 + MINIMAL_WORK["exp"]
    assert fast.count("fusion(") <= 2


def test_no_chart_numpy_loop_integrates_the_same_equations():
    # In plain coordinates RK4 samples the |e|^(a1-1) term the chart removes, so the two
    # differ; over a short smooth stretch (no error crossing) they agree to RK4's accuracy.
    cfg, setup, scenarios, q0, dq0 = _setup("float64", 20, 4)
    chart, _ = NumpyLoop(cfg).run(setup.grid, q0, dq0)
    plain, _ = NumpyLoop(cfg, chart=False).run(setup.grid, q0, dq0)
    assert 0 < np.abs(plain - chart).max() <= 1e-6


def test_bench_rejects_bad_options():
    proc = subprocess.run([sys.executable, "-m", "ftsmc_experiments", "bench", "--steps",
                           "0"], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2 and "--steps" in proc.stderr
    assert proc.stderr.strip().count("\n") == 0


def test_the_loop_computes_each_sine_once_per_stage_and_none_per_lane_in_libm():
    # Counted in the optimised program of the default loop (5 lanes: no other axis of the
    # loop has that size). The arm's sin/cos come from the vectorised polynomial, one pass
    # per RK4 stage for both angles; the paper force's sine one pass per distinct stage time
    # (t, t + h/2, t + h); XLA's scalar libm sine/cosine appear only in fusions without the
    # batch axis (the reference at the shared time, once per step for the whole batch).
    # Before the arm used the polynomial and the reference was materialized, the same count
    # was 109 libm calls per lane and step.
    from ftsmc_experiments.loop_hlo import step_counts

    _, setup, scenarios, _, _ = _setup("float64", 5, 5)
    run = jax.jit(jax.vmap(make_simulator(setup.grid, setup.metric_config), in_axes=(None, 0)))
    counts = step_counts(run.lower(setup.system, scenarios).compile().as_text(), 5)
    assert counts["lane_trig"] == 0
    assert counts["sincos_passes"] == 4 + 3
    assert 0 < counts["shared_trig"]
    # Kernels per step: 166 fusions and 19 batched 2 x 2 dots when this was written; a
    # change that splits the step into many more kernels (each one a pass over the batch)
    # fails here and is measured before it lands.
    assert counts["fusions"] <= 200 and counts["dots"] <= 24


def test_the_gradient_stores_its_sines_too():
    # Reverse mode through the checkpointed step: the backward loop recomputes the step and
    # needs sin and cos for the tangents. Stored once per stage it runs 11 polynomial passes
    # per step (the 8 of the recomputed forward and the tangents); not stored, 31.
    from jax.flatten_util import ravel_pytree

    from ftsmc_experiments.loop_hlo import loops, step_counts
    from ftsmc_jax import tracking_cost

    _, setup, scenarios, _, _ = _setup("float64", 5, 5)
    run = make_simulator(setup.grid, setup.metric_config, checkpoint=True)
    theta0, unravel = ravel_pytree(setup.system.gains)

    def cost(theta):
        system = setup.system.with_gains(unravel(theta))
        return jnp.mean(jax.vmap(lambda s: tracking_cost(run, system, s))(scenarios))

    hlo = jax.jit(jax.value_and_grad(cost)).lower(theta0).compile().as_text()
    counts = [step_counts(hlo, 5, body) for body, _ in loops(hlo)]
    assert all(c["lane_trig"] == 0 for c in counts)
    assert max(c["sincos_passes"] for c in counts) <= 12
