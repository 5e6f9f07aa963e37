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

Joint state X = [x, ẑ, ∫f_a dt]. The last entry lets the semi-implicit scheme compare its
zero-order-held injection with the fault's average over the same step (see `_step_semi_implicit`).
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
from .metrics import METRICS, MetricSpec  # noqa: F401  (re-exported)
from .observer import Design, fault_hat, observer_rhs, sigmas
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
            idx = jnp.where(Ts > dt, jnp.floor(k * dt / Ts + 1e-9), k).astype(jnp.int32)
            return signals.noise(noise_kind, params["noise"], key, idx, p)

        def rhs(t, X, ny, w=None):
            x, zh = X[:n], X[n:2 * n]
            y = C @ x + ny
            u = law(t, y)
            fa = signals.fault(fault_kind, params["fault"], t, u)
            d = signals.disturbance(params["disturbance"], t)
            dx = A @ x + f(x, u, t, coeffs) + E * fa + D @ d + B @ u
            v = S @ y
            s1, s2 = sigmas(des_j, dec_j, zh, v)
            if w is None:
                w1 = injection.explicit(design.injection, s1, rho1, d3)
                w2 = injection.explicit(design.injection, s2, rho2, d4)
            else:
                w1, w2 = w[0], w[1]
            fbar = T @ f(Tinv @ zh, u, t, coeffs_nom)
            dz = observer_rhs(des_j, dec_j, fbar, zh, v, u, w1, w2)
            return jnp.concatenate([dx, dz, fa[None]]), (u, fa, d, s1, s2)

        def rk4(t, X, ny, w=None):
            k1, aux = rhs(t, X, ny, w)
            k2, _ = rhs(t + dt / 2, X + dt / 2 * k1, ny, w)
            k3, _ = rhs(t + dt / 2, X + dt / 2 * k2, ny, w)
            k4, _ = rhs(t + dt, X + dt * k3, ny, w)
            return X + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4), aux

        def step_explicit(k, X):
            t = k * dt
            if scheme == "rk4":
                X1, aux = rk4(t, X, noise_at(k))
            else:
                dX, aux = rhs(t, X, noise_at(k))
                X1 = X + dt * dX
            u, fa, d, s1, s2 = aux
            return X1, dict(fault=fa, fault_hat=fault_hat(s1, rho1, d3), sigma1=s1, sigma2=s2, u=u[0], d=d[0])

        def step_semi_implicit(k, X):
            """RK4 with both injections held over the step and solved implicitly at its end.

            X⁺(w) = X₀ + J w is exact up to O(dt³·w²) (w enters the observer affinely); σᵢ⁺ = rᵢ + mᵢwᵢ
            with mᵢ the diagonal of ∂σ⁺/∂w is solved in closed form (injection.implicit). The O(dt²)
            cross-coupling of w₁ into σ₂ and of w₂ into σ₁ stays explicit. The held w₁ is the
            reconstruction over [t_k, t_k + dt], so it is compared with the fault's mean over that step.
            """
            t = k * dt
            ny = noise_at(k)

            def phi(w):
                return rk4(t, X, ny, w)[0]

            w0 = jnp.zeros(2, dtype)
            X0, J = jax.vmap(lambda e: jax.jvp(phi, (w0,), (e,)), out_axes=(None, 0))(jnp.eye(2, dtype=dtype))
            v_end = S @ (C @ X0[:n] + noise_at(k + 1))
            r1, r2 = sigmas(des_j, dec_j, X0[n:2 * n], v_end)
            m1 = (des_j.F1 @ dec_j.C11 @ J[0, n:n + n1])[0]
            m2 = (des_j.F2 @ dec_j.C22 @ J[1, n + n1:2 * n])[0]
            w1 = injection.implicit(design.injection, r1, m1, rho1, d3)
            w2 = injection.implicit(design.injection, r2, m2, rho2, d4)
            X1 = X0 + w1 * J[0] + w2 * J[1]
            _, (u, fa, d, s1, s2) = rhs(t, X, ny, (w1, w2))
            fa_mean = (X1[-1] - X[-1]) / dt
            return X1, dict(fault=fa_mean, fault_hat=w1, sigma1=s1, sigma2=s2, u=u[0], d=d[0])

        step = step_semi_implicit if scheme == "semi_implicit" else step_explicit

        def body(carry, k):
            X, acc = carry
            t = k * dt
            active = t < t_final - 0.5 * dt
            X1, aux = step(k, X)
            X1 = jnp.where(active, X1, X)
            z_err = X[n:2 * n] - T @ X[:n]
            ok = jnp.all(jnp.isfinite(X)) & (jnp.max(jnp.abs(X)) <= metrics.bound)
            acc = metric_acc.update(acc, t=t, dt=dt, error=aux["fault_hat"] - aux["fault"],
                                    sigma1=aux["sigma1"], state_err_sq=jnp.sum(z_err * z_err), ok=ok,
                                    active=active, band=band, t_eval=metrics.t_eval, t_end=t_end)
            return (X1, acc), dict(aux, t=t, x=X[:n], zhat=X[n:2 * n])

        X_init = jnp.concatenate([params["x0"], T @ params["xhat0"], jnp.zeros(1, dtype)]).astype(dtype)
        carry = (X_init, metric_acc.init(dtype))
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
        return metric_acc.finalise(carry[1], dt), trace

    return simulate


def stability_ratio(design: Design, dec: Decoupled, dt, rho1=None, delta3=None, rho2=None, delta4=None):
    """dt·ρ₁m₁/δ₃ and dt·ρ₂m₂/δ₄: |λ|dt of the boundary-layer modes σ̇ ≈ −(ρm/δ)σ (DESIGN.md)."""
    from .observer import sliding_gains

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
