"""The paper's two plants as `Plant`s, through the same public API as any other plant:
Example 6.1 (6.1)–(6.3) and the elastic-joint robot of Example 6.2 (6.9)–(6.11).

Their numbers are `smojax.model.paper`'s. Their inputs u = 0.5 sin t − 15 y₁ (6.3) and
u = 8 sin(t/3) (6.15) are the config's `[input]` law (`paper.CONFIG`), so a study can change them.
"""
from __future__ import annotations

import jax.numpy as jnp

from smojax.model import paper
from smojax.model.system import Plant

# ---------------------------------------------------------------- Example 6.1


def _f_61(t, x, u, p):
    """f(x,u,t) of (6.2): [−a x₂, b|x₁+x₂| + c sin x₃, c sin x₃] with a = b = 0.2, c = 0.5."""
    s = p["c"] * jnp.sin(x[2])
    return jnp.stack([-p["a"] * x[1], p["b"] * jnp.abs(x[0] + x[1]) + s, s])


EXAMPLE_6_1 = Plant(
    name="example_6_1",
    **paper.EXAMPLE_6_1,
    f=_f_61,
    params=dict(paper.COEFFS_6_1),
    states=("x1", "x2", "x3"),
    outputs=("y1", "y2"),
    doc="Example 6.1 of the paper: a third-order nonlinear system (6.1)–(6.2) (n = 3, p = 2 outputs, "
        "one actuator fault, one disturbance), observer (6.7); a, b, c are the coefficients of f.",
    source="smojax.model.examples",
)


def example_61(**physical) -> Plant:
    """Example 6.1; keyword arguments override the coefficients a, b, c of f (model mismatch)."""
    return EXAMPLE_6_1.with_params(**physical)


# ---------------------------------------------------------------- Example 6.2


def _matrices_62(p):
    """(6.10) derived from the motion equations (6.9) with x = [q₁, q̇₁, q₂, q̇₂].

    J_l q̈₁ + F_l q̇₁ + k(q₁ − q₂) + mgl sin q₁ = 0,   J_m q̈₂ + F_m q̇₂ − k(q₁ − q₂) = u.
    E and D are the paper's numbers (6.11); they are not derived from the physics.
    """
    k, Jl, Jm = p["k"], p["J_l"], p["J_m"]
    z = 0.0 * k  # keeps every entry traced when the parameters are
    A = jnp.array([
        [z, 1.0 + z, z, z],
        [-k / Jl, -p["F_l"] / Jl, k / Jl, z],
        [z, z, z, 1.0 + z],
        [k / Jm, z, -k / Jm, -p["F_m"] / Jm],
    ])
    return dict(A=A, B=jnp.array([[z], [z], [z], [1.0 / Jm]]))


def _f_62(t, x, u, p):
    """f of (6.11): [0, −(mgl/J_l) sin x₁, 0, 0], mgl/J_l = 0.2205 for the paper's robot."""
    gravity = p["m"] * p["g"] * p["l"] / p["J_l"]
    zero = jnp.zeros_like(x[0])
    return jnp.stack([zero, -gravity * jnp.sin(x[0]), zero, zero])


EXAMPLE_6_2 = Plant(
    name="example_6_2",
    matrices=_matrices_62,
    **paper.EXAMPLE_6_2,
    f=_f_62,
    params=dict(paper.ROBOT),
    states=("q1", "dq1", "q2", "dq2"),
    outputs=("q1", "q2", "dq2"),
    doc="Example 6.2 of the paper: the single-link flexible-joint robot (6.9) (n = 4, "
        "x = [q₁, q̇₁, q₂, q̇₂]), matrices (6.11); k, F_m, F_l, J_m, J_l, m, g, l in SI units.",
    source="smojax.model.examples",
)


def example_62(**physical) -> Plant:
    """Example 6.2; keyword arguments override k, F_m, F_l, J_m, J_l, m, g, l (SI units)."""
    return EXAMPLE_6_2.with_params(**physical)
