"""The simulator against an independent integration of the same ODE, and the integrator's
measured order of convergence."""
import concurrent.futures as cf
import multiprocessing

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from conftest import SEED
from ftsmc_jax import (build_setup, make_simulator, paper_arm, resolve_config, rk4_step,
                       stack_scenarios, two_link_terms)
from ftsmc_jax.builders import build_scenario
from ftsmc_jax.plant import PlantErrors, true_acceleration
from reference_loop import initial_vector, make_rhs

HORIZON = 2.0


def starts():
    rng = np.random.default_rng(SEED)
    out = [(np.array([0.2, 0.2]), np.zeros(2))]
    out += [(rng.uniform(-0.5, 0.5, 2), rng.uniform(-0.5, 0.5, 2)) for _ in range(3)]
    return out


def scipy_reference(controller, q0, dq0):
    rhs, nodes = make_rhs(controller)
    sol = solve_ivp(rhs, (0.0, HORIZON), initial_vector(q0, dq0, nodes), method="DOP853",
                    rtol=1e-10, atol=1e-12, first_step=1e-12,
                    t_eval=np.linspace(0.0, HORIZON, int(round(HORIZON * 1000)) + 1))
    assert sol.status == 0, sol.message
    return sol.y[:2].T


@pytest.fixture(scope="module")
def references():
    """All scipy solves at once, on both cores (they take ~10-30 s each). The workers are
    spawned, not forked: this process runs JAX's threads, and a fork copies whatever lock one
    of them holds (Python warns that it may deadlock)."""
    jobs = [(c, q0, dq0) for c in ("ftsmc-rbf", "ntsmc") for q0, dq0 in starts()]
    with cf.ProcessPoolExecutor(max_workers=2,
                                mp_context=multiprocessing.get_context("spawn")) as pool:
        results = list(pool.map(scipy_reference, *zip(*jobs)))
    return {(c, i): r for (c, *_), i, r in zip(jobs, [0, 1, 2, 3] * 2, results)}


@pytest.mark.slow
@pytest.mark.parametrize("controller", ["ftsmc-rbf", "ntsmc"])
def test_default_settings_match_tight_scipy_integration(references, controller):
    cfg = resolve_config(overrides=[f"simulation.t_final={HORIZON}",
                                    f"controller.kind={controller}"])
    setup = build_setup(cfg)
    scenarios = []
    for q0, dq0 in starts():
        c = resolve_config(base={"initial": {"q": q0.tolist(), "dq": dq0.tolist()}})
        scenarios.append(build_scenario(c))
    run = jax.jit(jax.vmap(make_simulator(setup.grid, setup.metric_config, save=True),
                           in_axes=(None, 0)))
    result = run(setup.system, stack_scenarios(scenarios))
    q = np.asarray(result.trajectory.outputs.q)
    errors = [np.abs(q[i] - references[(controller, i)]).max() for i in range(4)]
    print(f"\n{controller}: max |q - q_scipy| over {HORIZON} s per start: "
          + ", ".join(f"{e:.2e}" for e in errors))
    assert max(errors) <= 1e-5


def test_rk4_order_of_convergence():
    """Free two-link arm (smooth): slope of log error against log dt is 4 within 0.5."""
    arm = paper_arm()
    zero = jnp.zeros(())
    errors = PlantErrors(mass=zero, coriolis=zero, gravity=zero)

    def fun(t, y):
        q, dq = y
        ddq = true_acceleration(two_link_terms(arm, q, dq), errors, dq, jnp.zeros(2),
                                jnp.zeros(2))
        return (dq, ddq), None

    def solve(h, steps):
        def body(y, t):
            return rk4_step(fun, t, y, h)[0], None
        y0 = (jnp.asarray([0.4, -0.3]), jnp.asarray([1.0, 0.5]))
        return jax.lax.scan(body, y0, jnp.arange(steps, dtype=jnp.float64) * h)[0][0]

    T = 1.0
    reference = solve(T / 16000, 16000)
    dts = np.array([T / 100, T / 200, T / 400, T / 800])
    errs = np.array([float(jnp.max(jnp.abs(solve(float(h), int(round(T / h))) - reference)))
                     for h in dts])
    slope = np.polyfit(np.log(dts), np.log(errs), 1)[0]
    print(f"\nRK4 measured order of convergence: {slope:.3f} (errors {errs})")
    assert abs(slope - 4.0) <= 0.5
