"""Registries of interchangeable pieces (schemes, injection laws, fault and noise kinds, plants),
the parameters such a piece declares (`Param`), and the user files that register pieces.

A registry maps a name to an object. Looking up a name that is not registered is an error that lists
the registered names, never a fallback; the config validator takes its valid names, and the keys of
the parameters the pieces declare, from here.
"""
from __future__ import annotations

import difflib
import hashlib
import importlib
import importlib.util
import os
import sys
import traceback
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np


class ConfigError(ValueError):
    """The experiment file or an override is wrong; the message says which key and what to do."""


def check_keys(table, known, section: str) -> None:
    """Refuse a key of `table` that is not in `known`, naming the nearest known one."""
    for k in table:
        if k not in known:
            near = difflib.get_close_matches(k, list(known), n=1)
            raise ConfigError(f"unknown {section} key '{section}.{k}'" + (f"; did you mean '{section}.{near[0]}'?"
                              if near else "") + f" (known: {', '.join(known)})")


class Registry(Mapping):
    """{name: object}, filled by `register`. `what` names the config key the names are for; `check`
    (name, obj) refuses an object that does not fit the others (it raises ValueError)."""

    def __init__(self, what: str, check=None):
        self.what, self.check = what, check
        self._items: dict = {}

    def register(self, obj, name: str | None = None, *, replace: bool = False):
        """Add `obj` under `name` (default `obj.name`); usable as a class decorator, which registers
        an instance of the class. A name is registered once unless `replace`."""
        if isinstance(obj, type):
            self.register(obj(), name, replace=replace)
            return obj
        name = name or obj.name
        if name in self._items and not replace:
            raise ValueError(f"{self.what}: {name!r} is already registered")
        if self.check is not None:
            self.check(name, obj)
        self._items[name] = obj
        return obj

    def unregister(self, name: str) -> None:
        self._items.pop(name, None)

    def __getitem__(self, name):
        try:
            return self._items[name]
        except (KeyError, TypeError):
            raise ConfigError(f"{self.what} = {name!r} is not one of {', '.join(map(repr, self._items))}") from None

    def __contains__(self, name) -> bool:
        return isinstance(name, str) and name in self._items

    def __iter__(self):
        return iter(self._items)

    def __len__(self) -> int:
        return len(self._items)

    def names(self) -> tuple[str, ...]:
        return tuple(self._items)


# ---------------------------------------------------------------- declared parameters


@dataclass(frozen=True)
class Param:
    """A number an extension declares for itself: its config key's default, its bounds and what it is.

    `default` None: no default (a law then needs it given). Bounds `lo`, `hi` (None: unbounded) are
    inclusive, or exclusive with `strict`. `per_injection`: one value per injection [for w₁, for w₂]
    (injection i reads element i); else one number. `per_sample`: a per-sample leaf of the params, so
    a study may vary it without recompiling (a window of the metrics is not one)."""

    default: float | tuple | None = None
    lo: float | None = None
    hi: float | None = None
    strict: bool = False
    per_injection: bool = False
    per_sample: bool = True
    doc: str = ""

    def __call__(self, value) -> bool:
        """Whether `value` (a number, or every element of a list) lies inside the bounds."""
        x = np.asarray(value, float)
        ok = np.ones(x.shape, bool)
        if self.lo is not None:
            ok &= x > self.lo if self.strict else x >= self.lo
        if self.hi is not None:
            ok &= x < self.hi if self.strict else x <= self.hi
        return bool(np.all(ok))

    @property
    def rule(self) -> str:
        """The bounds in words: '> 0', '≥ 1', 'in [0, 1]'."""
        lt, gt = ("<", ">") if self.strict else ("≤", "≥")
        if self.lo is not None and self.hi is not None:
            return f"in {'(' if self.strict else '['}{self.lo:g}, {self.hi:g}{')' if self.strict else ']'}"
        if self.lo is not None:
            return f"{gt} {self.lo:g}"
        return f"{lt} {self.hi:g}" if self.hi is not None else "a number"

    def fill(self):
        """The value where none is given: the default, else zeros (for a law not in use)."""
        if self.default is not None:
            return self.default
        return (0.0, 0.0) if self.per_injection else 0.0


def param_field(default=None, **kw):
    """A dataclass field declared as a `Param` (its metadata), so that its defaults and bounds are
    stated once, on the dataclass, and the config's schema is read from it (`declared`)."""
    return field(default=default, metadata={"param": Param(default, **kw)})


def declared(cls) -> dict[str, Param]:
    """{field name: Param} of a dataclass whose fields are `param_field`s."""
    return {f.name: f.metadata["param"] for f in fields(cls) if "param" in f.metadata}


# ---------------------------------------------------------------- user source files
# A user's Python file (a plant, a plugin) is named by a path relative to the config file, or by an
# importable module; it is recorded with its SHA-256 so that a rerun refuses a file that has changed.


def is_file_target(target: str) -> bool:
    return target.endswith(".py") or "/" in target or os.sep in target


def file_hash(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def resolve_source(target: str, base: Path | None, what: str, noun: str) -> tuple[str, str | None]:
    """(`target` with an absolute file path, its SHA-256) for a file relative to `base` (the config
    file's folder; the current folder if None); a module stays as written, with the hash of its source
    file where it has one. `what` ('system.model = …') and `noun` ('plant') word the errors."""
    if is_file_target(target):
        path = Path(target).expanduser()
        if not path.is_absolute():
            path = (base or Path.cwd()) / path
        path = Path(os.path.normpath(path.absolute()))
        if path.is_file() and path.suffix != ".py":
            raise ConfigError(f"{what}: {str(path)!r} is not a Python file (its name does not end in .py); name "
                              f"the .py file that defines the {noun}, e.g. plants/motor.py:plant")
        if not path.is_file():
            rel = (f" (resolved relative to the config file's folder {base})"
                   if base and not Path(target).expanduser().is_absolute() else "")
            raise ConfigError(f"{what}: {noun} file {str(path)!r} does not exist{rel}; fix the "
                              "path (a file path is relative to the config file)")
        return str(path), file_hash(path)
    try:
        spec = importlib.util.find_spec(target)
    except (ImportError, ValueError) as exc:
        spec, why = None, f" ({exc})"
    else:
        why = ""
    if spec is None:
        raise ConfigError(f"{what}: no module {target!r} can be imported{why}; give a file "
                          "path ending in .py (relative to the config file) or an importable module")
    origin = spec.origin if spec.origin and Path(spec.origin).is_file() else None
    return target, file_hash(Path(origin)) if origin else None


def relative_source(target: str, folder: Path) -> str:
    """An absolute file path rewritten relative to `folder` (where a config.toml that names it is
    written), so that a results folder can be moved with the repository; a module is unchanged."""
    if not is_file_target(target) or not Path(target).is_absolute():
        return target
    return os.path.relpath(target, Path(folder).absolute())


def user_line(exc, shown) -> str:
    """' (at file, line n)': where a syntax error is, or the last frame of a traceback outside
    smojax and Python's import machinery: the user's."""
    if isinstance(exc, SyntaxError) and exc.filename:
        return f" (at {exc.filename}, line {exc.lineno})"
    frames = [f for f in traceback.extract_tb(exc.__traceback__)
              if "smojax" not in Path(f.filename).parts[-2:-1] and not f.filename.startswith("<")]
    return f" (at {frames[-1].filename}, line {frames[-1].lineno})" if frames else ""


_MODULES: dict[str, object] = {}  # SHA-256 of a file's content -> its module


def _import_file(path: str, digest: str):
    """The module of a file, run once per file content: the same content found at another path is
    the module already run (what it registered is registered once); a changed file is a new one."""
    if digest in _MODULES:
        return _MODULES[digest]
    name = f"smojax_user_{Path(path).stem}_{digest[:12]}"
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    try:
        spec.loader.exec_module(mod)
    except BaseException:
        sys.modules.pop(name, None)
        raise
    _MODULES[digest] = mod
    return mod


def import_source(target: str, what: str, noun: str, error=ConfigError):
    """(module, how it is shown) of a resolved file or module; a failure is an `error` naming the
    file, the user's line and the fix."""
    if is_file_target(target):
        path = Path(target)
        if not path.is_file():
            raise ConfigError(f"{what}: {noun} file {target!r} does not exist; fix the path")
        shown = str(path)
        try:
            return _import_file(str(path), file_hash(path)), shown
        except (Exception, SystemExit) as exc:  # noqa: BLE001  (user code; sys.exit() in it too)
            raise error(f"{what}: importing the {noun} file {shown} raised "
                        f"{type(exc).__name__}: {exc}{user_line(exc, shown)}; fix the file") from None
    try:
        mod = importlib.import_module(target)
    except (Exception, SystemExit) as exc:  # noqa: BLE001
        raise error(f"{what}: importing module {target!r} raised {type(exc).__name__}: "
                    f"{exc}{user_line(exc, target)}; fix the module or the reference") from None
    return mod, getattr(mod, "__file__", None) or target
