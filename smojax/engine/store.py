"""Results folders (the README's "Results folders"): atomic writes, never a silent overwrite."""
from __future__ import annotations

import json
import os
import platform
import re
import shutil
import tempfile
from pathlib import Path

import numpy as np

from smojax.config import for_folder, to_toml


class ResultsExistError(FileExistsError):
    pass


class ResultsWriteError(PermissionError):
    """The results folder cannot be written (read-only, no space, not a folder); says what to do."""


# ---------------------------------------------------------------- the marker of a results folder
#
# Every folder smojax writes holds MARKER: {"format": FORMAT, "kind": "run" | "sweep", "files": [the
# paths, relative to the folder, that smojax wrote], "patterns": [globs of files it writes many of]}.
# It is how a folder is recognised as a results folder, and --overwrite deletes what it lists, nothing
# else. Folders written before the marker existed (results/ ships some) are recognised by a meta.json
# with the keys "smojax" and "kind"; for those, LEGACY_FILES and LEGACY_PATTERNS (the names smojax
# has always written) stand in for the list.

MARKER = ".smojax.json"
FORMAT = 1
TMP_SUFFIX = ".tmp"  # of an atomic write in progress (a kill -9 can leave one)
# a study's chunk files (`chunk_path`): chunks/chunk_00000.parquet, …; the convergence check's reruns
# (`convergence_chunk_path`, smojax.study.sweep_convergence): convergence/dt2_chunk_00000.parquet, …
CHUNKS = "chunks"
CHUNK_NAME = "chunk_{:05d}.parquet"
CHUNK_RE = re.compile(r"chunk_(\d{5,})\.parquet")
CHUNK_PATTERN = CHUNKS + "/chunk_[0-9][0-9][0-9][0-9][0-9]*.parquet"
CONVERGENCE_CHUNKS = "convergence"
CONVERGENCE_CHUNK_NAME = "dt{factor}_chunk_{c:05d}.parquet"
CONVERGENCE_PATTERNS = (CONVERGENCE_CHUNKS + "/dt[0-9]*_chunk_[0-9]*.parquet", CONVERGENCE_CHUNKS + "/.*" + TMP_SUFFIX)
PATTERNS = {"run": ("." + "*" + TMP_SUFFIX,), "sweep": (CHUNK_PATTERN, CHUNKS + "/.*" + TMP_SUFFIX, ".*" + TMP_SUFFIX,
                                                         *CONVERGENCE_PATTERNS)}
LEGACY_FILES = ("config.toml", "meta.json", "metrics.json", "trace.parquet", "study.json", "samples.parquet",
                "summary.csv", "best_settings.csv", "report.md", "report.html", "fault.png", "fault_error.png",
                "sigma1.png", "heatmap_rms_error.png", "heatmap_chatter_tv.png", "diverged_fraction.png",
                "error_vs_delta3.png", "tradeoff.png", "rms_error_histogram.png")
LEGACY_PATTERNS = ("laws_*.png", "best_laws.csv", "state_x[0-9]*.png", "state_error_x[0-9]*.png", "heatmap_*.png",
                   CHUNKS + "/chunk_[0-9]*.parquet")


def chunk_dir(out: Path) -> Path:
    return Path(out) / CHUNKS


def chunk_path(out: Path, c: int) -> Path:
    """Chunk c of a study."""
    return chunk_dir(out) / CHUNK_NAME.format(c)


def chunk_files(out: Path) -> dict[int, Path]:
    """{c: path} of the chunk files in out/chunks, from one listing of the folder (other files ignored)."""
    try:
        entries = list(os.scandir(chunk_dir(out)))
    except (FileNotFoundError, NotADirectoryError):
        return {}
    found = {}
    for e in entries:
        m = CHUNK_RE.fullmatch(e.name)
        if m and e.is_file():
            found[int(m.group(1))] = Path(e.path)
    return found


def convergence_chunk_path(out: Path, factor: int, c: int) -> Path:
    """Chunk c of the convergence check's rerun at dt/factor."""
    return Path(out) / CONVERGENCE_CHUNKS / CONVERGENCE_CHUNK_NAME.format(factor=factor, c=c)


def read_marker(folder: Path) -> dict | None:
    """The marker of `folder`, or None when it has none. A marker of a newer format is refused."""
    f = Path(folder) / MARKER
    if not f.is_file():
        return None
    try:
        m = json.loads(f.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError, OSError):
        raise ResultsExistError(f"{f} is damaged (not JSON); smojax does not know which files in {folder} "
                                "are its own: choose another --out") from None
    if not isinstance(m, dict) or not isinstance(m.get("files", []), list):
        raise ResultsExistError(f"{f} is not a smojax marker; choose another --out")
    if not isinstance(m.get("format"), int) or m["format"] > FORMAT:
        raise ResultsExistError(f"{folder} was written by a newer smojax (results format {m.get('format')!r}, "
                                f"this one reads {FORMAT}); use that version, or choose another --out")
    return m


def legacy_kind(folder: Path) -> str | None:
    """"run" | "sweep" for a results folder written before the marker (a meta.json naming smojax and
    the kind), else None."""
    try:
        meta = json.loads((Path(folder) / "meta.json").read_text())
    except (OSError, ValueError):
        return None
    if isinstance(meta, dict) and "smojax" in meta and meta.get("kind") in ("run", "sweep", "compare", "tune"):
        return meta["kind"]
    return None


def folder_kind(folder: Path) -> str | None:
    """"run" | "sweep" when `folder` is a smojax results folder (marker, else legacy meta.json), else None."""
    m = read_marker(folder)
    return m.get("kind") if m is not None else legacy_kind(folder)


def claim(folder: Path, kind: str, names=()) -> None:
    """Record in the marker of `folder` that smojax wrote `names` (paths relative to it) there."""
    folder = Path(folder)
    m = read_marker(folder)
    if m is None:
        m = {"format": FORMAT, "kind": kind, "files": [], "patterns": []}
        if legacy_kind(folder) is not None:  # a folder from before the marker: what it already holds is ours
            m["files"] = [str(f.relative_to(folder)) for f in owned_files(folder)
                          if not any(f.match(pat) for pat in PATTERNS.get(kind, ()))]
    files = set(m.get("files", [])) | {str(n) for n in names}
    new = dict(format=FORMAT, kind=m.get("kind", kind), files=sorted(files),
               patterns=sorted(set(m.get("patterns", [])) | set(PATTERNS.get(kind, ()))))
    if new != m:
        text = json.dumps(new, indent=1)
        _atomic(folder / MARKER, lambda tmp: Path(tmp).write_text(text + "\n"))


def owned_files(folder: Path) -> list[Path] | None:
    """The files in `folder` that smojax wrote (by its marker, else by the legacy names), or None when
    it is not a smojax results folder."""
    folder = Path(folder)
    m = read_marker(folder)
    if m is not None:
        names, patterns = m.get("files", []), m.get("patterns", [])
    elif legacy_kind(folder) is not None:
        names, patterns = LEGACY_FILES, LEGACY_PATTERNS + PATTERNS["sweep"]
    else:
        return None
    found = {folder / n for n in names if ".." not in Path(n).parts and (folder / n).is_file()}  # nested folders: remove_results
    for pat in patterns:
        found.update(p for p in folder.glob(pat) if p.is_file())
    if (folder / MARKER).is_file():
        found.add(folder / MARKER)
    return sorted(found)


def remove_results(folder: Path) -> list[str]:
    """Delete the files smojax wrote in `folder` (and folders they leave empty); returns the names of
    what is left (the user's own files). Refuses a folder that is not a smojax results folder."""
    folder = Path(folder)
    files = owned_files(folder)
    if files is None:
        raise ResultsExistError(f"{folder} is not a smojax results folder (no {MARKER}); not deleting anything")
    marker = folder / MARKER
    for sub in (read_marker(folder) or {}).get("files", []):  # a nested results folder (a law of a comparison)
        d = folder / sub
        if ".." not in Path(sub).parts and d.is_dir() and (d / MARKER).is_file():
            remove_results(d)
    for f in files:
        if f != marker:
            f.unlink(missing_ok=True)
    marker.unlink(missing_ok=True)  # last: until the files are gone the folder stays recognisable
    for d in sorted({f.parent for f in files if f.parent != folder}, key=lambda p: len(p.parts), reverse=True):
        try:
            d.rmdir()
        except OSError:
            pass  # holds the user's files
    left = sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file())
    if not left:
        shutil.rmtree(folder)
    return left


def check_target(out: Path, overwrite: bool = False, resume: bool = False, kind: str = "run") -> None:
    """Refuse to write into a non-empty folder unless the user said --overwrite (or --resume), and
    refuse --overwrite of a folder smojax did not write; check that the folder can be written."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ResultsExistError(f"{out} exists and is not a folder; choose another --out")
    if out.exists() and any(out.iterdir()):
        if not (overwrite or resume):
            hint = ("--resume to finish it, " if kind == "sweep" and folder_kind(out) == "sweep" else "")
            raise ResultsExistError(
                f"results folder {out} already exists and is not empty; pass {hint}--overwrite to replace "
                "the results smojax wrote there, or --out DIR for a new folder")
        if overwrite and owned_files(out) is None:
            raise ResultsExistError(
                f"--overwrite: {out} is not a smojax results folder (it has no {MARKER} and no smojax "
                "meta.json); not deleting anything in it. Choose another --out")
    check_writable(out)


def check_writable(out: Path) -> None:
    """Raise ResultsWriteError unless `out` (or, where it does not exist yet, the nearest folder above
    it) accepts a new file: found out before anything is computed."""
    out = Path(out)
    base = out
    while not base.exists() and base != base.parent:
        base = base.parent
    if not base.is_dir():
        raise ResultsWriteError(f"cannot write {out}: {base} is a file, not a folder; choose another --out")
    try:
        fd, probe = tempfile.mkstemp(prefix=".smojax-probe.", suffix=TMP_SUFFIX, dir=base)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise ResultsWriteError(f"cannot write to {base} ({exc.strerror or exc}); choose another --out or make "
                                "it writable") from None


def umask() -> int:
    """The process's umask (read by setting it and back: there is no getter)."""
    m = os.umask(0o022)
    os.umask(m)
    return m


def make_staging(out: Path) -> Path:
    """A new hidden folder beside `out` (same file system, so it can be renamed into place), with the
    permissions of a folder made under the user's umask."""
    out.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{out.name}.staging-", dir=out.parent))
    os.chmod(staging, 0o777 & ~umask())
    return staging


def _atomic(path: Path, write) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=TMP_SUFFIX, dir=path.parent)
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, 0o666 & ~umask())  # mkstemp makes 0600; results are shared like any file
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def jsonable(o):
    """NumPy scalars and arrays as plain JSON values; NaN/inf as null; a complex number as
    [re, im] unless it is real."""
    if isinstance(o, dict):
        return {str(k): jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [jsonable(x) for x in o]
    if isinstance(o, np.ndarray):
        if np.iscomplexobj(o) and np.allclose(o.imag, 0):
            o = o.real
        return jsonable(o.tolist())
    if isinstance(o, (complex, np.complexfloating)):
        return jsonable(o.real) if o.imag == 0 else [float(o.real), float(o.imag)]
    if isinstance(o, (np.floating, float)):
        return None if not np.isfinite(o) else float(o)
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.bool_):
        return bool(o)
    return o


def write_json(path: Path, obj) -> None:
    """JSON with NaN/inf written as null (strict JSON), atomically."""
    text = json.dumps(jsonable(obj), indent=2, ensure_ascii=False)
    _atomic(Path(path), lambda tmp: Path(tmp).write_text(text + "\n"))


def write_text(path: Path, text: str) -> None:
    _atomic(Path(path), lambda tmp: Path(tmp).write_text(text))


def write_parquet(path: Path, df) -> None:
    _atomic(Path(path), lambda tmp: df.to_parquet(tmp, index=False))


def write_config(out: Path, cfg: dict) -> None:
    """config.toml; a plant file is named relative to `out` (`config.for_folder`), so that
    `smojax run out/config.toml` runs the same file wherever the repository is."""
    write_text(out / "config.toml", to_toml(for_folder(cfg, out)))


TIMING_KEYS = ("steps", "compile_seconds", "run_seconds")  # every study's meta.json has them


class CompileClock:
    """Seconds JAX spends tracing, lowering and compiling while it is open (`with CompileClock() as c:
    …; c.seconds`), from jax.monitoring's compile events. JAX reports a trace only when it starts
    from clean state, so a jit nested in another is not counted twice."""

    EVENTS = ("/jax/core/compile/jaxpr_trace_duration", "/jax/core/compile/jaxpr_to_mlir_module_duration",
              "/jax/core/compile/backend_compile_duration")

    def __init__(self):
        self.seconds = 0.0

    def _listen(self, event, duration, **_):
        if event in self.EVENTS:
            self.seconds += duration

    def __enter__(self):
        import jax

        jax.monitoring.register_event_duration_secs_listener(self._listen)
        return self

    def __exit__(self, *exc):
        import jax

        jax.monitoring.unregister_event_duration_listener(self._listen)
        return False


def meta(cfg: dict, dtype: str, **timing) -> dict:
    """Versions, devices, dtype, seed and timings of a run or study (`TIMING_KEYS` among them: the
    time steps of one simulation, compile and run seconds)."""
    import jax
    import pandas
    import scipy

    from smojax import __version__

    return dict(
        smojax=__version__, jax=jax.__version__, numpy=np.__version__, scipy=scipy.__version__,
        pandas=pandas.__version__, python=platform.python_version(), platform=platform.platform(),
        backend=jax.default_backend(), devices=[str(d) for d in jax.devices()],
        dtype=dtype, seed=cfg.get("seed"), name=cfg.get("name"), plant=plant_record(cfg), **timing)


def plant_record(cfg: dict) -> dict | None:
    """The plant's name, docstring, states, outputs, parameters, model reference and file hash."""
    from smojax.model.plants import describe

    try:
        return describe(cfg)
    except Exception:  # noqa: BLE001  (meta.json is written after the plant was built; never fail here)
        return None


def publish(staging: Path, out: Path, kind: str, finish=None) -> None:
    """Finish a staging folder and move it into place: `finish(staging)` adds what the caller draws
    (the CLI: the report), every file there is recorded as smojax's, then `replace_dir`."""
    if finish is not None:
        finish(staging)
    claim(staging, kind, [p.name for p in Path(staging).iterdir() if p.is_file()])
    replace_dir(staging, out)


def replace_dir(staging: Path, out: Path) -> None:
    """Move a finished staging folder into place. The old results in `out` (--overwrite) go last,
    and only the files smojax wrote there; the user's own files in it are kept."""
    out = Path(out)
    if out.exists():
        remove_results(out)
    if not out.exists():
        out.parent.mkdir(parents=True, exist_ok=True)
        os.replace(staging, out)
        return
    _move_into(Path(staging), out)


def _move_into(src: Path, dst: Path) -> None:
    for entry in src.iterdir():
        target = dst / entry.name
        if entry.is_dir() and target.is_dir():
            _move_into(entry, target)
        else:
            os.replace(entry, target)
    src.rmdir()
