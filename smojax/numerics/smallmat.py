"""Small dense algebra for the scanned step, and the rewriting that makes it fast on XLA:CPU.

The physics is written for one sample and batched by `vmap`, so a product of a few-state matrix
with a state vector becomes a batched dot of a (samples, n) array with an (n, m) one. XLA:CPU calls
a GEMM routine for each such dot (tens of them per step) and changes the layout around it, and a
call is a wall no elementwise fusion crosses. Written as a sum of n scaled columns (`matvec`) the
product is elementwise: it fuses with the code around it and vectorises over the samples.

Fusing has its own cost: XLA:CPU counts sin and cos as cheap, and recomputes a value in every
fusion that reads it (and, inside a fusion producing a (samples, n) array, once per component).
The physics only labels the values that many later computations read (`reused`: each Runge–Kutta
stage's derivative and the plant's stage outputs), which changes nothing in its own program.
`once`, the rewriting the engine applies on the fast path (`soa.BATCHINGS["soa"]`), computes those
labelled values and the result of every transcendental op once (`materialize`): measured on
Example 6.1's RK4 step, 57 sine evaluations per sample-step become 20 and the step 1.4× faster.
`once` also computes the sines and cosines by polynomial (`fastmath`), which is what XLA:CPU's own
sin costs ten times over: the step 2.9× faster again.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.ad_checkpoint import checkpoint_name

from smojax.numerics import fastmath

# What of JAX's program format (jaxprs, partly internal) the interpreters here (`evaluate`, `once`)
# and in `soa` rely on, besides each one's PRIMITIVES and PARAMS: tests/test_jax_internals.py checks
# every name against the installed JAX, so that an upgrade that moves one fails there, in one place.
JAX_NAMES = ("jax.make_jaxpr", "jax.extend.core.Literal", "jax.extend.core.ClosedJaxpr",
             "jax.extend.core.Primitive", "jax.ad_checkpoint.checkpoint_name")
ATTRIBUTES = {"eqn": ("primitive", "params", "invars", "outvars", "ctx.manager"),  # a JaxprEqn's
              "primitive": ("name", "bind", "get_bind_params", "multiple_results"),
              "jaxpr": ("constvars", "invars", "outvars", "eqns"), "closed_jaxpr": ("jaxpr", "consts"),
              "var": ("aval",), "literal": ("val",)}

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


REUSED = "smojax.reused"  # the label of `reused` values (a `checkpoint_name`)


def reused(tree):
    """`tree` itself, labelled as a value that many later computations read (each Runge–Kutta
    stage's derivative, say). The label (`jax.ad_checkpoint.checkpoint_name`) is all: the program,
    its numbers and its derivatives are those of `tree`; `once` computes each labelled value once."""
    return jax.tree.map(lambda a: checkpoint_name(a, REUSED), tree)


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
INLINED = {"jit": "jaxpr"}  # nested programs evaluated in place (`jit`s inlined)
PRIMITIVES = (*TRANSCENDENTAL, *INLINED, "name", "scan")  # every primitive name `once` looks up
PARAMS = {"sin": ("accuracy",), "cos": ("accuracy",), "name": ("name",),  # and the parameters it reads
          "scan": ("jaxpr", "num_consts", "num_carry", "length", "reverse", "unroll"),
          **{name: (param,) for name, param in INLINED.items()}}


def once(fn, one):
    """`fn` with every `reused` value and the result of every transcendental op in it (a plant's
    sin x, a fault's sin u, a law's tanh) computed once (`materialize`), wherever it is used, and
    its sines and cosines by `fastmath`'s polynomials: `fn` is traced to a jaxpr and evaluated op by
    op, nested `jit`s inlined and `scan` bodies rewritten alike (other nested programs run as they
    are). `one` is a traced 1 the compiler cannot fold (`materialize`). The same function, value (to
    an ulp of each sine) and gradient."""
    def apply(eqn, ins):
        name = eqn.primitive.name
        if name in INLINED:
            inner = eqn.params[INLINED[name]]
            return evaluate(inner.jaxpr, inner.consts, ins, apply)
        if name == "scan":
            return _scan(eqn, ins, apply)
        if name == "name" and eqn.params["name"] == REUSED:
            return [materialize(ins[0], one)]
        params = eqn.primitive.get_bind_params(eqn.params)
        with eqn.ctx.manager:
            if name in POLYNOMIAL and params.get("accuracy") is None:
                outs = POLYNOMIAL[name](*ins)
            else:
                outs = eqn.primitive.bind(*ins, **params)
        outs = outs if eqn.primitive.multiple_results else [outs]
        return [materialize(o, one) for o in outs] if name in TRANSCENDENTAL else outs

    def wrapped(*args):
        flat, tree = jax.tree.flatten(args)
        closed, out_shape = jax.make_jaxpr(lambda *a: fn(*jax.tree.unflatten(tree, a)), return_shape=True)(*flat)
        outs = evaluate(closed.jaxpr, closed.consts, flat, apply)
        return jax.tree.unflatten(jax.tree.structure(out_shape), outs)

    return wrapped


def _scan(eqn, ins, apply):
    """A `scan` whose body is evaluated by `apply` (op by op, as the program around it)."""
    p = eqn.params
    body, nc, ncar = p["jaxpr"], p["num_consts"], p["num_carry"]
    consts, init, xs = ins[:nc], ins[nc:nc + ncar], ins[nc + ncar:]

    def f(carry, x):
        outs = evaluate(body.jaxpr, body.consts, [*consts, *carry, *x], apply)
        return outs[:ncar], outs[ncar:]

    with eqn.ctx.manager:
        carry, ys = jax.lax.scan(f, list(init), list(xs), length=p["length"], reverse=p["reverse"],
                                 unroll=p["unroll"])
    return [*carry, *ys]
