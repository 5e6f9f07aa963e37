"""Is a study's number the observer's or the integrator's? A subset of its samples at dt/2 and dt/4.

    [sweep]
    convergence = { fraction = 0.05 }   # optional: tolerance = 0.1, seed = the study's seed

After the study's own samples, `ceil(fraction × n_per_point)` samples of every grid point (at least
one) are simulated again with the step refined (`convergence.refined(cfg, 2)` and `(cfg, 4)`: the
same study at dt/2 and dt/4, a swept `solver.dt` included), with nothing else changed: the same
sample indices, hence the same draws of every random dimension and the same noise key
(`study.Study.sample`), through the study's own compiled chunk runner (`engine.ChunkRunner`). The
difference is the integrator's only.

Which samples: of grid point g, the `per_point` draws j (sample g·n_per_point + j) with the
smallest hash of (seed, sample index) — a function of the seed and the sample index only, so the
same grid point reruns the same samples whatever the size of the grid.

The verdict, per grid point: each checked metric's relative change |m(dt) − m(dt/2)| / |m(dt/2)|
(`convergence.CHECKED`: rms_error, max_error, chatter_tv, state_rms_error), the largest over the
grid point's rerun samples; `converged` when every one is below the tolerance (default
`convergence.TOLERANCE`, 10 %). A sample that diverges at one step and not at the other changes
by ∞; one that diverges at both is left out of the maximum; a grid point with no sample to compare
is not converged. The change from dt/2 to dt/4 is reported beside it.

Files of the results folder:
  convergence/dt{2,4}_chunk_NNNNN.parquet  the rerun rows at dt/2, dt/4, one per batch, written as
                                           each completes (--resume reuses them)
  convergence.parquet   a row per rerun sample: sample, grid_point, the varied keys (at dt), then
                        for each checked metric m: m_dt, m_dt2, m_dt4 (the metric at dt, dt/2,
                        dt/4), m_change (dt → dt/2), m_change_quarter (dt/2 → dt/4); diverged_dt,
                        diverged_dt2, diverged_dt4
  summary.csv           gains, per grid point: convergence_samples, m_change, m_change_quarter,
                        converged (`with_verdict`)
  meta.json             "convergence": fraction, tolerance, seed, factors, steps, per_point,
                        n_samples, n_grid_points, n_converged, timings

Noise drawn anew every step (noise.sample_period below the step, 0 in particular) is a different
signal at dt/2, so such a study is refused before anything runs, as `convergence.check` refuses a run.
"""
from __future__ import annotations

import time
from collections import deque
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd

from smojax.engine import distributed
from smojax.engine import store as results
from smojax.engine.runner import ChunkRunner
from smojax.study.chunks import Engine, chunk_frame
from smojax.study.plan import plan
from smojax.config.convergence import TOLERANCE, refined
from smojax.study.convergence import CHECKED, median_confidence, subset

FACTORS = (2, 4)                  # the refined runs, dt/2 and dt/4 (`convergence.refined`)
TABLE = "convergence.parquet"
SUFFIX = {1: "_dt", 2: "_dt2", 4: "_dt4"}  # the per-sample columns of the metric at dt / factor
VERDICT = "converged"


# ---------------------------------------------------------------- the reruns




def pieces(p) -> list[np.ndarray]:
    """The rerun samples of plan `p` in batches of at most its chunk size, all of one size (the last
    padded by the runner): one compiled program per refinement runs them all."""
    s = subset(p.convergence, p.study)
    b = max(1, min(p.chunk_size, len(s)))
    return [s[i:i + b] for i in range(0, len(s), b)]


def _holds(f: Path, samples: np.ndarray) -> bool:
    try:
        return np.array_equal(pd.read_parquet(f, columns=["sample"])["sample"].to_numpy(), samples)
    except Exception:  # noqa: BLE001  (a damaged or foreign file: computed again)
        return False


def refined_plan(p, factor: int, batch: int):
    """The plan of the same study with the step `factor` times finer (`convergence.refined`), its
    chunk size the rerun's batch; the convergence table itself is left out (it is not rerun)."""
    return replace(plan(refined(p.cfg, factor, rerun=True), p.chunk_size, p.dtype), chunk_size=batch)


def runner(p, factor: int, batch: int, devices=None):
    """(the refined plan, its compiled chunk runner): the study's own `chunks.Engine` (the
    `engine.ChunkRunner` of `Study.sample` and the simulator) at dt/factor, `batch` samples at a time."""
    rp = refined_plan(p, factor, batch)
    return rp, Engine(rp, devices).runner


def rerun(p, out: Path, *, lead: bool = True, devices=None, progress: bool = False, stream=None,
          on_chunk=None) -> dict:
    """Compute the rerun batches of plan `p` that `out`/convergence lacks, writing each (process 0)
    as it completes; every process of a multi-process run calls this (the samples are sharded over
    all devices). Returns what this call computed: samples, compile_seconds, run_seconds."""
    from tqdm import tqdm


    parts = pieces(p)
    ids = [(f, c) for f in FACTORS for c in range(len(parts))]
    todo = None
    if lead:
        todo = [i for i, (f, c) in enumerate(ids) if not _holds(results.convergence_chunk_path(out, f, c), parts[c])]
    todo = distributed.broadcast_chunks(todo, len(ids))
    done = dict(samples=0, compile_seconds=0.0, run_seconds=0.0)
    if not todo:
        return done
    bar = tqdm(total=sum(len(parts[ids[i][1]]) for i in todo), unit="sample", file=stream,
               disable=not (progress and lead), desc=f"{p.cfg.name} convergence", dynamic_ncols=True)
    try:
        for f in FACTORS:
            mine = [ids[i][1] for i in todo if ids[i][0] == f]
            if not mine:
                continue
            rp, run = runner(p, f, len(parts[0]), devices)
            done["compile_seconds"] += run.compile()
            bar.set_postfix_str(f"dt/{f}", refresh=False)
            t0 = time.perf_counter()
            queue, pending = deque(mine), deque()
            while queue or pending:
                while queue and len(pending) < 2:
                    c = queue.popleft()
                    pending.append((c, run.submit(parts[c])))
                c, h = pending.popleft()
                metrics, cols = ChunkRunner.result(h)
                if lead:
                    results.write_parquet(results.convergence_chunk_path(out, f, c), chunk_frame(rp.study, parts[c], cols, metrics))
                done["samples"] += len(parts[c])
                done["run_seconds"] += time.perf_counter() - t0
                t0 = time.perf_counter()
                bar.update(len(parts[c]))
                if on_chunk is not None:
                    on_chunk(f, c)
    finally:
        bar.close()
    return done


# ---------------------------------------------------------------- the tables


def relative_change(a, b) -> np.ndarray:
    """|a − b| / |b| elementwise (`convergence._rel`): 0 where both are 0, ∞ where b is 0 and a is not
    or where exactly one of them is NaN (diverged), NaN where both are."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.abs(a - b) / np.abs(b)
    r = np.where(b == 0, np.where(a == 0, 0.0, np.inf), r)
    return np.where(np.isnan(a) != np.isnan(b), np.inf, np.where(np.isnan(a) & np.isnan(b), np.nan, r))


def rows(out: Path, p, samples: pd.DataFrame) -> pd.DataFrame:
    """convergence.parquet of plan `p`: each rerun sample's metrics at dt (its row of the study,
    `samples`), dt/2 and dt/4 (the chunk files in `out`), and its changes."""
    parts = pieces(p)
    s = np.concatenate(parts)
    base = samples.set_index("sample").loc[s]
    dims = [d.key for d in p.study.dims]
    frame = {"sample": s, "grid_point": base["grid_point"].to_numpy(np.int64)}
    frame.update({k: base[k].to_numpy() for k in dims})
    at = {1: base.reset_index()}
    for f in FACTORS:
        fine = pd.concat([pd.read_parquet(results.convergence_chunk_path(out, f, c)) for c in range(len(parts))], ignore_index=True)
        if not np.array_equal(fine["sample"].to_numpy(), s):
            raise RuntimeError(f"{out / results.CONVERGENCE_CHUNKS}: the dt/{f} rows do not hold the rerun samples in order")
        same = [k for k in dims if k != "solver.dt"]  # the one key the refinement changes
        if same and not np.array_equal(fine[same].to_numpy(float), base[same].to_numpy(float), equal_nan=True):
            raise RuntimeError(f"{out / results.CONVERGENCE_CHUNKS}: the dt/{f} rerun drew other parameters than the study (a stale "
                               "or foreign chunk file); delete that folder and resume")
        at[f] = fine
    for m in CHECKED:
        for f in (1, *FACTORS):
            frame[m + SUFFIX[f]] = at[f][m].to_numpy(np.float64)
        frame[f"{m}_change"] = relative_change(frame[m + SUFFIX[1]], frame[m + SUFFIX[2]])
        frame[f"{m}_change_quarter"] = relative_change(frame[m + SUFFIX[2]], frame[m + SUFFIX[4]])
    for f in (1, *FACTORS):
        frame["diverged" + SUFFIX[f]] = at[f]["diverged"].to_numpy(bool)
    return pd.DataFrame(frame)


def verdict(conv: pd.DataFrame, tolerance: float, floor: float = 0.0) -> pd.DataFrame:
    """Per grid point of the rows `conv`: convergence_samples, each checked metric's largest change
    over its samples (dt → dt/2, and dt/2 → dt/4), converged (every metric's largest change below
    the tolerance, a change below the absolute `floor` counting as none), converged_samples (the
    rerun samples whose every metric changes by less than the tolerance or the floor) and
    median_confidence (`convergence.median_confidence`)."""
    counted = {}  # each sample's change, 0 where the absolute change is below the floor
    for m in CHECKED:
        small = (conv[m + SUFFIX[1]] - conv[m + SUFFIX[2]]).abs().to_numpy(float) < floor
        counted[m] = np.where(small, 0.0, conv[m + "_change"].to_numpy(float))
    with np.errstate(invalid="ignore"):
        ok = np.all([counted[m] < tolerance for m in CHECKED], axis=0)
    conv = conv.assign(_ok=ok, **{f"_counted_{m}": counted[m] for m in CHECKED})
    g = conv.groupby("grid_point", sort=True)
    size = g.size()
    out = pd.DataFrame({"grid_point": size.index.to_numpy(np.int64), "convergence_samples": size.to_numpy()})
    for suffix in ("_change", "_change_quarter"):
        for m in CHECKED:
            out[m + suffix] = g[m + suffix].max().to_numpy(np.float64)  # NaN (both diverged) skipped
    worst = np.stack([g[f"_counted_{m}"].max().to_numpy(np.float64) for m in CHECKED], axis=1)  # NaN skipped
    out[VERDICT] = np.all(worst < tolerance, axis=1)  # NaN, ∞: not converged
    k = g["_ok"].sum().to_numpy(np.int64)
    out["converged_samples"] = k
    out["median_confidence"] = median_confidence(k, out["convergence_samples"].to_numpy())
    return out


def with_verdict(summary: pd.DataFrame, conv: pd.DataFrame | None, tolerance: float,
                 floor: float = 0.0) -> pd.DataFrame:
    """`summary` (`analysis.summarize`) with the verdict columns of `verdict` appended; a grid point
    without rerun rows has convergence_samples 0 and is not converged. conv None: summary as it is."""
    if conv is None:
        return summary
    v = verdict(conv, tolerance, floor)
    out = summary.drop(columns=[c for c in verdict_columns() if c in summary]).merge(v, on="grid_point", how="left")
    out["convergence_samples"] = out["convergence_samples"].fillna(0).astype(np.int64)
    out[VERDICT] = out[VERDICT].astype("boolean").fillna(False).astype(bool)
    return out


def verdict_columns() -> list[str]:
    """The columns `with_verdict` adds to a summary, in order."""
    return ["convergence_samples", *(m + s for s in ("_change", "_change_quarter") for m in CHECKED), VERDICT,
            "converged_samples", "median_confidence"]


def read_rows(folder: Path) -> pd.DataFrame | None:
    """convergence.parquet of a results folder, or None when it has none or it cannot be read."""
    f = Path(folder) / TABLE
    if not f.is_file():
        return None
    try:
        conv = pd.read_parquet(f)
    except Exception:  # noqa: BLE001
        return None
    need = {"sample", "grid_point", *(m + "_change" for m in CHECKED), *(m + "_change_quarter" for m in CHECKED)}
    return conv if need <= set(conv.columns) else None


def meta_record(p, verdicts: pd.DataFrame | None, sessions: list) -> dict:
    """meta.json's "convergence": the options, the steps, the samples and the verdict count, the
    rerun's timings summed over the sessions that computed any."""
    spec = p.convergence
    dt = p.cfg.solver.dt
    runs = [s["convergence"] for s in sessions if isinstance(s.get("convergence"), dict)]
    n = sum(len(x) for x in pieces(p))
    return dict(spec.resolved(), factors=[1, *FACTORS], steps=[dt, *(dt / f for f in FACTORS)],
                checked=list(CHECKED), per_point=spec.per_point(p.study.n_per_point), n_samples=n,
                n_grid_points=p.study.n_grid_points,
                n_converged=None if verdicts is None else int(verdicts[VERDICT].sum()),
                samples_computed=sum(r.get("samples", 0) for r in runs),
                compile_seconds=sum(r.get("compile_seconds", 0.0) for r in runs),
                run_seconds=sum(r.get("run_seconds", 0.0) for r in runs))


def line(meta_conv: dict, ran: dict | None = None) -> str:
    """One line for the terminal: how many grid points are converged (and what this call reran)."""
    n, k = meta_conv.get("n_grid_points"), meta_conv.get("n_converged")
    tol = meta_conv.get("tolerance", TOLERANCE)
    return (f"convergence: {k} of {n} grid points converged (every checked metric of {meta_conv.get('per_point')} "
            f"rerun sample(s) per point changes by < {100 * tol:g} % from dt to dt/2)"
            + ("" if k == n else f"; {n - k} {'is' if n - k == 1 else 'are'} integrator-limited")
            + (f"; this run computed {ran['samples']} reruns (a sample at dt/2 or dt/4): compile "
               f"{ran['compile_seconds']:.1f} s, run {ran['run_seconds']:.1f} s" if ran else ""))
