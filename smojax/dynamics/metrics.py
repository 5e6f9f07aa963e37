"""The metrics: one table (name, unit, label, meaning), reduced online in the scan carry.

Over the evaluation window W = [t_eval, t_end], with e = f̂_a − f_a sampled every step (what f̂_a
is compared with is the scheme's: `schemes.Scheme.reconstruction`), and over the whole run for
reach_time and diverged. Memory is O(1) in the horizon. Every module that lists, summarises, labels
or prints metrics takes them from `METRICS`.
"""
from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp

from smojax.registry import param_field


@dataclass(frozen=True)
class Metric:
    name: str
    unit: str      # "" for a number in the fault's own unit or a flag
    label: str     # plot label (matplotlib mathtext)
    meaning: str   # one line for reports and --help


METRICS = (
    Metric("rms_error", "", "RMS of $\\hat f_a - f_a$ over W", "RMS of f̂_a − f_a over W"),
    Metric("max_error", "", "max $|\\hat f_a - f_a|$ over W", "max |f̂_a − f_a| over W"),
    Metric("chatter_tv", "1/s", "chattering: TV($\\hat f_a - f_a$) per second [1/s]",
           "total variation of f̂_a − f_a per second over W (0 for perfect tracking)"),
    Metric("fault_tv", "1/s", "TV($f_a$) per second [1/s]",
           "total variation of f_a itself per second over W: the scale chatter_tv is read against"),
    Metric("reach_time", "s", "reach time of the $\\sigma_1$ band [s]",
           "the time from which |σ₁| stays inside its band |σ₁| ≤ band_rel·δ₃ (NaN if outside at the end)"),
    Metric("state_rms_error", "", "RMS of $\\|\\hat z - z\\|$ over W", "RMS of ‖ẑ − z‖ over W"),
    Metric("diverged", "", "diverged", "a non-finite state or one beyond metrics.bound; the other metrics are then NaN"),
)
BY_NAME = {m.name: m for m in METRICS}
NAMES = tuple(m.name for m in METRICS)
FLOAT_METRICS = tuple(n for n in NAMES if n != "diverged")  # the ones a summary takes statistics of


@dataclass(frozen=True)
class MetricSpec:
    """W = [t_eval, t_end] (t_end None: the horizon); reach band |σ₁| ≤ band_rel·δ₃; divergence bound.
    The config's [metrics] keys, their defaults and bounds, are these fields'."""

    t_eval: float = param_field(0.0, lo=0.0, per_sample=False, doc="[s] start of W")
    t_end: float | None = param_field(None, lo=0.0, strict=True, per_sample=False, doc="[s] end of W (none: t_final)")
    band_rel: float = param_field(1.0, lo=0.0, strict=True, per_sample=False, doc="the reach band, in units of δ₃")
    bound: float = param_field(1e6, lo=0.0, strict=True, per_sample=False, doc="|state| beyond it: diverged")


def init(dtype=jnp.float64) -> dict:
    z = jnp.zeros((), dtype)
    return dict(sse=z, count=z, maxe=z, tv=z, prev=z, has_prev=jnp.zeros((), bool), sse_state=z, ftv=z, prev_f=z,
                last_out=-jnp.ones((), dtype), out_now=jnp.zeros((), bool), bad=jnp.zeros((), bool))


def update(acc, *, t, dt, error, sigma1, fault=0.0, state_err_sq, ok, active, band, t_eval, t_end,
           weight=1.0, renewed=True) -> dict:
    """Fold one step into the running sums. Only `jnp.where`: no Python branching on values.
    `weight`: the step's length in units of dt (1 on a uniform grid; `timegrid`), so that the
    means are time averages on any grid. `renewed`: whether the estimate is new at this step; a
    sampled observer's is renewed once per sample, and the total variations are taken over its
    output sequence (what the controller sees), not over the staircase of its hold."""
    eps = 1e-9 * dt  # t = k·dt is inexact; keep the window's end points
    in_w = active & (t >= t_eval - eps) & (t <= t_end + eps)
    out = jnp.abs(sigma1) > band
    in_tv = in_w & renewed
    return dict(
        sse=acc["sse"] + jnp.where(in_w, weight * (error * error), 0.0),
        count=acc["count"] + jnp.where(in_w, weight, 0.0),
        maxe=jnp.where(in_w, jnp.maximum(acc["maxe"], jnp.abs(error)), acc["maxe"]),
        tv=acc["tv"] + jnp.where(in_tv & acc["has_prev"], jnp.abs(error - acc["prev"]), 0.0),
        prev=jnp.where(in_tv, error, acc["prev"]),
        ftv=acc["ftv"] + jnp.where(in_tv & acc["has_prev"], jnp.abs(fault - acc["prev_f"]), 0.0),
        prev_f=jnp.where(in_tv, fault, acc["prev_f"]),
        has_prev=acc["has_prev"] | in_tv,
        sse_state=acc["sse_state"] + jnp.where(in_w, weight * state_err_sq, 0.0),
        last_out=jnp.where(active & out, t, acc["last_out"]),
        out_now=jnp.where(active, out, acc["out_now"]),
        bad=acc["bad"] | (active & ~ok),
    )


def finalise(acc, dt) -> dict:
    """{name: value} for every metric of `METRICS`, in its order."""
    count = acc["count"]
    nan = jnp.nan
    span = jnp.maximum(count - 1.0, 1.0) * dt  # length of W as sampled
    reach = jnp.where(acc["out_now"], nan, jnp.where(acc["last_out"] < 0, 0.0, acc["last_out"] + dt))
    m = dict(
        rms_error=jnp.sqrt(acc["sse"] / count),
        max_error=acc["maxe"],
        chatter_tv=acc["tv"] / span,
        fault_tv=acc["ftv"] / span,
        reach_time=reach,
        state_rms_error=jnp.sqrt(acc["sse_state"] / count),
    )
    m = {k: jnp.where(acc["bad"] | (count == 0), nan, v) for k, v in m.items()}
    m["diverged"] = acc["bad"]
    assert tuple(m) == NAMES, "finalise and METRICS list the same metrics in the same order"
    return m
