"""Output-error injections of Sections 4–5, explicit and solved implicitly.

For a scalar sliding variable σ = F(v̂ − v):
  discontinuous (4.4)/(4.5):  w = −ρ σ/|σ|   (0 at σ = 0)
  smooth (5.6):               w = −ρ σ/(|σ| + δ)

The implicit forms solve σ⁺ = r + m·w(σ⁺) for w, with r the end-of-step σ without injection and
m = ∂σ⁺/∂w > 0 (≈ dt·F C̄ Ē). Both have closed forms, so a step is as cheap as an explicit one and
the boundary layer's eigenvalue −ρm/(δ·dt) no longer limits dt (DESIGN.md, stiffness note).
"""
from __future__ import annotations

import jax.numpy as jnp

KINDS = ("smooth", "discontinuous")


def _safe_sign(s):
    return jnp.where(s > 0, 1.0, jnp.where(s < 0, -1.0, 0.0))


def smooth(sigma, rho, delta):
    """(5.6): −ρσ/(|σ| + δ)."""
    return -rho * sigma / (jnp.abs(sigma) + delta)


def discontinuous(sigma, rho):
    """(4.4): −ρ sign(σ), 0 at σ = 0."""
    return -rho * _safe_sign(sigma)


def explicit(kind, sigma, rho, delta):
    return smooth(sigma, rho, delta) if kind == "smooth" else discontinuous(sigma, rho)


def smooth_implicit(r, m, rho, delta):
    """w with σ = r + m·w and w = −ρσ/(|σ| + δ).

    sign(σ) = sign(r); s = |σ| is the positive root of s² + (δ + ρm − |r|)s − |r|δ = 0, written in
    the cancellation-free form for each sign of the linear coefficient b. The discriminant is
    b² + 4|r|δ > 0 for δ > 0, so both branches (and their gradients) stay finite.
    """
    ar = jnp.abs(r)
    b = delta + rho * m - ar
    root = jnp.sqrt(b * b + 4.0 * ar * delta)
    s_pos = 2.0 * ar * delta / jnp.where(b > 0, b + root, 1.0)
    s_neg = 0.5 * (root - b)
    s = jnp.where(b > 0, s_pos, s_neg)
    return -rho * _safe_sign(r) * s / (s + delta)


def discontinuous_implicit(r, m, rho):
    """w ∈ −ρ Sign(σ) with σ = r + m·w: σ = 0 and w = −r/m while |r| ≤ ρm, else w = −ρ sign(r).

    The selection inside the band is the equivalent injection w_eq of (5.3)–(5.4).
    """
    return -jnp.clip(r / m, -rho, rho)


def implicit(kind, r, m, rho, delta):
    return smooth_implicit(r, m, rho, delta) if kind == "smooth" else discontinuous_implicit(r, m, rho)
