"""Independent references for the paper's examples: the plant and the observer written out by hand
from the paper's equations (no smojax code), solved by `scipy.integrate.solve_ivp` (LSODA,
rtol 1e-10) in two pieces at the fault's onset t₀, where f_a jumps.

y = (x, ẑ): the plant's state and the observer's estimate in the decoupled coordinates z = Tx.
Each example gives `rhs(t, y, fault_on)`, `injections(y)` (w₁, w₂ of the smoothed law, then the
output errors) and `fault(t, y)`; f̂_a = w₁.
"""
from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.integrate import solve_ivp

TOL = {"method": "LSODA", "rtol": 1e-10, "atol": 1e-12, "dense_output": True}

# ---------------------------------------------------------------- Example 6.1

RHO_61, DELTA_61 = (10.0, 10.0), (0.01, 0.1)  # ρ₁ ρ₂, δ₃ δ₄ of experiments/paper/ex61_fault1.toml

# the boundary-layer laws w = φ(σ; ρ, δ), applied to both injections
LAWS = {"smooth": lambda s, rho, d: -rho * s / (abs(s) + d),  # (5.6)
        "saturation": lambda s, rho, d: -rho * min(max(s / d, -1.0), 1.0),
        "tanh": lambda s, rho, d: -rho * math.tanh(s / d)}


def injections_61(y, law="smooth", delta3=DELTA_61[0]):
    """w₁, w₂ of (6.7) and e₁ = v₁ − C̄₁₁ẑ₁, e₂ = v₂ − ẑ₃ (F₁ = 1, F₂ = −7)."""
    _, x2, x3, _, z2, z3 = y
    e1, e2 = (x2 - x3) - z2, x3 - z3
    s1, s2 = -e1, 7.0 * e2
    phi = LAWS[law]
    return phi(s1, RHO_61[0], delta3), phi(s2, RHO_61[1], DELTA_61[1]), e1, e2


def rhs_61(t, y, fault_on, law="smooth", delta3=DELTA_61[0]):
    """Example 6.1 (6.1)–(6.3), f_a = sin u, and its observer (6.7): T of (3.7) with D = [0 1 1]ᵀ gives
    z = (x₁, x₂ − x₃, x₃) and S = [1 −1; 0 1] gives v = (y₁ − y₂, y₂), so Ā = [0 1 0.1; 5 −2 0;
    −0.1 0 −1], B̄ = [1 0 1]ᵀ, Ē = [5 15 −14]ᵀ, C̄₁₁ = [0 1], C̄₂₂ = 1 and f̄ = T f(T⁻¹ẑ) =
    [−0.2(ẑ₂ + ẑ₃), 0.2|ẑ₁ + ẑ₂ + ẑ₃|, 0.5 sin ẑ₃]; L1 = [6 8]ᵀ, L2 = 1."""
    x1, x2, x3, z1, z2, z3 = y
    u = 0.5 * math.sin(t) - 15.0 * x2
    fa = math.sin(u) if fault_on else 0.0
    d = 4.0 * math.sin(5.0 * t) + math.sin(50.0 * t)
    s3 = 0.5 * math.sin(x3)
    w1, w2, e1, e2 = injections_61(y, law, delta3)
    return [x2 - 0.9 * x3 - 0.2 * x2 + u + 5.0 * fa,
            4.9 * x1 - 2.0 * x2 + x3 + 0.2 * abs(x1 + x2) + s3 + u + fa + d,
            -0.1 * x1 - x3 + s3 + u - 14.0 * fa + d,
            z2 + 0.1 * z3 - 0.2 * (z2 + z3) + u + 5.0 * w1 + 6.0 * e1,
            5.0 * z1 - 2.0 * z2 + 0.2 * abs(z1 + z2 + z3) + 15.0 * w1 + 8.0 * e1,
            -0.1 * z1 - z3 + 0.5 * math.sin(z3) + u - 14.0 * w2 + e2]


def fault_61(t, y):
    return np.sin(0.5 * np.sin(t) - 15.0 * y[1])


# ---------------------------------------------------------------- Example 6.2

GRAVITY_62 = 0.15 * 9.8 * 0.3 / 2.0  # mgl/J_l of the robot, 0.2205


def injections_62(y):
    """w₁, w₂ of Example 6.2's observer and e₁ = v₁ − C̄₁₁ẑ₁ = (x₁ − ẑ₁, x₃ − ẑ₃), e₂ = x₄ − ẑ₄
    (F₁ = [1 1], F₂ = 1, ρ₁ = 8, δ₃ = 0.1, ρ₂ = 25, δ₄ = 0.02)."""
    ea, eb, e2 = y[0] - y[4], y[2] - y[6], y[3] - y[7]
    s1, s2 = -(ea + eb), -e2
    return -8.0 * s1 / (abs(s1) + 0.1), -25.0 * s2 / (abs(s2) + 0.02), ea, eb, e2


def rhs_62(t, y, fault_on):
    """The robot (6.9)–(6.11) (A from k = 2, F_l = 0.5, F_m = 1, J_l = 2, J_m = 1; D, E of (6.11)),
    u = 8 sin(t/3), d = 2 sin 5t, f_a = sin 3t, and the observer in z = Tx = (q₁, q̇₁ − 2q̇₂, q₂, q̇₂)
    with the blocks of (6.14) (S = I), L1 and L2 = 199 of experiments/paper/ex62.toml."""
    x1, x2, x3, x4, z1, z2, z3, z4 = y
    u, d = 8.0 * math.sin(t / 3.0), 2.0 * math.sin(5.0 * t)
    fa = math.sin(3.0 * t) if fault_on else 0.0
    w1, w2, ea, eb, e2 = injections_62(y)
    return [x2 + 2.929 * fa,
            -x1 - 0.25 * x2 + x3 - GRAVITY_62 * math.sin(x1) + 3.814 * fa + d,
            x4 + 4.0 * fa,
            2.0 * x1 - 2.0 * x3 - x4 + u + fa + 0.5 * d,
            z2 + 2.0 * z4 + 2.929 * w1 + 10.75 * ea,
            -5.0 * z1 - 0.25 * z2 + 5.0 * z3 + 1.5 * z4 - GRAVITY_62 * math.sin(z1) - 2.0 * u + 1.814 * w1
            + 2.313 * ea + 5.0 * eb,
            z4 + 4.0 * w1 + 10.0 * eb,
            2.0 * z1 - 2.0 * z3 - z4 + u + w2 + 199.0 * e2]


def fault_62(t, y):
    return np.sin(3.0 * t)


# ---------------------------------------------------------------- solving


@dataclass(frozen=True)
class Exact:
    before: Callable  # y(t) on [0, t₀] (dense output)
    after: Callable   # y(t) on [t₀, t_final]
    injections: Callable
    fault: Callable

    def fault_hat(self, t):
        """w₁ at times t ≥ t₀."""
        return np.array([self.injections(y)[0] for y in self.after(t).T])

    def rms_error(self, t_eval, t_end, n):
        """RMS of w₁ − f_a at n evenly spaced times of [t_eval, t_end]."""
        t = np.linspace(t_eval, t_end, n)
        return float(np.sqrt(np.mean((self.fault_hat(t) - self.fault(t, self.after(t))) ** 2)))


def solve(rhs, injections, fault, y0, t0, t_final, extra=()) -> Exact:
    before = solve_ivp(rhs, (0.0, t0), y0, args=(False, *extra), **TOL)
    after = solve_ivp(rhs, (t0, t_final), before.y[:, -1], args=(True, *extra), **TOL)
    return Exact(before.sol, after.sol, lambda y: injections(y, *extra), fault)


def example_61(t0=2.0, t_final=12.0, law="smooth", delta3=DELTA_61[0]) -> Exact:
    """x(0) = [−1 0 3], ẑ(0) = 0; `law` one of LAWS with δ₃ = delta3."""
    return solve(rhs_61, injections_61, fault_61, [-1.0, 0.0, 3.0, 0.0, 0.0, 0.0], t0, t_final, (law, delta3))


def example_62(t0=2.0, t_final=20.0) -> Exact:
    """x(0) = [−5 −8.5 3 6], ẑ(0) = 0."""
    return solve(rhs_62, injections_62, fault_62, [-5.0, -8.5, 3.0, 6.0, 0.0, 0.0, 0.0, 0.0], t0, t_final)
