"""Two-mass drive: a DC motor turning a load through an elastic shaft, with a fault on the motor's
voltage and an unknown load torque.

    x = [i, omega_m, twist, omega_l]:  i armature current [A], omega_m motor speed [rad/s],
        twist = θ_m − θ_l shaft twist [rad], omega_l load speed [rad/s]
    L di/dt        = −R i − k_e omega_m + u + f_a                     (f_a: the voltage fault [V])
    J_m domega_m/dt = k_t i − k twist − c (omega_m − omega_l)
    dtwist/dt      = omega_m − omega_l
    J_l domega_l/dt = k twist + c (omega_m − omega_l) − b_l omega_l − T_c tanh(omega_l/w_c) + d
    y = [i, omega_l]   (a current sensor and a load-side tachometer)

d is the load torque [N·m], unknown; T_c tanh(omega_l/w_c) is a smooth Coulomb friction of the load,
the known nonlinearity f of (2.1). The numbers are a small laboratory servo's (a 0.5 N·m/A motor,
a shaft whose torsional mode is near 12 Hz); they are this example's, not taken from a source.

Why this plant is in the repository: the disturbance enters at omega_l, which is measured, so the
paper's T of (3.7) is the identity and z₂ = omega_l, which the voltage fault does not reach
(Ē₂ = 0); the general construction gives the same z₂. `smojax design` searches the family of
decouplings, z₂ = omega_l + K·i, and finds a well-conditioned one with Ē₂ ≠ 0.

`torque_fault` is the same drive with the fault on the motor's torque and y = [omega_m, omega_l]:
no decoupling works for it (the fault can hold omega_m at any value while the twist sits still:
an invariant zero at s = 0), and `smojax design` says which sensor fixes it.
"""
import jax.numpy as jnp

from smojax import Plant

PARAMS = dict(R=1.0, L=0.01, k_t=0.5, k_e=0.5, J_m=0.01, J_l=0.05, k=50.0, c=0.1, b_l=0.05,
              T_c=0.05, w_c=0.1)
STATES = ("i", "omega_m", "twist", "omega_l")
UNITS = ("A", "rad/s", "rad", "rad/s")


def _A(p):
    R, L, kt, ke, Jm, Jl, k, c, bl = (p[n] for n in ("R", "L", "k_t", "k_e", "J_m", "J_l", "k", "c", "b_l"))
    zero = 0.0 * R  # every entry traced when the parameters are
    return jnp.array([
        [-R / L, -ke / L, zero, zero],
        [kt / Jm, -c / Jm, -k / Jm, c / Jm],
        [zero, 1.0 + zero, zero, -1.0 + zero],
        [zero, c / Jl, k / Jl, -(c + bl) / Jl],
    ])


def voltage_fault(p):
    """A, B, D, E of (2.1): the fault adds to the motor voltage u."""
    zero = 0.0 * p["L"]
    B = jnp.array([[1.0 / p["L"]], [zero], [zero], [zero]])
    return dict(A=_A(p), B=B, D=jnp.array([[zero], [zero], [zero], [1.0 / p["J_l"]]]), E=B[:, 0])


def torque_fault_matrices(p):
    """As `voltage_fault`, but the fault adds to the motor's torque (a fault of the drive's torque loop)."""
    m = voltage_fault(p)
    zero = 0.0 * p["L"]
    return dict(m, E=jnp.array([zero, 1.0 / p["J_m"], zero, zero]))


def load_friction(t, x, u, p):
    """f(t, x, u, params) of (2.1): the load's smooth Coulomb friction −T_c tanh(omega_l/w_c)/J_l."""
    zero = jnp.zeros_like(x[0])
    return jnp.stack([zero, zero, zero, -p["T_c"] * jnp.tanh(x[3] / p["w_c"]) / p["J_l"]])


plant = Plant(
    name="two_mass_drive",
    matrices=voltage_fault,
    C=[[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]],
    f=load_friction,
    params=PARAMS,
    states=STATES,
    outputs=("i", "omega_l"),
    units=UNITS,
)

# the same drive with a load-torque fault, measuring both speeds
torque_fault = plant.replace(name="two_mass_torque_fault", matrices=torque_fault_matrices,
                             C=[[0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]], outputs=("omega_m", "omega_l"))
