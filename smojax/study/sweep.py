"""`smojax sweep`: a Monte-Carlo study, chunked, resumable, reproducible.

The study (`smojax.config.study`) maps a global sample index to its parameters; the engine
(`smojax.engine.runner`) runs a chunk of samples as one compiled `jit(vmap(simulate))` (the batching
of `solver.batching`: plain `jax.vmap`, or the structure-of-arrays layout). A chunk is a
function of its global sample indices only — `compute_chunk(c)` covers samples
[c·chunk_size, (c+1)·chunk_size) — so chunks can be computed in any order, by any process, on any
number of devices, and give the same rows.

One job per module: `plan` (the plan: `plan`, `Plan`, `study_bounds`), `chunks` (a chunk's compiled
runner and rows), `analysis` (the summary, shared with the report), `resume` (done chunks, the
folder check, the resume command), and this one: the loop over the chunks with its progress bar
(`run_sweep`).

Results folder:
  config.toml          the resolved config (with sweep.chunk_size and sweep.dtype filled in)
  study.json           the same config as JSON; --resume refuses a folder made from another config
  chunks/chunk_NNNNN.parquet   one per finished chunk, written atomically as it completes
  samples.parquet      sample, grid_point, one column per varied key, the metrics, diverged
  summary.csv          per grid point: grid values, n_samples, diverged_fraction, m_mean/std/p5/p50/p95,
                       then their intervals and failure probabilities (`analysis.summarize`)
  sensitivity.csv      with [sweep.sensitivity]: the Sobol indices (`sensitivity.indices`)
  meta.json            versions, devices, dtype, timings, grid, random, m1, stability limit, γ₂, complete
With `[sweep] convergence = { fraction = … }` (`sweep_convergence`), also convergence/ (the rerun
chunks at dt/2 and dt/4), convergence.parquet (a row per rerun sample), the verdict columns of
summary.csv and meta.json's "convergence".
"""
from __future__ import annotations

import json
import shutil
import sys
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import pandas as pd
from tqdm import tqdm

from smojax.engine import distributed
from smojax.engine import store as results
from smojax.numerics import float64
from smojax.study import sensitivity, sweep_convergence
from smojax.study import resume as sweep_resume
from smojax.study.analysis import summarize
from smojax.config import Config, ConfigError
from smojax.study.chunks import Engine
from smojax.study.plan import Plan, study_bounds
from smojax.study.resume import done_chunks


@dataclass
class SweepResult:
    samples: pd.DataFrame | None
    summary: pd.DataFrame | None
    meta: dict
    out: Path


# ---------------------------------------------------------------- computing chunks


# ---------------------------------------------------------------- the loop


@float64()  # the host-side draws and tables in float64 whatever the process's setting
def run_sweep(cfg: Config, out: Path, resume: bool = False, overwrite: bool = False, chunk_size: int | None = None,
              dtype: str | None = None, resume_command: str | None = None, devices=None, progress: bool = True,
              on_chunk: Callable[[int], None] | None = None, finish: Callable[[Path], object] | None = None,
              stream=None, warnings: list[str] | None = None) -> SweepResult:
    """Run (or finish, with `resume`) the study of `cfg` into the results folder `out`.

    Every finished chunk is in out/chunks before the next one is awaited, and meta.json is brought up
    to date after each; Ctrl-C stops cleanly, prints `resume_command` (default
    `sweep_resume.resume_command(out)`, with CONFIG for the config file) and re-raises
    KeyboardInterrupt. A write that fails (disk full, read-only) raises `results.ResultsWriteError`
    with the same hint. With `overwrite`, the new study is computed in a staging folder beside `out`
    and replaces the old one's files only when it is complete: until then (and after a Ctrl-C) the
    old study is untouched. `on_chunk(c)` is called after chunk c is written (tests use it to
    interrupt a study); with `progress`, a tqdm bar on `stream` shows samples/s and the ETA, and a
    last line says what this call computed. `finish(folder)`: called on the complete folder before it is final (the CLI draws the report).
    `devices`: default jax.devices(). `warnings`: the pre-run warnings (`checks.admissibility`), recorded
    in meta.json.

    In a multi-process run (`smojax.engine.distributed`) every process calls this; the chunks' samples are
    sharded over all processes' devices, and only process 0 touches `out` (it decides which chunks
    are missing, writes them and the tables); the others return a SweepResult without tables.
    """
    out = Path(out)
    stream = sys.stderr if stream is None else stream
    cluster = distributed.cluster()
    lead = cluster.is_coordinator
    if cluster.num_processes > 1:
        p, saved = sweep_resume.prepare_distributed(cfg, out, resume, overwrite, chunk_size, dtype)
    else:
        p, saved = sweep_resume.prepare(cfg, out, resume, overwrite, chunk_size, dtype)
    bounds = study_bounds(p)
    if lead and bounds["warning"]:
        print(f"warning: {bounds['warning']}", file=stream)
    staging = None
    work = out  # where this call writes: a staging folder when it replaces an existing study
    todo = prev = None
    if lead:
        if overwrite and out.is_dir() and any(out.iterdir()):
            staging = work = results.make_staging(out)
        try:
            if saved is None:
                sweep_resume.start_folder(work, p)
            else:
                results.claim(work, "sweep", ["study.json", "config.toml", "meta.json"])
            results.chunk_dir(work).mkdir(parents=True, exist_ok=True)
        except BaseException:  # no staging folder is left behind
            if staging is not None:
                shutil.rmtree(staging, ignore_errors=True)
            raise
        have = done_chunks(work, p)  # once: one listing and one footer per chunk file
        todo = [c for c in range(p.n_chunks) if c not in have]
        try:
            prev = json.loads((work / "meta.json").read_text()) if (work / "meta.json").is_file() else {}
        except ValueError:
            prev = {}  # a damaged meta.json is rewritten below
    todo = distributed.broadcast_chunks(todo, p.n_chunks)  # process 0's list on every process
    done = set(range(p.n_chunks)) - set(todo)
    prev = prev or {}
    sessions = [s for s in prev.get("sessions", []) if isinstance(s, dict)]
    session = dict(chunks=0, samples=0, compile_seconds=0.0, run_seconds=0.0)
    if todo:
        sessions.append(session)  # a call that computes nothing is no session
    static = {}
    engine = None
    bar = None
    verdicts = None  # the summary with the convergence verdict, once computed

    def write_meta(complete: bool, n_diverged=None):
        if not lead:
            return None
        if not static:
            static.update(results.meta(p.cfg, dtype=p.dtype, kind="sweep", scheme=p.cfg.solver.scheme,
                                       warnings=list(warnings or [])))
            if engine is not None:
                static["devices"] = [str(d) for d in engine.runner.devices]
                static["processes"] = cluster.num_processes
                static["device_info"] = distributed.devices_info(engine.runner.devices)  # all processes' devices
            elif prev.get("devices"):
                for k in ("devices", "processes", "device_info", "backend"):
                    if k in prev:
                        static[k] = prev[k]
        run_s = sum(s["run_seconds"] for s in sessions)
        n_run = sum(s["samples"] for s in sessions)
        m = dict(static)
        m.update(dt=p.cfg.solver.dt, t_final=p.cfg.solver.t_final, steps=p.n_steps,
                 n_samples=p.n_samples, n_grid_points=p.study.n_grid_points, n_per_point=p.study.n_per_point,
                 chunk_size=p.chunk_size, n_chunks=p.n_chunks, chunks_done=len(done),
                 # cumulative over every session that computed chunks in this folder (a chunk that
                 # was lost and recomputed counts twice); this session's are sessions[-1]
                 compile_seconds=sum(s["compile_seconds"] for s in sessions), run_seconds=run_s,
                 samples_computed=n_run,
                 samples_per_second=(n_run / run_s) if run_s > 0 else None,
                 sample_steps_per_second=(n_run * p.n_steps / run_s) if run_s > 0 else None,
                 grid={d.key: d.grid_values.tolist() for d in p.study.grid},
                 grid_scale={d.key: d.scale for d in p.study.grid},
                 random={d.key: d.spec() for d in p.study.random},
                 m1=bounds["m1"], stability_limit=bounds["stability_limit"], gamma2=bounds["gamma2"],
                 max_stability_ratio=bounds["max_ratio1"], warning=bounds["warning"],
                 n_diverged=n_diverged, complete=complete, sessions=sessions)
        if p.convergence is not None:
            m["convergence"] = sweep_convergence.meta_record(p, verdicts, sessions)
        results.write_json(work / "meta.json", m)
        return m

    def hint() -> str:
        if staging is not None:
            return f"the study in {out} is untouched (the new one was computed apart and is dropped)"
        return (f"{len(done)} of {p.n_chunks} chunks are saved in {results.chunk_dir(out)}; resume with:\n  "
                f"{resume_command or sweep_resume.resume_command(out)}")

    def drop_staging():
        if staging is not None:
            shutil.rmtree(staging, ignore_errors=True)

    try:
        if todo:
            engine = Engine(p, devices)
            session["compile_seconds"] = engine.runner.compile()
            write_meta(False)
            bar = tqdm(total=sum(len(p.chunk_samples(c)) for c in todo), unit="sample", disable=not (progress and lead),
                       file=stream, desc=f"{p.cfg.name} ({len(todo)} chunks)", smoothing=0.1,
                       dynamic_ncols=True)
            t0 = time.perf_counter()
            pending: deque = deque()
            queue = deque(todo)
            while queue or pending:
                # Keep one chunk in flight while the previous one is written (async dispatch).
                while queue and len(pending) < 2:
                    pending.append(engine.submit(queue.popleft()))
                c, df = engine.finish(pending.popleft())
                if lead:
                    results.write_parquet(results.chunk_path(work, c), df)
                done.add(c)
                session["chunks"] += 1
                session["samples"] += len(df)
                session["run_seconds"] = time.perf_counter() - t0
                write_meta(False)  # a killed study's partial report and run time are right
                bar.set_postfix_str(f"chunk {len(done)}/{p.n_chunks}", refresh=False)
                bar.update(len(df))
                if on_chunk is not None:
                    on_chunk(c)
            bar.close()
        if p.convergence is not None:  # the rerun at dt/2 and dt/4, on every process like the chunks
            ran = sweep_convergence.rerun(p, work, lead=lead, devices=devices, progress=progress, stream=stream)
            if ran["samples"]:
                session["convergence"] = ran
                if session not in sessions:
                    sessions.append(session)
        if not lead:  # process 0 assembles and writes the tables
            return SweepResult(samples=None, summary=None, meta={}, out=out)
        samples = (sweep_resume.saved_samples(work, p) if not session["chunks"] else None)
        if samples is None:
            samples = sweep_resume.read_samples(work, p)
            results.write_parquet(work / "samples.parquet", samples)
        summary = summarize(samples, p.study.grid_table(), p.statistics)
        written = ["samples.parquet", "summary.csv"]
        if p.convergence is not None:
            conv = sweep_convergence.rows(work, p, samples)
            results.claim(work, "sweep", [sweep_convergence.TABLE])
            results.write_parquet(work / sweep_convergence.TABLE, conv)
            summary = verdicts = sweep_convergence.with_verdict(summary, conv, p.convergence.tolerance,
                                                                        p.convergence.floor)
            written.append(sweep_convergence.TABLE)
        results.write_text(work / "summary.csv", summary.to_csv(index=False))
        if p.statistics.sensitivity is not None:
            results.write_text(work / sensitivity.TABLE, sensitivity.indices(
                samples, [d.key for d in p.study.random], p.statistics.sensitivity, p.statistics.confidence,
                [d.key for d in p.study.grid]).to_csv(index=False))
            written.append(sensitivity.TABLE)
        meta = write_meta(True, n_diverged=int(samples["diverged"].sum()))
        results.claim(work, "sweep", written)
        if finish is not None:
            finish(work)
    except KeyboardInterrupt:
        if bar is not None:
            bar.close()
        if lead:
            try:
                write_meta(False)
            except OSError:
                pass
            drop_staging()
            print(f"\ninterrupted: {hint()}", file=stream)
        raise
    except OSError as exc:
        if bar is not None:
            bar.close()
        if not lead:
            raise
        drop_staging()
        raise results.ResultsWriteError(f"writing {work} failed ({exc.strerror or exc}"
                                        + (f": {exc.filename}" if getattr(exc, "filename", None) else "")
                                        + f"); {hint()}\n(free some space or fix the folder's "
                                        "permissions first)") from exc
    except BaseException:
        if lead:
            drop_staging()
        raise
    if staging is not None:
        results.replace_dir(staging, out)  # the old study's files go only now
        meta = json.loads((out / "meta.json").read_text())
    if progress:
        print(_done_line(p, meta, session), file=stream)
    return SweepResult(samples=samples, summary=summary, meta=meta, out=out)


def _done_line(p: Plan, meta: dict, session: dict) -> str:
    """What this call did (its own chunks and timings only), then the folder's cumulative work,
    labelled as such when earlier sessions added to it."""
    head = (f"{p.cfg.name}: {p.n_samples} samples ({p.study.n_grid_points} grid points × "
            f"{p.study.n_per_point}), {meta['n_diverged']} diverged")
    conv = meta.get("convergence")
    tail = ("\n  " + sweep_convergence.line(conv, session.get("convergence"))
            if conv and conv.get("n_converged") is not None else "")
    if not session["chunks"]:
        return head + f"; nothing to compute: all {p.n_chunks} chunks were already done" + tail
    rate = session["samples"] / session["run_seconds"] if session["run_seconds"] > 0 else None
    line = (head + f"; this run computed {session['chunks']} of {p.n_chunks} chunks ({session['samples']} "
            f"samples): compile {session['compile_seconds']:.1f} s, run {session['run_seconds']:.1f} s"
            + (f" ({rate:.0f} samples/s)" if rate else ""))
    n = len(meta.get("sessions", []))
    if n > 1:
        line += (f"\n  all {n} sessions of this folder: compile {meta['compile_seconds']:.1f} s, run "
                 f"{meta['run_seconds']:.1f} s, {meta['samples_computed']} samples computed")
    return line + tail


def use_cpu_devices(n: int | None = None) -> int | None:
    """Expose n CPU devices (default: the usable cores) so that chunks are sharded over all cores.

    Must run before JAX initialises its backends; afterwards it changes nothing (returns None).
    Results do not depend on it (every draw is keyed by the sample index)."""
    import os

    import jax

    if n is None:
        n = len(os.sched_getaffinity(0))
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ConfigError(f"--cpu-devices {n}: must be ≥ 1")
    try:
        jax.config.update("jax_num_cpu_devices", n)
    except RuntimeError:  # the backend is already up (e.g. called twice in one process)
        return None
    return n
