"""The vmapped layout against structure of arrays, for the plant of Example 6.1 alone (run by hand).

smojax writes the physics for one sample and batches it with `vmap`, so a per-sample vector of n
states becomes a (samples, n) array with the states interleaved. A performance-aware NumPy or JAX
author writes one (samples,) array per state instead. This probe times RK4 of Example 6.1's plant
(6.1)–(6.2), u = d = f_a = 0, both ways and with the batch axis last (`vmap(in_axes=1)`), and
batched by `smojax.numerics.soa.vmap` (what studies run: the per-sample code in the structure-of-arrays
layout), 4096 samples × 2000 steps on one device, best of 3. Measured on 2 cores: 7.5e6, 6.5e6,
1.46e7 and 1.66e7 sample-steps/s (soa.vmap also leaves out A's zero entries):

    .venv/bin/python benchmarks/layout.py
"""
import time

import jax
import jax.numpy as jnp
import numpy as np

from smojax.numerics import soa

jax.config.update("jax_enable_x64", True)
A = np.array([[0.0, 1.0, -0.9], [4.9, -2.0, 1.0], [-0.1, 0.0, -1.0]])
N, STEPS, DT = 4096, 2000, 1e-4


def f_vector(x):
    """ẋ = Ax + f(x) for one sample's vector x (the way smojax's physics is written)."""
    s = 0.5 * jnp.sin(x[2])
    return sum(A[:, j] * x[j] for j in range(3)) + jnp.stack([-0.2 * x[1], 0.2 * jnp.abs(x[0] + x[1]) + s, s])


def f_arrays(x):
    """The same for a tuple of per-state arrays over the samples (structure of arrays)."""
    s = 0.5 * jnp.sin(x[2])
    lin = [sum(A[i, j] * x[j] for j in range(3)) for i in range(3)]
    return lin[0] - 0.2 * x[1], lin[1] + 0.2 * jnp.abs(x[0] + x[1]) + s, lin[2] + s


def rk4(f, x):
    axpy = lambda y, k, h: jax.tree.map(lambda a, b: a + h * b, y, k)  # noqa: E731
    k1 = f(x)
    k2 = f(axpy(x, k1, 0.5 * DT))
    k3 = f(axpy(x, k2, 0.5 * DT))
    k4 = f(axpy(x, k3, DT))
    return jax.tree.map(lambda y, a, b, c, d: y + DT / 6 * (a + 2 * b + 2 * c + d), x, k1, k2, k3, k4)


def scan(step, x0):
    return jax.lax.scan(lambda x, _: (step(x), None), x0, None, length=STEPS)[0]


def main():
    x0 = np.random.default_rng(0).normal(size=(N, 3))
    cases = (
        ("vmap, (samples, 3)", lambda x: scan(jax.vmap(lambda xi: rk4(f_vector, xi)), x), x0),
        ("vmap, (3, samples)", lambda x: scan(jax.vmap(lambda xi: rk4(f_vector, xi), in_axes=1, out_axes=1), x),
         np.ascontiguousarray(x0.T)),
        ("structure of arrays", lambda x: scan(lambda y: rk4(f_arrays, y), x), tuple(np.ascontiguousarray(x0.T))),
        ("smojax.numerics.soa.vmap", soa.vmap(lambda xi: scan(lambda y: rk4(f_vector, y), xi)), x0),
    )
    for name, fn, arg in cases:
        compiled = jax.jit(fn).lower(arg).compile()
        jax.block_until_ready(compiled(arg))
        best = np.inf
        for _ in range(3):
            t0 = time.perf_counter()
            jax.block_until_ready(compiled(arg))
            best = min(best, time.perf_counter() - t0)
        print(f"{name:22s} {N * STEPS / best:.3e} sample-steps/s")


if __name__ == "__main__":
    main()
