"""Ideal plant (no model error, no force), FTSMC without the network: the reaching law holds
exactly, so each joint's measured reaching time must equal the exact integral
int_0^|S_i(0)| dS / (k4 S^a2 + k5 S^b2) — here computed by scipy, independently of
ftsmc_jax.bounds — from starts as far as |e0| = 3 rad."""
import jax
import numpy as np
import pytest
from scipy.integrate import quad

from conftest import SEED
from ftsmc_jax import build_setup, make_simulator, resolve_config, stack_scenarios
from ftsmc_jax.builders import build_scenario

K = dict(k1=(50.0, 20.0), k2=(10.0, 20.0), k3=(10.0, 20.0), k4=(15.0, 50.0), k5=(15.0, 50.0))
A1, B1, A2, B2 = 0.8, 1.2, 0.5, 5.0
IDEAL = ["plant.mass_error=0", "plant.coriolis_error=0", "plant.gravity_error=0",
         "disturbance.kind=none", "controller.kind=ftsmc", "simulation.t_final=0.3"]


def sig(x, a):
    return np.sign(x) * np.abs(x) ** a


def exact_reaching(s0, k4, k5):
    return quad(lambda s: 1.0 / (k4 * s**A2 + k5 * s**B2), 0.0, abs(s0), epsabs=0,
                epsrel=1e-12, limit=200)[0]


@pytest.fixture(scope="module")
def ideal_runs():
    rng = np.random.default_rng(SEED)
    count = 100
    radius = 3.0 * np.sqrt(rng.uniform(0, 1, count))          # |e0| up to 3 rad
    angle = rng.uniform(0, 2 * np.pi, count)
    e0 = radius[:, None] * np.stack([np.cos(angle), np.sin(angle)], axis=1)
    de0 = rng.uniform(-1.0, 1.0, (count, 2))
    qd0, dqd0 = np.array([0.0, 0.14]), np.array([0.07, 0.0])   # the paper's reference at 0
    cfg = resolve_config(overrides=IDEAL)
    setup = build_setup(cfg)
    scenarios = [build_scenario(resolve_config(
        overrides=IDEAL, base={"initial": {"q": (qd0 + e).tolist(), "dq": (dqd0 + d).tolist()}}))
        for e, d in zip(e0, de0)]
    run = jax.jit(jax.vmap(make_simulator(setup.grid, setup.metric_config), in_axes=(None, 0)))
    metrics = run(setup.system, stack_scenarios(scenarios)).metrics
    k1, k2, k3 = (np.array(K[k]) for k in ("k1", "k2", "k3"))
    s0 = de0 + k1 * e0 + k2 * sig(e0, A1) + k3 * sig(e0, B1)
    return s0, metrics


def test_every_run_finite(ideal_runs):
    _, metrics = ideal_runs
    assert not np.any(np.asarray(metrics.diverged))


def test_reaching_time_equals_exact_integral(ideal_runs):
    s0, metrics = ideal_runs
    measured = np.asarray(metrics.reaching_time)
    exact = np.array([[exact_reaching(s, K["k4"][j], K["k5"][j]) for j, s in enumerate(row)]
                      for row in s0])
    tolerance = np.maximum(0.01 * exact, 1e-3)
    worst = np.abs(measured - exact) / tolerance
    print(f"\nreaching time: max |measured - exact| = {np.abs(measured - exact).max():.2e} s; "
          f"largest |S(0)| = {np.abs(s0).max():.1f}")
    assert np.all(worst <= 1.0), (measured[worst > 1], exact[worst > 1])
    # the starts really span the range: some are far out where k5 S^5 dominates
    assert np.abs(s0).max() > 100
