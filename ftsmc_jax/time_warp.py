"""Graded steps at the loop's kinks: one step of an explicit pair taken in a warped time
variable (docs/model.md §6, "Graded steps at kinks").

Where a component of S crosses zero, sig(S)^a2 of (9) behaves like ``|t - t_k|^a2`` on either
side of the crossing: continuous, but with an unbounded rate. A Runge-Kutta step that ends at
such a point or starts from it integrates a term ``c |t - t_k|^a`` with a quadrature made for
polynomials. Its error is then ``~ h^(1 + a)`` with a constant set by the tableau, and the
embedded estimate misses it by a factor that depends on which end the kink is at
(Dormand-Prince, a = 0.5: 5.8x at the step's end, 37x at its start).

The step is therefore taken in ``u`` in [0, 1] with ``t = t0 + h P(u)``, a polynomial map
with ``P(0) = 0``, ``P(1) = 1`` whose rate vanishes at the kink's end:

* from a kink: ``P = u^2``, so ``|t - t0|^a dt = h^(1+a) u^(2a) 2u du``: for a = 0.5 the
  integrand is ``2 u^2``, a polynomial the pair integrates exactly;
* to a kink: ``P = 2u - u^2`` (the mirror image);
* both: ``P = 3u^2 - 2u^3``;
* neither: ``P = u``, the ordinary step (bit for bit: every coefficient is exact).

The pair sees ``dy/du = h P'(u) f(t0 + h P(u), y)``, which is as smooth as ``f`` away from the
kink and, at the kink, has the Hoelder term raised to ``u^(2a + 1)``. Measured on the
quadrature of the term (``|t - t_k|^a`` over one step, closed forms from the tableau): for a
= 0.5 the error is zero to rounding; for a = 0.8 (sig(e)^a1 at an error crossing) it falls
13-20x and the estimate misses it by 1.2-2.8x instead of 5-26x; for a = 0.3, 40-50x and
3-10x instead of 6-48x. The price: in u the smooth part of ``f`` is no longer a polynomial of
the pair's order: a graded step's local error there is O(h^3), O(h^2) with a kink at both
ends, instead of O(h^6). Its estimate follows that and the step controller shortens the step,
which matters little on the few steps that touch a kink. For the same reason the pair's own
interpolant, in u, loses its order on a graded step;
a sample inside one comes from the cubic Hermite interpolant in t (:func:`hermite`) instead.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp


class TimeWarp(NamedTuple):
    """``P(u) = a u + b u^2 + c u^3`` on one step, per trajectory (traced scalars);
    ``start``/``end``: whether the step starts from / ends at a kink."""

    a: jnp.ndarray
    b: jnp.ndarray
    c: jnp.ndarray
    start: jnp.ndarray
    end: jnp.ndarray

    @staticmethod
    def of(start, end, dtype) -> "TimeWarp":
        """The map of a step that starts from a kink (``start``), ends at one (``end``),
        both or neither (booleans, traced)."""
        both = start & end
        one = jnp.ones((), dtype)
        zero = jnp.zeros((), dtype)
        a = jnp.where(start, zero, jnp.where(end, 2 * one, one))
        b = jnp.where(both, 3 * one, jnp.where(start, one, jnp.where(end, -one, zero)))
        c = jnp.where(both, -2 * one, zero)
        return TimeWarp(a, b, c, start, end)

    @property
    def graded(self):
        """Whether the step is graded (starts from or ends at a kink)."""
        return self.start | self.end

    def at(self, u):
        """``P(u)``: the stage's place in the step as a fraction of ``h``."""
        return u * (self.a + u * (self.b + u * self.c))

    def rate(self, u):
        """``P'(u)``."""
        return self.a + u * (2 * self.b + 3 * self.c * u)


def hermite(y0, y1, f0, f1, h, theta):
    """The cubic Hermite interpolant in t of a step (values ``y0``, ``y1`` and rates ``f0``,
    ``f1`` at its ends, pytrees) at ``t0 + theta h``: the dense output of a graded step."""
    h00 = (1 + 2 * theta) * (1 - theta) ** 2
    h10 = theta * (1 - theta) ** 2
    h01 = theta ** 2 * (3 - 2 * theta)
    h11 = theta ** 2 * (theta - 1)
    return jax.tree_util.tree_map(
        lambda a, b, da, db: h00 * a + h01 * b + h * (h10 * da + h11 * db), y0, y1, f0, f1)
