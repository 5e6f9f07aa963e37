"""The two sliding-mode observers (4.2)–(4.3) and their gains.

`Design` is a pytree: its gains and switching parameters are array leaves (they may vary per sample
and be differentiated), the injection law's name is static. ρ₁ ρ₂ δ₃ δ₄ live here and only here.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from smojax.model.decoupling import Decoupled
from smojax.dynamics.injection import INJECTIONS
from smojax.numerics.smallmat import matvec as mv

GAINS = ("L1", "L2", "F1", "F2", "rho1", "rho2", "delta3", "delta4", "tau", "k1", "k2")


@dataclass(frozen=True)
class Design:
    """Observer gains of (4.2)–(4.8) and the injection parameters.

    L1: (n₁, p₁), L2: (q, q), F1: (1, p₁), F2: (1, q); rho1, rho2, delta3, delta4 scalars.
    tau: the time constant of a law's reading filter; k1, k2: (2,) super-twisting gains of w₁, w₂.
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
    tau: float = 0.01
    k1: np.ndarray = (0.0, 0.0)
    k2: np.ndarray = (0.0, 0.0)

    def __post_init__(self):
        INJECTIONS[self.injection]  # an unknown name is an error that lists the registered laws

    @property
    def law(self):
        return INJECTIONS[self.injection]

    def injection_params(self, i: int) -> dict:
        """The parameters `g` of injection i (0: w₁ with ρ₁ δ₃, 1: w₂ with ρ₂ δ₄) that a law takes."""
        return dict(rho=(self.rho1, self.rho2)[i], delta=(self.delta3, self.delta4)[i], tau=self.tau,
                    k1=self.k1[i], k2=self.k2[i])

    def astype(self, dtype, xp=jnp) -> "Design":
        """The same design with every number an array of `dtype` (`xp` = jnp, or np on the host)."""
        return dataclasses.replace(self, **{k: xp.asarray(getattr(self, k), dtype) for k in GAINS})


jax.tree_util.register_dataclass(Design, data_fields=list(GAINS), meta_fields=["injection"])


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
