"""The report of a sweep folder (`smojax sweep`): the study (grid, random parameters, samples,
seed, chunks, devices, versions, timings, the conditions drawn), the best-setting table
(`analysis.best_settings`, also written as best_settings.csv) with the findings in sentences, and
the figures (`sweep_plots`): heatmap_rms_error.png and heatmap_chatter_tv.png (median over the two
leading grid dimensions, one panel per value of a third, with ρ₁ = γ₂ and the stability curve
dt·ρ₁m₁/δ₃ = limit), diverged_fraction.png, error_vs_delta3.png (per noise level, p5–p95 bands),
tradeoff.png (precision against chattering, Pareto fronts; both with the medians' confidence intervals
as error bars), rms_error_histogram.png, p_exceed_<metric>.png per `[sweep] limits` entry, and for a
`[sweep.sensitivity]` study sensitivity.png (the Sobol indices per metric) under the headline. When the noise
amplitude is drawn per sample rather than gridded, the noise levels are terciles of the draws
(`analysis.binned_summary`).

Where summary.csv is missing (an interrupted study), the summary is computed from the sample rows by
the sweep's own `analysis.summarize`, over every grid point meta.json records.

A study with `[sweep] convergence` (`sweep_convergence`) has its verdict in the headline (how many
grid points are converged), a table of the grid points' changes at dt/2, and its integrator-limited
grid points hatched on the heatmaps.
"""
from __future__ import annotations

import json

import numpy as np
import pandas as pd

from smojax.study import sensitivity, sweep_convergence
from smojax.report import sweep_plots
from smojax.config import ConfigError
from smojax.config.statistics import Statistics
from smojax.config.statistics import parse as parse_statistics
from smojax.config.study import grid_table
from smojax.study.convergence import TOLERANCE, implementation
from smojax.study.analysis import (best_settings, binned_summary, default_chatter_limit, fmt, grid_points,
                       scenario_keys, summarize)
from smojax.dynamics.injection import INJECTIONS
from smojax.dynamics.metrics import NAMES
from smojax.report import pool
from smojax.report.plots import save_png
from smojax.report.doc import Doc
from smojax.report.folder import (Folder, config_or_default, config_value, describe_study, describe_system, devices,
                                  missing_section, read_sweep_tables, seconds, study_name, versions)
from smojax.dynamics.schemes import SCHEMES, boundary_layer_ratio, implicit_alternative
from smojax.report.sweep_plots import key_label

SWEEP_FIGURES = ("heatmap_rms_error.png", "heatmap_chatter_tv.png", "diverged_fraction.png",
                 "error_vs_delta3.png", "tradeoff.png", "rms_error_histogram.png")
META_SWEEP = ("name", "seed", "scheme", "dt", "t_final", "dtype", "devices", "n_samples", "n_grid_points",
              "n_per_point", "chunk_size", "n_chunks", "chunks_done", "compile_seconds", "run_seconds",
              "samples_per_second", "grid", "grid_scale", "random", "m1", "stability_limit", "gamma2",
              "complete")


# ---------------------------------------------------------------- the tables


def _grid_keys(meta: dict, summary: pd.DataFrame | None, samples: pd.DataFrame | None) -> list[str]:
    grid = meta.get("grid")
    if isinstance(grid, dict) and grid:
        return list(grid)
    if summary is not None and "n_samples" in summary:
        cols = list(summary.columns)
        return cols[cols.index("grid_point") + 1:cols.index("n_samples")] if "grid_point" in cols else []
    if samples is not None:
        skip = {"sample", "grid_point", *NAMES, *(meta.get("random") or {})}
        return [c for c in samples.columns if c not in skip
                and samples.groupby("grid_point")[c].nunique().max() == 1 and samples[c].nunique() > 1]
    return []


def _grid(meta: dict, samples: pd.DataFrame, keys: list[str]):
    """The study's grid points: from meta.json's grid values (every grid point, with rows or not)
    when they cover the rows' grid points, else the grid points the rows hold."""
    grid = meta.get("grid")
    if isinstance(grid, dict) and grid:
        try:
            table = grid_table(grid)
        except (TypeError, ValueError):
            table = None
        n = len(next(iter(table.values()))) if table else 0
        if table is not None and (samples.empty or samples["grid_point"].max() < n):
            return table
    return grid_points(samples, keys)


def _same_table(a: pd.DataFrame, b: pd.DataFrame) -> bool:
    if list(a.columns) != list(b.columns) or len(a) != len(b):
        return False
    try:
        pd.testing.assert_frame_equal(a.reset_index(drop=True), b.reset_index(drop=True), check_exact=False,
                                      rtol=1e-12, atol=0, check_dtype=False)
    except AssertionError:
        return False
    return True


def sweep_tables(f: Folder, spec: Statistics | None = None) -> tuple[pd.DataFrame | None, pd.DataFrame | None,
                                                                     list[str]]:
    """(samples, summary, grid keys) of a sweep folder. Where the folder has sample rows, the summary
    is the sweep's `analysis.summarize` of them over every grid point meta.json records (the table
    summary.csv holds): a summary.csv that is missing, damaged or does not match the rows is never
    trusted, and is written again when the study is complete (one written before the intervals
    existed gains them). Without rows, summary.csv as it is. spec: the folder's `study_statistics`."""
    spec = study_statistics(f) if spec is None else spec
    samples, summary = read_sweep_tables(f)
    grid_keys = _grid_keys(f.meta, summary, samples)
    if samples is not None and "grid_point" in samples:
        rebuilt = _with_convergence(f, summarize(samples, _grid(f.meta, samples, grid_keys), spec),
                                    summary)
        if summary is not None and not _same_table(summary, rebuilt[[c for c in summary if c in rebuilt]]):
            f.notes.append("summary.csv does not match the sample rows (damaged or stale); the summary is "
                           "computed from the rows.")
        if (summary is None or not _same_table(summary, rebuilt)) and f.meta.get("complete") \
                and len(samples) == f.meta.get("n_samples"):
            from smojax.engine.store import write_text

            write_text(f.path / "summary.csv", rebuilt.to_csv(index=False))
            f.written.append("summary.csv")
        summary = rebuilt
    if summary is not None:
        grid_keys = [k for k in grid_keys if k in summary]
    return samples, summary, grid_keys


def study_statistics(f: Folder) -> Statistics:
    """The folder's [sweep] confidence, limits, target_halfwidth (`config.statistics.parse`); where its
    config.toml gives them wrongly, the defaults, with a note."""
    try:
        return parse_statistics((f.cfg or {}).get("sweep"), (f.cfg or {}).get("seed", 0))
    except ConfigError as exc:
        f.notes.append(f"config.toml: {exc}; the intervals are at the default confidence, without limits.")
        return Statistics()


def tolerance(f: Folder) -> float:
    """The convergence check's tolerance: meta.json's record, else the config's, else the default."""
    conv = f.meta.get("convergence") if isinstance(f.meta.get("convergence"), dict) else {}
    tol = conv.get("tolerance", config_value(f.cfg, "sweep.convergence.tolerance"))
    return float(tol) if isinstance(tol, (int, float)) and not isinstance(tol, bool) else TOLERANCE


def floor(f: Folder) -> float:
    """The convergence check's absolute floor: meta.json's record, else the config's, else 0 (none)."""
    conv = f.meta.get("convergence") if isinstance(f.meta.get("convergence"), dict) else {}
    v = conv.get("floor", config_value(f.cfg, "sweep.convergence.floor"))
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) and v >= 0 else 0.0


def _with_convergence(f: Folder, rebuilt: pd.DataFrame, written: pd.DataFrame | None) -> pd.DataFrame:
    """The rebuilt summary with the convergence verdict of convergence.parquet (the sweep's
    `sweep_convergence.with_verdict`); where that file is unreadable, the verdict columns of
    summary.csv as written, if it has them. A study without the check: `rebuilt` as it is."""
    conv = sweep_convergence.read_rows(f.path)
    if conv is not None:
        return sweep_convergence.with_verdict(rebuilt, conv, tolerance(f), floor(f))
    cols = [c for c in sweep_convergence.verdict_columns() if written is None or c in written
            or c not in ("converged_samples", "median_confidence")]  # a summary.csv from before those
    if (f.path / sweep_convergence.TABLE).exists() or isinstance(f.meta.get("convergence"), dict):
        if written is not None and set(cols) <= set(written.columns) and "grid_point" in written:
            f.notes.append(f"{sweep_convergence.TABLE} is missing or damaged; the convergence verdict is taken "
                           "from summary.csv.")
            return rebuilt.merge(written[["grid_point", *cols]], on="grid_point", how="left")
        if f.meta.get("complete"):
            f.notes.append(f"{sweep_convergence.TABLE} is missing or damaged: the convergence verdict is not shown "
                           "(`smojax sweep CONFIG --out DIR --resume` computes it again).")
    return rebuilt


# ---------------------------------------------------------------- the report

def sweep_report(f: Folder, dpi: int, chatter_limit: float | None) -> tuple[Doc, str]:
    """The document of a sweep folder and its title; draws the figures into the folder."""
    doc = Doc()
    cfg, meta, path = f.cfg, f.meta, f.path
    spec = study_statistics(f)
    samples, summary, grid_keys = sweep_tables(f, spec)
    scales = meta.get("grid_scale") or {}
    if chatter_limit is None:
        chatter_limit = config_value(cfg, "sweep.chatter_limit")
    name = study_name(f)

    doc.h(1, f"Sweep {name}")
    describe_study(doc, f)
    complete = meta.get("complete")
    n_rows = len(samples) if samples is not None else 0
    if complete is False or (samples is None and summary is None):
        doc.warn(f"This study is **incomplete**: {meta.get('chunks_done', '?')} of {meta.get('n_chunks', '?')} "
                 f"chunks done, {n_rows} of {meta.get('n_samples', '?')} samples present. The figures show "
                 "what has been simulated; `smojax sweep CONFIG --out DIR --resume` finishes it.")

    if summary is None or summary.empty:
        doc.answer("No grid point has results yet: nothing to draw.")
        missing_section(doc, f, META_SWEEP)
        _setup(doc, f, summary, samples, grid_keys, scales, n_rows)
        return doc, f"Sweep {name}"
    body = Doc()
    body.h(2, "Findings")
    levels = _noise_levels(summary, samples, grid_keys, spec)
    chatter_limit, headline = _sweep_findings(body, summary, levels, grid_keys, meta, cfg, chatter_limit, path, spec)
    tol = tolerance(f)
    if sweep_convergence.VERDICT in summary:
        headline += " " + _convergence_headline(summary, meta, cfg, tol, spec)
        _convergence_section(body, summary, grid_keys, meta, tol)
    elif isinstance(meta.get("convergence"), dict) and not complete:
        headline += (" The convergence check (`sweep.convergence`) runs when every chunk is done: until then no "
                     "grid point is known to be converged.")
    _sweep_figures(body, summary, samples, levels, grid_keys, scales, meta, cfg, chatter_limit, path, dpi, tol, spec)
    drives = _sensitivity(f, samples, summary, grid_keys, spec, dpi)
    doc.answer((drives[0] + " " if drives else "") + headline + " " + implementation(cfg))  # a Sobol study: its answer first
    for w in (f.meta or {}).get("warnings") or []:
        doc.warn(str(w))  # the pre-run warnings, under the headline
    if drives:
        doc.fig(*drives[1])
    doc.blocks += body.blocks
    missing_section(doc, f, META_SWEEP)
    _setup(doc, f, summary, samples, grid_keys, scales, n_rows)
    return doc, f"Sweep {name}"


def _setup(doc, f, summary, samples, grid_keys, scales, n_rows):
    """The set-up of the study (system, what was varied, samples, seed, devices, versions, timings),
    collapsed below the findings."""
    cfg, meta = f.cfg, f.meta
    doc.details("Set-up: the system, what was varied, samples, seed, devices, versions, timings")
    doc.h(2, "Study")
    doc.p("A Monte-Carlo study of the sliding-mode fault-reconstruction observer: every grid point is "
          "simulated with several random samples, and each metric is summarised over them "
          "(median, p5–p95).")
    grid = meta.get("grid") or {}
    if not grid and summary is not None:
        grid = {k: sorted(summary[k].dropna().unique().tolist()) for k in grid_keys}
    varied = [f"`{k}` ({scales.get(k, 'scale not recorded')}): {', '.join(fmt(v) for v in vals)}"
              for k, vals in grid.items()]
    rnd = meta.get("random") or {}
    varied += [f"`{k}` random per sample: {json.dumps(spec, ensure_ascii=False)}" for k, spec in rnd.items()]
    doc.items(describe_system(cfg, meta))
    doc.p("**Varied** (grid dimensions, then random parameters):")
    doc.items(varied or ["nothing recorded (meta.json has no grid or random table)"])
    n_gp = meta.get("n_grid_points", len(summary) if summary is not None else "not recorded")
    doc.items([
        f"**Samples**: {meta.get('n_samples', 'not recorded')} = {n_gp} grid points × "
        f"{meta.get('n_per_point', 'not recorded')} per point; {n_rows} sample rows present.",
        f"**Seed**: {meta.get('seed', cfg.get('seed', 'not recorded'))}; dtype {meta.get('dtype', 'not recorded')}; "
        f"scheme `{meta.get('scheme', config_value(cfg, 'solver.scheme'))}`, dt = {fmt(meta.get('dt'))} s, "
        f"t_final = {fmt(meta.get('t_final'))} s.",
        f"**Chunks**: {meta.get('chunks_done', '?')} of {meta.get('n_chunks', '?')} done, "
        f"{meta.get('chunk_size', '?')} samples each.",
        f"**Devices**: {devices(meta)}.",
        f"**Versions**: {versions(meta)}.",
        _timings(meta),
        f"**Conditions drawn**: m₁ = F₁C̄₁₁Ē₁ = {fmt(meta.get('m1'))}, γ₂ = {fmt(meta.get('gamma2'))}, "
        f"stability limit of `{_stepper(cfg)}` " + (fmt(_stepping(cfg)[1]) if _stepping(cfg)[1] is not None
                                                      else "none (the injection is solved implicitly)") + ".",
    ])
    doc.end_details()


def _timings(meta: dict) -> str:
    """The work recorded in meta.json: cumulative over the sessions that computed chunks, labelled so,
    and the last session's own."""
    rate = meta.get("samples_per_second")
    line = ("**Timings** (cumulative over every session that computed chunks here"
            + (f", {len(meta['sessions'])} sessions" if isinstance(meta.get("sessions"), list) else "") + "): "
            f"compile {seconds(meta.get('compile_seconds'))}, run {seconds(meta.get('run_seconds'))}"
            + (f", {meta['samples_computed']} samples computed" if "samples_computed" in meta else "")
            + (f", {rate:.4g} samples/s" if isinstance(rate, (int, float)) else ""))
    last = meta.get("sessions")[-1] if isinstance(meta.get("sessions"), list) and meta["sessions"] else None
    if isinstance(last, dict) and len(meta["sessions"]) > 1:
        line += (f"; the last session: {last.get('chunks')} chunks, {last.get('samples')} samples, compile "
                 f"{seconds(last.get('compile_seconds'))}, run {seconds(last.get('run_seconds'))}")
    return line + "."


# the best-setting table as shown: short headers, so that it fits the page (best_settings.csv has all)
SHOWN = {"rms_error_p50": "rms p50", "rms_error_p95": "rms p95", "chatter_tv_p50": "chatter p50 [1/s]",
         "fault_tv_p50": "fault TV [1/s]", "diverged_fraction": "diverged", "n_samples": "n", "meets_limit": "meets limit"}


def _shown(best: pd.DataFrame) -> pd.DataFrame:
    t = best.copy()
    for c in ("rms_error_p50", "rms_error_p95", "chatter_tv_p50"):
        if f"{c}_lo" in t:
            t[c] = [_interval(r, c) for _, r in t.iterrows()]
    if "distinguishable" in t:
        t["sure"] = ["yes" if d else f"ties with {len(str(ties).split()) - 1}"
                     for d, ties in zip(t["distinguishable"], t["ties"])]
    if "edge" in t:
        t["edge"] = t["edge"].map(lambda e: "**" + e.replace("observer.", "") + "**" if e else "")
    t = t.drop(columns=[c for c in t if c in ("chatter_limit", "grid_point", "runner_up", "distinguishable", "ties")
                        or c.endswith(("_lo", "_hi"))]
               + (["edge"] if "edge" in t and not t["edge"].astype(bool).any() else []))
    if "fault_tv_p50" in t and np.isfinite(t["fault_tv_p50"].astype(float)).any():
        t.insert(list(t.columns).index("fault_tv_p50") + 1, "chatter/fault",
                 best["chatter_tv_p50"].to_numpy(float) / best["fault_tv_p50"].to_numpy(float))
    elif "fault_tv_p50" in t:
        t = t.drop(columns=["fault_tv_p50"])
    return t.rename(columns={**SHOWN, **{c: key_label(c) if not c.endswith(" range") else c
                                        for c in t.columns if "." in c}})


def _setting(row, keys) -> str:
    return ", ".join(f"{key_label(k)} = {fmt(row[k])}" for k in keys if k in row)


def _interval(r, col) -> str:
    """"0.0155 [0.0131, 0.0182]": a statistic with its interval, where the row has one (an end past
    the samples: ±∞)."""
    if f"{col}_lo" not in r:
        return fmt(r[col])
    end = lambda v: "−∞" if v == -np.inf else "∞" if v == np.inf else fmt(v)  # noqa: E731
    return f"{fmt(r[col])} [{end(r[col + '_lo'])}, {end(r[col + '_hi'])}]"


def _tie_text(r, levels, design) -> str:
    """" — not distinguishable at 95 % from …": the settings whose median interval overlaps the winner's."""
    if "ties" not in r or not isinstance(r["ties"], str) or bool(r.get("distinguishable", True)):
        return ""
    others = [int(g) for g in r["ties"].split() if int(g) != int(r["grid_point"])]
    rows = levels[levels["grid_point"].isin(others)]
    if "noise.amplitude" in r and "noise.amplitude" in levels and "noise.amplitude" not in design:
        rows = rows[np.isclose(rows["noise.amplitude"], r["noise.amplitude"])]
    shown = "; ".join(_setting(x, design) for _, x in rows.sort_values("rms_error_p50").head(3).iterrows())
    more = f" and {len(rows) - 3} more" if len(rows) > 3 else ""
    return (f" — not distinguishable from {len(rows)} other setting{'s' if len(rows) != 1 else ''} whose "
            f"interval overlaps it ({shown}{more})")


def _edge_text(r) -> str:
    if not isinstance(r.get("edge"), str) or not r["edge"]:
        return ""
    where = [e.split(" (")[0] for e in r["edge"].split("; ")]
    sides = ["below" if "(lowest)" in e else "above" for e in r["edge"].split("; ")]
    return (" — on the grid's edge (" + ", ".join(f"{key_label(w.split(' = ')[0])} = {w.split(' = ')[1]}"
                                                  for w in where)
            + "): the best may lie beyond it; extend the grid " + " and ".join(
                f"{s} {key_label(w.split(' = ')[0])} = {w.split(' = ')[1]}" for s, w in zip(sides, where)))


def _headline(best, groups, summary, levels, grid_keys, meta, cfg, how, spec) -> str:
    """The best setting per scenario with its interval, whether it is distinguishable from the
    others, whether it sits on the grid's edge; then where the observer breaks. `summary`: one row
    per grid point; `levels`: the rows the best settings were chosen from (per noise level)."""
    design = [k for k in grid_keys if k not in groups]
    parts = []
    for _, r in best.head(4).iterrows():
        where = (", ".join(f"{key_label(g)} ≈ {fmt(r[g])}" for g in groups) + ": ") if groups else ""
        ok = "" if r["meets_limit"] or not design else " (none meets the chatter limit: the smoothest)"
        if "converged" in r and not bool(r["converged"]):
            ok += " — not converged at dt/2: integrator-limited"
        parts.append(f"{where}{_setting(r, design) + ' ' if design else ''}(median rms_error {_interval(r, 'rms_error_p50')}, chatter_tv "
                     f"{fmt(r['chatter_tv_p50'])} /s){ok}{_tie_text(r, levels, design)}{_edge_text(r)}")
    more = f"; {len(best) - 4} more levels in the table" if len(best) > 4 else ""
    conf = f"{100 * spec.confidence:g} %"
    what = ("Best setting" + (" per noise level" if groups else "") if design  # no design dimension: nothing chosen
            else "Per noise level" if groups else "At the study's design")
    text = f"**{what}** (median rms_error with its {conf} interval): " + "; ".join(parts) + more + "."
    breaks = []
    div = summary["diverged_fraction"].fillna(0) > 0
    if div.any():
        rng = [f"{key_label(k)} {fmt(summary.loc[div, k].min())}…{fmt(summary.loc[div, k].max())}"
               for k in design if k in summary]
        breaks.append(f"samples diverge at {int(div.sum())} of {len(summary)} grid points"
                      + (f" ({', '.join(rng)})" if rng else ""))
    r = _point_ratio(summary, meta, cfg)
    name, lim, step = _stepping(cfg)
    if r is not None and lim is not None and (r > lim).any():
        breaks.append(f"{int((r > lim).sum())} of {len(summary)} grid points are past the `{name}` stability "
                      f"limit {'Ts' if step == 'observer.sample_period' else 'dt'}·ρ₁m₁/δ₃ = {lim:.3g}, where the "
                      "reconstruction is an integrator artefact")
    g2, split = meta.get("gamma2"), _gamma2_split(summary, meta.get("gamma2"))
    if split:
        breaks.append(f"below ρ₁ = γ₂ = {g2:g} the median rms_error is {fmt(split[0])} against {fmt(split[1])} above")
    if breaks:
        text += " **Where it breaks**: " + "; ".join(breaks) + "."
    else:
        text += " No grid point diverges or crosses a stability limit."
    return text


def _convergence_confidence(summary, spec) -> str:
    """"; at 95 % confidence at most 4.6 % of …": the Clopper–Pearson bound on the share of the study's
    samples that are not converged, from the rerun samples that are (where the summary says)."""
    if "converged_samples" not in summary:
        return ""
    from smojax.study.statistics import clopper_pearson

    k, n = int(summary["converged_samples"].sum()), int(summary["convergence_samples"].sum())
    if n == 0:
        return ""
    _, hi = clopper_pearson(n - k, n, spec.confidence)
    return (f"; {k} of the {n} rerun samples are, so at {100 * spec.confidence:g} % confidence at most "
            f"{100 * float(hi):.2g} % of the study's samples are not (Clopper–Pearson)")


def _convergence_headline(summary, meta, cfg, tol, spec) -> str:
    """How many grid points are converged, and what that means for the others."""
    conv = summary[sweep_convergence.VERDICT].astype(bool)
    n, k = len(conv), int(conv.sum())
    rec = meta.get("convergence") if isinstance(meta.get("convergence"), dict) else {}
    per = rec.get("per_point")
    how = (f"every checked metric of the {per} sample{'s' if per != 1 else ''} per grid point rerun at dt/2 changes "
           f"by less than {100 * tol:g} %" if per else f"every checked metric changes by less than {100 * tol:g} % "
           "at dt/2")
    fl = rec.get("floor")
    if fl:
        how += f", or by less than {fl:g} in its own unit"
    how += _convergence_confidence(summary, spec)
    if k == n:
        return (f"**Convergence**: all {n} grid points are converged ({how}): the numbers are the observer's, "
                "not the integrator's.")
    what = (f"none of the {n} grid points is converged" if k == 0
            else f"{k} of {n} grid points {'is' if k == 1 else 'are'} converged")
    return (f"**Convergence**: {what} ({how}); the other {n - k} {'is' if n - k == 1 else 'are'} "
            "integrator-limited (hatched in the maps): there the numbers are the integrator's, not the "
            "observer's; use a smaller dt" + _implicit_advice(meta, cfg) + ".")


def _convergence_section(doc, summary, grid_keys, meta, tol, max_rows=30):
    """The verdict per grid point: each checked metric's largest relative change at dt/2."""
    from smojax.study.convergence import CHECKED

    rec = meta.get("convergence") if isinstance(meta.get("convergence"), dict) else {}
    doc.h(3, "Convergence check")
    t = summary[[*grid_keys, "convergence_samples", *(m + "_change" for m in CHECKED),
                 *(m + "_change_quarter" for m in CHECKED), sweep_convergence.VERDICT]].copy()
    worst_q = t[[m + "_change_quarter" for m in CHECKED]].max(axis=1)
    t = t.drop(columns=[m + "_change_quarter" for m in CHECKED])
    t["worst dt/2 → dt/4"] = worst_q
    if "median_confidence" in summary:  # the sign test's confidence that the median change is below the tolerance
        t["P(median < tol)"] = summary["median_confidence"].map(lambda v: "–" if not np.isfinite(v) else f"{100 * v:.3g} %")
    shown, more = t, ""
    if len(t) > max_rows:  # the integrator-limited ones first, worst change first
        worst = t[[m + "_change" for m in CHECKED]].max(axis=1).fillna(np.inf)
        order = np.lexsort((-worst.to_numpy(), t[sweep_convergence.VERDICT].to_numpy()))
        shown = t.iloc[order[:max_rows]]
        more = f" The {max_rows} least converged of {len(t)} grid points are shown; all are in summary.csv."
    pct = lambda v: "–" if not np.isfinite(v) else f"{100 * v:.3g} %"  # noqa: E731
    for c in [m + "_change" for m in CHECKED] + ["worst dt/2 → dt/4"]:
        shown[c] = shown[c].astype(float).map(pct)
    shown[sweep_convergence.VERDICT] = shown[sweep_convergence.VERDICT].map({True: "yes", False: "**no**"})
    shown = shown.rename(columns={"convergence_samples": "rerun", **{m + "_change": m for m in CHECKED},
                                  **{k: key_label(k) for k in grid_keys}})
    steps = rec.get("steps") or []
    doc.table(shown, "Each grid point's checked metrics rerun at dt/2"
              + (f" (dt = {', '.join(fmt(v) for v in steps)} s"
                 + ("; a swept dt is divided alike" if "solver.dt" in grid_keys else "") + ")" if steps else "")
              + ": the largest relative change |m(dt) − m(dt/2)| / |m(dt/2)| over the grid point's rerun samples "
              f"(the same samples, draws and noise, only the step refined), converged when every one is below "
              f"{100 * tol:g} %; the worst change from dt/2 to dt/4 beside it. A sample that diverges at one step "
              "and not the other changes by ∞."
              + (" P(median < tol): the sign test's confidence that the grid point's median change is below the "
                 "tolerance, from how many of its rerun samples are (one of one: 50 %; five of five: 96.9 %)."
                 if "median_confidence" in summary else "")
              + " Per-sample values in convergence.parquet." + more)


def _conditions(meta, cfg):
    """What `sweep_plots.draw_conditions` draws on a map: γ₂, m₁, the base dt, ρ₁, δ₃, the limit."""
    return dict(gamma2=meta.get("gamma2"), m1=meta.get("m1"),
                dt=_base_step(meta, cfg),
                rho1=config_value(cfg, "observer.rho1"), delta3=config_value(cfg, "observer.delta3"),
                limit=_stepping(cfg)[1], scheme=_stepper(cfg), law=_law(cfg))


def _base_step(meta, cfg):
    """The observer's own step: Ts of a sampled observer, else the largest step of the plant's grid."""
    if _stepping(cfg)[2] == "observer.sample_period":
        return config_value(cfg, "observer.sample_period")
    return meta.get("observer_step", meta.get("dt", config_value(cfg, "solver.dt")))


def _law(cfg):
    """The study's injection law (the schema's default where an old or partial config.toml has none); a
    name that is not registered is a ConfigError naming those that are."""
    return INJECTIONS[config_or_default(cfg, "observer.injection")]


def _implicit_advice(meta, cfg) -> str:
    """" or solver.scheme = …", a registered scheme that solves the study's law implicitly, where its
    scheme does not (`schemes.implicit_alternative`); "" where it does or none can."""
    law = _law(cfg)
    scheme = config_or_default(cfg, "solver.scheme")
    if SCHEMES[scheme].implicit_for(law):
        return ""
    alt = implicit_alternative(scheme, law)
    return "" if alt is None else f" or solver.scheme = \"{alt}\""


def _stepping(cfg) -> tuple[str, float | None, str]:
    """(what steps the observer, the stability limit of |λ|·step of its boundary-layer mode or None,
    the config key of its step), from the config (`Experiment.observer_stepping`'s rule): a sampled
    observer's discretisation at Ts, else the scheme at dt under the study's law. A meta.json
    written by an older smojax may record another stepping's limit; the config says which applies."""
    if config_or_default(cfg, "observer.implementation") == "sampled":
        from smojax.dynamics.sampled import DISCRETISATIONS

        disc = DISCRETISATIONS[config_or_default(cfg, "observer.discretisation")]
        return f"sampled {disc.name}", disc.stability_limit, "observer.sample_period"
    scheme = config_or_default(cfg, "solver.scheme")
    return scheme, SCHEMES[scheme].stability_limit(_law(cfg)), "solver.dt"


def _stepper(cfg) -> str:
    """What steps the observer: its scheme, or a sampled observer's discretisation."""
    return _stepping(cfg)[0]


def _point_ratio(summary, meta, cfg):
    """step·ρ₁m₁/δ₃ at each row of summary (`schemes.boundary_layer_ratio`; the step: dt, or Ts of
    a sampled observer); None if unknown."""
    c = _conditions(meta, cfg)
    get = lambda k, base: summary[k].to_numpy(float) if k in summary else base  # noqa: E731
    step = _stepping(cfg)[2]
    dt, rho1, d3 = get(step, c["dt"]), get("observer.rho1", c["rho1"]), get("observer.delta3", c["delta3"])
    if c["m1"] is None or any(v is None for v in (dt, rho1, d3)):
        return None
    r = boundary_layer_ratio(np.asarray(dt, float), c["m1"], np.asarray(rho1, float), np.asarray(d3, float), c["law"])
    return np.broadcast_to(r, (len(summary),))


def _noise_levels(summary, samples, grid_keys, spec: Statistics):
    """(summary with one row per grid point and noise level, grouping keys, how the levels were made)."""
    groups = scenario_keys(grid_keys)
    if groups or samples is None:
        return summary, groups, ""
    binned = binned_summary(samples, summary[["grid_point", *grid_keys]], spec=spec)
    if binned is None:
        return summary, groups, ""
    if sweep_convergence.VERDICT in summary:  # the noise levels of a grid point share its verdict
        binned = binned.merge(summary[["grid_point", sweep_convergence.VERDICT]], on="grid_point", how="left")
    return binned, ["noise.amplitude"], ("the noise amplitude is drawn per sample, so the samples are split "
                                         "into three equally populated noise levels (range in the table)")


def _sweep_findings(doc, summary, noise_levels, grid_keys, meta, cfg, chatter_limit, path, spec):
    """The best-setting table and the findings in sentences into `doc`; returns (the chatter limit
    used, the headline). noise_levels: `_noise_levels`."""
    levels, groups, how = noise_levels
    given = chatter_limit is not None
    if not given:
        chatter_limit = default_chatter_limit(levels)
    best = best_settings(levels, grid_keys, chatter_limit, groups=groups)
    best.to_csv(path / "best_settings.csv", index=False)
    per = ("per " + ", ".join(f"`{g}`" for g in groups)) if groups else "over the whole grid"
    if how:
        per += f" ({how})"
    doc.table(_shown(best), f"Best setting {per}: lowest median rms_error among the grid points whose median "
                    f"chatter_tv ≤ {chatter_limit:.3g} /s"
                    + ("" if given else " (no limit was given: the median of the median chatter_tv over the "
                                        "table's rows, so the choice is among the smoother half; "
                                        "`smojax report DIR --chatter-limit X` sets one)")
                    + " and with no diverged sample"
                    + ("" if best["meets_limit"].all() else
                       "; where meets limit is False none qualifies and the lowest-chatter point is shown")
                    + ". fault TV is the median total variation per second of the fault f_a itself over the "
                      "window, the scale to read chatter_tv against (chatter/fault: their ratio)."
                    + (f" In brackets: the {100 * spec.confidence:g} % interval of each statistic (order statistics of "
                       "the samples: distribution-free; ∞ where the interval runs past the largest sample). sure: "
                       "yes where the winner's interval of the median rms_error overlaps no other qualifying "
                       "setting's, else how many settings it ties with (their intervals overlap: the data do not "
                       "tell them apart). edge: the winner takes the grid's lowest or highest value there, so the "
                       "best may lie beyond the grid." if "ties" in best else "")
                    + " All columns in best_settings.csv.")
    facts = []
    n = len(summary)
    have = summary["n_samples"] > 0 if "n_samples" in summary else pd.Series(True, index=summary.index)
    n_have = int(have.sum())
    n_all = meta.get("n_grid_points")
    if isinstance(n_all, int) and n_have < n_all:
        facts.append(f"Only {n_have} of the {n_all} grid points have results so far (the others are grey in "
                     "the maps).")
    div = summary["diverged_fraction"].fillna(0)
    facts.append(f"{int((div > 0).sum())} of {n_have} grid points with results have diverged samples"
                 + (f" (worst: {div.max():.0%})." if (div > 0).any() else "."))
    fin = summary[np.isfinite(summary["rms_error_p50"])]
    if len(fin):
        b = fin.loc[fin["rms_error_p50"].idxmin()]
        w = fin.loc[fin["rms_error_p50"].idxmax()]
        where = lambda r: ", ".join(f"{k} = {fmt(r[k])}" for k in grid_keys)  # noqa: E731
        facts.append(f"Median rms_error ranges from {fmt(b['rms_error_p50'])} ({where(b)}) to "
                     f"{fmt(w['rms_error_p50'])} ({where(w)}).")
    g2, split = meta.get("gamma2"), _gamma2_split(summary, meta.get("gamma2"))
    if split:
        facts.append(f"Where ρ₁ ≤ γ₂ = {g2:g} (sufficient condition violated) the median rms_error is "
                     f"{fmt(split[0])} (median over {split[2]} points), against {fmt(split[1])} where ρ₁ > γ₂.")
    r = _point_ratio(summary, meta, cfg)
    name, lim, step = _stepping(cfg)
    h = "Ts" if step == "observer.sample_period" else "dt"
    if r is not None and lim is None:
        facts.append(f"The observer's update (`{name}`) solves the injection implicitly: it has no stability limit "
                     f"on the boundary-layer mode ({h}·ρ₁m₁/δ₃ = {fmt(np.nanmin(r))} … {fmt(np.nanmax(r))} over the "
                     "grid binds nothing).")
    elif r is not None:
        past = r > lim
        msg = (f"{int(past.sum())} of {n} grid points are past the stability limit {h}·ρ₁m₁/δ₃ = {lim:g} of "
               f"`{name}`")
        if past.any() and (~past).any():
            msg += (f"; median chatter_tv there {fmt(summary.loc[past, 'chatter_tv_p50'].median())} /s against "
                    f"{fmt(summary.loc[~past, 'chatter_tv_p50'].median())} /s inside")
        facts.append(msg + ".")
    if "fault_tv_p50" in summary and np.isfinite(summary["fault_tv_p50"]).any():
        ftv = float(np.nanmedian(summary["fault_tv_p50"]))
        lo, hi = np.nanmin(summary["chatter_tv_p50"]), np.nanmax(summary["chatter_tv_p50"])
        facts.append(f"The fault itself varies by a median {fmt(ftv)} per second over the window (fault_tv); "
                     f"median chatter_tv is {fmt(lo)}…{fmt(hi)} /s over the grid"
                     + (f", i.e. {fmt(lo / ftv)}…{fmt(hi / ftv)} times the fault's own variation." if ftv > 0 else
                        " (a fault constant over the window has no variation to compare with)."))
    if "n_samples" in summary and "n_per_point" in meta:
        short = summary["n_samples"] < meta["n_per_point"]
        if short.any():
            facts.append(f"{int(short.sum())} grid points have fewer than {meta['n_per_point']} samples so far.")
    facts += _failure_facts(summary, best, spec, meta)
    doc.items(facts)
    return chatter_limit, _headline(best, groups, summary, levels, grid_keys, meta, cfg, how, spec)


def sensitivity_table(f: Folder, samples, grid_keys, spec: Statistics) -> pd.DataFrame | None:
    """The Sobol indices of a sensitivity study's folder: sensitivity.csv, or computed from the sample
    rows where it is missing or unreadable (`study.sensitivity.indices`). None for another study."""
    if spec.sensitivity is None:
        return None
    try:
        t = pd.read_csv(f.path / sensitivity.TABLE)
        if {"grid_point", "metric", "factor", *sensitivity.COLUMNS} <= set(t.columns):
            return t
    except (OSError, ValueError):
        pass
    if samples is None or not isinstance(f.meta.get("random"), dict):
        f.notes.append(f"{sensitivity.TABLE} is missing and there are no sample rows: no Sobol indices to show.")
        return None
    return sensitivity.indices(samples, list(f.meta["random"]), spec.sensitivity, spec.confidence, grid_keys)


def _sensitivity(f: Folder, samples, summary, grid_keys, spec: Statistics, dpi):
    """(the headline's sentence, the bar chart's (file, caption)) of a sensitivity study; None otherwise."""
    t = sensitivity_table(f, samples, grid_keys, spec)
    if t is None or t.empty:
        return None
    gps = sorted(t["grid_point"].unique())
    if len(gps) > 4:  # at the grid point of the lowest median rms_error
        fin = summary[np.isfinite(summary["rms_error_p50"])]
        gps = [int(fin.loc[fin["rms_error_p50"].idxmin(), "grid_point"])] if len(fin) else gps[:1]
    row = lambda g: summary[summary["grid_point"] == g].iloc[0]  # noqa: E731
    where = lambda g: _setting(row(g), grid_keys) if grid_keys else ""  # noqa: E731
    metrics = [m for m in ("rms_error", "chatter_tv", "max_error", "state_rms_error", "reach_time", "fault_tv")
               if m in set(t["metric"])]
    fig = sweep_plots.sobol_figure(t, metrics, gps, point_label=where, confidence=spec.confidence)
    save_png(fig, f.path / "sensitivity.png", dpi=dpi)
    conf = f"{100 * spec.confidence:g} %"
    said = []
    for m in ("rms_error", "chatter_tv"):
        part = t[(t["metric"] == m) & (t["grid_point"] == gps[0])].sort_values("ST", ascending=False)
        if part.empty or not np.isfinite(part["ST"]).any():
            continue
        said.append(f"{m}: " + ", ".join(f"`{r['factor']}` {_interval(r, 'ST')}" for _, r in part.head(3).iterrows()))
    n = int(t["n"].iloc[0])
    spot = (f" at {where(gps[0])}" if grid_keys and len(gps) == 1 else "")
    text = (f"**What drives the error**{spot} (total Sobol index ST with its {conf} bootstrap interval, largest "
            "first): " + "; ".join(said) + "." if said else
            "**What drives the error**: no Sobol index could be computed (a metric is not finite at some sample).")
    caption = (f"First-order (S1, solid) and total (ST, hatched) Sobol indices of each random dimension, per metric, "
               f"from Saltelli's scheme ({n} samples per grid point: N = {spec.sensitivity.n} base rows × (D + 2)), "
               f"with {conf} bootstrap intervals ({spec.sensitivity.bootstrap} resamples). S1: the share of the "
               "metric's variance the factor explains alone; ST: with all its interactions. Indices lie in [0, 1]: an "
               "estimate below 0 at small N is sampling error around a small index (its interval says how small). "
               + (f"At {where(gps[0])}; every grid point's indices are in sensitivity.csv." if len(gps) == 1 and grid_keys
                  else "All indices in sensitivity.csv."))
    return text, ("sensitivity.png", caption)


def _failure_facts(summary, best, spec, meta) -> list[str]:
    """A sentence per `sweep.limits` entry: the failure probability over the grid, with its interval
    at the best setting, and the samples a `sweep.target_halfwidth` interval would need."""
    out = []
    conf = f"{100 * spec.confidence:g} %"
    for m, limit in spec.limits:
        col = f"p_exceed_{m}"
        if col not in summary or not np.isfinite(summary[col]).any():
            continue
        p = summary[col]
        text = (f"P({m} > {limit:g}) is {fmt(p.min())} … {fmt(p.max())} over the grid points; {int((p == 0).sum())} "
                f"of {len(summary)} have no failing sample (each with n = {int(summary['n_samples'].median())} "
                f"samples, their {conf} interval still reaches {fmt(summary.loc[p == 0, col + '_hi'].max())})"
                if (p == 0).any() else
                f"P({m} > {limit:g}) is {fmt(p.min())} … {fmt(p.max())} over the grid points")
        if len(best) and "grid_point" in best:
            row = summary[summary["grid_point"] == best["grid_point"].iloc[0]]
            if len(row):
                r = row.iloc[0]
                text += f"; at the best setting of the table's first row {_interval(r, col)}"
        need = f"{col}_n_needed"
        if spec.target_halfwidth is not None and need in summary:
            from smojax.study.statistics import samples_for_halfwidth

            worst = int(samples_for_halfwidth(0.5, spec.target_halfwidth, spec.confidence))
            text += (f". An interval of ±{spec.target_halfwidth:g} at {conf} needs up to "
                     f"{int(np.nanmax(summary[need]))} samples per grid point at the proportions observed "
                     f"({worst} at worst, p = 0.5); the study has {meta.get('n_per_point', 'not recorded')}")
        out.append(text + ".")
    return out


def _sweep_figures(doc, summary, samples, noise_levels, grid_keys, scales, meta, cfg, chatter_limit, path, dpi,
                   tol, spec):
    cond = _conditions(meta, cfg)
    verdict = sweep_convergence.VERDICT if sweep_convergence.VERDICT in summary else None
    hatch = dict(converged=verdict, tolerance=tol)
    hatched = (f" Cells hatched /// over their whole area: integrator-limited grid points, measured by the "
               f"convergence check (a checked metric changes by {100 * tol:g} % or more at dt/2)." if verdict else "")
    grid = meta.get("grid") if isinstance(meta.get("grid"), dict) else None
    figures = []  # (file, its job: drawn by the report's workers where they run, caption of its notes)
    if not grid_keys:
        doc.p("The study has no grid dimension: no maps are drawn.")
    else:
        x = grid_keys[0]
        y = grid_keys[1] if len(grid_keys) > 1 else None
        facet = grid_keys[2] if len(grid_keys) > 2 else None
        extra = grid_keys[3:]
        agg = (" Cells are medians over " + ", ".join(f"`{k}`" for k in extra) + ".") if extra else ""
        maps = summary
        if facet is None:  # a noise amplitude drawn per sample: one panel per noise level, not pooled
            levels_, groups_, how_ = noise_levels
            if how_:
                maps, facet = levels_, groups_[0]
                agg += f" One panel per noise level ({how_}; the panel shows the level's median)."
        for value, fname, what in (("rms_error_p50", "heatmap_rms_error.png", "median rms_error"),
                                   ("chatter_tv_p50", "heatmap_chatter_tv.png", "median chatter_tv")):
            job = pool.submit(sweep_plots.heatmap_png, path / fname, dpi,
                              f"{what} over {key_label(x)}" + (f" × {key_label(y)}" if y else ""), maps, x, y, value,
                              facet=facet, scales=scales, conditions=cond, grid=grid, **hatch)
            figures.append((fname, job, lambda notes, what=what: (
                f"{what.capitalize()} over the two leading grid dimensions `{x}`"
                + (f" × `{y}`" if y else "") + (f", one panel per `{facet}`" if facet else "")
                + ". Grey: no finite value (all samples diverged or not simulated)." + agg + hatched + " "
                + " ".join(notes))))
        from matplotlib.colors import Normalize

        job = pool.submit(sweep_plots.heatmap_png, path / "diverged_fraction.png", dpi, "fraction of samples diverged",
                          maps, x, y, "diverged_fraction", facet=facet, scales=scales, conditions=cond,
                          norm=Normalize(0, 1), cmap="Reds", grid=grid, **hatch)
        figures.append(("diverged_fraction.png", job, lambda notes: (
            "Fraction of the samples of each grid point that diverged (a non-finite value or a state beyond the "
            "bound); its Wilson interval is p_diverged_lo, _hi in summary.csv." + agg + hatched + " "
            + " ".join(notes))))
        for m, limit in spec.limits:
            col = f"p_exceed_{m}"
            if col not in maps:
                continue
            fname = f"{col}.png"
            job = pool.submit(sweep_plots.heatmap_png, path / fname, dpi, f"P({m} > {limit:g})", maps, x, y, col,
                              facet=facet, scales=scales, conditions=cond, norm=Normalize(0, 1), cmap="Reds",
                              grid=grid, **hatch)
            figures.append((fname, job, lambda notes, m=m, limit=limit, col=col: (
                f"Failure probability P({m} > {limit:g}) at each grid point: the share of its samples "
                f"whose {m} exceeds the limit `sweep.limits.{m}` (a diverged sample exceeds). Its "
                f"{100 * spec.confidence:g} % Wilson interval is {col}_lo, _hi in summary.csv."
                + agg + hatched + " " + " ".join(notes))))

        xd = "observer.delta3" if "observer.delta3" in grid_keys else x
        group = "noise.amplitude" if "noise.amplitude" in grid_keys and xd != "noise.amplitude" else None
        levels, how = summary, ""
        if group is None:
            levels, groups_, how = noise_levels
            group = groups_[0] if groups_ and groups_[0] != xd else None
        part, fixed = _fix_other_dims(levels, grid_keys, (xd, group), cfg)
        job = pool.submit(sweep_plots.figure_png, path / "error_vs_delta3.png", dpi, sweep_plots.error_vs, part, xd,
                          "rms_error", group=group, scales=scales, approx=bool(how))
        figures.append(("error_vs_delta3.png", job, lambda _, xd=xd, group=group, how=how, fixed=fixed: (
            f"Median rms_error against `{xd}`" + (f" for each noise level `{group}`" if group else "")
            + (f" ({how})" if how else "") + ", shaded p5–p95 over the samples" + (f"; {fixed}" if fixed else "")
            + ".")))

    levels, groups, how = noise_levels
    group = groups[0] if groups else None
    design = [k for k in grid_keys if k not in groups]
    job = pool.submit(sweep_plots.figure_png, path / "tradeoff.png", dpi, sweep_plots.tradeoff, levels, group=group,
                      colour_by=(design[0] if design and group is None else None), chatter_limit=chatter_limit,
                      approx=bool(how))
    figures.append(("tradeoff.png", job, lambda _: (
        "Precision against chattering: each grid point is one marker (median chatter_tv, median rms_error)"
        + (" per noise level" if how else "") + "; the line is the Pareto front (no grid point is better in both)"
        + (f", one per `{group}`" if group else "") + (f" ({how})" if how else "")
        + f"; dashed: the chatter limit {chatter_limit:.3g} /s of the best-setting table"
        + (f"; other scenario dimensions {groups[1:]} are pooled" if len(groups) > 1 else "") + ".")))
    if samples is not None and "rms_error" in samples and np.isfinite(samples["rms_error"]).any():
        job = pool.submit(sweep_plots.figure_png, path / "rms_error_histogram.png", dpi, sweep_plots.histogram,
                          samples[["rms_error"]])
        figures.append(("rms_error_histogram.png", job, lambda _: (
            "Distribution of rms_error over all samples (diverged samples excluded), log-spaced bins.")))
    for fname, job, caption in figures:  # in the order submitted
        doc.fig(fname, caption(job.result()))


def _fix_other_dims(summary, grid_keys, keep, cfg):
    """Rows of summary with every grid dimension not in `keep` fixed at its grid value nearest the
    config's base value (the middle value when the config has none); returns (rows, sentence)."""
    part, said = summary, []
    for k in grid_keys:
        if k in keep:
            continue
        vals = np.sort(part[k].dropna().unique())
        if len(vals) == 0:
            continue
        base = config_value(cfg, k)
        try:
            v = vals[np.argmin(np.abs(vals - float(base)))] if base is not None else vals[len(vals) // 2]
        except (TypeError, ValueError):
            v = vals[len(vals) // 2]
        part = part[part[k] == v]
        said.append(f"{k} = {fmt(v)}")
    return part, ("at " + ", ".join(said)) if said else ""


def _gamma2_split(summary, g2):
    """(median rms_error where ρ₁ ≤ γ₂, where ρ₁ > γ₂, points below) when the grid spans ρ₁ = γ₂, else None."""
    if g2 is None or "observer.rho1" not in summary:
        return None
    lo, hi = summary[summary["observer.rho1"] <= g2], summary[summary["observer.rho1"] > g2]
    if not (len(lo) and len(hi)):
        return None
    return lo["rms_error_p50"].median(), hi["rms_error_p50"].median(), len(lo)
