"""Small dense algebra and fusion control for the scanned step, written for XLA:CPU under `vmap`.

The physics is written for one sample and batched by `vmap`, so a product of a few-state matrix
with a state vector becomes a batched dot of a (samples, n) array with an (n, m) one. XLA:CPU calls
a GEMM routine for each such dot (tens of them per step) and changes the layout around it, and a
call is a wall no elementwise fusion crosses. Written as a sum of n scaled columns the product is
elementwise: it fuses with the code around it and vectorises over the samples.

Fusing has its own cost: XLA:CPU counts sin and cos as cheap, and recomputes a value in every
fusion that reads it (and, inside a fusion producing a (samples, n) array, once per component).
`materialize` marks the values that many consumers read (each Runge–Kutta stage's derivative and
the plant's stage outputs) so that they are computed once, and `once` does it for every
transcendental op inside a function the step calls (a plant's f, a fault, the input law): measured
on Example 6.1's RK4 step, 57 sine evaluations per sample-step become 20 and the step 1.4× faster.
`once` also computes those sines and cosines by polynomial (`fastmath`), which is what XLA:CPU's
own sin costs ten times over: the step 2.9× faster again.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from smojax.numerics import fastmath

MAX_EXPANDED = 16  # contractions over more columns stay dots


def matvec(A, x):
    """A @ x for a 2-D A and a 1-D x, as Σⱼ A[:, j]·x[j] (A @ x past MAX_EXPANDED columns)."""
    A, x = jnp.asarray(A), jnp.asarray(x)
    if A.ndim != 2 or x.ndim != 1 or A.shape[1] > MAX_EXPANDED:
        return A @ x
    if A.shape[1] != x.shape[0]:
        raise ValueError(f"matvec: shapes {A.shape} and {x.shape} do not match")
    if A.shape[1] == 0:
        return jnp.zeros(A.shape[:1], jnp.result_type(A, x))
    out = A[:, 0] * x[0]
    for j in range(1, A.shape[1]):
        out = out + A[:, j] * x[j]
    return out


def materialize(tree, one):
    """`tree` itself, computed once into a buffer that every consumer reads.

    x / 1 is exact (for every x, inf and NaN included), and XLA:CPU never duplicates a division
    into its consumers, which it would do with anything it counts as cheap. `one` is a traced 1
    that XLA cannot fold away (dt / dt of the sample's step, say); it carries no gradient. Integer
    and boolean leaves pass through."""
    one = jax.lax.stop_gradient(jnp.asarray(one))

    def leaf(a):
        a = jnp.asarray(a)
        return a / one.astype(a.dtype) if jnp.issubdtype(a.dtype, jnp.inexact) else a

    return jax.tree.map(leaf, tree)


# The primitives XLA:CPU recomputes in every consumer (it counts them as cheap; each costs several ns
# per element in float64, far more than the arithmetic around it).
TRANSCENDENTAL = frozenset({"sin", "cos", "tan", "tanh", "exp", "exp2", "expm1", "log", "log1p", "atan2", "pow",
                            "sqrt", "rsqrt", "cbrt", "asin", "acos", "atan", "sinh", "cosh", "asinh", "acosh",
                            "atanh", "logistic", "erf"})


def evaluate(jaxpr, consts, args, apply):
    """Evaluate `jaxpr` op by op: `apply(eqn, input values) -> output values` for each equation (a
    jaxpr interpreter, as `once` and `soa.vmap` are)."""
    from jax.extend import core

    env = dict(zip(jaxpr.constvars, consts))
    env.update(zip(jaxpr.invars, args))
    read = lambda v: v.val if isinstance(v, core.Literal) else env[v]  # noqa: E731
    for eqn in jaxpr.eqns:
        env.update(zip(eqn.outvars, apply(eqn, [read(v) for v in eqn.invars])))
    return [read(v) for v in jaxpr.outvars]


POLYNOMIAL = {"sin": fastmath.sin, "cos": fastmath.cos}  # XLA:CPU's cost 10×: by polynomial


def once(fn, one):
    """`fn` with the result of every transcendental op in it (a plant's sin x, a fault's sin u, a
    law's tanh) computed once (`materialize`), wherever it is used, and its sines and cosines by
    `fastmath`'s polynomials: `fn` is traced to a jaxpr and evaluated op by op, nested `jit`s
    inlined. The same function, value (to an ulp of each sine) and gradient."""
    def apply(eqn, ins):
        if eqn.primitive.name in ("jit", "pjit"):
            inner = eqn.params["jaxpr"]
            return evaluate(inner.jaxpr, inner.consts, ins, apply)
        params = eqn.primitive.get_bind_params(eqn.params)
        with eqn.ctx.manager:
            if eqn.primitive.name in POLYNOMIAL and params.get("accuracy") is None:
                outs = POLYNOMIAL[eqn.primitive.name](*ins)
            else:
                outs = eqn.primitive.bind(*ins, **params)
        outs = outs if eqn.primitive.multiple_results else [outs]
        return [materialize(o, one) for o in outs] if eqn.primitive.name in TRANSCENDENTAL else outs

    def wrapped(*args):
        flat, tree = jax.tree.flatten(args)
        closed, out_shape = jax.make_jaxpr(lambda *a: fn(*jax.tree.unflatten(tree, a)), return_shape=True)(*flat)
        outs = evaluate(closed.jaxpr, closed.consts, flat, apply)
        return jax.tree.unflatten(jax.tree.structure(out_shape), outs)

    return wrapped
