"""Force families: per-trajectory keys, amplitude semantics."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ftsmc_jax import external_force, sample_force, trajectory_key
from ftsmc_jax.forces import paper_force


def draw(kind, index, seed=3):
    return sample_force(kind, trajectory_key(seed, index), amplitude=0.8, t_final=10.0)


@pytest.mark.parametrize("kind", ["multisine", "steps", "noise"])
def test_trajectory_draw_does_not_depend_on_batch(kind):
    idx = jnp.arange(6)
    batched = jax.vmap(lambda i: draw(kind, i))(idx)
    for i in [5, 0, 3]:
        single = draw(kind, i)
        for a, b in zip(jax.tree_util.tree_leaves(single), jax.tree_util.tree_leaves(batched)):
            np.testing.assert_array_equal(a, b[i])
    # different indices and seeds give different forces
    assert not np.allclose(external_force(draw(kind, 0), 4.321), external_force(draw(kind, 1), 4.321))
    assert not np.allclose(external_force(draw(kind, 0), 4.321),
                           external_force(sample_force(kind, trajectory_key(4, 0), amplitude=0.8,
                                                       t_final=10.0), 4.321))


def test_amplitude_meaning_per_family():
    t = jnp.linspace(0.0, 10.0, 20001)
    for i in range(5):
        ms = jax.vmap(lambda s: external_force(draw("multisine", i), s))(t)
        assert np.abs(np.asarray(ms)).max() <= 0.8 + 1e-12
        nz = jax.vmap(lambda s: external_force(draw("noise", i), s))(t)
        rms = np.sqrt(np.mean(np.asarray(nz) ** 2, axis=0))
        np.testing.assert_allclose(rms, 0.8, rtol=0.2)
        st = draw("steps", i)
        assert np.all((np.asarray(st.step_time) >= 0) & (np.asarray(st.step_time) <= 10.0))
        assert np.abs(np.asarray(st.step_size)).max() <= 0.8


def test_paper_force_and_none():
    f = external_force(paper_force(0.5), 0.7)
    np.testing.assert_allclose(f, [0.5 * np.sin(0.7), 0.5 * np.cos(0.7)], rtol=1e-14)
    assert np.all(np.asarray(external_force(draw("none", 0), 1.0)) == 0)


def test_multisine_matches_numpy_far_from_the_origin():
    """The float64 force uses the vectorised sine of ``_fastmath``: check the whole sum against
    numpy where the arguments are ~3e7 rad (t up to 1e6 s), not only near zero. The arguments
    may differ by an ulp (~4e-9 rad there: a fused multiply-add or not), hence the tolerance; a
    wrong range reduction would be off by the amplitude."""
    p = draw("multisine", 2)
    t = np.concatenate([np.linspace(0.0, 10.0, 101), np.linspace(1e5, 1e6, 101)])
    ours = np.asarray(jax.vmap(lambda s: external_force(p, s))(jnp.asarray(t)))
    a, w, ph = (np.asarray(x) for x in (p.amplitude, p.frequency, p.phase))
    expected = np.sum(a[None] * np.sin(w[None] * t[:, None, None] + ph[None]), axis=-1)
    np.testing.assert_allclose(ours, expected, rtol=0, atol=1e-8)
