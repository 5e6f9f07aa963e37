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

import json
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from smojax.engine import distributed
from smojax.engine import store as results
from smojax.config import Config, ConfigError, without_other_laws
from smojax.config.compare import CompareSpec, parse_compare
from smojax.study.plan import plan
from smojax.study.sweep import run_sweep

MARKER = "compare.json"


@dataclass
class CompareResult:
    samples: pd.DataFrame | None
    summary: pd.DataFrame | None
    meta: dict
    out: Path


def law_dir(out: Path, law: str) -> Path:
    return out / "laws" / law


def _check_folder(out: Path, cfg: Config, resume: bool, overwrite: bool) -> None:
    if resume and overwrite:
        raise ConfigError("--resume and --overwrite contradict each other; choose one")
    marker = out / MARKER
    if resume and marker.is_file():
        saved = without_other_laws(json.loads(marker.read_text())["config"])
        if json.dumps(results.jsonable(saved), sort_keys=True) != json.dumps(results.jsonable(cfg.to_dict()),
                                                                             sort_keys=True):
            raise ConfigError(f"--resume: {out} was started with a different comparison config; resume with the "
                              "same config and --set, or choose a new --out")
        return
    if resume and out.is_dir() and any(out.iterdir()):
        raise results.ResultsExistError(f"{out} is not a law comparison folder (no {MARKER}); cannot --resume it")
    results.check_target(out, overwrite=overwrite, kind="sweep")
    if overwrite and out.is_dir() and any(out.iterdir()) and not marker.is_file():
        raise results.ResultsExistError(f"--overwrite: {out} is not a law comparison folder (no {MARKER}); "
                                        "not deleting it")


def combine(spec: CompareSpec, sweeps: dict) -> tuple[pd.DataFrame, pd.DataFrame]:
    """One table of every variant's rows and one of every variant's summary, the compared key as a
    column."""
    key = spec.key
    parts, summ = [], []
    for law, res in sweeps.items():
        s = res.samples.copy()
        s.insert(0, "scenario", s["sample"] % spec.scenarios)
        s.insert(0, key, law)
        parts.append(s)
        m = res.summary.copy()
        m.insert(0, key, law)
        summ.append(m)
    return pd.concat(parts, ignore_index=True), pd.concat(summ, ignore_index=True)


def run_compare(cfg: Config, out: Path, resume: bool = False, overwrite: bool = False, chunk_size: int | None = None,
                dtype: str | None = None, resume_command: str | None = None, progress: bool = True,
                stream=None, warnings: list[str] | None = None) -> CompareResult:
    """Run (or finish, with `resume`) every law's study of the comparison `cfg` into `out`, then
    write the stacked tables. In a multi-process run every process calls this; process 0 writes."""
    out, stream = Path(out), sys.stderr if stream is None else stream  # the stderr of the call, not of the import
    spec = parse_compare(cfg)
    laws = spec.variants
    for law_cfg in laws.values():  # every variant's study checked (`plan`) before anything is written or run
        plan(law_cfg, chunk_size, dtype)
    key = spec.key
    lead = distributed.cluster().is_coordinator
    final, staging = out, None
    if lead:
        _check_folder(out, cfg, resume, overwrite)
        if overwrite and out.is_dir() and any(out.iterdir()):  # computed apart; the old one goes at the end
            staging = out = results.make_staging(out)
        out.mkdir(parents=True, exist_ok=True)
        results.claim(out, "compare", [MARKER, "config.toml", "meta.json", "samples.parquet", "summary.csv",
                                       *(f"laws/{law}" for law in laws)])
        results.write_json(out / MARKER, {"config": cfg.to_dict(), "compared": key, "laws": list(laws)})
        results.write_config(out, cfg)
    try:
        return _run_laws(cfg, spec, out, final, staging, lead, resume, chunk_size, dtype, resume_command,
                         progress, stream, warnings)
    except BaseException:
        if staging is not None:
            shutil.rmtree(staging, ignore_errors=True)
        raise


def _run_laws(cfg: Config, spec: CompareSpec, out, final, staging, lead, resume, chunk_size, dtype, resume_command,
              progress, stream, warnings=None):
    laws, key = spec.variants, spec.key
    sweeps = {}
    for law, law_cfg in laws.items():
        d = law_dir(out, law)
        again = resume and (d / "study.json").is_file()
        sweeps[law] = run_sweep(law_cfg, d, resume=again, chunk_size=chunk_size, dtype=dtype,
                                resume_command=resume_command, progress=progress, stream=stream)
    if not lead:
        return CompareResult(samples=None, summary=None, meta={}, out=out)
    samples, summary = combine(spec, sweeps)
    results.write_parquet(out / "samples.parquet", samples)
    results.write_text(out / "summary.csv", summary.to_csv(index=False))
    common = list(spec.common_grid)
    law_meta = {law: {k: r.meta.get(k) for k in ("n_samples", "grid", "grid_scale", "compile_seconds", "run_seconds",
                                                 "n_diverged", "warning", "stability_limit")}
                | {"own_grid": [k for k in r.meta["grid"] if k not in common]}
                | ({"convergence": r.meta["convergence"]} if "convergence" in r.meta else {})  # sweep_convergence
                for law, r in sweeps.items()}
    first = next(iter(sweeps.values())).meta
    meta = results.meta(cfg, dtype=first.get("dtype"), kind="compare", compared=key, scheme=cfg.solver.scheme,
                        warnings=list(warnings or []),
                        dt=cfg.solver.dt, t_final=cfg.solver.t_final, steps=first.get("steps"),
                        laws=law_meta,
                        common_grid={k: first["grid"][k] for k in common},
                        random=first.get("random"), n_per_point=first.get("n_per_point"),
                        scenarios=spec.scenarios,
                        n_samples=int(len(samples)), n_diverged=int(samples["diverged"].sum()),
                        compile_seconds=sum(r.meta["compile_seconds"] for r in sweeps.values()),
                        run_seconds=sum(r.meta["run_seconds"] for r in sweeps.values()),
                        m1=first.get("m1"), gamma2=first.get("gamma2"), reference=spec.reference,
                        complete=True)
    results.write_json(out / "meta.json", meta)
    if staging is not None:
        results.replace_dir(staging, final)
    return CompareResult(samples=samples, summary=summary, meta=meta, out=final)
