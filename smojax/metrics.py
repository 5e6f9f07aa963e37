"""Metrics of DESIGN.md §3, reduced online in the scan carry (memory O(1) in the horizon).

Over the evaluation window W = [t_eval, t_end], with e = f̂_a − f_a sampled every step:
  rms_error        √(mean e²)
  max_error        max |e|
  chatter_tv       Σ|e_k − e_{k−1}| / |W|: total variation per second (0 for perfect tracking)
  state_rms_error  √(mean ‖ẑ − z‖²)
Over the whole run:
  reach_time       the time from which |σ₁| stays inside the band |σ₁| ≤ band (the step after it
                   was last outside; 0 if never outside; NaN if it is outside at the end)
  diverged         a non-finite state or one beyond `bound`; every other metric is then NaN
"""
from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp

METRICS = ("rms_error", "max_error", "chatter_tv", "reach_time", "state_rms_error", "diverged")


@dataclass(frozen=True)
class MetricSpec:
    """W = [t_eval, t_end] (t_end None: the horizon); reach band |σ₁| ≤ band_rel·δ₃; divergence bound."""

    t_eval: float = 0.0
    t_end: float | None = None
    band_rel: float = 1.0
    bound: float = 1e6


def init(dtype=jnp.float64) -> dict:
    z = jnp.zeros((), dtype)
    return dict(sse=z, count=z, maxe=z, tv=z, prev=z, has_prev=jnp.zeros((), bool), sse_state=z,
                last_out=-jnp.ones((), dtype), out_now=jnp.zeros((), bool), bad=jnp.zeros((), bool))


def update(acc, *, t, dt, error, sigma1, state_err_sq, ok, active, band, t_eval, t_end) -> dict:
    """Fold one step into the running sums. Only `jnp.where`: no Python branching on values."""
    eps = 1e-9 * dt  # t = k·dt is inexact; keep the window's end points
    in_w = active & (t >= t_eval - eps) & (t <= t_end + eps)
    out = jnp.abs(sigma1) > band
    return dict(
        sse=acc["sse"] + jnp.where(in_w, error * error, 0.0),
        count=acc["count"] + jnp.where(in_w, 1.0, 0.0),
        maxe=jnp.where(in_w, jnp.maximum(acc["maxe"], jnp.abs(error)), acc["maxe"]),
        tv=acc["tv"] + jnp.where(in_w & acc["has_prev"], jnp.abs(error - acc["prev"]), 0.0),
        prev=jnp.where(in_w, error, acc["prev"]),
        has_prev=acc["has_prev"] | in_w,
        sse_state=acc["sse_state"] + jnp.where(in_w, state_err_sq, 0.0),
        last_out=jnp.where(active & out, t, acc["last_out"]),
        out_now=jnp.where(active, out, acc["out_now"]),
        bad=acc["bad"] | (active & ~ok),
    )


def finalise(acc, dt) -> dict:
    count = acc["count"]
    nan = jnp.nan
    span = jnp.maximum(count - 1.0, 1.0) * dt  # length of W as sampled
    reach = jnp.where(acc["out_now"], nan, jnp.where(acc["last_out"] < 0, 0.0, acc["last_out"] + dt))
    m = dict(
        rms_error=jnp.sqrt(acc["sse"] / count),
        max_error=acc["maxe"],
        chatter_tv=acc["tv"] / span,
        reach_time=reach,
        state_rms_error=jnp.sqrt(acc["sse_state"] / count),
    )
    m = {k: jnp.where(acc["bad"] | (count == 0), nan, v) for k, v in m.items()}
    m["diverged"] = acc["bad"]
    return m
