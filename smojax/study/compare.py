"""Variants of a static config key side by side, on identical samples: a study with a
`[sweep.compare]` table. The comparable keys (`COMPARABLE`): `observer.injection` (the injection
laws, `injection.INJECTIONS`) and `observer.discretisation` (a sampled observer's discretisations,
`sampled.DISCRETISATIONS`).

    [sweep.compare]
    "observer.injection" = ["smooth", "saturation", "super_twisting"]
    [sweep.variant.smooth.grid]             # grid dimensions of one variant only
    "observer.delta3" = { logspace = [1e-3, 0.3, 6] }
    [sweep.variant.super_twisting.set]      # config keys fixed for one variant
    "observer.k1" = [5.1, 2.2]
    "observer.k2" = [64.0, 74.0]
    [sweep.grid]                            # common to every variant: the scenarios
    "noise.amplitude" = [0.0, 1e-3]
    [sweep.random]
    "disturbance.phase[0,1]" = { uniform = [0.0, 6.283185307179586] }

`[sweep.law.<name>]` is the same table under its older name (one of the two spellings per file).

Each variant is a study of its own, one compiled program, computed by `run_sweep` into
`laws/<variant>/` (so each resumes on its own). Its grid is the variant's own dimensions (slowest)
followed by the common ones, and `sweep.scenarios` is the number of common grid points × n_per_point:
its sample i takes the random draws and the noise of scenario i mod scenarios (`study.Study.sample`),
so every variant and every setting of a variant meet the same disturbances, noise and plant draws,
bit for bit.

The folder then holds, besides `laws/`:
  compare.json      the comparison's config (what --resume checks), the compared key and the variants
  config.toml       the comparison's config
  samples.parquet   every variant's rows: the compared key (e.g. `observer.injection`), `scenario`,
                    sample, grid_point, the variant's own grid columns (empty for the others), the
                    common columns, metrics
  summary.csv       every variant's summary (`analysis.summarize`) with the compared key's column
  meta.json         kind = "compare", `compared` (the key), the variants (`laws`), their grids,
                    timings and samples
"""
from __future__ import annotations

import copy
import json
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from smojax.engine import distributed
from smojax.engine import store as results
from smojax.config import ConfigError, set_key, validate, without_other_laws
from smojax.registry import check_keys
from smojax.config.experiment import Experiment
from smojax.dynamics.injection import INJECTIONS
from smojax.dynamics.sampled import DISCRETISATIONS
from smojax.config.study import parse_study
from smojax.study.plan import plan
from smojax.study.sweep import run_sweep

LAW_KEYS = ("grid", "set")
MARKER = "compare.json"
VARIANT_TABLES = ("variant", "law")  # [sweep.variant.<name>], and its older name [sweep.law.<name>]


@dataclass(frozen=True)
class Comparable:
    """A static config key whose values a comparison sets side by side: the registry that holds its
    names and the noun the report uses for one of them."""

    key: str
    registry: object
    noun: str          # "law", "discretisation": the report's headings and column labels
    plural: str


COMPARABLE = {c.key: c for c in (
    Comparable("observer.injection", INJECTIONS, "law", "laws"),
    Comparable("observer.discretisation", DISCRETISATIONS, "discretisation", "discretisations"),
)}
COMPARE_KEY = "observer.injection"  # the default (a folder from before `compared` was recorded)
REFERENCE_KEYS = ("rms_error", "within", "source")


def reference(sw: dict) -> dict | None:
    """`sweep.reference = { rms_error = …, within = 2.0, source = "…" }`: a number measured elsewhere
    (e.g. the continuous observer) that the report holds every variant's median rms_error against:
    per variant, the last level of the panels' dimension whose median stays within `within` × it."""
    ref = sw.get("reference")
    if ref is None:
        return None
    if not isinstance(ref, dict):
        raise ConfigError(f"'sweep.reference' = {ref!r} must be a table, e.g. reference = {{ rms_error = 0.05, "
                          "within = 2.0, source = \"results/…\" }}")
    check_keys(ref, REFERENCE_KEYS, "sweep.reference")
    for k, need in (("rms_error", True), ("within", False)):
        v = ref.get(k)
        if (v is None and need) or (v is not None and (isinstance(v, bool) or not isinstance(v, (int, float))
                                                        or not v > 0)):
            raise ConfigError(f"'sweep.reference.{k}' = {v!r} must be a number > 0")
    if not isinstance(ref.get("source", ""), str):
        raise ConfigError("'sweep.reference.source' must be a string (where the reference number comes from)")
    return dict(rms_error=float(ref["rms_error"]), within=float(ref.get("within", 2.0)), source=ref.get("source", ""))


@dataclass
class CompareResult:
    samples: pd.DataFrame | None
    summary: pd.DataFrame | None
    meta: dict
    out: Path


def is_comparison(cfg: dict) -> bool:
    return "compare" in (cfg.get("sweep") or {})


def compared(cfg: dict) -> Comparable:
    """The comparable key of a comparison config's [sweep.compare] (checked: exactly one known key)."""
    cmp = cfg["sweep"]["compare"]
    keys = " or ".join(f"'{c.key}' = [{c.noun}, ...]" for c in COMPARABLE.values())
    if not isinstance(cmp, dict) or len(cmp) != 1 or next(iter(cmp)) not in COMPARABLE:
        raise ConfigError(f"[sweep.compare] takes one key, {keys}; got {cmp!r}")
    return COMPARABLE[next(iter(cmp))]


def compared_key(meta: dict) -> str:
    """The compared key of a comparison folder's meta.json (older folders compared injection laws)."""
    return (meta or {}).get("compared") or COMPARE_KEY


def variant_tables(sw: dict) -> tuple[str, dict]:
    """(the spelling used, {variant: its table}) of [sweep.variant.<name>] or [sweep.law.<name>]."""
    used = [t for t in VARIANT_TABLES if t in sw]
    if len(used) > 1:
        raise ConfigError("[sweep.variant.<name>] and [sweep.law.<name>] are two spellings of the same tables; "
                          "use one of them")
    name = used[0] if used else VARIANT_TABLES[0]
    per = sw.get(name, {}) or {}
    if not isinstance(per, dict):
        raise ConfigError(f"sweep.{name} must be a table: [sweep.{name}.<name>.grid] / [sweep.{name}.<name>.set]")
    return name, per


def law_configs(cfg: dict) -> dict[str, dict]:
    """{variant: the config of its study}: the common [sweep] with the variant's own grid first, its
    `set` keys applied, `sweep.scenarios` = common grid points × n_per_point. Every check of the
    tables happens here, before anything runs."""
    sw = cfg["sweep"]
    what = compared(cfg)
    key = what.key
    laws = sw["compare"][key]
    if not isinstance(laws, list) or not laws or len(set(map(str, laws))) != len(laws):
        raise ConfigError(f"sweep.compare.'{key}' must be a list of distinct {what.noun} names, got {laws!r}")
    for law in laws:
        what.registry[law]  # an unregistered name: ConfigError with the registered ones
    tab, per_law = variant_tables(sw)
    for law, table in per_law.items():
        if law not in laws:
            raise ConfigError(f"[sweep.{tab}.{law}]: '{law}' is not compared (sweep.compare lists {laws})")
        bad = [k for k in table if k not in LAW_KEYS]
        if bad:
            raise ConfigError(f"[sweep.{tab}.{law}]: unknown key(s) {bad}; use [sweep.{tab}.{law}.grid] for its own "
                              f"grid dimensions and [sweep.{tab}.{law}.set] for config keys fixed for it")
        for k in (table.get("grid") or {}):
            if k in (sw.get("grid") or {}) or k in (sw.get("random") or {}):
                raise ConfigError(f"[sweep.{tab}.{law}.grid]: '{k}' is also a common dimension of [sweep]")
    reference(sw)
    common = {k: v for k, v in sw.items() if k not in ("compare", "reference", *VARIANT_TABLES)}
    exp = Experiment(dict(cfg, sweep=common))
    scenarios = parse_study(dict(cfg, sweep=common), exp.base_params()).n_samples
    out = {}
    for law in laws:
        table = per_law.get(law, {})
        raw = copy.deepcopy({k: v for k, v in cfg.items() if k != "sweep"})
        for k, value in ({key: law} | (table.get("set") or {})).items():
            if k.startswith("sweep"):
                raise ConfigError(f"[sweep.{tab}.{law}.set]: '{k}' is a sweep key; put it in [sweep]")
            set_key(raw, k, value)
        law_cfg = validate(raw)
        law_cfg["name"] = f"{cfg.get('name', 'compare')}-{law}"
        law_cfg["sweep"] = dict(common, scenarios=scenarios, grid={**(table.get("grid") or {}), **(common.get("grid") or {})})
        out[law] = law_cfg
    return out


def law_dir(out: Path, law: str) -> Path:
    return out / "laws" / law


def _check_folder(out: Path, cfg: dict, resume: bool, overwrite: bool) -> None:
    if resume and overwrite:
        raise ConfigError("--resume and --overwrite contradict each other; choose one")
    marker = out / MARKER
    if resume and marker.is_file():
        saved = without_other_laws(json.loads(marker.read_text())["config"])
        if json.dumps(results.jsonable(saved), sort_keys=True) != json.dumps(results.jsonable(cfg), sort_keys=True):
            raise ConfigError(f"--resume: {out} was started with a different comparison config; resume with the "
                              "same config and --set, or choose a new --out")
        return
    if resume and out.is_dir() and any(out.iterdir()):
        raise results.ResultsExistError(f"{out} is not a law comparison folder (no {MARKER}); cannot --resume it")
    results.check_target(out, overwrite=overwrite, kind="sweep")
    if overwrite and out.is_dir() and any(out.iterdir()) and not marker.is_file():
        raise results.ResultsExistError(f"--overwrite: {out} is not a law comparison folder (no {MARKER}); "
                                        "not deleting it")


def combine(laws: dict[str, dict], sweeps: dict, key: str = COMPARE_KEY) -> tuple[pd.DataFrame, pd.DataFrame]:
    """One table of every variant's rows and one of every variant's summary, the compared `key` as a
    column."""
    parts, summ = [], []
    for law, res in sweeps.items():
        s = res.samples.copy()
        s.insert(0, "scenario", s["sample"] % laws[law]["sweep"]["scenarios"])
        s.insert(0, key, law)
        parts.append(s)
        m = res.summary.copy()
        m.insert(0, key, law)
        summ.append(m)
    return pd.concat(parts, ignore_index=True), pd.concat(summ, ignore_index=True)


def run_compare(cfg: dict, out: Path, resume: bool = False, overwrite: bool = False, chunk_size: int | None = None,
                dtype: str | None = None, resume_command: str | None = None, progress: bool = True,
                stream=sys.stderr, warnings: list[str] | None = None) -> CompareResult:
    """Run (or finish, with `resume`) every law's study of the comparison `cfg` into `out`, then
    write the stacked tables. In a multi-process run every process calls this; process 0 writes."""
    out = Path(out)
    laws = law_configs(cfg)
    for law_cfg in laws.values():  # every variant's study checked (`plan`) before anything is written or run
        plan(law_cfg, chunk_size, dtype)
    key = compared(cfg).key
    lead = distributed.cluster().is_coordinator
    final, staging = out, None
    if lead:
        _check_folder(out, cfg, resume, overwrite)
        if overwrite and out.is_dir() and any(out.iterdir()):  # computed apart; the old one goes at the end
            staging = out = results.make_staging(out)
        out.mkdir(parents=True, exist_ok=True)
        results.claim(out, "compare", [MARKER, "config.toml", "meta.json", "samples.parquet", "summary.csv",
                                       *(f"laws/{law}" for law in laws)])
        results.write_json(out / MARKER, {"config": cfg, "compared": key, "laws": list(laws)})
        results.write_config(out, cfg)
    try:
        return _run_laws(cfg, laws, key, out, final, staging, lead, resume, chunk_size, dtype, resume_command,
                         progress, stream, warnings)
    except BaseException:
        if staging is not None:
            shutil.rmtree(staging, ignore_errors=True)
        raise


def _run_laws(cfg, laws, key, out, final, staging, lead, resume, chunk_size, dtype, resume_command, progress, stream,
              warnings=None):
    sweeps = {}
    for law, law_cfg in laws.items():
        d = law_dir(out, law)
        again = resume and (d / "study.json").is_file()
        sweeps[law] = run_sweep(law_cfg, d, resume=again, chunk_size=chunk_size, dtype=dtype,
                                resume_command=resume_command, progress=progress, stream=stream)
    if not lead:
        return CompareResult(samples=None, summary=None, meta={}, out=out)
    samples, summary = combine(laws, sweeps, key)
    results.write_parquet(out / "samples.parquet", samples)
    results.write_text(out / "summary.csv", summary.to_csv(index=False))
    common = list(cfg["sweep"].get("grid") or {})
    law_meta = {law: {k: r.meta.get(k) for k in ("n_samples", "grid", "grid_scale", "compile_seconds", "run_seconds",
                                                 "n_diverged", "warning", "stability_limit")}
                | {"own_grid": [k for k in r.meta["grid"] if k not in common]}
                | ({"convergence": r.meta["convergence"]} if "convergence" in r.meta else {})  # sweep_convergence
                for law, r in sweeps.items()}
    first = next(iter(sweeps.values())).meta
    meta = results.meta(cfg, dtype=first.get("dtype"), kind="compare", compared=key, scheme=cfg["solver"]["scheme"],
                        warnings=list(warnings or []),
                        dt=cfg["solver"]["dt"], t_final=cfg["solver"]["t_final"], steps=first.get("steps"),
                        laws=law_meta,
                        common_grid={k: first["grid"][k] for k in common},
                        random=first.get("random"), n_per_point=first.get("n_per_point"),
                        scenarios=next(iter(laws.values()))["sweep"]["scenarios"],
                        n_samples=int(len(samples)), n_diverged=int(samples["diverged"].sum()),
                        compile_seconds=sum(r.meta["compile_seconds"] for r in sweeps.values()),
                        run_seconds=sum(r.meta["run_seconds"] for r in sweeps.values()),
                        m1=first.get("m1"), gamma2=first.get("gamma2"), reference=reference(cfg["sweep"]),
                        complete=True)
    results.write_json(out / "meta.json", meta)
    if staging is not None:
        results.replace_dir(staging, final)
    return CompareResult(samples=samples, summary=summary, meta=meta, out=final)
