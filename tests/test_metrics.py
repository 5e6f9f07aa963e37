"""Every metric against values worked out by hand on known signals."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from numpy.testing import assert_allclose

from smojax.dynamics import metrics

DT = 1e-3


def _run(t, error, sigma1=None, state_err_sq=None, ok=None, band=0.01, t_eval=0.0, t_end=None):
    n = len(t)
    sigma1 = np.zeros(n) if sigma1 is None else sigma1
    state_err_sq = np.zeros(n) if state_err_sq is None else state_err_sq
    ok = np.ones(n, bool) if ok is None else ok
    t_end = t[-1] if t_end is None else t_end

    def body(acc, xs):
        tk, e, s, se, okk = xs
        return metrics.update(acc, t=tk, dt=DT, error=e, sigma1=s, state_err_sq=se, ok=okk,
                              active=jnp.bool_(True), band=band, t_eval=t_eval, t_end=t_end), None

    acc, _ = jax.lax.scan(body, metrics.init(), tuple(jnp.asarray(a) for a in
                                                   (t, error, sigma1, state_err_sq, ok)))
    return {k: float(v) for k, v in metrics.finalise(acc, DT).items()}


def test_sine_error_rms_max_tv():
    # e = a sin(2π t) over t ∈ [0, 2] (two whole periods): RMS a/√2, max a, TV 4a per period → 4a/s
    a = 0.3
    t = np.arange(0, 2000 + 1) * DT
    m = _run(t, a * np.sin(2 * np.pi * t))
    assert_allclose(m["rms_error"], a / np.sqrt(2), rtol=1e-3)
    assert_allclose(m["max_error"], a, rtol=1e-6)
    assert_allclose(m["chatter_tv"], 4 * a, rtol=1e-4)
    assert m["diverged"] == 0.0


def test_window_selects_samples():
    # e = 1 before t = 1, 3 after: the window [1, 2] sees only 3s → RMS 3, max 3, TV 0
    t = np.arange(0, 2001) * DT
    e = np.where(t < 1.0 - 1e-12, 1.0, 3.0)
    m = _run(t, e, t_eval=1.0, t_end=2.0)
    assert_allclose([m["rms_error"], m["max_error"], m["chatter_tv"]], [3.0, 3.0, 0.0], atol=1e-12)
    # a window that straddles the jump sees one jump of 2 over 1 s
    m = _run(t, e, t_eval=0.5, t_end=1.5)
    assert_allclose(m["chatter_tv"], 2.0, rtol=1e-9)
    assert_allclose(m["rms_error"], np.sqrt((500 * 1 + 501 * 9) / 1001), rtol=1e-12)


def test_reach_time_and_state_rms():
    # σ₁ = e^{−t}: it last is outside the band 0.01 at the step before t = ln 100
    t = np.arange(0, 10001) * DT
    sigma = np.exp(-t)
    last_out = t[sigma > 0.01].max()
    m = _run(t, np.zeros_like(t), sigma1=sigma, state_err_sq=np.full_like(t, 4.0), band=0.01)
    assert_allclose(m["reach_time"], last_out + DT, rtol=1e-12)
    assert abs(m["reach_time"] - np.log(100)) < 2 * DT
    assert_allclose(m["state_rms_error"], 2.0, rtol=1e-12)
    # never outside → 0; outside at the end → NaN (never reached)
    assert _run(t, 0 * t, sigma1=0 * t)["reach_time"] == 0.0
    assert np.isnan(_run(t, 0 * t, sigma1=1 + 0 * t)["reach_time"])


def test_diverged_makes_every_metric_nan():
    t = np.arange(0, 1001) * DT
    ok = t < 0.5
    m = _run(t, np.sin(t), ok=ok)
    assert m["diverged"] == 1.0
    for k in metrics.FLOAT_METRICS:
        assert np.isnan(m[k]), k


@pytest.mark.slow
@pytest.mark.parametrize("bad", [np.nan, 1e7])
def test_divergence_detected_in_the_simulation(bad):
    """A state beyond the bound (or NaN) is flagged and the metrics become NaN."""
    from smojax import Experiment, load_config

    exp = Experiment(load_config(None, {"solver.t_final": 0.2, "metrics.bound": 1e6}))
    p = exp.base_params()
    p["x0"] = np.array([bad, 0.0, 0.0])
    m, _ = jax.jit(exp.simulator())(p)
    assert bool(m["diverged"])
    assert np.isnan(float(m["rms_error"]))
