"""Is a number the observer's or the integrator's? The same run at dt/2 and dt/4.

`check(cfg)` reruns a single scenario's metrics at dt/2 and dt/4 with the same scheme and compares:
each checked metric's relative change from dt to dt/2 and from dt/2 to dt/4, and the verdict
`converged` = every checked metric changes by less than `tol` (10 %) from dt to dt/2. The checked
metrics are rms_error, max_error, chatter_tv and state_rms_error; reach_time is left out (it is
resolved only to the step, so it moves by dt by construction) and so is fault_tv (the fault's own).

Noise drawn anew every step (noise.sample_period = 0) is a different signal at each dt, so the
check needs the noise held over a sensor period (it is then the same draws at every dt).

A study's `[sweep] convergence` table (`smojax.config.convergence.parse` → `ConvergenceSpec`)
chooses which of its samples are rerun (`subset`); `sweep_convergence` reruns them.
"""
from __future__ import annotations

import math

import jax
import numpy as np

from smojax.config import SCHEMA, Config, ConfigError
from smojax.config.convergence import TOLERANCE, ConvergenceSpec, refined
from smojax.numerics import float64
from smojax.config.experiment import Experiment
from smojax.dynamics.schemes import SCHEMES

CHECKED = ("rms_error", "max_error", "chatter_tv", "state_rms_error")


def _metrics(cfg: Config) -> dict:
    exp = Experiment(cfg)
    with float64():
        m, _ = jax.jit(exp.simulator())(exp.base_params())
    return {k: float(m[k]) for k in CHECKED}


def _ratio(a: float, b: float) -> float | None:
    """a / b where both are finite and b ≠ 0 (a diverged or unchanged metric has no rate)."""
    return a / b if b and math.isfinite(a) and math.isfinite(b) else None


def _rel(a: float, b: float) -> float:
    return abs(a - b) / abs(b) if b else (0.0 if a == b else math.inf)


def check(cfg: Config, metrics: dict | None = None, tol: float = TOLERANCE) -> dict:
    """{metric: relative change dt → dt/2, …, "steps": [dt, dt/2, dt/4], "values": {metric: [m(dt),
    m(dt/2), m(dt/4)]}, "change_half_to_quarter": {...}, "tolerance", "converged"}; `metrics` are
    the run's own at dt (computed when None)."""
    noise = cfg.noise
    if noise.kind != "none" and noise.amplitude > 0 and noise.sample_period <= 0:
        raise ConfigError("the convergence check needs the noise held over a sensor period: noise.sample_period = 0 "
                          "draws a new value every step, a different signal at dt/2; set noise.sample_period "
                          "(e.g. to solver.dt)")
    dt = cfg.solver.dt
    values = {k: [] for k in CHECKED}
    for factor in (1, 2, 4):
        if factor == 1 and metrics is not None:
            m = {k: metrics[k] for k in CHECKED}
        else:
            m = _metrics(refined(cfg, factor))
        for k in CHECKED:
            values[k].append(m[k])
    change = {k: _rel(v[0], v[1]) for k, v in values.items()}
    quarter = {k: _rel(v[1], v[2]) for k, v in values.items()}
    out = dict(change, steps=[dt, dt / 2, dt / 4], values=values, change_half_to_quarter=quarter, tolerance=tol,
               converged=bool(all(c < tol for c in change.values())))
    order = expected_order(cfg)
    if order is not None:
        out.update(order=order, expected_ratio=2.0 ** order,
                   ratio={k: _ratio(change[k], quarter[k]) for k in CHECKED})
    return out


def expected_order(cfg: Config) -> int | None:
    """The declared order p of the scheme that steps a continuous observer while its injections act
    (`Scheme.injection_order`, from its `order`): in its asymptotic range a metric m(dt) = m* + K·dtᵖ
    changes by 2ᵖ times more from dt to dt/2 than from dt/2 to dt/4. None for a sampled observer,
    whose own step Ts the check does not refine."""
    if cfg.observer.implementation == "sampled":
        return None
    return SCHEMES[cfg.solver.scheme].injection_order


def implementation(saved: dict) -> str:
    """One sentence: which discrete object computed a study's numbers (for every report's headline),
    from a results folder's saved config.toml (an older or partial one included)."""
    obs, sol = saved.get("observer", {}), saved.get("solver", {})
    g = lambda v: "(not recorded)" if v is None else f"{v:g}"  # noqa: E731  (an old or partial config.toml)
    default = lambda sec, key: SCHEMA[sec][key][1]  # noqa: E731  (what the config held when it was written)
    scheme, dt = sol.get("scheme", default("solver", "scheme")), g(sol.get("dt"))
    if obs.get("implementation", default("observer", "implementation")) == "sampled":
        from smojax.dynamics.sampled import DISCRETISATIONS

        disc = DISCRETISATIONS[obs.get("discretisation", default("observer", "discretisation"))]
        return (f"Sampled-data observer: updated once per Ts = {g(obs.get('sample_period'))} s by the "
                f"'{disc.name}' discretisation ({disc.summary}), f̂_a held in between; the plant "
                f"integrated by {scheme} at dt = {dt} s.")
    if sol.get("grid", default("solver", "grid")) == "graded":
        where = (f"a graded grid of {sol.get('graded_steps')} steps per sensor sample of "
                 f"{g(saved.get('noise', {}).get('sample_period'))} s, the first {dt} s")
    else:
        where = f"dt = {dt} s"
    return f"Continuous-time observer, integrated with the plant by {scheme} at {where}."


def verdict(result: dict | None) -> str:
    """One sentence on the convergence check's result (None: not checked)."""
    if not result:
        return ("Not checked for convergence in the step (`smojax run --check-convergence`, "
                "`[sweep] convergence`): the numbers are those of the stated discrete implementation.")
    tol = result.get("tolerance", TOLERANCE)
    changes = ", ".join(f"{k} {100 * result[k]:.2g} %" for k in CHECKED if k in result)
    if result.get("converged"):
        return (f"Converged in the step: every checked metric changes by less than {100 * tol:g} % at dt/2 ({changes})."
                + _rate(result))
    return (f"NOT converged in the step: a checked metric changes by more than {100 * tol:g} % at dt/2 ({changes}); "
            "these numbers are the integrator's, not the observer's." + _rate(result))


def _rate(result: dict) -> str:
    """The measured ratio of the two changes beside 2ᵖ of the scheme's declared order p (an averaged
    metric may converge faster than the order of the error at each step: 2ᵖ is the least expected)."""
    ratio, p = result.get("ratio"), result.get("order")
    if not ratio or p is None:
        return ""
    shown = ", ".join(f"{k} {ratio[k]:.3g}" for k in CHECKED if ratio.get(k) is not None and math.isfinite(ratio[k]))
    return (f" The change dt → dt/2 over the change dt/2 → dt/4 is {shown or 'not finite'}; in its asymptotic "
            f"range a scheme of order {p} gives at least 2^{p} = {2 ** p:g} (a smaller ratio: dt is not yet there).")


# ---------------------------------------------------------------- a study's [sweep] convergence table


def median_confidence(converged, reruns) -> np.ndarray:
    """The sign test's confidence that a grid point's median change is below the tolerance, from
    `converged` of its `reruns` samples below it: P(fewer than `converged` of `reruns` fair coin
    flips), i.e. 1 − the p-value of "the median change is at or above the tolerance" (one rerun
    that converged: 50 %; five of five: 96.9 %)."""
    from scipy import stats

    k, n = np.asarray(converged, float), np.asarray(reruns, float)
    return np.where(n > 0, stats.binom.cdf(k - 1, n, 0.5), np.nan)


# ---------------------------------------------------------------- which samples


def _mix(x: np.ndarray) -> np.ndarray:
    """splitmix64's finaliser, elementwise on uint64 (wrapping arithmetic)."""
    with np.errstate(over="ignore"):
        x = x + np.uint64(0x9E3779B97F4A7C15)
        x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        return x ^ (x >> np.uint64(31))


def subset(spec: ConvergenceSpec, study) -> np.ndarray:
    """The rerun sample indices, sorted: `spec.per_point` of every grid point of `study`."""
    n, k = study.n_per_point, spec.per_point(study.n_per_point)
    salt = _mix(np.asarray([spec.seed % 2**64], np.uint64))[0]
    block = max(1, 2**22 // n)  # grid points per block: bounded memory for a large study
    out = []
    for g0 in range(0, study.n_grid_points, block):
        g = np.arange(g0, min(g0 + block, study.n_grid_points), dtype=np.int64)
        idx = g[:, None] * n + np.arange(n, dtype=np.int64)[None, :]
        score = _mix(idx.astype(np.uint64) ^ salt)
        pick = np.sort(np.argsort(score, axis=1, kind="stable")[:, :k], axis=1)
        out.append((g[:, None] * n + pick).ravel())
    return np.concatenate(out) if out else np.zeros(0, np.int64)


def check_noise(cfg: Config, study, base: dict, samples: np.ndarray) -> None:
    """Refuse a sensor that samples anew every step at any rerun sample (noise.sample_period below
    its step) while it draws noise or delays by whole samples: at dt/2 that would be another signal
    (or another delay), not the same one integrated more finely."""
    delayed = cfg.sensor.delay > 0 or any(d.path == ("sensor", "delay") for d in study.dims)
    if cfg.noise.kind == "none" and not delayed:
        return
    _, params = study.table(samples, base, select=lambda prm: dict(  # each with a leading sample axis
        noise=prm["noise"], dt=prm["dt"], **({"sensor": prm["sensor"]} if "sensor" in prm else {})))
    n = len(samples)
    amp = np.max(np.abs(np.asarray(params["noise"]["amplitude"], float)).reshape(n, -1), axis=1)
    if cfg.noise.kind == "none":
        amp = np.zeros(n)
    delay = np.asarray(params["sensor"]["delay"], float).reshape(n) if "sensor" in params else np.zeros(n)
    ts = np.asarray(params["noise"]["sample_period"], float).reshape(n)
    dt = np.asarray(params["dt"], float).reshape(n)
    bad = ((amp > 0) | (delay > 0)) & (ts < dt * (1 - 1e-9))
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        what = ("the noise held over a sensor period", "draws a new value every step") if amp[i] > 0 else \
            ("a sensor period for sensor.delay", "counts the delay in steps")
        raise ConfigError(
            f"sweep.convergence needs {what[0]}: noise.sample_period = {ts[i]:g} < dt = {dt[i]:g} (at "
            f"{int(bad.sum())} of the {n} rerun samples, e.g. sample {int(samples[i])}) {what[1]}, a different "
            "signal at dt/2; set noise.sample_period (e.g. to solver.dt, a sensor sampled at the step), or "
            "leave sweep.convergence out")
