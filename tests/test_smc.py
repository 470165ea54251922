"""The conventional boundary-layer SMC, added through the controller seam alone: on the
nominal plant its surface obeys ``s' = -K sat(s/phi)`` exactly, which has a closed form."""
import jax
import numpy as np
import pytest

from ftsmc_jax import build_setup, make_simulator, resolve_config

NOMINAL = ["controller.kind=smc", "plant.mass_error=0.0", "plant.coriolis_error=0.0",
           "plant.gravity_error=0.0", "disturbance.kind=none", "simulation.t_final=0.2",
           "simulation.save_every=0.001"]


def surface_closed_form(s0, K, phi, t):
    """``s' = -K sat(s/phi)`` from ``s0``: a ramp at rate K down to the layer, then
    ``phi exp(-(K/phi)(t - t1))`` (sign of s0)."""
    sign, a = np.sign(s0), abs(s0)
    t1 = max(0.0, (a - phi) / K)
    inside = phi * np.exp(-(K / phi) * (t - t1)) if a > phi else a * np.exp(-(K / phi) * t)
    return sign * np.where(t < t1, a - K * t, inside)


@pytest.mark.parametrize("extra", [[], ["smc.K=[20.0, 80.0]", "smc.c=[4.0, 12.0]", "smc.boundary_layer=0.05"]])
def test_the_surface_follows_the_closed_form_on_the_nominal_plant(extra):
    setup = build_setup(resolve_config(overrides=NOMINAL + extra))
    traj = jax.jit(make_simulator(setup.grid, setup.metric_config, save=True))(
        setup.system, setup.scenario).trajectory
    t, S, e = np.asarray(traj.t), np.asarray(traj.outputs.S), np.asarray(traj.outputs.e)
    de = np.asarray(traj.outputs.de)
    c = np.asarray(setup.config["smc"]["c"])
    np.testing.assert_allclose(S, de + c * e, atol=1e-12)          # s = e' + c e
    K, phi = np.asarray(setup.config["smc"]["K"]), setup.config["smc"]["boundary_layer"]
    for j in range(2):
        expected = surface_closed_form(S[0, j], K[j], phi, t)
        # a fixed step loses accuracy where sat() switches inside it: 1e-3 relative there
        np.testing.assert_allclose(S[:, j], expected, rtol=1e-3, atol=1e-6)
    # the textbook law has no fixed-time gains and no singular term
    assert not setup.system.controller.has_fixed_time_gains
    assert not setup.system.controller.uses_surface_chart


@pytest.mark.slow
def test_it_joins_simulate_montecarlo_and_fixed_time(tmp_path):
    """Registered, the law runs through every command that takes a controller."""
    import json

    from ftsmc_experiments.cli import main
    from ftsmc_experiments.fixed_time import FixedTimeSpec, run_fixed_time
    from ftsmc_jax.montecarlo import MonteCarloSpec, run_montecarlo

    assert main(["simulate", "--set", "controller.kind=smc", "--set", "simulation.t_final=0.05",
                 "--set", "simulation.save_every=0.005", "--no-plots",
                 "--out", str(tmp_path / "sim")]) == 0
    metrics = json.loads((tmp_path / "sim" / "metrics.json").read_text())
    assert metrics["controller"] == "smc" and not metrics["diverged"]
    mc = run_montecarlo(MonteCarloSpec(n=8, t_final=0.05, keep=0,
                                       overrides=("controller.kind=smc",)), tmp_path / "mc")
    assert mc.summary["controller"] == "smc" and mc.summary["diverged"]["count"] == 0
    ft = run_fixed_time(FixedTimeSpec(n=3, t_final=0.05, controllers=("smc",)), tmp_path / "ft")
    assert set(ft.data["runs"]) == {"smc/uncertain", "smc/ideal"}
    assert (tmp_path / "ft" / "fixed_time.png").exists()
