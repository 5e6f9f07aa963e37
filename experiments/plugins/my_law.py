"""A power-rate injection law, registered from a plugin file: w = −ρ·sign(σ)·min(1, |σ|/δ)^α.

Inside the boundary layer |σ| < δ the injection grows as (|σ|/δ)^α, outside it is the discontinuous
−ρ sign σ of (4.4). α = 1 is the boundary-layer saturation law (`saturation`); α > 1 flattens w
near σ = 0 (less gain against noise, a wider band of σ). The law declares its own parameter α, so
that `observer.alpha` is a config key with its default and bounds, a per-sample value a study may
sweep, and a parameter `smojax tune` may tune. A config names this file with

    plugins = ["my_law.py"]    # relative to the config file

Implicit form: with σ⁺ = r + m·w(σ⁺) (m > 0; `smojax.dynamics.injection`), sign σ⁺ = sign r and
s = |σ⁺| is the root of h(s) = s + ρm·min(1, s/δ)^α − |r|. Outside the layer (|r| ≥ δ + ρm),
s = |r| − ρm and w = −ρ sign r. Inside, h is increasing and convex on [0, δ] for α ≥ 1, so Newton's
method started above the root, at s₀ = min(|r|, δ, δ(|r|/ρm)^{1/α}) (each an upper bound: h(s₀) ≥ 0),
falls monotonically to it. For α = 1 the first step lands on the root, s = |r|δ/(δ + ρm): the
saturation law's implicit solution.
"""
import jax
import jax.numpy as jnp

from smojax.dynamics.injection import INJECTIONS, InjectionLaw, safe_sign
from smojax.registry import Param

NEWTON_STEPS = 24  # to round-off for α ∈ [1, 4], ρm/δ up to 10⁴ (tests/test_plugins.py checks against bisection)


def _power(x, p):
    """x^p for x ≥ 0 and p ≥ 0, with 0^0 = 1 and finite gradients in x and p at x = 0."""
    pos = x > 0
    return jnp.where(pos, jnp.where(pos, x, 1.0) ** p, jnp.where(p == 0, 1.0, 0.0))


@INJECTIONS.register
class PowerRate(InjectionLaw):
    name = "power_rate"
    params = {"alpha": Param(2.0, lo=1.0, hi=4.0, doc="exponent α of |σ|/δ inside the boundary layer (1: saturation)")}

    def explicit(self, sigma, g, state):
        x = jnp.minimum(jnp.abs(sigma) / g["delta"], 1.0)
        return -g["rho"] * safe_sign(sigma) * _power(x, g["alpha"])

    def implicit(self, r, m, g, state, dt):
        rho, delta, a = g["rho"], g["delta"], g["alpha"]
        k, ar = rho * m, jnp.abs(r)

        def newton(_, s):
            x = s / delta
            h = s + k * _power(x, a) - ar
            return jnp.clip(s - h / (1.0 + k * a * _power(x, a - 1.0) / delta), 0.0, delta)

        s0 = jnp.minimum(jnp.minimum(ar, delta), delta * _power(ar / k, 1.0 / a))
        s = jax.lax.fori_loop(0, NEWTON_STEPS, newton, s0)  # one loop body to compile, not 24
        inside = -rho * safe_sign(r) * _power(jnp.minimum(s / delta, 1.0), a)
        return jnp.where(ar >= delta + k, -rho * safe_sign(r), inside), state
