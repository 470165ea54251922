"""The stepper seam: a stepper written outside the library, passed to ``make_simulator``,
is what integrates the loop, and its aux (the signals at the step's start) is what the
metrics integrate by the left-point rule (the contract of ``ftsmc_jax.steppers``)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ftsmc_jax import build_setup, closed_loop_rhs, initial_state, make_simulator, resolve_config
from ftsmc_jax.steppers import rk4_step

# A start near the reference (small S, so an explicit Euler step of 1e-4 s is stable) on a
# uniform grid (dt_first = dt).
NEAR = ["initial.q=[0.01, 0.15]", "simulation.save_every=1e-3"]


def euler_step(rhs, t, y, h):
    """Explicit Euler under the stepper contract."""
    dy, aux = rhs(t, y)
    return jax.tree_util.tree_map(lambda a, d: a + h * d, y, dy), aux


def _setup(*extra, dt=1e-4, t_final=0.02):
    return build_setup(resolve_config(overrides=NEAR + [f"simulation.dt={dt}",
                                                        f"simulation.dt_first={dt}",
                                                        f"simulation.t_final={t_final}",
                                                        *extra]))


def test_a_stepper_from_outside_integrates_the_loop_and_feeds_the_metrics():
    """ntsmc (no surface chart): the rollout with the Euler stepper equals a hand-written
    Euler loop on closed_loop_rhs, state and left-point ISE alike."""
    setup = _setup("controller.kind=ntsmc")
    h, steps = setup.grid.dt, setup.grid.n_cells
    run = jax.jit(make_simulator(setup.grid, setup.metric_config, stepper=euler_step))
    rollout = run(setup.system, setup.scenario)

    def body(carry, k):
        x, ise = carry
        t = k * h
        dx, out = closed_loop_rhs(setup.system, setup.scenario, t, x)
        x = jax.tree_util.tree_map(lambda a, d: a + h * d, x, dx)
        return (x, ise + h * out.e**2), None

    x0 = initial_state(setup.system, setup.scenario)
    (x, ise), _ = jax.jit(lambda x0: jax.lax.scan(
        body, (x0, jnp.zeros(2)), jnp.arange(steps, dtype=jnp.float64)))(x0)
    np.testing.assert_allclose(rollout.final_state.q, x.q, rtol=0, atol=1e-13)
    np.testing.assert_allclose(rollout.final_state.dq, x.dq, rtol=0, atol=1e-11)
    np.testing.assert_allclose(rollout.metrics.ise, ise, rtol=1e-12)
    # and Euler is not RK4: the seam really changed the integrator
    rk4 = jax.jit(make_simulator(setup.grid, setup.metric_config))(setup.system, setup.scenario)
    assert float(jnp.max(jnp.abs(rk4.final_state.q - x.q))) > 1e-9


@pytest.mark.parametrize("kind", ["ftsmc-rbf", "ftsmc"])
def test_euler_in_the_surface_chart_converges_at_first_order(kind):
    """A controller in the surface chart, stepped by the outside Euler stepper: the error
    against RK4 at a quarter of the step halves with the step (order 1)."""
    ref = _setup(f"controller.kind={kind}", dt=2.5e-5)
    q_ref = jax.jit(make_simulator(ref.grid, ref.metric_config, stepper=rk4_step))(
        ref.system, ref.scenario).final_state.q
    errors = []
    for dt in (2e-4, 1e-4):
        s = _setup(f"controller.kind={kind}", dt=dt)
        q = jax.jit(make_simulator(s.grid, s.metric_config, stepper=euler_step))(
            s.system, s.scenario).final_state.q
        errors.append(float(jnp.max(jnp.abs(q - q_ref))))
    order = np.log2(errors[0] / errors[1])
    assert 0.7 < order < 1.3, (errors, order)
