"""`smojax run`: one scenario with its decimated trace, metrics and report."""
from __future__ import annotations

import shutil
import sys
import time
from dataclasses import dataclass
from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np
import pandas as pd

from smojax.engine import store as results
from smojax.engine.programs import compile_program
from smojax.numerics import float64
from smojax.config import Config
from smojax.config.experiment import Experiment
from smojax.study import memory
from smojax.dynamics.metrics import NAMES


@dataclass
class RunResult:
    metrics: dict
    trace: pd.DataFrame
    meta: dict
    warning: str | None
    out: Path | None


def trace_frame(exp: Experiment, trace: dict) -> pd.DataFrame:
    """Trace dict of the scan → DataFrame: t, fault, fault_hat, σ's, u, d, x, x̂ = T⁻¹ẑ, z = Tx, ẑ."""
    tr = {k: np.asarray(v) for k, v in trace.items()}
    x, zh = tr.pop("x"), tr.pop("zhat")
    dec = exp.decoupled
    cols = {k: tr[k] for k in ("t", "fault", "fault_hat", "sigma1", "sigma2", "u", "d")}
    n = x.shape[1]
    xh, z = zh @ dec.Tinv.T, x @ dec.T.T
    for i in range(n):
        cols[f"x{i + 1}"] = x[:, i]
        cols[f"x{i + 1}_hat"] = xh[:, i]
    for i in range(n):
        cols[f"z{i + 1}"] = z[:, i]
        cols[f"z{i + 1}_hat"] = zh[:, i]
    return pd.DataFrame(cols)


def simulate_run(exp: Experiment):
    """Compile and run the single scenario in float64; returns (metrics, trace DataFrame, timings)."""
    R = exp.record_every()
    n_steps = exp.n_steps
    with float64():
        n = (n_steps // R) * R
        sim = exp.simulator(n_steps=n, record_every=R)
        params = exp.base_params()
        t0 = time.perf_counter()
        compiled = compile_program(sim, (params,), key=dict(program="run", cfg=exp.cfg, n_steps=n, record_every=R))
        t1 = time.perf_counter()
        m, tr = compiled(params)
        jax.block_until_ready(m)
        t2 = time.perf_counter()
    metrics = {k: (bool(m[k]) if k == "diverged" else float(m[k])) for k in NAMES}  # the table's order
    return metrics, trace_frame(exp, tr), dict(compile_seconds=t1 - t0, run_seconds=t2 - t1, steps=n_steps)


def run(cfg: Config, out: Path | None, overwrite: bool = False, finish: Callable[[Path], object] | None = None,
        stream=None, check_convergence: bool = False, warnings: list[str] | None = None) -> RunResult:
    """Run one scenario and write its results folder (config.toml, meta.json, trace.parquet,
    metrics.json, and what `finish(folder)` adds: the CLI passes the report). Everything is checked before anything
    is written; the folder appears complete or not at all. `check_convergence` reruns the metrics at
    dt/2 and dt/4 (smojax/study/convergence.py) and adds metrics.json's "convergence". `warnings`: the
    pre-run warnings already printed (`checks.admissibility`), recorded in meta.json; without them the
    step-size / noise warning is printed here and recorded."""
    stream = sys.stderr if stream is None else stream
    exp = Experiment(cfg)
    exp.design  # builds system, decoupling and design: bad input fails here
    cfg = exp.cfg  # with the gains the design synthesized
    n_rec, cols = exp.n_steps // exp.record_every(), memory.trace_floats(exp)
    memory.check(2 * n_rec * cols * 8, f"{n_rec:,} recorded steps × {cols} trace columns × 8 bytes, on the device "
                 "and in the table", "shorten solver.t_final, or record fewer steps (output.record_dt = a multiple "
                 "of solver.dt)")
    if out is not None:
        results.check_target(Path(out), overwrite=overwrite)  # refused or read-only: before simulating
    warn = exp.warning()
    if warn and warnings is None:
        print(f"warning: {warn}", file=stream)
    metrics, df, timing = simulate_run(exp)
    if check_convergence:
        from smojax.study.convergence import check

        metrics["convergence"] = check(cfg, metrics)
    meta = results.meta(cfg, dtype="float64", kind="run", scheme=cfg.solver.scheme, warning=warn,
                        warnings=list(warnings) if warnings is not None else ([warn] if warn else []), **timing)
    if out is not None:
        out = Path(out)
        results.check_target(out, overwrite=overwrite)  # again: the folder may have changed meanwhile
        staging = results.make_staging(out)
        try:
            results.claim(staging, "run")
            results.write_config(staging, cfg)
            results.write_json(staging / "meta.json", meta)
            results.write_json(staging / "metrics.json", metrics)
            results.write_parquet(staging / "trace.parquet", df)
            results.publish(staging, out, "run", finish)
        except BaseException:
            shutil.rmtree(staging, ignore_errors=True)
            raise
    return RunResult(metrics=metrics, trace=df, meta=meta, warning=warn, out=out)
