"""The analysis of a study's sample rows, shared by `smojax sweep` (summary.csv) and `smojax report`.

- `summarize`: the one summary of a study, a row per grid point (what summary.csv holds), with the
  confidence intervals of its statistics and the failure probabilities (`statistics`);
- `best_settings`, `default_chatter_limit`, `scenario_keys`: the best setting per scenario, whether
  it is distinguishable from the others, whether it lies on the grid's edge;
- `binned_summary`: the summary per level of a parameter drawn per sample (e.g. the noise amplitude);
- `fmt`: the compact number format of tables and labels.

No plotting and no file access here: the sweep imports this module in every process.
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pandas as pd

from smojax.config.statistics import Statistics
from smojax.dynamics.metrics import FLOAT_METRICS
from smojax.study import statistics

STATS = ("mean", "std", "p5", "p50", "p95")
QUANTILES = {"p5": 0.05, "p50": 0.5, "p95": 0.95}
INTERVALS = ("mean", "p5", "p50", "p95")  # the statistics given a confidence interval (_lo, _hi)


def fmt(v) -> str:
    """Compact number: 3 significant digits ("–" for NaN or ±∞)."""
    try:
        v = float(v)
    except (TypeError, ValueError):
        return str(v)
    return "–" if not np.isfinite(v) else f"{v:.3g}"


# ---------------------------------------------------------------- the summary


def grid_points(samples: pd.DataFrame, keys: Sequence[str]) -> pd.DataFrame:
    """The grid points that `samples` holds (grid_point and the value of each key in `keys`), for a
    folder that does not record its grid: grid points without rows cannot be known there."""
    keys = [k for k in keys if k in samples]
    return samples.groupby("grid_point", sort=True)[keys].first().reset_index()


def _points(grid) -> pd.DataFrame:
    if isinstance(grid, pd.DataFrame):
        if "grid_point" not in grid:
            raise ValueError("summarize: a grid given as a table needs a grid_point column")
        return grid.reset_index(drop=True).copy()
    grid = {k: np.asarray(v) for k, v in grid.items()}
    n = len(next(iter(grid.values()))) if grid else 1  # no grid dimension: one grid point
    return pd.DataFrame({"grid_point": np.arange(n), **grid})


def summarize(samples: pd.DataFrame, grid, spec: Statistics | None = None) -> pd.DataFrame:
    """The summary of a study (summary.csv): one row per grid point of `grid`, in its order.

    grid: {key: value at each grid point} for grid points 0, 1, … (`Study.grid_table()`, or
    `config.study.grid_table(meta["grid"])` from a results folder), or a table with a grid_point column and one
    column per grid key (e.g. the grid columns of a summary).

    Columns: grid_point, the grid keys, n_samples, diverged_fraction, then for each metric of
    `metrics.FLOAT_METRICS` its mean, std (ddof 1), p5, p50, p95 over the non-diverged samples
    where it is finite (e.g. an unreached reach_time is left out). Every grid point is kept: one
    without rows has n_samples 0 and NaN elsewhere; std is NaN with fewer than 2 finite values; a
    metric missing from `samples` is NaN. diverged_fraction is NaN where `samples` has no diverged
    column.
    """
    out = _points(grid)
    gp = out["grid_point"].to_numpy()
    by = samples["grid_point"]
    out["n_samples"] = samples.groupby("grid_point").size().reindex(gp, fill_value=0).to_numpy()
    if "diverged" in samples:
        diverged = samples["diverged"].astype(bool)
        out["diverged_fraction"] = diverged.groupby(by).mean().reindex(gp).to_numpy(np.float64)
        ok = ~diverged
    else:
        out["diverged_fraction"] = np.nan
        ok = pd.Series(True, index=samples.index)
    for m in FLOAT_METRICS:
        v = samples[m].astype(np.float64) if m in samples else pd.Series(np.nan, index=samples.index)
        s = v[ok].where(np.isfinite(v[ok])).groupby(by[ok])
        stats = dict(mean=s.mean(), std=s.std(), p5=s.quantile(0.05), p50=s.quantile(0.5), p95=s.quantile(0.95))
        for k in STATS:
            out[f"{m}_{k}"] = stats[k].reindex(gp).to_numpy(np.float64)
    return _intervals(out, samples, ok, Statistics() if spec is None else spec)


def _intervals(out: pd.DataFrame, samples: pd.DataFrame, ok: pd.Series, spec: Statistics) -> pd.DataFrame:
    """The interval columns of `summarize`, after its own (which they leave as they are)."""
    conf = spec.confidence
    gp = out["grid_point"].to_numpy()
    pos = pd.Series(np.arange(len(gp)), index=gp)  # grid point → row of out
    row = pos.reindex(samples["grid_point"].to_numpy()).to_numpy()
    have = ~np.isnan(row)
    row = np.where(have, row, 0).astype(np.int64)
    new = {}
    for m in FLOAT_METRICS:
        lo, hi = statistics.mean_interval(out[f"{m}_mean"], out[f"{m}_std"],
                                          _counts(row, have & ok.to_numpy() & _finite(samples, m), len(gp)), conf)
        new[f"{m}_mean_lo"], new[f"{m}_mean_hi"] = lo, hi
        v = np.where(ok.to_numpy(), samples[m].to_numpy(np.float64), np.nan) if m in samples else \
            np.full(len(samples), np.nan)
        v = np.where(have, v, np.nan)
        for k, q in QUANTILES.items():
            new[f"{m}_{k}_lo"], new[f"{m}_{k}_hi"] = statistics.quantile_interval(v, row, q, conf, len(gp))
    n = out["n_samples"].to_numpy(np.float64)
    if "diverged" in samples:
        div = samples["diverged"].astype(bool).to_numpy()
        _proportion(new, "p_diverged", _counts(row, have & div, len(gp)), n, conf, None)
    for m, limit in spec.limits:
        v = samples[m].to_numpy(np.float64) if m in samples else np.full(len(samples), np.nan)
        with np.errstate(invalid="ignore"):
            fails = ~(v <= limit) | ~ok.to_numpy()  # NaN (diverged, never reached) counts as exceeding
        _proportion(new, f"p_exceed_{m}", _counts(row, have & fails, len(gp)), n, conf, spec.target_halfwidth)
    return pd.concat([out, pd.DataFrame(new, index=out.index)], axis=1)


def _finite(samples: pd.DataFrame, m: str) -> np.ndarray:
    return np.isfinite(samples[m].to_numpy(np.float64)) if m in samples else np.zeros(len(samples), bool)


def _counts(row: np.ndarray, mask: np.ndarray, n: int) -> np.ndarray:
    return np.bincount(row[mask], minlength=n).astype(np.float64)


def _proportion(new: dict, name: str, k, n, conf: float, halfwidth: float | None) -> None:
    with np.errstate(invalid="ignore", divide="ignore"):
        new[name] = np.where(n > 0, k / n, np.nan)
    new[f"{name}_lo"], new[f"{name}_hi"] = statistics.wilson_interval(k, n, conf)
    if halfwidth is not None:
        new[f"{name}_n_needed"] = statistics.samples_for_halfwidth(new[name], halfwidth, conf)


# ---------------------------------------------------------------- the best setting


def default_chatter_limit(summary: pd.DataFrame) -> float:
    """The best-setting table's chatter limit [1/s] when none is given: the median over the rows of
    summary of the median chatter_tv, i.e. the setting is chosen among the smoother half of the grid.
    (An absolute limit depends on the fault and the noise; pass one to `make_report` when known.)"""
    v = summary["chatter_tv_p50"].to_numpy(float)
    v = v[np.isfinite(v)]
    return float(np.median(v)) if v.size else float("inf")


def scenario_keys(grid_keys) -> list[str]:
    """Grid dimensions that describe the environment (noise, disturbance, fault, plant …), not the
    observer design or the integrator: the best setting is chosen per combination of them."""
    return [k for k in grid_keys if not k.startswith(("observer.", "solver."))]


def best_settings(summary: pd.DataFrame, grid_keys: list[str], chatter_limit: float | None = None,
                  groups: list[str] | None = None) -> pd.DataFrame:
    """Per scenario (each value of the non-design grid dimensions, e.g. each noise level; or of
    `groups`, columns of summary): the grid point with the lowest median rms_error among those whose
    median chatter_tv ≤ chatter_limit and with no diverged sample. When none qualifies, the
    lowest-chatter point, with meets_limit False. chatter_limit None: `default_chatter_limit`.
    The limit used is the column chatter_limit. Grid points without results never qualify.

    How sure the choice is, where the summary has the intervals of `summarize`: runner_up, the grid
    point with the next lowest median among those that qualify; ties, the qualifying grid points
    (the winner's own included) whose interval of the median rms_error overlaps the winner's, as
    "gp gp …"; distinguishable, True when the winner's interval overlaps no other's (its median is
    then below every other's at the stated confidence: disjoint intervals). edge: the design
    dimensions at which the winner sits on the grid's edge, e.g. "observer.rho1 = 2 (lowest)" (""
    where none): the best may lie beyond the grid."""
    if chatter_limit is None:
        chatter_limit = default_chatter_limit(summary)
    if groups is None:
        groups = scenario_keys(grid_keys)
    design = [k for k in grid_keys if k not in groups]
    extra = [f"{g} range" for g in groups if f"{g} range" in summary]
    cols = ["grid_point", *groups, *extra, *design, "rms_error_p50", "rms_error_p50_lo", "rms_error_p50_hi",
            "rms_error_p95", "rms_error_p95_lo", "rms_error_p95_hi", "chatter_tv_p50", "chatter_tv_p50_lo",
            "chatter_tv_p50_hi", "fault_tv_p50", "diverged_fraction", "n_samples", "converged"]  # converged: sweep_convergence
    cols = [c for c in cols if c in summary]
    sure = {"rms_error_p50_lo", "rms_error_p50_hi"} <= set(summary.columns)
    rows = []
    parts = summary.groupby(groups, sort=True, dropna=False) if groups else [((), summary)]
    for _, part in parts:
        ok = part[(part["chatter_tv_p50"] <= chatter_limit) & (part["diverged_fraction"] == 0)
                  & np.isfinite(part["rms_error_p50"])]
        extra_cols = {}
        if len(ok):
            ranked = ok.sort_values("rms_error_p50", kind="stable")
            best = ranked.iloc[0]
            meets = True
            if sure:
                extra_cols = _ties(best, ranked)
        else:
            finite = part[np.isfinite(part["chatter_tv_p50"])]
            if not len(finite):
                continue
            best = finite.loc[finite["chatter_tv_p50"].idxmin()]
            meets = False
        extra_cols["edge"] = _edge(best, design, summary)
        rows.append({**best[cols].to_dict(), "meets_limit": meets, "chatter_limit": chatter_limit, **extra_cols})
    more = ["runner_up", "distinguishable", "ties"] if sure else []
    out = pd.DataFrame(rows, columns=[*cols, "meets_limit", "chatter_limit", *more, "edge"])
    for c in ("grid_point", "n_samples"):
        if c in out:
            out[c] = out[c].astype(int)
    return out


def _ties(best: pd.Series, ranked: pd.DataFrame) -> dict:
    """runner_up, distinguishable and ties of `best_settings` (ranked: the qualifying grid points,
    lowest median rms_error first, the winner first)."""
    tie = statistics.overlaps(best["rms_error_p50_lo"], best["rms_error_p50_hi"],
                              ranked["rms_error_p50_lo"], ranked["rms_error_p50_hi"])
    runner = int(ranked["grid_point"].iloc[1]) if len(ranked) > 1 else -1
    tied = ranked["grid_point"].to_numpy()[tie]
    return dict(runner_up=runner, distinguishable=bool(len(tied) == 1),
                ties=" ".join(str(int(g)) for g in tied))


def _edge(best: pd.Series, design: list[str], summary: pd.DataFrame) -> str:
    """The design dimensions at which `best` takes the grid's smallest or largest value (of three or more)."""
    out = []
    for k in design:
        vals = np.unique(summary[k].dropna().to_numpy(float))
        if len(vals) < 3 or not np.isfinite(best[k]):
            continue
        if np.isclose(best[k], vals[0], rtol=1e-12, atol=0):
            out.append(f"{k} = {fmt(best[k])} (lowest)")
        elif np.isclose(best[k], vals[-1], rtol=1e-12, atol=0):
            out.append(f"{k} = {fmt(best[k])} (highest)")
    return "; ".join(out)


def binned_summary(samples: pd.DataFrame, grid, key: str = "noise.amplitude",
                   n_bins: int = 3, spec: Statistics | None = None) -> pd.DataFrame | None:
    """`summarize` per (grid point, level of a random parameter): the samples are split into
    `n_bins` quantile bins of `key` (e.g. the noise amplitude drawn per sample); `grid` as for
    `summarize` (its intervals at `spec`). The column `key` holds the bin's median value, `key + " range"` its range. None
    when `key` does not vary in `samples`."""
    if key not in samples or samples[key].nunique() < 2:
        return None
    bins = pd.qcut(samples[key], n_bins, duplicates="drop")
    parts = []
    for _, part in samples.groupby(bins.cat.codes, sort=True):
        summ = summarize(part, grid, spec)
        summ[key] = part[key].median()
        summ[f"{key} range"] = f"{fmt(part[key].min())} … {fmt(part[key].max())}"
        parts.append(summ)
    return pd.concat(parts, ignore_index=True)
