"""fastmath's sine and cosine against NumPy's (correctly rounded to within an ulp): forward accurate
where the argument is moderate, backward stable beyond, bounded, NaN for inf and NaN."""
import jax
import numpy as np
import pytest

from smojax.numerics import fastmath

FNS = [(fastmath.sin, np.sin), (fastmath.cos, np.cos)]


def _neighbours(x, n=8):
    """x and the n floating-point numbers on either side of it (in x's dtype), (2n + 1, len(x))."""
    out, lo, hi = [x], x, x
    for _ in range(n):
        lo, hi = np.nextafter(lo, -np.inf), np.nextafter(hi, np.inf)
        out += [lo, hi]
    return np.stack(out)


# |x| below `moderate`: forward accurate; up to `coarse`: backward stable; beyond, 16 ulp of x span
# more than 2π, so that every value in [−1, 1] is the sine of a point within 8 ulp of x
@pytest.mark.parametrize("dtype, moderate, coarse", [(np.float64, 1e9, 2.0 ** 51), (np.float32, 1e3, 2.0 ** 22)])
@pytest.mark.parametrize("fn, ref", FNS)
def test_accuracy(dtype, moderate, coarse, fn, ref):
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.uniform(-4, 4, 20000), rng.uniform(-moderate, moderate, 20000),
                        np.arange(-64, 65) * (np.pi / 4)]).astype(dtype)
    got = np.asarray(jax.jit(fn)(x)).astype(np.float64)
    want = ref(x.astype(np.float64))
    ulp = np.spacing(dtype(1)).astype(np.float64)
    assert np.max(np.abs(got - want)) <= 1.0 * ulp  # forward: within an ulp of 1
    big = (10 ** rng.uniform(np.log10(moderate), np.log10(coarse), 20000)).astype(dtype)
    got = np.asarray(jax.jit(fn)(big)).astype(np.float64)
    # backward: within 2 ulp of the exact value at one of the floats within 8 ulp of x
    near = ref(_neighbours(big).astype(np.float64))
    assert np.all((got >= near.min(0) - 2 * ulp) & (got <= near.max(0) + 2 * ulp))
    huge = (10 ** rng.uniform(np.log10(coarse), 30, 2000)).astype(dtype)
    assert np.all(np.abs(np.asarray(jax.jit(fn)(np.concatenate([big, huge])))) <= 1)


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_inf_and_nan_give_nan(dtype):
    for fn, _ in FNS:
        out = np.asarray(jax.jit(fn)(np.array([np.inf, -np.inf, np.nan, 0.5], dtype)))
        assert np.all(np.isnan(out[:3])) and np.isfinite(out[3])
