"""What of JAX's program format the jaxpr interpreters (`smallmat.once`, `soa.vmap`) rely on exists in
the installed JAX: every primitive name they look up, the parameters they read, the JAX names they
import and the attributes of equations, primitives and jaxprs. The lists are the modules' own
(PRIMITIVES, PARAMS, JAX_NAMES, ATTRIBUTES), so they cannot go stale; pyproject.toml bounds JAX to
one minor version, and a JAX that renames any of these fails here, in one place."""
import gc
import importlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax
from jax.ad_checkpoint import checkpoint_name
from jax.extend import core

from smojax.numerics import smallmat, soa

MODULES = (smallmat, soa)


def _primitive_names() -> set[str]:
    """The names of every primitive JAX has defined (its primitives are module-level objects)."""
    return {o.name for o in gc.get_objects() if isinstance(o, core.Primitive)}


def _resolve(dotted: str):
    """`a.b.C` as the attribute C of the module a.b (or of a deeper attribute chain)."""
    parts = dotted.split(".")
    for i in range(len(parts) - 1, 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:i]))
        except ImportError:
            continue
        for name in parts[i:]:
            obj = getattr(obj, name)
        return obj
    raise ImportError(dotted)


@pytest.mark.parametrize("module", MODULES, ids=lambda m: m.__name__)
def test_every_primitive_name_looked_up_exists(module):
    names = _primitive_names()
    wanted = set(module.PRIMITIVES) | set(module.PARAMS)
    assert wanted <= names, f"{module.__name__}: no primitive named {sorted(wanted - names)} in JAX {jax.__version__}"


@pytest.mark.parametrize("dotted", sorted({n for m in MODULES for n in m.JAX_NAMES}))
def test_every_jax_name_used_exists(dotted):
    assert _resolve(dotted) is not None


def _vjp_twice():
    @jax.custom_vjp
    def f(x):
        return 2 * x
    f.defvjp(lambda x: (2 * x, None), lambda _, g: (2 * g,))
    return f


# A function of one (3,) float64 argument whose program has each primitive of the PARAMS tables.
TRACES = {
    "sin": jnp.sin, "cos": jnp.cos, "name": lambda x: checkpoint_name(x, "label"),
    "scan": lambda x: lax.scan(lambda c, k: (c + k, c), x, jnp.ones((2, 3))),
    "jit": jax.jit(jnp.tanh),
    "custom_jvp_call": jax.nn.relu, "custom_vjp_call": _vjp_twice(), "remat2": jax.checkpoint(jnp.sin),
    "dot_general": lambda x: jnp.ones((2, 3)) @ x, "broadcast_in_dim": lambda x: jnp.broadcast_to(x, (2, 3)),
    "reshape": lambda x: x.reshape(3, 1), "squeeze": lambda x: jnp.squeeze(x[None]), "transpose": lambda x: x[None].T,
    "concatenate": lambda x: jnp.concatenate([x, x]), "stack": lambda x: jnp.stack([x, x]),
    "slice": lambda x: x[1:], "rev": jnp.flip, "reduce_sum": jnp.sum, "reduce_max": jnp.max, "reduce_min": jnp.min,
    "reduce_prod": jnp.prod, "reduce_and": lambda x: jnp.all(x > 0), "reduce_or": lambda x: jnp.any(x > 0),
}


def _eqns(jaxpr):
    for e in jaxpr.eqns:
        yield e
        for v in e.params.values():
            inner = getattr(v, "jaxpr", v)
            if hasattr(inner, "eqns"):
                yield from _eqns(inner)


@pytest.mark.parametrize("prim, params", sorted({(p, ps) for m in MODULES for p, ps in m.PARAMS.items()}))
def test_the_parameters_read_are_those_of_the_primitive(prim, params):
    """The primitive, traced from a function that makes it, has the parameters the rules read."""
    assert prim in TRACES, f"add a function whose program has {prim!r} to TRACES"
    closed = jax.make_jaxpr(TRACES[prim])(np.arange(1.0, 4.0))
    found = [e for e in _eqns(closed.jaxpr) if e.primitive.name == prim]
    assert found, f"{prim!r} is no longer in the program of its function (renamed?)"
    missing = [k for k in params if k not in found[0].params]
    assert not missing, f"{prim!r} has no parameter {missing} (it has {sorted(found[0].params)})"


def test_the_attributes_read_of_equations_primitives_and_jaxprs_exist():
    closed = jax.make_jaxpr(lambda x: jnp.sin(x) + 1.0)(np.float64(0.5))
    eqn = closed.jaxpr.eqns[0]
    literal = next(v for e in closed.jaxpr.eqns for v in e.invars if isinstance(v, core.Literal))
    objects = {"eqn": eqn, "primitive": eqn.primitive, "jaxpr": closed.jaxpr, "closed_jaxpr": closed,
               "var": eqn.outvars[0], "literal": literal}
    assert set(smallmat.ATTRIBUTES) == set(objects)
    for kind, attrs in smallmat.ATTRIBUTES.items():
        for dotted in attrs:
            obj = objects[kind]
            for part in dotted.split("."):
                assert hasattr(obj, part), f"a {kind} has no {dotted!r} in JAX {jax.__version__}"
                obj = getattr(obj, part)
    assert isinstance(closed, core.ClosedJaxpr)
    with eqn.ctx.manager:  # a context manager
        pass
