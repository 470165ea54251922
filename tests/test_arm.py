"""Arm model: closed form vs autodiff Lagrangian, and the physical properties of any correct
model (SPD inertia, skew-symmetry of M' - 2C, energy conservation)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import SEED
from ftsmc_jax import Arm, chain_terms, paper_arm, rk4_step, total_energy, two_link_terms
from ftsmc_jax.arm import chain_mass_matrix
from ftsmc_jax.plant import PlantErrors, solve_small, true_acceleration


def three_link():
    m = jnp.asarray([1.5, 1.0, 0.6])
    l = jnp.asarray([0.4, 0.3, 0.25])
    return Arm(masses=m, lengths=l, com=jnp.asarray([0.15, 0.17, 0.1]),
               inertias=jnp.asarray([0.03, 0.01, 0.004]), gravity=jnp.asarray(9.81))


def random_states(n, count=20):
    rng = np.random.default_rng(SEED)
    return [(jnp.asarray(rng.uniform(-np.pi, np.pi, n)), jnp.asarray(rng.uniform(-3, 3, n)))
            for _ in range(count)]


@pytest.fixture(scope="module")
def closed_form():
    return jax.jit(two_link_terms)


@pytest.fixture(scope="module")
def autodiff():
    return jax.jit(chain_terms)


def test_closed_form_equals_autodiff_lagrangian(closed_form, autodiff):
    arm = paper_arm()
    for q, dq in random_states(2):
        a, b = closed_form(arm, q, dq), autodiff(arm, q, dq)
        for name in ("M", "C", "G", "J"):
            np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=0, atol=1e-12,
                                       err_msg=name)


@pytest.mark.parametrize("arm_factory,n", [(paper_arm, 2), (three_link, 3)])
def test_inertia_symmetric_positive_definite(autodiff, arm_factory, n):
    arm = arm_factory()
    for q, dq in random_states(n):
        M = np.asarray(autodiff(arm, q, dq).M)
        np.testing.assert_allclose(M, M.T, atol=1e-14)
        assert np.linalg.eigvalsh(M).min() > 0


def test_closed_form_solve_equals_lu_for_vectors_and_matrices(closed_form):
    """``solve_small`` (the closed form the plant, the network and the torque-limited surface
    chart use for 2 x 2) against NumPy's LU, with one right-hand side and with a matrix of
    them, on the paper arm's inertia at random configurations."""
    rng = np.random.default_rng(SEED)
    for q, dq in random_states(2):
        M = closed_form(paper_arm(), q, dq).M
        for shape in ((2,), (2, 2)):
            b = jnp.asarray(rng.normal(size=shape))
            np.testing.assert_allclose(solve_small(M, b), np.linalg.solve(M, b), rtol=1e-12,
                                       atol=1e-12 * float(jnp.abs(b).max()))


@pytest.mark.parametrize("arm_factory,n", [(paper_arm, 2), (three_link, 3)])
def test_mdot_minus_2c_is_skew_symmetric(autodiff, arm_factory, n):
    arm = arm_factory()
    mdot = jax.jit(lambda q, dq: jax.jvp(lambda x: chain_mass_matrix(arm, x), (q,), (dq,))[1])
    for q, dq in random_states(n):
        N = np.asarray(mdot(q, dq) - 2 * autodiff(arm, q, dq).C)
        np.testing.assert_allclose(N, -N.T, rtol=0, atol=1e-10)
        # and not trivially: the Coriolis matrix is non-zero at these states
        assert np.abs(np.asarray(autodiff(arm, q, dq).C)).max() > 1e-3


@pytest.mark.parametrize("terms,arm_factory,n", [(two_link_terms, paper_arm, 2),
                                                 (chain_terms, three_link, 3)])
def test_free_arm_conserves_energy(terms, arm_factory, n):
    """tau = 0, f = 0, no model error: total energy drifts < 1e-8 (relative) over 10 s."""
    arm = arm_factory()
    zero = jnp.zeros(())
    errors = PlantErrors(mass=zero, coriolis=zero, gravity=zero)

    def fun(t, y):
        q, dq = y
        nominal = terms(arm, q, dq)
        ddq = true_acceleration(nominal, errors, dq, jnp.zeros(n), jnp.zeros(2))
        return (dq, ddq), None

    h = 1e-4  # the default dt; RK4 energy error ~ h^4 (3-link whips to 77 rad/s: 1.5e-8 at 2.5e-4)

    @jax.jit
    def simulate(y0):
        def body(y, t):
            y1, _ = rk4_step(fun, t, y, h)
            return y1, total_energy(arm, *y1)
        return jax.lax.scan(body, y0, jnp.arange(100_000, dtype=jnp.float64) * h)[1]

    y0 = (jnp.asarray([0.3, -0.8, 0.5][:n]), jnp.asarray([1.0, -0.5, 2.0][:n]))
    energy = np.asarray(simulate(y0))
    e0 = float(total_energy(arm, *y0))
    drift = np.abs(energy - e0).max() / abs(e0)
    assert drift < 1e-8, drift
    # the motion is not trivial: kinetic and potential energy trade places
    assert np.ptp(np.asarray(jax.vmap(lambda q: total_energy(arm, q, jnp.zeros(n)))(
        jnp.asarray([[0.3, -0.8, 0.5][:n], [0.0, 0.0, 0.0][:n]])))) > 0.1
