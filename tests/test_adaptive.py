"""Error-controlled integration (``simulation.method = "dopri5"``): the Dormand-Prince pair
against closed forms and independent references, its gradients against finite differences,
and the Monte Carlo promises kept under it."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree

from ftsmc_jax import build_setup, resolve_config
from ftsmc_jax.adaptive import Tolerances, dense_output, dopri5_step, make_adaptive_simulator
from ftsmc_jax.simulator import simulator

DOPRI5 = ["simulation.method=dopri5"]


def test_one_step_has_order_5_and_its_estimate_order_4_on_a_closed_form():
    """y' = y + cos(t) (y = (3 e^t + sin t - cos t) / 2): the step's error falls as h^6 and
    the embedded estimate as h^5; the dense output (order 4) as h^5 at mid-step."""
    rhs = lambda t, y: (y + jnp.cos(t), None)                           # noqa: E731
    exact = lambda t: (3 * jnp.exp(t) + jnp.sin(t) - jnp.cos(t)) / 2     # noqa: E731
    errs, ests, dens = [], [], []
    for h in (0.1, 0.05, 0.025):
        y0 = exact(0.3)
        k1 = rhs(0.3, y0)[0]
        y1, est, ks, _ = dopri5_step(rhs, 0.3, y0, h, k1)
        errs.append(abs(float(y1 - exact(0.3 + h))))
        ests.append(abs(float(est)))
        dens.append(abs(float(dense_output(y0, y1, ks, h, 0.5) - exact(0.3 + h / 2))))

    def slope(e):
        return np.log2(e[0] / e[1]), np.log2(e[1] / e[2])

    assert all(5.5 < s < 6.5 for s in slope(errs)), errs
    assert all(4.5 < s < 5.5 for s in slope(ests)), ests
    assert all(4.5 < s < 5.8 for s in slope(dens)), dens


@pytest.mark.slow
def test_reaching_time_equals_the_exact_integral_of_the_reaching_law():
    """Ideal plant, |e0| from 1e-3 up to 3 rad: the first time |S_i| <= 1e-4, located between
    steps, equals the exact integral of (9) from the run's own S(0) within 1e-4 s."""
    from ftsmc_experiments.fixed_time import FixedTimeSpec, fixed_time_study

    spec = FixedTimeSpec(n=8, e0_max=3.0, t_final=1.0, controllers=("ftsmc",),
                         overrides=tuple(DOPRI5))
    result = fixed_time_study(spec, log=lambda s: None)
    run = result["runs"]["ftsmc/ideal"]
    assert run["diverged"] == 0 and run["never_reached"] == 0
    assert run["exact_prediction_error"] <= 1e-4, run["exact_prediction_error"]


@pytest.mark.slow
def test_gradients_through_the_adaptive_loop_match_central_differences():
    """d ISE / d (k1..k5, alpha, beta) over 0.1 s through the checkpointed scan over step
    attempts (step-size decisions held constant): finite, and equal to central differences
    of the forward loop to 1e-4 relative (in the gradient's norm). The forward loop's steps
    move with the gains, which puts noise of the order of the tolerance into a difference
    quotient: at rtol 1e-10 it is far below 1e-4 for a 1e-5 relative step (at the default
    1e-7 it is not)."""
    setup = build_setup(resolve_config(overrides=DOPRI5 + [
        "simulation.t_final=0.1", "simulation.max_steps=6000", "simulation.rtol=1e-10",
        "simulation.atol=1e-12"]))
    theta0, unravel = ravel_pytree(setup.system.gains)

    def cost(theta, differentiable):
        run = simulator(setup, checkpoint=differentiable)
        return jnp.sum(run(setup.system.with_gains(unravel(theta)), setup.scenario).metrics.ise)

    grad = np.asarray(jax.jit(jax.grad(lambda th: cost(th, True)))(theta0))
    assert grad.shape == (14,) and np.all(np.isfinite(grad))
    forward = jax.jit(lambda th: cost(th, False))
    eps = 1e-5 * np.maximum(1.0, np.abs(np.asarray(theta0)))
    fd = np.array([(float(forward(theta0.at[i].add(eps[i])))
                    - float(forward(theta0.at[i].add(-eps[i])))) / (2 * eps[i])
                   for i in range(14)])
    assert np.linalg.norm(grad - fd) <= 1e-4 * np.linalg.norm(fd), (grad, fd)


def test_tightening_the_tolerance_converges_to_the_same_solution():
    """Paper start, 0.3 s: the distance to a solution at rtol 1e-11 falls with the tolerance
    (work-precision), and the step counts rise."""
    s = build_setup(resolve_config(overrides=DOPRI5 + ["simulation.t_final=0.3"]))

    def final(rtol):
        run = make_adaptive_simulator(0.3, 1e-3, s.metric_config,
                                      Tolerances(rtol=rtol, atol=rtol * 1e-2))
        r = jax.jit(run)(s.system, s.scenario)
        return np.asarray(r.final_state.q), int(r.steps.accepted)

    q_ref, _ = final(1e-11)
    (q6, n6), (q8, n8) = final(1e-6), final(1e-8)
    e6, e8 = np.max(np.abs(q6 - q_ref)), np.max(np.abs(q8 - q_ref))
    assert e8 < e6 / 5 and n8 > n6, (e6, e8, n6, n8)


@pytest.fixture(scope="module")
def narrow_runner(tmp_path_factory):
    from ftsmc_jax.montecarlo import MonteCarloSpec, StudyRunner

    spec = MonteCarloSpec(n=40, seed=9, t_final=0.02, keep=0, overrides=tuple(DOPRI5))
    cfg, compiled = spec.resolve(), {}

    def make(chunk):
        runner = StudyRunner(cfg, dataclasses.replace(spec, chunk=chunk),
                             tmp_path_factory.mktemp("narrow"), max_lanes=16)
        runner._compiled = compiled
        return runner
    return make


def _in_chunks(runner, chunk):
    parts = [runner.evaluate(start, min(runner.n, start + chunk))
             for start in range(0, runner.n, chunk)]
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def test_monte_carlo_bytes_do_not_depend_on_the_chunks_under_error_control(narrow_runner):
    """Each trajectory has its own steps; chunks that straddle 16-lane slices still give the
    same scenarios.csv, which reports every trajectory's steps and flag."""
    whole = narrow_runner(40)
    expected = whole.csv_text(_in_chunks(whole, 40))
    assert "accepted_steps" in expected.splitlines()[0]
    for chunk in (7, 13):
        runner = narrow_runner(chunk)
        assert runner.csv_text(_in_chunks(runner, chunk)) == expected, chunk


def test_float32_runs_at_a_tolerance_it_can_resolve():
    """float32 stays float32 and follows float64 (rtol 1e-5: float32 cannot meet 1e-8)."""
    over = DOPRI5 + ["simulation.t_final=0.1", "simulation.rtol=1e-5", "simulation.atol=1e-7"]
    q = {}
    for precision in ("float32", "float64"):
        s = build_setup(resolve_config(overrides=over + [f"simulation.precision={precision}"]))
        r = jax.jit(simulator(s))(s.system, s.scenario)
        assert r.final_state.q.dtype == jnp.dtype(precision)
        assert not bool(r.steps.inaccurate) and not bool(r.metrics.diverged)
        q[precision] = np.asarray(r.final_state.q, float)
    np.testing.assert_allclose(q["float32"], q["float64"], atol=1e-3)
