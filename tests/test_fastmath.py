"""The vectorised elementary functions of ``ftsmc_jax._fastmath``: accuracy in ulp against
numpy (long double references for float64, float64 ones for float32), special values,
derivatives (analytic, central differences, second order), jit/vmap/dtypes, and the compiled
program (no ``sine``/``cosine`` instructions, i.e. no scalar libm calls).

Measured maxima (2e6 points each, float64 / float32): sincos 0.79 / 0.84 ulp (also for |x|
up to the limits and next to multiples of pi/2), exp 0.85 / 0.86, log 0.90 / 0.85, pow
1.40 / 1.42. The bounds (1 ulp, 2 for pow) leave a little room and fail for the shortcuts
tried: a Cody-Waite chain that drops the rounding errors (1.4 to 2.2 ulp), one pi/2 part
fewer (3.5 ulp next to k pi/2 in float32, 380 at the hardest float64 case), exp(a * log x)
for pow (52 ulp), a log not renormalised before pow, exp's Taylor series cut at r**11.
"""
import re
from fractions import Fraction

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ftsmc_jax import _fastmath as fm
from ftsmc_jax._powers import abs_pow

F64, F32 = np.float64, np.float32
N = 1 << 16
PIO2 = Fraction("1.5707963267948966192313216916397514420985846996875529104874722961539082")
LD = np.longdouble
needs_long_double = pytest.mark.skipif(np.finfo(LD).nmant < 63,
                                       reason="float64 references need an extended long double")

sincos, exp, log, pow_ = (jax.jit(f) for f in (fm.sincos, fm.exp, fm.log, fm.pow))


def ref_dtype(dtype):
    return LD if dtype == F64 else F64


def max_ulp(y, ref, dtype):
    """Largest |y - ref| in units of the spacing of ref rounded to ``dtype``."""
    y, ref = np.asarray(y), np.asarray(ref)
    assert y.dtype == dtype
    rt = ref_dtype(dtype)
    spacing = np.spacing(np.abs(ref.astype(dtype))).astype(rt)
    return float(np.max(np.abs(y.astype(rt) - ref.astype(rt)) / spacing))


def check_sincos(x, dtype, bound=1.0):
    x = np.asarray(x, dtype)
    s, c = sincos(x)
    xr = x.astype(ref_dtype(dtype))
    assert max_ulp(s, np.sin(xr), dtype) <= bound
    assert max_ulp(c, np.cos(xr), dtype) <= bound


def rng(seed=0):
    return np.random.default_rng(seed)


DTYPES = [pytest.param(F64, marks=needs_long_double), F32]


# -- accuracy --------------------------------------------------------------------------------

@pytest.mark.parametrize("dtype", DTYPES)
def test_sincos_uniform(dtype):
    check_sincos(rng().uniform(-20, 20, N), dtype)


@pytest.mark.parametrize("dtype", DTYPES)
def test_sincos_log_spaced_up_to_the_limit(dtype):
    limit = fm.SINCOS_LIMIT[np.dtype(dtype)]
    lo = -300 if dtype == F64 else -37
    r = rng(1)
    x = 10 ** r.uniform(lo, np.log10(limit), N) * r.choice([-1, 1], N)
    check_sincos(np.clip(x, -limit, limit), dtype)


def near_multiples(dtype, ks):
    """The floats nearest k pi/2 (correctly rounded) and their neighbours 1 and 2 apart."""
    x = np.array([float(Fraction(int(k)) * PIO2) for k in ks]).astype(dtype)
    up, down = np.nextafter(x, dtype(np.inf)), np.nextafter(x, dtype(0))
    return np.concatenate([x, up, down, np.nextafter(up, dtype(np.inf)),
                           np.nextafter(down, dtype(0))])


@needs_long_double
def test_sincos_near_multiples_of_half_pi_float64():
    ks = np.unique(np.round(10 ** rng(2).uniform(0, np.log10(1e9 / PIO2), 4000)))
    x = near_multiples(F64, ks)
    check_sincos(np.concatenate([x, -x]), F64)


def test_sincos_near_multiples_of_half_pi_float32():
    """Every k pi/2 below the float32 limit: the hardest cases of the reduction (k = 161,
    x = 252.9, lies 4e-9 from k pi/2) are all in."""
    ks = np.arange(1, int(1e5 / float(PIO2)) + 1)
    check_sincos(near_multiples(F32, ks), F32)


def hardest_reductions(dtype, top):
    """Floats x <= top closest to a multiple of pi/2, 3 per binade: with x = m 2**(e - p),
    |x - k pi/2| is smallest where m / k approximates pi/2 * 2**(p - e), i.e. for k a small
    multiple of a continued-fraction denominator (e.g. 45.553093477052 = 29 pi/2 + 6e-19)."""
    p = np.finfo(dtype).nmant
    out = []
    for e in range(int(np.log2(top)) + 1):
        alpha, a, found = PIO2 * 2 ** (p - e), PIO2 * 2 ** (p - e), []
        h, h0, q, q0 = 1, 0, 0, 1  # convergents h / q of alpha
        for _ in range(60):
            t = int(a)
            h, h0, q, q0 = t * h + h0, h, t * q + q0, q
            for j in range(1, 64):
                m = round(j * q * alpha)
                if 2 ** p <= m < 2 ** (p + 1):
                    found.append((abs(m - j * q * alpha), m))
            if a == t:
                break
            a = 1 / (a - t)
        out += [float(m * Fraction(2) ** (e - p)) for _, m in sorted(found)[:3]]
    return np.unique(np.array([x for x in out if x <= top], dtype))


@pytest.mark.parametrize("dtype", DTYPES)
def test_sincos_hardest_reductions(dtype):
    """A reduction with one pi/2 part fewer is off by 380 ulp here (float64)."""
    top = fm.SINCOS_LIMIT[np.dtype(dtype)]
    x = hardest_reductions(dtype, top)
    assert len(x) >= np.log2(top)  # at least one per binade
    check_sincos(np.concatenate([x, -x]), dtype)


def test_sincos_beyond_the_limit_is_nan():
    for dtype, big in ((F64, 1.01e9), (F32, 1.01e5)):
        for x in (big, -big, 1e30):
            s, c = sincos(np.full(4, x, dtype))
            assert np.all(np.isnan(s)) and np.all(np.isnan(c))


@pytest.mark.parametrize("dtype", DTYPES)
def test_exp(dtype):
    top = 709.78 if dtype == F64 else 88.72
    bottom = -708.39 if dtype == F64 else -87.33  # normal results (subnormals flush to 0)
    r = rng(3)
    small = r.uniform(-1, 1, N) * 10 ** r.uniform(-20, 0, N)
    x = np.concatenate([r.uniform(bottom, top, N), small]).astype(dtype)
    assert max_ulp(exp(x), np.exp(x.astype(ref_dtype(dtype))), dtype) <= 1.0


@pytest.mark.parametrize("dtype", DTYPES)
def test_log(dtype):
    e = 300 if dtype == F64 else 37
    r = rng(4)
    x = np.concatenate([10 ** r.uniform(-e, e, N), r.uniform(0.5, 2, N)]).astype(dtype)
    x[:3] = [np.finfo(dtype).tiny, np.finfo(dtype).max, 1 + np.finfo(dtype).eps]
    assert max_ulp(log(x), np.log(x.astype(ref_dtype(dtype))), dtype) <= 1.0


@pytest.mark.parametrize("dtype", DTYPES)
def test_pow(dtype):
    r = rng(5)
    x = np.concatenate([r.uniform(0, 1e3, N), 10 ** r.uniform(-30, 3, N)]).astype(dtype)
    a = r.uniform(0, 6, 2 * N).astype(dtype)
    a[:3] = [1e-6, 1, 5.999]
    rt = ref_dtype(dtype)
    ref = np.power(x.astype(rt), a.astype(rt))
    ok = ref >= np.finfo(dtype).tiny  # 1e-30**6 underflows in float32
    y = np.asarray(pow_(x, a))
    assert max_ulp(y[ok], ref[ok], dtype) <= 2.0
    assert np.all(y[~ok] <= np.finfo(dtype).tiny)


def test_powers_share_one_log_and_equal_pow():
    x = rng(6).uniform(0, 10, 1000)
    exps = (0.3, 1.0, 2.5, 0.0)
    ys = jax.jit(lambda x: fm.powers(x, exps))(x)
    for a, y in zip(exps, ys):
        np.testing.assert_array_equal(y, pow_(x, a))
    np.testing.assert_array_equal(ys[-1], np.ones_like(x))  # x**0 = 1 exactly


# -- special values --------------------------------------------------------------------------

SPECIAL = np.array([np.nan, np.inf, -np.inf, 0.0, -0.0])


@pytest.mark.parametrize("dtype", [F64, F32])
def test_special_values_as_numpy(dtype):
    x = SPECIAL.astype(dtype)
    with np.errstate(all="ignore"):
        want = {"sin": np.sin(x), "cos": np.cos(x), "exp": np.exp(x), "log": np.log(x)}
    s, c = sincos(x)
    got = {"sin": s, "cos": c, "exp": exp(x), "log": log(x)}
    for name in want:
        np.testing.assert_array_equal(got[name], want[name], err_msg=name)  # NaN == NaN here
        num = ~np.isnan(want[name])  # the sign of a NaN is no matter
        np.testing.assert_array_equal(np.signbit(got[name])[num], np.signbit(want[name])[num])
    np.testing.assert_array_equal(log(np.array([-1, -np.finfo(dtype).tiny, 1], dtype)),
                                  [np.nan, np.nan, 0])


def test_exp_overflow_underflow_and_log_of_subnormals():
    x = np.array([709.78, 709.79, 1e300, -745.2, -1e300])
    np.testing.assert_array_equal(exp(x)[1:], [np.inf, np.inf, 0, 0])
    assert np.isfinite(exp(x)[0]) and exp(x)[0] > 1.79e308
    assert exp(np.float32(88.8)) == np.inf and exp(np.float32(-104)) == 0
    # XLA on CPU flushes subnormals: a subnormal result is 0 and a subnormal input acts as
    # 0, as for jnp.exp and jnp.log (numpy would give 1e-309 and -711.5)
    sub = np.array([-711.0, 1e-310])
    np.testing.assert_array_equal(exp(sub[:1]), jax.jit(jnp.exp)(sub[:1]))
    np.testing.assert_array_equal(log(sub[1:]), jax.jit(jnp.log)(sub[1:]))


def test_pow_special_values():
    x = np.array([0.0, -0.0, 0.0, 0.0, np.inf, np.inf, np.inf, -1.0, np.nan, 2.0, 1.0, 7.0])
    a = np.array([0.5, 0.5, 0.0, -1.0, 2.0, -1.0, 0.0, 0.5, 2.0, np.nan, 3.0, 0.0])
    # deliberate: 0**a = 0 for every a, the convention of _powers.abs_pow (numpy: 1, inf)
    want = [0, 0, 0, 0, np.inf, 0, 1, np.nan, np.nan, np.nan, 1, 1]
    np.testing.assert_array_equal(pow_(x, a), want)
    e = np.array([0.0, 1e-3, 0.7, 3.0])
    for p in (0.5, 1.7, -0.3, 0.0):
        np.testing.assert_allclose(pow_(e, p), abs_pow(e, p), rtol=1e-15)


# -- derivatives -----------------------------------------------------------------------------

def central(f, x, h):
    return (f(x + h) - f(x - h)) / (2 * h)


def test_derivatives_analytic_and_central_differences():
    x = rng(7).uniform(0.1, 10, 64)
    a = 1.7
    funcs = {  # f, analytic derivative
        "sin": (lambda x: fm.sincos(x)[0], lambda x: np.cos(x)),
        "cos": (lambda x: fm.sincos(x)[1], lambda x: -np.sin(x)),
        "exp": (fm.exp, np.exp),
        "log": (fm.log, lambda x: 1 / x),
        "pow": (lambda x: fm.pow(x, a), lambda x: a * x ** (a - 1)),
    }
    for name, (f, df) in funcs.items():
        g = jax.jit(jax.vmap(jax.grad(f)))(x)
        np.testing.assert_allclose(g, df(x), rtol=1e-14, err_msg=name)
        np.testing.assert_allclose(g, central(f, x, 1e-6 * x), rtol=1e-7, err_msg=name)
    # pow with respect to the exponent: x**a log x
    ga = jax.jit(jax.vmap(jax.grad(fm.pow, argnums=1), in_axes=(0, None)))(x, a)
    np.testing.assert_allclose(ga, x**a * np.log(x), rtol=1e-14)
    np.testing.assert_allclose(ga, central(lambda b: fm.pow(x, b), a, 1e-6), rtol=1e-7)
    # sincos: both tangents from one jvp
    (s, c), (ds, dc) = jax.jvp(fm.sincos, (x,), (np.ones_like(x),))
    np.testing.assert_array_equal(ds, c)
    np.testing.assert_array_equal(dc, -s)


def test_second_derivatives_use_the_rules_too():
    x = np.linspace(0.2, 5, 16)
    d2 = lambda f: jax.vmap(jax.grad(jax.grad(f)))(x)  # noqa: E731
    np.testing.assert_allclose(d2(lambda x: fm.sincos(x)[0]), -np.sin(x), rtol=1e-14, atol=1e-15)
    np.testing.assert_allclose(d2(fm.exp), np.exp(x), rtol=1e-14)
    np.testing.assert_allclose(d2(fm.log), -1 / x**2, rtol=1e-14)
    np.testing.assert_allclose(d2(lambda x: fm.pow(x, 2.5)), 2.5 * 1.5 * x**0.5, rtol=1e-13)


@pytest.mark.parametrize("a", [0.4, 1.0, 1.5, 3.0])
def test_pow_gradients_at_zero_are_finite_as_in_abs_pow(a):
    gx, ga = jax.grad(fm.pow, argnums=(0, 1))(0.0, a)
    want = jax.grad(abs_pow, argnums=(0, 1))(0.0, a)
    assert np.isfinite(gx) and np.isfinite(ga)
    np.testing.assert_array_equal((gx, ga), want)  # both 0, as abs_pow
    # and next to zero the derivative is the analytic one
    e = 1e-8
    np.testing.assert_allclose(jax.grad(fm.pow)(e, a), a * e ** (a - 1), rtol=1e-14)


# -- dtypes, jit, vmap, compiled program -----------------------------------------------------

def test_float32_stays_float32_and_vmap_matches():
    x = jnp.asarray(rng(8).uniform(0.1, 3, (8, 5)), jnp.float32)
    outs = [*fm.sincos(x), fm.exp(x), fm.log(x), fm.pow(x, 0.7), *fm.powers(x, (0.5, 2.0))]
    outs += list(jax.grad(lambda x: fm.pow(x, 0.7).sum() + fm.sincos(x)[0].sum())(x)[None])
    assert all(o.dtype == jnp.float32 for o in outs)
    v = jax.jit(jax.vmap(lambda r: fm.pow(r, 0.7) + fm.sincos(r)[1]))(x)
    np.testing.assert_array_equal(v, jax.jit(lambda x: fm.pow(x, 0.7) + fm.sincos(x)[1])(x))
    assert fm.exp(jnp.arange(3)).dtype == jnp.float64  # integers take the default float


def ops(f, x):
    hlo = jax.jit(f).lower(x).compile().as_text()
    return re.findall(r"\s(sine|cosine|exponential|log)\(", hlo)


def test_compiled_sincos_calls_no_scalar_libm():
    x = jnp.linspace(-3.0, 3.0, 1024)
    assert ops(lambda x: (jnp.sin(x), jnp.cos(x)), x)  # the check does see them
    for f in (fm.sincos, fm.exp, fm.log, lambda x: fm.pow(x, 0.7)):
        for dtype in (jnp.float64, jnp.float32):
            assert ops(f, x.astype(dtype)) == []
