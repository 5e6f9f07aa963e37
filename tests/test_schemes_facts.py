"""Each fact about the schemes stated once: tableaux check themselves, every stability limit comes from
a tableau, the sliding gains from one function, the advice from the registry."""
import math
from types import SimpleNamespace

import numpy as np
import pytest

from smojax import load_config
from smojax.config.experiment import Experiment
from smojax.dynamics import sampled
from smojax.dynamics.schemes import (EULER, HEUN, RK4, SCHEMES, ButcherTableau, implicit_alternative, sliding_gains,
                                     stability_warning)
from smojax.study.convergence import _rate, expected_order

EX61 = "experiments/paper/ex61_fault1.toml"


@pytest.fixture(scope="module")
def ex61():
    return Experiment(load_config(EX61))


def test_a_tableau_whose_nodes_are_not_its_row_sums_is_refused():
    with pytest.raises(ValueError, match="row sums"):
        ButcherTableau(c=(0.0, 0.5), a=((), (1.0,)), b=(0.5, 0.5))  # Heun's a with the midpoint's c
    ButcherTableau(c=(0.0, 0.5), a=((), (0.5,)), b=(0.0, 1.0))  # the midpoint rule is consistent


def test_stability_limits_from_the_tableaux():
    # R(z) = 1 + z: |1 − y| ≤ 1 up to y = 2; Heun 1 + z + z²/2 also reaches 2; RK4's real limit 2.7853
    # (Hairer & Wanner, Solving ODEs II, Table IV.2.1)
    assert EULER.real_stability_limit() == pytest.approx(2.0, abs=1e-12)
    assert HEUN.real_stability_limit() == pytest.approx(2.0, abs=1e-12)
    assert RK4.real_stability_limit() == pytest.approx(2.785293563, abs=1e-8)
    # the sampled observer's explicit updates carry Euler's limit, the implicit one none
    assert sampled.DISCRETISATIONS["euler"].stability_limit == pytest.approx(2.0, abs=1e-12)
    assert sampled.DISCRETISATIONS["implicit"].stability_limit is None


def test_sliding_gains_against_matrix_products(ex61):
    des, dec = ex61.design, ex61.decoupled
    m1, m2 = sliding_gains(des, dec)
    # a second method: the products F C̄ Ē as matrices; m₁ = 15 gives the dt·ρ₁m₁/δ₃ = 15 of dt = 1e-3
    assert m1 == pytest.approx(float((des.F1 @ dec.C11 @ dec.E1)[0]), rel=1e-14) == pytest.approx(15.0, rel=1e-12)
    assert m2 == pytest.approx(float((des.F2 @ dec.C22 @ dec.E2)[0]), rel=1e-14)
    # with directions E, (2, n): each gain reads its own block
    E = np.arange(1.0, 2 * dec.T.shape[0] + 1).reshape(2, -1)
    g1, g2 = sliding_gains(des, dec, E)
    assert g1 == pytest.approx(float((des.F1 @ dec.C11 @ E[0, :dec.n1])[0]), rel=1e-14)
    assert g2 == pytest.approx(float((des.F2 @ dec.C22 @ E[1, dec.n1:])[0]), rel=1e-14)


def test_the_advice_names_a_registered_implicit_scheme():
    smooth = "smooth"
    assert implicit_alternative("euler", smooth) == "semi_implicit"
    assert implicit_alternative("semi_implicit", smooth) == "imex3"  # never the scheme itself
    no_implicit = SimpleNamespace(name="no_implicit", implicit=None, init=lambda dtype: ())
    assert implicit_alternative("euler", no_implicit) is None


def test_the_warning_is_data_and_each_caller_words_it(ex61):
    w = stability_warning("euler", ex61.design, ex61.decoupled, 1e-3)
    assert (w.scheme, w.limit, w.alternative) == ("euler", pytest.approx(2.0), "semi_implicit")
    # dt·ρ₁m₁/δ₃ = 1e-3·10·15/0.01 = 15; dt·ρ₂m₂/δ₄ = 1e-3·10·|m₂|/0.1
    (mode, formula, r1), = [p for p in w.past if p[0] == "σ₁"]
    assert (formula, r1) == ("ρ₁m₁/δ₃", pytest.approx(15.0))
    assert w.stable_step == pytest.approx(1e-3 * 2.0 / max(p[2] for p in w.past))
    assert "σ₁: Ts·ρ₁m₁/δ₃ = 15" in w.ratios("Ts")
    assert "|λ|dt < 2:" in w.text() and 'solver.scheme = "semi_implicit"' in w.text()
    assert stability_warning("semi_implicit", ex61.design, ex61.decoupled, 1e-3) is None


def test_the_sampled_warning_states_the_tableau_limit():
    cfg = load_config(EX61, {"observer.implementation": "sampled", "observer.discretisation": "euler",
                             "observer.sample_period": 1e-3})
    w = Experiment(cfg).warning()
    assert "|λ|Ts < 2 (σ₁: Ts·ρ₁m₁/δ₃ = 15" in w and 'observer.discretisation = "implicit"' in w


def test_the_convergence_rate_is_read_against_the_declared_order():
    cfg = load_config(EX61)
    assert expected_order(cfg) == 1  # semi-implicit: the held injection is first order in dt
    assert SCHEMES["semi_implicit"].order == 4  # its tableau's, with no injection acting
    assert expected_order(load_config(EX61, {"solver.scheme": "heun"})) == 2
    assert expected_order(load_config(EX61, {"observer.implementation": "sampled",
                                             "observer.sample_period": 1e-3})) is None
    text = _rate(dict(order=2, ratio={"rms_error": 3.9, "max_error": None}))
    assert "rms_error 3.9" in text and "2^2 = 4" in text and "max_error" not in text
    assert math.isclose(2.0 ** SCHEMES["rk4"].injection_order, 16.0)
