"""The report of a run folder (`smojax run`): the study (system, design, seed, devices, versions,
timings), the metrics table, and the paper's figures drawn from trace.parquet (`plots.run_figures`):
state_x{i}.png (each state with its estimate, Figures 1–3), state_error_x{i}.png (Figures 4–6),
fault.png (f_a and f̂_a, Figures 7/9/11/13), fault_error.png (Figures 8/10/12/14, metric window
shaded), sigma1.png (σ₁ with its band)."""
from __future__ import annotations

import pandas as pd

from smojax.report import plots
from smojax.study.analysis import fmt
from smojax.study.convergence import implementation, verdict
from smojax.dynamics.metrics import BY_NAME, NAMES
from smojax.report.doc import Doc
from smojax.report.folder import (Folder, config_or_default, config_value, describe_study, describe_system, devices,
                                  missing_section, read_run_tables, seconds, study_name, versions)

META_RUN = ("name", "seed", "scheme", "dtype", "devices", "smojax", "jax", "compile_seconds", "run_seconds")


def _meaning(name: str) -> str:
    m = BY_NAME.get(name)
    return "" if m is None else m.meaning + (f" [{m.unit}]" if m.unit else "")


def run_report(f: Folder, dpi: int) -> tuple[Doc, str]:
    """The document of a run folder and its title."""
    doc = Doc()
    cfg, meta, path = f.cfg, f.meta, f.path
    name = study_name(f)
    doc.h(1, f"Run {name}")
    metrics, df = read_run_tables(f)
    doc.answer(implementation(cfg) + " " + verdict((metrics or {}).get("convergence")))
    for w in meta.get("warnings") or ([meta["warning"]] if meta.get("warning") else []):
        doc.warn(str(w))  # the pre-run warnings, under the headline
    describe_study(doc, f)
    doc.h(2, "Study")
    doc.p("A single scenario of the sliding-mode fault-reconstruction observer (no parameter is varied).")
    doc.items(describe_system(cfg, meta) + [
        f"**Seed**: {meta.get('seed', cfg.get('seed', 'not recorded'))}; dtype {meta.get('dtype', 'not recorded')}; "
        f"{meta.get('steps', 'n/a')} steps.",
        f"**Devices**: {devices(meta)}.",
        f"**Versions**: {versions(meta)}.",
        f"**Timings**: compile {seconds(meta.get('compile_seconds'))}, run {seconds(meta.get('run_seconds'))}.",
    ])

    missing_section(doc, f, META_RUN)

    doc.h(2, "Findings")
    if metrics:
        order = [k for k in NAMES if k in metrics] + [k for k in metrics if k not in NAMES]
        rows = [(k, _meaning(k), str(metrics[k]) if isinstance(metrics[k], bool) else fmt(metrics[k]))
                for k in order]
        doc.table(pd.DataFrame(rows, columns=["metric", "meaning", "value"]),
                  "Metrics over the evaluation window W (reach_time and diverged: over the whole run).")
        if metrics.get("diverged"):
            doc.warn("The run diverged (a non-finite value or a state beyond the bound).")
    if df is not None:
        band = config_or_default(cfg, "metrics.band_rel") * config_or_default(cfg, "observer.delta3")
        t_eval = config_value(cfg, "metrics.t_eval")
        t_end = config_value(cfg, "metrics.t_end") or config_value(cfg, "solver.t_final") or float(df["t"].max())
        window = (t_eval, t_end) if t_eval is not None else None
        states = _state_names(meta)
        names = plots.run_figures(df, path, band=band, title=name, t0=config_value(cfg, "fault.t0"),
                                  window=window, names=states, units=_state_units(meta), dpi=dpi)
        n = plots.n_states(df)
        paper = _paper_figures(cfg)
        own = lambda i: (f" ({states[i - 1]})" if states and len(states) >= i  # noqa: E731  the plant's name
                         and states[i - 1] != f"x{i}" else "")
        caps = {f"state_x{i}.png": f"State x{_sub(i)}{own(i)} (solid) and its estimate x̂{_sub(i)} (dotted)"
                + paper.get(f"state_x{i}", "") + "." for i in range(1, n + 1)}
        caps.update({f"state_error_x{i}.png": f"Estimation error x̂{_sub(i)} − x{_sub(i)}{own(i)}"
                     + paper.get(f"state_error_x{i}", "") + "." for i in range(1, n + 1)})
        caps["fault.png"] = "Fault f_a (solid) and its reconstruction f̂_a (dotted)" + paper.get("fault", "") + "."
        caps["fault_error.png"] = ("Reconstruction error f̂_a − f_a" + paper.get("fault_error", "")
                                   + "; the metric window W is shaded.")
        caps["sigma1.png"] = f"Sliding variable σ₁ (4.20) and its reach band |σ₁| ≤ {band:g} (symlog axis)."
        doc.h(3, "States and their estimates")
        for nm in names:
            if nm.startswith("state_x"):
                doc.fig(nm, caps[nm])
        doc.h(3, "Estimation errors")
        for nm in names:
            if nm.startswith("state_error"):
                doc.fig(nm, caps[nm])
        doc.h(3, "Fault reconstruction")
        for nm in ("fault.png", "fault_error.png", "sigma1.png"):
            if nm in names:
                doc.fig(nm, caps[nm])
    return doc, f"Run {name}"


def _state_names(meta: dict):
    """The plant's own state names as meta.json's plant record gives them (`Plant(states=…)`), for the
    figures' labels, else None. Read, not rebuilt: a report never imports a folder's plant or plugins."""
    return tuple((meta.get("plant") or {}).get("states") or ()) or None


def _state_units(meta: dict):
    """The states' units as meta.json's plant record gives them (`Plant(units=…)`), else None."""
    return tuple((meta.get("plant") or {}).get("units") or ()) or None


def _paper_figures(cfg: dict) -> dict:
    """', as the paper's Figure k' for the run figures that reproduce one (by system and fault kind)."""
    kind, fault = config_value(cfg, "system.kind"), config_value(cfg, "fault.kind")
    as_ = lambda k: f", as the paper's Figure {k}"  # noqa: E731
    if kind == "example_6_1":
        pair = {"sin_u": (7, 8), "sin": (9, 10), "exp_sin": (11, 12)}.get(fault)
        out = {}
        if fault == "sin_u":
            out = {**{f"state_x{i}": as_(i) for i in (1, 2, 3)}, **{f"state_error_x{i}": as_(i + 3) for i in (1, 2, 3)}}
        if pair:
            out.update(fault=as_(pair[0]), fault_error=as_(pair[1]))
        return out
    if kind == "example_6_2":
        return {"fault": as_(13), "fault_error": as_(14)}  # with measurement noise (Section 6.2)
    return {}


def _sub(i: int) -> str:
    return str(i).translate(str.maketrans("0123456789", "₀₁₂₃₄₅₆₇₈₉"))
