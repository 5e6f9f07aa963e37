"""Confidence intervals of a study's statistics (smojax/study/statistics.py), their columns in the
summary (study/analysis.py) and the [sweep] keys that set them (config/statistics.py)."""
import numpy as np
import pandas as pd
import pytest
from scipy import stats

from smojax.config import ConfigError
from smojax.config.statistics import parse
from smojax.dynamics.metrics import FLOAT_METRICS
from smojax.study import statistics
from smojax.study.analysis import summarize


def test_median_interval_covers_the_median_95_percent_of_the_time():
    """1000 synthetic data sets of 20 samples (a skewed distribution: the interval is distribution-free):
    the 95 % order-statistic interval holds the true median 93–97 % of the time (exactly 95.86 %)."""
    rng = np.random.default_rng(2024)
    sets, n = 1000, 20
    x = rng.lognormal(0.0, 1.0, (sets, n))
    lo, hi = statistics.quantile_interval(x.ravel(), np.repeat(np.arange(sets), n), 0.5, 0.95, sets)
    covered = np.mean((lo <= 1.0) & (1.0 <= hi))  # the lognormal(0, 1)'s median is 1
    assert 0.93 <= covered <= 0.97, covered
    l, u = statistics.order_ranks(20, 0.5, 0.95)
    assert (l, u) == (6, 15)  # the textbook ranks; coverage F(14) − F(5)
    assert stats.binom.cdf(14, 20, 0.5) - stats.binom.cdf(5, 20, 0.5) >= 0.95


def test_quantile_interval_ends_past_the_samples_are_infinite():
    x = np.arange(20.0)
    lo, hi = statistics.quantile_interval(x, np.zeros(20, int), 0.95, 0.95, 2)  # group 1 is empty
    assert lo[0] == x[16] and hi[0] == np.inf and np.isnan(lo[1]) and np.isnan(hi[1])


@pytest.mark.parametrize("n", [1, 7, 20, 64, 1000])
def test_wilson_and_clopper_pearson_match_scipy(n):
    k = np.unique(np.linspace(0, n, min(n + 1, 25)).round().astype(int))
    for conf in (0.9, 0.95, 0.99):
        lo, hi = statistics.wilson_interval(k, np.full(k.shape, n), conf)
        ref = [stats.binomtest(int(j), n).proportion_ci(conf, method="wilson") for j in k]
        np.testing.assert_allclose(lo, [r.low for r in ref], rtol=0, atol=1e-12)
        np.testing.assert_allclose(hi, [r.high for r in ref], rtol=0, atol=1e-12)
        lo, hi = statistics.clopper_pearson(k, np.full(k.shape, n), conf)
        ref = [stats.binomtest(int(j), n).proportion_ci(conf, method="exact") for j in k]
        np.testing.assert_allclose(lo, [r.low for r in ref], rtol=0, atol=1e-9)
        np.testing.assert_allclose(hi, [r.high for r in ref], rtol=0, atol=1e-9)


def test_samples_for_halfwidth_is_the_smallest_n():
    p = np.array([0.5, 0.1, 0.02])
    n = statistics.samples_for_halfwidth(p, 0.05)
    assert np.all(statistics.wilson_halfwidth(p, n) <= 0.05)
    assert np.all(statistics.wilson_halfwidth(p, n - 1) > 0.05)


def _samples(n_points=3, n=20, seed=0):
    rng = np.random.default_rng(seed)
    s = n_points * n
    df = pd.DataFrame({"sample": np.arange(s), "grid_point": np.arange(s) // n})
    for m in FLOAT_METRICS:
        df[m] = rng.lognormal(size=s) * 0.01
    df["diverged"] = rng.random(s) < 0.1
    df.loc[df["diverged"], list(FLOAT_METRICS)] = np.nan
    return df


def test_summary_intervals_and_failure_probabilities():
    df = _samples()
    spec = parse({"limits": {"rms_error": 0.01}, "target_halfwidth": 0.1, "confidence": 0.9})
    out = summarize(df, {"observer.rho1": np.array([1.0, 2.0, 4.0, 8.0])}, spec)
    plain = summarize(df, {"observer.rho1": np.array([1.0, 2.0, 4.0, 8.0])})
    first = list(plain.columns).index("rms_error_mean_lo")
    pd.testing.assert_frame_equal(out.iloc[:, :first], plain.iloc[:, :first])  # the statistics themselves unchanged
    for g in range(3):
        part = df[df["grid_point"] == g]
        v = np.sort(part.loc[~part["diverged"], "rms_error"].to_numpy())
        l, u = statistics.order_ranks(len(v), 0.5, 0.9)
        assert out.loc[g, "rms_error_p50_lo"] == v[l - 1] and out.loc[g, "rms_error_p50_hi"] == v[u - 1]
        ci = stats.t.interval(0.9, len(v) - 1, loc=v.mean(), scale=v.std(ddof=1) / np.sqrt(len(v)))
        np.testing.assert_allclose([out.loc[g, "rms_error_mean_lo"], out.loc[g, "rms_error_mean_hi"]], ci, rtol=1e-12)
        k = int((part["diverged"] | ~(part["rms_error"] <= 0.01)).sum())  # a diverged sample exceeds
        assert out.loc[g, "p_exceed_rms_error"] == k / 20
        ref = stats.binomtest(k, 20).proportion_ci(0.9, method="wilson")
        np.testing.assert_allclose([out.loc[g, "p_exceed_rms_error_lo"], out.loc[g, "p_exceed_rms_error_hi"]],
                                   [ref.low, ref.high], atol=1e-12)
        assert out.loc[g, "p_diverged"] == part["diverged"].mean()
    assert out.loc[3, "n_samples"] == 0 and np.isnan(out.loc[3, "rms_error_p50_lo"]) and np.isnan(out.loc[3, "p_diverged"])
    assert "p_exceed_rms_error_n_needed" in out and "p_exceed_chatter_tv" not in out


@pytest.mark.parametrize("sweep, words", [
    ({"confidence": 1.2}, "sweep.confidence"),
    ({"limits": {"rms_eror": 0.01}}, "did you mean 'sweep.limits.rms_error'"),
    ({"limits": {"rms_error": "x"}}, "sweep.limits.rms_error"),
    ({"limits": [0.01]}, "must be a table"),
    ({"target_halfwidth": 0.7}, "target_halfwidth"),
    ({"sensitivity": {"n": 4}}, "sweep.sensitivity.n"),
    ({"sensitivity": {"N": 1024}}, "sweep.sensitivity"),
])
def test_bad_statistics_keys_are_refused(sweep, words):
    with pytest.raises(ConfigError, match=words.replace("(", r"\(").replace(")", r"\)").replace(".", r"\.")):
        parse(sweep)


def test_best_setting_says_whether_it_is_distinguishable_and_on_the_edge():
    """Three settings of ρ₁: the best at the grid's lowest value; its median's interval overlaps the
    runner-up's (20 samples each from nearly the same distribution) but not the third's."""
    from smojax.study.analysis import best_settings

    rng = np.random.default_rng(5)
    rows = []
    for g, scale in enumerate([1.0, 1.02, 5.0]):
        for j in range(20):
            rows.append(dict(sample=20 * g + j, grid_point=g, diverged=False,
                             **{m: scale * rng.lognormal(0, 0.3) for m in FLOAT_METRICS}))
    df = pd.DataFrame(rows)
    summ = summarize(df, {"observer.rho1": np.array([2.0, 4.0, 8.0])})
    best = best_settings(summ, ["observer.rho1"], chatter_limit=np.inf).iloc[0]
    order = summ.sort_values("rms_error_p50")["grid_point"].tolist()
    assert int(best["grid_point"]) == order[0] and int(best["runner_up"]) == order[1]
    assert best["edge"] == ("observer.rho1 = 2 (lowest)" if order[0] == 0 else "")  # ρ₁ = 4 is inside the grid
    assert not best["distinguishable"] and sorted(map(int, best["ties"].split())) == [0, 1]
    apart = best_settings(summ[summ["grid_point"] != order[1]], ["observer.rho1"], chatter_limit=np.inf).iloc[0]
    assert apart["distinguishable"] and apart["ties"] == str(order[0])


def test_convergence_with_n_reruns_a_floor_and_a_stated_confidence():
    """`[sweep] convergence = { n, floor }`: n reruns per grid point; a change below the absolute floor
    counts as none (a large relative change of a negligible error is not integrator-limited); the
    sign test's confidence that a grid point's median change is below the tolerance."""
    from smojax.config import convergence
    from smojax.study import sweep_convergence as sc

    spec = convergence.parse({"convergence": {"n": 5, "floor": 1e-4}}, seed=1)
    assert spec.per_point(64) == 5 and spec.per_point(3) == 3 and spec.floor == 1e-4
    assert spec.resolved() == {"n": 5, "tolerance": 0.1, "seed": 1, "floor": 1e-4}
    with pytest.raises(ConfigError, match="fraction or n"):
        convergence.parse({"convergence": {"n": 5, "fraction": 0.1}})
    rows = {"sample": np.arange(10), "grid_point": np.repeat([0, 1], 5)}
    for m in sc.CHECKED:  # grid point 0: every change 1 %; grid point 1: 30 % of an error of 1e-5
        dt2 = np.where(rows["grid_point"] == 0, 1.0, 1e-5)
        rows[m + "_dt"], rows[m + "_dt2"] = dt2 * np.where(rows["grid_point"] == 0, 1.01, 1.3), dt2
        rows[m + "_change"] = sc.relative_change(rows[m + "_dt"], rows[m + "_dt2"])
        rows[m + "_change_quarter"] = rows[m + "_change"]
    conv = pd.DataFrame(rows)
    strict, floored = sc.verdict(conv, 0.1), sc.verdict(conv, 0.1, floor=1e-4)
    assert strict["converged"].tolist() == [True, False] and floored["converged"].tolist() == [True, True]
    assert strict["converged_samples"].tolist() == [5, 0]
    np.testing.assert_allclose(strict["median_confidence"], [1 - 0.5 ** 5, 0.0])
    np.testing.assert_allclose(floored["rms_error_change"], strict["rms_error_change"])  # the change as measured
