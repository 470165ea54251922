"""Summary statistics with 95 % confidence intervals for Monte Carlo results (numpy).

* mean: normal approximation, ``mean +- 1.96 std / sqrt(n)``;
* quantile q: distribution-free interval from order statistics, ranks
  ``n q -+ 1.96 sqrt(n q (1 - q))`` (normal approximation of the binomial), clipped to the
  sample; with few samples the upper end of a high quantile is the maximum (and says so by
  being equal to it);
* a rate (e.g. failures): Wilson score interval.
"""
from __future__ import annotations

import math

import numpy as np

Z95 = 1.959963984540054
QUANTILES = (0.5, 0.9, 0.99, 0.999)


def wilson_interval(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return (max(0.0, centre - half), min(1.0, centre + half))


def quantile_interval(sorted_x: np.ndarray, q: float, z: float = Z95) -> tuple[float, float]:
    n = sorted_x.shape[0]
    half = z * math.sqrt(n * q * (1 - q))
    lo = int(max(0, math.floor(n * q - half)))
    hi = int(min(n - 1, math.ceil(n * q + half)))
    return (float(sorted_x[lo]), float(sorted_x[hi]))


def describe(x) -> dict:
    """Mean, std, quantiles and max of the finite values of ``x``, each with its interval;
    ``n`` (finite values used) and ``n_infinite`` (e.g. a time never reached)."""
    x = np.asarray(x, np.float64).ravel()
    finite = np.sort(x[np.isfinite(x)])
    n = int(finite.size)
    out = {"n": n, "n_infinite": int(np.sum(np.isinf(x)))}
    if n == 0:
        return out
    mean = float(np.mean(finite))
    std = float(np.std(finite, ddof=1)) if n > 1 else 0.0
    half = Z95 * std / math.sqrt(n)
    out.update(mean=mean, mean_ci=[mean - half, mean + half], std=std,
               max=float(finite[-1]), min=float(finite[0]))
    for q in QUANTILES:
        value = float(np.quantile(finite, q, method="inverted_cdf"))
        out[f"q{q:g}"] = value
        out[f"q{q:g}_ci"] = list(quantile_interval(finite, q))
    return out


def at_horizon(times, horizon: float):
    """Where a band-exit time is the horizon itself (to 1e-9 relative): the run was still
    outside its band at the end, so its true time is later (a censored value)."""
    return np.asarray(times) >= horizon * (1 - 1e-9)


def describe_censored(x, horizon: float) -> dict:
    """:func:`describe` of times that stop at ``horizon`` (a run still outside its band at the
    end counts at the horizon: its true time is later). Adds ``censored``: how many are, and
    which statistics are therefore only lower bounds (the mean and any at the horizon; a
    quantile below the horizon is exact, since every censored value lies above it)."""
    x = np.asarray(x, np.float64).ravel()
    out = describe(x)
    k = int(np.sum(at_horizon(x, horizon)))
    lower = []
    if k and out["n"]:
        lower = ["mean", "mean_ci"] + [key for key, value in out.items()
                                       if key not in ("n", "n_infinite", "mean", "mean_ci",
                                                      "std")
                                       and at_horizon(np.max(value), horizon)]
    out["censored"] = {"at": float(horizon), "count": k, "lower_bounds": lower}
    return out
