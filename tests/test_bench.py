"""The benchmark's baselines compute the same trajectories as the simulator, ``ftsmc bench
--json`` prints the figures its contract names, and the compiled loop computes its sines
once (counted in XLA's optimised program, ``experiments/loop_hlo.py``)."""
import json
import subprocess
import sys

import numpy as np
import pytest

from ftsmc_experiments.bench import _setup
from ftsmc_experiments.loop_hlo import loops
from ftsmc_experiments.numpy_loop import NumpyLoop
from ftsmc_jax import (RBFNetwork, build_setup, compiler_options, make_simulator,
                       resolve_config)
from ftsmc_jax import jit as project_jit
from ftsmc_jax.network import rbf_basis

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


def test_the_fixed_grid_steps_both_phases_in_one_loop_and_samples_each_in_its_row():
    """With trajectories saved over a grid with both phases (the graded start, 60 cells, then
    uniform steps): one loop over every step (the step compiled once), and the samples at a
    graded and at a uniform sample time are the states that runs ending there reach."""
    dt = resolve_config()["simulation"]["dt"]

    def setup_until(cells):
        return build_setup(resolve_config(values={"simulation.t_final": cells * dt,
                                                  "simulation.save_every": 4 * dt}))

    long = setup_until(80)
    run = jax.jit(make_simulator(long.grid, long.metric_config, save=True))
    hlo = run.lower(long.system, long.scenario).compile().as_text()
    assert [trips for _, trips in loops(hlo)] == [long.grid.n_steps]
    traj = run(long.system, long.scenario).trajectory
    assert len(traj.t) == 80 // 4 + 1
    for cells in (4, 64):           # a graded sample time, a uniform one
        short = setup_until(cells)
        end = jax.jit(make_simulator(short.grid, short.metric_config))(
            short.system, short.scenario).final_state
        row = cells // 4
        assert float(traj.t[row]) == cells * dt
        np.testing.assert_allclose(np.asarray(traj.outputs.q[row]), np.asarray(end.q),
                                   rtol=1e-15, atol=0)


#: the bench's batch in these tests: 5 lanes, a size no other axis of the loop has, so that
#: ``loop_hlo.step_counts`` can tell the per-lane work in the programs it compiled
LANES = 5
#: its horizon in steps of dt: past the graded start (60 cells), so that its grid has both
#: phases
STEPS = 64


@pytest.fixture(scope="module")
def bench_report():
    """``ftsmc bench --json`` on a small problem; its programs are the ones whose optimised
    HLO the counting tests below read (the counts are in the report)."""
    proc = subprocess.run([sys.executable, "-m", "ftsmc_experiments", "bench", "--json",
                           "--batch", str(LANES), "--steps", str(STEPS), "--repeats", "1",
                           "--precision", "float64"], capture_output=True, text=True,
                          timeout=900)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return json.loads(proc.stdout)


@pytest.mark.slow
def test_bench_json_contract(bench_report):
    report = bench_report
    assert {"device", "jax_version", "results", "ratios"} <= set(report)
    names = {r["name"] for r in report["results"]}
    assert {"forward", "value_and_grad", "numpy_vectorised", "python_one_at_a_time",
            "numpy_vectorised_no_chart", "transcendental_ceiling",
            "vectorised_transcendental_ceiling", "forward_on_cores"} <= names
    for ratio in ("forward_vs_transcendental_ceiling", "forward_vs_vectorised_ceiling",
                  "forward_vs_numpy_no_chart", "forward_on_cores_vs_forward",
                  "forward_on_cores_vs_numpy_no_chart"):
        assert report["ratios"][ratio] > 0
    forward = next(r for r in report["results"] if r["name"] == "forward")
    assert {"fusions", "dots", "lane_trig", "sincos_passes"} <= set(forward["per_step"])
    # one loop over all the steps, the graded start's and the uniform ones' (the step is
    # compiled once); reverse mode adds the backward loop
    assert forward["loop_iterations"] == [forward["steps"]]
    reverse = next(r for r in report["results"] if r.get("strategy") == "reverse")
    assert [c["iterations"] for c in reverse["per_step_of_loops"]] == [reverse["steps"]] * 2
    for r in report["results"]:
        assert {"name", "batch", "steps", "precision", "traj_steps_per_s", "compile_s"} <= set(r)
        assert r["traj_steps_per_s"] > 0
    assert report["ratios"]["default_gradient"] in ("reverse", "forward")
    # the gradient's cost is timed in turn with the forward pass: a median within its range,
    # and a reverse pass that costs more than the forward one it contains
    for r in report["results"]:
        if r["name"] == "value_and_grad":
            v = r["time_vs_forward"]
            assert v["low"] <= v["median"] <= v["high"] and v["rounds"] >= 3
    assert report["ratios"]["value_and_grad_time_per_step_vs_forward"] > 1
    low, high = report["ratios"]["value_and_grad_time_per_step_vs_forward_range"]
    assert low <= report["ratios"]["value_and_grad_time_per_step_vs_forward"] <= high
    for r in report["results"]:
        if "max_abs_diff_rad" in r:
            assert r["max_abs_diff_rad"] <= 1e-9


def test_ceiling_kernel_does_the_counted_work_in_one_pass():
    # The ceiling is only a ceiling if XLA neither drops nor merges any of the counted
    # functions: count them in the optimised program of one step.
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


@pytest.mark.slow
def test_the_loop_computes_each_sine_once_per_stage_and_none_per_lane_in_libm(bench_report):
    # Counted in the optimised program of the default loop (the bench's forward run over
    # LANES lanes). The arm's sin/cos come from the vectorised polynomial, one pass per RK4
    # stage for both angles; the paper force's sine one pass per distinct stage time
    # (t, t + h/2, t + h); XLA's scalar libm sine/cosine appear only in fusions without the
    # batch axis (the reference at the shared time, once per step for the whole batch).
    # Before the arm used the polynomial and the reference was materialized, the same count
    # was 109 libm calls per lane and step.
    forward = next(r for r in bench_report["results"] if r["name"] == "forward")
    assert forward["batch"] == LANES
    counts = forward["per_step"]
    assert counts["lane_trig"] == 0
    assert counts["sincos_passes"] == 4 + 3
    assert 0 < counts["shared_trig"]
    # Kernels per step: 166 fusions and 19 batched 2 x 2 dots when this was written; a
    # change that splits the step into many more kernels (each one a pass over the batch)
    # fails here and is measured before it lands.
    assert counts["fusions"] <= 200 and counts["dots"] <= 24


@pytest.mark.slow
def test_the_gradient_stores_its_sines_too(bench_report):
    # Reverse mode through the checkpointed step (the bench's value_and_grad over LANES
    # lanes): the backward loop recomputes the step and needs sin and cos for the tangents.
    # Stored once per stage it runs 11 polynomial passes per step (the 8 of the recomputed
    # forward and the tangents); not stored, 31.
    reverse = next(r for r in bench_report["results"] if r.get("strategy") == "reverse")
    assert reverse["batch"] == LANES
    counts = reverse["per_step_of_loops"]
    assert all(c["lane_trig"] == 0 for c in counts)
    assert max(c["sincos_passes"] for c in counts) <= 12


@pytest.mark.slow
def test_the_gradient_recomputes_no_stage_inside_the_next(bench_report):
    # The backward loop recomputes the step and runs the cotangents back through its four
    # stages. With each stage's state stored once (rollout._stage_inputs_stored) its kernels
    # compute 2.6x the operations of the forward program's step (9,030 against 3,450 when
    # this was written); without, XLA copied each stage's state, with the chains of the
    # stages before it, into the kernels that read it: 4.1x (14,134), and the value and
    # gradient took 1.5x the time.
    forward = next(r for r in bench_report["results"] if r["name"] == "forward")
    reverse = next(r for r in bench_report["results"] if r.get("strategy") == "reverse")
    _, backward = reverse["per_step_of_loops"]
    assert backward["fused_ops"] <= 3 * forward["per_step"]["fused_ops"]


def test_the_project_compiles_without_library_fusions():
    # XLA:CPU hands the activations' reduction and exponential to YNNPACK by default; the
    # project turns that off (ftsmc_jax.xla_options: its fusion ran the wide fixed grid 1.3x
    # slower). Plain jax.jit shows that this jaxlib makes such a fusion of the network's
    # activations over a batch, ftsmc_jax.jit that the project's option removes it.
    net = RBFNetwork(centers=jnp.linspace(-2.0, 2.0, 16), width=jnp.asarray(0.5),
                     gamma=jnp.asarray(1.0), sigma=jnp.asarray(0.0))
    activations = jax.vmap(rbf_basis, in_axes=(None, 0))
    args = (net, jnp.linspace(-1.0, 1.0, 4096 * 8).reshape(4096, 8))
    plain = jax.jit(activations).lower(*args).compile().as_text()
    if '"kind":"__ynn_fusion"' not in plain:
        pytest.skip("this jaxlib makes no YNNPACK fusion of the activations")
    assert compiler_options(), "the option is known to this jaxlib but not applied"
    ours = project_jit(activations).lower(*args).compile().as_text()
    assert '"kind":"__ynn_fusion"' not in ours
    # the same values but for the squared norm's summation order, whose rounding the
    # exponent (up to ~150 here) scales: 2.9e-14 relative when this was written
    np.testing.assert_allclose(project_jit(activations)(*args), jax.jit(activations)(*args),
                               rtol=1e-12)


def test_wide_vectors_are_asked_for_on_avx512_only_and_move_values_by_rounding():
    # ftsmc_jax.xla_options asks for 512-bit vectors where the CPU has AVX-512 (on an AMD
    # EPYC they ran the fixed grid 1.19x faster). They change the order of some sums: a
    # batch of Gaussian activations over 16 centres, summed by a product with ones (107 of
    # 512 values moved in their last bits on that machine), agrees with the program of XLA's
    # default width to rounding.
    from ftsmc_jax._machine import has_avx512

    options = compiler_options()
    assert ("xla_cpu_prefer_vector_width" in options) == has_avx512()
    centres = jnp.linspace(-1.5, 1.5, 16)

    def outputs(x):
        d2 = jnp.sum((x[:, None, :2] - centres[None, :, None]) ** 2, axis=-1)
        return jnp.exp(-d2 / 4.5) @ jnp.ones(16)

    x = jnp.asarray(np.random.default_rng(2).normal(size=(512, 16)))
    narrow = {k: v for k, v in options.items() if k != "xla_cpu_prefer_vector_width"}
    np.testing.assert_allclose(project_jit(outputs)(x),
                               jax.jit(outputs, compiler_options=narrow)(x), rtol=1e-14)


@pytest.mark.slow
def test_the_bench_programs_use_no_library_fusion(bench_report):
    assert bench_report["compiler_options"] == compiler_options()
    for r in bench_report["results"]:
        if r["name"] == "forward":
            assert r["per_step"]["library_fusions"] == 0


def test_bench_refuses_a_batch_that_cannot_fit_before_any_work():
    from ftsmc_experiments.bench import BenchSpec, run_bench
    from ftsmc_jax.config import ConfigError

    with pytest.raises(ConfigError, match="^--batch: 1,000,000,000,000 trajectories"):
        run_bench(BenchSpec(batch=(10**12,)), log=None)


def test_steps_asked_for_are_run_with_quick_too():
    """--quick's 100 steps are a default: --steps 300 with it ran 100 without a word."""
    from ftsmc_experiments.bench import BenchSpec

    assert BenchSpec().uniform_steps == 400 and BenchSpec(quick=True).uniform_steps == 100
    assert BenchSpec(quick=True, steps=300).uniform_steps == 300
    assert BenchSpec(quick=True).batches == (1, 64, 1024)
