"""The implicit–explicit scheme `imex3` (schemes.ARS443): the pair's order conditions, its order on
the reconstruction of Example 6.1 against the semi-implicit scheme's, its gradient, and the laws it
refuses."""
import dataclasses

import jax
import numpy as np
import pytest

import paper_odes
from smojax import INJECTIONS, SCHEMES, ConfigError, Experiment, load_config
from smojax.cli import main
from smojax.dynamics.schemes import ARS443

EX61 = "experiments/paper/ex61_fault1.toml"


def test_ars443_is_a_third_order_l_stable_pair():
    E, I = ARS443.matrices()
    c, bE, bI = np.asarray(ARS443.c), E[-1], I[-1]
    for b in (bE, bI):  # the eight conditions of order 3 of an additive pair with one c
        assert b.sum() == pytest.approx(1) and b @ c == pytest.approx(1 / 2) and b @ c**2 == pytest.approx(1 / 3)
        assert b @ E @ c == pytest.approx(1 / 6) and b @ I @ c == pytest.approx(1 / 6)
    for z in (-1e3, -1e6):  # R(z) = 1 + z bᵀ(I − zA)⁻¹𝟙 of the implicit part → 0: the boundary layer is damped
        R = 1 + z * bI @ np.linalg.solve(np.eye(len(c)) - z * I, np.ones(len(c)))
        assert abs(R) < 3 / abs(z)
    plant = SCHEMES["imex3"].tableau  # the plant's explicit tableau: stages 1…4, weights the last row
    assert plant.b == ARS443.a_explicit[-1] and SCHEMES["imex3"].stability_limit(INJECTIONS["smooth"]) is None


def _rms(scheme, dt, law="smooth"):
    e = Experiment(load_config(EX61, {"solver.t_final": 8.0, "metrics.t_end": 8.0, "solver.dt": dt,
                                      "solver.scheme": scheme, "observer.injection": law}))
    return float(jax.jit(e.simulator())(e.base_params())[0]["rms_error"])


@pytest.mark.slow
def test_imex3_reconstructs_at_a_tenfold_step_where_the_held_injection_does_not():
    """Over [4, 8] s against the continuous observer's exact solution (the hand-worked ODE by
    `solve_ivp`, tests/paper_odes.py, sampled every 1e-3 s): imex3 is 4.9 % off at dt = 1e-2 and
    0.75 % at 5e-3 (ratio 6.5, order 2.7; 0.1 % at 1e-3); semi_implicit is 18 % off at 5e-3, its
    injection held over the step making the sliding motion first order."""
    ref = paper_odes.example_61(t_final=8.0).rms_error(4.0, 8.0, 4001)  # 8.1215e-4
    errs = [abs(_rms("imex3", dt) / ref - 1) for dt in (1e-2, 5e-3)]
    assert errs[0] < 0.07 and errs[1] < 0.012 and errs[0] / errs[1] > 4, errs
    semi = abs(_rms("semi_implicit", 5e-3) / ref - 1)
    assert semi > 10 * errs[1], (semi, errs)


@pytest.mark.parametrize("law", ["super_twisting", "discontinuous_lpf"])
def test_a_law_with_a_state_is_refused(tmp_path, capsys, law):
    with pytest.raises(ConfigError, match="no internal state"):
        load_config(EX61, {"solver.scheme": "imex3", "observer.injection": law})
    assert main(["run", EX61, "--set", 'solver.scheme="imex3"', "--set", f'observer.injection="{law}"',
                 "--out", str(tmp_path / "r")]) == 2
    assert "use solver.scheme = \"semi_implicit\"" in capsys.readouterr().err and not (tmp_path / "r").exists()


@pytest.mark.slow
def test_gradient_through_the_implicit_stages_matches_central_differences():
    """`smojax tune` differentiates through every stage's closed-form root (measured: 0.0793225440088
    against 0.0793225440131 by central differences of ±1e-5)."""

    e = Experiment(load_config(EX61, {"solver.scheme": "imex3", "solver.dt": 5e-3, "solver.t_final": 6.0,
                                      "metrics.t_end": 6.0}))
    sim, p = e.simulator(), e.base_params()

    def rms(d3):
        return sim(dict(p, design=dataclasses.replace(p["design"], delta3=d3)))[0]["rms_error"]

    g = float(jax.jit(jax.grad(rms))(np.float64(0.01)))
    fd = float((jax.jit(rms)(0.01 + 1e-5) - jax.jit(rms)(0.01 - 1e-5)) / 2e-5)
    assert g == pytest.approx(fd, rel=1e-6) and g > 0
