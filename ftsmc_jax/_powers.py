"""Fractional powers that are safe at zero, in value and in gradient.

``|x|**a`` has an infinite (a < 1) or undefined derivative at ``x = 0`` and ``log(0)``
poisons reverse mode with ``0 * inf = nan`` even when the value is masked afterwards. The
double-where form feeds the power a harmless ``1`` where ``x == 0`` and then selects ``0``,
so both the value and every derivative (with respect to ``x`` and to ``a``) are finite.
"""
from __future__ import annotations

import jax.numpy as jnp


def abs_pow(x, a):
    """``|x|**a`` elementwise, defined as 0 at ``x = 0`` (also for ``a <= 0``).

    The value 0 at the origin for negative exponents is the convention that keeps the
    surface derivative ``a |e|^(a-1) e'`` finite when a trajectory starts exactly on
    ``e = 0``; the singularity is integrable, so the trajectory is unaffected.
    """
    zero = x == 0
    safe = jnp.where(zero, jnp.ones_like(x), jnp.abs(x))
    return jnp.where(zero, jnp.zeros_like(x), jnp.exp(a * jnp.log(safe)))


def sig_pow(x, a):
    """``sig(x)^a = sign(x) |x|^a`` elementwise, with finite gradients at 0."""
    return jnp.sign(x) * abs_pow(x, a)
