"""The plant (2.1)–(2.2): ẋ = Ax + f(x,u,t) + E f_a + D d + Bu,  y = Cx.

A `System` holds the nominal matrices (NumPy, float64) and a JAX nonlinearity. The matrices and
the nonlinearity's coefficients are produced by `build(physical)` from a dict of physical
parameters, so that a study can run a perturbed plant (model mismatch) while the observer keeps the
nominal model: `build` is written with `jax.numpy` and is traced per sample.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Mapping

import jax.numpy as jnp
import numpy as np


class AssumptionError(ValueError):
    """A condition of the paper fails; the message names the assumption and its numbers."""


# f(x, u, t, coeffs) -> R^n ; coeffs is the dict returned by build()["coeffs"].
Nonlinearity = Callable[[jnp.ndarray, jnp.ndarray, jnp.ndarray, Mapping], jnp.ndarray]


@dataclass(frozen=True)
class InputLaw:
    """u(t, y) = amplitude·sin(frequency·t) − K y   (6.3), (6.15): a known input, measured y."""

    amplitude: float = 0.0
    frequency: float = 1.0
    K: tuple = ()  # one row per input, p columns; () means no output feedback

    def __call__(self, t, y):
        u = self.amplitude * jnp.sin(self.frequency * t) * jnp.ones(1)
        if self.K:
            u = u - jnp.asarray(self.K) @ y
        return u


@dataclass(frozen=True)
class System:
    """Nominal plant of (2.1)–(2.2) with a scalar actuator fault.

    build(physical) returns {"A","B","C","D","E": arrays, "coeffs": dict} with jnp operations, so
    the same function gives the nominal model (NumPy, once) and a perturbed plant (JAX, per sample).
    """

    name: str
    build: Callable[[Mapping[str, float]], dict]
    nonlinearity: Nonlinearity
    physical: Mapping[str, float] = field(default_factory=dict)
    input_law: InputLaw = InputLaw()
    state_names: tuple = ()

    def matrices(self, physical: Mapping[str, float] | None = None) -> dict:
        """Nominal (or given) matrices as float64 NumPy arrays, shapes checked."""
        m = self.build(dict(self.physical if physical is None else physical))
        out = {k: np.atleast_2d(np.asarray(m[k], dtype=np.float64)) for k in "ABCD"}
        out["E"] = np.asarray(m["E"], dtype=np.float64).reshape(-1)
        out["coeffs"] = {k: float(v) for k, v in m.get("coeffs", {}).items()}
        _check_shapes(out)
        return out

    @property
    def n(self) -> int:
        return self.matrices()["A"].shape[0]


def _check_shapes(m):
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
        raise ValueError("system matrices: " + "; ".join(problems))


def linear_system(A, B, C, D, E, name="custom", input_law=InputLaw()) -> System:
    """A plant with f = 0 from constant matrices (for tests and custom TOML systems)."""
    mats = {k: np.asarray(v, dtype=np.float64) for k, v in dict(A=A, B=B, C=C, D=D, E=E).items()}

    def build(physical):
        return dict(mats, coeffs={})

    def f(x, u, t, coeffs):
        return jnp.zeros_like(x)

    return System(name=name, build=build, nonlinearity=f, input_law=input_law)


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
