"""A tune's progress in its results folder, so that `smojax tune --resume` continues an interrupted
tuning from its last completed optimiser step, to the same parameters and objective history as a
tuning that was never stopped:

    tune-state.json     written when the tune starts: {"config": its resolved config}, what --resume
                        checks the config against (as a study's study.json, `study.resume`)
    tune-progress.npz   replaced after every completed step: the run and step to compute next, the
                        scaled parameters u and the optimiser's state there (the leaves of its pytree,
                        in `jax.tree.flatten` order: Adam's moments and count, L-BFGS's memory and line
                        search), the rows of tune.parquet so far, the finished runs' records and the
                        seconds spent so far

Both are plain data, JSON and an npz read with allow_pickle=False: a results folder is untrusted
input. What is read back is checked against what this tuning writes (the columns, the number of
rows, the optimiser state's leaves with their shapes and dtypes); a damaged file is refused with
what to do, nothing is guessed. A missing tune-progress.npz means that no step was completed.
"""
from __future__ import annotations

import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import jax
import numpy as np

from smojax.config import for_folder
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
    optimiser state's leaves) are those before that step, None at a run's step 0 (then it starts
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


def check_folder(out: Path, cfg: dict, resume: bool, overwrite: bool) -> bool:
    """Check the results folder before the tuning starts (or resumes): with `resume`, a non-empty
    `out` must be a tune started with this config (the messages and checks of a study's --resume).
    Returns whether there is progress to resume."""
    saved = study_resume.check_folder(out, resume, overwrite, state=STATE, kind="tune", what="tuning")
    if saved is not None:
        study_resume.check_same_config(saved["config"], for_folder(cfg, out), out, flags="--set")
    return saved is not None


def start(folder: Path, cfg: dict) -> None:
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
    if pr.u is not None:
        arrays["u"] = np.asarray(pr.u)
        arrays.update({f"opt_{i:03d}": np.asarray(leaf) for i, leaf in enumerate(pr.opt_state)})
    results.write_npz(folder / PROGRESS, arrays)


def load(folder: Path, keys, n_runs: int, steps: int, template) -> Progress:
    """The progress saved in `folder` (none saved: a fresh start), checked against the tuning that
    reads it: `keys` the tuned parameters, `n_runs` × (`steps` + 1) rows in all, `template` the
    optimiser state of `opt.init(u)` (its leaves' number, shapes and dtypes). The optimiser state
    is returned as that pytree; a damaged file raises ResultsExistError saying what to do."""
    f = Path(folder) / PROGRESS
    if not f.exists():
        return Progress()

    def damaged(why: str) -> results.ResultsExistError:
        return results.ResultsExistError(f"{f} is damaged ({why}); --resume cannot continue from it. Start again "
                                         "with --overwrite, or choose another --out")

    try:
        with np.load(f, allow_pickle=False) as z:
            a = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise damaged(f"not an npz file of plain arrays: {exc}") from None
    want_leaves, tree = jax.tree.flatten(template)
    expected = {"position": ((2,), np.int64), "seconds": ((2,), np.float64)}
    for k, (shape, dtype) in expected.items():
        if k not in a or a[k].shape != shape or a[k].dtype != dtype:
            raise damaged(f"no {k} of shape {list(shape)} and dtype {np.dtype(dtype).name}")
    for name, cols in (("rows", _row_columns(keys)), ("runs", _run_columns(keys))):
        if (f"{name[:-1]}_columns" not in a or a[f"{name[:-1]}_columns"].tolist() != cols or name not in a
                or a[name].dtype != np.float64 or a[name].ndim != 2 or a[name].shape[1] != len(cols)):
            raise damaged(f"its {name} are not those of this tuning's parameters {list(keys)}")
    run, step = (int(x) for x in a["position"])
    rows = [dict(zip(_row_columns(keys), r.tolist())) for r in a["rows"]]
    where = [(int(r["run"]), int(r["step"])) for r in rows]
    if not (0 <= run <= n_runs and 0 <= step <= steps and (run < n_runs or step == 0) and len(a["runs"]) == run
            and where == [(i, k) for i in range(n_runs) for k in range(steps + 1)][:run * (steps + 1) + step]):
        raise damaged(f"it says run {run}, step {step} with {len(rows)} rows and {len(a['runs'])} finished runs, "
                      f"which is not a point of {n_runs} run(s) of {steps} steps")
    for r in rows:
        r["run"], r["step"] = int(r["run"]), int(r["step"])
    pr = Progress(run=run, step=step, rows=rows, runs=[_run_record(v, keys) for v in a["runs"]],
                  seconds=float(a["seconds"][0]), compile_seconds=float(a["seconds"][1]))
    if step > 0:
        leaves = [a.get(f"opt_{i:03d}") for i in range(len(want_leaves))]
        if "u" not in a or a["u"].shape != (len(keys),) or a["u"].dtype != np.float64:
            raise damaged(f"no u of {len(keys)} float64 values")
        extra = sorted(k for k in a if k.startswith("opt_") and k not in {f"opt_{i:03d}" for i in range(len(leaves))})
        for i, (got, want) in enumerate(zip(leaves, want_leaves)):
            want = np.asarray(want)
            if got is None or got.shape != want.shape or got.dtype != want.dtype:
                raise damaged(f"the optimiser state's leaf {i} is not an array of shape {list(want.shape)} and "
                              f"dtype {want.dtype.name}")
        if extra:
            raise damaged(f"it holds optimiser state leaves {extra} this optimiser does not have")
        pr.u, pr.opt_state = a["u"], jax.tree.unflatten(tree, [jax.numpy.asarray(x) for x in leaves])
    return pr
