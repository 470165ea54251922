"""Feasible-by-construction gains: unconstrained parameters -> FTSMC gains that satisfy the
fixed-time conditions (k > 0, 0 < alpha < 1, beta > 1) and, optionally, a settling-time
budget, at every iterate.

* ``k = K_FLOOR + k0 exp(u)``: positive, and scaled by the starting gains ``k0``;
* ``alpha = m + (1 - 2 m) sigmoid(u)``: inside ``(m, 1 - m)``, margin ``m = ALPHA_MARGIN``;
* ``beta = 1 + BETA_FLOOR + (beta0 - 1) exp(u)``: above 1 by at least the floor.

Logarithmic in k and ``beta - 1`` so that a step of the same size in ``u`` changes a gain by the
same *factor*, up or down, wherever it is: the answers CMA-ES finds lie up to a factor 10-60
from the start in some gains (without the torque limit k x10-25 and ``beta - 1`` / 20), which
Adam's steps of ~``lr`` in ``u`` reach in ``log(factor) / lr`` steps. The first version's
``k0 softplus(u)`` is additive above the start (k grows by at most ~``k0 lr`` a step); the
two maps against CMA-ES at equal wall time are measured in BENCHMARKS.md ("Where the
gradient's limits are"). ``PARAMETRIZATION`` names the map in a run's manifest, so that a run
written with another is not resumed with this one.

The random-search baseline draws its candidates with ``perturbed_gains`` under the same
margins (its own map around the start, kept as it was so that its results do not change).

Budget (``enforce_budget``): the per-joint bound ``T_i = T1_i + T2_i`` (paper (14) + (19), or
the exact integrals T1* + T2*) scales as ``1 / c`` when all five gains of joint ``i`` scale by
``c`` (every term of both formulas is ``1/k``-homogeneous; the log term of (19) depends only on
``k1/k3``). Scaling joint ``i`` by ``c_i = max(1, T_i / budget)`` therefore lands exactly on
the budget when it is exceeded and changes nothing otherwise.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from ftsmc_jax._pytree import pytree_dataclass
from ftsmc_jax.bounds import (exact_reaching_time, exact_sliding_time, paper_reaching_bound,
                              paper_sliding_bound)
from ftsmc_jax.surface import Gains

K_FLOOR = 1e-3
#: the map's name, kept in a tuning run's manifest (tuning/study.py)
PARAMETRIZATION = "log-k"
ALPHA_MARGIN = 0.02
BETA_FLOOR = 0.02
K_NAMES = ("k1", "k2", "k3", "k4", "k5")
EXPONENTS = ("alpha1", "beta1", "alpha2", "beta2")


@pytree_dataclass
class RawGains:
    """Unconstrained parameters, one per gain component (same shapes as ``Gains``)."""

    k1: jax.Array
    k2: jax.Array
    k3: jax.Array
    k4: jax.Array
    k5: jax.Array
    alpha1: jax.Array
    beta1: jax.Array
    alpha2: jax.Array
    beta2: jax.Array


def _logit(p):
    return jnp.log(p) - jnp.log1p(-p)


def _alpha_in_margins(z):
    """An exponent inside ``(m, 1 - m)``, ``m = ALPHA_MARGIN``, from any real ``z``."""
    return ALPHA_MARGIN + (1 - 2 * ALPHA_MARGIN) * jax.nn.sigmoid(z)


def _alpha_margin_fraction(alpha):
    """Where ``alpha`` lies in ``(m, 1 - m)``, as a fraction in (0, 1)."""
    return (alpha - ALPHA_MARGIN) / (1 - 2 * ALPHA_MARGIN)


class Parametrization:
    """The map ``RawGains -> Gains`` around reference gains ``g0`` (the start)."""

    def __init__(self, g0: Gains):
        self.g0 = g0

    def gains(self, u: RawGains) -> Gains:
        g0 = self.g0
        ks = {k: K_FLOOR + getattr(g0, k) * jnp.exp(getattr(u, k)) for k in K_NAMES}
        return Gains(**ks,
                     alpha1=_alpha_in_margins(u.alpha1),
                     alpha2=_alpha_in_margins(u.alpha2),
                     beta1=1 + BETA_FLOOR + (g0.beta1 - 1) * jnp.exp(u.beta1),
                     beta2=1 + BETA_FLOOR + (g0.beta2 - 1) * jnp.exp(u.beta2))

    def raw(self, g: Gains) -> RawGains:
        """The inverse: the parameters of gains ``g`` (which must be feasible)."""
        g0 = self.g0
        ks = {k: jnp.log((getattr(g, k) - K_FLOOR) / getattr(g0, k)) for k in K_NAMES}
        return RawGains(**ks,
                        alpha1=_logit(_alpha_margin_fraction(g.alpha1)),
                        alpha2=_logit(_alpha_margin_fraction(g.alpha2)),
                        beta1=jnp.log((g.beta1 - 1 - BETA_FLOOR) / (g0.beta1 - 1)),
                        beta2=jnp.log((g.beta2 - 1 - BETA_FLOOR) / (g0.beta2 - 1)))


def perturbed_gains(g0: Gains, eps: RawGains) -> Gains:
    """The random-search candidate ``eps`` (one standard normal per gain component) around
    ``g0``: k and ``beta - 1`` scaled by ``exp(eps)`` (beta kept ``BETA_FLOOR`` above 1),
    alpha moved by ``eps`` in the logit of its place inside the margins.

    Not ``Parametrization.gains`` at shifted parameters: k here is ``k0 exp(eps)`` without the
    floor, ``beta - 1`` is floored by a maximum, not shifted, and the logit here is written
    ``log(p / (1 - p))``, which differs from ``_logit`` in the last bit for alpha = 0.8; both
    are kept so that the baseline's candidates stay what they were."""
    new = {k: getattr(g0, k) * jnp.exp(getattr(eps, k)) for k in K_NAMES}
    for a in ("alpha1", "alpha2"):
        p = _alpha_margin_fraction(getattr(g0, a))
        new[a] = _alpha_in_margins(jnp.log(p / (1 - p)) + getattr(eps, a))
    for b in ("beta1", "beta2"):
        new[b] = 1 + jnp.maximum(BETA_FLOOR, (getattr(g0, b) - 1) * jnp.exp(getattr(eps, b)))
    return g0.replace(**new)


def joint_bound(g: Gains, kind: str = "paper"):
    """Per-joint settling-time bound ``T1_i + T2_i`` (s): the paper's formulas or the exact
    integrals."""
    if kind == "paper":
        return paper_reaching_bound(g) + paper_sliding_bound(g)
    if kind == "exact":
        return exact_reaching_time(g) + exact_sliding_time(g)
    raise ValueError(f"bound kind {kind!r}: expected 'paper' or 'exact'")


def enforce_budget(g: Gains, budget, kind: str = "paper") -> Gains:
    """Scale each joint's k1..k5 so that its bound is at most ``budget`` (see module doc)."""
    c = jnp.maximum(1.0, joint_bound(g, kind) / budget)
    return g.replace(**{k: getattr(g, k) * c for k in K_NAMES})


def feasible_gains(param: Parametrization, u: RawGains, budget=None, kind="paper") -> Gains:
    g = param.gains(u)
    return g if budget is None else enforce_budget(g, budget, kind)


def gain_columns(g: Gains) -> dict:
    """``{"k1_1": ..., "k1_2": ..., ..., "alpha1": ..., "beta2": ...}`` as floats."""
    cols = {}
    for k in K_NAMES:
        for j, v in enumerate(jnp.ravel(getattr(g, k))):
            cols[f"{k}_{j + 1}"] = float(v)
    for k in EXPONENTS:
        cols[k] = float(getattr(g, k))
    return cols


def gains_from_columns(cols: dict, like: Gains) -> Gains:
    """The inverse of ``gain_columns`` (a history row back to ``Gains``, shaped and typed like
    ``like``): exact, the columns are the float64 values themselves."""
    dtype = like.k1.dtype
    ks = {k: jnp.asarray([cols[f"{k}_{j + 1}"] for j in range(jnp.size(getattr(like, k)))],
                         dtype).reshape(jnp.shape(getattr(like, k))) for k in K_NAMES}
    return like.replace(**ks, **{k: jnp.asarray(cols[k], dtype).reshape(jnp.shape(getattr(
        like, k))) for k in EXPONENTS})
