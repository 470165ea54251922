"""The paper's default 40 s run: the reference steady-state errors of docs/model.md §6, and
float32."""
import jax
import numpy as np
import pytest

from ftsmc_jax import build_setup, make_simulator, resolve_config

SAVE = ["simulation.save_every=0.01"]


def run(overrides, save):
    setup = build_setup(resolve_config(overrides=SAVE + overrides))
    sim = jax.jit(make_simulator(setup.grid, setup.metric_config, save=save))
    return sim(setup.system, setup.scenario)


@pytest.fixture(scope="module")
def with_network():
    return run([], save=True)


@pytest.mark.slow
def test_steady_state_error_with_network(with_network):
    ss = np.asarray(with_network.metrics.steady_state_error)
    print(f"\nftsmc-rbf e_ss = {ss}")
    np.testing.assert_allclose(ss, [3.3e-5, 4.2e-6], rtol=0.2)


@pytest.mark.slow
def test_steady_state_error_without_network():
    ss = np.asarray(run(["controller.kind=ftsmc"], save=False).metrics.steady_state_error)
    print(f"\nftsmc e_ss = {ss}")
    np.testing.assert_allclose(ss, [1.55e-3, 8.6e-5], rtol=0.2)


@pytest.mark.slow
def test_float32_runs_the_paper_default(with_network):
    r32 = run(["simulation.precision=float32"], save=True)
    q32 = np.asarray(r32.trajectory.outputs.q)
    assert q32.dtype == np.float32
    assert np.all(np.isfinite(q32)) and not bool(r32.metrics.diverged)
    for name in ("q", "tau", "disturbance_estimate"):
        assert np.all(np.isfinite(np.asarray(getattr(r32.trajectory.outputs, name))))
    diff = np.abs(q32 - np.asarray(with_network.trajectory.outputs.q)).max()
    print(f"\nmax |q_float32 - q_float64| over 40 s = {diff:.2e} rad")
    assert diff <= 1e-3
