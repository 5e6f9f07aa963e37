"""The validated config as typed, frozen objects: `Config`, one frozen dataclass per [section].

`smojax.config.validate` checks a TOML experiment against the schema and returns a `Config`; below
that edge the workflows read `cfg.solver.dt`, `cfg.observer.injection`, … and never the raw dict.
Each section's fields are the schema's keys in the schema's order. The schema of [observer],
[fault] and [metrics] grows with what the registered pieces declare (a plugin's law adds its
parameters), so the section classes are made from the keys a config holds (`section_class`), not
written out a second time. A derived config (a rerun at dt/2, one law of a comparison, a tuned
candidate) is `cfg.with_values({"solver.dt": …})`, a new object; nothing edits a config in place.
`to_dict()` gives the nested dict back, for `to_toml`, the results folder's records and the keys
of the compilation cache.
"""
from __future__ import annotations

import copy
import functools
from collections.abc import Mapping
from dataclasses import fields, make_dataclass, replace
from typing import Any


FREE = ("sweep", "tune", "worst")  # the free tables: each parsed into its spec by its own module


@functools.lru_cache(maxsize=None)
def section_class(section: str, keys: tuple[str, ...]) -> type:
    """The frozen dataclass of one [section] holding `keys` (their order is the TOML's)."""
    name = "".join(w.capitalize() for w in section.split("_"))
    cls = make_dataclass(name, [(k, Any) for k in keys], frozen=True,
                         namespace={"__doc__": f"The validated [{section}] table: its keys as fields."})
    cls.__module__ = __name__
    return cls


def _section(section: str, table: Mapping):
    return section_class(section, tuple(table))(**table)


def _as_dict(section) -> dict:
    return {f.name: copy.deepcopy(getattr(section, f.name)) for f in fields(section)}


class Config:
    """A validated experiment: the top-level keys (name, seed, …) and one frozen object per section.

    The free tables ([sweep], [tune], [worst]) stay as their TOML tables (each read gives a copy), parsed into
    their specs by `smojax.config` (`study.parse_study`, `convergence.parse`, `tune_spec.parse_tune`,
    `worst.parse_worst`, …); `None` where the file has none."""

    __slots__ = ("_top", "_sections", "_free")

    def __init__(self, top: Mapping, sections: Mapping, free: Mapping):
        object.__setattr__(self, "_top", dict(top))
        object.__setattr__(self, "_sections", {s: _section(s, t) for s, t in sections.items()})
        object.__setattr__(self, "_free", {k: copy.deepcopy(v) for k, v in free.items()})

    @classmethod
    def from_dict(cls, d: Mapping, sections) -> "Config":
        """From the dict `validate` resolves: `sections` are the names of the typed tables."""
        return cls({k: v for k, v in d.items() if k not in sections and k not in FREE},
                   {s: d[s] for s in sections if s in d}, {k: d[k] for k in FREE if k in d})

    def __getattr__(self, name):
        for part in (self._sections, self._top):
            if name in part:
                return part[name]
        if name in self._free:  # a copy: the caller may not change this config through it
            return copy.deepcopy(self._free[name])
        if name in FREE:
            return None
        raise AttributeError(f"a Config has no key or section {name!r}")

    def __setattr__(self, name, value):
        raise AttributeError("a Config is frozen: derive a new one with cfg.with_values({...})")

    def __reduce__(self):  # copy, deepcopy and pickle rebuild it through __init__
        return Config, (self._top, {s: _as_dict(v) for s, v in self._sections.items()}, self._free)

    def __eq__(self, other):
        return isinstance(other, Config) and self.to_dict() == other.to_dict()

    __hash__ = None

    def __repr__(self):
        return f"Config(name={self._top.get('name')!r})"

    def value(self, key: str):
        """The value of a dotted key: "solver.dt", "plant.physical.c" (None where a table lacks it),
        "seed"."""
        section, _, sub = key.partition(".")
        node = getattr(self, section)
        for part in sub.split(".") if sub else ():
            node = node.get(part) if isinstance(node, Mapping) else getattr(node, part)
        return node

    def to_dict(self) -> dict:
        """The resolved nested dict (a copy), in the TOML's order: top-level keys first."""
        out = copy.deepcopy(self._top)
        out.update({s: _as_dict(v) for s, v in self._sections.items()})
        out.update(copy.deepcopy(self._free))
        return out

    def with_values(self, changes: Mapping[str, Any]) -> "Config":
        """A new Config with dotted keys replaced: {"solver.dt": 5e-4, "observer.k1": [1, 2]}, a whole
        free table {"sweep": {...}} (None removes it), or a top-level key {"name": …}. The values are
        the validated ones the caller derived (halved dt, a tuned gain); a key the section does not
        hold is refused."""
        top, sections, free = dict(self._top), dict(self._sections), copy.deepcopy(self._free)
        for key, value in changes.items():
            section, _, sub = key.partition(".")
            if section in sections and sub:
                head, _, leaf = sub.partition(".")
                old = sections[section]
                if head not in {f.name for f in fields(old)}:
                    raise KeyError(f"[{section}] has no key {head!r}")
                if leaf:  # a table's entry: system.physical.<name>
                    value = {**(getattr(old, head) or {}), leaf: value}
                sections[section] = replace(old, **{head: value})
            elif sub:
                raise KeyError(f"no section [{section}] for {key!r}")
            elif section in FREE:
                if value is None:
                    free.pop(section, None)
                else:
                    free[section] = copy.deepcopy(dict(value))
            elif section in sections:
                sections[section] = _section(section, value)
            elif key in top:
                top[key] = value
            else:
                raise KeyError(f"a Config has no key or section {key!r}")
        new = object.__new__(Config)
        for k, v in (("_top", top), ("_sections", sections), ("_free", free)):
            object.__setattr__(new, k, v)
        return new

    def replace(self, **tables) -> "Config":
        """A new Config with whole tables or top-level keys replaced, as `dataclasses.replace`:
        cfg.replace(sweep={...}, name="x") (`with_values` takes dotted keys)."""
        return self.with_values(tables)

    def with_observer(self, **values) -> "Config":
        """A new Config with [observer] keys replaced, keys the section does not yet hold added (a
        law's own parameter that the config left to its default)."""
        table = {**_as_dict(self.observer), **values}
        return self.with_values({"observer": table})

