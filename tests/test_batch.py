"""Batching: a vmapped batch equals the same scenarios run one at a time, and a trajectory's
result does not depend on its place in the batch."""
import jax
import numpy as np
import pytest

from conftest import SEED
from ftsmc_jax import build_setup, make_simulator, resolve_config, stack_scenarios
from ftsmc_jax.builders import build_scenario

SETTINGS = ["simulation.t_final=0.02", "simulation.save_every=0.001",
            "disturbance.kind=multisine", "disturbance.amplitude=2.0", "disturbance.seed=11"]
STARTS, SEEDS = 32, 32


@pytest.fixture(scope="module")
def batch():
    rng = np.random.default_rng(SEED)
    starts = [(rng.uniform(-0.5, 0.5, 2).tolist(), rng.uniform(-0.5, 0.5, 2).tolist())
              for _ in range(STARTS)]
    cfg = resolve_config(overrides=SETTINGS)
    scenarios = []
    for q0, dq0 in starts:
        c = resolve_config(overrides=SETTINGS, base={"initial": {"q": q0, "dq": dq0}})
        for index in range(SEEDS):          # force drawn from fold_in(seed, index)
            scenarios.append(build_scenario(c, index=index))
    setup = build_setup(cfg)
    run = make_simulator(setup.grid, setup.metric_config)
    return setup, run, scenarios


def summary(rollout):
    return (rollout.final_state, rollout.metrics.ise, rollout.metrics.peak_torque)


def test_batch_of_1024_equals_one_at_a_time(batch):
    setup, run, scenarios = batch
    assert len(scenarios) == 1024
    stacked = stack_scenarios(scenarios)
    batched = jax.jit(jax.vmap(run, in_axes=(None, 0)))(setup.system, stacked)
    # one at a time: the unbatched program, mapped sequentially over the scenarios inside one
    # call (``lax.map`` traces ``run`` for a single scenario; 1024 separate calls cost ~30 s
    # of dispatch and give the same test)
    singles = jax.jit(lambda system, s: jax.lax.map(lambda one: run(system, one), s))(
        setup.system, stacked)
    for a, b in zip(jax.tree_util.tree_leaves(summary(singles)),
                    jax.tree_util.tree_leaves(summary(batched))):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-12, atol=1e-15)
    # the force seeds matter: scenarios that differ only in their index differ
    assert not np.allclose(np.asarray(batched.final_state.q[0]), np.asarray(batched.final_state.q[1]))


def test_reordering_the_batch_changes_no_trajectory(batch):
    setup, run, scenarios = batch
    batched = jax.jit(jax.vmap(run, in_axes=(None, 0)))
    stacked = stack_scenarios(scenarios)
    perm = np.random.default_rng(SEED + 1).permutation(len(scenarios))
    shuffled = jax.tree_util.tree_map(lambda x: x[perm], stacked)
    a = batched(setup.system, stacked)
    b = batched(setup.system, shuffled)
    for x, y in zip(jax.tree_util.tree_leaves(summary(a)), jax.tree_util.tree_leaves(summary(b))):
        np.testing.assert_array_equal(np.asarray(x)[perm], np.asarray(y))


def test_stacked_scenarios_are_the_scenarios_bit_for_bit_inside_jit_and_out():
    """``stack_scenarios`` stacks concrete leaves by numpy (``jnp.stack`` of N arrays
    compiled an N-operand concatenation: 11.5 s for 2,000 scenarios) and traced ones by
    ``jnp.stack``: the same values, dtypes and shapes either way."""
    import jax.numpy as jnp

    cfg = resolve_config(values={"disturbance.kind": "multisine"})
    scenarios = [build_scenario(cfg, index=i) for i in range(5)]
    stacked = stack_scenarios(scenarios)
    traced = jax.jit(lambda *s: stack_scenarios(list(s)))(*scenarios)
    for got, inside, *one in zip(jax.tree_util.tree_leaves(stacked),
                                 jax.tree_util.tree_leaves(traced),
                                 *map(jax.tree_util.tree_leaves, scenarios)):
        want = np.stack([np.asarray(x) for x in one])
        assert got.dtype == inside.dtype == want.dtype and got.shape == want.shape
        np.testing.assert_array_equal(np.asarray(got), want)
        np.testing.assert_array_equal(np.asarray(inside), want)


@pytest.mark.parametrize("precision", ["float64", "float32"])
def test_scenarios_built_at_once_are_the_scenarios_built_one_by_one(precision):
    """``build_scenarios`` vmaps ``build_scenario`` over the indices: the same draws for
    every force family, bit for bit, except a multisine's normalised amplitudes, which may
    round differently in the last bits (XLA sums a large array in another order; 300
    scenarios are past that size on this project's machines). The given initial states
    replace the configured ones."""
    from ftsmc_jax.builders import build_scenarios

    count = 300
    rng = np.random.default_rng(SEED)
    q0, dq0 = rng.uniform(-1, 1, (2, count, 2))
    for kind in ("paper", "none", "multisine", "noise", "steps"):
        cfg = resolve_config(values={"disturbance.kind": kind, "simulation.precision": precision})
        built = build_scenarios(cfg, count, q0=q0, dq0=dq0)
        one_by_one = stack_scenarios([build_scenario(cfg, index=i) for i in range(count)])
        one_by_one = one_by_one.replace(q0=np.asarray(q0, built.q0.dtype),
                                        dq0=np.asarray(dq0, built.q0.dtype))
        for (path, got), want in zip(jax.tree_util.tree_leaves_with_path(built),
                                     jax.tree_util.tree_leaves(one_by_one)):
            got, want = np.asarray(got), np.asarray(want)
            assert got.dtype == want.dtype and got.shape == want.shape, (kind, path)
            if kind == "multisine" and jax.tree_util.keystr(path) == ".force.amplitude":
                # the sum's rounding, carried through one division and one product
                np.testing.assert_allclose(got, want, rtol=4 * np.finfo(got.dtype).eps)
            else:
                np.testing.assert_array_equal(got, want, err_msg=f"{kind} {path}")
