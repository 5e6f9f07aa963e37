"""The observer as it runs on a controller, the graded step grid and the sensor models."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import paper_odes
from smojax.dynamics import sensors
from smojax.dynamics import signals
from smojax.config import ConfigError, load
from smojax.study.convergence import check, refined
from smojax.config.experiment import Experiment
from smojax.dynamics.timegrid import graded_widths
from smojax.study.run import simulate_run

EX61 = "experiments/paper/ex61_fault1.toml"
SHORT = {"solver.t_final": 3.0, "metrics.t_eval": 2.0, "metrics.t_end": 3.0}
NOISY = {"noise.kind": "uniform", "noise.amplitude": 1e-3, "noise.sample_period": 1e-3}


def metrics(over, max_delay=None, path=EX61):
    exp = Experiment(load(path, overrides=over))
    m, _ = jax.jit(exp.simulator(max_delay=max_delay))(exp.base_params())
    return {k: np.asarray(v) for k, v in m.items()}


def sampled(disc, Ts, dt, **kw):
    return {**SHORT, "observer.implementation": "sampled", "observer.discretisation": disc,
            "observer.sample_period": Ts, "solver.dt": dt, "solver.scheme": "rk4", **kw}


@pytest.mark.slow
def test_sampled_euler_at_ts_dt_is_the_continuous_euler_observer():
    over = {**SHORT, "solver.scheme": "euler", "solver.dt": 1e-4}
    cont = metrics(over)
    samp = metrics({**over, "observer.implementation": "sampled", "observer.discretisation": "euler",
                    "observer.sample_period": 1e-4})
    for k in ("rms_error", "max_error", "chatter_tv", "state_rms_error"):
        np.testing.assert_allclose(samp[k], cont[k], rtol=1e-12, err_msg=k)


@pytest.mark.slow
def test_sampled_implicit_converges_to_the_continuous_observer_as_ts_shrinks():
    """The implicit discretisation at Ts = dt against the continuous observer's exact solution (the
    hand-worked ODE by `solve_ivp`, tests/paper_odes.py), fault from 0.2 s, RMS over [0.7, 1] s:
    first order in Ts (measured −6.4 % at Ts = 1e-4, −3.5 % at 5e-5, −1.8 % at 2.5e-5)."""
    window = {"solver.t_final": 1.0, "metrics.t_eval": 0.7, "metrics.t_end": 1.0, "fault.t0": 0.2}
    want = paper_odes.example_61(t0=0.2, t_final=1.0).rms_error(0.7, 1.0, 30001)  # 5.1259e-3
    errs = [float(metrics({**sampled("implicit", ts, ts), **window})["rms_error"]) / want - 1 for ts in (1e-4, 5e-5)]
    assert -0.1 < errs[0] < errs[1] < 0 and abs(errs[1]) < 0.05, errs
    assert 1.5 < errs[0] / errs[1] < 2.5, errs  # halving Ts halves the error


@pytest.mark.slow
def test_at_1ms_the_explicit_discretisation_chatters_and_the_implicit_one_does_not():
    euler = metrics(sampled("euler", 1e-3, 1e-4))
    expo = metrics(sampled("exact_linear", 1e-3, 1e-4))
    impl = metrics(sampled("implicit", 1e-3, 1e-4))
    rho1 = 10.0
    for m in (euler, expo):  # w₁ flips between ±ρ₁ every sample: TV ≈ 2ρ₁/Ts
        assert float(m["chatter_tv"]) > 0.5 * 2 * rho1 / 1e-3 and float(m["rms_error"]) > 0.5 * rho1
    assert float(impl["chatter_tv"]) < 50 and float(impl["rms_error"]) < 0.05


@pytest.mark.slow
def test_a_sampled_observer_converges_in_the_plant_step_at_fixed_ts():
    cfg = load(EX61, overrides=sampled("implicit", 1e-3, 1e-4))
    assert refined(cfg, 2).observer.sample_period == 1e-3
    res = check(cfg)
    assert res["converged"], res


def test_sampled_config_errors():
    with pytest.raises(ConfigError, match="whole multiple"):
        Experiment(load(EX61, overrides=sampled("euler", 1.5e-4, 1e-4))).design
    with pytest.raises(ConfigError, match="observer.sample_period"):
        Experiment(load(EX61, overrides={"observer.implementation": "sampled"})).design
    with pytest.raises(ConfigError, match="discretisation"):
        load(EX61, overrides=sampled("trapezoid", 1e-3, 1e-4))


# ---------------------------------------------------------------- graded grid


def test_graded_widths_grow_and_fill_the_sensor_period():
    w = graded_widths(1e-3, 5e-6, 16)
    assert w[0] == pytest.approx(5e-6) and np.all(np.diff(w) > 0)
    assert w.sum() == pytest.approx(1e-3, rel=1e-12)
    np.testing.assert_allclose(w[1:] / w[:-1], w[1] / w[0])
    with pytest.raises(ConfigError, match="cannot fill"):
        graded_widths(1e-3, 1e-4, 16)


@pytest.mark.slow
def test_graded_grid_resolves_the_held_noise_that_a_uniform_step_smooths_away():
    over = {**SHORT, **NOISY}
    coarse = check(load(EX61, overrides={**over, "solver.dt": 1e-3}))
    assert not coarse["converged"]  # the semi-implicit step at dt = 1e-3 under-reports the kicks
    graded = {**over, "solver.grid": "graded", "solver.dt": 1e-5, "solver.graded_steps": 8}
    cfg = load(EX61, overrides=graded)
    assert refined(cfg, 2).solver.graded_steps == 16 and refined(cfg, 2).solver.dt == 5e-6
    res = check(cfg)
    assert res["converged"], res
    assert res["values"]["rms_error"][0] > 2 * coarse["values"]["rms_error"][0]


def test_graded_grid_needs_a_sensor_period():
    with pytest.raises(ConfigError, match="noise.sample_period"):
        Experiment(load(EX61, overrides={"solver.grid": "graded"})).design


# ---------------------------------------------------------------- sensors


@pytest.mark.slow
def test_zero_lsb_zero_delay_zero_bias_equal_no_sensor_model_bit_for_bit():
    over = {**SHORT, **NOISY}
    plain = metrics(over)
    zero = metrics({**over, "sensor.lsb": 0.0, "sensor.delay": 0, "sensor.bias": [0.0, 0.0]}, max_delay=3)
    for k, v in plain.items():
        assert np.array_equal(v, zero[k], equal_nan=True), k


@pytest.mark.slow
def test_the_quantiser_is_left_out_only_where_no_sample_quantises_and_then_changes_nothing():
    """`quantised` (static) follows the largest lsb of a study: without a quantiser the numbers are
    those with one at lsb = 0, bit for bit; where any sample may quantise, it stays in."""
    from smojax.study.plan import plan

    over = {"solver.t_final": 0.2, "metrics.t_eval": 0.1, "metrics.t_end": 0.2, **NOISY}
    exp = Experiment(load(EX61, overrides=over))
    run = lambda q: jax.jit(exp.simulator(quantised=q))(exp.base_params())[0]  # noqa: E731
    with_q, without = run(True), run(False)
    for k, v in with_q.items():
        assert np.array_equal(v, without[k], equal_nan=True), k
    sweep = {"n_per_point": 2, "random": {"noise.amplitude": {"uniform": [0.0, 2e-3]}}}
    lsb = {"sensor.lsb": {"uniform": [0.0, 1e-3]}}
    assert not exp.quantised() and exp.quantised({("sensor", "lsb")})
    for extra, random, want in (({}, {}, False), ({"sensor.lsb": [0.0, 0.01]}, {}, True), ({}, lsb, True)):
        cfg = load(EX61, overrides={**over, **extra}).replace(sweep={**sweep, "random": {**sweep["random"], **random}})
        assert plan(cfg).quantised is want, (extra, random)


@pytest.mark.slow
def test_quantisation_delay_and_bias_reach_the_loop_as_modelled():
    """The loop u = 0.5 sin t − 15 y₁ (6.3) reads the measured y₁ (x₂ is the true one): from the
    trace, y₁ = (0.5 sin t − u)/15 is lsb·round(x₂/lsb), x₂ two sensor samples ago (Ts = dt), or x₂ + bias."""
    base = {"solver.t_final": 0.3, "metrics.t_eval": 0.1, "metrics.t_end": 0.3, "output.record_dt": 1e-3,
            "noise.sample_period": 1e-3}
    for extra in ({"sensor.lsb": 0.01}, {"sensor.delay": 2}, {"sensor.bias": [0.01, 0.0]}):
        _, df, _ = simulate_run(Experiment(load(EX61, overrides={**base, **extra})))
        t, x2 = df.t.to_numpy(), df.x2.to_numpy()
        y1 = (0.5 * np.sin(t) - df.u.to_numpy()) / 15.0
        assert len(t) == 300 and np.abs(y1 - x2).max() > 3e-3, extra  # the sensor model does act
        if "sensor.lsb" in extra:
            np.testing.assert_allclose(y1, 0.01 * np.round(x2 / 0.01), rtol=0, atol=1e-15)
        elif "sensor.delay" in extra:
            np.testing.assert_allclose(y1[2:], x2[:-2], rtol=0, atol=1e-15)
        else:
            np.testing.assert_allclose(y1, x2 + 0.01, rtol=0, atol=1e-15)


def test_quantise_rounds_to_the_lsb_and_passes_through_at_zero():
    y = jnp.array([0.0123, -0.0151, 0.5])
    np.testing.assert_allclose(sensors.quantise(y, 0.01), [0.01, -0.02, 0.5], atol=1e-15)
    assert np.array_equal(sensors.quantise(y, 0.0), y)


def test_delay_buffer_returns_the_sample_of_d_periods_ago():
    buf = sensors.init_buffer(jnp.array([0.0]), 3)
    for j in range(1, 6):
        buf = sensors.push(buf, jnp.array([float(j)]), True)
        buf = sensors.push(buf, jnp.array([99.0]), False)  # a step inside the sample: no push
    live = jnp.array([5.5])
    for d in range(4):
        got = sensors.measure(dict(delay=jnp.asarray(float(d)), lsb=jnp.asarray(0.0)), live, buf)
        assert float(got[0]) == (5.5 if d == 0 else 5.0 - d)


def test_coloured_noise_has_the_stated_spread_and_correlation():
    kind = signals.NOISES["coloured"]
    p = dict(amplitude=jnp.asarray(0.2), bandwidth=jnp.asarray(20.0), sample_period=jnp.asarray(1e-3))
    key = jax.random.PRNGKey(3)

    def body(n, j):
        n1 = kind.advance(n, p, key, j, True)
        return n1, n1[0]

    _, seq = jax.lax.scan(body, kind.first(p, key, 1), jnp.arange(1, 40001))
    seq = np.asarray(seq)
    a = np.exp(-2 * np.pi * 20.0 * 1e-3)
    assert seq.std() == pytest.approx(0.2, rel=0.1)
    assert np.corrcoef(seq[:-1], seq[1:])[0, 1] == pytest.approx(a, abs=0.02)


def test_sensor_config_errors():
    with pytest.raises(ConfigError, match="sensor.bias"):
        Experiment(load(EX61, overrides={"sensor.bias": [0.1]})).design
    with pytest.raises(ConfigError, match="counts sensor samples"):
        Experiment(load(EX61, overrides={"sensor.delay": 2})).design
    with pytest.raises(ConfigError, match="bandwidth"):
        Experiment(load(EX61, overrides={"noise.kind": "coloured", "noise.sample_period": 1e-3})).design


def test_a_swept_sample_period_must_be_a_whole_multiple_of_dt():
    from smojax.study.plan import plan

    cfg = load(EX61, overrides={**sampled("implicit", 1e-3, 1e-4), "sweep.grid": {"observer.sample_period": [1e-3, 1.5e-4]}})
    with pytest.raises(ConfigError, match="whole multiple"):
        plan(cfg)
    plan(load(EX61, overrides={**sampled("implicit", 1e-3, 1e-4), "sweep.grid": {"observer.sample_period": [1e-3, 2e-4]}}))


@pytest.mark.slow
@pytest.mark.parametrize("law", ["discontinuous_lpf", "super_twisting"])
def test_stateful_laws_run_sampled(law):
    over = {**sampled("implicit", 1e-3, 2.5e-4), "observer.injection": law, "observer.tau": 5e-3,
            "observer.k1": [5.1, 2.2], "observer.k2": [64.0, 74.0]}
    m = metrics(over)
    assert not bool(m["diverged"]) and float(m["rms_error"]) < 0.1
