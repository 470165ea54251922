"""The lane queue (``ftsmc_jax.lane_queue``): scenarios streamed through fewer lanes than
there are scenarios come back each in its own slot, as the plain per-trajectory loop computes
them, including trajectories that stop on the step budget."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ftsmc_jax import build_setup, resolve_config
from ftsmc_jax.lane_queue import queue_runner
from ftsmc_jax.scenarios import ScenarioDistribution, draw_scenario
from ftsmc_jax.simulator import adaptive_pieces, simulator

N, LANES = 7, 3
# a step budget inside the spread of the attempts these 7 trajectories need over 0.02 s, so
# that some stop on it and some finish (checked below), and in a gap of that spread, away
# from every count (measured: 312, 342, 350, 353, 364 | 393, 421), since a lane's last-bit
# differences move a count by an attempt or two
MAX_STEPS = 378


@pytest.fixture(scope="module")
def programs():
    """The plain loop's and the queue's compiled programs, their arguments and their
    optimised HLO."""
    cfg = resolve_config(values={"simulation.t_final": 0.02,
                                 "simulation.max_steps": MAX_STEPS})
    setup = build_setup(cfg)
    dist = ScenarioDistribution.from_config(cfg)
    scenarios, _ = jax.vmap(lambda i: draw_scenario(dist, setup.system, 5, i))(
        jnp.arange(N, dtype=jnp.int32))
    args = (setup.system, scenarios)
    plain = jax.jit(jax.vmap(simulator(setup), in_axes=(None, 0))).lower(*args).compile()
    queued = jax.jit(queue_runner(adaptive_pieces(setup), LANES)).lower(*args).compile()
    return plain, queued, args


@pytest.fixture(scope="module")
def runs(programs):
    plain, queued, args = programs
    return plain(*args), queued(*args)


def _trig_calls(program):
    text = program.as_text()
    return sum(text.count(f" {op}(") for op in ("sine", "cosine"))


def test_the_queue_stores_shared_values(programs):
    # traced with shared values stored and each lane at its own time (ftsmc_jax._fusion):
    # the arm's and the reference's polynomial sincos instead of XLA's scalar sine per lane,
    # whose calls fusion copies into every consumer (measured: 172 sine and cosine calls in
    # the queue's program without the switch, 32 with the arm's polynomial only, none with
    # the reference's too; the queue's attempt 1.16x and then 1.16x again faster for them)
    plain, queued, _ = programs
    assert _trig_calls(plain) > 0
    assert _trig_calls(queued) == 0


def test_every_scenario_comes_back_in_its_own_slot(runs):
    plain, (metrics, _) = runs
    # those that stop on the budget stop wherever their last attempt left them (below)
    finished = ~np.asarray(plain.steps.inaccurate)
    for name in ("ise", "iae", "effort", "peak_torque"):
        a, b = np.asarray(getattr(plain.metrics, name)), np.asarray(getattr(metrics, name))
        # the scenarios differ from each other by far more than this (so a mix-up fails),
        # and a lane's position changes the last bits of its arithmetic (so not equality)
        apart = np.abs(a[:, None, 0] - a[None, :, 0])
        np.fill_diagonal(apart, np.inf)
        assert np.min(apart) > 1e-5 * np.max(a[:, 0]), name
        np.testing.assert_allclose(b[finished], a[finished], rtol=1e-6, err_msg=name)


def test_step_budget_and_statistics_match_the_plain_loop(runs):
    plain, (_, steps) = runs
    tries_plain = np.asarray(plain.steps.accepted + plain.steps.rejected)
    tries = np.asarray(steps.accepted + steps.rejected)
    stopped = np.asarray(plain.steps.inaccurate)
    assert 0 < stopped.sum() < N, tries_plain          # the budget stops some, not all
    assert np.all(tries <= MAX_STEPS)
    np.testing.assert_array_equal(np.asarray(steps.inaccurate), stopped)
    # the same steps, up to the last-bit differences that move a step decision now and then
    np.testing.assert_allclose(tries, tries_plain, rtol=0.02)


def test_rerun_where_replaces_exactly_the_masked_scenarios(runs):
    """``rerun_where`` (the stiff fallback's mechanism): the masked scenarios come back as a
    second queue computes them (here at another tolerance, so that every result differs), in
    their own slots; the others are untouched."""
    from ftsmc_jax.lane_queue import rerun_where

    _, queued = runs
    cfg = resolve_config(values={"simulation.t_final": 0.02, "simulation.max_steps": MAX_STEPS,
                                 "simulation.rtol": 1e-6})
    setup = build_setup(cfg)
    dist = ScenarioDistribution.from_config(cfg)
    scenarios, _ = jax.vmap(lambda i: draw_scenario(dist, setup.system, 5, i))(
        jnp.arange(N, dtype=jnp.int32))
    other_run = queue_runner(adaptive_pieces(setup), LANES)
    other = jax.jit(other_run)(setup.system, scenarios)
    redo = jnp.asarray([False, True, False, True, True, False, True])
    mixed = jax.jit(lambda s, sc, r, res: rerun_where(other_run, s, sc, r, res))(
        setup.system, scenarios, redo, queued)
    mask = np.asarray(redo)
    for name in ("ise", "iae"):
        a, b, c = (np.asarray(getattr(m[0], name)) for m in (queued, other, mixed))
        assert np.all(a[mask] != b[mask]), name            # the two runs differ everywhere
        np.testing.assert_array_equal(c[~mask], a[~mask])
        np.testing.assert_allclose(c[mask], b[mask], rtol=1e-9)
    tries = [np.asarray(m[1].accepted + m[1].rejected) for m in (queued, other, mixed)]
    np.testing.assert_array_equal(tries[2][~mask], tries[0][~mask])
    np.testing.assert_array_equal(tries[2][mask], tries[1][mask])
