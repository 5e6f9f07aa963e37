"""Figures of a Monte-Carlo study, drawn from its `summary.csv` (one row per grid point).

Each single-axes function takes `ax=` (a new figure when None) and returns the figure; the
`*_figure` functions lay several axes out (one per value of a third grid dimension). Grid
dimensions are named by their dotted config keys (`observer.delta3`, `noise.amplitude`, …);
`scales` maps a key to "log" | "linear" | "list" (meta.json `grid_scale`).

Overlays on the (δ₃, ρ₁)-type planes (`draw_conditions`):
- the paper's sufficient condition ρ₁ > γ₂ (Lemma 4.7: the switching gain must dominate the fault
  bound), as the line ρ₁ = γ₂;
- the explicit scheme's stability limit on the boundary-layer mode σ̇ ≈ −(ρ₁m₁/δ₃)σ (docs/paper-to-code.md,
  "Stiffness"; the ratio is `schemes.boundary_layer_ratio`): the curve dt·ρ₁·m₁/δ₃ = limit, i.e. δ₃ = dt·m₁·ρ₁/limit in the (δ₃, ρ₁) plane. Points on the
  small-δ₃ side of it are past the limit: an explicit scheme chatters numerically there.

The heatmaps hatch ('///', `HATCH`) the cells of grid points that the convergence check
(`sweep_convergence`, the summary's `converged` column) found integrator-limited.
"""
from __future__ import annotations

import math
import re

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from matplotlib.colors import LogNorm, Normalize  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Patch, Rectangle  # noqa: E402

from smojax.study.analysis import fmt  # noqa: E402,F401  (re-exported: the report and the plots format numbers alike)
from smojax.dynamics.metrics import BY_NAME  # noqa: E402
from smojax.report.plots import _ax, save_png  # noqa: E402
from smojax.dynamics.schemes import SCHEMES, boundary_layer_ratio  # noqa: E402

# Labels of summary columns that are not a metric's statistic (the metrics' own: `metrics.METRICS`).
COLUMN_LABELS = {"diverged_fraction": "fraction of samples diverged"}
_SYMBOLS = {
    "observer.rho1": "$\\rho_1$", "observer.rho2": "$\\rho_2$",
    "observer.delta3": "$\\delta_3$", "observer.delta4": "$\\delta_4$",
    "solver.dt": "step dt [s]", "noise.amplitude": "noise amplitude",
    "noise.sample_period": "noise sample period [s]",
    "observer.sample_period": "Ts [s]",
    "fault.amplitude": "fault amplitude", "fault.frequency": "fault frequency [rad/s]",
    "fault.t0": "fault onset $t_0$ [s]",
}
HATCH = "///"  # the cells of integrator-limited grid points (not converged at dt/2)
# Drawn, dotted and for reference only, when the study's scheme has no limit (semi-implicit).
REFERENCE_LIMIT = ("rk4", SCHEMES["rk4"].explicit_limit)


def key_label(key: str) -> str:
    """Axis label of a dotted config key, in the paper's symbols where it has one."""
    if key in _SYMBOLS:
        return _SYMBOLS[key]
    m = re.fullmatch(r"disturbance\.(\w+)\[(\d+),\s*(\d+)\]", key)
    if m:
        return f"disturbance {m.group(1)} $d_{{{m.group(2)},{m.group(3)}}}$"
    return key


def label(name: str) -> str:
    """Plot label of a metric (`metrics.METRICS`) or of another summary column; else the name."""
    m = re.fullmatch(r"p_exceed_(\w+)", name)
    if m and m.group(1) in BY_NAME:
        return f"P({m.group(1)} > limit)"
    return BY_NAME[name].label if name in BY_NAME else COLUMN_LABELS.get(name, name)


def interval_bars(lo, mid, hi) -> np.ndarray | None:
    """The (2, n) yerr/xerr of matplotlib's errorbar from an interval's ends (`summarize`'s _lo, _hi
    columns); an end past the samples (±∞) or unknown draws no bar on that side. None: no interval."""
    lo, mid, hi = (np.asarray(a, float) for a in (lo, mid, hi))
    err = np.stack([mid - lo, hi - mid])
    err[~np.isfinite(err)] = 0.0
    return err if np.any(err > 0) else None


def metric_label(col: str) -> str:
    """Label of a summary column such as `rms_error_p50` ("median RMS of …")."""
    m = re.fullmatch(r"(\w+?)_(mean|std|p5|p50|p95)", col)
    if m and m.group(1) in BY_NAME:
        stat = {"p50": "median", "p5": "5th percentile", "p95": "95th percentile"}.get(m.group(2), m.group(2))
        return f"{stat} {label(m.group(1))}"
    return label(col)


def _edges(values, scale: str) -> np.ndarray:
    """Cell edges around sorted grid values: geometric midpoints on a log grid, else arithmetic."""
    v = np.asarray(sorted(values), dtype=float)
    log = scale == "log" and np.all(v > 0)
    w = np.log(v) if log else v
    if len(w) == 1:
        half = 0.4 if log else (0.1 * abs(w[0]) or 0.5)
        e = np.array([w[0] - half, w[0] + half])
    else:
        mid = (w[1:] + w[:-1]) / 2
        e = np.concatenate([[w[0] - (mid[0] - w[0])], mid, [w[-1] + (w[-1] - mid[-1])]])
    return np.exp(e) if log else e


def is_log(key: str, scales: dict, values=None) -> bool:
    """Log axis for a log-spaced grid, and for a positive value list spanning more than a decade."""
    s = (scales or {}).get(key)
    if s == "log":
        return True
    if s == "list" and values is not None:
        v = np.asarray(values, dtype=float)
        return bool(np.all(v > 0) and v.max() / v.min() > 10)
    return False


def _scale(key, scales, values):
    return "log" if is_log(key, scales, values) else "linear"


def _with_grid(index: pd.Index, values) -> list:
    """The values of `index`, plus those of `values` (the full grid) that it lacks, sorted."""
    have = index.to_numpy(float)
    extra = [v for v in (values or []) if not np.isclose(have, float(v), rtol=1e-9, atol=0).any()]
    return sorted([*have.tolist(), *map(float, extra)])


def heatmap(summary: pd.DataFrame, x: str, y: str | None, value: str, *, ax=None, scales=None,
            norm=None, cmap="viridis", annotate: bool = True, colorbar: bool = True, grid=None,
            converged: str | None = None):
    """Colour map of `value` (a summary column) over the grid dimensions x (columns) and y (rows).

    Rows of `summary` that share (x, y) are reduced by their median. y None: a one-row strip.
    grid: {key: values} of the whole study, so that grid points without results still get a cell.
    Grey cells have no finite value (every sample diverged, or not simulated yet).
    converged: a boolean column of summary (the convergence check's verdict); a cell with a row where
    it is False is hatched (`HATCH`): its numbers are integrator-limited.
    """
    fig, ax = _ax(ax, figsize=(4.6, 3.4))
    df = summary.assign(_y=0.0) if y is None else summary
    yk = "_y" if y is None else y
    piv = df.pivot_table(index=yk, columns=x, values=value, aggfunc="median", dropna=False)
    piv = piv.sort_index().sort_index(axis=1)
    if grid:
        piv = piv.reindex(columns=_with_grid(piv.columns, grid.get(x)))
        if y is not None:
            piv = piv.reindex(index=_with_grid(piv.index, grid.get(y)))
    xs, ys = piv.columns.to_numpy(float), piv.index.to_numpy(float)
    xsc, ysc = _scale(x, scales, xs), ("linear" if y is None else _scale(y, scales, ys))
    Z = np.ma.masked_invalid(piv.to_numpy(float))
    if norm is None:
        norm = _norm(Z)
    ax.set_facecolor("0.82")
    mesh = ax.pcolormesh(_edges(xs, xsc), _edges(ys, ysc), Z, norm=norm, cmap=cmap, shading="flat")
    ax.set_xscale(xsc)
    ax.set_yscale(ysc)
    _cell_ticks(ax.xaxis, xs)
    if y is not None:
        _cell_ticks(ax.yaxis, ys)
    if annotate and Z.size <= 120:
        cm = plt.get_cmap(cmap)
        for (r, c), v in np.ndenumerate(piv.to_numpy(float)):
            if np.isfinite(v):
                lum = np.dot(cm(norm(v))[:3], (0.299, 0.587, 0.114))
                ax.text(xs[c], ys[r], fmt(v), ha="center", va="center", fontsize=6,
                        color="white" if lum < 0.5 else "black", in_layout=False)
            else:
                ax.text(xs[c], ys[r], "n/a", ha="center", va="center", fontsize=6, color="0.4", in_layout=False)
    if converged is not None and converged in df:
        flags = pd.DataFrame({yk: df[yk], x: df[x], "_bad": ~df[converged].astype("boolean").fillna(True).astype(bool)})
        bad = flags.pivot_table(index=yk, columns=x, values="_bad", aggfunc="max").astype(float)
        bad = bad.reindex(index=piv.index, columns=piv.columns).fillna(0).to_numpy() > 0
        ex, ey = _edges(xs, xsc), _edges(ys, ysc)
        cm, vals = plt.get_cmap(cmap), piv.to_numpy(float)
        with plt.rc_context({"hatch.linewidth": 0.8}):
            for r, c in zip(*np.nonzero(bad)):
                v = vals[r, c]  # white hatching on a dark cell, black on a light one (as the numbers)
                dark = np.isfinite(v) and np.dot(cm(norm(v))[:3], (0.299, 0.587, 0.114)) < 0.5
                ax.add_patch(Rectangle((ex[c], ey[r]), ex[c + 1] - ex[c], ey[r + 1] - ey[r], fill=False,
                                       hatch=HATCH, edgecolor=(1, 1, 1, 0.7) if dark else (0, 0, 0, 0.6), lw=0,
                                       zorder=2))
    ax.set_xlabel(key_label(x))
    if y is None:
        ax.set_yticks([])
    else:
        ax.set_ylabel(key_label(y))
    ax.grid(False)
    if colorbar:
        fig.colorbar(mesh, ax=ax, label=metric_label(value), shrink=0.9)
    return fig


def _cell_ticks(axis, values, max_labels=8):
    """Ticks at the cell centres (the grid values), thinned to at most `max_labels`; no minor ticks."""
    from matplotlib.ticker import FixedLocator, NullLocator

    step = max(1, math.ceil(len(values) / max_labels))
    shown = values[::step]
    axis.set_major_locator(FixedLocator(shown))
    axis.set_ticklabels([fmt(v) for v in shown])
    axis.set_minor_locator(NullLocator())
    if axis.axis_name == "x" and len(shown) > 4:
        for lab in axis.get_ticklabels():
            lab.set(rotation=35, ha="right", rotation_mode="anchor")


def _norm(Z):
    vals = np.asarray(Z.compressed() if np.ma.isMaskedArray(Z) else Z, float)
    vals = vals[np.isfinite(vals)]
    if vals.size == 0:
        return Normalize(0, 1)
    pos = vals[vals > 0]
    if pos.size == vals.size and pos.max() / pos.min() > 20:
        return LogNorm(pos.min(), pos.max())
    lo, hi = vals.min(), vals.max()
    return Normalize(lo, hi if hi > lo else lo + 1)


def _map_ratio(x: str, X, y: str | None, Y, *, dt, m1, rho1, delta3, law):
    """The map's mesh of the (x, y) plane put into `schemes.boundary_layer_ratio` (which computes
    dt·ρ₁·|m₁|/δ₃ under the injection `law`): the axes that are dt, ρ₁ or δ₃ vary, others are the
    base values given. None when a needed number is unknown."""
    vals = {"solver.dt": dt, "observer.rho1": rho1, "observer.delta3": delta3}
    vals[x] = X
    if y is not None:
        vals[y] = Y
    if any(vals[k] is None for k in ("solver.dt", "observer.rho1", "observer.delta3")) or m1 is None:
        return None
    return boundary_layer_ratio(vals["solver.dt"], m1, vals["observer.rho1"], vals["observer.delta3"], law)


def draw_conditions(ax, x: str, y: str | None, *, gamma2=None, m1=None, dt=None, rho1=None,
                    delta3=None, limit=None, scheme=None, law, legend: bool = True):
    """Draw ρ₁ = γ₂ and the explicit-scheme stability curve dt·ρ₁m₁/δ₃ = limit on an (x, y) map.

    limit None (semi-implicit scheme): the RK4 limit is drawn dotted, for reference only.
    The region past the limit is hatched. Returns (caption sentences saying what was drawn, or why
    not; legend handles). legend False: the caller draws the legend (e.g. once per figure).
    """
    notes, handles = [], []
    if "observer.rho1" in (x, y):
        if gamma2 is None:
            notes.append("γ₂ (the fault bound) is not known, so ρ₁ = γ₂ is not drawn.")
        else:
            lo, hi = ax.get_xlim() if x == "observer.rho1" else ax.get_ylim()
            if not lo < gamma2 < hi:
                notes.append(f"ρ₁ = γ₂ = {gamma2:g} lies outside the map: the paper's sufficient condition "
                             f"ρ₁ > γ₂ {'holds at every' if gamma2 <= lo else 'fails at every'} grid point.")
            else:
                draw = ax.axvline if x == "observer.rho1" else ax.axhline
                draw(gamma2, color="white", lw=2.2)
                draw(gamma2, color="crimson", lw=1.2, ls="--")
                handles.append(Line2D([], [], color="crimson", ls="--",
                                      label=f"$\\rho_1 = \\gamma_2$ = {gamma2:g}"))
                notes.append(f"Dashed red: ρ₁ = γ₂ = {gamma2:g}; the paper's sufficient condition ρ₁ > γ₂ "
                             f"holds on the side of larger ρ₁.")
    involved = {"solver.dt", "observer.rho1", "observer.delta3"} & {x, y}
    ref = limit is None
    lim = REFERENCE_LIMIT[1] if ref else limit
    if not involved:
        r = _map_ratio(x, 1.0, y, 1.0, dt=dt, m1=m1, rho1=rho1, delta3=delta3, law=law)
        if r is not None:
            notes.append(f"The stability ratio dt·ρ₁m₁/δ₃ = {r:.3g} is the same at every point of this map "
                         f"(limit {lim:g}{' for RK4' if ref else ''}).")
    else:
        x0, x1 = ax.get_xlim()
        y0, y1 = ax.get_ylim()
        gx = np.geomspace(x0, x1, 200) if ax.get_xscale() == "log" else np.linspace(x0, x1, 200)
        gy = np.geomspace(y0, y1, 200) if ax.get_yscale() == "log" else np.linspace(y0, y1, 200)
        GX, GY = np.meshgrid(gx, gy)
        R = _map_ratio(x, GX, y, GY, dt=dt, m1=m1, rho1=rho1, delta3=delta3, law=law)
        if R is None:
            notes.append("m₁ or dt is not known, so the stability limit is not drawn.")
        elif (R.min() - lim) * (R.max() - lim) > 0:
            side = "inside" if R.max() < lim else "past"
            notes.append(f"The whole map lies {side} the {'RK4 ' if ref else ''}stability limit "
                         f"dt·ρ₁m₁/δ₃ = {lim:g} (ratio {R.min():.3g} … {R.max():.3g}).")
        else:
            ls = ":" if ref else "-"
            if not ref:
                with plt.rc_context({"hatch.color": (0, 0, 0, 0.4), "hatch.linewidth": 0.6}):
                    ax.contourf(GX, GY, R, levels=[lim, np.inf], colors="none", hatches=["/"])
            ax.contour(GX, GY, R, levels=[lim], colors="white", linewidths=2.4)
            ax.contour(GX, GY, R, levels=[lim], colors="black", linewidths=1.2, linestyles=ls)
            ax.set_xlim(x0, x1)
            ax.set_ylim(y0, y1)
            what = (f"RK4 stability limit dt·ρ₁m₁/δ₃ = {lim:g} (reference only: the study's observer update has none)"
                    if ref else f"{scheme or 'explicit'} stability limit dt·ρ₁m₁/δ₃ = {lim:g}")
            handles.append(Line2D([], [], color="black", ls=ls, label="dt$\\rho_1 m_1/\\delta_3$ = " + f"{lim:g}"
                                  + (" (RK4, for reference)" if ref else "; hatched: past it")))
            notes.append(f"Black {'dotted' if ref else 'solid'}: {what}, with m₁ = F₁C̄₁₁Ē₁ = {m1:g}; "
                         f"the {'' if ref else 'hatched '}side of smaller δ₃ (larger ρ₁ or dt) is past it.")
    if handles and legend:
        ax.legend(handles=handles, loc="lower left", fontsize=6, framealpha=0.85)
    return notes, handles


_RATIO_KEYS = {"solver.dt": "dt", "observer.rho1": "rho1", "observer.delta3": "delta3"}


def facet_values(summary, facet):
    return [None] if facet is None else sorted(summary[facet].dropna().unique())


def hatch_handle(tolerance: float) -> Patch:
    """The legend entry of the hatched (integrator-limited) cells."""
    return Patch(facecolor="none", edgecolor="black", hatch=HATCH, lw=0.6,
                 label=f"integrator-limited (changes > {100 * tolerance:g} % at dt/2)")


def heatmap_figure(summary, x, y, value, *, facet=None, scales=None, conditions=None, norm=None,
                   cmap="viridis", max_facets=4, grid=None, converged=None, tolerance=0.1):
    """One heatmap of `value` per value of the grid dimension `facet` (all with one colour scale),
    conditions drawn on each. converged: the summary's verdict column; its integrator-limited cells
    are hatched, with a legend entry naming `tolerance`. Returns (figure, caption notes)."""
    notes = []
    fv = facet_values(summary, facet)
    if len(fv) > max_facets:
        notes.append(f"{key_label(facet)} has {len(fv)} values; only the first, middle and last are shown.")
        fv = [fv[0], fv[len(fv) // 2], fv[-1]]
    n = len(fv)
    width = 3.0 * n + 1.2 if n > 1 else 5.4
    fig, axes = plt.subplots(1, n, figsize=(width, 3.4 if n == 1 else 3.2), layout="constrained", squeeze=False)
    handles = []
    if norm is None:
        norm = _norm(summary[value].to_numpy(float))
    for ax, v in zip(axes[0], fv):
        part = summary if v is None else summary[summary[facet] == v]
        heatmap(part, x, y, value, ax=ax, scales=scales, norm=norm, cmap=cmap, colorbar=False, grid=grid,
                converged=converged)
        if v is not None:
            ax.set_title(f"{key_label(facet)} = {fmt(v)}")
        if conditions is not None:
            cond = dict(conditions)
            if v is not None and facet in _RATIO_KEYS:  # the panel's own dt, ρ₁ or δ₃
                cond[_RATIO_KEYS[facet]] = float(v)
            more, handles = draw_conditions(ax, x, y, legend=False, **cond)
            notes += [s for s in more if s not in notes]
    if converged is not None and converged in summary and not summary[converged].astype(bool).all():
        handles = [*handles, hatch_handle(tolerance)]
    if handles:
        fig.legend(handles=handles, loc="outside lower center", ncols=min(len(handles), 3), fontsize=7, frameon=False)
    fig.colorbar(plt.cm.ScalarMappable(norm=norm, cmap=cmap), ax=axes[0].tolist(), label=metric_label(value),
                 shrink=0.9)
    return fig, notes


def error_vs(summary, x: str, metric: str = "rms_error", *, group=None, ax=None, scales=None, approx=False):
    """Median of `metric` against grid dimension x, one line per value of `group`, p5–p95 bands shaded,
    the median's confidence interval as error bars where the summary has it (`m_p50_lo`, `m_p50_hi`).
    approx: the group values are bin medians of a random parameter (labelled "≈")."""
    fig, ax = _ax(ax, figsize=(5.6, 3.2))
    colours = plt.get_cmap("plasma")
    gv = facet_values(summary, group)
    for j, g in enumerate(gv):
        part = summary if g is None else summary[summary[group] == g]
        ci = [f"{metric}_p50_lo", f"{metric}_p50_hi"] if f"{metric}_p50_lo" in part else []
        part = part.groupby(x, as_index=False)[[f"{metric}_p5", f"{metric}_p50", f"{metric}_p95", *ci]].median()
        part = part.sort_values(x)
        c = colours(0.1 + 0.75 * j / max(1, len(gv) - 1)) if g is not None else "tab:blue"
        lab = "median" if g is None else f"{key_label(group)} {'≈' if approx else '='} {fmt(g)}"
        ax.plot(part[x], part[f"{metric}_p50"], "o-", color=c, ms=3, lw=1.2, label=lab)
        bars = interval_bars(*(part[c_] for c_ in (ci[0], f"{metric}_p50", ci[1]))) if ci else None
        if bars is not None:
            ax.errorbar(part[x], part[f"{metric}_p50"], yerr=bars, fmt="none", ecolor=c, elinewidth=0.9, capsize=2)
        ax.fill_between(part[x], part[f"{metric}_p5"], part[f"{metric}_p95"], color=c, alpha=0.18, lw=0)
    ax.set_xscale(_scale(x, scales, summary[x].to_numpy(float)))
    lo = summary[[f"{metric}_p5", f"{metric}_p50"]].to_numpy(float)
    if np.all(lo[np.isfinite(lo)] > 0) and np.isfinite(lo).any():
        ax.set_yscale("log")
    ax.set(xlabel=key_label(x), ylabel=label(metric),
           title=f"{metric}: median" + (" with its interval" if f"{metric}_p50_lo" in summary else "")
           + ", band p5–p95 over the samples")
    ax.legend(loc="best")
    return fig


def pareto_mask(cost1, cost2) -> np.ndarray:
    """True where (cost1, cost2) is not dominated (both minimised; NaN rows are never on the front)."""
    a = np.asarray(cost1, float)
    b = np.asarray(cost2, float)
    ok = np.isfinite(a) & np.isfinite(b)
    mask = np.zeros(a.shape, bool)
    for i in np.flatnonzero(ok):
        dominated = ok & (a <= a[i]) & (b <= b[i]) & ((a < a[i]) | (b < b[i]))
        mask[i] = not dominated.any()
    return mask


def tradeoff(summary, *, group=None, colour_by=None, ax=None, chatter_limit=None,
             x="chatter_tv_p50", y="rms_error_p50", approx=False):
    """Precision against chattering: each grid point one marker (median chatter_tv, median rms_error),
    with the medians' confidence intervals as thin error bars where the summary has them;
    the Pareto front (no point better in both) drawn per value of `group` (e.g. the noise level);
    markers coloured by `colour_by` (a grid dimension) when `group` is None."""
    fig, ax = _ax(ax, figsize=(5.6, 3.6))
    colours = plt.get_cmap("plasma")
    gv = facet_values(summary, group)
    markers = "osD^v<>ph"
    for j, g in enumerate(gv):
        part = summary if g is None else summary[summary[group] == g]
        c = colours(0.1 + 0.75 * j / max(1, len(gv) - 1)) if g is not None else "tab:blue"
        lab = "" if g is None else f"{key_label(group)} {'≈' if approx else '='} {fmt(g)}"
        if g is None and colour_by is not None:
            sc = ax.scatter(part[x], part[y], c=part[colour_by], s=16, cmap="viridis", alpha=0.85,
                            norm=LogNorm() if (part[colour_by] > 0).all() else None, marker="o")
            fig.colorbar(sc, ax=ax, label=key_label(colour_by))
        else:
            ax.scatter(part[x], part[y], color=c, s=16, alpha=0.75, marker=markers[j % len(markers)],
                       label=lab or None)
        bars = {a: interval_bars(part[f"{col}_lo"], part[col], part[f"{col}_hi"])
                for a, col in (("xerr", x), ("yerr", y)) if f"{col}_lo" in part}
        if any(b is not None for b in bars.values()):
            ax.errorbar(part[x], part[y], **bars, fmt="none", ecolor=c if g is not None else "0.5", elinewidth=0.6,
                        alpha=0.5, zorder=1)
        front = part[pareto_mask(part[x], part[y])].sort_values(x)
        ax.step(front[x], front[y], where="post", color="black" if g is None else c, lw=1.2)
        ax.scatter(front[x], front[y], s=42, facecolors="none", edgecolors="black", lw=0.8,
                   label="Pareto front (ringed)" if j == 0 else None)
    if chatter_limit is not None:
        ax.axvline(chatter_limit, color="0.4", ls="--", lw=0.8, label=f"chatter limit {chatter_limit:.3g}/s")
    for ax_name, col in (("x", x), ("y", y)):
        v = summary[col].to_numpy(float)
        v = v[np.isfinite(v)]
        if v.size and np.all(v > 0) and v.max() / v.min() > 10:
            (ax.set_xscale if ax_name == "x" else ax.set_yscale)("log")
        elif v.size and np.all(v >= 0) and v.max() > 0 and ax_name == "x":
            ax.set_xscale("symlog", linthresh=max(v[v > 0].min(), 1e-12) if (v > 0).any() else 1e-12)
    ax.set(xlabel=metric_label(x), ylabel=metric_label(y),
           title="precision against chattering")
    ax.legend(loc="best")
    return fig


def sobol_figure(table: pd.DataFrame, metrics, grid_points, point_label=None, confidence: float = 0.95):
    """What drives the error: one bar chart per metric of a sensitivity table (`study.sensitivity.indices`:
    a row per grid point, metric and factor), first-order S1 (solid) and total ST (hatched) index of
    each factor, with their bootstrap intervals as error bars; one group of bars per grid point of
    `grid_points` (labelled by `point_label(gp)`)."""
    metrics = [m for m in metrics if m in set(table["metric"])]
    n = len(metrics)
    cols = min(n, 3)
    rows = -(-n // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.4 * cols + 0.6, 2.9 * rows), layout="constrained", squeeze=False)
    factors = list(dict.fromkeys(table["factor"]))
    width = 0.8 / (2 * len(grid_points))
    colours = plt.get_cmap("tab10")
    for ax, m in zip(axes.ravel(), metrics):
        for k, g in enumerate(grid_points):
            part = table[(table["metric"] == m) & (table["grid_point"] == g)].set_index("factor").reindex(factors)
            pos = np.arange(len(factors)) + (2 * k - len(grid_points) + 0.5) * width
            for off, idx, hatch in ((0.0, "S1", None), (width, "ST", "///")):
                v = part[idx].to_numpy(float)
                err = interval_bars(part[f"{idx}_lo"], v, part[f"{idx}_hi"])
                ax.bar(pos + off, np.nan_to_num(v), width, color=colours(k), alpha=0.9 if hatch is None else 0.45,
                       hatch=hatch, edgecolor="black", lw=0.4, yerr=err, capsize=2, error_kw=dict(lw=0.7),
                       label=(f"{idx}" + (f" {point_label(g)}" if point_label and len(grid_points) > 1 else ""))
                       if k == 0 or len(grid_points) > 1 else None)
        ax.axhline(0, color="0.3", lw=0.6)
        if not np.isfinite(table.loc[table["metric"] == m, "ST"].to_numpy(float)).any():
            ax.text(0.5, 0.5, "no indices: the metric is not\nfinite at some sample", transform=ax.transAxes,
                    ha="center", va="center", fontsize=7, color="0.4")
        ax.set_xticks(np.arange(len(factors)), [key_label(f) for f in factors], rotation=30, ha="right",
                      rotation_mode="anchor", fontsize=7)
        ax.set_ylim(min(-0.05, ax.get_ylim()[0]), max(1.0, ax.get_ylim()[1]))
        ax.set_title(f"{m}", fontsize=9)
        ax.set_ylabel("Sobol index")
    for ax in axes.ravel()[n:]:
        ax.set_visible(False)
    axes[0, 0].legend(fontsize=6, loc="upper left")
    fig.suptitle(f"what drives each metric: first-order S1 and total ST indices, {100 * confidence:g} % "
                 "bootstrap intervals", fontsize=9)
    return fig


def histogram(samples):
    """The distribution of rms_error over the samples (diverged ones excluded), log-spaced bins where
    it spans more than a decade."""
    v = samples["rms_error"].to_numpy(float)
    v = v[np.isfinite(v)]
    fig, ax = plt.subplots(figsize=(5.6, 2.6), constrained_layout=True)
    pos = v[v > 0]
    if pos.size and pos.max() / pos.min() > 10:
        ax.hist(pos, bins=np.geomspace(pos.min(), pos.max(), 40), color="tab:blue", alpha=0.8)
        ax.set_xscale("log")
    else:
        ax.hist(v, bins=40, color="tab:blue", alpha=0.8)
    ax.set(xlabel=BY_NAME["rms_error"].label, ylabel="samples",
           title=f"rms_error over {v.size} samples")
    return fig


def heatmap_png(path, dpi: int, title: str, *args, **kwargs) -> list[str]:
    """`heatmap_figure(*args, **kwargs)` with the suptitle `title`, written as PNG to `path`; returns
    its caption notes (a job of the report's workers, `report.pool`)."""
    fig, notes = heatmap_figure(*args, **kwargs)
    fig.suptitle(title, fontsize=9)
    save_png(fig, path, dpi=dpi)
    return notes


def figure_png(path, dpi: int, draw, *args, **kwargs) -> None:
    """The figure `draw(*args, **kwargs)` written as PNG to `path` (a job of the report's workers)."""
    save_png(draw(*args, **kwargs), path, dpi=dpi)
