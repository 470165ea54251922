"""How per-scenario costs become one number: the mean, or a tail measure.

A robustness study judges a controller by its tail, so the tuner can minimise the conditional
value at risk ``CVaR_a``: the mean of the worst ``1 - a`` fraction of the per-scenario costs
(``--risk cvar:0.9``: the worst 10 %). It is computed by sorting (Acerbi-Tasche): with ``n``
costs and tail mass ``m = (1 - a) n``, the i-th largest cost gets weight ``min(1, max(0, m -
i))`` (i = 0, 1, ...), and the weighted sum is divided by ``m``. So a fractional tail counts the
boundary scenario in part, and ``a -> 0`` is the mean, ``m <= 1`` the maximum. A sort is
differentiable almost everywhere (the gradient flows to the tail scenarios, weighted), which
is what the gradient method needs; at ties any order gives the same value.

Tail screening. The sort-based gradient is zero for every scenario outside the tail, so the
tuner draws ``screen_size(batch)`` scenarios per step (``batch / (1 - a)``: 80 for cvar:0.9 at
the default batch of 8), ranks them by a forward pass, and differentiates only through the
``batch`` worst (tuning/tuner.py). That is the gradient of CVaR over all the drawn scenarios,
exactly (almost everywhere), at the reverse-pass cost of ``batch``: without it, cvar:0.9 on a
batch of 8 is the batch's worst scenario, an estimate too noisy to tune by (BENCHMARKS.md).
"""
from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np


@dataclasses.dataclass(frozen=True)
class Risk:
    """``level`` None: the mean; otherwise ``CVaR_level``, 0 < level < 1."""

    level: float | None = None

    @property
    def name(self) -> str:
        return "mean" if self.level is None else f"cvar:{self.level:g}"

    def __call__(self, costs):
        """The risk of the per-scenario ``costs`` (last axis), in jnp (differentiable)."""
        if self.level is None:
            return jnp.mean(costs, axis=-1)
        ordered = -jnp.sort(-costs, axis=-1)
        w = _tail_weights(costs.shape[-1], self.level)
        return jnp.sum(ordered * jnp.asarray(w, costs.dtype), axis=-1) / w.sum()

    def screen_size(self, batch: int) -> int:
        """Scenarios to draw so that the tail holds ``batch`` of them: ``floor(batch / (1 -
        a))`` for CVaR_a (never fewer than ``batch``), ``batch`` for the mean. Rounded down so
        that the tail mass ``(1 - a) n`` never exceeds ``batch`` (its weights fit in the
        ``batch`` scenarios differentiated)."""
        if self.level is None:
            return batch
        return max(batch, int(np.floor(batch / (1.0 - self.level) + 1e-9)))

    def tail_weights(self, n: int) -> np.ndarray:
        """The weight of the i-th largest of ``n`` costs (they sum to the tail mass); ones
        for the mean."""
        return np.ones(n) if self.level is None else _tail_weights(n, self.level)

    def of_values(self, costs) -> float:
        """The same in NumPy, for reported costs (float64 whatever the loop's precision)."""
        c = np.asarray(costs, np.float64).ravel()
        if self.level is None:
            return float(np.mean(c))
        w = _tail_weights(c.size, self.level)
        return float(np.sum(np.sort(c)[::-1] * w) / w.sum())


def _tail_weights(n: int, level: float) -> np.ndarray:
    mass = max((1.0 - level) * n, 1e-12)
    return np.clip(mass - np.arange(n), 0.0, 1.0)


def parse_risk(text: str) -> Risk:
    """``"mean"`` or ``"cvar:A"`` (0 < A < 1) -> Risk; ValueError (the rule) otherwise."""
    if text == "mean":
        return Risk()
    kind, _, value = str(text).partition(":")
    try:
        level = float(value) if kind == "cvar" else None
    except ValueError:
        level = None
    if level is None or not 0.0 < level < 1.0:
        raise ValueError(f"expected 'mean' or 'cvar:A' with 0 < A < 1, got {text!r}")
    return Risk(level)
