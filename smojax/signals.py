"""Fault f_a(t), disturbance d(t) and measurement noise as pure JAX functions of time.

The *kind* of each signal is static (chosen once per study); its numbers are array leaves of a
parameter dict, so that a study can vary them per sample.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

FAULT_KINDS = ("none", "sin_u", "sin", "exp_sin", "step", "ramp", "intermittent")
FAULT_DEFAULTS = dict(amplitude=1.0, t0=0.0, frequency=1.0, phase=0.0, growth=0.0,
                      duration=1.0, period=2.0)
NOISE_KINDS = ("none", "uniform", "gaussian")


def fault(kind: str, p: dict, t, u):
    """Actuator fault f_a(t), zero before the onset t0.

    kinds (amplitude a, onset t0, frequency ω in rad/s):
      none          0
      sin_u         a·sin(u(t))                      Example 6.1, first case
      sin           a·sin(ω t + phase)               Example 6.1 second case (ω = 0.5), (6.12) (ω = 3)
      exp_sin       a·exp(growth·t)·sin(ω t)         Example 6.1 third case (0.5, 0.25, 10)
      step          a
      ramp          a·min((t − t0)/duration, 1)      rises to a in `duration` seconds, then holds
      intermittent  a while (t − t0) mod period < duration
    """
    a, t0 = p["amplitude"], p["t0"]
    on = t >= t0
    if kind == "none":
        val = jnp.zeros_like(t)
    elif kind == "sin_u":
        val = a * jnp.sin(u[0])
    elif kind == "sin":
        val = a * jnp.sin(p["frequency"] * t + p["phase"])
    elif kind == "exp_sin":
        val = a * jnp.exp(p["growth"] * t) * jnp.sin(p["frequency"] * t)
    elif kind == "step":
        val = a * jnp.ones_like(t)
    elif kind == "ramp":
        val = a * jnp.clip((t - t0) / p["duration"], 0.0, 1.0)
    elif kind == "intermittent":
        val = a * (jnp.mod(t - t0, p["period"]) < p["duration"])
    else:
        raise ValueError(f"unknown fault kind {kind!r}; choose one of {FAULT_KINDS}")
    return jnp.where(on, val, 0.0)


def disturbance(p: dict, t):
    """d(t) = Σᵢ aᵢ sin(ωᵢ t + φᵢ) per component; leaves of shape (q, K) (rad/s, rad)."""
    return jnp.sum(p["amplitude"] * jnp.sin(p["frequency"] * t + p["phase"]), axis=-1)


def noise(kind: str, p: dict, key, index, p_out: int):
    """Measurement noise for sensor sample `index`, the same for every stage of a step.

    uniform: in [−amplitude, amplitude];  gaussian: standard deviation `amplitude`.
    Each sample's value comes from fold_in(key, index), so it does not depend on batching.
    """
    if kind == "none":
        return jnp.zeros(p_out)
    k = jax.random.fold_in(key, index)
    if kind == "uniform":
        r = jax.random.uniform(k, (p_out,), minval=-1.0, maxval=1.0)
    elif kind == "gaussian":
        r = jax.random.normal(k, (p_out,))
    else:
        raise ValueError(f"unknown noise kind {kind!r}; choose one of {NOISE_KINDS}")
    return p["amplitude"] * r
