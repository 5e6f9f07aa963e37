"""What drives the error: Sobol sensitivity indices of a study's random dimensions.

    [sweep.sensitivity]
    n = 1024          # Saltelli's base sample count N
    seed = 0          # of the scrambled Sobol sequence (default: the study's seed)
    bootstrap = 1000  # resamples of the indices' intervals

A study with this table draws its random dimensions (the factors) not independently but by
Saltelli's scheme, through SALib's sampler (`SALib.sample.sobol`, first-order and total indices,
a scrambled Sobol sequence): at every grid point the same N·(D + 2) rows, in SALib's order (blocks
of D + 2: A, the D columns of A taken from B, B). `design` puts that matrix in the `Study`, which
gives sample g·n_per_point + j the values of row j (`Study.sample`), so the study runs as any
other: chunked, resumable, over processes. The rows of one block share the noise key, so the
measurement noise's realisation is a hidden input held fixed within a block rather than fresh
noise on every row (which would inflate every total index by the noise's own variance).

`indices` gives, per grid point and metric, the first-order index S1 (the share of the metric's
variance that the factor explains alone) and the total index ST (with all its interactions), with
SALib's bootstrap intervals (`SALib.analyze.sobol.analyze`: estimate ± z·std of the resamples).
Indices are ≥ 0 and ≤ 1; an estimate below 0 (or an S1 above its ST) at small N is sampling error
around a small index, which its interval says. A grid point where a metric is not finite at some
sample (diverged, or never reached) has no indices for it (NaN): the estimators need every row.

The factors' distributions: uniform [lo, hi]; log_uniform [lo, hi] (uniform in log, exp'ed);
normal [mean, std]. A choice has no continuous distribution for the Sobol sequence and is refused.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pandas as pd

from smojax.config import ConfigError
from smojax.config.statistics import Sensitivity
from smojax.config.study import Study
from smojax.dynamics.metrics import FLOAT_METRICS

TABLE = "sensitivity.csv"
COLUMNS = ("S1", "S1_lo", "S1_hi", "ST", "ST_lo", "ST_hi")


def problem(study: Study) -> dict:
    """SALib's problem of the study's random dimensions (log_uniform in log: `design` exps it)."""
    bounds, dists = [], []
    for d in study.random:
        if d.dist == "uniform":
            bounds.append(list(d.args)), dists.append("unif")
        elif d.dist == "log_uniform":
            bounds.append([math.log(d.args[0]), math.log(d.args[1])]), dists.append("unif")
        elif d.dist == "normal":
            bounds.append(list(d.args)), dists.append("norm")
        else:
            raise ConfigError(f"sweep.sensitivity: '{d.key}' = {d.spec()} is a choice; Saltelli's scheme needs a "
                              "continuous distribution (uniform, log_uniform or normal)")
    return dict(num_vars=len(study.random), names=[d.key for d in study.random], bounds=bounds, dists=dists)


def matrix(study: Study, spec: Sensitivity) -> np.ndarray:
    """SALib's Saltelli matrix of the study's random dimensions: (N·(D + 2), D), each column in its
    dimension's own values (a relative dimension: the factor)."""
    from SALib.sample import sobol

    x = sobol.sample(problem(study), spec.n, calc_second_order=False, scramble=True, seed=spec.seed)
    for j, d in enumerate(study.random):
        if d.dist == "log_uniform":
            x[:, j] = np.exp(x[:, j])
    return x


def design(study: Study, spec: Sensitivity | None, given_n_per_point) -> Study:
    """The study with its random dimensions drawn by Saltelli's scheme (`matrix`): n_per_point
    N·(D + 2) rows per grid point. `given_n_per_point`: the [sweep] n_per_point as written (None,
    or that same count, as a saved config holds it). spec None: the study as it is."""
    if spec is None:
        return study
    if not study.random:
        raise ConfigError("sweep.sensitivity needs [sweep.random] dimensions: they are the factors whose Sobol "
                          "indices it computes")
    if study.scenarios is not None:
        raise ConfigError("sweep.sensitivity cannot share scenarios (sweep.scenarios): every row of its design "
                          "is one sample")
    x = matrix(study, spec)
    if given_n_per_point not in (None, len(x)):
        raise ConfigError(f"sweep.n_per_point = {given_n_per_point!r} with sweep.sensitivity: the design sets it, "
                          f"N·(D + 2) = {spec.n}·{len(study.random) + 2} = {len(x)}; leave n_per_point out")
    return dataclasses.replace(study, n_per_point=len(x), design=x, block=len(study.random) + 2)


def indices(samples: pd.DataFrame, factors: list[str], spec: Sensitivity, confidence: float,
            grid_keys: list[str] = (), metrics=FLOAT_METRICS) -> pd.DataFrame:
    """Sobol indices with bootstrap intervals, a row per (grid point, metric, factor): grid_point,
    the grid keys, metric, factor, S1, S1_lo, S1_hi, ST, ST_lo, ST_hi, n (rows analysed).

    samples: a sensitivity study's rows (sample, grid_point, the metrics; a grid point's rows in
    the design's order once sorted by sample); factors: its random dimensions, in the design's
    column order. SALib's estimators (Saltelli 2010's S1, Jansen's ST) and its bootstrap,
    `spec.bootstrap` resamples seeded with `spec.seed`."""
    from SALib.analyze import sobol

    prob = dict(num_vars=len(factors), names=list(factors), bounds=[[0.0, 1.0]] * len(factors))
    rows = []
    for g, part in samples.sort_values("sample").groupby("grid_point", sort=True):
        where = {k: part[k].iloc[0] for k in grid_keys if k in part}
        for m in metrics:
            y = part[m].to_numpy(np.float64) if m in part else np.full(len(part), np.nan)
            ok = len(y) % (len(factors) + 2) == 0 and np.isfinite(y).all() and np.ptp(y) > 0
            if ok:
                res = sobol.analyze(prob, y, calc_second_order=False, num_resamples=spec.bootstrap,
                                    conf_level=confidence, seed=spec.seed, print_to_console=False)
            for j, f in enumerate(factors):
                r = dict(grid_point=int(g), **where, metric=m, factor=f, n=len(y))
                if ok:
                    s1, st = float(res["S1"][j]), float(res["ST"][j])
                    h1, ht = float(res["S1_conf"][j]), float(res["ST_conf"][j])
                    r.update(S1=s1, S1_lo=s1 - h1, S1_hi=s1 + h1, ST=st, ST_lo=st - ht, ST_hi=st + ht)
                else:
                    r.update({c: np.nan for c in COLUMNS})
                rows.append(r)
    return pd.DataFrame(rows, columns=["grid_point", *[k for k in grid_keys if k in samples], "metric", "factor",
                                       *COLUMNS, "n"])

