"""The tuner's cost floor (tuning/floor.py): its integral against closed forms and quadrature,
and the physics it rests on: the simulated arm never accelerates faster than the bound, and no
gains reach a cost below the floor."""
import jax
import numpy as np
import pytest
from scipy.integrate import quad

from ftsmc_jax.builders import build_setup
from ftsmc_jax.config import resolve_config
from ftsmc_jax.rollout import make_simulator
from ftsmc_jax.scenarios import ScenarioDistribution
from ftsmc_tuning.floor import cost_floor, pointwise_floor, scenario_bounds
from ftsmc_tuning.objective import scenario_batch

T_FINAL = 0.05


def test_pointwise_floor_of_a_double_integrator():
    A = 120.0
    t = np.linspace(0.0, 0.2, 40001)
    bound = np.full((t.size, 1, 2), A)
    # from rest: e = e0 - A t^2 / 2 until T = sqrt(2 |e0| / A), ISE = 8/15 e0^2 T
    e0 = np.array([[0.3, -0.05]])
    got = pointwise_floor(e0, np.zeros_like(e0), t, bound)
    np.testing.assert_allclose(got, 8 / 15 * e0**2 * np.sqrt(2 * np.abs(e0) / A), rtol=1e-3)
    # moving away from zero first: int max(0, |e0 + v t| - A t^2 / 2)^2 by quadrature
    e0, v = np.array([[0.2, -0.1]]), np.array([[3.0, 5.0]])
    got = pointwise_floor(e0, v, t, bound)
    for i in range(2):
        want = quad(lambda s: max(0.0, abs(e0[0, i] + v[0, i] * s) - A * s**2 / 2)**2,
                    0.0, 0.2, limit=200, epsabs=1e-14)[0]
        np.testing.assert_allclose(got[0, i], want, rtol=1e-3)


@pytest.fixture(scope="module")
def limited_runs():
    cfg = resolve_config(overrides=[f"simulation.t_final={T_FINAL}", "simulation.save_every=5e-5",
                                    "controller.torque_limit=50.0"])
    setup = build_setup(cfg)
    dist = ScenarioDistribution(e0=0.3, de0=0.3, plant_error=(0.2, 0.2), t_final=T_FINAL)
    scenarios = scenario_batch(dist, setup.system, 0, 0, 4)
    sim = jax.jit(jax.vmap(make_simulator(setup.grid, setup.metric_config, save=True),
                           in_axes=(None, 0)))
    g = setup.system.gains
    runs = {name: sim(setup.system.with_gains(gains), scenarios) for name, gains in (
        ("paper", g), ("half", g.replace(k1=g.k1 / 2, k2=g.k2 / 2, k3=g.k3 / 2)),
        ("aggressive", g.replace(k2=g.k2 * 16, k3=g.k3 * 16)))}
    return setup, scenarios, runs


def test_simulated_error_acceleration_stays_within_the_bound(limited_runs):
    setup, scenarios, runs = limited_runs
    _, _, t_bound, A = scenario_bounds(setup.system, scenarios, T_FINAL)
    for name, run in runs.items():
        t = np.asarray(run.trajectory.t)[0]                       # same grid for all
        de = np.asarray(run.trajectory.outputs.de)               # (B, samples, 2)
        mean_dde = np.abs(np.diff(de, axis=1)) / np.diff(t)[None, :, None]
        # the bound grows with t: its value at each interval's end bounds the interval
        at_end = A[np.minimum(np.searchsorted(t_bound, t[1:]), len(t_bound) - 1)]
        assert np.all(mean_dde <= np.moveaxis(at_end, 0, 1)), name
        assert np.max(mean_dde / np.moveaxis(at_end, 0, 1)) > 0.3, name   # not vacuous (0.9 seen)


def test_no_gains_beat_the_floor(limited_runs):
    setup, scenarios, runs = limited_runs
    floor = cost_floor(setup.system, scenarios, T_FINAL)
    for name, run in runs.items():
        cost = np.asarray(run.metrics.ise).sum(axis=-1)
        assert np.all(floor <= cost), name
    # and the floor is not trivially small: within 10x of the best cost here
    best = min(np.asarray(r.metrics.ise).sum() for r in runs.values())
    assert floor.sum() > 0.1 * best
