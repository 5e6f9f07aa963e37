"""The two sliding-mode observers (4.2)–(4.3) and their gains.

`Design` is a pytree: its gains and switching parameters are array leaves (they may vary per sample
and be differentiated), the injection law's name is static. ρ₁ ρ₂ δ₃ δ₄ live here and only here; the
laws' own parameters (τ, k₁, k₂, a plugin's) in `law_params`, as the laws declare them.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from smojax.model.decoupling import Decoupled
from smojax.dynamics.injection import INJECTIONS, declared_params
from smojax.numerics.smallmat import matvec as mv

GAINS = ("L1", "L2", "F1", "F2", "rho1", "rho2", "delta3", "delta4")


@dataclass(frozen=True)
class Design:
    """Observer gains of (4.2)–(4.8) and the injection parameters.

    L1: (n₁, p₁), L2: (q, q), F1: (1, p₁), F2: (1, q); rho1, rho2, delta3, delta4 scalars.
    law_params: {name: value} of every parameter the registered laws declare (`InjectionLaw.params`),
      e.g. tau (a reading filter's time constant), k1, k2 ((2,) super-twisting gains of w₁, w₂); one
      left out takes its default (zeros where it has none). Read as attributes: `design.tau`.
    injection: the name of a registered law (`injection.INJECTIONS`), applied to both injections;
      "smooth" injects w_σ of (5.6) as Example 6.1's (6.7) does, "discontinuous" injects w of
      (4.4)/(4.5) as the general observer (4.2)–(4.3) does.
    """

    L1: np.ndarray
    L2: np.ndarray
    F1: np.ndarray
    F2: np.ndarray
    rho1: float
    rho2: float
    delta3: float
    delta4: float
    injection: str = "smooth"
    law_params: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        INJECTIONS[self.injection]  # an unknown name is an error that lists the registered laws
        missing = {k: p.fill() for k, p in declared_params().items() if k not in self.law_params}
        if missing:
            object.__setattr__(self, "law_params", {**self.law_params, **missing})

    def __getattr__(self, name):  # a law's parameter: design.tau, design.k1
        try:
            return self.__dict__["law_params"][name]
        except KeyError:
            raise AttributeError(f"Design has no attribute {name!r}") from None

    @property
    def law(self):
        return INJECTIONS[self.injection]

    def injection_params(self, i: int) -> dict:
        """The parameters `g` of injection i (0: w₁ with ρ₁ δ₃, 1: w₂ with ρ₂ δ₄) that a law takes."""
        decl = declared_params()
        own = {k: v[i] if k in decl and decl[k].per_injection else v for k, v in self.law_params.items()}
        return dict(rho=(self.rho1, self.rho2)[i], delta=(self.delta3, self.delta4)[i], **own)

    def astype(self, dtype, xp=jnp) -> "Design":
        """The same design with every number an array of `dtype` (`xp` = jnp, or np on the host)."""
        return dataclasses.replace(self, **{k: xp.asarray(getattr(self, k), dtype) for k in GAINS},
                                   law_params={k: xp.asarray(v, dtype) for k, v in self.law_params.items()})


jax.tree_util.register_dataclass(Design, data_fields=[*GAINS, "law_params"], meta_fields=["injection"])


def check_shapes(design: Design, dec: Decoupled):
    want = dict(L1=(dec.n1, dec.p1), L2=(dec.q, dec.q), F1=(1, dec.p1), F2=(1, dec.q))
    bad = [f"{k} must be {r}×{c}, got shape {np.shape(getattr(design, k))}"
           for k, (r, c) in want.items() if np.shape(getattr(design, k)) != (r, c)]
    if bad:
        raise ValueError("observer gains: " + "; ".join(bad) +
                         f" (n₁ = {dec.n1}, p₁ = {dec.p1}, q = {dec.q} for this system)")


def sigmas(design: Design, dec: Decoupled, zh, v):
    """σ₁ = F₁(v̂₁ − v₁) (4.20) and σ₂ = F₂(v̂₂ − v₂), scalars."""
    n1, p1 = dec.n1, dec.p1
    s1 = mv(design.F1, mv(dec.C11, zh[:n1]) - v[:p1])
    s2 = mv(design.F2, mv(dec.C22, zh[n1:]) - v[p1:])
    return s1[0], s2[0]


def observer_rhs(design: Design, dec: Decoupled, fbar, zh, v, u, w1, w2):
    """ż̂ of (4.2)–(4.3) for given injections w₁, w₂ and known nonlinearity f̄ = T f(T⁻¹ẑ, u, t)."""
    n1, p1 = dec.n1, dec.p1
    z1, z2 = zh[:n1], zh[n1:]
    e1 = v[:p1] - mv(dec.C11, z1)
    e2 = v[p1:] - mv(dec.C22, z2)
    dz1 = mv(dec.A11, z1) + mv(dec.A12, z2) + fbar[:n1] + mv(dec.B1, u) + dec.E1 * w1 + mv(design.L1, e1)
    dz2 = mv(dec.A21, z1) + mv(dec.A22, z2) + fbar[n1:] + mv(dec.B2, u) + dec.E2 * w2 + mv(design.L2, e2)
    return jnp.concatenate([dz1, dz2])
