"""The injection laws: implicit solutions against their own end-of-step equations, explicit and
implicit schemes against each other as dt shrinks, converged numbers, super-twisting with gains that
meet Levant's condition, and the law comparison on identical samples."""
import io
import json
import time

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest
from numpy.testing import assert_allclose

import paper_odes
from smojax import INJECTIONS, ConfigError, Experiment, load_config
from smojax.study.checks import check_design
from smojax.config.compare import COMPARE_KEY
from smojax.study.compare import run_compare
from smojax.report.dispatch import make_report

EX61 = "experiments/paper/ex61_fault1.toml"
ST_GAINS = {"observer.k1": [5.1, 2.2], "observer.k2": [64.0, 74.0]}  # meet Levant's condition (test below)
G = dict(rho=10.0, delta=0.01, tau=0.005, k1=5.1, k2=64.0)


def _metrics(over):
    exp = Experiment(load_config(EX61, over))
    m, _ = jax.jit(exp.simulator())(exp.base_params())
    return {k: float(v) for k, v in m.items()}


@pytest.mark.parametrize("name", ["smooth", "saturation", "tanh", "discontinuous", "discontinuous_lpf",
                                  "super_twisting"])
def test_implicit_solution_satisfies_its_end_of_step_equation(name):
    """σ⁺ = r + m·w with w in the law's (set-valued, where it jumps) value at σ⁺ and its state at the end."""
    law, dt = INJECTIONS[name], 1e-3
    for r in (-3.0, -0.02, -1e-5, 0.0, 1e-5, 0.004, 0.3, 2.0):
        for m in (1e-4, 0.015, 0.3):
            for q in (-0.5, 0.0, 0.7):
                state = () if isinstance(law.init(jnp.float64), tuple) else jnp.asarray(q)
                w, after = law.implicit(jnp.asarray(r), m, G, state, dt)
                w, sigma = float(w), r + m * float(w)
                if name in ("discontinuous", "discontinuous_lpf"):  # w ∈ −ρ Sign(σ⁺)
                    assert abs(w) <= G["rho"] + 1e-12
                    if abs(sigma) > 1e-12:
                        assert_allclose(w, -G["rho"] * np.sign(sigma), rtol=1e-12)
                    if name == "discontinuous_lpf":  # the filter, exact over the step with w held
                        assert_allclose(float(after), w + (q - w) * np.exp(-dt / G["tau"]), rtol=1e-12, atol=1e-15)
                elif name == "super_twisting":  # w = −k₁|σ⁺|^½ s + v⁺, v⁺ = v − dt·k₂·s, s ∈ Sign(σ⁺)
                    s = (q - float(after)) / (dt * G["k2"])
                    assert -1 - 1e-9 <= s <= 1 + 1e-9
                    if abs(sigma) > 1e-12:
                        assert_allclose(s, np.sign(sigma), rtol=1e-9)
                    assert_allclose(w, -G["k1"] * np.sqrt(abs(sigma)) * np.sign(sigma) + float(after),
                                    rtol=1e-9, atol=1e-12)
                else:
                    assert_allclose(w, float(law.explicit(jnp.asarray(sigma), G, ())), rtol=1e-10, atol=1e-13)


def _fault_hat(law, scheme, dt, extra):
    e = Experiment(load_config(EX61, {"solver.t_final": 0.5, "metrics.t_eval": 0.3, "metrics.t_end": 0.5,
                                      "fault.t0": 0.1, "observer.injection": law, "solver.scheme": scheme,
                                      "solver.dt": dt, **extra}))
    rec = int(round(1e-3 / dt))
    _, tr = jax.jit(e.simulator(n_steps=e.n_steps // rec * rec, record_every=rec))(e.base_params())
    t = np.asarray(tr["t"])
    w = t >= 0.3
    return np.asarray(tr["fault_hat"])[w], np.asarray(tr["fault"])[w]


@pytest.mark.parametrize("law,extra,tol", [("smooth", {}, 1e-3), ("saturation", {}, 1e-3), ("tanh", {}, 1e-3),
                                           ("discontinuous_lpf", {"observer.tau": 0.005}, 1e-2),
                                           ("super_twisting", ST_GAINS, 1e-2)])
@pytest.mark.slow
def test_explicit_and_implicit_schemes_meet_as_dt_shrinks(law, extra, tol):
    """RK4 and the semi-implicit scheme at dt = 1e-5: the same f̂_a to `tol` of the fault's RMS
    (measured 7e-5 for the boundary-layer laws, 3e-3 for the filter and 8e-4 for super-twisting,
    whose explicit error falls as dt: 8e-3 at dt = 1e-4)."""
    fi, fa = _fault_hat(law, "semi_implicit", 1e-5, extra)
    fe, _ = _fault_hat(law, "rk4", 1e-5, extra)
    assert np.sqrt(np.mean((fe - fi) ** 2)) < tol * np.sqrt(np.mean(fa ** 2))


@pytest.mark.slow
def test_discontinuous_law_read_by_an_explicit_scheme_is_an_artefact():
    """The explicit scheme reads the discontinuous law through (5.6) of a σ that chatters with
    amplitude ≈ dt·ρm: far from the equivalent injection even at dt = 1e-5 (measured: 0.74 of the
    fault's RMS), which is why the semi-implicit scheme or discontinuous_lpf is the readout to use."""
    fi, fa = _fault_hat("discontinuous", "semi_implicit", 1e-5, {})
    fe, _ = _fault_hat("discontinuous", "rk4", 1e-5, {})
    assert np.sqrt(np.mean((fe - fi) ** 2)) > 0.1 * np.sqrt(np.mean(fa ** 2))


@pytest.mark.slow
@pytest.mark.parametrize("law", ["saturation", "tanh"])
@pytest.mark.parametrize("delta3", [0.01, 0.1])
def test_saturation_and_tanh_are_converged_in_dt(law, delta3):
    """Noise-free Example 6.1, first fault, ρ₁ = 10: rms_error over [4, 12] s of the semi-implicit
    scheme at dt = 1e-3 within 2 % of the continuous observer's exact solution (the hand-worked ODE
    with the law, by `solve_ivp`, tests/paper_odes.py; measured: 0.86 % at δ₃ = 0.01, 0.14 % at
    δ₃ = 0.1, as against RK4 at dt = 5e-5)."""
    semi = _metrics({"solver.t_final": 12.0, "observer.injection": law, "observer.delta3": delta3})["rms_error"]
    ref = paper_odes.example_61(law=law, delta3=delta3).rms_error(4.0, 12.0, 8001)
    assert abs(semi - ref) < 0.02 * ref


@pytest.mark.slow
def test_super_twisting_reconstructs_with_gains_that_meet_levants_condition():
    cfg = load_config(EX61, {"observer.injection": "super_twisting", **ST_GAINS})
    r = check_design(cfg)
    for i in (1, 2):
        assert r.check(f"super-twisting gains, w{i} (Levant 1998)").status == "holds"
    m = _metrics({"solver.t_final": 12.0, "observer.injection": "super_twisting", **ST_GAINS})
    assert m["rms_error"] < 1e-2 and not m["diverged"]
    weak = check_design(load_config(EX61, {"observer.injection": "super_twisting", "observer.k1": [1.0, 1.0],
                                           "observer.k2": [10.0, 10.0]}))
    assert weak.check("super-twisting gains, w1 (Levant 1998)").status == "fails"


def test_super_twisting_needs_its_gains():
    with pytest.raises(ConfigError, match="needs observer.k1 and observer.k2"):
        Experiment(load_config(EX61, {"observer.injection": "super_twisting"})).design


COMPARE = {
    "n_per_point": 3,
    "compare": {COMPARE_KEY: ["smooth", "saturation", "super_twisting"]},
    "law": {"smooth": {"grid": {"observer.delta3": [0.01, 0.1]}},
            "saturation": {"grid": {"observer.delta3": [0.01, 0.1]}},
            "super_twisting": {"set": {"observer.k1": [5.1, 2.2], "observer.k2": [64.0, 74.0]}}},
    "grid": {"noise.amplitude": [0.0, 1e-3]},
    "random": {"disturbance.phase[0,1]": {"uniform": [0.0, 6.283185307179586]},
               "disturbance.amplitude": {"uniform": [0.5, 1.5], "relative": True}},
}


def _compare_cfg(**sweep):
    cfg = load_config(EX61, {"solver.t_final": 0.3, "metrics.t_eval": 0.1, "metrics.t_end": 0.3, "fault.t0": 0.05,
                             "noise.kind": "uniform", "name": "laws"})
    return cfg.replace(sweep={**COMPARE, **sweep})


@pytest.mark.slow
def test_laws_are_compared_on_identical_samples(tmp_path):
    t0 = time.perf_counter()
    res = run_compare(_compare_cfg(), tmp_path / "c", progress=False, stream=io.StringIO())
    wall = time.perf_counter() - t0
    s = res.samples
    assert list(s[COMPARE_KEY].unique()) == ["smooth", "saturation", "super_twisting"]
    assert len(s) == 2 * 6 + 2 * 6 + 6 and set(s["scenario"]) == set(range(6))
    drawn = ["noise.amplitude", "disturbance.phase[0,1]", "disturbance.amplitude"]
    ref = s[s[COMPARE_KEY] == "super_twisting"].set_index("scenario")[drawn]
    for (law, d3), part in s[s[COMPARE_KEY] != "super_twisting"].groupby([COMPARE_KEY, "observer.delta3"]):
        pd.testing.assert_frame_equal(part.set_index("scenario")[drawn], ref, check_exact=True)
    # the same scenario, law and setting: the same numbers as the law's own study
    own = pd.read_parquet(tmp_path / "c" / "laws" / "saturation" / "samples.parquet")
    pd.testing.assert_frame_equal(s[s[COMPARE_KEY] == "saturation"].drop(columns=[COMPARE_KEY, "scenario"])
                                  .dropna(axis=1, how="all").reset_index(drop=True), own, check_exact=True)
    assert set(res.summary[COMPARE_KEY]) == {"smooth", "saturation", "super_twisting"}
    meta = json.loads((tmp_path / "c" / "meta.json").read_text())
    assert meta["steps"] == 300 == round(meta["t_final"] / meta["dt"])  # 0.3 s at dt = 1e-3
    # the comparison's timings are its laws' studies' (each in its own folder), within the call's wall time
    own = {law: json.loads((tmp_path / "c" / "laws" / law / "meta.json").read_text()) for law in meta["laws"]}
    assert sorted(own) == ["saturation", "smooth", "super_twisting"]
    for key in ("compile_seconds", "run_seconds"):
        assert all(m[key] > 0 and meta["laws"][law][key] == m[key] for law, m in own.items())
        assert meta[key] == pytest.approx(sum(m[key] for m in own.values()), rel=1e-12)
    assert meta["compile_seconds"] + meta["run_seconds"] <= wall
    assert [own[law]["n_samples"] for law in ("smooth", "saturation", "super_twisting")] == [12, 12, 6]
    again = run_compare(_compare_cfg(), tmp_path / "c", resume=True, progress=False, stream=io.StringIO())
    pd.testing.assert_frame_equal(again.samples, s, check_exact=True)  # --resume on a finished comparison
    with pytest.raises(ConfigError, match="different comparison config"):
        run_compare(_compare_cfg(n_per_point=2), tmp_path / "c", resume=True, progress=False, stream=io.StringIO())
    html = make_report(tmp_path / "c")
    md = (tmp_path / "c" / "report.md").read_text()
    assert html.is_file() and "Best law within the chatter limit" in md and "laws_pareto.png" in md
    assert (tmp_path / "c" / "laws_pareto.png").is_file() and (tmp_path / "c" / "best_laws.csv").is_file()


@pytest.mark.parametrize("sweep,message", [
    ({"compare": {COMPARE_KEY: ["smooth", "foo"]}}, "observer.injection = 'foo' is not one of"),
    ({"compare": {"observer.rho1": [1.0, 2.0]}}, "takes one key, 'observer.injection'"),
    ({"law": {"tanh": {"grid": {"observer.delta3": [0.1]}}}}, "'tanh' is not compared"),
    ({"law": {"smooth": {"grid": {"noise.amplitude": [0.1]}}}}, "also a common dimension"),
    ({"law": {"smooth": {"sets": {}}}}, "unknown key(s) ['sets']"),
])
def test_bad_comparisons_are_refused_before_anything_runs(tmp_path, sweep, message):
    with pytest.raises(ConfigError) as exc:
        run_compare(_compare_cfg(**sweep), tmp_path / "c", progress=False, stream=io.StringIO())
    assert message in str(exc.value)
    assert not (tmp_path / "c").exists()


@pytest.mark.slow
@pytest.mark.parametrize("kind, extra", [("step", {}), ("sin", {"fault.frequency": 10.0})])
def test_proposed_super_twisting_gains_meet_levants_condition(kind, extra):
    """Without observer.k1, k2 `smojax design` proposes them from the fault's rate (estimated, with a
    margin, never below γ₂ over the observer's time constant): never k = 0, and Levant's condition holds."""
    cfg = load_config(EX61, {"observer.injection": "super_twisting", "fault.kind": kind, "fault.t0": 0.2,
                             "solver.t_final": 1.0, "metrics.t_eval": 0.5, "metrics.t_end": 1.0, **extra})
    r = check_design(cfg)
    st = r.super_twisting
    assert min(st["k1"]) > 0 and min(st["k2"]) > 0 and min(st["C1"], st["C2"]) > 0
    if kind == "sin":  # the estimate from the run, not the floor: 1.5 × aω
        assert st["C1"] == pytest.approx(1.5 * 10.0 * abs(cfg.fault.amplitude), rel=1e-3)
    for i in (1, 2):
        c = r.check(f"super-twisting gains, w{i} (Levant 1998)")
        assert c.status == "holds", c.detail
        assert c.values["k2"] > c.values["C"] and c.values["k1"] ** 2 * c.values["m"] >= c.values["required_k1_sq_m"]
