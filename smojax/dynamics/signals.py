"""Fault f_a(t), disturbance d(t) and measurement noise as pure JAX functions of time.

The *kind* of a fault or of the noise is a registered object, chosen once per study (static); its
numbers are array leaves of the params pytree, so that a study can vary them per sample. Each fault
kind also states its bound γ₂ ≥ |f_a(t)| of Assumption 2.4, the one place that bound is computed.
"""
from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from smojax.registry import Param, Registry

# The numbers of every fault kind (config keys fault.<name>, per-sample leaves of params["fault"]).
FAULT_PARAMS = dict(
    amplitude=Param(1.0, doc="a, in the fault's unit"),
    t0=Param(0.0, lo=0.0, doc="[s] onset"),
    frequency=Param(1.0, doc="[rad/s] ω"),
    phase=Param(0.0, doc="[rad]"),
    growth=Param(0.0, doc="[1/s] of exp_sin"),
    duration=Param(1.0, lo=0.0, strict=True, doc="[s] of ramp's rise, of intermittent's pulse"),
    period=Param(2.0, lo=0.0, strict=True, doc="[s] of intermittent"),
)
FAULT_DEFAULTS = {k: p.default for k, p in FAULT_PARAMS.items()}

FAULTS = Registry("fault.kind")
NOISES = Registry("noise.kind")


@dataclass(frozen=True)
class FaultKind:
    """f_a(t) = shape(p, t, u) for t ≥ t0, 0 before. Numbers: amplitude a, onset t0, frequency ω in
    rad/s, phase, growth, duration, period (`FAULT_DEFAULTS`)."""

    name: str
    formula: str

    def shape(self, p: dict, t, u):
        raise NotImplementedError

    def __call__(self, p: dict, t, u):
        return jnp.where(t >= p["t0"], self.shape(p, t, u), 0.0)

    def bound(self, p: dict, t_final: float):
        """γ₂ of Assumption 2.4, a bound of |f_a| over [t0, t_final] (NumPy; leaves may be arrays),
        and how it was obtained."""
        return np.abs(np.asarray(p["amplitude"], float)), "|a|"


@FAULTS.register
class _None(FaultKind):
    def __init__(self):
        super().__init__("none", "0")

    def shape(self, p, t, u):
        return jnp.zeros_like(t)

    def bound(self, p, t_final):
        return np.zeros_like(np.asarray(p["amplitude"], float)), "no fault"


@FAULTS.register
class _SinU(FaultKind):
    def __init__(self):
        super().__init__("sin_u", "a·sin(u(t))   (Example 6.1, first case)")

    def shape(self, p, t, u):
        return p["amplitude"] * jnp.sin(u[0])


@FAULTS.register
class _Sin(FaultKind):
    def __init__(self):
        super().__init__("sin", "a·sin(ω t + phase)   (Example 6.1 second case, ω = 0.5; (6.12), ω = 3)")

    def shape(self, p, t, u):
        return p["amplitude"] * jnp.sin(p["frequency"] * t + p["phase"])


@FAULTS.register
class _ExpSin(FaultKind):
    def __init__(self):
        super().__init__("exp_sin", "a·exp(growth·t)·sin(ω t)   (Example 6.1 third case: 0.5, 0.25, 10)")

    def shape(self, p, t, u):
        return p["amplitude"] * jnp.exp(p["growth"] * t) * jnp.sin(p["frequency"] * t)

    def bound(self, p, t_final):
        g = np.asarray(p["growth"], float)
        t = np.where(g > 0, t_final, np.asarray(p["t0"], float))  # |a|e^{gt} is largest at an end of [t0, t_final]
        return np.abs(np.asarray(p["amplitude"], float)) * np.exp(g * t), "|a|·exp(growth·t) at t = t_final (growth > 0) or t0"


@FAULTS.register
class _Step(FaultKind):
    def __init__(self):
        super().__init__("step", "a")

    def shape(self, p, t, u):
        return p["amplitude"] * jnp.ones_like(t)


@FAULTS.register
class _Ramp(FaultKind):
    def __init__(self):
        super().__init__("ramp", "a·min((t − t0)/duration, 1): rises to a in `duration` seconds, then holds")

    def shape(self, p, t, u):
        return p["amplitude"] * jnp.clip((t - p["t0"]) / p["duration"], 0.0, 1.0)


@FAULTS.register
class _Intermittent(FaultKind):
    def __init__(self):
        super().__init__("intermittent", "a while (t − t0) mod period < duration")

    def shape(self, p, t, u):
        return p["amplitude"] * (jnp.mod(t - p["t0"], p["period"]) < p["duration"])


def fault(kind: str, p: dict, t, u):
    """f_a(t) of the registered fault kind `kind`."""
    return FAULTS[kind](p, t, u)


def disturbance_terms(p: dict) -> dict:
    """The per-sample constants of d(t) (`disturbance`), computed once outside the time loop:
    Σᵢ aᵢ sin(ωᵢt + φᵢ) = Σᵢ sin(ωᵢt)·aᵢcos φᵢ + cos(ωᵢt)·aᵢsin φᵢ. Where ω is the same for every
    sample (and t always is), sin(ωᵢt) and cos(ωᵢt) are then shared by the whole batch under `vmap`,
    and no per-sample transcendental is left; a per-sample ω gives the same d(t) at two of them."""
    a, ph = p["amplitude"], p["phase"]
    return dict(frequency=p["frequency"], sin_weight=a * jnp.cos(ph), cos_weight=a * jnp.sin(ph))


def disturbance(p: dict, t):
    """d(t) = Σᵢ aᵢ sin(ωᵢ t + φᵢ) per component; leaves of shape (q, K) (rad/s, rad). `p` holds
    amplitude, frequency and phase, or `disturbance_terms` of them."""
    if "sin_weight" not in p:
        p = disturbance_terms(p)
    wt = p["frequency"] * t
    return jnp.sum(jnp.sin(wt) * p["sin_weight"] + jnp.cos(wt) * p["cos_weight"], axis=-1)


@dataclass(frozen=True)
class NoiseKind:
    """Measurement noise of one sensor sample: amplitude × a unit draw from key (p_out values), the
    same over every step of the sample. A kind with a memory (coloured noise) overrides `advance`."""

    name: str
    draw: object  # (key, shape) -> unit draw, or None for no noise

    def first(self, p: dict, key, p_out: int):
        """The noise of sensor sample 0."""
        return self.at(p, key, 0, p_out)

    def at(self, p: dict, key, index, p_out: int):
        """The noise of sensor sample `index` of a memoryless kind: fold_in(key, index), so it does not
        depend on batching or on dt."""
        if self.draw is None:
            return jnp.zeros(p_out)
        return p["amplitude"] * self.draw(jax.random.fold_in(key, index), (p_out,))

    def advance(self, prev, p: dict, key, index, new):
        """The noise of the next step, in sensor sample `index` (`new`: that sample begins there)."""
        return self.at(p, key, index, prev.shape[0])


NOISES.register(NoiseKind("none", None))
NOISES.register(NoiseKind("uniform", lambda k, shape: jax.random.uniform(k, shape, minval=-1.0, maxval=1.0)))
NOISES.register(NoiseKind("gaussian", lambda k, shape: jax.random.normal(k, shape)))


@NOISES.register
class _Coloured(NoiseKind):
    """Band-limited noise: Gaussian white noise through a first-order low-pass of −3 dB bandwidth
    `bandwidth` [Hz], sampled exactly at the sensor period Ts: n_{j+1} = a·n_j + √(1 − a²)·amplitude·ξ_j,
    a = exp(−2π·bandwidth·Ts). Stationary from the first sample on (standard deviation `amplitude`)."""

    def __init__(self):
        super().__init__("coloured", lambda k, shape: jax.random.normal(k, shape))

    def advance(self, prev, p, key, index, new):
        a = jnp.exp(-2 * jnp.pi * p["bandwidth"] * p["sample_period"])
        fresh = a * prev + jnp.sqrt(1 - a * a) * self.at(p, key, index, prev.shape[0])
        return jnp.where(new, fresh, prev)


def noise(kind: str, p: dict, key, index, p_out: int):
    """Measurement noise for sensor sample `index` of a memoryless kind, the same for every stage of
    a step. uniform: in [−amplitude, amplitude];  gaussian: standard deviation `amplitude`.
    Each sample's value comes from fold_in(key, index), so it does not depend on batching."""
    return NOISES[kind].at(p, key, index, p_out)
