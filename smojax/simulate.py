"""One sample of plant + observer under `lax.scan`, metrics accumulated online in the carry.

`make_simulator(...)` closes over everything static (matrices, kinds, scheme, step count) and returns
a pure function `simulate(params) -> (metrics, trace)` of one sample's parameter dict. It never
knows it is batched: `jax.vmap(simulate)` over a params dict with a leading sample axis runs many.

params (every leaf an array; see `default_params`):
  rho1 rho2 delta3 delta4 dt : scalars
  x0, xhat0                  : (n,) initial plant state and estimate (original coordinates)
  fault                      : dict of FAULT_DEFAULTS scalars
  disturbance                : amplitude, frequency, phase, each (q, K)
  noise                      : amplitude, sample_period (scalars); key: a jax PRNG key (uint32[2])
  physical                   : the plant's physical parameters (perturbed ⇒ model mismatch)

State: the plant's x and the observer's ẑ (transformed coordinates), integrated as one system.
"""
from __future__ import annotations

import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from . import injection, metrics as metric_acc, signals
from .decouple import Decoupled
from .metrics import MetricSpec
from .observer import Design, fault_hat, observer_rhs, sigmas, sliding_gains
from .system import System

SCHEMES = ("rk4", "semi_implicit", "euler")
# |λ dt| stability bound of each explicit scheme on the real axis.
STABILITY_LIMIT = {"euler": 2.0, "rk4": 2.785}


def _cast(obj, dtype):
    """Copy of a dataclass with every array field as a jnp array of `dtype`."""
    return dataclasses.replace(obj, **{
        f.name: jnp.asarray(getattr(obj, f.name), dtype)
        for f in dataclasses.fields(obj) if isinstance(getattr(obj, f.name), np.ndarray)})


def make_simulator(system: System, dec: Decoupled, design: Design, *, fault_kind: str, noise_kind: str,
                   scheme: str, n_steps: int, t_final: float, metrics: MetricSpec = MetricSpec(),
                   record_every: int = 0, dtype=jnp.float64) -> Callable:
    """Build the pure single-sample simulation. `record_every` > 0 also returns a trace decimated
    to every `record_every`-th step; 0 returns metrics only (memory O(1) in the horizon)."""
    if scheme not in SCHEMES:
        raise ValueError(f"solver.scheme = {scheme!r}; choose one of {SCHEMES}")
    nom = system.matrices()
    n, p = nom["A"].shape[0], nom["C"].shape[0]
    n1 = dec.n1
    T, Tinv, S = (jnp.asarray(a, dtype) for a in (dec.T, dec.Tinv, dec.S))
    dec_j, des_j = _cast(dec, dtype), _cast(design, dtype)
    coeffs_nom = {k: jnp.asarray(v, dtype) for k, v in nom["coeffs"].items()}
    f = system.nonlinearity
    law = system.input_law
    t_end = t_final if metrics.t_end is None else metrics.t_end

    def simulate(params):
        pl = system.build(params["physical"])  # the plant as it really is (perturbed or not)
        A, B, C, D, E = (jnp.asarray(pl[k], dtype) for k in "ABCDE")
        B, D = B.reshape(n, -1), D.reshape(n, -1)
        coeffs = pl["coeffs"]
        dt = params["dt"]
        rho1, rho2, d3, d4 = params["rho1"], params["rho2"], params["delta3"], params["delta4"]
        band = metrics.band_rel * d3
        key = params["key"]
        Ts = params["noise"]["sample_period"]

        def noise_at(k):
            held = Ts > dt  # else a new draw every step; the safe divisor keeps 0/0 out of both branches
            idx = jnp.where(held, jnp.floor(k * dt / jnp.where(held, Ts, dt) + 1e-9), k).astype(jnp.int32)
            return signals.noise(noise_kind, params["noise"], key, idx, p)

        def plant_rhs(t, x, ny):
            """(2.1)–(2.2) with the measured y = Cx + noise; returns ẋ and what the observer sees."""
            y = C @ x + ny
            u = law(t, y)
            fa = signals.fault(fault_kind, params["fault"], t, u)
            d = signals.disturbance(params["disturbance"], t)
            dx = A @ x + f(x, u, t, coeffs) + E * fa + D @ d + B @ u
            return dx, (S @ y, u, fa, d)

        def observer_stage(t, zh, v, u, w=None):
            s1, s2 = sigmas(des_j, dec_j, zh, v)
            if w is None:
                w = (injection.explicit(design.injection, s1, rho1, d3),
                     injection.explicit(design.injection, s2, rho2, d4))
            fbar = T @ f(Tinv @ zh, u, t, coeffs_nom)
            return observer_rhs(des_j, dec_j, fbar, zh, v, u, w[0], w[1]), (s1, s2)

        # The plant never sees the observer, so one RK4 pass over the plant gives the stage values
        # (v, u, f_a, d) at t, t + dt/2, t + dt/2, t + dt that the observer's RK4 stages use:
        # the same arithmetic as RK4 on the joint system, with the observer integrated separately.
        def plant_step(t, x, ny):
            if scheme == "euler":
                k1, st = plant_rhs(t, x, ny)
                return x + dt * k1, (st,)
            k1, st1 = plant_rhs(t, x, ny)
            k2, st2 = plant_rhs(t + dt / 2, x + dt / 2 * k1, ny)
            k3, st3 = plant_rhs(t + dt / 2, x + dt / 2 * k2, ny)
            k4, st4 = plant_rhs(t + dt, x + dt * k3, ny)
            return x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4), (st1, st2, st3, st4)

        def observer_step(t, zh, stages, w=None):
            (v1, u1, _, _) = stages[0]
            k1, sig = observer_stage(t, zh, v1, u1, w)
            if scheme == "euler":
                return zh + dt * k1, sig
            (v2, u2, _, _), (v3, u3, _, _), (v4, u4, _, _) = stages[1:]
            k2, _ = observer_stage(t + dt / 2, zh + dt / 2 * k1, v2, u2, w)
            k3, _ = observer_stage(t + dt / 2, zh + dt / 2 * k2, v3, u3, w)
            k4, _ = observer_stage(t + dt, zh + dt * k3, v4, u4, w)
            return zh + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4), sig

        def step_explicit(k, x, zh, ny, ny_next):
            t = k * dt
            x1, stages = plant_step(t, x, ny)
            zh1, (s1, s2) = observer_step(t, zh, stages)
            _, u, fa, d = stages[0]
            return x1, zh1, dict(fault=fa, fault_hat=fault_hat(s1, rho1, d3), sigma1=s1, sigma2=s2,
                                 u=u[0], d=d[0])

        def step_semi_implicit(k, x, zh, ny, ny_next):
            """RK4 with both injections held over the step and solved implicitly at its end.

            ẑ⁺(w) = ẑ₀ + J w is exact up to O(dt³·w²) (w enters the observer affinely; J from one
            forward-mode pass per injection); σᵢ⁺ = rᵢ + mᵢwᵢ with mᵢ the diagonal of ∂σ⁺/∂w is solved
            in closed form (injection.implicit); the O(dt²) cross-coupling of w₁ into σ₂ and of w₂
            into σ₁ stays explicit. The held w₁ is the reconstruction over [t_k, t_k + dt], so it is
            compared with the fault's mean over that step (RK4's quadrature of its stage values).
            """
            t = k * dt
            x1, stages = plant_step(t, x, ny)

            def phi(w):
                return observer_step(t, zh, stages, w)

            zh0, J, (s1, s2) = jax.vmap(lambda e: jax.jvp(phi, (w0,), (e,), has_aux=True),
                                        out_axes=(None, 0, None))(eye2)
            r1, r2 = sigmas(des_j, dec_j, zh0, S @ (C @ x1 + ny_next))
            m1 = (des_j.F1 @ dec_j.C11 @ J[0, :n1])[0]
            m2 = (des_j.F2 @ dec_j.C22 @ J[1, n1:])[0]
            w1 = injection.implicit(design.injection, r1, m1, rho1, d3)
            w2 = injection.implicit(design.injection, r2, m2, rho2, d4)
            fa = [st[2] for st in stages]
            fa_mean = (fa[0] + 2 * fa[1] + 2 * fa[2] + fa[3]) / 6
            _, u, _, d = stages[0]
            return x1, zh0 + w1 * J[0] + w2 * J[1], dict(fault=fa_mean, fault_hat=w1, sigma1=s1,
                                                       sigma2=s2, u=u[0], d=d[0])

        w0, eye2 = jnp.zeros(2, dtype), jnp.eye(2, dtype=dtype)
        step = step_semi_implicit if scheme == "semi_implicit" else step_explicit

        def body(carry, k):
            x, zh, ny, acc = carry  # ny: the sensor noise of step k, drawn once (by step k − 1)
            t = k * dt
            active = t < t_final - 0.5 * dt
            ny_next = noise_at(k + 1)
            x1, zh1, aux = step(k, x, zh, ny, ny_next)
            x1, zh1 = jnp.where(active, x1, x), jnp.where(active, zh1, zh)
            z_err = zh - T @ x
            ok = (jnp.all(jnp.isfinite(x)) & jnp.all(jnp.isfinite(zh))
                  & (jnp.maximum(jnp.max(jnp.abs(x)), jnp.max(jnp.abs(zh))) <= metrics.bound))
            acc = metric_acc.update(acc, t=t, dt=dt, error=aux["fault_hat"] - aux["fault"],
                                    sigma1=aux["sigma1"], state_err_sq=jnp.sum(z_err * z_err), ok=ok,
                                    active=active, band=band, t_eval=metrics.t_eval, t_end=t_end)
            return (x1, zh1, ny_next, acc), dict(aux, t=t, x=x, zhat=zh)

        carry = (jnp.asarray(params["x0"], dtype), (T @ params["xhat0"]).astype(dtype), noise_at(0),
                 metric_acc.init(dtype))
        if record_every:
            n_rec = n_steps // record_every

            def block(carry, j):
                k0 = j * record_every
                carry, row = body(carry, k0)
                carry, _ = lax.scan(lambda c, k: (body(c, k)[0], None), carry,
                                    k0 + 1 + jnp.arange(record_every - 1))
                return carry, row

            carry, trace = lax.scan(block, carry, jnp.arange(n_rec))
        else:
            carry, _ = lax.scan(lambda c, k: (body(c, k)[0], None), carry, jnp.arange(n_steps))
            trace = None
        return metric_acc.finalise(carry[-1], dt), trace

    return simulate


def stability_ratio(design: Design, dec: Decoupled, dt, rho1=None, delta3=None, rho2=None, delta4=None):
    """dt·ρ₁m₁/δ₃ and dt·ρ₂m₂/δ₄: |λ|dt of the boundary-layer modes σ̇ ≈ −(ρm/δ)σ (DESIGN.md)."""
    m1, m2 = sliding_gains(design, dec)
    rho1 = design.rho1 if rho1 is None else rho1
    rho2 = design.rho2 if rho2 is None else rho2
    delta3 = design.delta3 if delta3 is None else delta3
    delta4 = design.delta4 if delta4 is None else delta4
    return dt * rho1 * abs(m1) / delta3, dt * rho2 * abs(m2) / delta4


def stability_warning(scheme, design, dec, dt, **kw) -> str | None:
    """A warning text when an explicit scheme's dt is past its stability limit, else None."""
    if scheme not in STABILITY_LIMIT:
        return None
    lim = STABILITY_LIMIT[scheme]
    r1, r2 = stability_ratio(design, dec, dt, **kw)
    bad = [(name, r) for name, r in (("σ₁: dt·ρ₁m₁/δ₃", r1), ("σ₂: dt·ρ₂m₂/δ₄", r2)) if r > lim]
    if not bad:
        return None
    worst = max(r1, r2)
    return (f"{scheme} at dt = {dt:g} is past its stability limit |λ|dt < {lim}: "
            + ", ".join(f"{name} = {r:.3g}" for name, r in bad)
            + f". The boundary-layer mode chatters numerically and the reconstruction is an artefact "
              f"of the integrator; use dt < {dt * lim / worst:.3g} or solver.scheme = \"semi_implicit\".")
