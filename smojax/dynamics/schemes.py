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
        rows = [math.fsum(r) for r in self.a]
        if not np.allclose(rows, self.c, rtol=0.0, atol=1e-12):
            raise ValueError(f"ButcherTableau: each node cᵢ must be the sum of row i of a (the stage's time), "
                             f"got c = {tuple(self.c)} and row sums {tuple(rows)}")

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
    part, which integrates the plant). `order`: its tableau's order p, the error O(dtᵖ) of plant and
    observer while no injection acts (`injection_order` with it)."""

    name: str
    tableau: ButcherTableau
    order: int
    held_injection: bool = False
    differentiable: bool = True  # its step has gradients (`smojax tune` refuses a scheme without)
    imex: AdditiveTableau | None = None

    @property
    def injection_order(self) -> int:
        """The order in dt of a run while the injections act, what the convergence check reads its
        ratio of changes against (≈ 2ᵖ): a held injection makes the sliding motion first order in
        dt; otherwise the scheme's `order`."""
        return 1 if self.held_injection else self.order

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
            alt = implicit_alternative(self.name, law)
            raise ValueError(f"solver.scheme = {self.name!r} needs an injection law with an implicit form and no "
                             f"internal state; {law.name!r} is not one: use "
                             + (f"solver.scheme = \"{alt}\"" if alt else "an explicit scheme and a small dt"))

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


def sliding_gains(design, dec, E=None):
    """(m₁, m₂), mᵢ = FᵢC̄ᵢᵢEᵢ: how strongly the injection wᵢ moves σᵢ. E = None: Eᵢ = Ēᵢ, the
    direction wᵢ enters ż in (4.2)–(4.3), so m₁ = F₁C̄₁₁Ē₁ (= ĒᵀPĒ > 0 under (4.8)); else E, (2, n),
    is what w₁ and w₂ move ẑ by (the held injections' J = ∂ẑ⁺/∂w over a step ≈ dt·Ē), each read on its
    own block. NumPy or JAX arrays; elementwise products and a sum, so the scanned step fuses it."""
    n1 = dec.n1
    E1, E2 = (dec.E1, dec.E2) if E is None else (E[0, :n1], E[1, n1:])
    return ((design.F1[0][:, None] * dec.C11 * E1).sum(), (design.F2[0][:, None] * dec.C22 * E2).sum())


def boundary_layer_ratio(dt, m, rho, delta, law):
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


# the two boundary-layer modes and the formula of each one's |λ|/(its step) under the paper's law
MODES = (("σ₁", "ρ₁m₁/δ₃"), ("σ₂", "ρ₂m₂/δ₄"))


def implicit_alternative(scheme_name: str, law) -> str | None:
    """The first registered scheme other than `scheme_name` that solves `law` implicitly (so that
    ρ/δ sets no limit on dt) and accepts it (`Scheme.check_law`); None where there is none."""
    law = INJECTIONS[law] if isinstance(law, str) else law
    for s in SCHEMES.values():
        if s.name == scheme_name or not s.implicit_for(law):
            continue
        try:
            s.check_law(law)
        except ValueError:
            continue
        return s.name
    return None


@dataclass(frozen=True)
class StabilityWarning:
    """An explicit step past its stability limit: `scheme` at `step` (dt), the limit of |λ|·step,
    `past` = ((mode, formula, ratio), …) for the boundary-layer modes past it (`MODES`), the largest
    stable step and `alternative`, a registered scheme that solves the injection implicitly (None:
    none does for this law). Each caller words it for what steps (`text`, or its own)."""

    scheme: str
    step: float
    limit: float
    past: tuple
    stable_step: float
    alternative: str | None

    def ratios(self, step_name: str = "dt") -> str:
        """"σ₁: dt·ρ₁m₁/δ₃ = 15, …" for the modes past the limit."""
        return ", ".join(f"{mode}: {step_name}·{formula} = {r:.3g}" for mode, formula, r in self.past)

    def text(self) -> str:
        advice = (f" or solver.scheme = \"{self.alternative}\"" if self.alternative is not None
                  else " (no registered scheme solves this injection law implicitly)")
        return (f"{self.scheme} at dt = {self.step:g} is past its stability limit |λ|dt < {self.limit:.4g}: "
                f"{self.ratios()}. The boundary-layer mode chatters numerically and the reconstruction is an "
                f"artefact of the integrator; use dt < {self.stable_step:.3g}{advice}.")


def stability_warning(scheme_name: str, design, dec, dt, **kw) -> StabilityWarning | None:
    """The scheme's step dt past its stability limit under the design's law (None: it is not)."""
    scheme = SCHEMES[scheme_name]
    law = INJECTIONS[design.injection]
    lim = scheme.stability_limit(law)
    if lim is None:
        return None
    r = [float(np.max(x)) for x in stability_ratio(design, dec, dt, **kw)]
    past = tuple((mode, formula, ri) for (mode, formula), ri in zip(MODES, r) if ri > lim)
    if not past:
        return None
    return StabilityWarning(scheme=scheme_name, step=float(dt), limit=lim, past=past,
                            stable_step=float(dt) * lim / max(r), alternative=implicit_alternative(scheme_name, law))
