"""The sensor between the plant's output and the observer (`[sensor]`): bias, delay, quantisation.

    y_j      = C x(t_j) + bias + n_j                     the sensor's sample j (t_j = j·Ts)
    y_m(t)   = Q(C x(t) + bias + n_j)                    delay = 0: the live channel, noise held
    y_m(t)   = Q(y_{j−d})  for t in [t_j, t_{j+1})       delay = d ≥ 1: the sample of d periods ago, held
    Q(y)     = lsb·round(y/lsb)  (lsb > 0; Q(y) = y for lsb = 0)

Ts is the sensor's sample period `noise.sample_period`; n_j the measurement noise (`signals.NOISES`).
A 12-bit encoder over a range R has lsb = R/4096. The controller's input law sees y_m too. Each
number is a per-sample leaf (`params["sensor"]`); the delay buffer's length (the largest delay of a
study, + 1) is static, and so is whether any sample quantises (`quantised`): where no sample of a
study has lsb > 0 the quantiser is left out of the program (Q(y) = y bit for bit, without its
division and rounding per output and stage). With lsb = 0, bias = 0 and delay = 0 the measurement
is the plain Cx + n, bit for bit.
"""
from __future__ import annotations

import jax.numpy as jnp

from smojax.numerics.smallmat import matvec

SENSOR_KEYS = ("lsb", "bias", "delay")


def live(pl: dict, sensor: dict, x, ny):
    """C x + bias + n: the sensor's value before quantisation and delay."""
    return matvec(pl["C"], x) + sensor["bias"] + ny


def quantise(y, lsb):
    safe = jnp.where(lsb > 0, lsb, 1.0)
    return jnp.where(lsb > 0, safe * jnp.round(y / safe), y)


def measure(sensor: dict, y_live, buffer, quantised: bool = True):
    """y_m from the live value and the buffer of past samples (buffer[d] = y_{j−d}). `quantised`
    (static): whether any sample may have lsb > 0; False leaves Q out (it is the identity there)."""
    y = y_live
    if buffer.shape[0] > 1:  # some sample of the study is delayed
        d = jnp.clip(jnp.round(sensor["delay"]).astype(jnp.int32), 0, buffer.shape[0] - 1)
        y = jnp.where(d >= 1, buffer[d], y_live)
    return quantise(y, sensor["lsb"]) if quantised else y


def init_buffer(y0, max_delay: int):
    """The buffer before t = 0: the first sample repeated (the sensor read y(0) before the start)."""
    return jnp.tile(y0, (max_delay + 1, 1)) if max_delay > 0 else jnp.zeros((0,) + y0.shape, y0.dtype)


def push(buffer, y, new):
    """A new sample y enters at the front where `new` (a sensor sample begins)."""
    if buffer.shape[0] == 0:
        return buffer
    return jnp.where(new, jnp.concatenate([y[None], buffer[:-1]]), buffer)
