"""`smojax design`: synthesis against the paper's numbers, each check failing on a system built to
fail it, the CLI report, and the admissibility gate of run/sweep."""
import io
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from numpy.testing import assert_allclose

from smojax import AssumptionError, decouple, example_61, example_62
from smojax.study.checks import FAILS, HOLDS, NOT_CHECKED, admissibility, check_design
from smojax.report.design import render
from smojax.cli import main
from smojax.config import load
from smojax.model.synthesis import (constrained_lyap, invariant_zeros, lyap, necessary_conditions, output_gain,
                              place, synthesize)

PAPER = Path(__file__).resolve().parents[1] / "experiments" / "paper"
EX61 = PAPER / "ex61_fault1.toml"
EX62 = PAPER / "ex62.toml"
FAST = {"design.gamma3": 0.4272, "design.gamma4": 0.5}  # skip the sampled estimate where not tested


@pytest.fixture(scope="module")
def d61():
    return decouple(example_61())


@pytest.fixture(scope="module")
def d62():
    return decouple(example_62())


def cfg61(**over):
    return load(EX61, {**FAST, **over})


# ------------------------------------------------------------------ the paper's numbers


def test_place_repeated_single_output_example_61(d61):
    """(6.6)–(6.7): both poles of A01 at −5 give L1 = [6 8]ᵀ; L2 = 1 puts A02 at −2."""
    assert_allclose(place(d61.A11, d61.C11, [-5, -5]), [[6.0], [8.0]], atol=1e-12)
    assert_allclose(place(d61.A22, d61.C22, [-2]), [[1.0]], atol=1e-12)


def test_place_multi_output(d62):
    # distinct poles: place_poles; {−1, −10, −10} are the poles of the paper's A01 and give its L1
    L = place(d62.A11, d62.C11, [-1, -10, -10])
    assert_allclose(L, [[10.75, 0], [2.3125, 5], [0, 10]], atol=1e-6)
    # a triple pole with two outputs: place_poles refuses, the single-output reduction does it
    L3 = place(d62.A11, d62.C11, [-5, -5, -5])
    assert_allclose(np.poly(d62.A11 - L3 @ d62.C11), np.poly([-5, -5, -5]), rtol=1e-8, atol=1e-8)
    Lc = place(d62.A11, d62.C11, [-2 + 1j, -2 - 1j, -4])
    assert_allclose(np.poly(d62.A11 - Lc @ d62.C11), np.real(np.poly([-2 + 1j, -2 - 1j, -4])), atol=1e-8)


def test_place_refuses_unobservable_and_bad_poles():
    with pytest.raises(AssumptionError, match="not observable"):
        place(np.diag([1.0, 2.0]), [[1.0, 0.0]], [-1, -2])
    with pytest.raises(ValueError, match="conjugation"):
        place([[0, 1], [0, 0]], [[1, 0]], [-1 + 1j, -2])


def test_lyapunov_pairs_example_61(d61):
    """Q1 = I gives P1 = [0.3 −0.1; −0.1 0.1], F1 = 1; Q2 = 2 gives P2 = 0.5, F2 = −7 (Example 6.1)."""
    A01 = d61.A11 - np.array([[6.0], [8.0]]) @ d61.C11
    P1 = lyap(A01, np.eye(2))
    assert_allclose(P1, [[0.3, -0.1], [-0.1, 0.1]], atol=1e-12)
    F1, res1 = output_gain(P1, d61.C11, d61.E1)
    assert_allclose(F1, [[1.0]], atol=1e-12)
    assert res1 < 1e-12
    P2 = lyap(d61.A22 - d61.C22, [[2.0]])
    assert_allclose(P2, [[0.5]], atol=1e-12)
    F2, res2 = output_gain(P2, d61.C22, d61.E2)
    assert_allclose(F2, [[-7.0]], atol=1e-12)
    assert res2 < 1e-12
    assert_allclose(invariant_zeros(d61.A11, d61.E1, d61.C11), [-5 / 3])


def test_lyapunov_pair_example_62(d62):
    """Example 6.2: for its L1 and F1 = [1 1] a P1 > 0 with Q1 > 0 and P1Ē1 = C̄11ᵀF1ᵀ exists; P2 = 1."""
    L1 = np.array([[10.75, 0.0], [2.313, 5.0], [0.0, 10.0]])
    pair = constrained_lyap(d62.A11 - L1 @ d62.C11, d62.C11, d62.E1, F=[[1.0, 1.0]], gamma=0.2205)
    assert pair.eig_P[0] > 0 and pair.eig_Q[0] > 0
    assert np.linalg.norm(pair.P @ d62.E1 - d62.C11.T @ np.array([1.0, 1.0])) < 1e-9
    assert_allclose(pair.Q, -((d62.A11 - L1 @ d62.C11).T @ pair.P + pair.P @ (d62.A11 - L1 @ d62.C11)), atol=1e-12)
    p2 = constrained_lyap(d62.A22 - 199.0 * d62.C22, d62.C22, d62.E2, F=[[1.0]])
    assert_allclose(p2.P, [[1.0]], atol=1e-12)


def test_joint_synthesis_and_free_F(d62):
    L, pair = synthesize(d62.A11, d62.C11, d62.E1, alpha=0.5)
    A0 = d62.A11 - L @ d62.C11
    assert np.linalg.eigvals(A0).real.max() < -0.5 + 1e-6
    assert pair.ok and pair.residual < 1e-9
    free = constrained_lyap(A0, d62.C11, d62.E1)  # F found with P
    assert free.ok
    assert_allclose(free.P @ d62.E1, d62.C11.T @ free.F.ravel(), atol=1e-9)


def test_lmi_names_the_failing_necessary_condition():
    A = np.diag([-1.0, -2.0])
    # G(s) = C(sI − A)⁻¹E = (−0.5s + 0.5)/((s+1)(s+2)): invariant zero at +1
    with pytest.raises(AssumptionError, match="unstable invariant zeros"):
        synthesize(A, [[1.0, -1.5]], [1.0, 1.0])
    # CE = 0: the fault does not reach the output at relative degree one
    with pytest.raises(AssumptionError, match=r"rank\(C̄Ē\) = 0 but rank\(Ē\) = 1"):
        constrained_lyap(A, [[1.0, 0.0]], [0.0, 1.0])
    assert any("not observable" in s for s in necessary_conditions(np.diag([1.0, 2.0]), [[1.0, 0.0]], [1.0, 1.0]))


# ------------------------------------------------------------------ the report on the paper's designs


def test_report_example_61():
    r = check_design(load(EX61))
    assert r.admissible and not r.warnings
    c = r.certificates
    assert_allclose(c["1"]["P"], [[0.3, -0.1], [-0.1, 0.1]], atol=1e-12)
    assert_allclose(c["1"]["F"], [[1.0]])
    assert_allclose(c["2"]["P"], [[0.5]])
    assert_allclose(r.gains["L1_from_poles"], [[6.0], [8.0]], atol=1e-12)
    # γ3 of f̄1 = [−0.2(z12 + z2), 0.2|z11 + z12 + z2|]: ‖[[0, −.2, −.2], [.2, .2, .2]]‖₂
    g3 = np.linalg.norm([[0, -0.2, -0.2], [0.2, 0.2, 0.2]], 2)
    assert_allclose(r.bounds["gamma3"], g3, rtol=1e-9)
    assert r.check("Assumption 4.2 (Lipschitz γ3, γ4)").status == NOT_CHECKED  # an estimate
    lp1 = np.linalg.eigvalsh([[0.3, -0.1], [-0.1, 0.1]])[-1]
    assert_allclose(r.mu["mu1"], 1 - 2 * g3 * lp1, rtol=1e-7)
    assert_allclose(r.mu["mu3"], lp1 * (g3 + 0.1), rtol=1e-7)
    assert_allclose(r.bounds["gamma1"], 5 / 14)  # d = 4 sin 5t + sin 50t through D̄2 d = Ē2 d̄, Ē2 = −14
    for name in ("Lemma 4.7: μ1 > 0", "Lemma 4.7: μ2 > 0", "Lemma 4.7: √(μ1μ2) > μ3 + μ4"):
        assert r.check(name).status == HOLDS
    # the RK4 limit of the config's comment: dt < 2.785·δ3/(ρ1·15), 2.785 the root of |R(−x)| = 1
    assert_allclose(r.stability["limits"]["rk4"]["dt_max"], 2.7852935634 * 0.01 / 150, rtol=1e-9)


def test_report_example_61_fault3_warns_only():
    r = check_design(load(PAPER / "ex61_fault3.toml", FAST))
    assert r.admissible
    assert r.check("(4.12) ρ1 > γ2").status == FAILS
    assert_allclose(r.bounds["gamma2"], 0.5 * np.exp(0.25 * 20))
    assert "t ≈ 12 s" in r.check("(4.12) ρ1 > γ2").detail


def test_report_example_62():
    r = check_design(load(EX62, {"design.gamma3": 0.2205, "design.gamma4": 0.0}))
    assert r.admissible and not r.warnings, render(r)
    assert r.certificates["1"]["residual"] < 1e-9
    assert_allclose(r.certificates["2"]["P"], [[1.0]])


# ------------------------------------------------------------------ each check failing


def custom(**over):
    """Example 6.1's linear part as a custom system (f = 0), for structural failures."""
    base = {"system.kind": "custom", "system.A": [[0, 1, -0.9], [4.9, -2, 1], [-0.1, 0, -1]],
            "system.B": [[1], [1], [1]], "system.C": [[0, 1, 0], [0, 0, 1]], "system.D": [[0], [1], [1]],
            "system.E": [5, 1, -14], "plant.x0": [-1, 0, 3], "observer.xhat0": [0, 0, 0],
            "observer.L1": [[6], [8]], "observer.L2": [[1]], "observer.F1": [[1]], "observer.F2": [[-7]],
            "input.K": [[15, 0]], "disturbance.amplitude": [[4, 1]], "disturbance.frequency": [[5, 50]],
            "design.gamma3": 0.0, "design.gamma4": 0.0}
    base.update(over)
    return load(None, base)


def test_custom_baseline_holds():
    r = check_design(custom())
    assert r.admissible, render(r)


@pytest.mark.parametrize("over, name, words", [
    ({"system.C": [[0, 1, 0], [0, 0, 1], [1, 0, 0]], "input.K": [[15, 0, 0]]},
     "Section 2: n > p > q", "p = 3"),
    ({"system.D": [[1], [0], [0]]}, "Assumption 2.1", "rank(CD) = 0 but rank(D) = 1"),
    ({"system.A": [[-1, 0, 0], [0, -2, 1], [0, 0, -1]], "system.D": [[0], [0], [1]],
      "system.E": [1, 1, 1]}, "Assumption 2.3", "is not observable"),
    ({"system.T": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "system.S": [[1, 0], [0, 1]]},
     "Section 3: decoupling", "TD must be [0; D̄₂]"),
    ({"observer.L1": [[6], [-8]]}, "(4.6) A01 stable", "3+4j"),
    ({"observer.F1": [[-1]]}, "Assumption 4.4, subsystem 1", "F C̄Ē = -15 ≤ 0"),
    ({"observer.F2": [[7]]}, "Assumption 4.4, subsystem 2", "F C̄Ē = -98 ≤ 0"),
    # with one disturbance an unmatched disturbance means Ē2 = 0, a structural failure named as such,
    # for the paper's T; the search of the decouplings (the default "auto") finds one with Ē2 ≠ 0
    ({"system.E": [5, 15, 0], "observer.F2": [[0]], "system.decoupling": "paper"},
     "Ē2 ≠ 0: the fault reaches the disturbance subsystem", "Another decoupling passes"),
])
def test_blocking_check_fails(over, name, words):
    r = check_design(custom(**over))
    c = r.check(name)
    assert c.status == FAILS and c.blocking, render(r)
    assert words in c.detail
    assert not r.admissible and name in [f.name for f in r.failures]
    with pytest.raises(AssumptionError, match="--force"):
        admissibility(custom(**over), stream=io.StringIO())


def test_assumption_41_fails():
    # z1 = (x1, x2 − x3) with C̄11 seeing only z12, and Ā11 = diag: x1 is invisible
    r = check_design(custom(**{"system.A": [[-3, 0, 0], [0, -2, 1], [0, 0, -1]]}))
    c = r.check("Assumption 4.1")
    assert c.status == FAILS and "(Ā11, C̄11) is not observable" in c.detail
    assert not r.admissible


@pytest.mark.parametrize("over, name, words", [
    ({"design.Q1": [[1, 0], [0, -1]]}, "Q1 > 0", "eigenvalues [-1, 1]"),
    ({"design.gamma3": 100.0}, "Lemma 4.7: μ1 > 0", "μ1 = λmin(Q1)"),
    ({"design.gamma4": 100.0}, "Lemma 4.7: μ2 > 0", "μ2 = λmin(Q2)"),
    ({"design.gamma3": 1.4, "design.gamma4": 0.5}, "Lemma 4.7: √(μ1μ2) > μ3 + μ4", "μ3 + μ4"),
    ({"observer.rho1": 0.5}, "(4.12) ρ1 > γ2", "ρ1 = 0.5, γ2 = 1"),
    ({"observer.rho2": 1.0}, "(4.13) ρ2 > γ1 + γ2", "γ1 + γ2 = 0.3571 + 1"),
    ({"design.delta1": 20.0}, "(4.22) ρ1 ≥ (μ5 + η1)/(Ē1ᵀP1Ē1)", "δ1 = 20"),
    ({"solver.scheme": "rk4", "solver.dt": 1e-3}, "explicit-scheme stability", "rk4 dt < 0.000186"),
])
def test_sufficient_check_fails_and_only_warns(over, name, words):
    cfg = cfg61(**over) if "system.E" not in over else custom(**over)
    r = check_design(cfg)
    c = r.check(name)
    assert c.status == FAILS and not c.blocking, render(r)
    assert words in c.detail, c.detail
    assert r.admissible
    err = io.StringIO()
    admissibility(cfg, stream=err)  # goes on, saying why
    if name != "explicit-scheme stability":  # `run` prints that one itself
        assert name in err.getvalue()


def test_lipschitz_given_holds():
    assert check_design(cfg61()).check("Assumption 4.2 (Lipschitz γ3, γ4)").status == HOLDS


def test_lipschitz_given_below_the_sampled_estimate_fails():
    """A given γ3 below the sampled max ‖∂f̄1/∂z‖₂ (≈ 0.4272 for Example 6.1) fails Assumption 4.2;
    one above it holds."""
    c = check_design(cfg61(**{"design.gamma3": 0.2})).check("Assumption 4.2 (Lipschitz γ3, γ4)")
    assert c.status == FAILS and not c.blocking
    assert "Assumption 4.2 fails" in c.detail and "γ3 = 0.2 is below" in c.detail, c.detail
    assert_allclose(c.values["gamma3_estimate"], np.linalg.norm([[0, -0.2, -0.2], [0.2, 0.2, 0.2]], 2), rtol=1e-3)
    above = check_design(cfg61(**{"design.gamma3": 0.5})).check("Assumption 4.2 (Lipschitz γ3, γ4)")
    assert above.status == HOLDS, above.detail


# ------------------------------------------------------------------ CLI and the gate


def test_cli_design_writes_json(tmp_path, capsys):
    cfg = tmp_path / "ex61.toml"
    shutil.copy(EX61, cfg)
    assert main(["design", str(cfg), "--set", "design.gamma3=0.4272", "--set", "design.gamma4=0.5"]) == 0
    out = capsys.readouterr().out
    assert "Verdict: admissible" in out and "P1 = [[0.3, -0.1], [-0.1, 0.1]]" in out
    data = json.loads((tmp_path / "ex61.design.json").read_text())
    assert data["admissible"] is True
    assert_allclose(data["certificates"]["1"]["P"], [[0.3, -0.1], [-0.1, 0.1]], atol=1e-12)
    assert {c["name"] for c in data["checks"]} >= {"Assumption 2.1", "Assumption 4.4, subsystem 1"}
    # an inadmissible design: report written, exit code 1
    assert main(["design", str(cfg), "--set", "observer.F1=[[-1.0]]", "--out", str(tmp_path / "bad.json")]) == 1
    assert json.loads((tmp_path / "bad.json").read_text())["failures"] == ["Assumption 4.4, subsystem 1"]


def test_cli_run_refuses_inadmissible_and_force_overrides(tmp_path, capsys, monkeypatch):
    import types

    import smojax.study.run

    reached = []  # the F1 of every run the gate let through

    def fake_run(cfg, out, overwrite=False, **kw):
        reached.append(cfg.observer.F1)
        return types.SimpleNamespace(metrics={}, meta={"compile_seconds": 0.0, "run_seconds": 0.0})

    monkeypatch.setattr(smojax.study.run, "run", fake_run)  # the gate is under test, not the simulation
    bad = ["--set", "observer.F1=[[-1.0]]", "--out", str(tmp_path / "r")]
    assert main(["run", str(EX61), *bad]) == 2 and reached == []
    err = capsys.readouterr().err
    assert "inadmissible design" in err and "Assumption 4.4, subsystem 1" in err and "--force" in err
    assert main(["run", str(EX61), *bad, "--force"]) == 0 and reached == [[[-1.0]]]
    assert "running anyway (--force)" in capsys.readouterr().err
    assert main(["run", str(EX61), "--out", str(tmp_path / "r")]) == 0  # an admissible design: no --force needed
    assert len(reached) == 2 and reached[1] != [[-1.0]]


def test_admissibility_force_returns_report():
    err = io.StringIO()
    r = admissibility(cfg61(**{"observer.L1": [[6.0], [-8.0]]}), force=True, stream=err)
    assert not r.admissible
    assert "(4.6) A01 stable" in err.getvalue() and "--force" in err.getvalue()
