"""The observer as it runs on a controller: updated once per sample period Ts from the sampled
measurement, its injection held in between (`[observer] implementation = "sampled"`).

The plant is integrated continuously with the solver's scheme and dt; at each sample instant t_j the
observer (4.2)–(4.3) takes one step of length Ts from the measurement v_j = S y(t_j) and u_j, by one
of the registered discretisations (`DISCRETISATIONS`, `observer.discretisation`):

* euler:        ẑ_{j+1} = ẑ_j + Ts·ż̂(ẑ_j, v_j, w(σ_j)), the injection evaluated explicitly at σ_j;
                past Euler's limit Ts·|λ| = 2 of the boundary-layer mode (`EXPLICIT_LIMIT`) it chatters
                at the sample rate.
* implicit:     ẑ_{j+1} = ẑ⁰ + Ts·Ē w with ẑ⁰ the Euler step without injection and w solved from
                σ_{j+1} = F(C̄ẑ_{j+1} − v_j) = r + m·w(σ_{j+1}) (r = σ(ẑ⁰, v_j), m = Ts·FC̄Ē): the
                implicit discretisation of a sliding mode (Acary and Brogliato), which does not
                chatter at any Ts. It needs a law with an implicit solution (`InjectionLaw.implicit`).
* exact_linear: the observer's linear part A_o = [[A₁₁ − L₁C̄₁₁, A₁₂], [A₂₁, A₂₂ − L₂C̄₂₂]] by its
                matrix exponential, everything else (f̄, Bu, Lv and the explicit injection) held:
                ẑ_{j+1} = e^{A_o Ts} ẑ_j + Γ·(ż̂ − A_o ẑ_j), Γ = ∫₀^Ts e^{A_o s} ds.

What the controller outputs, and what the metrics compare with f_a(t) at every plant step, is the
law's reading of the w₁ of the last sample, held (a zero-order hold). With Ts = dt and the Euler
scheme for the plant, `euler` is the continuous observer under `solver.scheme = "euler"`.
"""
from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import jax.scipy.linalg

from smojax.dynamics.observer import observer_rhs, sigmas
from smojax.dynamics.schemes import EULER, sliding_gains
from smojax.registry import ConfigError, Registry

DISCRETISATIONS = Registry("observer.discretisation")
IMPLEMENTATIONS = Registry("observer.implementation")  # the config schema reads its names


@dataclass(frozen=True)
class Implementation:
    """How the observer runs: `observer.implementation`."""

    name: str
    summary: str


IMPLEMENTATIONS.register(Implementation("continuous", "integrated with the plant by solver.scheme"))
IMPLEMENTATIONS.register(Implementation("sampled", "updated once per observer.sample_period Ts by "
                                                   "observer.discretisation, its injection held in between"))
# Ts·|λ| bound of an update that evaluates the injection once per sample (forward Euler's tableau)
EXPLICIT_LIMIT = EULER.real_stability_limit()


def implicit_discretisation(current: str) -> str | None:
    """The first registered discretisation other than `current` without a stability limit (it solves
    the injection implicitly); None where there is none."""
    return next((d.name for d in DISCRETISATIONS.values() if d.stability_limit is None and d.name != current), None)


def linear_part(design, dec):
    """A_o of ż̂ = A_o ẑ + (f̄ + Bu + Lv + Ēw): the observer's state matrix with its output feedback."""
    top = jnp.concatenate([dec.A11 - design.L1 @ dec.C11, dec.A12], axis=1)
    bottom = jnp.concatenate([dec.A21, dec.A22 - design.L2 @ dec.C22], axis=1)
    return jnp.concatenate([top, bottom], axis=0)


@dataclass(frozen=True)
class Discretisation:
    """One observer update per sample: `update(ctx, zh, q, v, u, fbar_of) -> (ẑ⁺, q⁺, w, σ, held)`;
    `prepare(design, dec, Ts)` computes what is constant over a run (once per sample, outside the scan)."""

    name: str
    summary: str
    needs_implicit: bool = False
    stability_limit: float | None = EXPLICIT_LIMIT  # of Ts·|λ| of the boundary-layer mode (None: none)

    def prepare(self, design, dec, Ts):
        return ()

    def check(self, law) -> None:
        if self.needs_implicit and law.implicit is None:
            raise ConfigError(f"observer.discretisation = '{self.name}' solves the injection implicitly, but "
                              f"observer.injection = '{law.name}' has no implicit solution; use 'euler' or "
                              "'exact_linear', or a law such as 'smooth'")

    def update(self, design, dec, const, Ts, zh, q, v, u, fbar):
        raise NotImplementedError


def _explicit(design, dec, zh, q, v):
    law = design.law
    g = design.injection_params(0), design.injection_params(1)
    s = sigmas(design, dec, zh, v)
    w = tuple(law.explicit(si, gi, qi) for si, gi, qi in zip(s, g, q))
    dq = tuple(law.state_rhs(si, gi, qi) for si, gi, qi in zip(s, g, q))
    return s, w, dq


def _euler_q(q, dq, Ts):
    return jax.tree.map(lambda a, b: a + Ts * b, q, dq)


@DISCRETISATIONS.register
class _Euler(Discretisation):
    def __init__(self):
        super().__init__("euler", "explicit (forward) Euler, the injection evaluated at the sample")

    def update(self, design, dec, const, Ts, zh, q, v, u, fbar):
        s, w, dq = _explicit(design, dec, zh, q, v)
        dz = observer_rhs(design, dec, fbar, zh, v, u, *w)
        return zh + Ts * dz, _euler_q(q, dq, Ts), w, s, False


@DISCRETISATIONS.register
class _Implicit(Discretisation):
    def __init__(self):
        super().__init__("implicit", "Euler with the injection solved implicitly at the end of the sample",
                         needs_implicit=True, stability_limit=None)

    def update(self, design, dec, const, Ts, zh, q, v, u, fbar):
        law = design.law
        z0 = zh + Ts * observer_rhs(design, dec, fbar, zh, v, u, 0.0, 0.0)
        s = sigmas(design, dec, zh, v)
        r1, r2 = sigmas(design, dec, z0, v)
        m1, m2 = (Ts * m for m in sliding_gains(design, dec))
        w1, q1 = law.implicit(r1, m1, design.injection_params(0), q[0], Ts)
        w2, q2 = law.implicit(r2, m2, design.injection_params(1), q[1], Ts)
        E = jnp.concatenate([dec.E1 * w1, dec.E2 * w2])
        return z0 + Ts * E, (q1, q2), (w1, w2), s, True


@DISCRETISATIONS.register
class _ExactLinear(Discretisation):
    def __init__(self):
        super().__init__("exact_linear", "the linear part by its matrix exponential, the rest held over the sample")

    def prepare(self, design, dec, Ts):
        Ao = linear_part(design, dec)
        n = Ao.shape[0]
        # expm([[A, I], [0, 0]]·Ts) = [[e^{A Ts}, Γ], [0, I]] (Van Loan): Γ without inverting A_o
        big = jnp.zeros((2 * n, 2 * n), Ao.dtype).at[:n, :n].set(Ao).at[:n, n:].set(jnp.eye(n, dtype=Ao.dtype))
        E = jax.scipy.linalg.expm(big * Ts)
        return dict(Ao=Ao, Phi=E[:n, :n], Gamma=E[:n, n:])

    def update(self, design, dec, const, Ts, zh, q, v, u, fbar):
        s, w, dq = _explicit(design, dec, zh, q, v)
        rest = observer_rhs(design, dec, fbar, zh, v, u, *w) - const["Ao"] @ zh
        return const["Phi"] @ zh + const["Gamma"] @ rest, _euler_q(q, dq, Ts), w, s, False
