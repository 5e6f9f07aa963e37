"""The results folder of a study, for resuming it: the chunk files (`chunk_path`, whose names
`engine.store` keeps), which chunks are done (`done_chunks`), the check of the folder before a
study starts or resumes (`prepare`; its parts `check_folder`, `read_state` and `check_same_config`
serve a tune's --resume too), the files a new study writes first (`start_folder`), the rows of all
chunks (`read_samples`), and the command that resumes an interrupted study or tune (`resume_command`)."""
from __future__ import annotations

import json
import shlex
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq

from smojax.engine import distributed
from smojax.engine import store as results
from smojax.config import ConfigError, for_folder, without_other_laws
from smojax.study.plan import Plan, plan



def chunk_is_complete(f: Path, samples: np.ndarray) -> bool:
    """Whether the chunk file `f` holds `samples` (consecutive indices): from the file's footer (row
    count and the sample column's min and max), read without the data; a file whose footer gives
    no statistics has its sample column read. A damaged file (a crash mid-write) is not complete."""
    try:
        md = pq.read_metadata(f)
        if md.num_rows != len(samples):
            return False
        col = md.schema.to_arrow_schema().get_field_index("sample")
        if col < 0:
            return False
        lo = hi = None
        for g in range(md.num_row_groups):
            st = md.row_group(g).column(col).statistics
            if st is None or not st.has_min_max:
                s = pd.read_parquet(f, columns=["sample"])["sample"].to_numpy()
                return np.array_equal(s, samples)
            lo = st.min if lo is None else min(lo, st.min)
            hi = st.max if hi is None else max(hi, st.max)
        return len(samples) == 0 or (lo == samples[0] and hi == samples[-1])
    except Exception:  # noqa: BLE001  (a truncated or foreign file: compute the chunk again)
        return False


def done_chunks(out: Path, p: Plan) -> set[int]:
    """Chunks whose file exists and holds exactly that chunk's samples (a damaged file is redone).
    O(number of chunk files): one listing of out/chunks and one footer read per file."""
    return {c for c, f in results.chunk_files(out).items()
            if c < p.n_chunks and chunk_is_complete(f, p.chunk_samples(c))}


def read_samples(out: Path, p: Plan) -> pd.DataFrame:
    """The rows of every chunk, in sample order; refuses chunk files that do not hold each sample once."""
    samples = pd.concat([pd.read_parquet(results.chunk_path(out, c)) for c in range(p.n_chunks)],
                        ignore_index=True).sort_values("sample", ignore_index=True)
    if not np.array_equal(samples["sample"].to_numpy(), np.arange(p.n_samples)):
        raise RuntimeError(f"{out}: the chunk files do not hold samples 0…{p.n_samples - 1} exactly once")
    return samples


def saved_samples(out: Path, p: Plan) -> pd.DataFrame | None:
    """samples.parquet of a finished study when it is whole (every sample once, the study's columns),
    else None (then the rows are assembled again from the chunks)."""
    f = out / "samples.parquet"
    if not f.is_file():
        return None
    try:
        if pq.read_metadata(f).num_rows != p.n_samples:
            return None
        s = pd.read_parquet(f)
    except Exception:  # noqa: BLE001  (damaged: rebuilt from the chunks)
        return None
    if "sample" not in s or not np.array_equal(s["sample"].to_numpy(), np.arange(p.n_samples)):
        return None
    return s


def resume_command(out: Path, config=None, sets=(), *, program: str = "smojax", chunk_size: int | None = None,
                   dtype: str | None = None, force: bool = False, extra=(), command: str = "sweep") -> str:
    """The command that finishes the study (or, with command = "tune", the tuning) in `out`:
    `PROGRAM COMMAND CONFIG [--set …] [--chunk-size N] [--dtype D] [--force] --out OUT --resume`, with
    the config file, --set overrides and flags it was started with where known (a flag left out would
    make the resumed config differ and be refused). `program`: the executable as the user ran it
    (`cli.program()`); `extra`: further arguments."""
    q = shlex.quote
    out = q(str(out))
    if config is None:
        return f"{program} {command} CONFIG --out {out} --resume"
    parts = [program, command, q(str(config)), *(f"--set {q(s)}" for s in sets or ())]
    if chunk_size is not None:
        parts.append(f"--chunk-size {chunk_size}")
    if dtype is not None:
        parts.append(f"--dtype {dtype}")
    if force:
        parts.append("--force")
    parts += [q(str(x)) for x in extra]
    return " ".join([*parts, f"--out {out}", "--resume"])


def _canon(saved: dict) -> str:
    return json.dumps(results.jsonable(saved), sort_keys=True)


def _diff_keys(a, b, prefix="") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        return [k for key in sorted(set(a) | set(b))
                for k in _diff_keys(a.get(key), b.get(key), f"{prefix}{key}.")]
    return [] if _canon(a) == _canon(b) else [prefix.rstrip(".")]


def start_folder(out: Path, p: Plan) -> None:
    """The files of a new study, written before its first chunk: study.json (what --resume checks
    against) and config.toml (the resolved config)."""
    out.mkdir(parents=True, exist_ok=True)
    results.claim(out, "sweep", ["study.json", "config.toml", "meta.json"])  # first: the folder is ours
    results.write_json(out / "study.json", {"config": for_folder(p.cfg, out), "n_samples": p.n_samples,
                                            "n_chunks": p.n_chunks, "n_steps": p.n_steps})
    results.write_config(out, p.cfg)


def read_state(state: Path, what: str = "study") -> dict:
    """The JSON file `state` (study.json, a tune's tune-state.json) of a folder to resume, holding the
    resolved config it was started with; a damaged one is refused with what to do."""
    why = (f"{state} is damaged ({{}}); --resume cannot check the {what} against it. Start again with "
           "--overwrite, or choose another --out")
    try:
        saved = json.loads(state.read_text())
    except (ValueError, OSError) as exc:
        raise results.ResultsExistError(why.format(f"not JSON: {exc}")) from None
    if not isinstance(saved, dict) or not isinstance(saved.get("config"), dict):
        raise results.ResultsExistError(why.format('no "config" table'))
    if what == "study" and not isinstance(saved["config"].get("sweep", {}), dict):
        raise results.ResultsExistError(why.format('its "config" has no [sweep] table'))
    return dict(saved, config=without_other_laws(saved["config"]))


def check_folder(out: Path, resume: bool, overwrite: bool, state: str = "study.json", kind: str = "sweep",
                 what: str = "study") -> dict | None:
    """Check the results folder of a study (or tune) before it starts or resumes: with `resume`, a
    non-empty `out` must hold its `state` file, which is returned (`read_state`); else `out` must be
    new or empty, or `overwrite` given (`check_target`). None when there is nothing to resume."""
    if resume and overwrite:
        raise ConfigError("--resume and --overwrite contradict each other; choose one")
    if resume and out.is_dir() and any(out.iterdir()):
        if not (out / state).is_file():
            raise results.ResultsExistError(f"{out} is not a {kind} results folder that --resume can continue "
                                            f"(no {state}); choose another --out")
        saved = read_state(out / state, what)
        results.check_writable(out)
        return saved
    if not resume:
        results.check_target(out, overwrite=overwrite, kind=kind)
    else:
        results.check_writable(out)
    return None


def check_same_config(saved: dict, current: dict, out: Path, flags: str = "--set/--chunk-size/--dtype") -> None:
    """Refuse to resume `out` with a config other than the one it was started with (`saved`, read back
    from the folder, `read_state`; `current`: this run's as written there, `for_folder`), naming the keys
    that differ. Both are compared as `without_other_laws` resolves them (the defaults of other laws
    left out)."""
    current = without_other_laws(current)
    if _canon(saved) != _canon(current):
        keys = _diff_keys(results.jsonable(saved), results.jsonable(current))
        raise ConfigError(f"--resume: {out} was started with a different config (differs in: "
                          f"{', '.join(keys)}); resume with the same config and {flags}, or choose a new --out")


def prepare(cfg, out: Path, resume: bool, overwrite: bool, chunk_size, dtype) -> tuple[Plan, dict | None]:
    """Plan the study and check the folder: a new study, a resumable one, or a refusal."""
    saved = check_folder(out, resume, overwrite)
    p = plan(cfg, chunk_size, dtype, saved=saved["config"] if saved else None)
    if saved is not None:
        check_same_config(saved["config"], for_folder(p.cfg, out), out)  # plant file relative to out
    return p, saved


def prepare_distributed(cfg, out: Path, resume: bool, overwrite: bool, chunk_size, dtype):
    """`prepare` of a multi-process run: process 0 checks the results folder (only it reads or
    writes there) and hands its verdict and the saved study (--resume) to the others, which then
    plan from the same inputs."""
    lead = distributed.cluster().is_coordinator
    p = saved = failure = None
    if lead:
        try:
            p, saved = prepare(cfg, out, resume, overwrite, chunk_size, dtype)
        except (ConfigError, results.ResultsExistError) as exc:
            failure = exc
    msg = distributed.broadcast_json({"error": str(failure) if failure else None, "saved": saved} if lead else None)
    if failure is not None:
        raise failure
    if msg["error"] is not None:
        raise ConfigError(f"process 0 refused the study: {msg['error']}")
    if lead:
        return p, saved
    saved = msg["saved"]
    return plan(cfg, chunk_size, dtype, saved=saved["config"] if saved else None), saved
