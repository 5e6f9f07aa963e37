"""sin and cos as vectorisable polynomials, for the scanned step on XLA:CPU (`smallmat.once` uses them).

XLA:CPU's sin costs about 9.5 ns per float64 element (4.7 ns float32) on the 2-core AVX-512 machine
this was measured on, ten times the few dozen multiply-adds that compute it: one RK4 step of
Example 6.1 evaluates twelve per sample, more than all the rest of the step. Here the argument is
reduced by π/2 (Cody and Waite: π/2 split into pieces whose products with the quadrant number k are
exact while |k| < 2²⁰ in float64, 2¹⁶ in float32), the sine or cosine of the remainder on
[−π/4, π/4] is a minimax polynomial (fdlibm's kernels in float64, Cephes' in float32), and k mod 4
picks and signs the result. No branch: every element takes the same path, so XLA vectorises it
over the samples (0.9 ns per float64 element).

Accuracy, measured against 200-bit references (tests/test_fastmath.py), for float64 |x| < 1e9 and
float32 |x| < 1e3:
* within 0.85 ulp of 1 everywhere (measured 0.81 float64, 0.72 float32);
* away from the zeros (|result| ≥ 1e-3), within 2.2 ulp of the result in float64 and 1.5 ulp in
  float32 (tested at 2.5 and 1.75). Near a zero of sin or cos the rounding of the reduced argument
  is large against the tiny result, and the relative error grows: 2.6e4 ulp of the result at the
  float nearest a zero of cos. XLA's sin is within 0.5 ulp there. This is why the fast path is an
  option, with `jax.vmap` and XLA's sin as the reference.
Beyond those ranges (float64 to 2⁵¹, float32 to 2²²), the argument's own rounding moves the sine by
more than that. The result is within 2 ulp of the exact sine of a float within 8 ulp of x
(backward stable). Further out, 16 ulp of x span more than 2π, so every value in [−1, 1] is such a
sine; the result stays in [−1, 1].
inf and NaN give NaN.
"""
from __future__ import annotations

import math

import numpy as np
from jax import lax

# π/2 = P1 + P2 + P3: float64 pieces of 33 significant bits (fdlibm's pio2_1, pio2_2, pio2_3), so
# that k·Pᵢ is exact for |k| < 2²⁰; float32 pieces with k·P1 exact for |k| < 2¹⁶ (Cephes).
PIO2 = {np.dtype(np.float64): (1.57079632673412561417e+00, 6.07710050630396597660e-11, 2.02226624871116645580e-21),
        np.dtype(np.float32): (1.5703125, 4.837512969970703125e-4, 7.54978995489188216e-8)}
# sin r = r + r·z·S(z) and cos r = 1 − z/2 + z²·C(z), z = r², on [−π/4, π/4]: fdlibm's __kernel_sin
# and __kernel_cos (float64), Cephes' sinf and cosf (float32).
SIN = {np.dtype(np.float64): (-1.66666666666666324348e-01, 8.33333333332248946124e-03, -1.98412698298579493134e-04,
                              2.75573137070700676789e-06, -2.50507602534068634195e-08, 1.58969099521155010221e-10),
       np.dtype(np.float32): (-1.6666654611e-1, 8.3321608736e-3, -1.9515295891e-4)}
COS = {np.dtype(np.float64): (4.16666666666666019037e-02, -1.38888888888741095749e-03, 2.48015872894767294178e-05,
                              -2.75573143513906633035e-07, 2.08757232129817482790e-09, -1.13596475577881948265e-11),
       np.dtype(np.float32): (4.166664568298827e-2, -1.388731625493765e-3, 2.443315711809948e-5)}


def _horner(z, coeffs):
    acc = coeffs[-1]
    for c in coeffs[-2::-1]:
        acc = c + z * acc
    return acc


def _kernel(x, shift: int):
    """sin x (shift 0) or cos x = sin(x + π/2) (shift 1): reduction by π/2, polynomial, quadrant.
    Written in `lax` primitives, so that `smallmat.once` sees no nested `jit`."""
    dt = np.dtype(x.dtype)
    k = lax.round(x * dt.type(2 / math.pi), lax.RoundingMethod.TO_NEAREST_EVEN)
    r = x
    for p in PIO2[dt]:
        r = r - k * dt.type(p)
    # |r| ≤ π/4 but where x's ulp is of the order of π (any value is exact there)
    r = lax.clamp(dt.type(-0.8), r, dt.type(0.8))
    z = r * r
    s = r + r * z * _horner(z, [dt.type(c) for c in SIN[dt]])
    c = 1 - dt.type(0.5) * z + z * z * _horner(z, [dt.type(c) for c in COS[dt]])
    k = k + shift if shift else k
    q = k - 4 * lax.floor(k * dt.type(0.25))  # k mod 4, exact in floating point
    return lax.select(q == 0, s, lax.select(q == 1, c, lax.select(q == 2, -s, -c)))


def sin(x):
    """sin of an array (float32 and float64 by polynomial, others by XLA)."""
    return _kernel(x, 0) if np.dtype(x.dtype) in PIO2 else lax.sin(x)


def cos(x):
    """cos of an array (float32 and float64 by polynomial, others by XLA)."""
    return _kernel(x, 1) if np.dtype(x.dtype) in PIO2 else lax.cos(x)
