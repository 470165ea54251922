"""The benchmark's baselines compute the same trajectories as the simulator, and
``ftsmc bench --json`` prints the figures its contract names."""
import json
import subprocess
import sys

import numpy as np
import pytest

from ftsmc_experiments.bench import _setup
from ftsmc_experiments.numpy_loop import NumpyLoop
from ftsmc_jax import make_simulator

import jax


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
            "transcendental_ceiling"} <= names
    assert report["ratios"]["forward_vs_transcendental_ceiling"] > 0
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


def test_bench_rejects_bad_options():
    proc = subprocess.run([sys.executable, "-m", "ftsmc_experiments", "bench", "--steps",
                           "0"], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2 and "--steps" in proc.stderr
    assert proc.stderr.strip().count("\n") == 0
