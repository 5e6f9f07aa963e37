"""How sure a summary is: confidence intervals of its statistics, vectorised over groups.

- `quantile_interval`: the distribution-free interval of a quantile from order statistics. For n
  samples of a continuous distribution, the number of samples below its q-quantile is Binomial(n, q),
  so [x₍ₗ₎, x₍ᵤ₎] with l, u the binomial's α/2 and 1 − α/2 points covers the quantile with
  probability ≥ confidence whatever the distribution (e.g. n = 20, the median: [x₍₆₎, x₍₁₅₎],
  coverage 95.9 %). An end that falls outside the samples is ±∞ (a p95 of 20 samples has no finite
  upper end at 95 %: the interval runs past the largest sample).
- `mean_interval`: Student's t interval, mean ± t·s/√n (exact for normal samples, asymptotic
  otherwise).
- `wilson_interval`: the Wilson score interval of a proportion k/n (the formula of
  `scipy.stats.binomtest(...).proportion_ci(method="wilson")`, here on arrays); `clopper_pearson`
  the exact one, from the beta distribution.
- `wilson_halfwidth`, `samples_for_halfwidth`: how many samples a proportion's interval of a given
  half-width needs.

Each function works on arrays (one entry per grid point): a study of many grid points needs no
Python loop. scipy.stats gives the distributions (binom, t, beta, norm); it is imported where one is
needed (1 s of start-up), so that a run's report, which imports this module, does not pay for it.
"""
from __future__ import annotations

import numpy as np

CONFIDENCE = 0.95


def _alpha(confidence: float) -> float:
    if not 0 < confidence < 1:
        raise ValueError(f"confidence = {confidence!r} must be in (0, 1)")
    return 1.0 - confidence


def order_ranks(n, q: float, confidence: float = CONFIDENCE) -> tuple[np.ndarray, np.ndarray]:
    """1-based ranks (l, u) of the order statistics that bound the q-quantile of n samples with
    probability ≥ confidence. With K ~ Bin(n, q) the number of samples below the quantile ξ_q,
    P(x₍ₗ₎ ≤ ξ_q ≤ x₍ᵤ₎) = P(l ≤ K ≤ u − 1) = F(u − 1) − F(l − 1): l − 1 is the largest k with
    F(k) ≤ α/2, u − 1 the smallest with F(k) ≥ 1 − α/2. l < 1 or u > n: that end lies outside the
    samples (±∞)."""
    a = _alpha(confidence) / 2
    n = np.asarray(n, np.int64)
    from scipy import stats
    lo = stats.binom.ppf(a, n, q)          # smallest k with F(k) ≥ α/2
    lo = np.where(stats.binom.cdf(lo, n, q) <= a, lo, lo - 1)  # largest k with F(k) ≤ α/2
    hi = stats.binom.ppf(1 - a, n, q)      # smallest k with F(k) ≥ 1 − α/2
    return (lo + 1).astype(np.int64), (hi + 1).astype(np.int64)


def quantile_interval(values, groups, q: float, confidence: float = CONFIDENCE,
                      n_groups: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) per group of the order-statistic interval of the q-quantile (`order_ranks`).

    values: (S,) floats, NaN for a sample left out (diverged or not finite); groups: (S,) integer
    group of each sample in 0 … n_groups − 1. A group without values gets NaN, an end outside the
    samples ±∞. One sort of the whole table, no loop over groups."""
    v = np.asarray(values, np.float64)
    g = np.asarray(groups, np.int64)
    ok = np.isfinite(v)
    v, g = v[ok], g[ok]
    n_groups = int(g.max()) + 1 if n_groups is None and g.size else (n_groups or 0)
    order = np.lexsort((v, g))
    v, g = v[order], g[order]
    n = np.bincount(g, minlength=n_groups)
    start = np.concatenate([[0], np.cumsum(n)[:-1]])
    l, u = order_ranks(np.maximum(n, 1), q, confidence)
    pick = lambda r: v[np.clip(start + r - 1, 0, max(v.size - 1, 0))] if v.size else np.full(n_groups, np.nan)  # noqa: E731
    lo = np.where(l >= 1, pick(l), -np.inf)
    hi = np.where(u <= n, pick(u), np.inf)
    empty = n == 0
    return np.where(empty, np.nan, lo), np.where(empty, np.nan, hi)


def mean_interval(mean, std, n, confidence: float = CONFIDENCE) -> tuple[np.ndarray, np.ndarray]:
    """Student's t interval mean ± t₁₋α/₂,ₙ₋₁ · std/√n (std with ddof 1); NaN where n < 2."""
    mean, std, n = (np.asarray(a, np.float64) for a in (mean, std, n))
    from scipy import stats
    with np.errstate(invalid="ignore", divide="ignore"):
        t = stats.t.ppf(1 - _alpha(confidence) / 2, np.where(n >= 2, n - 1, np.nan))
        half = t * std / np.sqrt(n)
    return mean - half, mean + half


def _z(confidence: float) -> float:
    """The normal quantile z₁₋α/₂: `scipy.special.ndtri`, the function `scipy.stats.norm.ppf` calls
    (the same bits), without importing scipy.stats (1.4 s against 0.3 s, which a report pays)."""
    from scipy.special import ndtri

    return float(ndtri(1 - _alpha(confidence) / 2))


def wilson_interval(k, n, confidence: float = CONFIDENCE) -> tuple[np.ndarray, np.ndarray]:
    """The Wilson score interval of the proportion k/n: the p with |k/n − p| ≤ z·√(p(1−p)/n).
    NaN where n = 0. (`scipy.stats.binomtest(k, n).proportion_ci(confidence, "wilson")`, on arrays.)"""
    k, n = np.asarray(k, np.float64), np.asarray(n, np.float64)
    z = _z(confidence)
    with np.errstate(invalid="ignore", divide="ignore"):
        p = k / n
        q = 1.0 - p
        denom = 2 * (n + z ** 2)
        centre = (2 * n * p + z ** 2) / denom
        half = z * np.sqrt(z ** 2 + 4 * n * p * q) / denom
    lo = np.where(k == 0, 0.0, np.maximum(centre - half, 0.0))
    hi = np.where(k == n, 1.0, np.minimum(centre + half, 1.0))
    bad = ~(n > 0)
    return np.where(bad, np.nan, lo), np.where(bad, np.nan, hi)


def clopper_pearson(k, n, confidence: float = CONFIDENCE) -> tuple[np.ndarray, np.ndarray]:
    """The exact (Clopper–Pearson) interval of k/n, from the beta distribution; NaN where n = 0."""
    k, n = np.asarray(k, np.float64), np.asarray(n, np.float64)
    a = _alpha(confidence) / 2
    from scipy import stats
    with np.errstate(invalid="ignore"):
        lo = np.where(k > 0, stats.beta.ppf(a, k, n - k + 1), 0.0)
        hi = np.where(k < n, stats.beta.ppf(1 - a, k + 1, n - k), 1.0)
    bad = ~(n > 0)
    return np.where(bad, np.nan, lo), np.where(bad, np.nan, hi)


def wilson_halfwidth(p, n, confidence: float = CONFIDENCE) -> np.ndarray:
    """Half the width of the Wilson interval at the observed proportion p with n samples (before
    clipping to [0, 1]): z·√(p(1−p)/n + z²/(4n²)) / (1 + z²/n)."""
    p, n = np.asarray(p, np.float64), np.asarray(n, np.float64)
    z = _z(confidence)
    return z * np.sqrt(p * (1 - p) / n + z ** 2 / (4 * n ** 2)) / (1 + z ** 2 / n)


def samples_for_halfwidth(p, halfwidth: float, confidence: float = CONFIDENCE) -> np.ndarray:
    """The smallest n whose Wilson interval at proportion p is at most ±halfwidth (`wilson_halfwidth`
    decreases in n); p = 0.5 gives the most any proportion needs. NaN where p is NaN."""
    p = np.asarray(p, np.float64)
    if not 0 < halfwidth < 0.5:
        raise ValueError(f"halfwidth = {halfwidth!r} must be in (0, 0.5)")
    z = _z(confidence)
    lo = np.ones(p.shape)
    hi = np.full(p.shape, np.ceil(z ** 2 / (4 * halfwidth ** 2)) + 1)  # Wald at p = 0.5 bounds it
    pp = np.nan_to_num(p, nan=0.5)
    while np.any(hi - lo > 1):  # bisection on integers, every entry at once
        mid = np.floor((lo + hi) / 2)
        ok = wilson_halfwidth(pp, mid, confidence) <= halfwidth
        hi = np.where(ok, mid, hi)
        lo = np.where(ok, lo, mid)
    n = np.where(wilson_halfwidth(pp, lo, confidence) <= halfwidth, lo, hi)
    return np.where(np.isnan(p), np.nan, n)


def overlaps(lo_a, hi_a, lo_b, hi_b) -> np.ndarray:
    """Whether the intervals [lo_a, hi_a] and [lo_b, hi_b] share a point (NaN ends: unknown, True)."""
    lo_a, hi_a, lo_b, hi_b = (np.asarray(a, np.float64) for a in (lo_a, hi_a, lo_b, hi_b))
    with np.errstate(invalid="ignore"):
        apart = (hi_a < lo_b) | (hi_b < lo_a)
    return ~apart
