"""Numerical kernels below the physics: branch-free sin/cos (fastmath), small matrix products and one-evaluation transcendentals (smallmat), and the structure-of-arrays batching (soa). The engine applies them; the physics never imports soa."""


def float64():
    """`jax.enable_x64(True)`, as a context manager or a decorator: the one place that scopes JAX to
    float64. The design-time and host-side work (the decoupling's blocks, the Lyapunov and LMI gains,
    a study's draws and tables, the convergence reruns, a gradient's line search) compares numbers
    near their round-off and must give the same answer whatever the process's setting; importing
    smojax switches nothing on (the CLI runs in float64 throughout). JAX is imported on the call."""
    import jax

    return jax.enable_x64(True)
