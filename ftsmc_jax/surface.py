"""Fixed-time sliding surface (8) and reaching law (9) (paper Section 3; docs/model.md §4)."""
from __future__ import annotations

import jax

from ._powers import abs_pow, sig_pow
from ._pytree import pytree_dataclass


@pytree_dataclass
class Gains:
    """Controller gains; fixed-time constraints k > 0, 0 < alpha < 1 < beta.

    k1..k5: (n,) per joint (diagonal matrices in the paper); alpha1, beta1 (surface) and
    alpha2, beta2 (reaching law): () scalars.
    """

    k1: jax.Array
    k2: jax.Array
    k3: jax.Array
    k4: jax.Array
    k5: jax.Array
    alpha1: jax.Array
    beta1: jax.Array
    alpha2: jax.Array
    beta2: jax.Array


def sliding_surface(g: Gains, e, de):
    """Paper (8): ``S = e' + k1 e + k2 sig(e)^a1 + k3 sig(e)^b1``."""
    return de + g.k1 * e + g.k2 * sig_pow(e, g.alpha1) + g.k3 * sig_pow(e, g.beta1)


def reaching_law(g: Gains, S):
    """Paper (9): ``S' = -k4 sig(S)^a2 - k5 sig(S)^b2``."""
    return -g.k4 * sig_pow(S, g.alpha2) - g.k5 * sig_pow(S, g.beta2)


def surface_rate_without_acceleration(g: Gains, e, de):
    """The part of ``S'`` that does not involve ``e''`` (paper (10)):
    ``k1 e' + k2 a1 |e|^(a1-1) e' + k3 b1 |e|^(b1-1) e'``.

    ``|e|^(a1-1)`` is singular at ``e = 0``; :func:`abs_pow` takes it as 0 there (an
    integrable singularity, reached only on a set of measure zero), which keeps value and
    gradient finite for a start exactly on ``e = 0``.
    """
    return (g.k1 * de + g.k2 * g.alpha1 * abs_pow(e, g.alpha1 - 1) * de
            + g.k3 * g.beta1 * abs_pow(e, g.beta1 - 1) * de)


def singular_error_acceleration(g: Gains, e, de):
    """The part of ``v`` (10) that is unbounded where an error component crosses zero:
    ``-k2 a1 |e|^(a1-1) e'``. The rollout's surface chart removes it from the integrated
    variables exactly, so it is kept apart from the rest (see ``closed_loop``)."""
    return -g.k2 * g.alpha1 * abs_pow(e, g.alpha1 - 1) * de


def regular_error_acceleration(g: Gains, e, de, S):
    """``v`` (10) without its singular part:
    ``-k4 sig(S)^a2 - k5 sig(S)^b2 - k1 e' - k3 b1 |e|^(b1-1) e'``."""
    return reaching_law(g, S) - g.k1 * de - g.k3 * g.beta1 * abs_pow(e, g.beta1 - 1) * de


def commanded_error_acceleration(g: Gains, e, de, S):
    """``v``, the ``e''`` that makes (10) equal the reaching law (9):
    ``v = -k4 sig(S)^a2 - k5 sig(S)^b2 - k1 e' - k2 a1 |e|^(a1-1) e' - k3 b1 |e|^(b1-1) e'``.
    """
    return reaching_law(g, S) - surface_rate_without_acceleration(g, e, de)
