"""Reading a results folder for the report: what kind of folder it is (`read_folder`), its meta.json
and config.toml, its tables (`read_run_tables`, `read_sweep_tables`), what is missing from it, and
the study it describes, in words (`describe_system`, `versions`, `devices`, `missing_section`).

Run folders (meta.json kind = "run") hold config.toml, meta.json, metrics.json, trace.parquet.
Sweep folders (kind = "sweep") hold config.toml, meta.json, samples.parquet and summary.csv; an
interrupted study may hold only chunks/*.parquet (the sample rows are then read from the chunks).
"""
from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from smojax.config import SCHEMA, read_toml
from smojax.registry import ConfigError
from smojax.study.analysis import fmt
from smojax.model.plants import PLANTS
from smojax.report.doc import Doc
from smojax.engine import store
from smojax.engine.store import read_marker

MARKERS = ("config.toml", "meta.json", "metrics.json", "trace.parquet", "samples.parquet", "summary.csv")

@dataclass
class Folder:
    """What a results folder holds: its kind (as its marker or meta.json records it: "run", "sweep",
    "compare", "tune"), meta, config, and what is missing."""
    path: Path
    kind: str
    meta: dict
    cfg: dict
    missing: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    written: list[str] = field(default_factory=list)  # tables the report rebuilt (for the folder's marker)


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
    chunks = sorted(store.chunk_dir(path).glob("*.parquet"))
    if not any((path / m).exists() for m in MARKERS) and not chunks:
        raise FileNotFoundError(
            f"{str(path)!r} is not a smojax results folder: it holds none of {', '.join(MARKERS)} "
            "or chunks/*.parquet")
    missing, notes = [], []
    meta = _read_json(path / "meta.json", missing, notes)
    cfg = {}
    if (path / "config.toml").is_file():
        try:
            cfg = read_toml((path / "config.toml").read_text(errors="replace"), "config.toml")
        except ConfigError as exc:
            notes.append(f"config.toml does not parse ({exc}); the study description is incomplete.")
    else:
        missing.append("config.toml (the resolved config: the study description is incomplete)")
    marker = read_marker(path)
    kind = marker.get("kind") if marker is not None else meta.get("kind")
    if kind is None:  # a folder from before the marker and the kind in meta.json
        if (path / "trace.parquet").exists() or (path / "metrics.json").exists():
            kind = "run"
        elif (path / "samples.parquet").exists() or (path / "summary.csv").exists() or chunks or "sweep" in cfg:
            kind = "sweep"
        else:
            kind = "run"
        notes.append(f"meta.json does not say what kind of folder this is; taken as a {kind} from its files.")
    return Folder(path=path, kind=kind, meta=meta, cfg=cfg, missing=missing, notes=notes)


def config_or_default(cfg: dict, key: str):
    """`config_value`, or the schema's default where an old or partial config.toml leaves the key out
    (what the config would have held)."""
    v = config_value(cfg, key)
    if v is None:
        section, name = key.split(".", 1)
        v = SCHEMA[section][name][1]
    return v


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



def read_run_tables(f: Folder) -> tuple[dict, pd.DataFrame | None]:
    """(metrics.json, trace.parquet) of a run folder; what is missing or unreadable goes to f."""
    metrics, trace, path = {}, None, f.path
    if (path / "metrics.json").is_file():
        try:
            metrics = json.loads((path / "metrics.json").read_text())
        except json.JSONDecodeError as exc:
            f.notes.append(f"metrics.json is not valid JSON ({exc}).")
    else:
        f.missing.append("metrics.json (the run's metrics)")
    if (path / "trace.parquet").is_file():
        trace = pd.read_parquet(path / "trace.parquet")
        if trace.empty or not {"t", "fault", "fault_hat"} <= set(trace.columns):
            f.notes.append("trace.parquet lacks the columns t, fault, fault_hat: no figures.")
            trace = None
    else:
        f.missing.append("trace.parquet (the recorded trajectories: no figures can be drawn)")
    return metrics, trace


SUMMARY_COLUMNS = ("grid_point", "n_samples", "diverged_fraction", "rms_error_p50", "chatter_tv_p50")


def _read_parquet(path: Path, f: Folder, what: str) -> pd.DataFrame | None:
    """A table with a sample and a grid_point column, or None (with a note) when it is damaged."""
    try:
        df = pd.read_parquet(path)
    except Exception as exc:  # noqa: BLE001  (truncated, not parquet: the report goes on without it)
        f.notes.append(f"{what} is damaged ({type(exc).__name__}: {str(exc)[:120]}).")
        return None
    if not {"sample", "grid_point"} <= set(df.columns):
        f.notes.append(f"{what} lacks the columns sample and grid_point; it is ignored.")
        return None
    return df


def _read_chunks(path: Path, f: Folder) -> pd.DataFrame | None:
    parts = []
    for _, c in sorted(store.chunk_files(path).items()):
        df = _read_parquet(c, f, f"{store.CHUNKS}/{c.name}")
        if df is not None:
            parts.append(df)
    if not parts:
        return None
    rows = pd.concat(parts, ignore_index=True).drop_duplicates("sample").sort_values("sample", ignore_index=True)
    return rows


def read_sweep_tables(f: Folder) -> tuple[pd.DataFrame | None, pd.DataFrame | None]:
    """(samples, summary) of a sweep folder: samples.parquet, else (missing, damaged, or with fewer
    rows than the chunks) the rows of chunks/*.parquet; summary.csv as written, or None where it is
    missing or damaged (the report then computes it from the rows). What is missing goes to f.
    A samples.parquet rebuilt from chunks that hold every sample of the study is written back."""
    path = f.path
    samples = summary = None
    n_all = f.meta.get("n_samples") if isinstance(f.meta.get("n_samples"), int) else None
    if (path / "samples.parquet").is_file():
        samples = _read_parquet(path / "samples.parquet", f, "samples.parquet")
    if samples is None or (n_all is not None and len(samples) < n_all):
        chunks = _read_chunks(path, f)
        if chunks is not None and (samples is None or len(chunks) > len(samples)):
            had = (path / "samples.parquet").is_file()
            samples = chunks
            whole = n_all is not None and np.array_equal(samples["sample"].to_numpy(), np.arange(n_all))
            if whole:
                from smojax.engine.store import write_parquet

                write_parquet(path / "samples.parquet", samples)
                f.written.append("samples.parquet")
                f.notes.append(f"samples.parquet was {'damaged or incomplete' if had else 'missing'}; it was "
                               f"rebuilt from the {n_all} rows of chunks/.")
            else:
                f.missing.append("samples.parquet: the rows were read from the chunk files in chunks/")
        elif samples is None:
            f.missing.append("samples.parquet (and no readable chunks/*.parquet): the per-sample rows")
    if (path / "summary.csv").is_file():
        try:
            summary = pd.read_csv(path / "summary.csv")
        except Exception as exc:  # noqa: BLE001  (damaged: computed again from the rows)
            f.notes.append(f"summary.csv is damaged ({type(exc).__name__}); it is computed again from the rows.")
            summary = None
        if summary is not None and not set(SUMMARY_COLUMNS) <= set(summary.columns):
            f.notes.append("summary.csv lacks the columns of a summary (damaged); it is computed again from "
                           "the rows.")
            summary = None
    else:
        f.missing.append("summary.csv: " + ("computed here from the sample rows" if samples is not None
                                            else "no summary can be computed"))
    return samples, summary


# ---------------------------------------------------------------- the study, in words
def versions(meta: dict) -> str:
    """The package versions meta.json records, on one line."""
    keys = ("smojax", "jax", "numpy", "scipy", "pandas", "python")
    v = [f"{k} {meta[k]}" for k in keys if k in meta]
    return ", ".join(v) if v else "not recorded"


def devices(meta: dict) -> str:
    """The devices (and backend) meta.json records, on one line."""
    d = meta.get("devices")
    if isinstance(d, list):
        d = ", ".join(map(str, d))
    b = meta.get("backend")
    return f"{d or 'not recorded'}" + (f" (backend {b})" if b else "")


def seconds(v) -> str:
    return f"{v:.3g} s" if isinstance(v, (int, float)) and math.isfinite(v) else "not recorded"


def _missing_meta(meta: dict, keys) -> list[str]:
    return [k for k in keys if k not in meta]


def describe_plant(kind, plant: dict | None) -> list[str]:
    """The plant in words: its name, docstring, states, outputs and parameters as meta.json records
    them (`plants.describe`), else the registered kind's description."""
    if not plant:
        return [f"**System**: {PLANTS[kind].description if kind in PLANTS else kind or 'not recorded'}."]
    doc = " ".join(str(plant.get("doc") or "").strip().split("\n\n")[0].split())  # its first paragraph
    lines = [f"**System**: `{plant.get('name')}`" + (f" ({kind})" if kind else "") + (f": {doc}" if doc else ".")]
    sig = [f"states x = [{', '.join(plant.get('states') or [])}]", f"outputs y = [{', '.join(plant.get('outputs') or [])}]"]
    if plant.get("params"):
        sig.append("parameters " + ", ".join(f"{k} = {fmt(v)}" for k, v in plant["params"].items()))
    if plant.get("own_input"):
        sig.append("input u(t, y) from the plant (not [input])")
    lines.append("**Plant signals**: " + "; ".join(sig) + ".")
    if plant.get("model"):
        lines.append(f"**Model**: `{plant['model']}`, SHA-256 `{str(plant.get('model_sha256'))[:16]}…`.")
    return lines


def describe_system(cfg: dict, meta: dict | None = None) -> list[str]:
    """Bullet lines: plant, observer design, fault, disturbance, noise, solver, metric window (what
    the config states; keys it lacks are left out). The plant is described from meta.json's
    `plant` record where there is one (`describe_plant`)."""
    if not cfg:
        return ["(config.toml missing: the system and design cannot be described)"]

    def parts(pairs):
        return ", ".join(f"{lab} = {fmt(v) if isinstance(v, (int, float)) else v}"
                         for lab, v in pairs if v is not None)

    g = lambda k: config_value(cfg, k)  # noqa: E731
    kind = g("system.kind")
    lines = describe_plant(kind, (meta or {}).get("plant"))
    if g("design.synthesized"):
        lines.append(f"**Gains synthesized by smojax**: {g('design.synthesized')}.")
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
    lsb, bias, delay = g("sensor.lsb"), g("sensor.bias"), g("sensor.delay")
    sensor = [f"quantisation lsb = {fmt(lsb) if isinstance(lsb, (int, float)) else '[' + ', '.join(map(fmt, lsb)) + ']'}"
              if np.any(np.asarray(lsb if lsb is not None else 0.0, float) > 0) else None,
              f"bias = {bias}" if np.any(np.asarray(bias if bias is not None else 0.0, float) != 0) else None,
              f"delay = {fmt(delay)} sensor samples" if delay else None]
    if any(sensor):
        lines.append("**Sensor**: " + ", ".join(x for x in sensor if x) + ".")
    if g("observer.implementation") == "sampled":
        lines.append(f"**Observer implementation**: sampled, Ts = {fmt(g('observer.sample_period'))} s, "
                     f"discretisation `{g('observer.discretisation')}` (where a study does not vary them).")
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


def study_name(f: Folder) -> str:
    """The study's name: meta.json's, else config.toml's, else the folder's."""
    return f.meta.get("name") or f.cfg.get("name") or f.path.name


def describe_study(doc: Doc, f: Folder) -> None:
    """The config's description, as the report's first paragraph (when it has one)."""
    if f.cfg.get("description"):
        doc.p(f.cfg["description"])


def missing_section(doc: Doc, f: Folder, meta_keys) -> None:
    """The section "What is missing": files the folder lacks, `meta_keys` meta.json lacks, notes."""
    lacking = _missing_meta(f.meta, meta_keys) if f.meta else []
    items = list(f.missing)
    if lacking:
        items.append("meta.json lacks: " + ", ".join(lacking))
    if items or f.notes:
        doc.h(2, "What is missing")
        doc.items(items + f.notes)

