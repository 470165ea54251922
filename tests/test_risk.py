"""The tail objective (tuning/risk.py) against the Rockafellar-Uryasev form of CVaR, an
independent definition: CVaR_a = min over eta of eta + E[(c - eta)_+] / (1 - a)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ftsmc_tuning.risk import Risk, parse_risk


def rockafellar_uryasev(c, level):
    """The minimum over eta is attained at one of the samples (the function is piecewise
    linear in eta with breakpoints there)."""
    c = np.asarray(c, np.float64)
    return min(eta + np.mean(np.maximum(c - eta, 0.0)) / (1 - level) for eta in c)


@pytest.mark.parametrize("n, level", [(10, 0.9), (10, 0.75), (8, 0.9), (37, 0.9),
                                      (20, 0.5), (5, 0.3)])
def test_cvar_equals_the_rockafellar_uryasev_minimum(n, level):
    c = np.random.default_rng(n).lognormal(size=n)
    risk = Risk(level)
    ref = rockafellar_uryasev(c, level)
    assert risk.of_values(c) == pytest.approx(ref, rel=1e-13)
    assert float(risk(jnp.asarray(c))) == pytest.approx(ref, rel=1e-13)


def test_cvar_is_the_mean_of_the_worst_and_the_mean_at_its_ends():
    c = np.arange(1.0, 11.0)
    assert Risk(0.8).of_values(c) == pytest.approx(9.5)     # the worst 2 of 10
    assert Risk(0.95).of_values(c) == pytest.approx(10.0)   # less than one scenario: the max
    assert Risk().of_values(c) == pytest.approx(5.5)
    assert Risk(1e-9).of_values(c) == pytest.approx(5.5)


def test_cvar_gradient_weights_the_tail_scenarios():
    """d CVaR / d c_i = (tail weight of c_i) / m, checked against central differences."""
    c = jnp.asarray(np.random.default_rng(0).permutation(np.linspace(1.0, 2.0, 10)))
    risk = Risk(0.75)                                  # m = 2.5: weights 1, 1, 0.5
    g = np.asarray(jax.grad(risk)(c))
    h = 1e-6
    fd = np.array([(float(risk(c.at[i].add(h))) - float(risk(c.at[i].add(-h)))) / (2 * h)
                   for i in range(10)])
    np.testing.assert_allclose(g, fd, atol=1e-8)
    order = np.argsort(-np.asarray(c))
    np.testing.assert_allclose(g[order[:4]], [0.4, 0.4, 0.2, 0.0], atol=1e-12)
    assert np.isfinite(np.asarray(jax.grad(risk)(jnp.ones(10)))).all()   # ties


@pytest.mark.parametrize("text", ["cvar:0", "cvar:1", "cvar:x", "cvar", "var:0.9", "max"])
def test_bad_risk_names_the_rule(text):
    with pytest.raises(ValueError, match="cvar:A"):
        parse_risk(text)


def test_risk_names_round_trip():
    assert parse_risk("mean") == Risk() and parse_risk("cvar:0.9") == Risk(0.9)
    assert parse_risk(Risk(0.9).name) == Risk(0.9) and Risk().name == "mean"
