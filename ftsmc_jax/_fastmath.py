"""Vectorisable ``sin``/``cos``, ``exp``, ``log`` and powers, written in plain ``jax.numpy``.

Why: XLA on CPU lowers ``sin`` and ``cos`` to scalar libm calls, one element at a time
(measured in this project: ~26.6 ns per element for ``sin`` + ``cos`` in float64), while the
same arithmetic written as jnp polynomials compiles to SIMD loops. Per element, float64, in
cache, one core (float32 in brackets): ``sincos`` 2.2 ns vs 19.5 for ``jnp.sin`` +
``jnp.cos`` (1.3 vs 7.8); ``log`` 0.9 vs 3.5 (0.45 vs 0.45); ``exp`` 1.0 vs 1.1, no gain but
more accurate (0.45 vs 0.35); ``pow`` 2.3 vs 11 for ``x**a`` (1.2 vs 5.2), each further
exponent of :func:`powers` ~1.4. Everything is range reduction, a polynomial and a few bit
operations (``bitcast_convert_type``); coefficients are picked statically from ``x.dtype``
(float32 or float64; integers become the default float, other floats float32). Every public
function has a ``custom_jvp``: derivatives are the analytic ones, to any order.

Accuracy against numpy (long double for float64), measured on 2e6 points each by
``tests/test_fastmath.py``'s recipes, float64 / float32:

* ``sincos``: 0.79 / 0.84 ulp for ``|x| <= SINCOS_LIMIT`` = 1e9 / 1e5, next to multiples of
  pi/2 included (every one of them for float32). The reduction is exact up to 1.69e9 /
  1.03e5 (k < 2**30 / 2**16); past the limit the result is NaN, not quiet garbage (a
  ``jnp.where`` fallback to ``jnp.sin`` would cost the libm call everywhere). The
  simulator's arguments (joint angles, ``t/2``, ``w t`` with t <= 1e4 s) stay far below.
* ``exp``: 0.85 / 0.86 ulp; ``log``: 0.90 / 0.85 ulp.
* ``pow``/``powers``: 1.40 / 1.42 ulp (bases in [0, 1e3] and [1e-30, 1e3], exponents in
  (0, 6)), from a double-length ``log`` and ``a log x``: ``exp(a * log(x))`` is off by
  up to ``|a log x|`` ulp (52 ulp for these inputs).

Special values: NaN gives NaN; ``sincos(+-inf)`` is NaN, ``exp(inf) = inf``, ``exp(-inf) =
0``, ``log(0) = -inf``, ``log(x < 0) = NaN``, ``log(inf) = inf``, signed zeros as numpy.
Deliberate differences: ``pow(0, a) = 0`` for every ``a`` (the convention of
:mod:`._powers`; numpy gives 1 or inf for ``a <= 0``); NaN or infinite ``a`` gives NaN
(numpy: ``1**nan = 1``). XLA on CPU flushes subnormals to zero, so a subnormal input acts as
0 and a subnormal result is 0, as for ``jnp.exp``/``jnp.log``.
"""
from __future__ import annotations

import math
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from ._fusion import materialize, traced_once

# pi/2 = sum of parts; all but the last have <= 23 (float64) / 8 (float32) significant bits,
# so k * part is exact for k < 2**30 (2**16): Cody-Waite reduction. 5 (6) parts carry ~150
# (~73) bits of pi/2, which the floats closest to multiples of pi/2 need: with one part fewer
# 45.553093477052 (6e-19 from 29 pi/2) is off by 380 ulp, float32 ones by 3.5 ulp.
_F64 = SimpleNamespace(
    itype=jnp.int64, mant=52, bias=1023, limit=1e9,
    pio2=(1.570796251296997, 7.549789415861596e-08, 5.390302529957765e-15,
          3.2820031633724233e-22, 3.7950107727212256e-29),
    # fdlibm kernels on [-pi/4, pi/4]: sin r = r + r z S(z), cos r = 1 - z/2 + z^2 C(z)
    sin=(-1.66666666666666324348e-01, 8.33333333332248946124e-03, -1.98412698298579493134e-04,
         2.75573137070700676789e-06, -2.50507602534068634195e-08, 1.58969099521155010221e-10),
    cos=(4.16666666666666019037e-02, -1.38888888888741095749e-03, 2.48015872894767294178e-05,
         -2.75573143513906633035e-07, 2.08757232129817482790e-09, -1.13596475577881948265e-11),
    ln2=(6.93147180369123816490e-01, 1.90821492927058770002e-10),  # hi has 32 bits: k * hi exact
    # e^r = 1 + r + r^2 Q(r) on |r| <= ln2/2: Taylor to r^13 (truncation < 0.05 ulp)
    exp=tuple(1 / float(np.prod(np.arange(1, n + 1))) for n in range(2, 14)),
    exp_clip=(-746.0, 710.0),
    # fdlibm log: log(m) = f - f^2/2 + s (f^2/2 + z R(z)), s = f / (2 + f), z = s^2
    log=(6.666666666666735130e-01, 3.999999999940941908e-01, 2.857142874366239149e-01,
         2.222219843214978396e-01, 1.818357216161805012e-01, 1.531383769920937332e-01,
         1.479819860511658591e-01),
    split=27,  # bits cleared to split a double into 26 + 27 bit halves
)
_F32 = SimpleNamespace(
    itype=jnp.int32, mant=23, bias=127, limit=1e5,
    pio2=(1.5703125, 4.825592041015625e-04, 1.2665987014770508e-06, 9.89530235528946e-10,
          2.5579538487363607e-12, 5.390302953474238e-15),
    sin=(-1.6666654611e-1, 8.3321608736e-3, -1.9515295891e-4),  # Cephes sinf/cosf
    cos=(4.166664568298827e-2, -1.388731625493765e-3, 2.443315711809948e-5),
    ln2=(0.693359375, -2.12194440e-4),
    exp=(5.0000001201e-1, 1.6666665459e-1, 4.1665795894e-2, 8.3334519073e-3,
         1.3981999507e-3, 1.9875691500e-4),  # Cephes expf
    exp_clip=(-104.0, 89.0),
    # Cephes logf: log(1 + f) = f - f^2/2 + f^3 P(f), no division (slow next to 9 FMAs)
    log=(3.3333331174e-1, -2.4999993993e-1, 2.0000714765e-1, -1.6668057665e-1, 1.4249322787e-1,
         -1.2420140846e-1, 1.1676998740e-1, -1.1514610310e-1, 7.0376836292e-2),
    split=12,
)
SINCOS_LIMIT = {np.dtype(np.float64): _F64.limit, np.dtype(np.float32): _F32.limit}


def _c(x):
    return _F64 if x.dtype == np.float64 else _F32


def _as_float(x):
    x = jnp.asarray(x)
    if x.dtype in (np.float32, np.float64):
        return x
    return x.astype(jnp.float32 if jnp.issubdtype(x.dtype, jnp.floating) else float)


def _poly(z, coeffs):
    acc = coeffs[-1]
    for c in reversed(coeffs[:-1]):
        acc = acc * z + c
    return acc


def _bits(x, c):
    return lax.bitcast_convert_type(x, c.itype)


def _magic(c):
    """1.5 * 2**mant: ``k + M`` holds the integer-valued float ``k`` in its low bits, read
    with a bitcast (AVX2 cannot vectorise float64 <-> int64 conversions). ``(x + M) - M`` as
    a rounding is no good: XLA folds it back to ``x``."""
    return np.asarray(1.5 * 2.0 ** c.mant, np.float64 if c is _F64 else np.float32)


@traced_once
def _sincos(x):
    c = _c(x)
    ax = jnp.abs(x)  # reduce |x| (k >= 0 keeps sin(-0) = -0), restore the sign at the end
    k = jnp.round(ax * (2 / np.pi))
    # r = hi + lo: the first step is exact, the rounding error of each later one is kept
    hi, lo = ax - k * c.pio2[0], 0
    for part in c.pio2[1:]:
        hi, e = _two_sum(hi, -k * part)
        lo = lo + e
    r, lo = _two_sum(hi, lo)
    q = _bits(k + _magic(c), c) & 3  # quadrant: k mod 4
    z = r * r
    # sin(r + lo) = sin r + lo cos r, cos(r + lo) = cos r - lo sin r, to first order in lo
    s = r + (r * z * _poly(z, c.sin) + lo * (1 - 0.5 * z))
    hz = 0.5 * z
    w = 1 - hz
    co = w + (((1 - w) - hz) + (z * z * _poly(z, c.cos) - r * lo))  # w's rounding error back
    odd = (q & 1) == 1
    sin_v, cos_v = jnp.where(odd, co, s), jnp.where(odd, s, co)
    sin_v = jnp.where(((q & 2) != 0) ^ jnp.signbit(x), -sin_v, sin_v)
    cos_v = jnp.where(((q + 1) & 2) != 0, -cos_v, cos_v)
    # beyond the limit k * part is no longer exact: NaN (one compare and select) not garbage
    big = ax > c.limit
    return jnp.where(big, jnp.nan, sin_v), jnp.where(big, jnp.nan, cos_v)


def _two_to(n, c, dtype):
    return lax.bitcast_convert_type((n + c.bias) << c.mant, dtype)


def _exp_dd(hi, lo):
    """e^(hi + lo), ``lo`` a small correction to ``hi``; clipping maps +-inf to overflow/0."""
    c = _c(hi)
    hi = jnp.clip(hi, *c.exp_clip)
    k = jnp.round(hi * (1 / math.log(2)))
    a, b = hi - k * c.ln2[0], k * c.ln2[1] - lo  # a is exact
    r = a - b
    p = 1 + (r + (r * r * _poly(r, c.exp) + ((a - r) - b)))  # r's rounding error added back
    n = _bits(k + _magic(c), c) - _bits(_magic(c), c)
    n1 = n >> 1  # 2^n in two factors: n = 1024 (e^709.5) and n < -1022 stay representable
    return p * _two_to(n1, c, hi.dtype) * _two_to(n - n1, c, hi.dtype)


def _two_sum(a, b):
    """s + e = a + b exactly (Knuth), whatever the magnitudes."""
    s = a + b
    bb = s - a
    return s, (a - (s - bb)) + (b - bb)


def _log_kernel(x):
    """``(k, f, c)`` with ``log x = k ln2 + f + c`` for finite x > 0 (garbage elsewhere);
    ``k ln2_hi`` and ``f`` are exact, ``c`` is small (|c| < 0.09)."""
    cs, dt = _c(x), x.dtype
    sqrt_half = _bits(np.asarray(np.sqrt(0.5), dt), cs)
    one = _bits(np.asarray(1, dt), cs)
    bits = _bits(x, cs) + (one - sqrt_half)  # mantissa >= sqrt 2 carries into the exponent
    e = (bits >> cs.mant) - cs.bias
    m = lax.bitcast_convert_type((bits & ((1 << cs.mant) - 1)) + sqrt_half, dt)  # [.707, 1.414)
    magic = _magic(cs)
    k = lax.bitcast_convert_type(e + _bits(magic, cs), dt) - magic  # float(e), vectorised
    f = m - 1
    hfsq = 0.5 * f * f
    if cs is _F32:
        return k, f, f * f * f * _poly(f, cs.log) - hfsq
    s = f * (1 / (2 + f))  # not f / (2 + f): XLA would not fuse a divide with two users
    z = s * s
    return k, f, s * (hfsq + z * _poly(z, cs.log)) - hfsq


def _log_dd(x):
    """log x = y + tail, double length, for finite x > 0."""
    k, f, c = _log_kernel(x)
    ln2 = _c(x).ln2
    h, t = _two_sum(k * ln2[0], f)
    lo = (c + k * ln2[1]) + t
    y = h + lo  # renormalise (|h| > |lo|)
    return y, (h - y) + lo


def _hi_half(v, c):
    return lax.bitcast_convert_type(_bits(v, c) & -(1 << c.split), v.dtype)


def _mul_dd(a, h, l, c):
    """a * (h + l) as hi + lo: Dekker's exact product, halves split by masking bits (safe
    under the FMA contraction XLA does, unlike Veltkamp's split)."""
    p = a * h
    ah, hh = _hi_half(a, c), _hi_half(h, c)
    al, hl = a - ah, h - hh
    err = ((ah * hh - p) + ah * hl + al * hh) + al * hl
    return p, err + a * l


@traced_once
def _powers_impl(x, exps):
    c = _c(x)
    ok = (x > 0) & (x < jnp.inf)
    h, l = _log_dd(jnp.where(ok, x, 1))
    ys = []
    for a in exps:
        y = _exp_dd(*_mul_dd(a, h, l, c))
        at_inf = jnp.where(a > 0, jnp.inf, jnp.where(a < 0, 0, 1))
        special = jnp.where(x == 0, 0, jnp.where(x == jnp.inf, at_inf, jnp.nan))
        ys.append(jnp.where(ok, y, special).astype(x.dtype))
    return tuple(ys)


@jax.custom_jvp
def _sincos_p(x):
    return _sincos(x)


@_sincos_p.defjvp
def _sincos_jvp(primals, tangents):
    (x,), (t,) = primals, tangents
    # the custom rules again: higher derivatives exact too; stored once when values are
    # (``_fusion``), or the primal and each tangent would recompute the polynomial
    sc = materialize(jnp.stack(_sincos_p(x)))
    s, c = sc[0], sc[1]
    return (s, c), (c * t, -s * t)


@jax.custom_jvp
def _exp_p(x):
    return _exp_dd(x, jnp.zeros_like(x))


@_exp_p.defjvp
def _exp_jvp(primals, tangents):
    y = _exp_p(primals[0])
    return y, y * tangents[0]


@jax.custom_jvp
def _log_p(x):
    k, f, c = _log_kernel(x)
    ln2 = _c(x).ln2
    y = k * ln2[0] + (f + (c + k * ln2[1]))  # small terms first: < 1 ulp, as fdlibm
    special = jnp.where(x == 0, -jnp.inf, jnp.where(x > 0, x, jnp.nan))  # inf, NaN, x < 0
    return jnp.where((x > 0) & (x < jnp.inf), y, special)


@_log_p.defjvp
def _log_jvp(primals, tangents):
    (x,), (t,) = primals, tangents
    return _log_p(x), t / x


@jax.custom_jvp
def _powers_p(x, exps):
    return _powers_impl(x, exps)


@_powers_p.defjvp
def _powers_jvp(primals, tangents):
    (x, exps), (tx, texps) = primals, tangents
    ys = _powers_p(x, exps)
    ok = (x > 0) & (x < jnp.inf)
    safe = jnp.where(ok, x, 1)
    logx = _log_p(safe)
    # d/dx = a x^(a-1) = a y / x, d/da = y log x; both 0 at x = 0, as in _powers.abs_pow
    dys = tuple(jnp.where(ok, a * (y / safe) * tx + y * logx * ta, 0).astype(x.dtype)
                for y, a, ta in zip(ys, exps, texps))
    return ys, dys


def sincos(x):
    """``(sin x, cos x)``; NaN for ``|x| > SINCOS_LIMIT`` (1e9 float64, 1e5 float32)."""
    return _sincos_p(_as_float(x))


def exp(x):
    """``e**x``: inf past 709.78 (88.72 float32), 0 below -708.4 (-87.3, subnormals flush)."""
    return _exp_p(_as_float(x))


def log(x):
    """Natural logarithm: -inf at 0, NaN below 0 and for NaN, inf at inf."""
    return _log_p(_as_float(x))


def powers(x, exponents):
    """``tuple(x**a for a in exponents)`` for ``x >= 0``, sharing one ``log x``; 0 at
    ``x = 0`` with zero derivatives there. Results (and exponents) take ``x``'s dtype."""
    x = _as_float(x)
    return _powers_p(x, tuple(jnp.asarray(a).astype(x.dtype) for a in exponents))


def pow(x, a):  # noqa: A001 - the name mirrors math.pow
    """``x**a`` for ``x >= 0``, see :func:`powers`."""
    return powers(x, (a,))[0]
