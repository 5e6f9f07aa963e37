"""`smojax report DIR`: the report of a results folder (DESIGN.md §3), as report.md + report.html.

`make_report(out_dir)` reads what the folder holds, draws the figures as PNG beside the report,
and writes
- `report.md`: the study (system, what was varied, samples, seed, versions, timings), then the
  findings (tables, figures with captions), the figures linked as files beside it;
- `report.html`: the same, self-contained (figures embedded as base64 data URIs, inline CSS), so it
  opens in a browser with no server;
- `best_settings.csv` (sweeps): the best-setting table (see `best_settings`).

Figures of a run (plots.run_figures): state_x{i}.png (each state with its estimate, Figures 1–3),
state_error_x{i}.png (Figures 4–6), fault.png (f_a and f̂_a, Figures 7/9/11/13), fault_error.png
(Figures 8/10/12/14, metric window shaded), sigma1.png (σ₁ with its band).
Figures of a sweep (sweep_plots): heatmap_rms_error.png and heatmap_chatter_tv.png (median over the
two leading grid dimensions, one panel per value of a third, with ρ₁ = γ₂ and the stability curve
dt·ρ₁m₁/δ₃ = limit), diverged_fraction.png, error_vs_delta3.png (per noise level, p5–p95 bands),
tradeoff.png (precision against chattering, Pareto fronts), rms_error_histogram.png; and the
best-setting table per noise level (`best_settings`). When the noise amplitude is drawn per sample
rather than gridded, the noise levels are terciles of the draws (`binned_summary`).

Run folders (meta.json kind = "run") hold config.toml, meta.json, metrics.json, trace.parquet.
Sweep folders (kind = "sweep") hold config.toml, meta.json, samples.parquet and summary.csv; an
interrupted study may hold only chunks/*.parquet: the summary is then computed from the chunks
(`summarise`). A report on an incomplete folder says what is missing and draws what it can.
"""
from __future__ import annotations

import base64
import html
import json
import math
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from . import plots, sweep_plots
from .plots import save_png
from .sweep_plots import METRICS, fmt, key_label

def default_chatter_limit(summary: pd.DataFrame) -> float:
    """The best-setting table's chatter limit [1/s] when none is given: the median over the rows of
    summary of the median chatter_tv, i.e. the setting is chosen among the smoother half of the grid.
    (An absolute limit depends on the fault and the noise; pass one to `make_report` when known.)"""
    v = summary["chatter_tv_p50"].to_numpy(float)
    v = v[np.isfinite(v)]
    return float(np.median(v)) if v.size else float("inf")

QUANTILES = {"p5": 0.05, "p50": 0.5, "p95": 0.95}
SWEEP_FIGURES = ("heatmap_rms_error.png", "heatmap_chatter_tv.png", "diverged_fraction.png",
                 "error_vs_delta3.png", "tradeoff.png", "rms_error_histogram.png")
META_RUN = ("name", "seed", "scheme", "dtype", "devices", "smojax", "jax", "compile_seconds", "run_seconds")
META_SWEEP = ("name", "seed", "scheme", "dt", "t_final", "dtype", "devices", "n_samples", "n_grid_points",
              "n_per_point", "chunk_size", "n_chunks", "chunks_done", "compile_seconds", "run_seconds",
              "samples_per_second", "grid", "grid_scale", "random", "m1", "stability_limit", "gamma2",
              "complete")
SYSTEMS = {
    "example_6_1": "Example 6.1 of the paper: a third-order nonlinear system (n = 3, p = 2 outputs, "
                   "one actuator fault, one disturbance), observer (6.7)",
    "example_6_2": "Example 6.2 of the paper: the single-link flexible-joint robot (n = 4, "
                   "x = [q₁, q̇₁, q₂, q̇₂]), matrices (6.11)",
    "custom": "a custom linear system (A, B, C, D, E from the config)",
}
METRIC_TEXT = {
    "rms_error": "RMS of f̂_a − f_a over W",
    "max_error": "max |f̂_a − f_a| over W",
    "chatter_tv": "total variation of f̂_a − f_a per second over W [1/s]",
    "reach_time": "last time |σ₁| left its band [s]",
    "state_rms_error": "RMS of ‖ẑ − z‖ over W",
    "diverged": "a non-finite value or a state beyond the bound",
}
MARKERS = ("config.toml", "meta.json", "metrics.json", "trace.parquet", "samples.parquet", "summary.csv")


# ---------------------------------------------------------------- the document (md + html)

@dataclass
class Doc:
    """A report as a list of blocks, rendered both to Markdown and to self-contained HTML."""
    blocks: list = field(default_factory=list)

    def h(self, level, text):
        self.blocks.append(("h", level, text))

    def p(self, text):
        self.blocks.append(("p", text))

    def warn(self, text):
        self.blocks.append(("warn", text))

    def items(self, rows):
        if rows:
            self.blocks.append(("ul", list(rows)))

    def table(self, df: pd.DataFrame, caption=""):
        self.blocks.append(("table", df, caption))

    def fig(self, name, caption):
        self.blocks.append(("fig", name, caption))

    def figures(self):
        return [b[1] for b in self.blocks if b[0] == "fig"]


def _md_cell(v) -> str:
    s = fmt(v) if isinstance(v, (float, np.floating)) else str(v)
    return s.replace("|", "\\|").replace("\n", " ")


def render_md(doc: Doc) -> str:
    out = []
    for b in doc.blocks:
        kind = b[0]
        if kind == "h":
            out.append("#" * b[1] + " " + b[2])
        elif kind == "p":
            out.append(b[1])
        elif kind == "warn":
            out.append("> **Note.** " + b[1])
        elif kind == "ul":
            out.append("\n".join(f"- {r}" for r in b[1]))
        elif kind == "table":
            df, cap = b[1], b[2]
            lines = ["| " + " | ".join(_md_cell(c) for c in df.columns) + " |",
                     "|" + "---|" * len(df.columns)]
            lines += ["| " + " | ".join(_md_cell(v) for v in row) + " |" for row in df.itertuples(index=False)]
            out.append((f"*{cap}*\n\n" if cap else "") + "\n".join(lines))
        elif kind == "fig":
            out.append(f"![{Path(b[1]).stem}]({b[1]})\n\n*{b[2]}*")
    return "\n\n".join(out) + "\n"


CSS = """body{font-family:system-ui,-apple-system,"Segoe UI",sans-serif;max-width:60rem;margin:2rem auto;
padding:0 1rem;color:#222;line-height:1.45}h1{font-size:1.5rem}h2{font-size:1.2rem;border-bottom:1px solid #ddd}
table{border-collapse:collapse;font-size:.85rem;margin:.5rem 0}td,th{border:1px solid #ccc;padding:.2rem .5rem;
text-align:left}th{background:#f3f3f3}figure{margin:1rem 0}img{max-width:100%}figcaption{font-size:.85rem;
color:#444}.note{background:#fff4d6;border-left:4px solid #e0a800;padding:.4rem .8rem}caption{text-align:left;
font-style:italic;font-size:.85rem}"""


def _inline(text: str) -> str:
    """Escape, then the two bits of Markdown the report uses inline: **bold** and `code`."""
    s = html.escape(text)
    s = re.sub(r"\*\*(.+?)\*\*", r"<b>\1</b>", s)
    return re.sub(r"`(.+?)`", r"<code>\1</code>", s)


def render_html(doc: Doc, folder: Path, title: str) -> str:
    out = ["<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
           f"<title>{html.escape(title)}</title><style>{CSS}</style></head><body>"]
    for b in doc.blocks:
        kind = b[0]
        if kind == "h":
            out.append(f"<h{b[1]}>{_inline(b[2])}</h{b[1]}>")
        elif kind == "p":
            out.append(f"<p>{_inline(b[1])}</p>")
        elif kind == "warn":
            out.append(f'<p class="note"><b>Note.</b> {_inline(b[1])}</p>')
        elif kind == "ul":
            out.append("<ul>" + "".join(f"<li>{_inline(r)}</li>" for r in b[1]) + "</ul>")
        elif kind == "table":
            df, cap = b[1], b[2]
            rows = ["<table>" + (f"<caption>{_inline(cap)}</caption>" if cap else ""),
                    "<tr>" + "".join(f"<th>{html.escape(str(c))}</th>" for c in df.columns) + "</tr>"]
            rows += ["<tr>" + "".join(f"<td>{html.escape(_md_cell(v).replace(chr(92) + '|', '|'))}</td>"
                                      for v in row) + "</tr>" for row in df.itertuples(index=False)]
            out.append("\n".join(rows) + "</table>")
        elif kind == "fig":
            data = base64.b64encode((folder / b[1]).read_bytes()).decode("ascii")
            cap = _inline(b[2])
            out.append(f'<figure><img src="data:image/png;base64,{data}" alt="{html.escape(b[2])}">'
                       f"<figcaption>{cap}</figcaption></figure>")
    out.append("</body></html>")
    return "\n".join(out) + "\n"


# ---------------------------------------------------------------- reading a results folder

@dataclass
class Folder:
    """What a results folder holds: kind ("run" | "sweep"), meta, config, and what is missing."""
    path: Path
    kind: str
    meta: dict
    cfg: dict
    missing: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


def _read_json(path: Path, missing: list, notes: list) -> dict:
    if not path.is_file():
        missing.append(f"{path.name} (the run's metadata: versions, seed, timings)")
        return {}
    try:
        obj = json.loads(path.read_text())
        return obj if isinstance(obj, dict) else {}
    except json.JSONDecodeError as exc:
        notes.append(f"{path.name} is not valid JSON ({exc}); it is ignored.")
        return {}


def read_folder(out_dir) -> Folder:
    """Identify a results folder. Raises FileNotFoundError / ValueError when it is not one."""
    path = Path(out_dir)
    if not path.exists():
        raise FileNotFoundError(f"results folder {str(path)!r} does not exist")
    if not path.is_dir():
        raise ValueError(f"{str(path)!r} is a file, not a results folder; give the folder that "
                         "`smojax run` or `smojax sweep` wrote")
    chunks = sorted((path / "chunks").glob("*.parquet"))
    if not any((path / m).exists() for m in MARKERS) and not chunks:
        raise FileNotFoundError(
            f"{str(path)!r} is not a smojax results folder: it holds none of {', '.join(MARKERS)} "
            "or chunks/*.parquet")
    missing, notes = [], []
    meta = _read_json(path / "meta.json", missing, notes)
    cfg = {}
    if (path / "config.toml").is_file():
        try:
            cfg = tomllib.loads((path / "config.toml").read_text())
        except tomllib.TOMLDecodeError as exc:
            notes.append(f"config.toml does not parse ({exc}); the study description is incomplete.")
    else:
        missing.append("config.toml (the resolved config: the study description is incomplete)")
    kind = meta.get("kind")
    if kind not in ("run", "sweep"):
        if (path / "trace.parquet").exists() or (path / "metrics.json").exists():
            kind = "run"
        elif (path / "samples.parquet").exists() or (path / "summary.csv").exists() or chunks or "sweep" in cfg:
            kind = "sweep"
        else:
            kind = "run"
        notes.append(f"meta.json does not say what kind of folder this is; taken as a {kind} from its files.")
    return Folder(path=path, kind=kind, meta=meta, cfg=cfg, missing=missing, notes=notes)


def config_value(cfg: dict, key: str):
    """Value of a dotted key in a config dict; `a.b[i,j]` indexes a matrix. None when absent."""
    m = re.fullmatch(r"(.+?)(?:\[(\d+)(?:,\s*(\d+))?\])?", key)
    node = cfg
    for part in m.group(1).split("."):
        if not isinstance(node, dict) or part not in node:
            return None
        node = node[part]
    try:
        if m.group(2) is not None:
            node = node[int(m.group(2))]
        if m.group(3) is not None:
            node = node[int(m.group(3))]
    except (IndexError, TypeError, KeyError):
        return None
    return node


# ---------------------------------------------------------------- analysis of a sweep

def summarise(samples: pd.DataFrame, grid_keys: list[str]) -> pd.DataFrame:
    """summary.csv from sample rows: per grid point n_samples, diverged_fraction and, for each metric,
    mean, std, p5, p50, p95 over the samples where it is finite (NaN when none is)."""
    metrics = [m for m in METRICS if m in samples]
    rows = []
    for gp, part in samples.groupby("grid_point", sort=True):
        row = {"grid_point": int(gp)}
        for k in grid_keys:
            row[k] = part[k].iloc[0] if k in part else np.nan
        row["n_samples"] = len(part)
        row["diverged_fraction"] = float(part["diverged"].astype(bool).mean()) if "diverged" in part else np.nan
        for m in metrics:
            v = part[m].to_numpy(float)
            v = v[np.isfinite(v)]
            row[f"{m}_mean"] = v.mean() if v.size else np.nan
            row[f"{m}_std"] = v.std(ddof=1) if v.size > 1 else (0.0 if v.size else np.nan)
            for name, q in QUANTILES.items():
                row[f"{m}_{name}"] = np.quantile(v, q) if v.size else np.nan
        rows.append(row)
    return pd.DataFrame(rows)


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
    The limit used is the column chatter_limit."""
    if chatter_limit is None:
        chatter_limit = default_chatter_limit(summary)
    if groups is None:
        groups = scenario_keys(grid_keys)
    design = [k for k in grid_keys if k not in groups]
    extra = [f"{g} range" for g in groups if f"{g} range" in summary]
    cols = ["grid_point", *groups, *extra, *design, "rms_error_p50", "rms_error_p95", "chatter_tv_p50",
            "diverged_fraction", "n_samples"]
    cols = [c for c in cols if c in summary]
    rows = []
    parts = summary.groupby(groups, sort=True, dropna=False) if groups else [((), summary)]
    for _, part in parts:
        ok = part[(part["chatter_tv_p50"] <= chatter_limit) & (part["diverged_fraction"] == 0)
                  & np.isfinite(part["rms_error_p50"])]
        if len(ok):
            best = ok.loc[ok["rms_error_p50"].idxmin()]
            meets = True
        else:
            finite = part[np.isfinite(part["chatter_tv_p50"])]
            if not len(finite):
                continue
            best = finite.loc[finite["chatter_tv_p50"].idxmin()]
            meets = False
        rows.append({**best[cols].to_dict(), "meets_limit": meets, "chatter_limit": chatter_limit})
    out = pd.DataFrame(rows, columns=[*cols, "meets_limit", "chatter_limit"])
    for c in ("grid_point", "n_samples"):
        if c in out:
            out[c] = out[c].astype(int)
    return out


def binned_summary(samples: pd.DataFrame, grid_keys: list[str], key: str = "noise.amplitude",
                   n_bins: int = 3) -> pd.DataFrame | None:
    """Summary per (grid point, level of a random parameter): the samples are split into `n_bins`
    quantile bins of `key` (e.g. the noise amplitude drawn per sample). The column `key` holds the
    bin's median value, `key + " range"` its range. None when `key` does not vary in `samples`."""
    if key not in samples or samples[key].nunique() < 2:
        return None
    bins = pd.qcut(samples[key], n_bins, duplicates="drop")
    parts = []
    for _, part in samples.groupby(bins.cat.codes, sort=True):
        summ = summarise(part, grid_keys)
        summ[key] = part[key].median()
        summ[f"{key} range"] = f"{fmt(part[key].min())} … {fmt(part[key].max())}"
        parts.append(summ)
    return pd.concat(parts, ignore_index=True)


def _sweep_grid_keys(meta: dict, summary: pd.DataFrame | None, samples: pd.DataFrame | None) -> list[str]:
    grid = meta.get("grid")
    if isinstance(grid, dict) and grid:
        return list(grid)
    if summary is not None and "n_samples" in summary:
        cols = list(summary.columns)
        return cols[cols.index("grid_point") + 1:cols.index("n_samples")] if "grid_point" in cols else []
    if samples is not None:
        skip = {"sample", "grid_point", "diverged", *METRICS, *(meta.get("random") or {})}
        return [c for c in samples.columns if c not in skip
                and samples.groupby("grid_point")[c].nunique().max() == 1 and samples[c].nunique() > 1]
    return []


# ---------------------------------------------------------------- the study section

def _versions(meta: dict) -> str:
    keys = ("smojax", "jax", "numpy", "scipy", "pandas", "python")
    v = [f"{k} {meta[k]}" for k in keys if k in meta]
    return ", ".join(v) if v else "not recorded"


def _devices(meta: dict) -> str:
    d = meta.get("devices")
    if isinstance(d, list):
        d = ", ".join(map(str, d))
    b = meta.get("backend")
    return f"{d or 'not recorded'}" + (f" (backend {b})" if b else "")


def _seconds(v) -> str:
    return f"{v:.3g} s" if isinstance(v, (int, float)) and math.isfinite(v) else "not recorded"


def _missing_meta(meta: dict, keys) -> list[str]:
    return [k for k in keys if k not in meta]


def describe_system(cfg: dict) -> list[str]:
    """Bullet lines: plant, observer design, fault, disturbance, noise, solver, metric window (what
    the config states; keys it lacks are left out)."""
    if not cfg:
        return ["(config.toml missing: the system and design cannot be described)"]

    def parts(pairs):
        return ", ".join(f"{lab} = {fmt(v) if isinstance(v, (int, float)) else v}"
                         for lab, v in pairs if v is not None)

    g = lambda k: config_value(cfg, k)  # noqa: E731
    kind = g("system.kind")
    lines = [f"**System**: {SYSTEMS.get(kind, kind or 'not recorded')}."]
    obs = parts([("ρ₁", g("observer.rho1")), ("ρ₂", g("observer.rho2")), ("δ₃", g("observer.delta3")),
                 ("δ₄", g("observer.delta4")), ("injection", g("observer.injection")), ("L₁", g("observer.L1")),
                 ("L₂", g("observer.L2")), ("F₁", g("observer.F1")), ("F₂", g("observer.F2"))])
    if obs:
        lines.append(f"**Observer**: {obs}.")
    fk = g("fault.kind")
    if fk is not None:
        v = {k: fmt(g(f"fault.{k}")) for k in ("amplitude", "frequency", "phase", "growth", "duration", "period")}
        formula = {
            "none": "f_a = 0 (no fault)", "sin_u": f"f_a = {v['amplitude']}·sin(u(t))",
            "sin": f"f_a = {v['amplitude']}·sin({v['frequency']}·t + {v['phase']})",
            "exp_sin": f"f_a = {v['amplitude']}·exp({v['growth']}·t)·sin({v['frequency']}·t)",
            "step": f"f_a = {v['amplitude']} (step)",
            "ramp": f"f_a = {v['amplitude']}·min((t − t₀)/{v['duration']}, 1) (ramp)",
            "intermittent": f"f_a = {v['amplitude']} while (t − t₀) mod {v['period']} < {v['duration']}",
        }.get(fk, f"`{fk}`")
        lines.append(f"**Fault** (`{fk}`): {formula}" + (f", from t₀ = {fmt(g('fault.t0'))} s"
                                                       if g("fault.t0") is not None and fk != "none" else "") + ".")
    if g("disturbance.amplitude") is not None:
        lines.append(f"**Disturbance** d(t) = Σ a·sin(ωt + φ): amplitudes a = {g('disturbance.amplitude')}"
                     + (f", frequencies ω = {g('disturbance.frequency')} rad/s"
                        if g("disturbance.frequency") is not None else "") + ".")
    nk = g("noise.kind")
    if nk is not None:
        lines.append(f"**Measurement noise**: `{nk}`" + (f", amplitude {fmt(g('noise.amplitude'))}"
                                                         if nk != "none" else "") + ".")
    sol = parts([("scheme", g("solver.scheme")), ("dt [s]", g("solver.dt")), ("t_final [s]", g("solver.t_final"))])
    if sol:
        lines.append(f"**Solver**: {sol}.")
    t_eval = g("metrics.t_eval")
    if t_eval is not None:
        t_end = g("metrics.t_end") if g("metrics.t_end") is not None else g("solver.t_final")
        lines.append(f"**Metric window** W = [{fmt(t_eval)}, {fmt(t_end)}] s"
                     + (f"; σ₁ band = {fmt(g('metrics.band_rel'))}·δ₃" if g("metrics.band_rel") is not None else "")
                     + (f"; divergence bound {fmt(g('metrics.bound'))}" if g("metrics.bound") is not None else "")
                     + ".")
    return lines


def _study_common(doc: Doc, f: Folder):
    cfg, meta = f.cfg, f.meta
    name = meta.get("name") or cfg.get("name") or f.path.name
    desc = cfg.get("description")
    if desc:
        doc.p(desc)
    return name


def _missing_section(doc: Doc, f: Folder, meta_keys):
    lacking = _missing_meta(f.meta, meta_keys) if f.meta else []
    items = list(f.missing)
    if lacking:
        items.append("meta.json lacks: " + ", ".join(lacking))
    if items or f.notes:
        doc.h(2, "What is missing")
        doc.items(items + f.notes)


# ---------------------------------------------------------------- run report

def _run_report(f: Folder, dpi: int) -> tuple[Doc, str]:
    doc = Doc()
    cfg, meta, path = f.cfg, f.meta, f.path
    name = meta.get("name") or cfg.get("name") or path.name
    doc.h(1, f"Run {name}")
    _study_common(doc, f)
    doc.h(2, "Study")
    doc.p("A single scenario of the sliding-mode fault-reconstruction observer (no parameter is varied).")
    doc.items(describe_system(cfg) + [
        f"**Seed**: {meta.get('seed', cfg.get('seed', 'not recorded'))}; dtype {meta.get('dtype', 'not recorded')}; "
        f"{meta.get('steps', 'n/a')} steps.",
        f"**Devices**: {_devices(meta)}.",
        f"**Versions**: {_versions(meta)}.",
        f"**Timings**: compile {_seconds(meta.get('compile_seconds'))}, run {_seconds(meta.get('run_seconds'))}.",
    ])
    if meta.get("warning"):
        doc.warn(str(meta["warning"]))

    metrics = {}
    if (path / "metrics.json").is_file():
        try:
            metrics = json.loads((path / "metrics.json").read_text())
        except json.JSONDecodeError as exc:
            f.notes.append(f"metrics.json is not valid JSON ({exc}).")
    else:
        f.missing.append("metrics.json (the run's metrics)")
    df = None
    if (path / "trace.parquet").is_file():
        df = pd.read_parquet(path / "trace.parquet")
        if df.empty or not {"t", "fault", "fault_hat"} <= set(df.columns):
            f.notes.append("trace.parquet lacks the columns t, fault, fault_hat: no figures.")
            df = None
    else:
        f.missing.append("trace.parquet (the recorded trajectories: no figures can be drawn)")
    _missing_section(doc, f, META_RUN)

    doc.h(2, "Findings")
    if metrics:
        order = [k for k in (*METRICS, "diverged") if k in metrics] + [k for k in metrics if k not in METRICS
                                                                       and k != "diverged"]
        rows = [(k, METRIC_TEXT.get(k, ""), str(metrics[k]) if isinstance(metrics[k], bool) else fmt(metrics[k]))
                for k in order]
        doc.table(pd.DataFrame(rows, columns=["metric", "meaning", "value"]),
                  "Metrics over the evaluation window W (DESIGN.md §3).")
        if metrics.get("diverged"):
            doc.warn("The run diverged (a non-finite value or a state beyond the bound).")
    if df is not None:
        band = (config_value(cfg, "metrics.band_rel") or 1.0) * (config_value(cfg, "observer.delta3") or 0.01)
        t_eval = config_value(cfg, "metrics.t_eval")
        t_end = config_value(cfg, "metrics.t_end") or config_value(cfg, "solver.t_final") or float(df["t"].max())
        window = (t_eval, t_end) if t_eval is not None else None
        names = plots.run_figures(df, path, band=band, title=name, t0=config_value(cfg, "fault.t0"),
                                  window=window, dpi=dpi)
        n = plots.n_states(df)
        paper = _paper_figures(cfg)
        caps = {f"state_x{i}.png": f"State x{_sub(i)} (solid) and its estimate x̂{_sub(i)} (dotted)"
                + paper.get(f"state_x{i}", "") + "." for i in range(1, n + 1)}
        caps.update({f"state_error_x{i}.png": f"Estimation error x̂{_sub(i)} − x{_sub(i)}"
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


# ---------------------------------------------------------------- sweep report

def _load_sweep_tables(f: Folder):
    path = f.path
    samples = summary = None
    if (path / "samples.parquet").is_file():
        samples = pd.read_parquet(path / "samples.parquet")
    else:
        chunks = sorted((path / "chunks").glob("*.parquet"))
        if chunks:
            samples = pd.concat([pd.read_parquet(c) for c in chunks], ignore_index=True)
            samples = samples.drop_duplicates("sample") if "sample" in samples else samples
            f.missing.append(f"samples.parquet: the rows were read from {len(chunks)} chunk file(s) in chunks/")
        else:
            f.missing.append("samples.parquet (and no chunks/*.parquet): the per-sample rows")
    if (path / "summary.csv").is_file():
        summary = pd.read_csv(path / "summary.csv")
    else:
        f.missing.append("summary.csv: " + ("computed here from the sample rows" if samples is not None
                                            else "no summary can be computed"))
    return samples, summary


def _sweep_report(f: Folder, dpi: int, chatter_limit: float | None) -> tuple[Doc, str]:
    doc = Doc()
    cfg, meta, path = f.cfg, f.meta, f.path
    samples, summary = _load_sweep_tables(f)
    grid_keys = _sweep_grid_keys(meta, summary, samples)
    if summary is None and samples is not None and "grid_point" in samples:
        summary = summarise(samples, [k for k in grid_keys if k in samples])
    if summary is not None:
        grid_keys = [k for k in grid_keys if k in summary]
    scales = meta.get("grid_scale") or {}
    if chatter_limit is None:
        chatter_limit = config_value(cfg, "sweep.chatter_limit")
    name = meta.get("name") or cfg.get("name") or path.name

    doc.h(1, f"Sweep {name}")
    _study_common(doc, f)
    complete = meta.get("complete")
    n_rows = len(samples) if samples is not None else 0
    if complete is False or (samples is None and summary is None):
        doc.warn(f"This study is **incomplete**: {meta.get('chunks_done', '?')} of {meta.get('n_chunks', '?')} "
                 f"chunks done, {n_rows} of {meta.get('n_samples', '?')} samples present. The figures show "
                 "what has been simulated; `smojax sweep CONFIG --out DIR --resume` finishes it.")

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
    doc.items(describe_system(cfg))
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
        f"**Devices**: {_devices(meta)}.",
        f"**Versions**: {_versions(meta)}.",
        f"**Timings**: compile {_seconds(meta.get('compile_seconds'))}, run {_seconds(meta.get('run_seconds'))}"
        + (f", {meta['samples_per_second']:.4g} samples/s" if isinstance(meta.get("samples_per_second"),
                                                                          (int, float)) else "") + ".",
        f"**Conditions drawn**: m₁ = F₁C̄₁₁Ē₁ = {fmt(meta.get('m1'))}, γ₂ = {fmt(meta.get('gamma2'))}, "
        "explicit stability limit " + (fmt(meta["stability_limit"]) if meta.get("stability_limit") is not None
                                       else "none (semi-implicit)") + ".",
    ])
    _missing_section(doc, f, META_SWEEP)

    for name_ in SWEEP_FIGURES:
        (path / name_).unlink(missing_ok=True)
    doc.h(2, "Findings")
    if summary is None or summary.empty:
        doc.p("No grid point has results yet: nothing to draw.")
        return doc, f"Sweep {name}"
    chatter_limit = _sweep_findings(doc, summary, samples, grid_keys, meta, cfg, chatter_limit, path)
    _sweep_figures(doc, summary, samples, grid_keys, scales, meta, cfg, chatter_limit, path, dpi)
    return doc, f"Sweep {name}"


def _conditions(meta, cfg):
    return dict(gamma2=meta.get("gamma2"), m1=meta.get("m1"),
                dt=meta.get("dt", config_value(cfg, "solver.dt")),
                rho1=config_value(cfg, "observer.rho1"), delta3=config_value(cfg, "observer.delta3"),
                limit=meta.get("stability_limit"), scheme=meta.get("scheme"))


def _point_ratio(summary, meta, cfg):
    c = _conditions(meta, cfg)
    get = lambda k, base: summary[k].to_numpy(float) if k in summary else base  # noqa: E731
    dt, rho1, d3 = get("solver.dt", c["dt"]), get("observer.rho1", c["rho1"]), get("observer.delta3", c["delta3"])
    if c["m1"] is None or any(v is None for v in (dt, rho1, d3)):
        return None
    return np.broadcast_to(np.asarray(dt) * np.asarray(rho1) * abs(c["m1"]) / np.asarray(d3), (len(summary),))


def _noise_levels(summary, samples, grid_keys):
    """(summary with one row per grid point and noise level, grouping keys, how the levels were made)."""
    groups = scenario_keys(grid_keys)
    if groups or samples is None:
        return summary, groups, ""
    binned = binned_summary(samples, [k for k in grid_keys if k in samples])
    if binned is None:
        return summary, groups, ""
    return binned, ["noise.amplitude"], ("the noise amplitude is drawn per sample, so the samples are split "
                                         "into three equally populated noise levels (range in the table)")


def _sweep_findings(doc, summary, samples, grid_keys, meta, cfg, chatter_limit, path):
    levels, groups, how = _noise_levels(summary, samples, grid_keys)
    given = chatter_limit is not None
    if not given:
        chatter_limit = default_chatter_limit(levels)
    best = best_settings(levels, grid_keys, chatter_limit, groups=groups)
    best.to_csv(path / "best_settings.csv", index=False)
    per = ("per " + ", ".join(f"`{g}`" for g in groups)) if groups else "over the whole grid"
    if how:
        per += f" ({how})"
    doc.table(best, f"Best setting {per}: lowest median rms_error among the grid points whose median "
                    f"chatter_tv ≤ {chatter_limit:.3g} /s"
                    + ("" if given else " (no limit was given: the median of the median chatter_tv over the "
                                        "table's rows, so the choice is among the smoother half)")
                    + " and with no diverged sample (meets_limit False: none "
                    "qualifies; the lowest-chatter point is shown). Also in best_settings.csv.")
    facts = []
    n = len(summary)
    n_all = meta.get("n_grid_points")
    if isinstance(n_all, int) and n < n_all:
        facts.append(f"Only {n} of the {n_all} grid points have results so far (the others are grey in the maps).")
    div = summary["diverged_fraction"].fillna(0)
    facts.append(f"{int((div > 0).sum())} of {n} grid points have diverged samples"
                 + (f" (worst: {div.max():.0%})." if (div > 0).any() else "."))
    fin = summary[np.isfinite(summary["rms_error_p50"])]
    if len(fin):
        b = fin.loc[fin["rms_error_p50"].idxmin()]
        w = fin.loc[fin["rms_error_p50"].idxmax()]
        where = lambda r: ", ".join(f"{k} = {fmt(r[k])}" for k in grid_keys)  # noqa: E731
        facts.append(f"Median rms_error ranges from {fmt(b['rms_error_p50'])} ({where(b)}) to "
                     f"{fmt(w['rms_error_p50'])} ({where(w)}).")
    g2 = meta.get("gamma2")
    if g2 is not None and "observer.rho1" in summary:
        lo, hi = summary[summary["observer.rho1"] <= g2], summary[summary["observer.rho1"] > g2]
        if len(lo) and len(hi):
            facts.append(f"Where ρ₁ ≤ γ₂ = {g2:g} (sufficient condition violated) the median rms_error is "
                         f"{fmt(lo['rms_error_p50'].median())} (median over {len(lo)} points), against "
                         f"{fmt(hi['rms_error_p50'].median())} where ρ₁ > γ₂.")
    r = _point_ratio(summary, meta, cfg)
    lim = meta.get("stability_limit")
    if r is not None:
        L = lim if lim is not None else sweep_plots.REFERENCE_LIMIT[1]
        past = r > L
        msg = (f"{int(past.sum())} of {n} grid points are past the "
               + (f"stability limit dt·ρ₁m₁/δ₃ = {L:g} of the `{meta.get('scheme')}` scheme"
                  if lim is not None else f"RK4 stability limit {L:g} (not binding: the scheme is semi-implicit)"))
        if past.any() and (~past).any():
            msg += (f"; median chatter_tv there {fmt(summary.loc[past, 'chatter_tv_p50'].median())} /s against "
                    f"{fmt(summary.loc[~past, 'chatter_tv_p50'].median())} /s inside")
        facts.append(msg + ".")
    if "n_samples" in summary and "n_per_point" in meta:
        short = summary["n_samples"] < meta["n_per_point"]
        if short.any():
            facts.append(f"{int(short.sum())} grid points have fewer than {meta['n_per_point']} samples so far.")
    doc.items(facts)
    return chatter_limit


def _sweep_figures(doc, summary, samples, grid_keys, scales, meta, cfg, chatter_limit, path, dpi):
    cond = _conditions(meta, cfg)
    grid = meta.get("grid") if isinstance(meta.get("grid"), dict) else None
    if not grid_keys:
        doc.p("The study has no grid dimension: no maps are drawn.")
    else:
        x = grid_keys[0]
        y = grid_keys[1] if len(grid_keys) > 1 else None
        facet = grid_keys[2] if len(grid_keys) > 2 else None
        extra = grid_keys[3:]
        agg = (" Cells are medians over " + ", ".join(f"`{k}`" for k in extra) + ".") if extra else ""
        for value, fname, what in (("rms_error_p50", "heatmap_rms_error.png", "median rms_error"),
                                   ("chatter_tv_p50", "heatmap_chatter_tv.png", "median chatter_tv")):
            fig, notes = sweep_plots.heatmap_figure(summary, x, y, value, facet=facet, scales=scales,
                                                    conditions=cond, grid=grid)
            fig.suptitle(f"{what} over {key_label(x)}" + (f" × {key_label(y)}" if y else ""), fontsize=9)
            save_png(fig, path / fname, dpi=dpi)
            doc.fig(fname, f"{what.capitalize()} over the two leading grid dimensions `{x}`"
                    + (f" × `{y}`" if y else "") + (f", one panel per `{facet}`" if facet else "")
                    + ". Grey: no finite value (all samples diverged or not simulated)." + agg + " "
                    + " ".join(notes))
        from matplotlib.colors import Normalize

        fig, notes = sweep_plots.heatmap_figure(summary, x, y, "diverged_fraction", facet=facet, scales=scales,
                                                conditions=cond, norm=Normalize(0, 1), cmap="Reds", grid=grid)
        fig.suptitle("fraction of samples diverged", fontsize=9)
        save_png(fig, path / "diverged_fraction.png", dpi=dpi)
        doc.fig("diverged_fraction.png", "Fraction of the samples of each grid point that diverged (a "
                "non-finite value or a state beyond the bound)." + agg + " " + " ".join(notes))

        xd = "observer.delta3" if "observer.delta3" in grid_keys else x
        group = "noise.amplitude" if "noise.amplitude" in grid_keys and xd != "noise.amplitude" else None
        levels, how = summary, ""
        if group is None:
            levels, groups_, how = _noise_levels(summary, samples, grid_keys)
            group = groups_[0] if groups_ and groups_[0] != xd else None
        part, fixed = _fix_other_dims(levels, grid_keys, (xd, group), cfg)
        fig = sweep_plots.error_vs(part, xd, "rms_error", group=group, scales=scales, approx=bool(how))
        save_png(fig, path / "error_vs_delta3.png", dpi=dpi)
        doc.fig("error_vs_delta3.png", f"Median rms_error against `{xd}`"
                + (f" for each noise level `{group}`" if group else "") + (f" ({how})" if how else "")
                + ", shaded p5–p95 over the samples" + (f"; {fixed}" if fixed else "") + ".")

    levels, groups, how = _noise_levels(summary, samples, grid_keys)
    group = groups[0] if groups else None
    design = [k for k in grid_keys if k not in groups]
    fig = sweep_plots.tradeoff(levels, group=group, colour_by=(design[0] if design and group is None else None),
                               chatter_limit=chatter_limit, approx=bool(how))
    save_png(fig, path / "tradeoff.png", dpi=dpi)
    doc.fig("tradeoff.png", "Precision against chattering: each grid point is one marker (median chatter_tv, "
            "median rms_error)" + (" per noise level" if how else "") + "; the line is the Pareto front (no grid "
            "point is better in both)" + (f", one per `{group}`" if group else "") + (f" ({how})" if how else "")
            + f"; dashed: the chatter limit {chatter_limit:.3g} /s of the best-setting table"
            + (f"; other scenario dimensions {groups[1:]} are pooled" if len(groups) > 1 else "") + ".")
    if samples is not None and "rms_error" in samples and np.isfinite(samples["rms_error"]).any():
        fig = _histogram(samples)
        save_png(fig, path / "rms_error_histogram.png", dpi=dpi)
        doc.fig("rms_error_histogram.png", "Distribution of rms_error over all samples (diverged samples "
                "excluded), log-spaced bins.")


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


def _histogram(samples):
    import matplotlib.pyplot as plt

    v = samples["rms_error"].to_numpy(float)
    v = v[np.isfinite(v)]
    fig, ax = plt.subplots(figsize=(5.6, 2.6), constrained_layout=True)
    pos = v[v > 0]
    if pos.size and pos.max() / pos.min() > 10:
        ax.hist(pos, bins=np.geomspace(pos.min(), pos.max(), 40), color="tab:blue", alpha=0.8)
        ax.set_xscale("log")
    else:
        ax.hist(v, bins=40, color="tab:blue", alpha=0.8)
    ax.set(xlabel=sweep_plots.METRIC_LABELS["rms_error"], ylabel="samples",
           title=f"rms_error over {v.size} samples")
    return fig


# ---------------------------------------------------------------- entry point

def make_report(out_dir, *, chatter_limit: float | None = None, dpi: int = plots.DPI) -> Path:
    """Draw the report of a results folder; returns the path of report.html.

    out_dir: a folder written by `smojax run` or `smojax sweep` (complete or not).
    chatter_limit: the best-setting table's limit on median chatter_tv [1/s] (default: the config's
    `sweep.chatter_limit`, else `default_chatter_limit`, the median over the grid).
    Raises FileNotFoundError (no such folder, or a folder with none of the results files) or
    ValueError (a file, not a folder).
    """
    f = read_folder(out_dir)
    doc, title = _run_report(f, dpi) if f.kind == "run" else _sweep_report(f, dpi, chatter_limit)
    from . import __version__

    doc.p(f"Drawn by `smojax report` (smojax {__version__}) from the files of this folder.")
    from .results import write_text

    write_text(f.path / "report.md", render_md(doc))
    out = f.path / "report.html"
    write_text(out, render_html(doc, f.path, title))
    return out
