"""The scanned plant + observer: paper figures, scheme agreement, vectorisation, injections, signals."""
import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from numpy.testing import assert_allclose

import paper_odes
from smojax import Experiment, load_config
from smojax.dynamics import injection
from smojax.dynamics import signals
from smojax.study.run import simulate_run

PAPER = "experiments/paper/"


def _metrics(path, **over):
    exp = Experiment(load_config(PAPER + path, over))
    m, _ = jax.jit(exp.simulator())(exp.base_params())
    return {k: float(v) for k, v in m.items()}


@functools.cache
def _ex61_exact():
    """The reference (tests/paper_odes.py; 1.2 s): its RMS of w₁ − f_a over [4, 12] s every 1e-3 s is
    8.22924e-4 (8.22927e-4 at rtol 1e-9)."""
    ref = paper_odes.example_61()
    return ref, ref.rms_error(4.0, 12.0, 8001)


@pytest.fixture(scope="module")
def ex61_semi_implicit():
    return simulate_run(Experiment(load_config(PAPER + "ex61_fault1.toml", {"solver.t_final": 12.0})))


@pytest.mark.slow
def test_example_61_fault1_semi_implicit_dt_1e3(ex61_semi_implicit):
    """RMS of f̂ − f over 4 s ≤ t ≤ 12 s with the semi-implicit scheme at dt = 1e-3 against the
    hand-worked ODE solved by `solve_ivp`: 0.8 % below it (measured; 0.05 % at dt = 2.5e-4)."""
    m, df, _ = ex61_semi_implicit
    ref, rms = _ex61_exact()
    assert abs(m["rms_error"] - rms) < 0.015 * rms
    # f̂ of the held injection reconstructs the fault over its step: it is w₁ at the step's middle
    t = df.t.to_numpy()
    late = t >= 4.0
    err = df["fault_hat"].to_numpy()[late] - ref.fault_hat(t[late] + 5e-4)
    assert np.sqrt(np.mean(err ** 2)) < 1.5e-4 and np.abs(err).max() < 6e-4  # measured 6.1e-5, 2.9e-4
    # regression pins (this code, semi-implicit, dt = 1e-3, 12 s horizon), not references
    assert_allclose(m["rms_error"], 8.164821715872873e-4, rtol=1e-6)
    assert_allclose(m["chatter_tv"], 2.503457790940404e-2, rtol=1e-6)
    assert m["diverged"] == 0.0


@pytest.mark.slow
def test_example_61_plant_before_the_fault_is_the_ode_solution(ex61_semi_implicit):
    """The plant's RK4 step at dt = 1e-3 against `solve_ivp` of the hand-worked ODE (measured 3.4e-10)."""
    _, df, _ = ex61_semi_implicit
    ref, _ = _ex61_exact()
    t = df.t.to_numpy()
    on = t < 2.0
    assert_allclose(df[["x1", "x2", "x3"]].to_numpy()[on], ref.before(t[on])[:3].T, rtol=0, atol=1e-8)
    assert_allclose(df[["z1_hat", "z2_hat", "z3_hat"]].to_numpy()[t == 1.0][0], ref.before(1.0)[3:], rtol=0, atol=5e-3)


@pytest.mark.xfail(strict=True, reason="fault onset on the step grid: the RK4 stage at the end of the step "
                   "[t0 − dt, t0] already reads f_a (t ≥ t0), so x(t0) is off by about dt/6·|E|·|f_a(t0)| "
                   "(6.8e-4 in x3 at dt = 1e-3, still 4e-5 at t = 3 s) against the ODE whose fault starts at t0")
@pytest.mark.slow
def test_example_61_plant_after_the_fault_onset_is_the_ode_solution(ex61_semi_implicit):
    _, df, _ = ex61_semi_implicit
    ref, _ = _ex61_exact()
    t = df.t.to_numpy()
    on = t >= 2.0
    assert_allclose(df[["x1", "x2", "x3"]].to_numpy()[on], ref.after(t[on])[:3].T, rtol=0, atol=1e-6)


@pytest.mark.slow
def test_example_61_fault1_rk4_dt_1e4():
    """The same with RK4 at dt = 1e-4, below its stability limit of 1.86e-4: the ODE's RMS to 8e-5
    (measured; the fault is read at the step points, the reference every 1e-3 s)."""
    m = _metrics("ex61_fault1.toml", **{"solver.t_final": 12.0, "solver.scheme": "rk4", "solver.dt": 1e-4})
    rms = _ex61_exact()[1]
    assert abs(m["rms_error"] - rms) < 5e-4 * rms
    assert_allclose(m["rms_error"], 8.229934865705066e-4, rtol=1e-6)  # regression pin (this code, rk4, dt = 1e-4)


def test_rk4_past_its_stability_limit_is_an_artefact():
    exp = Experiment(load_config(PAPER + "ex61_fault1.toml", {"solver.scheme": "rk4"}))
    w = exp.warning()
    assert "stability limit" in w and "dt·ρ₁m₁/δ₃ = 15" in w and "semi_implicit" in w
    m = _metrics("ex61_fault1.toml", **{"solver.t_final": 6.0, "metrics.t_end": 6.0, "solver.scheme": "rk4"})
    assert m["rms_error"] > 0.5  # the "reconstruction" chatters numerically
    assert Experiment(load_config(PAPER + "ex61_fault1.toml")).warning() is None
    assert Experiment(load_config(PAPER + "ex61_fault1.toml",
                                  {"solver.scheme": "rk4", "solver.dt": 1e-4})).warning() is None


@pytest.mark.slow
def test_example_62_reconstruction_and_state_convergence():
    """Must show: Example 6.2 without noise, RMS over t ≥ 4 s below 0.03, state estimates converge;
    against the hand-worked ODE solved by `solve_ivp` (tests/paper_odes.py, 0.3 s)."""
    exp = Experiment(load_config(PAPER + "ex62.toml"))
    m, df, _ = simulate_run(exp)
    ref = paper_odes.example_62()
    rms = ref.rms_error(4.0, 20.0, 16001)  # 1.82617e-2
    assert abs(m["rms_error"] - rms) < 2e-3 * rms  # measured 2.4e-4
    tr = df.t.to_numpy()
    on = tr < 2.0
    assert_allclose(df[["x1", "x2", "x3", "x4"]].to_numpy()[on], ref.before(tr[on])[:4].T,
                    rtol=0, atol=1e-8)  # measured 2.2e-9
    late = tr >= 4.0  # f̂ of the held injection: w₁ at the step's middle
    err = df["fault_hat"].to_numpy()[late] - ref.fault_hat(tr[late] + 5e-4)
    assert np.abs(err).max() < 1e-4, np.abs(err).max()  # measured 3.2e-5 (RMS 2.3e-5)
    assert_allclose(m["rms_error"], 1.825728121151537e-2, rtol=1e-6)  # regression pin (semi-implicit, dt = 1e-3)
    assert m["rms_error"] < 0.03
    late = df[df.t >= 10.0]  # the unmeasured link speed q̇₁ converges last
    x_err = np.abs(late[[f"x{i}_hat" for i in range(1, 5)]].to_numpy() - late[[f"x{i}" for i in range(1, 5)]].to_numpy())
    early = np.abs(df.iloc[0][[f"x{i}_hat" for i in range(1, 5)]].to_numpy(float) -
                   df.iloc[0][[f"x{i}" for i in range(1, 5)]].to_numpy(float))
    assert x_err.max() < 0.01 * early.max()
    assert m["state_rms_error"] < 0.1 * early.max()


@pytest.mark.slow
def test_semi_implicit_and_rk4_agree_at_small_dt():
    over = {"solver.t_final": 3.0, "solver.dt": 5e-5, "output.record_dt": 0.01, "metrics.t_eval": 2.5,
            "metrics.t_end": 3.0}
    runs = {}
    for scheme in ("rk4", "semi_implicit"):
        exp = Experiment(load_config(PAPER + "ex61_fault1.toml", dict(over, **{"solver.scheme": scheme})))
        runs[scheme] = simulate_run(exp)
    (m_rk, df_rk, _), (m_si, df_si, _) = runs["rk4"], runs["semi_implicit"]
    late = df_rk.t >= 2.5
    assert_allclose(df_si["x1_hat"][late], df_rk["x1_hat"][late], atol=1e-5)
    assert_allclose(df_si["fault"], df_rk["fault"], atol=3e-3)  # step mean vs point value, O(dt·ḟ)
    assert np.sqrt(np.mean((df_si["fault_hat"][late] - df_rk["fault_hat"][late]) ** 2)) < 1e-3
    assert_allclose(m_si["rms_error"], m_rk["rms_error"], rtol=0.1)


@pytest.mark.slow
def test_vmap_equals_single_runs():
    exp = Experiment(load_config(PAPER + "ex61_fault1.toml", {"solver.t_final": 1.0, "metrics.t_eval": 0.5, "metrics.t_end": 1.0,
                                                              "noise.kind": "uniform", "noise.amplitude": 0.01}))
    sim = exp.simulator()
    p = exp.base_params()
    batch = jax.tree.map(lambda a: np.stack([a, a]), p)
    batch["design"] = dataclasses.replace(batch["design"], delta3=np.array([0.01, 0.05]))
    batch["key"] = np.stack([p["key"], np.asarray(jax.random.PRNGKey(7))])
    mb, _ = jax.jit(jax.vmap(sim))(batch)
    for i in range(2):
        pi = jax.tree.map(lambda a: a[i], batch)
        mi, _ = jax.jit(sim)(pi)
        for k in mi:
            assert_allclose(np.asarray(mb[k])[i], np.asarray(mi[k]), rtol=1e-10, err_msg=k)
    assert float(mb["rms_error"][0]) != float(mb["rms_error"][1])


@pytest.mark.slow
def test_discontinuous_injection_runs_and_reconstructs():
    """In the sliding mode σ₁ = σ₂ = 0 (ẑ₂ = x₂ − x₃, ẑ₃ = x₃), σ̇₁ = 0 in (6.7) gives by hand the
    equivalent injection w₁ = f_a + [5(x₁ − x̂₁) + 0.2(|x₁ + x₂| − |x̂₁ + x₂|)]/15: the error left is
    that of the unmeasured x₁, decaying."""
    m, df, _ = simulate_run(Experiment(load_config(PAPER + "ex61_fault1.toml", {
        "solver.t_final": 8.0, "metrics.t_end": 8.0, "observer.injection": "discontinuous"})))
    w = df[df.t >= 4.0]
    assert np.abs(w["sigma1"]).max() < 1e-5 and np.abs(w["sigma2"]).max() < 1e-5  # measured 1.9e-6
    by_hand = (5 * (w.x1 - w.x1_hat) + 0.2 * (np.abs(w.x1 + w.x2) - np.abs(w.x1_hat + w.x2))) / 15
    got, want = (float(np.sqrt(np.mean(np.square(e)))) for e in (w.fault_hat - w.fault, by_hand))
    assert abs(want - got) < 0.3 * got  # measured 19 %
    # semi-implicit: the implicit selection is the equivalent injection (5.4). Regression pin (this
    # code, semi-implicit, dt = 1e-3; 9.31e-6 at dt = 2.5e-4)
    assert_allclose(m["rms_error"], 1.2069896904838821e-05, rtol=1e-6)


@pytest.mark.parametrize("r", [-3.0, -0.02, -1e-6, 0.0, 1e-6, 0.004, 2.0])
@pytest.mark.parametrize("m", [1e-4, 0.015, 3.0])
def test_implicit_smooth_injection_solves_its_equation(r, m):
    rho, delta = 10.0, 0.01
    w = float(injection.smooth_implicit(r, m, rho, delta))
    sigma = r + m * w
    assert_allclose(w, float(injection.smooth(sigma, rho, delta)), atol=1e-12)
    assert abs(w) < rho


def test_implicit_discontinuous_injection_is_the_equivalent_injection():
    m, rho = 0.015, 10.0
    assert_allclose(float(injection.discontinuous_implicit(0.03, m, rho)), -2.0)  # σ⁺ = 0, w = −r/m
    assert_allclose(float(injection.discontinuous_implicit(1.0, m, rho)), -rho)   # saturated, σ⁺ = r − ρm
    # implicit differentiation of w = φ(r + m·w), φ(σ) = −ρσ/(|σ| + δ): dw/dr = φ'/(1 − m·φ'),
    # φ'(σ) = −ρδ/(|σ| + δ)²; at r = 0 (σ = 0): −ρ/(δ + ρm) = −62.5
    delta = 0.01
    for r in (1e-9, 1e-6, 0.03, -1.0):
        g = float(jax.grad(lambda r: injection.smooth_implicit(r, m, rho, delta))(r))
        w = float(injection.smooth_implicit(r, m, rho, delta))
        dphi = -rho * delta / (abs(r + m * w) + delta) ** 2
        assert_allclose(g, dphi / (1 - m * dphi), rtol=1e-9)


@pytest.mark.xfail(strict=True, reason="jax.grad of injection.smooth_implicit at r = 0 is 0: −ρ·safe_sign(r)·s/(s + δ) "
                   "has s(0) = 0 and sign'(0) = 0, so the product rule loses the slope; the derivative of the "
                   "implicit solution there is −ρ/(δ + ρm) = −62.5 (finite differences agree)")
def test_implicit_smooth_injection_gradient_at_zero():
    m, rho, delta = 0.015, 10.0, 0.01
    assert_allclose(float(jax.grad(lambda r: injection.smooth_implicit(r, m, rho, delta))(0.0)),
                    -rho / (delta + rho * m), rtol=1e-9)


def test_fault_signals():
    p = dict(signals.FAULT_DEFAULTS)
    p.update(amplitude=0.5, t0=2.0, frequency=10.0, growth=0.25, duration=1.0, period=3.0)
    u = jnp.array([0.7])
    f = lambda kind, t: float(signals.fault(kind, p, jnp.asarray(t), u))  # noqa: E731
    assert f("sin_u", 1.9) == 0.0 and np.isclose(f("sin_u", 2.1), 0.5 * np.sin(0.7))
    assert np.isclose(f("exp_sin", 4.0), 0.5 * np.exp(1.0) * np.sin(40.0))
    assert f("step", 1.99) == 0.0 and f("step", 2.0) == 0.5
    assert np.isclose(f("ramp", 2.5), 0.25) and f("ramp", 9.0) == 0.5
    assert f("intermittent", 2.5) == 0.5 and f("intermittent", 3.5) == 0.0 and f("intermittent", 5.2) == 0.5
    d = signals.disturbance(dict(amplitude=jnp.array([[4.0, 1.0]]), frequency=jnp.array([[5.0, 50.0]]),
                                 phase=jnp.zeros((1, 2))), jnp.asarray(0.3))
    assert_allclose(np.asarray(d), [4 * np.sin(1.5) + np.sin(15.0)])


@pytest.mark.slow
def test_noise_is_held_and_reproducible():
    key = jax.random.PRNGKey(3)
    p = {"amplitude": jnp.asarray(0.1)}
    a = np.asarray(signals.noise("uniform", p, key, 5, 3))
    # sample j's value is drawn from fold_in(key, j) alone: the same from a batch of indices
    assert_allclose(a, 0.1 * np.asarray(jax.random.uniform(jax.random.fold_in(key, 5), (3,), minval=-1.0, maxval=1.0)),
                    rtol=1e-15)
    many = np.asarray(jax.vmap(lambda j: signals.noise("uniform", p, key, j, 3))(jnp.arange(4000)))
    assert_allclose(many[5], a, rtol=1e-15)
    # uniform on [−0.1, 0.1]: mean 0, standard deviation 0.1/√3, independent from one sample to the next
    assert np.all(np.abs(many) <= 0.1) and abs(many.mean()) < 3 * 0.1 / np.sqrt(3 * many.size)
    assert many.std() == pytest.approx(0.1 / np.sqrt(3), rel=0.02)
    assert abs(np.corrcoef(many[:-1, 0], many[1:, 0])[0, 1]) < 0.05
    # held at the sensor period: with Ts = 10·dt the measured output changes every 10 steps
    exp = Experiment(load_config(PAPER + "ex61_fault1.toml", {
        "solver.t_final": 0.05, "metrics.t_eval": 0.0, "metrics.t_end": 0.05, "output.record_dt": 1e-3, "noise.kind": "gaussian",
        "noise.amplitude": 0.05, "noise.sample_period": 0.01, "fault.kind": "none",
        "disturbance.amplitude": [[0.0, 0.0]], "plant.x0": [0.0, 0.0, 0.0], "input.amplitude": 0.0}))
    _, df, _ = simulate_run(exp)
    # u = −15 (y₁ + noise) jumps where the held noise is redrawn, and moves smoothly in between
    steps = np.flatnonzero(np.abs(np.diff(df["u"].to_numpy())) > 0.05) + 1
    assert_allclose(df["t"].to_numpy()[steps], [0.01, 0.02, 0.03, 0.04], atol=1e-9)


@pytest.mark.slow
def test_simulation_is_differentiable_in_delta3():
    """No Python branching on traced values, so a study can tune δ₃ by gradient through the scan."""
    exp = Experiment(load_config(PAPER + "ex61_fault1.toml", {"solver.t_final": 1.0, "metrics.t_eval": 0.5,
                                                              "metrics.t_end": 1.0}))
    sim = exp.simulator()
    p = exp.base_params()

    def rms(d3):
        return sim(dict(p, design=dataclasses.replace(p["design"], delta3=d3)))[0]["rms_error"]

    g = float(jax.jit(jax.grad(rms))(0.01))
    h = 1e-4
    fd = (float(rms(0.01 + h)) - float(rms(0.01 - h))) / (2 * h)
    assert np.isfinite(g) and g > 0  # a wider boundary layer lags more
    assert_allclose(g, fd, rtol=0.05)
