"""The report of a tune folder (`smojax tune`, smojax/study/tune.py), drawn from its tune.json and
tune.parquet: the descent, the path over the map of the first two parameters, the runs from each
start, the comparison with the map's best point, and the tuned observer as a TOML block."""
from __future__ import annotations

import json

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from matplotlib.colors import LogNorm  # noqa: E402

from smojax.config import to_toml  # noqa: E402
from smojax.config.study import _ELEMENT  # noqa: E402
from smojax.study.analysis import fmt  # noqa: E402
from smojax.report.plots import save_png  # noqa: E402
from smojax.report.doc import Doc  # noqa: E402
from smojax.report.folder import Folder, config_value, describe_system, study_name  # noqa: E402
from smojax.report.sweep_plots import key_label  # noqa: E402

TUNE_FIGURES = ("tune_descent.png", "tune_path.png")


def _descent(path: pd.DataFrame, objective: str):
    fig, ax = plt.subplots(figsize=(5.6, 3.2))
    for r, p in path.groupby("run"):
        line, = ax.plot(p["step"], p["validation_objective"], lw=1.3, label=f"run {r} validation")
        ax.plot(p["step"], p["train_objective"], lw=0.9, ls="--", color=line.get_color(), label=f"run {r} training")
    ax.set(xlabel="optimiser step", ylabel=f"objective (mean {objective} + chatter terms)")
    ax.set_yscale("log")
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    return fig


MAX_DECADES = 60  # a log axis over more decades is drawn as log10 on a linear one: matplotlib's locators overflow


def _on_axis(values, log: bool, all_values) -> tuple[np.ndarray, str]:
    """`values` as the figure's axis shows them, and the axis: "log", "linear", or "log10" (the
    exponent on a linear axis) where `all_values` span more than MAX_DECADES or are not all > 0."""
    v, every = np.asarray(values, float), np.asarray(all_values, float)
    every = every[np.isfinite(every)]
    if not log:
        return v, "linear"
    if every.size and every.min() > 0 and np.log10(every.max()) - np.log10(every.min()) <= MAX_DECADES:
        return v, "log"
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.log10(v), "log10"


def _path_on_map(grid: dict, path: pd.DataFrame, keys: list[str], logs: list[bool]):
    fig, ax = plt.subplots(figsize=(5.6, 4.2))
    X0, Y0 = (np.asarray(a, float) for a in grid["axes"])
    spans = [np.concatenate([X0, path[keys[0]].to_numpy(float)]), np.concatenate([Y0, path[keys[1]].to_numpy(float)])]
    (X, xs), (Y, ys) = _on_axis(X0, logs[0], spans[0]), _on_axis(Y0, logs[1], spans[1])
    px = lambda v: _on_axis(v, logs[0], spans[0])[0]  # noqa: E731
    py = lambda v: _on_axis(v, logs[1], spans[1])[0]  # noqa: E731
    J = np.asarray(grid["objective"], float).T
    pos = J[np.isfinite(J) & (J > 0)]
    mesh = ax.pcolormesh(X, Y, J, shading="nearest", cmap="viridis",
                         norm=LogNorm(pos.min(), pos.max()) if pos.size and pos.max() > pos.min() else None)
    fig.colorbar(mesh, ax=ax, label="validation objective")
    for r, p in path.groupby("run"):
        ax.plot(px(p[keys[0]]), py(p[keys[1]]), "-", color="white", lw=1.0)
        ax.plot(px(p[keys[0]].iloc[0]), py(p[keys[1]].iloc[0]), "o", color="white", ms=5)
        ax.plot(px(p[keys[0]].iloc[-1]), py(p[keys[1]].iloc[-1]), "X", color="crimson", ms=8,
                label="tuned" if r == 0 else None)
    s = grid
    ax.plot(px(s[keys[0]]), py(s[keys[1]]), "*", color="orange", ms=12, label="best map point")
    for setter, scale in zip((ax.set_xscale, ax.set_yscale), (xs, ys)):
        if scale == "log":
            setter("log")
    label = lambda k, scale: f"log₁₀ {key_label(k)}" if scale == "log10" else key_label(k)  # noqa: E731
    ax.set(xlabel=label(keys[0], xs), ylabel=label(keys[1], ys), title="descent over the validation map")
    ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    return fig


def _tables(f: Folder) -> tuple[dict, pd.DataFrame]:
    """tune.json and tune.parquet. A tune report cannot be drawn without them: refused (ValueError),
    and the folder's report is left as it was."""
    from smojax.study.tune_state import STATE

    if not (f.path / "tune.json").exists() and (f.path / STATE).is_file():
        raise ValueError(f"{f.path} is a tuning that has not finished (no tune.json yet); finish it with "
                         f"`smojax tune CONFIG --out {f.path} --resume`, which draws its report")
    try:
        res = json.loads((f.path / "tune.json").read_text())
        path = pd.read_parquet(f.path / "tune.parquet")
    except (OSError, ValueError) as exc:  # missing, not JSON, a damaged or truncated parquet file
        raise ValueError(f"{f.path} is a tune folder whose tune.json or tune.parquet cannot be read ({exc}); "
                         "its report is left as it was. Run `smojax tune` again to rebuild the folder") from None
    if not isinstance(res, dict) or not {"runs", "best_run", "params", "tuned"} <= set(res):
        raise ValueError(f"{f.path}/tune.json is not the result of `smojax tune`; its report is left as it was")
    return res, path


def toml_block(tuned: dict, cfg: dict) -> str:
    """The tuned observer as a TOML block to paste into an experiment file (`config.to_toml`), each
    value to 6 significant digits; a vector tuned by element keeps the other elements of the config
    the tuning started from (`cfg`), or, where it has none, lists the tuned elements as comments."""
    observer: dict = {}
    loose = []
    for key, v in tuned.items():
        v = float(f"{v:.6g}")
        m = _ELEMENT.match(key)
        if not m:
            observer[key.split(".", 1)[1]] = v
            continue
        base = config_value(cfg, m["base"])
        if base is None:
            loose.append(f"# {key} = {v!r} (the other elements: the config's)")
            continue
        vec = observer.setdefault(m["base"].split(".", 1)[1], [float(x) for x in np.ravel(base)])
        vec[int(m["idx"])] = v
    return "\n".join([to_toml({"observer": observer}).strip() if observer else "[observer]", *loose])


def _robust_section(doc: Doc, res: dict) -> None:
    """objective = "worst": the robust design against the nominally tuned one, at their typical and
    their held-out worst case."""
    rb = res["robust"]
    d, m = rb["designs"], rb["metric"]
    doc.answer(f"**The design that survives the worst case** ({', '.join(f'`{k}` = {fmt(x)}' for k, x in d['robust']['params'].items())}): "
               f"held-out worst `{m}` {fmt(d['robust']['worst'])} against the nominally tuned design's "
               f"{fmt(d['nominal']['worst'])}; typical {fmt(d['robust']['typical'])} against {fmt(d['nominal']['typical'])}.")
    rows = [{"design": name, **{k: v for k, v in x["params"].items()}, f"typical {m} (mean)": x["typical"],
             "± (sem)": x["typical_sem"], f"held-out worst {m}": x["worst"]} for name, x in d.items()]
    doc.table(pd.DataFrame(rows), f"Each design at its typical case (the mean over the {res['validate']} held-out "
                                  f"samples) and at its worst case found by a fresh search (seed {rb['held_out_seed']}, "
                                  f"{rb['method']}, budget {rb['budget']} simulations). The robust design minimises "
                                  "the largest metric over a growing set of worst cases, one searched per round; the "
                                  "nominal one the mean over the training samples.")
    doc.table(pd.DataFrame([{"round": i, **r["design"], f"worst {m} found": r["worst"]}
                            for i, r in enumerate(rb["rounds"])]),
              "Each round's design and the worst case the search found for it (added to the set).")


def tune_report(f: Folder, dpi: int, chatter_limit: float | None = None) -> tuple[Doc, str]:
    """The document of a tune folder and its title; draws its figures into the folder."""
    from smojax.study.convergence import implementation, verdict

    res, path = _tables(f)
    cfg, out, grid = f.cfg, f.path, res.get("map")
    doc = Doc()
    keys = list(res["params"])
    best = res["runs"][res["best_run"]]
    doc.h(1, f"Tune {study_name(f)}")
    if "robust" in res:
        _robust_section(doc, res)
    v = best["validation"]
    head = (f"**Tuned** ({', '.join(f'`{k}` = {fmt(x)}' for k, x in res['tuned'].items())}): validation "
            f"objective {fmt(v['objective'])} ± {fmt(v['objective_sem'])} (standard error), rms_error "
            f"{fmt(v['rms_error'])}, chatter_tv {fmt(v['chatter_tv'])}/s, after {res['steps']} steps "
            f"in {fmt(res['tune_seconds'])} s.")
    doc.p(head)
    for w in (f.meta or {}).get("warnings") or []:
        doc.warn(str(w))  # the pre-run warnings, under the headline
    doc.p(implementation(cfg) + " " + verdict(None))
    if "map" in res:
        m = res["map"]
        doc.p(f"**Best point of the {m['size']} × {m['size']} map** over the same bounds and validation samples: "
              + ", ".join(f"`{k}` = {fmt(m[k])}" for k in keys[:2])
              + f", validation objective {fmt(m['validation_objective'])} (rms_error {fmt(m['validation_rms_error'])}),"
                f" found in {fmt(m['seconds'])} s ({m['simulations']} simulations). The tuning took "
                f"{fmt(res['tune_seconds'])} s for {len(res['runs'])} run(s).")
    doc.p("Paste into the experiment file:")
    doc.blocks.append(("p", "```toml\n" + toml_block(res["tuned"], cfg) + "\n```"))

    doc.h(2, "Set-up")
    doc.items(describe_system(cfg, f.meta))  # the plant by name, from meta.json's record
    doc.items([f"**Objective**: mean `{res['objective']}` over the batch"
               + (f" + {fmt(res['chatter_weight'])} × mean chatter_tv" if res["chatter_weight"] else "")
               + (f" + {fmt(res['penalty'])} × max(0, mean chatter_tv / {fmt(res['chatter_limit'])} − 1)²"
                  if res["chatter_limit"] is not None else ""),
               f"**Batches**: {res['train']} training samples, {res['validate']} held-out validation samples "
               "(the [sweep.random] draws of the config)",
               f"**Optimiser**: {res['optimiser']}"
               + (f", learning rate {fmt(res['learning_rate'])}" if res["optimiser"].startswith("optax.adam") else "")
               + "; in the scaled coordinates (sigmoid of the log or linear parameter between its bounds)",
               "**Parameters**: " + "; ".join(f"`{k}` in [{fmt(p['bounds'][0])}, {fmt(p['bounds'][1])}] ({p['scale']})"
                                              for k, p in res["params"].items())])
    doc.h(2, "Runs")
    rows = [{"run": i, **{f"start {k}": r["start"][k] for k in keys}, **{f"tuned {k}": r["tuned"][k] for k in keys},
             "validation objective": r["validation"]["objective"], "± (sem)": r["validation"]["objective_sem"],
             "rms_error": r["validation"]["rms_error"], "chatter_tv": r["validation"]["chatter_tv"]}
            for i, r in enumerate(res["runs"])]
    doc.table(pd.DataFrame(rows), "Each run from its starting point; validation metrics are means over the "
                                  "held-out samples.")
    for name in TUNE_FIGURES:
        (out / name).unlink(missing_ok=True)
    save_png(_descent(path, res["objective"]), out / TUNE_FIGURES[0], dpi=dpi)
    doc.fig(TUNE_FIGURES[0], "The objective per optimiser step: training batch (dashed) and validation batch (solid).")
    if grid is not None and "objective" in grid:
        logs = [res["params"][k]["scale"] == "log" for k in keys[:2]]
        save_png(_path_on_map(grid, path, keys[:2], logs), out / TUNE_FIGURES[1], dpi=dpi)
        doc.fig(TUNE_FIGURES[1], "The validation objective over the first two parameters; white: each run's "
                                 "path from its start (dot) to its tuned point (red cross); orange star: the map's "
                                 "best point.")
    return doc, f"Tune {study_name(f)}"
