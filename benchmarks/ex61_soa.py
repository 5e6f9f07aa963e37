"""Example 6.1 written out by hand as a performance-aware NumPy engineer would: plant (6.1)–(6.3)
and observer (6.7) in the z = Tx coordinates, structure of arrays (one 1-D array per state
component, the sample axis last), every 3×3 product expanded term by term with its zero
coefficients dropped, RK4.

The numbers (A … E, T, S, the decoupled blocks, gains, ρ δ) come from `workload.json`, written by
benchmarks/mc4096.py from smojax's design-time objects, so this module needs neither smojax nor
JAX. The right-hand side takes the array module `xp` as an argument: NumPy here, jax.numpy in the
diffrax baseline, so that both run the very equations that are checked against smojax.
"""
from __future__ import annotations

import math
import time

TWO_PI = 2 * math.pi


def _terms(row) -> list[tuple[float, int]]:
    return [(float(c), j) for j, c in enumerate(row) if c != 0.0]


def _lin(terms, xs):
    """Σ c·xs[j] over the nonzero terms (c = 1 costs no multiplication); 0.0 if there are none."""
    acc = None
    for c, j in terms:
        v = xs[j] if c == 1.0 else c * xs[j]
        acc = v if acc is None else acc + v
    return 0.0 if acc is None else acc


def _add(acc, c, v):
    """acc + c·v, skipping c = 0 and v = None (a term that is absent)."""
    if v is None or c == 0.0:
        return acc
    return acc + (v if c == 1.0 else c * v)


class Ex61:
    """The joint plant + observer system of Example 6.1 with the smooth injection, from the plain
    numbers of `workload.json` (key "matrices")."""

    def __init__(self, M: dict):
        col = lambda m: [r[0] for r in m]  # noqa: E731  (n×1 → list)
        self.A = [_terms(r) for r in M["A"]]
        self.B, self.D, self.E = col(M["B"]), M["D"], M["E"]
        self.C = [_terms(r) for r in M["C"]]
        self.S = [_terms(r) for r in M["S"]]
        self.T = [_terms(r) for r in M["T"]]
        self.Tinv = [_terms(r) for r in M["Tinv"]]
        self.K = _terms(M["K"][0])
        self.C11 = _terms(M["C11"][0])
        self.C22 = float(M["C22"][0][0])
        # the observer's blocks as one 3×3 system: ż = Ā z + f̄ + B̄u + Ē₁w₁ + Ē₂w₂ + L₁e₁ + L₂e₂
        A11, A12, A21, A22 = M["A11"], M["A12"], M["A21"], M["A22"]
        self.Ab = [_terms(A11[0] + A12[0]), _terms(A11[1] + A12[1]), _terms(A21[0] + A22[0])]
        self.Bb = col(M["B1"]) + col(M["B2"])
        self.Ew1 = list(M["E1"]) + [0.0]
        self.Ew2 = [0.0, 0.0] + list(M["E2"])
        self.Le1 = col(M["L1"]) + [0.0]
        self.Le2 = [0.0, 0.0, M["L2"][0][0]]
        self.F1, self.F2 = float(M["F1"][0][0]), float(M["F2"][0][0])
        self.rho1, self.rho2, self.delta3, self.delta4 = (float(M[k]) for k in ("rho1", "rho2", "delta3", "delta4"))
        self.coeffs = M["coeffs"]            # the plant's f
        self.nominal = M["nominal_coeffs"]   # the observer's copy of f
        self.u_amp, self.u_freq = float(M["u_amplitude"]), float(M["u_frequency"])
        self.fault_amp, self.t0 = float(M["fault_amplitude"]), float(M["t0"])
        self.amp, self.freq = M["amplitude"], M["frequency"]  # (q, K) nominal disturbance
        self.x0, self.xhat0 = M["x0"], M["xhat0"]

    @staticmethod
    def f(xp, x, p):
        """(6.2): [−a x₂, b|x₁ + x₂| + c sin x₃, c sin x₃]."""
        s = p["c"] * xp.sin(x[2])
        return (-p["a"] * x[1], p["b"] * xp.abs(x[0] + x[1]) + s, s)

    def rhs(self, xp, x, z, d, u_in, fault_on):
        """ẋ and ż̂ of the joint system at one stage, the fault f_a and the reconstruction f̂_a = w₁.

        x, z: 3 arrays each (plant state, estimate in z coordinates); d: the q disturbance values;
        u_in: the open-loop part of u, amplitude·sin(ωt) (a scalar shared by all samples);
        fault_on: True / False (a Python branch, NumPy) or a boolean array (jax.numpy).
        """
        y = [_lin(r, x) for r in self.C]
        u = u_in - _lin(self.K, y)
        if fault_on is True:
            fa = xp.sin(u) if self.fault_amp == 1.0 else self.fault_amp * xp.sin(u)
        elif fault_on is False:
            fa = None
        else:
            fa = xp.where(fault_on, self.fault_amp * xp.sin(u), 0.0)
        fx = self.f(xp, x, self.coeffs)
        dx = []
        for i in range(3):
            acc = _lin(self.A[i], x) + fx[i]
            acc = _add(acc, self.E[i], fa)
            for j, dj in enumerate(d):
                acc = _add(acc, self.D[i][j], dj)
            dx.append(_add(acc, self.B[i], u))
        v = [_lin(r, y) for r in self.S]
        e1 = v[0] - _lin(self.C11, z)
        e2 = v[1] - self.C22 * z[2]
        s1, s2 = -self.F1 * e1, -self.F2 * e2        # σ₁ = F₁(C̄₁₁ẑ₁ − v₁), σ₂ likewise
        w1 = (-self.rho1) * s1 / (xp.abs(s1) + self.delta3)
        w2 = (-self.rho2) * s2 / (xp.abs(s2) + self.delta4)
        fh = self.f(xp, [_lin(r, z) for r in self.Tinv], self.nominal)
        dz = []
        for i in range(3):
            acc = _lin(self.Ab[i], z) + _lin(self.T[i], fh)
            acc = _add(acc, self.Bb[i], u)
            acc = _add(acc, self.Ew1[i], w1)
            acc = _add(acc, self.Ew2[i], w2)
            acc = _add(acc, self.Le1[i], e1)
            dz.append(_add(acc, self.Le2[i], e2))
        return dx, dz, (0.0 if fa is None else fa), w1

    def initial(self, xp, n):
        """x(0) and ẑ(0) = T x̂(0), each component a length-n array."""
        x = [xp.full(n, float(v)) for v in self.x0]
        zh = [float(sum(c * self.xhat0[j] for c, j in r)) for r in self.T]
        return x, [xp.full(n, v) for v in zh]


def run_rk4(M: dict, draws, dt: float, t_final: float, t_eval: float, t_end: float):
    """MC over the samples of `draws` ((n, 4): the two amplitude factors and the two phases of the
    disturbance), noise-free, RK4 at dt; the metric as smojax.dynamics.metrics: rms of f̂_a − f_a at the
    steps t_k = k·dt in [t_eval, t_end]. Returns (rms per sample, finite per sample, loop seconds,
    steps)."""
    import numpy as np

    sysm = Ex61(M)
    P = np.asarray(draws, np.float64)
    n = P.shape[0]
    # Σ aᵢ sin(ωᵢt + φᵢ) = Σ (aᵢ cos φᵢ) sin ωᵢt + (aᵢ sin φᵢ) cos ωᵢt: the two transcendentals of
    # each frequency are shared by all samples, which keep only their two coefficients.
    q, nk = len(sysm.amp), len(sysm.amp[0])
    assert q == 1 and nk == 2, "the benchmark's draws scale and shift the two components of d"
    a = [sysm.amp[0][k] * P[:, k] for k in range(nk)]
    alpha = [a[k] * np.cos(P[:, 2 + k]) for k in range(nk)]
    beta = [a[k] * np.sin(P[:, 2 + k]) for k in range(nk)]
    om = sysm.freq[0]

    def shared(t):
        return ([(math.sin(w * t), math.cos(w * t)) for w in om], sysm.u_amp * math.sin(sysm.u_freq * t),
                t >= sysm.t0)

    def stage(sh, x, z):
        sc, u_in, on = sh
        d = alpha[0] * sc[0][0] + beta[0] * sc[0][1]
        for k in range(1, nk):
            d = d + alpha[k] * sc[k][0] + beta[k] * sc[k][1]
        return sysm.rhs(np, x, z, [d], u_in, on)

    x, z = sysm.initial(np, n)
    sse = np.zeros(n)
    count = 0
    n_steps = int(math.ceil(t_final / dt - 1e-9))
    h2, h6 = dt / 2, dt / 6
    eps = 1e-9 * dt
    t_loop = time.perf_counter()
    for k in range(n_steps):
        t = k * dt
        sh0, sh1, sh2 = shared(t), shared(t + h2), shared(t + dt)
        dx1, dz1, fa, w1 = stage(sh0, x, z)
        if t_eval - eps <= t <= t_end + eps:
            e = w1 - fa
            sse += e * e
            count += 1
        dx2, dz2, _, _ = stage(sh1, [a + h2 * b for a, b in zip(x, dx1)], [a + h2 * b for a, b in zip(z, dz1)])
        dx3, dz3, _, _ = stage(sh1, [a + h2 * b for a, b in zip(x, dx2)], [a + h2 * b for a, b in zip(z, dz2)])
        dx4, dz4, _, _ = stage(sh2, [a + dt * b for a, b in zip(x, dx3)], [a + dt * b for a, b in zip(z, dz3)])
        x = [a + h6 * (k1 + 2.0 * (k2 + k3) + k4) for a, k1, k2, k3, k4 in zip(x, dx1, dx2, dx3, dx4)]
        z = [a + h6 * (k1 + 2.0 * (k2 + k3) + k4) for a, k1, k2, k3, k4 in zip(z, dz1, dz2, dz3, dz4)]
    loop = time.perf_counter() - t_loop
    ok = np.ones(n, bool)
    for c in x + z:
        ok &= np.isfinite(c)
    return np.sqrt(sse / max(count, 1)), ok, loop, n_steps
