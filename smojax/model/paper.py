"""The paper's numbers for its two examples, in one place: the plants of Example 6.1 (6.1)–(6.3) and
Example 6.2 (6.9)–(6.11), and the values of their studies (inputs, initial states, the observers'
gains and ρ, δ, the faults and disturbances, the design's weights and poles).

`smojax.model.examples` builds the two `Plant`s from these numbers; the config (`smojax.config.PAPER`)
takes `CONFIG` as each built-in system's defaults, so that a study file only states what it changes.
Plain Python numbers and no imports: the config reads them before JAX is imported (a mistyped key is
refused without it).
"""

# ---------------------------------------------------------------- Example 6.1

EXAMPLE_6_1 = dict(  # (6.1)
    A=[[0.0, 1.0, -0.9], [4.9, -2.0, 1.0], [-0.1, 0.0, -1.0]],
    B=[[1.0], [1.0], [1.0]],
    C=[[0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
    D=[[0.0], [1.0], [1.0]],
    E=[5.0, 1.0, -14.0],
)
COEFFS_6_1 = dict(a=0.2, b=0.2, c=0.5)  # of f (6.2)

# ---------------------------------------------------------------- Example 6.2

ROBOT = dict(k=2.0, F_m=1.0, F_l=0.5, J_m=1.0, J_l=2.0, m=0.15, g=9.8, l=0.3)  # (6.9), SI units: mgl/J_l = 0.2205
EXAMPLE_6_2 = dict(  # (6.11): A and B are derived from ROBOT by the motion equations (6.9)
    C=[[1.0, 0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1.0]],
    D=[[0.0], [1.0], [0.0], [0.5]],
    E=[2.929, 3.814, 4.0, 1.0],
)

# ---------------------------------------------------------------- the studies' values, as config sections

CONFIG = {
    "example_6_1": {
        "input": {"amplitude": 0.5, "frequency": 1.0, "K": [[15.0, 0.0]]},  # u = 0.5 sin t − 15 y₁ (6.3)
        "plant": {"x0": [-1.0, 0.0, 3.0]},
        "observer": {"L1": [[6.0], [8.0]], "L2": [[1.0]], "F1": [[1.0]], "F2": [[-7.0]],  # (6.7)
                     "rho1": 10.0, "rho2": 10.0, "delta3": 0.01, "delta4": 0.1,
                     "xhat0": [0.0, 0.0, 0.0]},
        "fault": {"kind": "sin_u", "t0": 2.0},
        "disturbance": {"amplitude": [[4.0, 1.0]], "frequency": [[5.0, 50.0]]},
        "design": {"Q1": [[1.0, 0.0], [0.0, 1.0]], "Q2": [[2.0]], "poles1": [-5.0, -5.0], "poles2": [-2.0]},
    },
    "example_6_2": {
        "input": {"amplitude": 8.0, "frequency": 1.0 / 3.0},  # u = 8 sin(t/3) (6.15)
        "plant": {"x0": [-5.0, -8.5, 3.0, 6.0]},
        "observer": {"L1": [[10.75, 0.0], [2.313, 5.0], [0.0, 10.0]], "L2": [[199.0]],
                     "F1": [[1.0, 1.0]], "F2": [[1.0]],
                     "rho1": 8.0, "rho2": 25.0, "delta3": 0.1, "delta4": 0.02,
                     "xhat0": [0.0, 0.0, 0.0, 0.0]},
        "fault": {"kind": "sin", "frequency": 3.0, "t0": 2.0},
        "disturbance": {"amplitude": [[2.0]], "frequency": [[5.0]]},
        # the poles of the paper's A₀₁, A₀₂; place() returns its L₁ (2.3125 for its 2.313) and L₂
        "design": {"poles1": [-1.0, -10.0, -10.0], "poles2": [-200.0]},
    },
}
