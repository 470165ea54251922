"""Fixed-time settling bounds (paper (14), (19), (27); docs/model.md §5).

The paper's bounds are conservative closed forms. The exact least upper bounds are the
phase-time integrals ``T1* = int_0^inf dS / (k4 S^a2 + k5 S^b2)`` (reaching) and
``T2* = int_0^inf de / (k1 e + k2 e^a1 + k3 e^b1)`` (sliding); the exact time of a phase that
starts from a given ``|S(0)|`` or ``|e|`` is the same integral up to that value.

Quadrature: with ``x = exp(u)`` the integrand becomes ``1 / sum_i c_i exp((p_i - 1) u)``, which
is smooth and decays exponentially on both sides; composite Gauss-Legendre on a window that
leaves out less than ``exp(-45)`` of the integral, plus the analytic leading-order tails.
All functions are jax.numpy and differentiable in the gains.
"""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .surface import Gains

_GL_NODES, _GL_WEIGHTS = np.polynomial.legendre.leggauss(8)
_PANELS = 1000
_WINDOW = 45.0


def _power_sum_time(coeffs, powers, upper=None):
    """``int_0^upper dx / sum_i c_i x^p_i`` elementwise over the joints.

    ``coeffs``: list of (n,) arrays; ``powers``: list of scalars, the first the smallest
    (< 1) and the last the largest (> 1); ``upper``: (n,) or None for infinity.
    """
    c_lo, c_hi = coeffs[0], coeffs[-1]
    p_lo, p_hi = powers[0], powers[-1]
    centre = jnp.log(c_lo / c_hi) / (p_hi - p_lo)
    lo = centre - _WINDOW / (1 - p_lo)
    hi = centre + _WINDOW / (p_hi - 1)
    if upper is None:
        top = hi
        upper_tail = jnp.exp(-(p_hi - 1) * hi) / (c_hi * (p_hi - 1))
    else:
        positive = upper > 0
        log_upper = jnp.log(jnp.where(positive, upper, 1.0))
        top = jnp.minimum(jnp.where(positive, log_upper, lo), hi)
        upper_tail = jnp.where(log_upper > hi,
                               (jnp.exp(-(p_hi - 1) * hi) - jnp.exp(-(p_hi - 1) * log_upper))
                               / (c_hi * (p_hi - 1)), 0.0)
        lo = jnp.minimum(lo, top - _WINDOW / (1 - p_lo))
    lower_tail = jnp.exp((1 - p_lo) * lo) / (c_lo * (1 - p_lo))

    dtype = jnp.result_type(lo)
    width = (top - lo) / _PANELS
    left = lo[..., None] + width[..., None] * jnp.arange(_PANELS, dtype=dtype)
    u = left[..., None] + 0.5 * width[..., None, None] * (jnp.asarray(_GL_NODES, dtype) + 1)
    denom = sum(c[..., None, None] * jnp.exp((p - 1) * u) for c, p in zip(coeffs, powers))
    body = 0.5 * width * jnp.sum(jnp.asarray(_GL_WEIGHTS, dtype) / denom, axis=(-1, -2))
    total = body + lower_tail + upper_tail
    if upper is not None:
        total = jnp.where(upper > 0, total, 0.0)
    return total


def paper_reaching_bound(g: Gains):
    """T1 per joint, paper (14) with gamma = 2k: ``1/(k4 (1-a2)) + 1/(k5 (b2-1))``."""
    return 1 / (g.k4 * (1 - g.alpha2)) + 1 / (g.k5 * (g.beta2 - 1))


def paper_sliding_bound(g: Gains):
    """T2 per joint, paper (19): ``1/(k2 (1-a1)) + ln((k1+k3)/k3) / (k1 (b1-1))``."""
    return 1 / (g.k2 * (1 - g.alpha1)) + jnp.log((g.k1 + g.k3) / g.k3) / (g.k1 * (g.beta1 - 1))


def paper_total_bound(g: Gains):
    """T0 = max_i (T1_i + T2_i)."""
    return jnp.max(paper_reaching_bound(g) + paper_sliding_bound(g))


def paper_network_bound(g: Gains, theta):
    """T3 = max_i (T2_i + T4_i) with T4 = T1 / theta, paper (21), (27). theta in (0, 1) is not
    given by the paper (docs/model.md §8.11); its T3 = 0.953 s implies theta ~ 0.548."""
    return jnp.max(paper_sliding_bound(g) + paper_reaching_bound(g) / theta)


def exact_reaching_time(g: Gains, s0=None):
    """``int_0^|S0| dS / (k4 S^a2 + k5 S^b2)`` per joint; ``s0=None`` gives the bound T1*."""
    upper = None if s0 is None else jnp.abs(s0)
    return _power_sum_time([g.k4, g.k5], [g.alpha2, g.beta2], upper)


def exact_sliding_time(g: Gains, e0=None):
    """``int_0^|e0| de / (k1 e + k2 e^a1 + k3 e^b1)`` per joint; ``e0=None`` gives T2*."""
    upper = None if e0 is None else jnp.abs(e0)
    return _power_sum_time([g.k2, g.k1, g.k3], [g.alpha1, 1.0, g.beta1], upper)


def exact_total_bound(g: Gains):
    """max_i (T1*_i + T2*_i)."""
    return jnp.max(exact_reaching_time(g) + exact_sliding_time(g))


def bounds_report(g: Gains, theta) -> dict:
    """All section-5 bounds as plain floats and lists (the ``ftsmc bounds --json`` object)."""
    def listed(x):
        return [float(v) for v in np.asarray(x)]

    t1, t2 = paper_reaching_bound(g), paper_sliding_bound(g)
    return {
        "reaching": {"paper": listed(t1), "exact": listed(exact_reaching_time(g))},
        "sliding": {"paper": listed(t2), "exact": listed(exact_sliding_time(g))},
        "total": {"paper": float(paper_total_bound(g)), "exact": float(exact_total_bound(g))},
        "network": {"theta": float(theta), "T4": listed(t1 / theta),
                    "T3": float(paper_network_bound(g, theta))},
    }
