"""Fixed-time bounds: the closed forms of paper (14), (19), (27) against the values of
docs/model.md §5, the exact integrals against scipy quadrature."""
import json

import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import quad

from conftest import SEED
from ftsmc_jax import (Gains, exact_reaching_time, exact_sliding_time, paper_network_bound,
                       paper_reaching_bound, paper_sliding_bound, paper_total_bound)
from ftsmc_experiments.cli import main


def paper_gains():
    a = lambda *x: jnp.asarray(x)  # noqa: E731
    return Gains(k1=a(50.0, 20.0), k2=a(10.0, 20.0), k3=a(10.0, 20.0), k4=a(15.0, 50.0),
                 k5=a(15.0, 50.0), alpha1=jnp.asarray(0.8), beta1=jnp.asarray(1.2),
                 alpha2=jnp.asarray(0.5), beta2=jnp.asarray(5.0))


def quad_reaching(k4, k5, a2, b2, upper=np.inf):
    f = lambda s: 1.0 / (k4 * s**a2 + k5 * s**b2)  # noqa: E731
    if upper == np.inf:
        return quad(f, 0, 1, epsabs=0, epsrel=1e-13)[0] + quad(f, 1, np.inf, epsabs=0, epsrel=1e-13)[0]
    return quad(f, 0, upper, epsabs=0, epsrel=1e-13, limit=200)[0]


def quad_sliding(k1, k2, k3, a1, b1, upper=np.inf):
    # substitute e = exp(u): smooth, exponentially decaying integrand
    def f(u):
        with np.errstate(over="ignore"):  # exp overflows far out in the tails: 1/inf = 0
            return 1.0 / (k1 + k2 * np.exp((a1 - 1) * u) + k3 * np.exp((b1 - 1) * u))
    top = np.log(upper) if upper != np.inf else np.inf
    return quad(f, -np.inf, top, epsabs=0, epsrel=1e-12, limit=500)[0]


def test_paper_bounds_match_spec():
    g = paper_gains()
    np.testing.assert_allclose(paper_reaching_bound(g), [0.150, 0.045], atol=1e-12)
    np.testing.assert_allclose(paper_sliding_bound(g), [0.679176, 0.423287], atol=1e-6)
    assert abs(float(paper_total_bound(g)) - 0.829176) < 1e-6
    assert abs(float(paper_network_bound(g, 0.5478)) - 0.953) < 1e-4


def test_exact_bounds_against_quadrature_paper_and_random_gains():
    g = paper_gains()
    np.testing.assert_allclose(exact_reaching_time(g), [0.136080, 0.040824], atol=1e-6)
    np.testing.assert_allclose(exact_sliding_time(g), [0.341904, 0.302300], atol=1e-6)
    rng = np.random.default_rng(SEED)
    for _ in range(5):
        k = rng.uniform(0.5, 80.0, size=(5, 2))
        a1, a2 = rng.uniform(0.2, 0.95, 2)
        b1, b2 = rng.uniform(1.05, 6.0, 2)
        gr = Gains(*(jnp.asarray(x) for x in k), alpha1=jnp.asarray(a1), beta1=jnp.asarray(b1),
                   alpha2=jnp.asarray(a2), beta2=jnp.asarray(b2))
        reach = [quad_reaching(k[3, i], k[4, i], a2, b2) for i in range(2)]
        slide = [quad_sliding(k[0, i], k[1, i], k[2, i], a1, b1) for i in range(2)]
        np.testing.assert_allclose(exact_reaching_time(gr), reach, rtol=1e-9)
        np.testing.assert_allclose(exact_sliding_time(gr), slide, rtol=1e-9)
        # the paper's closed forms really are upper bounds of the exact values
        assert np.all(np.asarray(paper_reaching_bound(gr)) >= np.asarray(reach))
        assert np.all(np.asarray(paper_sliding_bound(gr)) >= np.asarray(slide))


@pytest.mark.parametrize("upper", [1e-9, 1e-3, 0.5, 14.1, 3e3])
def test_exact_phase_time_from_a_given_start(upper):
    g = paper_gains()
    u = jnp.asarray([upper, upper])
    np.testing.assert_allclose(exact_reaching_time(g, u),
                               [quad_reaching(15.0, 15.0, 0.5, 5.0, upper),
                                quad_reaching(50.0, 50.0, 0.5, 5.0, upper)], rtol=1e-9)
    np.testing.assert_allclose(exact_sliding_time(g, u),
                               [quad_sliding(50.0, 10.0, 10.0, 0.8, 1.2, upper),
                                quad_sliding(20.0, 20.0, 20.0, 0.8, 1.2, upper)], rtol=1e-9)
    assert np.all(np.asarray(exact_reaching_time(g, jnp.zeros(2))) == 0)


def test_bounds_command_json(capsys):
    assert main(["bounds", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    np.testing.assert_allclose(report["reaching"]["paper"], [0.150, 0.045], atol=1e-6)
    np.testing.assert_allclose(report["sliding"]["paper"], [0.679176, 0.423287], atol=1e-6)
    np.testing.assert_allclose(report["total"]["paper"], 0.829176, atol=1e-6)
    np.testing.assert_allclose(report["reaching"]["exact"], [0.136080, 0.040824], atol=1e-6)
    np.testing.assert_allclose(report["sliding"]["exact"], [0.341904, 0.302300], atol=1e-6)
    np.testing.assert_allclose(report["total"]["exact"], 0.136080 + 0.341904, atol=2e-6)


def test_bounds_command_follows_overrides(capsys):
    assert main(["bounds", "--json", "--set", "controller.k4=[30, 50]"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert abs(report["reaching"]["paper"][0] - (1 / 15 + 1 / 60)) < 1e-12


def test_bounds_command_json_is_strict_where_a_bound_is_infinite(capsys):
    """k4 = 1e-320 (denormal): T1, which grows as 1/k4, overflows. JSON has no Infinity: null."""
    def refuse(constant):
        raise AssertionError(f"not JSON: {constant}")

    assert main(["bounds", "--json", "--set", "controller.k4=[1e-320, 50]"]) == 0
    report = json.loads(capsys.readouterr().out, parse_constant=refuse)
    assert report["reaching"]["paper"][0] is None and report["total"]["paper"] is None
    assert report["reaching"]["paper"][1] == pytest.approx(0.045, abs=1e-6)
