"""The report of a comparison (smojax/study/compare.py): which variant of the compared key (an injection
law, a sampled observer's discretisation) gives the best precision for the chattering allowed, on
identical samples. The compared key is meta.json's `compared`; its noun ("law", "discretisation")
names the headings and the first column.

Figures: `laws_pareto.png`, median rms_error against median chatter_tv of every setting of every
variant, one panel per level (the noise level if gridded, else the first common grid dimension),
each variant's Pareto front drawn; `laws_error_vs_noise.png`, each variant's median rms_error at its
best setting against the level. Tables: the best variant and its setting per level under the
chatter limit, and every variant's best setting (`best_laws.csv`). With `sweep.reference`, the
headline also gives per variant the largest level whose median rms_error stays within the stated
factor of the reference number.
"""
from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.ticker import NullFormatter  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from smojax.study.analysis import default_chatter_limit, fmt  # noqa: E402
from smojax.config.compare import COMPARABLE, compared_key  # noqa: E402
from smojax.study.convergence import CHECKED, implementation, verdict  # noqa: E402
from smojax.report.plots import save_png  # noqa: E402
from smojax.report.doc import Doc  # noqa: E402
from smojax.report.folder import (Folder, config_value, describe_system, devices, seconds, study_name,  # noqa: E402
                            versions)
from smojax.report.sweep_plots import key_label, metric_label, pareto_mask  # noqa: E402

COMPARE_FIGURES = ("laws_pareto.png", "laws_error_vs_noise.png")
NOISE_KEY = "noise.amplitude"
X, Y = "chatter_tv_p50", "rms_error_p50"


def _level_key(meta: dict) -> str | None:
    """The common grid dimension that makes the panels: the noise level if gridded, else the first."""
    common = list(meta.get("common_grid") or {})
    return NOISE_KEY if NOISE_KEY in common else (common[0] if common else None)


def _setting(row: pd.Series, keys: list[str]) -> str:
    return ", ".join(f"{k.split('.')[-1]} = {fmt(row[k])}" for k in keys) or "its one setting"


def level_limits(summary: pd.DataFrame, level: str | None, chatter_limit: float | None) -> dict:
    """The chatter limit of each level: the one given, else the median of the median chatter_tv of
    every setting of every law at that level (chattering grows with the noise, so one number for
    all levels would leave the noisy ones without any setting)."""
    groups = summary.groupby(level, sort=True) if level else [(None, summary)]
    return {lv: chatter_limit if chatter_limit is not None else default_chatter_limit(sub) for lv, sub in groups}


def _noun(key: str) -> tuple[str, str]:
    c = COMPARABLE.get(key)
    return (c.noun, c.plural) if c else ("variant", "variants")


def best_per_law(summary: pd.DataFrame, meta: dict, level: str | None, limits: dict) -> pd.DataFrame:
    """Per variant and level: the setting with the lowest median rms_error among those whose median
    chatter_tv is within the level's limit (else the least chattering one, meets_limit = False)."""
    rows = []
    laws = meta.get("laws") or {}
    key = compared_key(meta)
    for law, part in summary.groupby(key, sort=False):
        own = (laws.get(law) or {}).get("own_grid") or []
        for lv, sub in (part.groupby(level, sort=True) if level else [(None, part)]):
            sub = sub[np.isfinite(sub[Y])]
            if sub.empty:
                continue
            ok = sub[sub[X] <= limits[lv]]
            pick = ok.loc[ok[Y].idxmin()] if len(ok) else sub.loc[sub[X].idxmin()]
            rows.append({key: law, **({level: lv} if level else {}), "setting": _setting(pick, own),
                         "rms_error_p50": pick[Y], "chatter_tv_p50": pick[X], "chatter_limit": limits[lv],
                         "diverged_fraction": pick["diverged_fraction"], "meets_limit": bool(len(ok)),
                         **({"converged": bool(pick["converged"])} if "converged" in pick else {})})
    return pd.DataFrame(rows)


def within_reference(summary: pd.DataFrame, key: str, level: str | None, ref: dict) -> pd.DataFrame:
    """Per variant: the largest level whose lowest median rms_error over the variant's settings is
    within ref["within"] × ref["rms_error"], its value and convergence verdict, and whether every
    smaller level is within too (NaN level: none is)."""
    rows = []
    bound = ref["within"] * ref["rms_error"]
    for law, part in summary.groupby(key, sort=False):
        best = part.loc[part.groupby(level, sort=True)[Y].idxmin().dropna()] if level else part.nsmallest(1, Y)
        best = best.sort_values(level) if level else best
        ok = (best[Y] <= bound).to_numpy()
        row = {key: law, "level": np.nan, Y: np.nan, "converged": None, "all_below_within": False}
        if ok.any():
            i = int(np.flatnonzero(ok)[-1])
            pick = best.iloc[i]
            row.update(level=pick[level] if level else np.nan, **{Y: pick[Y]},
                       converged=bool(pick["converged"]) if "converged" in pick else None,
                       all_below_within=bool(ok[:i + 1].all()))
        rows.append(row)
    return pd.DataFrame(rows)


def best_law(per_law: pd.DataFrame, level: str | None) -> pd.DataFrame:
    """Per level, the variant whose best setting has the lowest median rms_error within the limit."""
    rows = []
    for lv, sub in (per_law.groupby(level, sort=True) if level else [(None, per_law)]):
        ok = sub[sub["meets_limit"]]
        if len(ok):
            rows.append(ok.loc[ok["rms_error_p50"].idxmin()])
    return pd.DataFrame(rows).reset_index(drop=True)


def _pareto_figure(summary, level, limits, key):
    levels = sorted(summary[level].unique()) if level else [None]
    ncol = min(len(levels), 2)
    nrow = -(-len(levels) // ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(4.4 * ncol, 3.3 * nrow + 0.5), squeeze=False)
    laws = list(dict.fromkeys(summary[key]))
    colours, markers = plt.get_cmap("tab10"), "osD^v<>ph"
    for ax, lv in zip(axes.flat, levels):
        part = summary if lv is None else summary[summary[level] == lv]
        for j, law in enumerate(laws):
            p = part[(part[key] == law) & np.isfinite(part[X]) & np.isfinite(part[Y])]
            if p.empty:
                continue
            c = colours(j % 10)
            ax.scatter(p[X], p[Y], s=22, color=c, marker=markers[j % len(markers)], alpha=0.8,
                       label=law if ax is axes.flat[0] else None)
            front = p[pareto_mask(p[X], p[Y])].sort_values(X)
            ax.plot(front[X], front[Y], color=c, lw=1.1)
        ax.axvline(limits[lv], color="0.4", ls="--", lw=0.8)
        for name, col in (("x", X), ("y", Y)):
            v = part[col].to_numpy(float)
            v = v[np.isfinite(v) & (v > 0)]
            if v.size and v.max() / v.min() > 10:
                (ax.set_xscale if name == "x" else ax.set_yscale)("log")
                (ax.xaxis if name == "x" else ax.yaxis).set_minor_formatter(NullFormatter())
        ax.set(xlabel=metric_label(X), ylabel=metric_label(Y),
               title="" if lv is None else f"{key_label(level)} = {fmt(lv)}")
    for ax in list(axes.flat)[len(levels):]:
        ax.set_visible(False)
    fig.legend(loc="lower center", ncol=min(len(laws), 6), fontsize=8)
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    return fig


def _error_vs_level_figure(per_law, level, key, ref=None):
    fig, ax = plt.subplots(figsize=(5.6, 3.4))
    for law, p in per_law.groupby(key, sort=False):
        p = p.sort_values(level)
        ax.plot(p[level], p["rms_error_p50"], marker="o", ms=4, label=law)
        bad = p[~p["meets_limit"]]
        ax.scatter(bad[level], bad["rms_error_p50"], s=60, facecolors="none", edgecolors="crimson")
    ax.set_yscale("log")
    v = per_law[level].to_numpy(float)
    v = v[np.isfinite(v) & (v > 0)]
    if v.size and v.max() / v.min() > 10:
        ax.set_xscale("log")
    if ref:
        ax.axhline(ref["rms_error"], color="0.3", ls=":", lw=0.9, label="reference")
        ax.axhline(ref["within"] * ref["rms_error"], color="0.3", ls="--", lw=0.9,
                   label=f"{fmt(ref['within'])} × reference")
    noun = _noun(key)[0]
    ax.set(xlabel=key_label(level), ylabel=f"median rms_error at the {noun}'s best setting")
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def _not_converged(rows: pd.DataFrame, key: str, level: str | None) -> str:
    """Which grid points are not converged, and by which checked metric's change at dt/2."""
    cols = [m + "_change" for m in CHECKED if m + "_change" in rows]
    if rows.empty or not cols:
        return ""
    out = []
    for _, r in rows.iterrows():
        ch = r[cols].astype(float)
        worst = ch.idxmax() if ch.notna().any() else None
        where = f"{r[key]}" + (f" at {key_label(level)} = {fmt(r[level])}" if level else "")
        out.append(where + ("" if worst is None else f" ({worst[:-len('_change')]} changes by "
                                                      f"{100 * ch[worst]:.2g} %)"))
    return "Not converged: " + "; ".join(out) + ". "


def _level_value(level: str | None, v) -> str:
    return f"{key_label(level)} = {fmt(v)}" if level else "its one level"


def compare_report(f: Folder, dpi: int, chatter_limit: float | None) -> tuple[Doc, str]:
    """The document of a comparison folder and its title; draws its figures into the folder."""
    doc, cfg, meta, path = Doc(), f.cfg, f.meta, f.path
    key = compared_key(meta)
    noun, plural = _noun(key)
    Noun = noun[0].upper() + noun[1:]
    name = study_name(f)
    title = f"{Noun} comparison {name}"
    doc.h(1, title)
    for w in (meta or {}).get("warnings") or []:
        doc.warn(str(w))  # the pre-run warnings, under the title
    summary = pd.read_csv(path / "summary.csv") if (path / "summary.csv").is_file() else None
    for fig_name in (*COMPARE_FIGURES, "within_reference.csv"):
        (path / fig_name).unlink(missing_ok=True)
    if summary is None or summary.empty:
        doc.warn("summary.csv is missing: `smojax sweep CONFIG --out DIR --resume` finishes the comparison.")
        return doc, title
    if chatter_limit is None:
        chatter_limit = config_value(cfg, "sweep.chatter_limit")
    level = _level_key(meta)
    limits = level_limits(summary, level, chatter_limit)
    per_law = best_per_law(summary, meta, level, limits)
    best = best_law(per_law, level)
    sampled = config_value(cfg, "observer.implementation") == "sampled"

    if not (sampled and key == "observer.discretisation"):
        doc.p(f"**{implementation(cfg)}**" + ("" if "converged" in summary else " " + verdict(None)))
    else:
        doc.p(f"**A sampled-data study.** The numbers are those of the observer as it runs on a controller: updated "
              f"once per sample period Ts (`observer.sample_period`) by each compared discretisation from the sampled "
              f"measurement, f̂_a held in between; the plant integrated by {meta.get('scheme')} at dt = "
              f"{fmt(meta.get('dt'))} s. They are not those of the continuous-time observer.")
    ref = meta.get("reference")
    if ref and level:
        within = within_reference(summary, key, level, ref)
        src = f" ({ref['source']})" if ref.get("source") else ""
        items = []
        for _, r in within.iterrows():
            if not np.isfinite(r["level"]):
                items.append(f"**{r[key]}**: at no {key_label(level)} of the grid")
                continue
            conv = "" if r["converged"] is None else (", converged in the plant step" if r["converged"]
                                                      else ", NOT converged in the plant step")
            items.append(f"**{r[key]}**: {_level_value(level, r['level'])} (median rms_error {fmt(r[Y])}{conv})"
                         + ("" if r["all_below_within"] else "; some smaller value is outside the bound"))
        doc.p(f"**Largest {key_label(level)} within {fmt(ref['within'])}× the reference rms_error "
              f"{fmt(ref['rms_error'])}**{src}, per {noun} (median over the samples of each grid point):")
        doc.items(items)
        within.to_csv(path / "within_reference.csv", index=False)
        f.written.append("within_reference.csv")
    lv_txt = (lambda r: f"at {key_label(level)} = {fmt(r[level])}") if level else (lambda r: "overall")
    head = [f"{lv_txt(r)}: **{r[key]}** ({r['setting']}), median rms_error {fmt(r['rms_error_p50'])}, "
            f"chatter_tv {fmt(r['chatter_tv_p50'])}/s (limit {fmt(r['chatter_limit'])}/s)"
            + ("" if bool(r.get("converged", True)) else (" — not converged in the plant step at dt/2" if sampled
                                                           else " — not converged at dt/2: integrator-limited"))
            for _, r in best.iterrows()]
    doc.p(f"**Best {noun} within the chatter limit** (median chatter_tv; `sweep.chatter_limit` if given, else per "
          f"level the median over every setting of every {noun}):")
    doc.items(head or [f"no setting of any {noun} stays within the limit"])
    if "converged" in summary:
        conv = summary["converged"].astype(bool)
        tol = next((m["convergence"].get("tolerance") for m in (meta.get("laws") or {}).values()
                    if isinstance(m.get("convergence"), dict)), 0.1)
        per = [f"`{law}` {int(c.sum())} of {len(c)}" for law, c in conv.groupby(summary[key], sort=False)]
        doc.p(f"**Convergence** (`sweep.convergence`: a subset of each grid point's samples rerun at dt/2 and dt/4; "
              f"converged when every checked metric changes by less than {100 * tol:g} % at dt/2): "
              f"{int(conv.sum())} of {len(conv)} grid points converged — " + ", ".join(per) + ". "
              + _not_converged(summary[~conv], key, level)
              + ((f"Their numbers depend on the plant's step{' (the stated metric)' if sampled else ''}, "
                  f"not on the observer alone; `smojax report DIR/laws/<{noun}>` draws a {noun}'s maps with them "
                  "hatched.") if not conv.all() else ""))

    doc.h(2, "Study")
    laws = meta.get("laws") or {}
    doc.items(describe_system(cfg, meta))  # the plant by name, from meta.json's record
    doc.p(f"The compared `{key}` and each {noun}'s `[sweep.variant.<{noun}>.set]` keys replace those of the "
          "configuration above.")
    doc.p(f"**{plural[0].upper() + plural[1:]}** and the settings each is simulated at (its own grid), on identical "
          "samples:")
    doc.items([f"`{law}`: " + (", ".join(f"`{k}` = {', '.join(fmt(v) for v in (m.get('grid') or {}).get(k, []))}"
                                        for k in m.get("own_grid") or []) or "one setting")
               + f" — {m.get('n_samples')} samples, {m.get('n_diverged')} diverged" for law, m in laws.items()])
    common = meta.get("common_grid") or {}
    doc.items(["**Common grid**: " + ("; ".join(f"`{k}` = {', '.join(fmt(v) for v in vals)}"
                                                 for k, vals in common.items()) or "none"),
               "**Random per scenario**: " + (", ".join(f"`{k}`" for k in (meta.get("random") or {})) or "none")
               + f"; {meta.get('scenarios')} scenarios (common grid points × {meta.get('n_per_point')}), the same for "
               f"every {noun} and setting",
               f"**Samples**: {meta.get('n_samples')} in all; seed {meta.get('seed')}; dtype {meta.get('dtype')}; "
               f"scheme `{meta.get('scheme')}`, dt = {fmt(meta.get('dt'))} s, t_final = {fmt(meta.get('t_final'))} s",
               f"**Devices**: {devices(meta)}; **versions**: {versions(meta)}; **timings**: compile "
               f"{seconds(meta.get('compile_seconds'))}, run {seconds(meta.get('run_seconds'))}"])

    doc.h(2, "Findings")
    show = per_law.copy()
    show["meets_limit"] = show["meets_limit"].map({True: "yes", False: "no (least chattering setting)"})
    doc.table(show, f"Every {noun}'s best setting per level: the lowest median rms_error among its settings "
                    "within the chatter limit.")
    per_law.to_csv(path / "best_laws.csv", index=False)
    f.written.append("best_laws.csv")
    save_png(_pareto_figure(summary, level, limits, key), path / COMPARE_FIGURES[0], dpi=dpi)
    doc.fig(COMPARE_FIGURES[0], f"Median rms_error against median chatter_tv of every setting of every {noun}; a "
                                f"line joins each {noun}'s Pareto front (no setting of that {noun} better in both); "
                                "dashed: the chatter limit.")
    if level:
        save_png(_error_vs_level_figure(per_law, level, key, ref), path / COMPARE_FIGURES[1], dpi=dpi)
        doc.fig(COMPARE_FIGURES[1], f"Each {noun} at its best setting per {key_label(level)}; a red ring: no setting "
                                    f"of that {noun} meets the chatter limit there (its least chattering one is shown)"
                                    + ("; dotted: the reference rms_error, dashed: the bound it is held to."
                                       if ref else "."))
    return doc, title
