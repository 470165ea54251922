"""Graded steps at kinks (ftsmc_jax/time_warp.py): one Dormand-Prince step in a warped time
variable, against closed forms.

The quadrature of ``|t - t_k|^a`` over one step that starts from or ends at ``t_k`` is the
term a kink of the loop puts into a step (sig(S)^a2 of (9) at S = 0, a2 = 0.5 for the paper;
sig(e)^a1 at an error crossing, a1 = 0.8): its exact value is ``h^(1+a) / (1 + a)``.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ftsmc_jax.embedded_pairs import DOPRI5
from ftsmc_jax.time_warp import TimeWarp, hermite

T_KINK, H = 0.3, 0.01
MODES = {"plain": (False, False), "from": (True, False), "to": (False, True),
         "both": (True, True)}


def warp(mode):
    start, end = MODES[mode]
    return TimeWarp.of(jnp.asarray(start), jnp.asarray(end), jnp.float64)


def hoelder_step(a, kink_at, mode):
    """(error, estimate) of one step of ``y' = |t - t_k|^a`` from 0, the kink at the step's
    start or end."""
    rhs = lambda t, y: (jnp.abs(t - T_KINK) ** a * jnp.ones_like(y), None)  # noqa: E731
    t0 = T_KINK if kink_at == "start" else T_KINK - H
    y0 = jnp.zeros(1)
    r = DOPRI5.step(rhs, t0, y0, H, rhs(t0, y0)[0], warp(mode))
    exact = H ** (1 + a) / (1 + a)
    return abs(float(r.y1[0]) - exact), abs(float(r.error[0]))


@pytest.mark.parametrize("kink_at,mode", [("start", "from"), ("end", "to")])
def test_a_graded_step_integrates_the_square_root_kink_exactly(kink_at, mode):
    """a = 0.5: in u the term becomes 2u^2 h^1.5, a polynomial the pair integrates exactly;
    the plain step errs by ~1e-2 h^1.5 there, with an estimate 6-37x too small."""
    plain_err, plain_est = hoelder_step(0.5, kink_at, "plain")
    err, est = hoelder_step(0.5, kink_at, mode)
    scale = H ** 1.5
    assert plain_err > 1e-2 * scale and plain_est < plain_err / 5
    assert err < 1e-13 * scale and est < 1e-13 * scale


@pytest.mark.parametrize("a", [0.3, 0.8])
@pytest.mark.parametrize("kink_at,mode", [("start", "from"), ("end", "to")])
def test_a_graded_step_cuts_other_hoelder_errors_and_its_estimate_sees_them(a, kink_at, mode):
    """Other exponents (a tuned alpha2; a1 = 0.8): the error falls >= 10x, and the estimate
    misses it by less than half as much as the plain step's (5-48x) and by at most 11x."""
    plain_err, plain_est = hoelder_step(a, kink_at, "plain")
    err, est = hoelder_step(a, kink_at, mode)
    assert err < plain_err / 10
    assert err / est < (plain_err / plain_est) / 2 and est > err / 11


def test_the_plain_warp_is_the_plain_step_bit_for_bit():
    """P(u) = u has exact coefficients: the same stages, the same rounding."""
    def rhs(t, y):
        return jnp.stack([y[1], -jnp.sin(y[0]) + jnp.cos(3 * t)]), None
    y0 = jnp.array([0.4, -0.2])
    t0, h = 0.7, 0.05
    k1 = rhs(t0, y0)[0]
    a = jax.jit(lambda: DOPRI5.step(rhs, t0, y0, h, k1))()
    b = jax.jit(lambda: DOPRI5.step(rhs, t0, y0, h, k1, warp("plain")))()
    for u, v in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(u, v)


@pytest.mark.parametrize("mode", list(MODES))
def test_each_map_is_onto_the_step_and_a_graded_step_of_a_smooth_ode_is_accurate(mode):
    """P(0) = 0, P(1) = 1, P increasing; a step of y' = cos t ends within h^3/10 (the graded
    steps' order is lower on a smooth ODE), the Hermite interpolant that samples a graded
    step within its end's error plus its own 4th order's; ``k_end`` is the rate in t at the
    end (the next step's first stage)."""
    w = warp(mode)
    u = jnp.linspace(0.0, 1.0, 41)
    assert float(w.at(0.0)) == 0.0 and float(w.at(1.0)) == 1.0
    assert np.all(np.diff(np.asarray(w.at(u))) > 0)
    rhs = lambda t, y: (jnp.cos(t) * jnp.ones_like(y), None)  # noqa: E731
    t0, h = 0.2, 0.02
    y0 = jnp.array([np.sin(t0)])
    r = DOPRI5.step(rhs, t0, y0, h, rhs(t0, y0)[0], w)
    end_error = abs(float(r.y1[0]) - np.sin(t0 + h))
    assert end_error < h ** 3 / 10
    np.testing.assert_allclose(r.k_end, [np.cos(t0 + h)], rtol=0, atol=0)
    for th in (0.1, 0.37, 0.8):
        yd = hermite(y0, r.y1, rhs(t0, y0)[0], r.k_end, h, th)
        assert abs(float(yd[0]) - np.sin(t0 + th * h)) < end_error + h ** 4 / 100 + 1e-16
