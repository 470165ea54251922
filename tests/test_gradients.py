"""Gradients of a tracking cost through the whole simulation, with respect to every gain and
exponent: finite (also from a start exactly on e = 0), equal to central finite differences,
and the same whether batching happens inside or outside ``grad``."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree

from ftsmc_jax import build_setup, make_simulator, resolve_config, stack_scenarios, tracking_cost
from ftsmc_jax.builders import build_scenario

HORIZON = 0.5


@pytest.fixture(scope="module")
def problem():
    setup = build_setup(resolve_config(overrides=[f"simulation.t_final={HORIZON}"]))
    run = make_simulator(setup.grid, setup.metric_config)
    theta0, unravel = ravel_pytree(setup.system.gains)

    def cost(theta, scenario):
        return tracking_cost(run, setup.system.with_gains(unravel(theta)), scenario)

    return setup, cost, theta0


@pytest.fixture(scope="module")
def value_and_grad(problem):
    _, cost, _ = problem
    return jax.jit(jax.value_and_grad(cost))


def test_gradient_matches_central_differences(problem, value_and_grad):
    setup, cost, theta0 = problem
    value, grad = value_and_grad(theta0, setup.scenario)
    grad = np.asarray(grad)
    assert np.all(np.isfinite(grad)) and value > 0
    # The discrete map is smooth but has large higher derivatives (sqrt-like terms near S = 0):
    # a 1e-5 relative step already shows O(1e-3) truncation error, 1e-7 converges (measured).
    step = 1e-7 * np.abs(np.asarray(theta0))
    shifts = np.concatenate([np.diag(step), -np.diag(step)])
    costs = jax.jit(jax.vmap(cost, in_axes=(0, None)))(theta0 + jnp.asarray(shifts),
                                                        setup.scenario)
    costs = np.asarray(costs)
    fd = (costs[: len(step)] - costs[len(step):]) / (2 * step)
    rel = np.abs(grad - fd) / np.abs(fd)
    print("\nparameter        grad            central FD      rel. diff")
    names = [f"{k}_{j + 1}" for k in ("k1", "k2", "k3", "k4", "k5") for j in range(2)]
    names += ["alpha1", "beta1", "alpha2", "beta2"]
    for name, g, f, r in zip(names, grad, fd, rel):
        print(f"{name:<10} {g: .8e} {f: .8e} {r:.1e}")
    assert np.all(rel <= 1e-4)
    # every gain and exponent matters
    assert np.all(np.abs(grad) > 0)


def test_gradient_finite_from_a_start_on_the_reference(problem, value_and_grad):
    """q(0) = q_d(0): e = 0 exactly, so |e|^(a1 - 1) and sig(S) are evaluated at 0."""
    setup, _, theta0 = problem
    cfg = resolve_config(base={"initial": {"q": [0.0, 0.14], "dq": [0.07, 0.0]}})
    scenario = build_scenario(cfg)
    qd0 = np.array([0.14 * np.sin(0.0), 0.14 * np.cos(0.0)])
    assert np.all(np.asarray(scenario.q0) - qd0 == 0)
    value, grad = value_and_grad(theta0, scenario)
    assert np.isfinite(float(value)) and np.all(np.isfinite(np.asarray(grad)))


def test_grad_of_vmap_equals_vmap_of_grad(problem, value_and_grad):
    """The gradient of a batch's mean cost, batching inside ``grad``, equals the mean of the
    per-scenario gradients (the module's compiled single-scenario program, one call each)."""
    setup, cost, theta0 = problem
    starts = [([0.2, 0.2], [0.0, 0.0]), ([0.1, 0.0], [0.3, -0.2]), ([-0.3, 0.4], [0.0, 1.0])]
    scenarios = [build_scenario(resolve_config(base={"initial": {"q": q, "dq": d}}))
                 for q, d in starts]
    batch = stack_scenarios(scenarios)
    grad_of_vmap = jax.jit(jax.grad(lambda th: jnp.mean(jax.vmap(cost, (None, 0))(th, batch))))
    a = np.asarray(grad_of_vmap(theta0))
    b = np.mean([np.asarray(value_and_grad(theta0, s)[1]) for s in scenarios], axis=0)
    assert np.all(np.isfinite(a))
    # the two differ by rounding only (batched and unbatched kernels round differently, and
    # 0.5 s of the loop amplifies it): measured 1.3e-10 relative on the smallest component,
    # 4e-11 of the gradient's norm; batching that mixed or dropped lanes is off by O(1)
    np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-10 * np.abs(a).max())
