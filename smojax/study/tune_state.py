"""A tune's progress in its results folder, so that `smojax tune --resume` continues an interrupted
tuning from its last completed optimiser step, to the same parameters and objective history as a
tuning that was never stopped:

    tune-state.json     written when the tune starts: {"config": its resolved config}, what --resume
                        checks the config against (as a study's study.json, `study.resume`)
    tune-progress.npz   replaced after every completed step: the run and step to compute next, the
                        scaled parameters u and the optimiser's state there (the leaves of its pytree,
                        in `jax.tree.flatten` order: Adam's moments and count, L-BFGS's memory and line
                        search), the rows of tune.parquet so far, the finished runs' records, the
                        seconds spent so far, and (a robust tuning) the nominal design and the worst
                        cases found so far, as JSON

Both are plain data, JSON and an npz read with allow_pickle=False: a results folder is untrusted
input. What is read back is checked against what this tuning writes (the columns, the number of
rows, the optimiser state's leaves with their shapes and dtypes); a damaged file is refused with
what to do, nothing is guessed. A missing tune-progress.npz means that no step was completed.
"""
from __future__ import annotations

import dataclasses
import json
import time
import zipfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import jax
import numpy as np

from smojax.config import Config, for_folder
from smojax.dynamics.metrics import FLOAT_METRICS
from smojax.engine import store as results
from smojax.study import resume as study_resume

STATE = "tune-state.json"
PROGRESS = "tune-progress.npz"
ROW_VALUES = ("train_objective", "validation_objective", "validation_rms_error", "validation_chatter_tv")
RUN_VALUES = (*FLOAT_METRICS, "objective", "objective_sem")  # a run's "validation" record


@dataclass
class Progress:
    """Where a tuning stands: `run`, `step` are the next to compute; `u` and `opt_state` (the
    optimiser's state, a pytree) are those before that step, None at a run's step 0 (then it starts
    from its start values and `opt.init`); `rows`, `runs` what tune.parquet and tune.json hold so
    far; the seconds of the sessions so far."""
    run: int = 0
    step: int = 0
    u: np.ndarray | None = None
    opt_state: list | None = None
    rows: list = field(default_factory=list)
    runs: list = field(default_factory=list)
    seconds: float = 0.0
    compile_seconds: float = 0.0
    extra: dict = field(default_factory=dict)  # JSON: what else a tuning carries from step to step


def descent(n_runs: int, steps: int) -> Callable:
    """The layout of a tuning's progress: (run, step) → (the (run, step) of each row saved by then,
    the number of finished runs), or None where no tuning of `n_runs` runs of `steps` steps stops."""
    order = [(i, k) for i in range(n_runs) for k in range(steps + 1)]

    def at(run, step):
        if not (0 <= run <= n_runs and 0 <= step <= steps and (run < n_runs or step == 0)):
            return None
        return order[:run * (steps + 1) + step], run
    return at


def robust_descent(total: int) -> Callable:
    """The layout of a robust tuning's progress: run 0 is the nominal descent (no rows), run 1 the
    robust one (a row per step), each of `total` steps."""
    def at(run, step):
        if run not in (0, 1) or not 0 <= step <= total:
            return None
        return ([(0, i) for i in range(step)] if run == 1 else []), 0
    return at


class Keeper:
    """Saves a tuning's progress into `folder` after every step (None: nothing is kept) and calls
    `on_step(run, step)` with the position saved; `pr` is what the folder holds. The seconds are
    those of the earlier sessions plus this one's (`clock`: its `CompileClock`)."""

    def __init__(self, folder: Path | None, keys, pr: "Progress", clock, on_step=None):
        self.folder, self.keys, self.pr, self.clock, self.on_step = folder, list(keys), pr, clock, on_step
        self.t0, self.seconds0, self.compile0 = time.perf_counter(), pr.seconds, pr.compile_seconds

    def seconds(self) -> float:
        return self.seconds0 + time.perf_counter() - self.t0

    def compile_seconds(self) -> float:
        return self.compile0 + self.clock.seconds

    def save(self, run: int, step: int, u=None, state=None, **extra) -> None:
        """The position (run, step) reached, with u and the optimiser state there (None at a
        run's step 0); `extra` (JSON values) replaces those keys of `pr.extra`."""
        now = dataclasses.replace(self.pr, run=run, step=step, u=u, opt_state=state, extra={**self.pr.extra, **extra},
                                  seconds=self.seconds(), compile_seconds=self.compile_seconds())
        if self.folder is not None:
            save(self.folder, now, self.keys)
        self.pr = now  # only once it is written: what an interruption's hint says is kept
        if self.on_step is not None:
            self.on_step(run, step)


def check_folder(out: Path, cfg: Config, resume: bool, overwrite: bool) -> bool:
    """Check the results folder before the tuning starts (or resumes): with `resume`, a non-empty
    `out` must be a tune started with this config (the messages and checks of a study's --resume).
    Returns whether there is progress to resume."""
    saved = study_resume.check_folder(out, resume, overwrite, state=STATE, kind="tune", what="tuning")
    if saved is not None:
        study_resume.check_same_config(saved["config"], for_folder(cfg, out), out, flags="--set")
    return saved is not None


def start(folder: Path, cfg: Config) -> None:
    """The files a new tuning writes before its first step: tune-state.json and config.toml."""
    folder.mkdir(parents=True, exist_ok=True)
    results.claim(folder, "tune", [STATE, PROGRESS, "config.toml"])  # first: the folder is ours
    results.write_json(folder / STATE, {"config": for_folder(cfg, folder)})
    results.write_config(folder, cfg)


def _row_columns(keys) -> list[str]:
    return ["run", "step", *keys, *ROW_VALUES]


def _run_columns(keys) -> list[str]:
    return [*(f"start/{k}" for k in keys), *(f"tuned/{k}" for k in keys), *(f"validation/{m}" for m in RUN_VALUES)]


def _run_record(values, keys) -> dict:
    v = dict(zip(_run_columns(keys), map(float, values)))
    return {part: {k.split("/", 1)[1]: x for k, x in v.items() if k.startswith(part + "/")}
            for part in ("start", "tuned", "validation")}


def save(folder: Path, pr: Progress, keys) -> None:
    """Replace tune-progress.npz with `pr` (atomically: a kill leaves the previous step's)."""
    rows, runs = _row_columns(keys), _run_columns(keys)
    arrays = dict(position=np.array([pr.run, pr.step], np.int64),
                  seconds=np.array([pr.seconds, pr.compile_seconds], np.float64),
                  row_columns=np.array(rows), run_columns=np.array(runs),
                  rows=np.array([[r[c] for c in rows] for r in pr.rows], np.float64).reshape(-1, len(rows)),
                  runs=np.array([[r[c.split("/")[0]][c.split("/", 1)[1]] for c in runs] for r in pr.runs],
                                np.float64).reshape(-1, len(runs)))
    if pr.extra:
        arrays["extra"] = np.array(json.dumps(pr.extra))
    if pr.u is not None:
        arrays["u"] = np.asarray(pr.u)
        arrays.update({f"opt_{i:03d}": np.asarray(leaf) for i, leaf in enumerate(jax.tree.leaves(pr.opt_state))})
    results.write_npz(folder / PROGRESS, arrays)


def damaged(folder: Path, why: str) -> results.ResultsExistError:
    return results.ResultsExistError(f"{Path(folder) / PROGRESS} is damaged ({why}); --resume cannot continue from "
                                     "it. Start again with --overwrite, or choose another --out")


def load(folder: Path, keys, layout: Callable, template) -> Progress:
    """The progress saved in `folder` (none saved: a fresh start), checked against the tuning that
    reads it: `keys` the tuned parameters, `layout` its positions and rows (`descent`,
    `robust_descent`), `template` the optimiser state of `opt.init(u)` (its leaves' number, shapes
    and dtypes). The optimiser state is returned as that pytree; a damaged file raises
    ResultsExistError saying what to do."""
    f = Path(folder) / PROGRESS
    if not f.exists():
        return Progress()
    try:
        with np.load(f, allow_pickle=False) as z:
            a = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise damaged(folder, f"not an npz file of plain arrays: {exc}") from None
    want_leaves, tree = jax.tree.flatten(template)
    expected = {"position": ((2,), np.int64), "seconds": ((2,), np.float64)}
    for k, (shape, dtype) in expected.items():
        if k not in a or a[k].shape != shape or a[k].dtype != dtype:
            raise damaged(folder, f"no {k} of shape {list(shape)} and dtype {np.dtype(dtype).name}")
    for name, cols in (("rows", _row_columns(keys)), ("runs", _run_columns(keys))):
        if (f"{name[:-1]}_columns" not in a or a[f"{name[:-1]}_columns"].tolist() != cols or name not in a
                or a[name].dtype != np.float64 or a[name].ndim != 2 or a[name].shape[1] != len(cols)):
            raise damaged(folder, f"its {name} are not those of this tuning's parameters {list(keys)}")
    run, step = (int(x) for x in a["position"])
    rows = [dict(zip(_row_columns(keys), r.tolist())) for r in a["rows"]]
    where = [(int(r["run"]), int(r["step"])) for r in rows]
    if layout(run, step) != (where, len(a["runs"])):
        raise damaged(folder, f"it says run {run}, step {step} with {len(rows)} rows and {len(a['runs'])} finished "
                              "runs, which is not a point this tuning passes")
    for r in rows:
        r["run"], r["step"] = int(r["run"]), int(r["step"])
    try:
        extra = json.loads(str(a["extra"])) if "extra" in a else {}
    except ValueError as exc:
        raise damaged(folder, f"its extra record is not JSON: {exc}") from None
    if not isinstance(extra, dict):
        raise damaged(folder, "its extra record is not a JSON object")
    pr = Progress(run=run, step=step, rows=rows, runs=[_run_record(v, keys) for v in a["runs"]],
                  seconds=float(a["seconds"][0]), compile_seconds=float(a["seconds"][1]), extra=extra)
    if step > 0:
        leaves = [a.get(f"opt_{i:03d}") for i in range(len(want_leaves))]
        if "u" not in a or a["u"].shape != (len(keys),) or a["u"].dtype != np.float64:
            raise damaged(folder, f"no u of {len(keys)} float64 values")
        unknown = sorted(k for k in a if k.startswith("opt_") and k not in {f"opt_{i:03d}" for i in range(len(leaves))})
        for i, (got, want) in enumerate(zip(leaves, want_leaves)):
            want = np.asarray(want)
            if got is None or got.shape != want.shape or got.dtype != want.dtype:
                raise damaged(folder, f"the optimiser state's leaf {i} is not an array of shape "
                                      f"{list(want.shape)} and dtype {want.dtype.name}")
        if unknown:
            raise damaged(folder, f"it holds optimiser state leaves {unknown} this optimiser does not have")
        pr.u, pr.opt_state = a["u"], jax.tree.unflatten(tree, [jax.numpy.asarray(x) for x in leaves])
    return pr
