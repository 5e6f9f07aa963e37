"""fastmath's sine and cosine against 200-bit references (mpmath) where the argument is moderate,
backward stable beyond, bounded, NaN for inf and NaN."""
import functools

import jax
import mpmath
import numpy as np
import pytest

from smojax.numerics import fastmath

FNS = [(fastmath.sin, np.sin), (fastmath.cos, np.cos)]
MODERATE = {np.float64: 1e9, np.float32: 1e3}  # the docstring's forward-accurate range
COARSE = {np.float64: 2.0 ** 51, np.float32: 2.0 ** 22}  # and its backward-stable one


def _neighbours(x, n=8):
    """x and the n floating-point numbers on either side of it (in x's dtype), (2n + 1, len(x))."""
    out, lo, hi = [x], x, x
    for _ in range(n):
        lo, hi = np.nextafter(lo, -np.inf), np.nextafter(hi, np.inf)
        out += [lo, hi]
    return np.stack(out)


@functools.cache
def _errors(dtype, name):
    """|fastmath − exact| at 4 129 arguments with |x| < MODERATE, in ulp of the exact result and in ulp
    of 1, and the exact result: the sine or cosine of each float argument to 200 bits (mpmath)."""
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.uniform(-4, 4, 2000), rng.uniform(-MODERATE[dtype], MODERATE[dtype], 2000),
                        np.arange(-64, 65) * (np.pi / 4)]).astype(dtype)  # and the floats nearest kπ/4
    got = np.asarray(jax.jit(getattr(fastmath, name))(x)).astype(np.float64)
    exact_fn, one = getattr(mpmath, name), mpmath.mpf(float(np.spacing(dtype(1))))
    rel, ab, ref = [], [], []
    with mpmath.workprec(200):
        for g, v in zip(got, x):
            e = exact_fn(mpmath.mpf(float(v)))
            d = abs(mpmath.mpf(float(g)) - e)
            rel.append(float(d / mpmath.mpf(float(np.spacing(np.abs(dtype(float(e))))))))
            ab.append(float(d / one))
            ref.append(float(e))
    return np.array(rel), np.array(ab), np.array(ref)


def test_mpmath_reference_is_the_sine_to_the_last_bit():
    """The reference itself: sin(π/6 as a float) is ½ + (π/6 − fl(π/6))·cos(π/6) to second order."""
    x = np.float64(np.pi / 6)
    with mpmath.workprec(200):
        h = mpmath.mpf(float(x)) - mpmath.pi / 6
        want = mpmath.mpf(1) / 2 + h * mpmath.sqrt(3) / 2 - h * h / 4
        assert abs(mpmath.sin(mpmath.mpf(float(x))) - want) < mpmath.mpf(2) ** -150


# What the kernels meet (measured on these arguments: float64 1.6 ulp of the result, 0.81 ulp of 1;
# float32 1.4 and 0.72; on 5 000 other moderate arguments float64 reached 2.2 and float32 1.5), as the
# module's docstring states. The absolute bound holds everywhere; the relative one away from the zeros,
# where the reduced argument's rounding is large against the tiny result.
MET = {np.float64: (2.5, 0.85), np.float32: (1.75, 0.85)}


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
@pytest.mark.parametrize("name", ["sin", "cos"])
def test_forward_accuracy_against_200_bit_references(dtype, name):
    rel, ab, ref = _errors(dtype, name)
    rel_bound, abs_bound = MET[dtype]
    assert ab.max() <= abs_bound, ab.max()
    away = np.abs(ref) >= 1e-3
    assert away.sum() > 4000 and rel[away].max() <= rel_bound, rel[away].max()


# up to COARSE: backward stable; beyond, 16 ulp of x span more than 2π, so that every value in [−1, 1]
# is the sine of a point within 8 ulp of x
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
@pytest.mark.parametrize("fn, ref", FNS)
def test_backward_stable_and_bounded_beyond(dtype, fn, ref):
    rng = np.random.default_rng(0)
    moderate, coarse = MODERATE[dtype], COARSE[dtype]
    ulp = np.spacing(dtype(1)).astype(np.float64)
    big = (10 ** rng.uniform(np.log10(moderate), np.log10(coarse), 20000)).astype(dtype)
    got = np.asarray(jax.jit(fn)(big)).astype(np.float64)
    # within 2 ulp of the exact value at one of the floats within 8 ulp of x (NumPy's float64 sine
    # is within 0.51 ulp, measured against mpmath: far inside the 2 ulp)
    near = ref(_neighbours(big).astype(np.float64))
    assert np.all((got >= near.min(0) - 2 * ulp) & (got <= near.max(0) + 2 * ulp))
    huge = (10 ** rng.uniform(np.log10(coarse), 30, 2000)).astype(dtype)
    assert np.all(np.abs(np.asarray(jax.jit(fn)(np.concatenate([big, huge])))) <= 1)


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_inf_and_nan_give_nan(dtype):
    for fn, ref in FNS:
        out = np.asarray(jax.jit(fn)(np.array([np.inf, -np.inf, np.nan, 0.5], dtype)))
        assert np.all(np.isnan(out[:3]))
        assert abs(float(out[3]) - ref(0.5)) <= 2 * np.spacing(dtype(1))  # the finite one beside them
