"""The plants a config can name (`system.kind`), as a registry.

Each entry builds a `Plant` from the config's [system] table:

* `example_6_1`, `example_6_2`: the paper's examples (`smojax.model.examples`), physical parameters
  overridable with `system.physical`;
* `custom`: a linear plant from the matrices A, B, C, D, E of the config;
* `python`: your own `Plant`, from `system.model = "path/to/file.py:attr"` (a path relative to the
  config file) or `"package.module:attr"` (importable), naming a `Plant` or a function returning one.

A python model is recorded by its reference and the SHA-256 of its file (`system.model_sha256`), so
that a results folder's config.toml reruns the same plant and refuses a file that has changed since.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from smojax.model.examples import EXAMPLE_6_1, EXAMPLE_6_2
from smojax.registry import (ConfigError, Registry, import_source, is_file_target, relative_source, resolve_source,
                             user_line)
from smojax.model.system import Plant, PlantError, linear_system, where

PLANTS = Registry("system.kind")


@dataclass(frozen=True)
class PlantKind:
    name: str
    make: Callable[[Any], Plant]  # the validated [system] section (config.spec) -> Plant
    description: str


def _builtin(plant: Plant):
    return lambda s: plant.with_params(**s.physical)


def _custom(s) -> Plant:
    if s.physical:
        raise ConfigError(f"system.physical: a custom linear plant has no physical parameters (got "
                          f"{sorted(s.physical)}); use system.kind = 'python' for a plant with parameters")
    return linear_system(*(np.asarray(getattr(s, k)) for k in "ABCDE"), name="custom")


def _python(s) -> Plant:
    ref = s.model
    if not ref:
        raise ConfigError("system.kind = 'python' needs system.model = \"path/to/plant.py:attr\" (relative to "
                          "the config file) or \"package.module:attr\"")
    plant = load_model(ref)
    return plant.with_params(**s.physical).check()


PLANTS.register(PlantKind("example_6_1", _builtin(EXAMPLE_6_1), EXAMPLE_6_1.doc))
PLANTS.register(PlantKind("example_6_2", _builtin(EXAMPLE_6_2), EXAMPLE_6_2.doc))
PLANTS.register(PlantKind("custom", _custom, "a custom linear system (A, B, C, D, E from the config)"))
PLANTS.register(PlantKind("python", _python, "a plant defined in Python (system.model names a smojax.Plant)"))


def register_plant(plant: Plant, name: str | None = None, replace: bool = False) -> Plant:
    """Make `plant` a `system.kind` of its own (`name`, default plant.name): the Python-API way to
    study a Plant, as `system.kind = "python"` is the file way. Its parameters stay overridable
    with `system.physical` and can be sampled as `system.physical.<name>`."""
    plant.check()
    PLANTS.register(PlantKind(name or plant.name, lambda s: plant.with_params(**s.physical),
                              plant.doc or f"the plant {plant.name!r} (registered from Python)"),
                    replace=replace)
    return plant


# ---------------------------------------------------------------- python models


def split_ref(ref: str) -> tuple[str, str]:
    """'path/file.py:attr' or 'pkg.module:attr' → (target, attr); the attr is required."""
    target, sep, attr = ref.rpartition(":")
    if not sep or not target or not attr.isidentifier():
        raise ConfigError(f"system.model = {ref!r}: write it as \"path/to/plant.py:name\" or "
                          "\"package.module:name\", where name is a Plant or a function returning one")
    return target, attr


def resolve_ref(ref: str, base: Path | None) -> tuple[str, str | None]:
    """(reference with an absolute file path, its SHA-256) for a file reference relative to `base`
    (the config file's folder; the current folder if None); a module reference stays as written, with
    the hash of its source file where it has one."""
    target, attr = split_ref(ref)
    target, digest = resolve_source(target, base, f"system.model = {ref!r}", "plant")
    return f"{target}:{attr}", digest


def relative_ref(ref: str, folder: Path) -> str:
    """A file reference rewritten relative to `folder` (where a config.toml that names it is written),
    so that the results folder can be moved with the repository; module references are unchanged."""
    target, attr = split_ref(ref)
    return f"{relative_source(target, folder)}:{attr}"


def load_model(ref: str) -> Plant:
    """The Plant that a resolved reference names (`resolve_ref`); errors name the file and the fix."""
    target, attr = split_ref(ref)
    mod, shown = _import(target, ref)
    if not hasattr(mod, attr):
        have = sorted(k for k, v in vars(mod).items() if not k.startswith("_")
                      and (isinstance(v, Plant) or (callable(v) and getattr(v, "__module__", None) == mod.__name__)))
        raise ConfigError(f"system.model = {ref!r}: {shown} has no attribute {attr!r}"
                          + (f" (it defines: {', '.join(have)})" if have else "")
                          + f"; name a Plant or a function returning one, e.g. \"{target}:plant\"")
    obj = getattr(mod, attr)
    if isinstance(obj, Plant):
        plant = obj
    elif callable(obj):
        try:
            plant = obj()
        except (Exception, SystemExit) as exc:  # noqa: BLE001  (user code; sys.exit() in it too)
            raise PlantError(f"system.model = {ref!r}: the factory {where(obj)} raised {type(exc).__name__}: "
                             f"{exc}{user_line(exc, shown)}; fix it so that {attr}() returns a smojax.Plant") from None
        if not isinstance(plant, Plant):
            raise PlantError(f"system.model = {ref!r}: {where(obj)} returned {type(plant).__name__}, not a "
                             "smojax.Plant; return Plant(name=…, A=…, …)")
    else:
        raise ConfigError(f"system.model = {ref!r}: {shown}:{attr} is a {type(obj).__name__}, not a "
                          "smojax.Plant or a function returning one")
    doc = plant.doc or (obj.__doc__ if callable(obj) and not isinstance(obj, Plant) and obj.__doc__ else "") \
        or (mod.__doc__ or "")
    return plant.replace(doc=doc, source=plant.source or shown)


def _import(target: str, ref: str):
    return import_source(target, f"system.model = {ref!r}", "plant", error=PlantError)


def describe(s) -> dict:
    """The plant of a validated [system] section, in words (for meta.json and the report): name, doc,
    states, outputs, parameters and, for a python model, its reference and file hash."""
    plant = PLANTS[s.kind].make(s)
    out = plant.describe()
    if out.get("source") and Path(out["source"]).is_absolute():
        out["source"] = os.path.relpath(out["source"])
    if s.model:  # named from the current folder (the repository root for the shipped studies)
        target, attr = split_ref(s.model)
        shown = os.path.relpath(target) if is_file_target(target) and Path(target).is_absolute() else target
        out.update(model=f"{shown}:{attr}", model_sha256=s.model_sha256)
    return out
