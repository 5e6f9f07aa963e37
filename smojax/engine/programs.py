"""Compiled programs kept across runs, traced and lowered once: `jit(fn, key=...)`.

JAX's persistent compilation cache (`runner.use_compilation_cache`) finds a compiled program by its
lowered module, so a warm run still traces the simulation and lowers it before the lookup: 1.4–2.5 s
for Example 6.1's run, against 0.13 s of simulating. Here the program's `jax.export` serialisation
(StableHLO, with the tree structure of its arguments and results) is kept beside the compiled ones,
in <compilation cache>/exported/, under a key of everything that determines the program:

* `key`, given by the caller: what the program is and the resolved config it was built from (the
  values too: dt sets the number of steps, a delay the buffer's length, both baked into the program);
* the arguments' tree structure, shapes, dtypes and shardings, and whether x64 is on;
* the device set (platform, kind, count) and the number of processes;
* the versions of jax, jaxlib, numpy, ml_dtypes and optax;
* the source of smojax and of every loaded Python module that is not part of the Python installation
  or its site-packages: plugin files, user plant files, a user's script that registers a piece.

A repeated run then deserialises the program (10 ms), lowers its call (0.3 s) and loads the executable
from the compilation cache; the first run exports it (the export's own tracing and lowering, as
before). A program of several processes (jax.distributed) is not kept: it is traced as before. A
program that cannot be exported (a callback to Python, say) is compiled as before and not kept.
Deleting the folder is always safe.
"""
from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import os
import pickle
import sys
import sysconfig
import tempfile
from importlib import metadata
from pathlib import Path
from typing import Callable

import jax
import numpy as np

from smojax.config.spec import Config

VERSIONED = ("jax", "jaxlib", "numpy", "ml_dtypes", "optax")  # the libraries whose code is traced


def folder() -> Path | None:
    """<compilation cache>/exported, or None where the compilation cache is off (the test suite)."""
    root = jax.config.jax_compilation_cache_dir
    return Path(root) / "exported" if root else None


def _canonical(obj):
    """The key as JSON: arrays as nested lists, numbers exact (repr of a float round-trips), a
    `Config` as its resolved dict."""
    if isinstance(obj, Config):
        return _canonical(obj.to_dict())
    if isinstance(obj, dict):
        return {str(k): _canonical(v) for k, v in sorted(obj.items(), key=lambda kv: str(kv[0]))}
    if isinstance(obj, (list, tuple)):
        return [_canonical(v) for v in obj]
    if isinstance(obj, (np.ndarray, np.generic)):
        return {"array": np.asarray(obj).tolist(), "dtype": str(np.asarray(obj).dtype)}
    if isinstance(obj, float):
        return repr(obj)
    if obj is None or isinstance(obj, (bool, int, str)):
        return obj
    return repr(obj)


def _file_hash(path: str) -> str:
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()


@functools.cache
def _smojax_source() -> str:
    """SHA-256 of every .py file of the smojax package (once per process: ~60 files, a few ms)."""
    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for p in sorted(root.rglob("*.py")):
        h.update(str(p.relative_to(root)).encode() + b"\0" + bytes.fromhex(_file_hash(str(p))))
    return h.hexdigest()


@functools.cache
def _versions() -> dict:
    out = {}
    for name in VERSIONED:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def _installed_roots() -> tuple[str, ...]:
    paths = sysconfig.get_paths()
    return tuple(os.path.realpath(paths[k]) + os.sep for k in ("stdlib", "platstdlib", "purelib", "platlib"))


def user_sources() -> dict:
    """{file: SHA-256} of the loaded modules outside the Python installation and its site-packages
    (and outside smojax, hashed as a whole): the user code a traced program may call."""
    installed, own = _installed_roots(), str(Path(__file__).resolve().parents[1]) + os.sep
    out = {}
    for mod in list(sys.modules.values()):
        path = getattr(mod, "__file__", None)
        if not path or not path.endswith(".py"):
            continue
        real = os.path.realpath(path)
        if real.startswith(installed) or real.startswith(own) or not os.path.isfile(real):
            continue
        out[real] = _file_hash(real)
    return dict(sorted(out.items()))


def _signature(leaves, shardings) -> list:
    return [[str(jax.typeof(a)), None if s is None else repr(s)] for a, s in zip(leaves, shardings)]


def program_key(key, in_tree, leaves, shardings, devices) -> str:
    """The hex key of a program: the caller's `key` and everything else that determines it."""
    text = json.dumps({
        "key": _canonical(key), "in_tree": str(in_tree), "args": _signature(leaves, shardings),
        "x64": bool(jax.config.jax_enable_x64),
        "devices": [[d.platform, d.device_kind] for d in devices], "processes": jax.process_count(),
        "versions": _versions(), "smojax": _smojax_source(), "user": user_sources(),
    }, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()


def _leaf_shardings(in_shardings, args) -> list:
    """One sharding (or None) per leaf of `args`, from one per argument (or None for all)."""
    if in_shardings is None:
        return [None] * len(jax.tree.leaves(args))
    return [s for a, sh in zip(args, in_shardings) for s in [sh] * len(jax.tree.leaves(a))]


def _read(path: Path):
    """(Exported, out_tree) from the folder, or None: absent, truncated or foreign (then made again)."""
    try:
        with open(path, "rb") as f:
            blob = pickle.load(f)
        return jax.export.deserialize(bytearray(blob["exported"])), blob["out_tree"]
    except Exception:  # noqa: BLE001
        return None


def _write(path: Path, exported, out_tree) -> None:
    """Write atomically: a concurrent run reads the old file or the new one, never half of one. A
    folder that cannot be written, or a result type that cannot be pickled (a class defined inside a
    function), keeps nothing: the program was compiled all the same."""
    try:
        blob = pickle.dumps({"exported": bytes(exported.serialize()), "out_tree": out_tree})
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-")
    except (OSError, pickle.PicklingError, AttributeError, TypeError):
        return
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(blob)
        os.replace(tmp, path)
    except BaseException as exc:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        if not isinstance(exc, OSError):  # a full disk keeps nothing; an interrupt goes on
            raise


def compile_program(fn: Callable, args: tuple, *, key, in_shardings=None, out_shardings=None, devices=None,
                    compile: Callable = lambda lowered: lowered.compile()):
    """`fn` compiled for `args` (arrays or jax.ShapeDtypeStruct pytrees, one per positional argument):
    a callable of arguments of that structure, returning `fn`'s pytree. `compile(lowered)` compiles
    (the chunk runner passes its XLA options). Kept in `folder()` under `program_key`; where the
    compilation cache is off, or the run has several processes, this is jit(fn).lower(*args) compiled."""
    shard = {k: v for k, v in (("in_shardings", in_shardings), ("out_shardings", out_shardings)) if v is not None}
    where = folder()
    if where is None or jax.process_count() > 1:
        return compile(jax.jit(fn, **shard).lower(*args))
    leaves, in_tree = jax.tree.flatten(args)
    leaf_sh = _leaf_shardings(in_shardings, args)
    devices = list(devices) if devices is not None else jax.devices()
    path = where / f"{program_key(key, in_tree, leaves, leaf_sh, devices)}.jaxexport"
    avals = [jax.typeof(a) for a in leaves]  # a Python number too (weakly typed)
    specs = [jax.ShapeDtypeStruct(v.shape, v.dtype, weak_type=v.weak_type, sharding=s) for v, s in zip(avals, leaf_sh)]
    flat_shard = dict(shard, **({"in_shardings": tuple(leaf_sh)} if in_shardings is not None else {}))
    found = _read(path)
    if found is None:
        traced = {}

        def flat(*xs):  # the program of the leaves; its result's structure noted while it is traced
            out = fn(*jax.tree.unflatten(in_tree, xs))
            traced["out_tree"] = jax.tree.structure(out)
            return jax.tree.leaves(out)

        try:
            exported = jax.export.export(jax.jit(flat, **flat_shard))(*specs)
        except Exception:  # noqa: BLE001  (not exportable, e.g. a host callback: compiled as before)
            return compile(jax.jit(fn, **shard).lower(*args))
        out_tree = traced["out_tree"]
        _write(path, exported, out_tree)
    else:
        exported, out_tree = found
    program = compile(jax.jit(exported.call, **flat_shard).lower(*specs))

    def call(*a):
        return jax.tree.unflatten(out_tree, program(*jax.tree.leaves(a)))

    return call


def kept_value(key, compute: Callable[[], list], size: int) -> list:
    """`compute()`, `size` numbers determined by `key` and the program it runs, kept in `folder()`
    as JSON under the program key of `key` (so a changed smojax or user source, JAX version, x64
    flag or device set computes them again); computed each time where the cache is off. For a
    design-time result whose program costs more to load than it takes to run."""
    where = folder()
    if where is None or jax.process_count() > 1:
        return compute()
    path = where / f"{program_key(key, None, [], [], jax.devices())}.json"
    try:
        value = json.loads(path.read_text())["value"]
        if isinstance(value, list) and len(value) == size and all(isinstance(v, float) for v in value):
            return value
    except (OSError, ValueError, KeyError, TypeError):  # absent, truncated or foreign: computed again
        pass
    value = [float(v) for v in compute()]
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-")
        with os.fdopen(fd, "w") as f:
            json.dump({"key": _canonical(key), "value": value}, f)
        os.replace(tmp, path)  # atomically: a concurrent run reads the old file or the new one
    except OSError:
        pass
    return value


class jit:
    """`jax.jit(fn)` whose programs are kept across runs (`compile_program`): one per structure,
    shapes and dtypes of the arguments it is called with, compiled on the first such call."""

    def __init__(self, fn: Callable, *, key):
        self.fn, self.key, self._programs = fn, key, {}

    def __call__(self, *args):
        leaves, tree = jax.tree.flatten(args)
        sig = (tree, tuple(map(jax.typeof, leaves)))
        program = self._programs.get(sig)
        if program is None:
            program = self._programs[sig] = compile_program(self.fn, args, key=self.key)
        return program(*args)
