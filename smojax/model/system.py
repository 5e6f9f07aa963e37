"""The plant (2.1)–(2.2): ẋ = Ax + f(t, x, u) + E f_a + D d + Bu,  y = Cx.

`Plant` is the one description of a plant, for the paper's examples and for yours alike, in the
style of python-control's `nlsys`:

    Plant(name="motor", A=..., B=..., C=..., D=..., E=..., f=f, params={"J": 0.01}, states=("θ", "ω", "i"),
          outputs=("ω", "i"), u=None, doc="...")

* `f(t, x, u, params)` is the known nonlinearity of (2.1), written with `jax.numpy` (it is traced);
  it returns one entry per state. Left out, f = 0.
* The matrices are arrays, or come from one function `matrices(params) -> {"A": …, "E": …}` (so
  that physical parameters can change them); each of A, B, C, D, E is given exactly once.
* `params` are the physical parameters (name → nominal value). A study may perturb them
  (`system.physical.<name>`): the plant then runs with the perturbed values while the observer keeps
  the nominal ones.
* `u(t, y, params)` optionally replaces the config's `[input]` law; it is called with the nominal
  parameters (a controller knows the nominal plant only).
* `states` and `outputs` name the signals in tables and reports, `units` (one per state, e.g.
  "rad/s") label the figures' axes; `doc` describes the plant.

What the engine (`smojax.dynamics.simulate`) uses, for one sample: `build(params)` (A…E with jnp, traced
with the sample's parameters), `nonlinearity(t, x, u, params)`, `params` (the nominal
parameters), `input_law(t, y)` and `matrices()` (the nominal matrices as float64 NumPy, shapes
checked). `check()` traces f, u and the matrices once and raises `PlantError` naming the plant
file, the function and the fix when one of them is wrong.
"""
from __future__ import annotations

import inspect
import math
from dataclasses import dataclass, field
from typing import Callable, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from smojax.registry import ConfigError
from smojax.numerics.smallmat import matvec

MATRICES = ("A", "B", "C", "D", "E")


class AssumptionError(ValueError):
    """A condition of the paper fails; the message names the assumption and its numbers."""


class PlantError(ConfigError):
    """A plant definition is wrong (shapes, f, u, matrices); the message names the file, the
    function and the fix. A ConfigError: the CLI refuses it with exit code 2, writing nothing."""


@dataclass(frozen=True)
class InputLaw:
    """u(t, y) = amplitude·sin(frequency·t) − K y   (6.3), (6.15): a known input, measured y.

    The config's `[input]` law, used where the plant gives no `u` of its own."""

    amplitude: float = 0.0
    frequency: float = 1.0
    K: tuple = ()  # one row per input, p columns; () means no output feedback

    def __call__(self, t, y, params=None):
        u = self.amplitude * jnp.sin(self.frequency * t) * jnp.ones(1)
        if self.K:
            u = u - matvec(jnp.asarray(self.K), y)  # written out: a tiny dot under vmap is slow on XLA:CPU
        return u


def _zero_f(t, x, u, params):
    return jnp.zeros_like(x)


def where(fn) -> str:
    """'name (file, line N)' of a Python function, for error messages."""
    if fn is None:
        return "?"
    name = getattr(fn, "__qualname__", None) or getattr(fn, "__name__", None) or repr(fn)
    try:
        path = inspect.getsourcefile(fn)
        line = inspect.getsourcelines(fn)[1]
        return f"{name} ({path}, line {line})"
    except (TypeError, OSError):
        return name


@dataclass(frozen=True, eq=False, repr=False)
class Plant:
    """A plant of the paper's class (2.1)–(2.2) with a scalar actuator fault (module docstring)."""

    name: str
    A: object = None
    B: object = None
    C: object = None
    D: object = None
    E: object = None
    f: Callable | None = None
    params: Mapping[str, float] = field(default_factory=dict)
    states: tuple = ()
    outputs: tuple = ()
    units: tuple = ()
    u: Callable | None = None
    matrices_fn: Callable | None = None
    doc: str = ""
    source: str = ""   # where it was defined (a file, or "smojax.model.examples"), for messages and reports

    def __init__(self, name, A=None, B=None, C=None, D=None, E=None, f=None, params=None, states=(),
                 outputs=(), u=None, matrices=None, doc="", source="", units=()):
        if matrices is not None and not callable(matrices):
            raise PlantError(f"plant {name!r}: matrices= must be a function params -> {{'A': …, 'E': …}}, "
                             f"got {type(matrices).__name__}; give constant matrices as A=…, B=…")
        given = {k: v for k, v in zip(MATRICES, (A, B, C, D, E))}
        for k, v in given.items():
            if callable(v):
                raise PlantError(f"plant {name!r}: {k} is a function; give the matrices as arrays, or all "
                                 "parameter-dependent ones through one function matrices=fn(params) -> {…}")
        set_ = object.__setattr__
        set_(self, "name", str(name))
        for k, v in given.items():
            set_(self, k, None if v is None else np.asarray(v, dtype=np.float64))
        set_(self, "f", f)
        set_(self, "params", {str(k): v for k, v in dict(params or {}).items()})
        set_(self, "states", tuple(states))
        set_(self, "outputs", tuple(outputs))
        set_(self, "units", tuple(str(x) for x in units))
        set_(self, "u", u)
        set_(self, "matrices_fn", matrices)
        set_(self, "doc", inspect.cleandoc(doc) if doc else "")
        set_(self, "source", source)
        for k, v in self.params.items():
            if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)) or not math.isfinite(v):
                raise PlantError(f"plant {name!r}: parameter {k!r} = {v!r} must be a finite number "
                                 f"(params is {{name: nominal value}})")
        if matrices is None:
            missing = [k for k in MATRICES if given[k] is None]
            if missing:
                raise PlantError(f"plant {name!r}: {', '.join(missing)} missing; give A, B, C, D, E as arrays "
                                 "or a function matrices=fn(params) returning the missing ones")

    def __repr__(self):
        return (f"Plant({self.name!r}, n = {self.n}, params = {dict(self.params)}"
                + (f", from {self.source}" if self.source else "") + ")")

    # ---------------------------------------------------------------- building

    def replace(self, **kw) -> "Plant":
        cur = dict(name=self.name, **{k: getattr(self, k) for k in MATRICES}, f=self.f, params=self.params,
                   states=self.states, outputs=self.outputs, units=self.units, u=self.u, matrices=self.matrices_fn,
                   doc=self.doc, source=self.source)
        cur.update(kw)
        return Plant(**cur)

    def with_params(self, **overrides) -> "Plant":
        """The same plant with some nominal parameters changed; an unknown name is refused."""
        unknown = sorted(set(overrides) - set(self.params))
        if unknown:
            known = ", ".join(sorted(self.params)) or "none"
            raise ConfigError(f"system.physical: unknown parameter(s) {unknown} for plant {self.name!r}; "
                              f"known: {known}")
        return self.replace(params={**self.params, **{k: float(v) for k, v in overrides.items()}})

    def build(self, params: Mapping | None = None) -> dict:
        """{"A".."E": arrays, "params": the parameters} for `params` (default the nominal ones; jnp where
        traced)."""
        p = dict(self.params if params is None else params)
        out = {k: getattr(self, k) for k in MATRICES if getattr(self, k) is not None}
        if self.matrices_fn is not None:
            got = self.matrices_fn(p)
            if not isinstance(got, Mapping):
                raise PlantError(f"plant {self.name!r}: matrices function {where(self.matrices_fn)} returned "
                                 f"{type(got).__name__}; return a dict such as {{'A': …, 'E': …}}")
            extra = sorted(set(got) - set(MATRICES))
            twice = sorted(set(got) & set(out))
            if extra or twice:
                raise PlantError(f"plant {self.name!r}: matrices function {where(self.matrices_fn)} returned "
                                 + (f"unknown key(s) {extra} (allowed: A, B, C, D, E)" if extra else
                                    f"{twice}, also given as arrays; give each matrix once"))
            out.update(got)
        missing = [k for k in MATRICES if k not in out]
        if missing:
            raise PlantError(f"plant {self.name!r}: {', '.join(missing)} missing: neither given as arrays nor "
                             f"returned by {where(self.matrices_fn)}")
        out["params"] = p
        return out

    def nonlinearity(self, t, x, u, params):
        """f(t, x, u, params) of (2.1): the plant's own f, or zero where it has none."""
        return (self.f or _zero_f)(t, x, u, params)

    @property
    def state_names(self) -> tuple:
        return self.states

    @property
    def input_law(self) -> Callable:
        """u(t, y): the plant's own u with its nominal parameters, else the config's `[input]` law."""
        law = self.u or InputLaw()
        params = self.params
        return lambda t, y: law(t, y, params)

    @property
    def own_input(self) -> bool:
        """Whether the plant gives its own u (the config's [input] law is then not used)."""
        return self.u is not None and not isinstance(self.u, InputLaw)

    def matrices(self, params: Mapping | None = None) -> dict:
        """Nominal (or given) matrices as float64 NumPy arrays, shapes checked; "params": the parameters."""
        try:
            m = self.build(params)
            out = {k: np.atleast_2d(np.asarray(m[k], dtype=np.float64)) for k in "ABCD"}
            out["E"] = np.asarray(m["E"], dtype=np.float64).reshape(-1)
        except PlantError:
            raise
        except Exception as exc:  # noqa: BLE001  (user code: say where)
            raise PlantError(f"plant {self.name!r}{self._from()}: the matrices could not be built "
                             f"({type(exc).__name__}: {exc}); fix {where(self.matrices_fn) if self.matrices_fn else 'A…E'}") from None
        out["params"] = {k: float(v) for k, v in m["params"].items()}
        _check_shapes(out, self)
        return out

    @property
    def n(self) -> int:
        return self.matrices()["A"].shape[0]

    def _from(self) -> str:
        return f" ({self.source})" if self.source else ""

    # ---------------------------------------------------------------- checking user code

    def check(self) -> "Plant":
        """Trace the matrices, f and u once with the nominal parameters (as the engine will) and
        raise PlantError naming the function and the fix where one is wrong. Returns self."""
        m = self.matrices()
        n, nb, p = m["A"].shape[0], m["B"].shape[1], m["C"].shape[0]
        if self.states and len(self.states) != n:
            raise PlantError(f"plant {self.name!r}{self._from()}: states names {len(self.states)} signal(s) "
                             f"{list(self.states)} but A is {n}×{n}; give one name per state")
        if self.units and len(self.units) != n:
            raise PlantError(f"plant {self.name!r}{self._from()}: units gives {len(self.units)} unit(s) "
                             f"{list(self.units)} but A is {n}×{n}; give one unit per state (\"\" for none)")
        if self.outputs and len(self.outputs) != p:
            raise PlantError(f"plant {self.name!r}{self._from()}: outputs names {len(self.outputs)} signal(s) "
                             f"{list(self.outputs)} but C has {p} rows; give one name per output")
        params = {k: jnp.asarray(v, jnp.float64) for k, v in self.params.items()}
        if self.matrices_fn is not None:
            self._trace("matrices", self.matrices_fn, lambda pp: {k: v for k, v in self.build(pp).items()
                                                                   if k != "params"}, (params,), None)
        t = jnp.asarray(0.0)  # every argument traced, as in the engine
        if self.f is not None:
            self._trace("f(t, x, u, params)", self.f, lambda pp, t, x, u: self.f(t, x, u, pp),
                        (params, t, jnp.zeros(n), jnp.zeros(nb)), (n,))
        if self.u is not None and not isinstance(self.u, InputLaw):
            self._trace("u(t, y, params)", self.u, lambda pp, t, y: self.u(t, y, pp),
                        (params, t, jnp.zeros(p)), (nb,))
        return self

    def _trace(self, what, fn, call, args, shape):
        where_ = where(fn)
        head = f"plant {self.name!r}{self._from()}: {what} [{where_}]"
        try:
            out = jax.eval_shape(call, *args)
        except jax.errors.TracerBoolConversionError:
            raise PlantError(f"{head} uses a Python `if`/`and`/`or` on a traced value, which JAX cannot trace; "
                             "write the branch with jnp.where(cond, a, b) (or jax.lax.cond)") from None
        except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError,
                jax.errors.TracerIntegerConversionError) as exc:
            kind = type(exc).__name__
            raise PlantError(f"{head} converts a traced value to NumPy or a Python number ({kind}), e.g. "
                             "np.sin(x) or float(x); write it with jax.numpy (jnp.sin, jnp.abs, …) so "
                             "that it can be traced") from None
        except Exception as exc:  # noqa: BLE001  (user code)
            raise PlantError(f"{head} raised {type(exc).__name__}: {exc}; fix the function (it is called "
                             f"with t a scalar, x of shape (n,), u of shape (m,) and params a dict of the "
                             f"plant's parameters {sorted(self.params)})") from None
        if shape is None:
            return out
        leaves = jax.tree.leaves(out)
        if not isinstance(out, jax.ShapeDtypeStruct):
            raise PlantError(f"{head} returned {type(out).__name__}, not an array; return one array of "
                             f"shape {shape}, e.g. jnp.stack([...]) or jnp.array([...])" +
                             (f" (got {len(leaves)} pieces)" if leaves else ""))
        if tuple(out.shape) != shape:
            raise PlantError(f"{head} returns shape {tuple(out.shape)}, but the plant needs {shape} "
                             f"({'one entry per state' if what.startswith('f') else 'one entry per input'}); "
                             "return e.g. jnp.stack([...]) with that many entries")
        if not jnp.issubdtype(out.dtype, jnp.floating):
            raise PlantError(f"{head} returns dtype {out.dtype}; return floating-point values")
        return out

    def describe(self) -> dict:
        """Name, description, states, outputs, parameters: what reports and meta.json say of the plant."""
        m = self.matrices()
        n, p = m["A"].shape[0], m["C"].shape[0]
        return dict(name=self.name, doc=self.doc, source=self.source,
                    states=list(self.states) or [f"x{i + 1}" for i in range(n)],
                    outputs=list(self.outputs) or [f"y{i + 1}" for i in range(p)], units=list(self.units),
                    params=dict(m["params"]), nonlinear=self.f is not None, own_input=self.own_input)


def __getattr__(name):
    if name == "System":  # the old second name of Plant
        import warnings

        warnings.warn("smojax.System is Plant under an old name; use smojax.Plant", DeprecationWarning, stacklevel=2)
        return Plant
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _check_shapes(m, plant=None):
    A, B, C, D, E = (m[k] for k in "ABCDE")
    n = A.shape[0]
    problems = []
    if A.shape != (n, n):
        problems.append(f"A must be square, got {A.shape}")
    if B.shape[0] != n:
        problems.append(f"B must have n={n} rows, got {B.shape}")
    if C.shape[1] != n:
        problems.append(f"C must have n={n} columns, got {C.shape}")
    if D.shape[0] != n:
        problems.append(f"D must have n={n} rows, got {D.shape}")
    if E.shape != (n,):
        problems.append(f"E must be a vector of length n={n} (scalar fault), got {E.shape}")
    if problems:
        who = "system matrices" if plant is None else f"plant {plant.name!r}{plant._from()}: matrices"
        fix = ("" if plant is None else
               f"; fix {'the matrices function ' + where(plant.matrices_fn) if plant.matrices_fn else 'A, B, C, D, E'}"
               " so that A is n×n, B n×m, C p×n, D n×q and E has n entries")
        raise PlantError(f"{who}: " + "; ".join(problems) + fix)


def linear_system(A, B, C, D, E, name="custom", input_law=None) -> Plant:
    """A plant with f = 0 from constant matrices (for tests and custom TOML systems)."""
    return Plant(name=name, A=A, B=B, C=C, D=D, E=E, u=input_law)


def observability_matrix(A, C) -> np.ndarray:
    """[C; CA; …; CA^{n-1}]."""
    A = np.atleast_2d(A)
    C = np.atleast_2d(C)
    rows, blk = [], C
    for _ in range(A.shape[0]):
        rows.append(blk)
        blk = blk @ A
    return np.vstack(rows)


def is_observable(A, C, tol=1e-9) -> bool:
    O = observability_matrix(A, C)
    return np.linalg.matrix_rank(O, tol=tol * max(1.0, np.abs(O).max())) == np.atleast_2d(A).shape[0]
