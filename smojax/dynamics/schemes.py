"""Integration schemes as data: an explicit Runge–Kutta scheme is a Butcher tableau plus its order.

`step(scheme, ...)` in `smojax.dynamics.simulate` integrates plant and observer with any tableau. Each
scheme's real-axis stability limit is computed from its stability polynomial
R(z) = 1 + Σₖ zᵏ bᵀAᵏ⁻¹𝟙: the largest x with |R(−y)| ≤ 1 for all 0 ≤ y ≤ x (2 for Euler, 2.785 for
RK4). Inside the boundary layer the output error obeys σ̇ ≈ −(m·slope)σ with m = F C̄ Ē and
slope = ρ/δ for the paper's law (`injection`), so an explicit step is only stable for
dt·ρm/δ below that limit; past it the reconstruction chatters numerically and is an artefact of the
integrator (docs/paper-to-code.md, "Stiffness").

`semi_implicit` runs a tableau with both injections held over the step and solved implicitly at its
end (`injection.InjectionLaw.implicit`), and takes the quadrature weights of the fault's step mean
from the same tableau. A law without an implicit solution is injected explicitly instead, and the
tableau's limit applies again. Holding w over the step makes the sliding motion first order in dt.

`imex3` splits (4.2)–(4.3) additively, ż = F(ẑ) + Ē·w(σ(ẑ)): the smooth part F by the explicit
tableau of an implicit–explicit Runge–Kutta pair, the injections Ē·w by its diagonally implicit one,
each implicit stage's σ solved by the law's implicit form (Ascher, Ruuth and Spiteri, "Implicit–
explicit Runge–Kutta methods for time-dependent partial differential equations", Appl. Numer. Math.
25, 1997: the (4,4,3) pair). Third order by its tableaux (the reconstruction's rms_error on
Example 6.1 converges as dt^2.5, not dt¹), L-stable in the boundary layer, and the plant by the
explicit tableau of the same pair.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import jax
import numpy as np

from smojax.dynamics.injection import INJECTIONS
from smojax.registry import Registry

SCHEMES = Registry("solver.scheme")


@dataclass(frozen=True)
class ButcherTableau:
    """c (nodes), a (row i: the i coefficients of the earlier stages), b (weights); explicit only."""

    c: tuple
    a: tuple
    b: tuple

    def __post_init__(self):
        s = len(self.b)
        if len(self.c) != s or len(self.a) != s or any(len(r) != i for i, r in enumerate(self.a)):
            raise ValueError("ButcherTableau: c, b of length s and a of rows 0, 1, …, s−1 entries")
        if not math.isclose(sum(self.b), 1.0):
            raise ValueError("ButcherTableau: the weights b must sum to 1 (consistency)")

    @property
    def stages(self) -> int:
        return len(self.b)

    def matrix(self) -> np.ndarray:
        A = np.zeros((self.stages, self.stages))
        for i, row in enumerate(self.a):
            A[i, :i] = row
        return A

    def stability_polynomial(self) -> np.polynomial.Polynomial:
        """R(z) = 1 + Σₖ₌₁ˢ zᵏ bᵀAᵏ⁻¹𝟙: one step of y' = λy is y₁ = R(λ dt) y₀."""
        A, b = self.matrix(), np.asarray(self.b, float)
        v, coef = np.ones(self.stages), [1.0]
        for _ in range(self.stages):
            coef.append(float(b @ v))
            v = A @ v
        return np.polynomial.Polynomial(coef)

    def real_stability_limit(self) -> float:
        """The largest x such that |R(−y)| ≤ 1 for every y in [0, x]."""
        P = self.stability_polynomial()(np.polynomial.Polynomial([0.0, -1.0]))  # y ↦ R(−y)
        roots = np.concatenate([(P - 1).roots(), (P + 1).roots()])
        cands = np.sort(roots.real[(np.abs(roots.imag) < 1e-9) & (roots.real > 1e-12)])
        for r in cands:
            if abs(P(r * (1 + 1e-9) + 1e-12)) > 1.0:
                return float(r)
        return math.inf


@dataclass(frozen=True)
class AdditiveTableau:
    """An implicit–explicit Runge–Kutta pair y' = F(y) + G(y) with one c: stage i is
    yᵢ = y₀ + dt Σⱼ<ᵢ a_explicit[i][j] Fⱼ + dt Σⱼ≤ᵢ a_implicit[i][j] Gⱼ. Both parts stiffly accurate
    (their weights are their last rows, c = 1 there), so the step's end is the last stage; the first
    implicit column is zero, so G is never evaluated explicitly."""

    c: tuple
    a_explicit: tuple  # row i: the i coefficients of the earlier stages
    a_implicit: tuple  # row i: the i + 1 coefficients of the earlier stages and its own

    def __post_init__(self):
        s = len(self.c)
        E, I = self.matrices()
        if (any(len(r) != i for i, r in enumerate(self.a_explicit))
                or any(len(r) != i + 1 for i, r in enumerate(self.a_implicit))):
            raise ValueError("AdditiveTableau: explicit rows of 0, …, s−1 entries, implicit rows of 1, …, s")
        if not (np.allclose(E.sum(1), self.c) and np.allclose(I.sum(1), self.c) and math.isclose(self.c[-1], 1.0)
                and np.allclose(I[:, 0], 0.0) and s > 1):
            raise ValueError("AdditiveTableau: rows must sum to c, c ends at 1, the implicit first column is 0")

    @property
    def stages(self) -> int:
        return len(self.c)

    def matrices(self) -> tuple[np.ndarray, np.ndarray]:
        s = len(self.c)
        E, I = np.zeros((s, s)), np.zeros((s, s))
        for i, (re_, ri) in enumerate(zip(self.a_explicit, self.a_implicit)):
            E[i, :len(re_)], I[i, :len(ri)] = re_, ri
        return E, I

    def plant_tableau(self) -> ButcherTableau:
        """The explicit part as an explicit tableau: stages 1 … s−1, weights its last row (the
        last stage's F is never used)."""
        return ButcherTableau(c=self.c[:-1], a=self.a_explicit[:-1], b=self.a_explicit[-1])


@dataclass(frozen=True)
class Scheme:
    """An explicit Runge–Kutta scheme. `held_injection`: the injections are held over the step and
    solved at its end (semi-implicit) instead of being evaluated at every stage. `imex`: an
    implicit–explicit pair whose implicit part takes the injections (then `tableau` is its explicit
    part, which integrates the plant)."""

    name: str
    tableau: ButcherTableau
    order: int
    held_injection: bool = False
    differentiable: bool = True  # its step has gradients (`smojax tune` refuses a scheme without)
    imex: AdditiveTableau | None = None

    @cached_property
    def explicit_limit(self) -> float:
        return self.tableau.real_stability_limit()

    def implicit_for(self, law) -> bool:
        """Whether this scheme solves `law` implicitly (so that ρ/δ sets no limit on dt)."""
        return (self.held_injection or self.imex is not None) and law.implicit is not None

    def check_law(self, law) -> None:
        """An `imex` scheme solves each implicit stage for w and needs a law with an implicit form and
        no internal state (a stateful law's state would need its own stage equations)."""
        if self.imex is not None and (law.implicit is None or jax.tree.leaves(law.init(np.float64))):
            raise ValueError(f"solver.scheme = {self.name!r} needs an injection law with an implicit form and no "
                             f"internal state; {law.name!r} is not one: use solver.scheme = \"semi_implicit\"")

    def stability_limit(self, law) -> float | None:
        """|λ|dt bound of the boundary-layer mode under `law`; None where there is none."""
        return None if self.implicit_for(law) else self.explicit_limit

    @property
    def quadrature(self) -> tuple:
        """Weights of the fault's mean over a step, from the stage values (the tableau's b)."""
        return self.tableau.b


EULER = ButcherTableau(c=(0.0,), a=((),), b=(1.0,))
HEUN = ButcherTableau(c=(0.0, 1.0), a=((), (1.0,)), b=(0.5, 0.5))
RK4 = ButcherTableau(c=(0.0, 0.5, 0.5, 1.0), a=((), (0.5,), (0.0, 0.5), (0.0, 0.0, 1.0)),
                     b=(1 / 6, 1 / 3, 1 / 3, 1 / 6))

# Ascher, Ruuth and Spiteri (1997), §2.8: the four-stage, third-order pair (4,4,3), L-stable.
ARS443 = AdditiveTableau(
    c=(0.0, 1 / 2, 2 / 3, 1 / 2, 1.0),
    a_explicit=((), (1 / 2,), (11 / 18, 1 / 18), (5 / 6, -5 / 6, 1 / 2), (1 / 4, 7 / 4, 3 / 4, -7 / 4)),
    a_implicit=((0.0,), (0.0, 1 / 2), (0.0, 1 / 6, 1 / 2), (0.0, -1 / 2, 1 / 2, 1 / 2), (0.0, 3 / 2, -3 / 2, 1 / 2, 1 / 2)))

SCHEMES.register(Scheme("semi_implicit", RK4, order=4, held_injection=True))
SCHEMES.register(Scheme("imex3", ARS443.plant_tableau(), order=3, imex=ARS443))
SCHEMES.register(Scheme("rk4", RK4, order=4))
SCHEMES.register(Scheme("heun", HEUN, order=2))
SCHEMES.register(Scheme("euler", EULER, order=1))


def sliding_gains(design, dec) -> tuple[float, float]:
    """m₁ = F₁C̄₁₁Ē₁ and m₂ = F₂C̄₂₂Ē₂: how strongly each injection moves its σ (= ĒᵀPĒ > 0 under (4.8))."""
    m1 = float(np.asarray(design.F1 @ dec.C11 @ dec.E1).squeeze())
    m2 = float(np.asarray(design.F2 @ dec.C22 @ dec.E2).squeeze())
    return m1, m2


def boundary_layer_ratio(dt, m, rho, delta, law="smooth"):
    """|λ|dt of one boundary-layer mode σ̇ ≈ −(m·slope)σ: dt·|m|·slope(ρ, δ), i.e. dt·ρm/δ for the
    paper's law (5.6). `law`: an injection law or its name (`injection.INJECTIONS`). Arguments may
    be arrays (one per sample, or a mesh of a map); the one formula behind `stability_ratio`, the
    sweep's bounds and the stability curve of the sweep maps."""
    law = INJECTIONS[law] if isinstance(law, str) else law
    return dt * abs(m) * law.slope(rho, delta)


def stability_ratio(design, dec, dt, rho1=None, delta3=None, rho2=None, delta4=None, m=None):
    """|λ|dt of the two boundary-layer modes: dt·m₁·slope(ρ₁, δ₃) and dt·m₂·slope(ρ₂, δ₄)
    (dt·ρ₁m₁/δ₃ and dt·ρ₂m₂/δ₄ for the paper's law). Arguments may be arrays (one per sample);
    a missing one is the design's. `m` = (m₁, m₂) skips recomputing the sliding gains."""
    law = INJECTIONS[design.injection]
    m1, m2 = sliding_gains(design, dec) if m is None else m
    pick = lambda v, d: np.asarray(d if v is None else v, float)  # noqa: E731
    r1 = boundary_layer_ratio(dt, m1, pick(rho1, design.rho1), pick(delta3, design.delta3), law)
    r2 = boundary_layer_ratio(dt, m2, pick(rho2, design.rho2), pick(delta4, design.delta4), law)
    return r1, r2


def stability_warning(scheme_name: str, design, dec, dt, **kw) -> str | None:
    """A warning text when the scheme's dt is past its stability limit under the design's law."""
    scheme = SCHEMES[scheme_name]
    lim = scheme.stability_limit(INJECTIONS[design.injection])
    if lim is None:
        return None
    r1, r2 = (float(np.max(r)) for r in stability_ratio(design, dec, dt, **kw))
    bad = [(name, r) for name, r in (("σ₁: dt·ρ₁m₁/δ₃", r1), ("σ₂: dt·ρ₂m₂/δ₄", r2)) if r > lim]
    if not bad:
        return None
    worst = max(r1, r2)
    return (f"{scheme_name} at dt = {dt:g} is past its stability limit |λ|dt < {lim:.4g}: "
            + ", ".join(f"{name} = {r:.3g}" for name, r in bad)
            + f". The boundary-layer mode chatters numerically and the reconstruction is an artefact "
              f"of the integrator; use dt < {dt * lim / worst:.3g} or solver.scheme = \"semi_implicit\".")
