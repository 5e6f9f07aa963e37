"""Results folders (the README's "Results folders"): atomic writes, never a silent overwrite."""
from __future__ import annotations

import glob
import hashlib
import json
import os
import platform
import re
import shutil
import socket
import stat
import sys
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from smojax.config import Config, for_folder, to_toml


class ResultsExistError(FileExistsError):
    pass


class ResultsBusyError(ResultsExistError):
    """Another smojax process is writing the results folder (`writer`)."""


class ResultsWriteError(PermissionError):
    """The results folder cannot be written (read-only, no space, not a folder); says what to do."""


# ---------------------------------------------------------------- the marker of a results folder
#
# Every folder smojax writes holds MARKER: {"format": FORMAT, "kind": "run" | "sweep" | "compare" |
# "tune", "files": [the names, relative to the folder, smojax writes there]}, and LEDGER: one JSON line
# {"path", "size", "sha256"} per file smojax wrote there (the last line of a path counts), appended by
# every write of this module (`_atomic`) and by `claim`. The marker is how a folder is recognised as
# a results folder; --overwrite deletes only files the ledger records, at their recorded size and
# hash, inside the folder after symlinks (`removal_plan`). A folder from elsewhere is untrusted:
# anything else its marker or ledger says is refused, before anything is deleted. Folders written
# before the ledger (format 1, or a smojax meta.json without a marker) record no hashes: they are
# recognised, reported, resumed, but never deleted from.

MARKER = ".smojax.json"
LEDGER = ".smojax-files.jsonl"
FORMAT = 2
KINDS = ("run", "sweep", "compare", "tune")
TMP_SUFFIX = ".tmp"  # of an atomic write in progress (a kill -9 can leave one)
TMP_RE = re.compile(r"\..+\.[A-Za-z0-9_]{8}" + re.escape(TMP_SUFFIX))  # mkstemp's names in `_atomic`
# a study's chunk files (`chunk_path`): chunks/chunk_00000.parquet, …; the convergence check's reruns
# (`convergence_chunk_path`, smojax.study.sweep_convergence): convergence/dt2_chunk_00000.parquet, …
CHUNKS = "chunks"
CHUNK_NAME = "chunk_{:05d}.parquet"
CHUNK_RE = re.compile(r"chunk_(\d{5,})\.parquet")
CONVERGENCE_CHUNKS = "convergence"
CONVERGENCE_CHUNK_NAME = "dt{factor}_chunk_{c:05d}.parquet"
SUBFOLDERS = (CHUNKS, CONVERGENCE_CHUNKS)  # the folders smojax makes inside a results folder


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
    """The marker of `folder`, or None when it has none. A marker of a newer format, or one that is
    not a smojax marker, is refused."""
    f = Path(folder) / MARKER
    if not f.is_file():
        return None
    try:
        m = json.loads(f.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError, OSError):
        raise ResultsExistError(f"{f} is damaged (not JSON); smojax cannot tell which files in {folder} are "
                                "its own. Inspect the folder, then move it away or delete it yourself") from None
    if not isinstance(m, dict) or not isinstance(m.get("files", []), list) or not isinstance(m.get("kind"), str):
        raise ResultsExistError(f"{f} is not a smojax marker (it needs a kind and a list of files). Inspect the "
                                "folder, then move it away or delete it yourself")
    if not isinstance(m.get("format"), int) or m["format"] > FORMAT:
        raise ResultsExistError(f"{folder} was written by a newer smojax (results format {m.get('format')!r}, "
                                f"this one reads {FORMAT}); use that version")
    return m


def legacy_kind(folder: Path) -> str | None:
    """The kind of a results folder written before the marker (a meta.json naming smojax and the
    kind), else None."""
    try:
        meta = json.loads((Path(folder) / "meta.json").read_text())
    except (OSError, ValueError):
        return None
    if isinstance(meta, dict) and "smojax" in meta and meta.get("kind") in KINDS:
        return meta["kind"]
    return None


def folder_kind(folder: Path) -> str | None:
    """The kind of `folder` when it is a smojax results folder (marker, else legacy meta.json), else None."""
    m = read_marker(folder)
    return m.get("kind") if m is not None else legacy_kind(folder)


def _name(folder: Path, name) -> str:
    """`name` when it is a plain relative path inside `folder` (no `..`, not absolute); else refused."""
    plain = (isinstance(name, str) and name and "\0" not in name and not Path(name).is_absolute()
             and Path(name).as_posix() == name and not {"..", "."} & set(Path(name).parts))
    if not plain:
        raise ResultsExistError(f"{Path(folder) / MARKER} or its {LEDGER} lists {name!r}, which is not a plain "
                                "path inside the folder: smojax did not write that. Nothing was deleted; inspect "
                                "the folder, then move it away or delete it yourself")
    return name


def _record(path: Path, root: Path, tmp: bool = False) -> None:
    """Append `path`'s size and SHA-256 (or, with `tmp`, the intent to write it: a temporary file) to
    the ledger of the results folder `root`."""
    rel = Path(path).relative_to(root).as_posix()
    line = ({"path": rel, "tmp": True} if tmp else
            {"path": rel, "size": os.path.getsize(path), "sha256": _sha256(path)})
    with open(Path(root) / LEDGER, "a") as fh:
        fh.write(json.dumps(line) + "\n")


def _results_root(path: Path) -> Path | None:
    """The results folder that `path` is written into (its folder, or one of SUBFOLDERS of one), when
    that folder has a marker."""
    d = Path(path).parent
    if (d / MARKER).is_file():
        return d
    if d.name in SUBFOLDERS and (d.parent / MARKER).is_file():
        return d.parent
    return None


def claim(folder: Path, kind: str, names=()) -> None:
    """Record in the marker of `folder` that smojax writes `names` (paths relative to it) there, and
    in its ledger the size and hash of those of them that exist now."""
    folder = Path(folder)
    m = read_marker(folder) or {}
    names = [_name(folder, str(n)) for n in names if str(n) not in (MARKER, LEDGER)]  # these two go last
    old = [n for n in m.get("files", []) if isinstance(n, str)]
    new = dict(format=FORMAT, kind=m.get("kind", kind), files=sorted(set(old) | set(names)))
    if new != m:
        text = json.dumps(new, indent=1)
        _atomic(folder / MARKER, lambda tmp: Path(tmp).write_text(text + "\n"), record=False)
    for n in names:
        if (folder / n).is_file() and not (folder / n).is_symlink():
            _record(folder / n, folder)


def _ledger(folder: Path) -> dict[str, dict]:
    """{path: its last record} of the ledger of `folder`. A line that is not a record is refused,
    except a last line cut short (a write killed mid-line)."""
    f = Path(folder) / LEDGER
    if f.is_symlink():
        raise ResultsExistError(f"{f} is a symbolic link: this folder was not written by smojax. Nothing was "
                                "deleted; inspect the folder, then move it away or delete it yourself")
    try:
        text = f.read_text()
    except FileNotFoundError:
        return {}
    except (OSError, UnicodeDecodeError) as exc:
        raise ResultsExistError(f"cannot read {f} ({exc}); nothing was deleted") from None
    lines = text.split("\n")
    records = {}
    for i, line in enumerate(lines):
        if not line:
            continue
        try:
            r = json.loads(line)
        except ValueError:
            if i == len(lines) - 1:
                continue  # cut short by a kill: the write it records did not finish either
            r = None
        ok = isinstance(r, dict) and (r.get("tmp") is True or (
            isinstance(r.get("size"), int) and isinstance(r.get("sha256"), str)
            and re.fullmatch(r"[0-9a-f]{64}", r["sha256"])))
        if not ok:
            raise ResultsExistError(f"{f} line {i + 1} is not a record of a file smojax wrote; nothing was "
                                    "deleted. Inspect the folder, then move it away or delete it yourself")
        records[_name(folder, r.get("path"))] = r
    return records


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def removal_plan(folder: Path) -> tuple[list[Path], list[Path]]:
    """(files, folders) that `remove_results(folder)` deletes, checked before anything is: each file is
    one the ledger records, at its recorded size and SHA-256 (a temporary file of an unfinished write
    by its mkstemp name), a regular file whose path inside `folder` has no symbolic link; each
    folder a results folder nested in it (a comparison's laws) or one of SUBFOLDERS. Anything else
    the marker or ledger says, a symlinked results folder, or a recorded file changed since, raises
    ResultsExistError naming it."""
    folder = Path(folder)
    why = "Nothing was deleted; inspect the folder, then move it away or delete it yourself"
    if folder.is_symlink():
        raise ResultsExistError(f"{folder} is a symbolic link to {os.path.realpath(folder)}; --overwrite deletes "
                                "only inside a real results folder. " + why)
    m = read_marker(folder)
    if m is None:
        if legacy_kind(folder) is None:
            raise ResultsExistError(f"{folder} is not a smojax results folder (no {MARKER}); not deleting anything")
    if m is None or m["format"] < FORMAT:
        raise ResultsExistError(f"{folder} was written by a smojax that did not record its files' sizes and "
                                "hashes, so --overwrite cannot tell its files from yours and deletes nothing. "
                                "Move or delete the folder yourself, or choose another --out")
    if (folder / MARKER).is_symlink():
        raise ResultsExistError(f"{folder / MARKER} is a symbolic link. " + why)
    root = Path(os.path.realpath(folder))

    def inside(rel: str) -> Path:
        p = folder / rel
        if os.path.realpath(p) != str(root / rel):  # a link on the way, or out of the folder
            raise ResultsExistError(f"{p} leads through a symbolic link (to {os.path.realpath(p)}); --overwrite "
                                    "deletes only inside the results folder. " + why)
        return p

    files, folders = [], []
    for rel, r in _ledger(folder).items():
        if rel in (MARKER, LEDGER):
            continue  # deleted last, by `remove_results`
        p = inside(rel)
        try:
            st = os.lstat(p)
        except FileNotFoundError:
            continue
        if not stat.S_ISREG(st.st_mode):
            raise ResultsExistError(f"{p} is recorded as a file smojax wrote but is not a plain file. " + why)
        if r.get("tmp"):
            if not TMP_RE.fullmatch(p.name):
                raise ResultsExistError(f"{folder / LEDGER} records {rel!r} as a temporary file, which is not "
                                        "a name smojax gives one. " + why)
        elif st.st_size != r["size"] or _sha256(p) != r["sha256"]:
            raise ResultsExistError(f"{p} changed since smojax wrote it (its size or SHA-256 differs from the "
                                    f"record in {LEDGER}): it may be yours now. Nothing was deleted; move it out of "
                                    "the folder (or delete it yourself) and run again")
        files.append(p)
    for rel in m.get("files", []):
        _name(folder, rel)
        p = inside(rel)
        if p.is_dir() and (p / MARKER).is_file():  # a nested results folder (a law of a comparison)
            sub_files, sub_folders = removal_plan(p)
            files += sub_files
            folders += sub_folders + [p]
    for d in SUBFOLDERS:
        if (folder / d).is_dir():
            folders.append(inside(d))
    return files, folders


def remove_results(folder: Path) -> list[str]:
    """Delete the files smojax recorded in `folder` (`removal_plan`: all checked before the first is
    deleted), then its marker and ledger, then the folders they leave empty, the results folder itself
    included, never a folder above it; returns the names of what is left (the user's own files)."""
    folder = Path(folder)
    files, folders = removal_plan(folder)
    for f in files:
        f.unlink(missing_ok=True)
    for d in [*folders, folder]:
        for f in (d / LEDGER, d / MARKER):  # last: until the files are gone the folder stays recognisable
            if not f.is_symlink():
                f.unlink(missing_ok=True)
        try:
            d.rmdir()
        except OSError:
            pass  # holds the user's files
    if not folder.is_dir():
        return []
    return sorted(str((Path(d) / n).relative_to(folder)) for d, _, names in os.walk(folder) for n in names)


def check_target(out: Path, overwrite: bool = False, resume: bool = False, kind: str = "run") -> None:
    """Refuse to write into a non-empty folder unless the user said --overwrite (or --resume), and
    refuse --overwrite of a folder whose files smojax cannot delete safely (`removal_plan`); check
    that the folder can be written."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ResultsExistError(f"{out} exists and is not a folder; choose another --out")
    if out.exists() and any(out.iterdir()):
        if not (overwrite or resume):
            hint = ("--resume to finish it, " if kind in ("sweep", "tune") and folder_kind(out) == kind else "")
            raise ResultsExistError(
                f"results folder {out} already exists and is not empty; pass {hint}--overwrite to replace "
                "the results smojax wrote there, or --out DIR for a new folder")
        if overwrite and read_marker(out) is None and legacy_kind(out) is None:
            raise ResultsExistError(
                f"--overwrite: {out} is not a smojax results folder (it has no {MARKER} and no smojax "
                "meta.json); not deleting anything in it. Choose another --out")
        if overwrite:
            removal_plan(out)  # a folder whose files cannot be deleted safely: refused before computing
    check_writable(out)


# ---------------------------------------------------------------- one writer per results folder


def lock_paths(out: Path) -> tuple[Path, Path]:
    """The lock file beside `out` (held with flock: the kernel lets go of it when its process dies,
    so a lock is never stale in itself) and the owner file that names who holds it."""
    out = Path(out)
    return out.parent / f".{out.name}.lock", out.parent / f".{out.name}.lock.json"


def _owner(path: Path, wait: float = 0.0) -> str | None:
    """'PID N on HOST (since …: command)' from an owner file, waiting up to `wait` s for it to appear
    (the holder writes it just after it took the lock)."""
    t_end = time.monotonic() + wait
    while True:
        try:
            o = json.loads(Path(path).read_text())
            return (f"process {o['pid']} on {o['host']} (since {o['started']}: "
                    f"{' '.join(map(str, o.get('command', [])))})")
        except (OSError, ValueError, KeyError, TypeError):
            if time.monotonic() >= t_end:
                return None
            time.sleep(0.05)


@contextmanager
def writer(out: Path, stream=None):
    """Hold the one-writer lock of the results folder `out` while the block runs.

    A second writer is refused (ResultsBusyError naming the owner). A lock left by a process that
    died (its owner file is still there, its flock is gone) is taken over, with a message; so are the
    staging folders beside `out` that it left (`make_staging`): no writer can be using them now."""
    from filelock import FileLock, Timeout

    stream = sys.stderr if stream is None else stream
    out = Path(out)
    check_writable(out.parent)
    out.parent.mkdir(parents=True, exist_ok=True)
    lock_file, owner_file = lock_paths(out)
    lock = FileLock(lock_file, timeout=0)
    try:
        lock.acquire()
    except Timeout:
        who = _owner(owner_file, wait=2.0) or "a process that has not yet said which"
        raise ResultsBusyError(f"{out} is being written by another smojax: {who}. Wait for it to finish "
                               "(or stop it), or choose another --out") from None
    try:
        dead = _owner(owner_file)
        if dead is not None:
            print(f"note: the lock on {out} was left by {dead}, which is no longer running; taking it over",
                  file=stream)
        _atomic(owner_file, lambda tmp: Path(tmp).write_text(json.dumps(dict(
            pid=os.getpid(), host=socket.gethostname(), started=time.strftime("%Y-%m-%d %H:%M:%S %z"),
            command=sys.argv)) + "\n"), record=False)
        for old in sorted(out.parent.glob(f".{glob.escape(out.name)}.staging-*")):
            if old.is_dir() and not old.is_symlink():
                shutil.rmtree(old)
                print(f"note: removed {old}, the staging folder of an interrupted run", file=stream)
        yield
    finally:
        owner_file.unlink(missing_ok=True)
        lock.release()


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


def _atomic(path: Path, write, record: bool = True) -> None:
    """Write `path` through a temporary file renamed into place; in a results folder, the temporary
    file and then the written file are recorded in its ledger (`removal_plan`)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    root = _results_root(path) if record else None
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=TMP_SUFFIX, dir=path.parent)
    os.close(fd)
    try:
        if root is not None:
            _record(path.parent / os.path.basename(tmp), root, tmp=True)
        write(tmp)
        os.chmod(tmp, 0o666 & ~umask())  # mkstemp makes 0600; results are shared like any file
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    if root is not None:
        _record(path, root)


def jsonable(o):
    """NumPy scalars and arrays as plain JSON values; NaN/inf as null; a complex number as
    [re, im] unless it is real; a `Config` as its resolved dict."""
    if isinstance(o, Config):
        return jsonable(o.to_dict())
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


def write_npz(path: Path, arrays: dict) -> None:
    """NumPy arrays in an .npz file, atomically; plain dtypes only, so that it is read back with
    `np.load(…, allow_pickle=False)` (a results folder is untrusted: never a pickle)."""
    def write(tmp):
        with open(tmp, "wb") as fh:
            np.savez(fh, **{k: np.asarray(v) for k, v in arrays.items()})

    _atomic(Path(path), write)


def write_parquet(path: Path, df) -> None:
    _atomic(Path(path), lambda tmp: df.to_parquet(tmp, index=False))


def write_config(out: Path, cfg: Config) -> None:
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


def meta(cfg: Config, dtype: str, **timing) -> dict:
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
        dtype=dtype, seed=cfg.seed, name=cfg.name, plant=plant_record(cfg), **timing)


def plant_record(cfg: Config) -> dict | None:
    """The plant's name, docstring, states, outputs, parameters, model reference and file hash."""
    from smojax.model.plants import describe

    try:
        return describe(cfg.system)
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
