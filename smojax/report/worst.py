"""The report of a worst-case folder (`smojax worst`, smojax/study/worst.py), drawn from its
worst.json and worst.parquet: the worst case found and the random search's beside it at the same
budget, the worst case's convergence at dt/2, where it sits against the paper's bounds ((4.12),
(4.13), |f_a| against ρ₁), the random search's distribution with the worst case marked, and the
worst objective found against the simulations spent. The worst case's own run report is in worst/."""
from __future__ import annotations

import json

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from smojax.report.doc import Doc  # noqa: E402
from smojax.report.folder import Folder, describe_system, study_name  # noqa: E402
from smojax.report.plots import save_png  # noqa: E402
from smojax.study.analysis import fmt  # noqa: E402

WORST_FIGURES = ("worst_random_distribution.png", "worst_progress.png")


def _tables(f: Folder) -> tuple[dict, pd.DataFrame]:
    try:
        res = json.loads((f.path / "worst.json").read_text())
        rows = pd.read_parquet(f.path / "worst.parquet")
    except (OSError, ValueError) as exc:
        raise ValueError(f"{f.path} is a worst-case folder whose worst.json or worst.parquet cannot be read ({exc}); "
                         "its report is left as it was. Run `smojax worst` again to rebuild the folder") from None
    if not isinstance(res, dict) or not {"worst", "random_search", "metric"} <= set(res):
        raise ValueError(f"{f.path}/worst.json is not the result of `smojax worst`; its report is left as it was")
    return res, rows


def label(metric) -> str:
    return f"`{metric}`" if isinstance(metric, str) else " + ".join(f"{fmt(w)} × `{k}`" for k, w in metric.items())


def _value(x) -> float:
    return np.nan if x is None else float(x)


def _distribution(rows: pd.DataFrame, res: dict):
    fig, ax = plt.subplots(figsize=(5.6, 3.2))
    rnd = rows.loc[rows["method"] == "random", "objective"].to_numpy(float)
    ax.hist(rnd[np.isfinite(rnd)], bins=40, color="0.6", label=f"random search ({len(rnd)} draws)")
    for what, x, c in (("worst found", res["worst"]["objective"], "crimson"),
                       ("random search's worst", res["random_search"]["worst"]["objective"], "k"),
                       ("nominal", res["nominal"]["objective"], "tab:blue")):
        if x is not None:
            ax.axvline(x, color=c, lw=1.5, ls="-" if c == "crimson" else "--", label=f"{what} {fmt(x)}")
    ax.set(xlabel="objective (" + (res["metric"] if isinstance(res["metric"], str) else "weighted sum") + ")",
           ylabel="draws")
    ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def _progress(rows: pd.DataFrame, res: dict):
    """The worst objective found against the simulations spent, for both searches."""
    fig, ax = plt.subplots(figsize=(5.6, 3.2))
    for method, g in rows.groupby("method", sort=False):
        g = g.sort_values("simulations", kind="stable")
        j = g["objective"].to_numpy(float)
        ax.plot(g["simulations"], np.fmax.accumulate(np.where(np.isnan(j), -np.inf, j)), lw=1.4,
                label="random search" if method == "random" else f"{method} search")
    ax.set(xlabel="simulations spent (a gradient: its time in forward simulations)", ylabel="worst objective so far")
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def _bounds_lines(b: dict) -> list[str]:
    out = [f"**{k}**: {v['status']} ({v['detail']})" for k, v in b.items() if k.startswith("(4.1")]
    if "max_abs_fault" in b:
        out.append(f"**max |f_a| on the trace** = {fmt(b['max_abs_fault'])} against ρ₁ = {fmt(b['rho1'])}: "
                   + ("exceeds ρ₁ (no sliding mode can follow it)" if b["fault_exceeds_rho1"] else "below ρ₁"))
    return out


def worst_report(f: Folder, dpi: int, chatter_limit: float | None = None) -> tuple[Doc, str]:
    """The document of a worst-case folder and its title; draws its figures into the folder."""
    from smojax.study.convergence import implementation, verdict

    res, rows = _tables(f)
    doc = Doc()
    w, r, nom = res["worst"], res["random_search"]["worst"], res["nominal"]
    doc.h(1, f"Worst case {study_name(f)}")
    ratio = _value(w["objective"]) / _value(nom["objective"]) if nom["objective"] else np.nan
    doc.answer(f"**Worst case found**: {label(res['metric'])} = {fmt(w['objective'])}"
               + (" (the run diverged)" if w.get("diverged") else "")
               + f", {fmt(ratio)} × the nominal case's {fmt(nom['objective'])}, by {res['method']} search in "
               f"{fmt(res['simulations'])} simulations; the random search of the same budget "
               f"({fmt(res['random_search']['simulations'])} draws) found {fmt(r['objective'])}.")
    conv = res.get("convergence")
    if conv:
        doc.p("**At dt/2** the worst case's metrics change by "
              + ", ".join(f"{k} {100 * conv[k]:.2g} %" for k in conv["values"])
              + (" (below 10 %: a worst case of the observer, not of the step)." if conv["converged"] else
                 " — NOT converged: this worst case is partly the integrator's."))
    doc.p(implementation(f.cfg) + " " + verdict(conv))
    doc.h(2, "The worst case")
    keys = list(res["uncertainty"])
    table = pd.DataFrame([{"key": k, "low": u["low"], "high": u["high"], "nominal": u["nominal"],
                           f"worst ({res['method']})": w["values"][k], "worst (random)": r["values"][k]}
                          for k, u in res["uncertainty"].items()])
    doc.table(table, "The uncertainty box (the support of each [sweep.random] distribution; a relative key as the "
                     "factor on the config's value) and where each search's worst case lies in it.")
    mt = pd.DataFrame([{"case": name, **{k: _value(v) for k, v in m.items()}}
                       for name, m in ((f"worst ({res['method']})", w["metrics"]), ("worst (random)", r["metrics"]),
                                       ("nominal", nom["metrics"]))])
    doc.table(mt, "Metrics of each case.")
    doc.p("The worst case as a run, with its trace, figures and convergence check: [worst/report.html]"
          "(worst/report.html); `smojax run worst/config.toml` reproduces it (its `seed` draws the noise "
          "sequence the search found).")
    b = res.get("bounds") or {}
    if b:
        doc.h(2, "Against the paper's bounds")
        doc.p("At the worst case:")
        doc.items(_bounds_lines(b["worst"]))
        doc.p("At the nominal case:")
        doc.items(_bounds_lines(b["nominal"]))
    doc.h(2, "The searches")
    for name in WORST_FIGURES:
        (f.path / name).unlink(missing_ok=True)
    save_png(_distribution(rows, res), f.path / WORST_FIGURES[0], dpi=dpi)
    doc.fig(WORST_FIGURES[0], "The objective over the random search's draws, with the worst case found (red), the "
                              "random search's worst and the nominal case marked.")
    save_png(_progress(rows, res), f.path / WORST_FIGURES[1], dpi=dpi)
    doc.fig(WORST_FIGURES[1], "The worst objective found against the simulations spent.")
    doc.items(describe_system(f.cfg) + [
        f"**Search**: {res['method']}, {res['starts']} starts at once, {res['restarts']} restart round(s), budget "
        f"{res['budget']} simulations, seed {res['seed']}"
        + (f"; a gradient evaluation cost {fmt(res['gradient_cost'])} forward simulations (measured)"
           if res.get("gradient_cost") else ""),
        f"**Timings**: search {fmt(res['search_seconds'])} s, random search {fmt(res['random_search']['seconds'])} s, "
        f"compilation {fmt(res['compile_seconds'])} s",
        f"**Searched keys**: {', '.join(f'`{k}`' for k in keys)}"])
    return doc, f"Worst case {study_name(f)}"
