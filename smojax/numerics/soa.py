"""`vmap` into structure of arrays: every small per-sample array becomes one (samples,) array per element.

`jax.vmap` turns a sample's state vector of n components into a (samples, n) array, the components
interleaved (XLA's row-major layout), so each component read inside the scanned step is strided and
XLA:CPU's fusions of such arrays recompute their operands once per component. A performance-aware
author of a Monte Carlo loop keeps one contiguous (samples,) array per state component instead
(structure of arrays): measured on Example 6.1's plant (benchmarks/layout.py) that is 1.6× the
throughput, and on its whole scanned step, the layout alone (both batchings of the step rewritten by
`smallmat.once`; best of 11) 1.23× for RK4 in float64 and 1.53× in float32 (1.03–1.52× for the
semi-implicit and imex3 steps). `vmap` here gives any per-sample function that layout: the function
is traced to a jaxpr for one sample and evaluated op by op, each value in one of three forms:

* plain:   an ordinary array without a sample axis (the value is the same for every sample);
* `Soa`:   a small batched value (at most MAX_ELEMENTS elements, numeric): a NumPy object array of
           the per-sample shape whose elements are (samples,) arrays, or 0-d arrays for elements
           that are the same for every sample (a known constant, say);
* `Stacked`: any other batched value, one (samples, *shape) array as `jax.vmap` would hold it.

Elementwise ops, the small products (`dot_general`), reductions and the shape ops (broadcast,
reshape, slicing, concatenation, transposition) act element by element on `Soa` values, so the
compiled step is a set of elementwise (samples,) computations. `scan` keeps its carry in these forms
(a `Soa` value as one carry array per element). Every other primitive falls back to `jax.vmap` of
itself on `Stacked` operands. Products with known zero or unit coefficients (the decoupled model's
structure) are dropped or left out, as a hand-written loop would; otherwise the arithmetic is the
same ops in the same order, so results agree with `jax.vmap` to round-off (the order of a reduction's
terms). It is a forward transform: no custom derivative rule is kept (`custom_jvp` and `custom_vjp`
functions are inlined), so it is for running studies, not for differentiating through.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.extend import core

from smojax.numerics.smallmat import evaluate, once
from smojax.registry import Registry

MAX_ELEMENTS = 16  # a batched value of more elements stays one (samples, *shape) array

ELEMENTWISE = frozenset({
    "add", "add_any", "sub", "mul", "div", "rem", "pow", "max", "min", "neg", "sign", "floor", "ceil", "round",
    "is_finite", "exp", "exp2", "log", "log1p", "expm1", "tanh", "logistic", "sin", "cos", "tan", "asin",
    "acos", "atan", "atan2", "sinh", "cosh", "asinh", "acosh", "atanh", "sqrt", "rsqrt", "cbrt", "abs",
    "integer_pow", "square", "eq", "ne", "lt", "le", "gt", "ge", "and", "or", "not", "xor", "select_n",
    "convert_element_type", "nextafter", "erf", "erfc", "erf_inv", "copy", "clamp",
    "reduce_precision", "shift_left", "shift_right_logical", "shift_right_arithmetic", "stop_gradient"})
REDUCTIONS = {"reduce_sum": lax.add, "reduce_max": lax.max, "reduce_min": lax.min, "reduce_prod": lax.mul,
              "reduce_and": lax.bitwise_and, "reduce_or": lax.bitwise_or}
INLINED = {"jit": "jaxpr", "custom_jvp_call": "call_jaxpr", "custom_vjp_call": "call_jaxpr",
           "remat2": "jaxpr"}  # nested programs evaluated in place (`jit`, custom rules, `checkpoint`)


class Soa:
    """A small batched value: `el`, an object array of the per-sample shape, of (samples,) or 0-d arrays."""
    __slots__ = ("el",)

    def __init__(self, el):
        self.el = el


class Stacked:
    """A batched value kept whole: `a`, (samples, *shape)."""
    __slots__ = ("a",)

    def __init__(self, a):
        self.a = a


def _batched(v) -> bool:
    return isinstance(v, (Soa, Stacked))


def _concrete(x) -> bool:
    """A value known while tracing (a constant of the jaxpr, a literal, a NumPy element)."""
    return not isinstance(x, jax.core.Tracer)


def _small(aval) -> bool:
    return (math.prod(aval.shape) <= MAX_ELEMENTS and not jax.dtypes.issubdtype(aval.dtype, jax.dtypes.extended)
            and aval.dtype != jax.dtypes.float0)


def _objects(v, aval):
    """The elements of a value of `aval`, as an object array of its shape (NumPy 0-d for a known constant)."""
    shape = aval.shape
    if isinstance(v, Soa):
        return v.el
    if isinstance(v, Stacked):
        out = np.empty(shape, object)
        for idx in np.ndindex(*shape):
            out[idx] = v.a[(slice(None),) + idx]
        return out
    out = np.empty(shape, object)
    known = _concrete(v)
    arr = np.asarray(v, aval.dtype) if known else v
    for idx in np.ndindex(*shape):
        out[idx] = np.asarray(arr[idx]) if known else arr[idx]
    return out


def _lanes(els, B):
    """Elements broadcast to one common shape: (B,) if any is batched, else ()."""
    batched = any(jnp.ndim(e) == 1 for e in els)
    if not batched:
        return [jnp.asarray(e) for e in els]
    return [e if jnp.ndim(e) == 1 else jnp.broadcast_to(jnp.asarray(e), (B,)) for e in els]


def _stack(v, aval, B):
    """A value as one (B, *shape) array (a plain one repeated for every sample)."""
    if isinstance(v, Stacked):
        return v.a
    if not isinstance(v, Soa):
        return jnp.broadcast_to(v, (B,) + aval.shape)
    els = [jnp.asarray(e, aval.dtype) for e in _objects(v, aval).ravel()]
    els = [e if e.ndim == 1 else jnp.broadcast_to(e, (B,)) for e in els]
    if not els:
        return jnp.zeros((B,) + aval.shape, aval.dtype)
    return jnp.stack(els, axis=-1).reshape((B,) + aval.shape)


def _wrap(el, aval, B):
    """Elements of an op's result as a `Soa`, or `Stacked` where the result is large."""
    if _small(aval):
        return Soa(el)
    return Stacked(_stack(Soa(el), aval, B))


# ------------------------------------------------------------------ rules on elements

def _fold(prim, a, b, dtype):
    """x·0 = 0, x·1 = x, x + 0 = x, x − 0 = x for a known constant 0 or 1 (as a hand-written loop drops
    the term; exact for finite x): None where nothing folds."""
    known = lambda c, v: _concrete(c) and np.ndim(c) == 0 and c == v  # noqa: E731
    if prim == "mul":
        for c, x in ((a, b), (b, a)):
            if known(c, 0) and not (_concrete(x) and not np.isfinite(x)):
                return np.zeros((), dtype)
            if known(c, 1):
                return x
    elif prim == "add" and (known(a, 0) or known(b, 0)):
        return b if known(a, 0) else a
    elif prim == "sub" and known(b, 0):
        return a
    return None


def _elementwise(eqn, ins, B):
    params = eqn.primitive.get_bind_params(eqn.params)
    name = eqn.primitive.name
    out_aval = eqn.outvars[0].aval
    objs = np.broadcast_arrays(*[_objects(v, var.aval) for v, var in zip(ins, eqn.invars)])
    out = np.empty(out_aval.shape, object)
    for idx in np.ndindex(*out_aval.shape):
        els = [o[idx] for o in objs]
        if len(els) == 2 and name in ("mul", "add", "sub"):
            folded = _fold(name, els[0], els[1], out_aval.dtype)
            if folded is not None:
                out[idx] = folded
                continue
        if all(_concrete(e) for e in els):  # computed now, even inside an outer jit's trace
            with jax.ensure_compile_time_eval():
                out[idx] = np.asarray(eqn.primitive.bind(*[jnp.asarray(e) for e in els], **params))
        else:
            out[idx] = eqn.primitive.bind(*_lanes(els, B), **params)
    return [_wrap(out, out_aval, B)]


def _dot_general(eqn, ins, B):
    (lc, rc), (lb, rb) = eqn.params["dimension_numbers"]
    lhs, rhs = (_objects(v, var.aval) for v, var in zip(ins, eqn.invars))
    lf = [d for d in range(lhs.ndim) if d not in lc and d not in lb]
    rf = [d for d in range(rhs.ndim) if d not in rc and d not in rb]
    L = lhs.transpose(list(lb) + lf + list(lc))
    R = rhs.transpose(list(rb) + list(rc) + rf)
    nb, nl, nk = len(lb), len(lf), len(lc)
    aval = eqn.outvars[0].aval
    out = np.empty(aval.shape, object)
    for idx in np.ndindex(*aval.shape):
        b, i, j = idx[:nb], idx[nb:nb + nl], idx[nb + nl:]
        acc = np.zeros((), aval.dtype)
        for k in np.ndindex(*L.shape[nb + nl:nb + nl + nk]):
            x, y = L[b + i + k], R[b + k + j]
            term = _fold("mul", x, y, aval.dtype)
            if term is None:
                term = lax.mul(*_lanes([jnp.asarray(x, aval.dtype), jnp.asarray(y, aval.dtype)], B))
            s = _fold("add", acc, term, aval.dtype)
            acc = s if s is not None else lax.add(*_lanes([jnp.asarray(acc, aval.dtype), term], B))
        out[idx] = acc
    return [_wrap(out, aval, B)]


def _reduction(eqn, ins, B):
    op, axes = REDUCTIONS[eqn.primitive.name], tuple(eqn.params["axes"])
    x = _objects(ins[0], eqn.invars[0].aval)
    aval = eqn.outvars[0].aval
    keep = [d for d in range(x.ndim) if d not in axes]
    x = x.transpose(keep + list(axes))
    out = np.empty(aval.shape, object)
    for idx in np.ndindex(*aval.shape):
        terms = list(x[idx].ravel()) if axes else [x[idx]]
        acc = terms[0]
        for t in terms[1:]:
            acc = op(*_lanes([acc, t], B))
        out[idx] = acc
    return [_wrap(out, aval, B)]


def _shape_op(fn):
    """A rule for an op that only moves elements: `fn(objects, params) -> objects`."""
    def rule(eqn, ins, B):
        objs = [_objects(v, var.aval) for v, var in zip(ins, eqn.invars)]
        aval = eqn.outvars[0].aval
        return [_wrap(np.asarray(fn(objs, eqn.params), object).reshape(aval.shape), aval, B)]
    return rule


def _broadcast_in_dim(objs, p):
    x, shape = objs[0], p["shape"]
    inter = [1] * len(shape)
    for src, dst in enumerate(p["broadcast_dimensions"]):
        inter[dst] = x.shape[src]
    return np.broadcast_to(x.reshape(inter), shape).copy()


def _slice(objs, p):
    strides = p["strides"] or (1,) * len(p["start_indices"])
    return objs[0][tuple(slice(a, b, s) for a, b, s in zip(p["start_indices"], p["limit_indices"], strides))]


SHAPE_RULES = {
    "broadcast_in_dim": _shape_op(_broadcast_in_dim),
    "reshape": _shape_op(lambda o, p: o[0].reshape(p["new_sizes"])),
    "squeeze": _shape_op(lambda o, p: o[0].squeeze(tuple(p["dimensions"]))),
    "transpose": _shape_op(lambda o, p: o[0].transpose(p["permutation"])),
    "concatenate": _shape_op(lambda o, p: np.concatenate(o, axis=p["dimension"])),
    "stack": _shape_op(lambda o, p: np.stack(o, axis=p["axis"])),
    "slice": _shape_op(_slice),
    "rev": _shape_op(lambda o, p: np.flip(o[0], tuple(p["dimensions"]))),
}


def _fallback(eqn, ins, B):
    """`jax.vmap` of the primitive on its operands as (samples, *shape) arrays."""
    params = eqn.primitive.get_bind_params(eqn.params)
    args = [_stack(v, var.aval, B) if _batched(v) else v for v, var in zip(ins, eqn.invars)]
    axes = [0 if _batched(v) else None for v in ins]
    outs = jax.vmap(lambda *a: eqn.primitive.bind(*a, **params), in_axes=axes, out_axes=0, axis_size=B)(*args)
    return [Stacked(o) for o in (outs if eqn.primitive.multiple_results else [outs])]


# ------------------------------------------------------------------ scan

def _depends(jaxpr, batched_in):
    """Which outputs of `jaxpr` may depend on a batched input (a nested jaxpr's outputs on any of its)."""
    b = dict(zip(jaxpr.invars, batched_in))
    get = lambda v: False if isinstance(v, core.Literal) else b.get(v, False)  # noqa: E731
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "scan":
            p = eqn.params
            ins = [get(v) for v in eqn.invars]
            outs = _scan_batched(p["jaxpr"].jaxpr, ins, p["num_consts"], p["num_carry"])
        else:
            outs = [any(get(v) for v in eqn.invars)] * len(eqn.outvars)
        b.update(zip(eqn.outvars, outs))
    return [get(v) for v in jaxpr.outvars]


def _scan_batched(body, ins, nc, ncar):
    """Batchedness of a scan's (carry, ys): the fixed point over the carry."""
    carry = list(ins[nc:nc + ncar])
    while True:
        outs = _depends(body, ins[:nc] + carry + ins[nc + ncar:])
        new = [a or b for a, b in zip(carry, outs[:ncar])]
        if new == carry:
            return new + outs[ncar:]
        carry = new


def _pack(v, aval, batched, B):
    """A value in its carry form: plain; a `Soa` as its (B,) elements; else (B, *shape)."""
    if not batched:
        return [v]
    if _small(aval):
        els = _objects(v, aval).ravel()
        return [jnp.broadcast_to(jnp.asarray(e, aval.dtype), (B,)) for e in els]
    return [_stack(v, aval, B)]


def _unpack(leaves, aval, batched):
    """Inverse of `_pack`: consumes leaves from the iterator `leaves`."""
    if not batched:
        return next(leaves)
    if _small(aval):
        el = np.empty(aval.shape, object)
        for idx in np.ndindex(*aval.shape):
            el[idx] = next(leaves)
        return Soa(el)
    return Stacked(next(leaves))


def _scan(eqn, ins, B):
    p = eqn.params
    body, nc, ncar = p["jaxpr"], p["num_consts"], p["num_carry"]
    avals = [v.aval for v in body.jaxpr.invars]
    out_b = _scan_batched(body.jaxpr, [_batched(v) for v in ins], nc, ncar)
    carry_b, ys_b = out_b[:ncar], out_b[ncar:]
    consts, init, xs = ins[:nc], ins[nc:nc + ncar], ins[nc + ncar:]
    y_avals = [v.aval for v in body.jaxpr.outvars[ncar:]]
    c_avals = avals[nc:nc + ncar]
    xs_b = [_batched(x) for x in xs]
    xs_flat = [jnp.moveaxis(_stack(x, var.aval, B), 1, 0) if b else x
               for x, b, var in zip(xs, xs_b, eqn.invars[nc + ncar:])]
    init_flat = [leaf for v, a, b in zip(init, c_avals, carry_b) for leaf in _pack(v, a, b, B)]

    def f(carry, x):
        it = iter(carry)
        c = [_unpack(it, a, b) for a, b in zip(c_avals, carry_b)]
        xv = [Stacked(xi) if b else xi for xi, b in zip(x, xs_b)]
        outs = _eval(body.jaxpr, body.consts, list(consts) + c + xv, B)
        c_out = [leaf for v, a, b in zip(outs[:ncar], c_avals, carry_b) for leaf in _pack(v, a, b, B)]
        ys = [_stack(v, a, B) if b else v for v, a, b in zip(outs[ncar:], y_avals, ys_b)]
        return c_out, ys

    carry, ys = lax.scan(f, init_flat, xs_flat, length=p["length"], reverse=p["reverse"], unroll=p["unroll"])
    it = iter(carry)
    c = [_unpack(it, a, b) for a, b in zip(c_avals, carry_b)]
    return c + [Stacked(jnp.moveaxis(y, 0, 1)) if b else y for y, b in zip(ys, ys_b)]


RULES = {**{n: _elementwise for n in ELEMENTWISE}, **{n: _reduction for n in REDUCTIONS}, **SHAPE_RULES,
         "dot_general": _dot_general, "scan": _scan,
         "name": lambda eqn, ins, B: [ins[0]]}  # a label (`smallmat.reused`): the value itself
# Every primitive name this module looks up, the parameters its rules read, and what else of JAX's it
# relies on (with `smallmat.JAX_NAMES` and `smallmat.ATTRIBUTES`): tests/test_jax_internals.py checks
# them against the installed JAX.
PRIMITIVES = tuple(RULES) + tuple(INLINED)
PARAMS = {"dot_general": ("dimension_numbers",), "scan": ("jaxpr", "num_consts", "num_carry", "length", "reverse",
                                                          "unroll"),
          "broadcast_in_dim": ("shape", "broadcast_dimensions"), "reshape": ("new_sizes",),
          "squeeze": ("dimensions",), "transpose": ("permutation",), "concatenate": ("dimension",),
          "stack": ("axis",), "slice": ("start_indices", "limit_indices", "strides"), "rev": ("dimensions",),
          **{name: ("axes",) for name in REDUCTIONS}, **{name: (param,) for name, param in INLINED.items()}}
JAX_NAMES = ("jax.core.Tracer", "jax.dtypes.extended", "jax.dtypes.float0", "jax.dtypes.issubdtype")


def _eval(jaxpr, consts, args, B):
    def apply(eqn, ins):
        name = eqn.primitive.name
        with eqn.ctx.manager:
            if not any(_batched(v) for v in ins):
                outs = eqn.primitive.bind(*ins, **eqn.primitive.get_bind_params(eqn.params))
                return outs if eqn.primitive.multiple_results else [outs]
            if name in INLINED:
                inner = eqn.params[INLINED[name]]
                if isinstance(inner, core.ClosedJaxpr):
                    return _eval(inner.jaxpr, inner.consts, ins, B)
                return _eval(inner, (), ins, B)
            rule = RULES.get(name)
            small = name == "scan" or all(_small(v.aval) for v in eqn.invars + eqn.outvars)
            return rule(eqn, ins, B) if rule is not None and small else _fallback(eqn, ins, B)

    return evaluate(jaxpr, consts, args, apply)


def vmap(fn, in_axes=0):
    """`jax.vmap(fn, in_axes)` with the structure-of-arrays layout inside; in_axes: 0 or None per
    positional argument (a whole argument batched along its leading axis, or not). The outputs
    have the sample axis first, as `jax.vmap`'s."""
    def batched(*args):
        axes = in_axes if isinstance(in_axes, (tuple, list)) else (in_axes,) * len(args)
        leaves, kinds = [], []
        for a, ax in zip(args, axes):
            if ax not in (0, None):
                raise ValueError(f"soa.vmap: in_axes must be 0 or None, got {ax!r}")
            flat = jax.tree.leaves(a)
            leaves += flat
            kinds += [ax == 0] * len(flat)
        B = next(jnp.shape(x)[0] for x, k in zip(leaves, kinds) if k)
        one = [jax.ShapeDtypeStruct(jnp.shape(x)[1:] if k else jnp.shape(x), jnp.result_type(x))
               for x, k in zip(leaves, kinds)]
        tree = jax.tree.structure(args)
        per_sample = lambda *flat: fn(*jax.tree.unflatten(tree, flat))  # noqa: E731
        closed, out_shape = jax.make_jaxpr(per_sample, return_shape=True)(*one)
        ins = [Stacked(x) if k else x for x, k in zip(leaves, kinds)]
        outs = _eval(closed.jaxpr, closed.consts, ins, B)
        avals = [v.aval for v in closed.jaxpr.outvars]
        res = [_stack(v, a, B) for v, a in zip(outs, avals)]
        return jax.tree.unflatten(jax.tree.structure(out_shape), res)

    return batched


# ------------------------------------------------------------------ the batchings a study can choose

@dataclass(frozen=True)
class Batching:
    """How a study batches one sample's function (`solver.batching`). `vmap(fn, in_axes, one)` is
    `jax.vmap(fn, in_axes)` (in_axes 0 or None per argument), the outputs with the sample axis first;
    `one` is a traced 1 that the compiler cannot fold (an input of the compiled program), for a
    batching that needs one (`smallmat.materialize`).

    * "vmap" (the default): `jax.vmap` of the physics as written, XLA's own sin and cos: the reference.
    * "soa": the step rewritten by `smallmat.once` (sines and cosines by `fastmath`'s polynomials,
      each `reused` value and transcendental result computed once) and batched by this module's
      `vmap` (structure of arrays). The same numbers to round-off (Example 6.1, 64 samples × 10⁴ RK4
      steps: rms_error within 2e-12 relative of "vmap", max_error 1e-10, chatter_tv 5e-10, as far
      as either is from an independent NumPy RK4), and on XLA:CPU about ten times the throughput:
      mc4096's workload (benchmarks/mc4096.py: Example 6.1, per-sample disturbance amplitudes and
      phases, dt = 1e-4, float64), at 1024 samples × 1200 steps on 2 shared cores, best of 3: rk4
      3.2e6 sample-steps/s against 3.4e5 (9.4×), imex3 2.4e6 against 1.7e5 (14.7×); compilation
      about the same (10–12 s). A forward transform: custom derivative rules are not kept, so a
      gradient through a study's program is for "vmap".
    """

    name: str
    vmap: Callable
    summary: str


BATCHINGS = Registry("solver.batching")
BATCHINGS.register(Batching("vmap", lambda fn, in_axes, one: jax.vmap(fn, in_axes=in_axes),
                            "jax.vmap of the physics as written: the reference"))
BATCHINGS.register(Batching("soa", lambda fn, in_axes, one: vmap(once(fn, one), in_axes),
                            "structure of arrays (`vmap`), sines and cosines by polynomial and the step's "
                            "reused values computed once (`smallmat.once`): the same numbers to round-off, "
                            "about 10x the throughput on XLA:CPU"))
