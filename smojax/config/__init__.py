"""Experiment files: TOML → a validated, typed `Config` (`smojax.config.spec`), with `--set a.b=value`
overrides.

Precedence: schema defaults < the built-in system's paper values (`PAPER`) < the TOML file <
`--set` overrides. Every key is checked against `SCHEMA`; an unknown key names the nearest valid
one, a wrong type or range says what was expected. The valid names of schemes, injection laws and
fault and noise kinds are those of their registries, so a registered extension is accepted at once.
The keys of the laws' own parameters, of the fault's numbers and of the metrics window are read from
their declarations (`InjectionLaw.params`, `signals.FAULT_PARAMS`, `MetricSpec`), not written here.
`plugins = ["my_laws.py", "pkg.module"]` names the user files that register extensions; they are
imported first (`smojax.config.plugins`), so that their names and parameters are known.
"""
from __future__ import annotations

import copy
import difflib
import importlib
import math
import re
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from smojax.config import plugins as _plugins
from smojax.config.spec import FREE, Config
from smojax.model import paper
from smojax.registry import ConfigError, Param, Registry

__all__ = ["Config", "ConfigError", "SCHEMA", "load", "validate", "to_toml"]


class _Names:
    """A registry's names, looked up when a value is checked (`validate` checks them after every key
    and type), so that a mistyped key or value is refused before JAX (which the registries' modules
    import) is imported."""

    def __init__(self, module: str, attr: str):
        self.module, self.attr = module, attr

    def registry(self) -> Registry:
        return getattr(importlib.import_module(f"smojax.{self.module}"), self.attr)


PLANTS = _Names("model.plants", "PLANTS")
INJECTIONS = _Names("dynamics.injection", "INJECTIONS")
FAULTS = _Names("dynamics.signals", "FAULTS")
NOISES = _Names("dynamics.signals", "NOISES")
SCHEMES = _Names("dynamics.schemes", "SCHEMES")
DISCRETISATIONS = _Names("dynamics.sampled", "DISCRETISATIONS")
GRIDS = _Names("dynamics.timegrid", "GRIDS")
BATCHINGS = _Names("numerics.soa", "BATCHINGS")

NAME_RE = re.compile(r"[A-Za-z0-9_-][A-Za-z0-9._-]*")
SEED_LIMIT = 2**63  # JAX's PRNGKey takes a signed 64-bit seed


def _plain_name(x):
    """`name` is the folder results/<name>: a plain folder name, never a path."""
    if not NAME_RE.fullmatch(x) or len(x) > 200:
        raise ConfigError(f"'name' = {x!r} must be a plain folder name: letters, digits, '-', '_' and '.', "
                          "not starting with '.' (it names the folder results/<name>); use --out DIR to "
                          "write elsewhere")
    return True


def _seed(x):
    if not 0 <= x < SEED_LIMIT:
        raise ConfigError(f"'seed' = {x} must be an integer in [0, 2⁶³) (JAX's PRNG key is a signed 64-bit "
                          "integer)")
    return True


def plain_name(text: str) -> str:
    """A file stem made into a valid `name`: characters other than letters, digits, '-', '_', '.'
    become '_' (and a leading '.' too)."""
    s = re.sub(r"[^A-Za-z0-9._-]", "_", text)
    return ("_" + s[1:] if s.startswith(".") else s) or "experiment"


# key -> (kind, default, check). kinds: str, int, float, floats (a number or a list), bool, vector,
# matrix, table, any.
def _pos(x):
    return x > 0


def _nonneg(x):
    return x >= 0


def rule_text(check) -> str:
    """A check's rule in words, for an error: '> 0', '≥ 0', or a declared `Param`'s bounds."""
    if isinstance(check, Param):
        return check.rule
    return {"_pos": "> 0", "_nonneg": "≥ 0"}.get(getattr(check, "__name__", ""), "valid")


PLUGIN_KEYS = ("plugins", "plugins_sha256")  # resolved by smojax.config.plugins, before the others

_STATIC: dict[str, dict[str, tuple]] = {
    "": {
        "name": ("str", "experiment", _plain_name),
        "description": ("str", "", None),
        "seed": ("int", 0, _seed),
        # user files that register extensions: paths relative to the config file, or module names;
        # plugins_sha256 is filled in from the files and, when given, must match them
        "plugins": ("any", None, None), "plugins_sha256": ("any", None, None),
    },
    "system": {
        "kind": ("str", "example_6_1", PLANTS),
        "decoupling": ("str", "auto", ("auto", "paper", "general")),
        "physical": ("table", {}, None),
        "A": ("matrix", None, None), "B": ("matrix", None, None), "C": ("matrix", None, None),
        "D": ("matrix", None, None), "E": ("vector", None, None),
        "T": ("matrix", None, None), "S": ("matrix", None, None),
        # kind = "python": "path/to/plant.py:attr" (relative to the config file) or "module:attr";
        # model_sha256 is filled in from the file and, when given, must match it (smojax/model/plants.py)
        "model": ("str", None, None), "model_sha256": ("str", None, None),
    },
    "input": {
        "amplitude": ("float", 0.0, None),
        "frequency": ("float", 1.0, None),
        "K": ("matrix", None, None),
    },
    # physical: the true plant's parameters where they differ from the model's (system.physical), for one
    # run with model mismatch: the plant runs with them, the observer keeps the model (a study's
    # system.physical.<name> dimension does the same per sample)
    "plant": {"x0": ("vector", None, None), "physical": ("table", {}, None)},
    "observer": {
        "L1": ("matrix", None, None), "L2": ("matrix", None, None),
        "F1": ("matrix", None, None), "F2": ("matrix", None, None),
        "rho1": ("float", 10.0, _pos), "rho2": ("float", 10.0, _pos),
        "delta3": ("float", 0.01, _pos), "delta4": ("float", 0.1, _pos),
        "injection": ("str", "smooth", INJECTIONS),
        # + the parameters the registered laws declare (tau, k1, k2, …): `_law_keys`
        "xhat0": ("vector", None, None),
        # the observer as it runs: "continuous" (integrated with the plant by solver.scheme), or
        # "sampled": updated once per sample_period Ts by `discretisation` (smojax/dynamics/sampled.py)
        "implementation": ("str", "continuous", _Names("dynamics.sampled", "IMPLEMENTATIONS")),
        "sample_period": ("float", 0.0, _nonneg),
        "discretisation": ("str", "implicit", DISCRETISATIONS),
    },
    "fault": {"kind": ("str", "none", FAULTS)},  # + signals.FAULT_PARAMS: `_fault_keys`
    "disturbance": {
        "amplitude": ("matrix", [[0.0]], None),
        "frequency": ("matrix", [[0.0]], None),
        "phase": ("matrix", None, None),
    },
    "noise": {
        "kind": ("str", "none", NOISES),
        "amplitude": ("float", 0.0, _nonneg),
        "sample_period": ("float", 0.0, _nonneg),  # [s] the sensor's: noise held over it, delay counts it
        "bandwidth": ("float", 0.0, _nonneg),  # [Hz] of kind "coloured"
    },
    # the sensor between Cx and the observer (smojax/dynamics/sensors.py): quantisation step, bias, delay in
    # sensor samples (noise.sample_period)
    "sensor": {
        "lsb": ("floats", 0.0, _nonneg),
        "bias": ("floats", 0.0, None),
        "delay": ("int", 0, _nonneg),
    },
    "solver": {
        "scheme": ("str", "semi_implicit", SCHEMES),
        "dt": ("float", 1e-3, _pos),
        "t_final": ("float", 20.0, _pos),
        # "uniform": every step dt; "graded": graded_steps per sensor sample, the first dt (smojax/dynamics/timegrid.py)
        "grid": ("str", "uniform", GRIDS),
        "graded_steps": ("int", 16, _pos),
        # how a study batches its samples: "vmap", the physics as written (the reference), or "soa",
        # the same numbers to round-off at about 10x the throughput on CPU (smojax/numerics/soa.py Batching)
        "batching": ("str", "vmap", BATCHINGS),
    },
    "metrics": {},  # MetricSpec's fields: `_metric_keys`
    "output": {"record_dt": ("float", 0.01, _nonneg)},
    # `smojax design` (smojax.study.checks): Lyapunov weights (4.7), poles for place(), Lipschitz bounds
    # (4.1) (estimated over ±box when absent), δ₁ δ₂ of (4.19) and η₁ of (4.22).
    "design": {
        "Q1": ("matrix", None, None), "Q2": ("matrix", None, None),
        "poles1": ("vector", None, None), "poles2": ("vector", None, None),
        "gamma3": ("float", None, _nonneg), "gamma4": ("float", None, _nonneg),
        "box": ("float", 10.0, _pos),
        "delta1": ("float", 0.0, _nonneg), "delta2": ("float", 0.0, _nonneg),
        "eta1": ("float", 0.0, _nonneg),
        # bounds of |d/dt| of what each super-twisting injection tracks: C₁ ≥ |ḟ_a|, C₂ ≥ |ḟ_a + d̄̇|
        # (estimated from a nominal run when absent)
        "track_rate1": ("float", None, _pos), "track_rate2": ("float", None, _pos),
        # gain synthesis where [observer] leaves L1 F1 / L2 F2 out: the decay rate α of the joint LMI
        # (without poles1/poles2), and how smojax synthesized the recorded gains (written by smojax)
        "alpha": ("float", None, _pos),
        # rows of C a sensor could measure (combinations of states), tried by the sensor advice of
        # `smojax design` (smojax/model/sensor_sets.py) when no decoupling works
        "candidate_outputs": ("matrix", None, None),
        "synthesized": ("str", None, None),
    },
    "sweep": {"*": ("any", None, None)},  # validated by smojax.config.study and smojax.study.compare
    "tune": {"*": ("any", None, None)},   # validated by smojax.study.tune
    "worst": {"*": ("any", None, None)},  # validated by smojax.config.worst
}


def _entry(p: Param) -> tuple:
    """A declared parameter as a schema entry (kind, default, check)."""
    default = list(p.default) if isinstance(p.default, (tuple, list)) else p.default
    return ("vector" if p.per_injection else "float", default, p)


def _law_keys() -> dict:
    """The laws' own parameters (`injection.declared_params`; importing it does not import JAX)."""
    from smojax.dynamics.injection import declared_params

    mine = {k: _entry(p) for k, p in declared_params().items()}
    clash = [k for k in mine if k in _STATIC["observer"]]
    if clash:
        raise ConfigError(f"an injection law declares the parameter(s) {clash}, which are keys of the observer "
                          "itself ([observer]); rename the law's parameter")
    return mine


def _fault_keys() -> dict:
    from smojax.dynamics.signals import FAULT_PARAMS

    return {k: _entry(p) for k, p in FAULT_PARAMS.items()}


def _metric_keys() -> dict:
    from smojax.dynamics.metrics import MetricSpec
    from smojax.registry import declared

    return {k: _entry(p) for k, p in declared(MetricSpec).items()}


class _Schema(Mapping):
    """{section: {key: (kind, default, check)}}: the keys written above, and after them those read
    from the declarations of the registered pieces (`_DERIVED`), as they are when looked up (a law a
    plugin registers adds its keys). Only the [fault] and [metrics] declarations import JAX."""

    def __init__(self, static: dict, derived: dict):
        self._static, self._derived = static, derived

    def __getitem__(self, section):
        keys = self._static[section]
        more = self._derived.get(section)
        return {**keys, **more()} if more else keys

    def __contains__(self, section):  # without reading a declaration
        return section in self._static

    def __iter__(self):
        return iter(self._static)

    def __len__(self):
        return len(self._static)


SCHEMA = _Schema(_STATIC, {"observer": _law_keys, "fault": _fault_keys, "metrics": _metric_keys})

# The paper's values for each built-in system, so that a study file only states what it changes.
PAPER = paper.CONFIG


def all_keys(sections=None) -> list[str]:
    return [f"{s}.{k}" if s else k for s in (SCHEMA if sections is None else sections) for k in SCHEMA[s]
            if k != "*"]


def _suggest(key: str) -> str:
    """The nearest valid key, looked for in the key's own section (the nearest section where that is
    mistyped), so that a mistyped key is refused without reading a declaration that imports JAX."""
    section, rest = (key.split(".", 1) if "." in key else ("", key))
    if section not in SCHEMA or section in FREE:
        near = difflib.get_close_matches(section, [s for s in SCHEMA if s and s not in FREE], n=1, cutoff=0.5)
        if not near:
            return f"; valid keys: {', '.join(all_keys(['']))} and the sections [{'], ['.join(s for s in SCHEMA if s)}]"
        section, key = near[0], f"{near[0]}.{rest}"
    keys = all_keys([section])
    near = difflib.get_close_matches(key, keys, n=1, cutoff=0.5)
    return f"; did you mean '{near[0]}'?" if near else f"; valid keys: {', '.join(keys)}"


def _coerce(path: str, kind: str, value: Any, check, defer: list | None = None) -> Any:
    where = f"'{path}'"
    if value is None:
        return None
    try:
        if kind == "str":
            if not isinstance(value, str):
                raise TypeError
            if isinstance(check, _Names):
                if defer is not None:  # checked once every key and type is (no JAX before that)
                    defer.append((check, value))
                else:
                    check.registry()[value]
            elif isinstance(check, Registry):
                check[value]  # an unregistered name: ConfigError with the registered names
            elif isinstance(check, tuple) and value not in check:
                raise ConfigError(f"{where} = {value!r} is not one of {', '.join(check)}")
            elif callable(check):
                check(value)  # raises ConfigError with its rule
            return value
        if kind == "any":
            return value
        if kind == "int":
            if isinstance(value, bool) or not isinstance(value, int):
                raise TypeError
        elif kind == "float":
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise TypeError
            value = float(value)
            if not math.isfinite(value):
                raise ConfigError(f"{where} = {value} must be finite")
        elif kind == "bool":
            if not isinstance(value, bool):
                raise TypeError
        elif kind == "floats":  # one number for every output, or one per output
            arr = np.asarray(value, dtype=float)
            if arr.ndim > 1 or not np.all(np.isfinite(arr)):
                raise ConfigError(f"{where} must be a number or a flat list of numbers, got {value!r}")
            if callable(check) and not np.all([check(v) for v in np.ravel(arr)]):
                raise ConfigError(f"{where} = {value} must be {rule_text(check)}")
            return float(arr) if arr.ndim == 0 else arr.tolist()
        elif kind in ("vector", "matrix"):
            arr = np.asarray(value, dtype=float)
            if kind == "vector":
                if arr.ndim != 1:
                    raise ConfigError(f"{where} must be a flat list of numbers, got shape {arr.shape}")
            else:
                arr = np.atleast_2d(arr) if arr.ndim <= 1 else arr
                if arr.ndim != 2:
                    raise ConfigError(f"{where} must be a matrix (list of rows), got shape {arr.shape}")
            if not np.all(np.isfinite(arr)):
                raise ConfigError(f"{where} has non-finite entries")
            if isinstance(check, Param) and not check(arr):  # a declared parameter's bounds, every entry
                raise ConfigError(f"{where} = {value} must have every entry {check.rule}")
            return arr.tolist()
        elif kind == "table":
            if not isinstance(value, dict):
                raise TypeError
            return {str(k): _coerce(f"{path}.{k}", "float", v, None) for k, v in value.items()}
    except (TypeError, ValueError) as exc:
        if isinstance(exc, ConfigError):
            raise
        raise ConfigError(f"{where} must be a {kind}, got {value!r} ({type(value).__name__})") from None
    if callable(check) and not check(value):
        raise ConfigError(f"{where} = {value} must be {rule_text(check)}")
    return value


def _merge(base: dict, over: dict) -> dict:
    out = copy.deepcopy(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict) and k not in ("physical",):
            out[k] = _merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def _split(key: str) -> tuple[str, str]:
    if key in SCHEMA[""]:
        return "", key
    if "." not in key and key in SCHEMA:  # a whole section, as `--set tune=5`
        example = next((k for k in SCHEMA[key] if k != "*"), "KEY")
        raise ConfigError(f"'{key}' is a section ([{key}]), not a key; set one of its keys, e.g. --set "
                          f"{key}.{example}=…")
    if "." not in key:
        raise ConfigError(f"unknown config key '{key}'" + _suggest(key))
    return tuple(key.split(".", 1))  # type: ignore[return-value]


def parse_override(text: str) -> tuple[str, Any]:
    """'observer.delta3=0.1' → ('observer.delta3', 0.1); the value is read as TOML, else a string."""
    if "=" not in text:
        raise ConfigError(f"--set {text!r}: expected KEY=VALUE, e.g. --set observer.delta3=0.1")
    key, raw = (s.strip() for s in text.split("=", 1))
    try:
        value = read_toml(f"v = {raw}", f"--set {key}")["v"]
    except ConfigError:
        value = raw
    return key, value


MAX_DEPTH = 24  # tables and arrays inside one another: a config needs 6; deeper is refused, not recursed into


def read_toml(text: str, what) -> dict:
    """`tomllib.loads`, with nesting bounded by MAX_DEPTH (counted without recursion: a file of 5 000
    nested arrays is refused in one line, not a RecursionError); ConfigError naming `what` otherwise."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{what}: not valid TOML: {exc}") from None
    except RecursionError:
        doc = None
    stack = [(doc, 1)] if doc is not None else []
    while stack:
        node, depth = stack.pop()
        if depth > MAX_DEPTH:
            doc = None
            break
        children = node.values() if isinstance(node, dict) else node if isinstance(node, list) else ()
        stack.extend((c, depth + 1) for c in children if isinstance(c, (dict, list)))
    if doc is None:
        raise ConfigError(f"{what}: tables or arrays nested more than {MAX_DEPTH} deep; no smojax config needs that")
    return doc


def set_key(cfg: dict, key: str, value: Any) -> None:
    """Set a dotted key in a raw config dict, refusing keys that do not exist."""
    section, rest = _split(key)
    if section not in SCHEMA:
        raise ConfigError(f"unknown config section '{section}' in '{key}'" + _suggest(key))
    if section in FREE:
        node = cfg.setdefault(section, {})
        *parents, last = rest.split(".")
        for p in parents:
            node = node.setdefault(p, {})
        node[last] = value
        return
    top, _, sub = rest.partition(".")
    if top not in SCHEMA[section]:
        raise ConfigError(f"unknown config key '{key}'" + _suggest(key))
    target = cfg if section == "" else cfg.setdefault(section, {})
    if sub:
        if SCHEMA[section][top][0] != "table":
            raise ConfigError(f"'{section}.{top}' has no sub-keys (got '{key}')")
        target.setdefault(top, {})[sub] = value
    else:
        target[top] = value


def validate(raw: Mapping | Config, base: str | Path | None = None) -> Config:
    """Fill defaults and check every key; returns the fully resolved config as a `Config`.

    `base` is the folder a relative `system.model` or `plugins` path is read from (the config
    file's; default the current folder); the resolved config holds the absolute paths and the files'
    SHA-256. The plugins are imported first, so that what they register is known below."""
    raw = raw.to_dict() if isinstance(raw, Config) else copy.deepcopy(dict(raw))
    base = None if base is None else Path(base)
    plugged = _plugins.resolve(raw.get("plugins"), raw.get("plugins_sha256"), base)
    names: list = []  # registry names, checked last
    kind = raw.get("system", {}).get("kind", SCHEMA["system"]["kind"][1]) if isinstance(raw.get("system", {}), dict) \
        else SCHEMA["system"]["kind"][1]
    _coerce("system.kind", "str", kind, SCHEMA["system"]["kind"][2], names)
    merged = _merge(PAPER.get(kind, {}), raw)
    for key in merged:
        if key not in SCHEMA and key not in SCHEMA[""]:
            raise ConfigError(f"unknown config key '{key}'" + _suggest(key))
    out: dict = {s: {} for s in SCHEMA if s not in FREE}  # "" holds the top-level keys, merged in below
    # the sections in the order above, checked with those read from declarations that import JAX last
    for section in sorted(SCHEMA, key=lambda sec: sec in ("fault", "metrics")):
        keys = SCHEMA[section]
        if section in FREE:
            if section in merged:
                if not isinstance(merged[section], dict):
                    raise ConfigError(f"'{section}' must be a table")
                out[section] = merged[section]
            continue
        src = merged if section == "" else merged.get(section, {})
        if not isinstance(src, dict):
            raise ConfigError(f"'{section}' must be a table ([{section}])")
        dst = out[section]
        if section == "observer":
            defaulted = [k for k in keys if k not in src]
        for k in src:
            if section and k not in keys:
                raise ConfigError(f"unknown config key '{section}.{k}'" + _suggest(f"{section}.{k}"))
        for k, (kd, default, check) in keys.items():
            if k in PLUGIN_KEYS:
                if plugged:
                    dst[k] = plugged[PLUGIN_KEYS.index(k)]
                continue
            path = f"{section}.{k}" if section else k
            val = src.get(k, copy.deepcopy(default))
            dst[k] = _coerce(path, kd, val, check, names)
    out = {**out.pop(""), **out}
    _check_cross(out)
    for check, value in names:
        check.registry()[value]  # an unregistered name: ConfigError with the registered names
    _drop_other_laws(out["observer"], defaulted)
    _resolve_model(out["system"], base)
    return Config.from_dict(out, TYPED)


TYPED = tuple(s for s in _STATIC if s and s not in FREE)  # the sections a Config holds as objects


def without_other_laws(cfg: dict) -> dict:
    """A saved resolved config as `validate` resolves it now: folders written by earlier versions hold
    the default of every registered law's parameters; those of laws other than its own, at their
    default, are dropped (what `--resume` compares)."""
    from smojax.dynamics.injection import declared_params

    obs = cfg.get("observer")
    if not isinstance(obs, dict) or obs.get("injection") not in INJECTIONS.registry():
        return cfg
    decl = declared_params()
    at_default = [k for k, v in obs.items() if k in decl and v == _entry(decl[k])[1]]
    out = copy.deepcopy(cfg)
    _drop_other_laws(out["observer"], at_default)
    return out


def _drop_other_laws(observer: dict, defaulted) -> None:
    """Keep the declared parameters of the law the config names (`observer.injection`), and those it
    sets itself; the defaults of every other registered law stay out of the resolved config, so that
    a law a plugin registered in this process does not change the config of a study that does not
    use it (a comparison validates each variant's config with its own law)."""
    from smojax.dynamics.injection import INJECTIONS as laws, declared_params

    own = laws[observer["injection"]].params
    for k in declared_params():
        if k in defaulted and k not in own:
            del observer[k]


def _resolve_model(s: dict, base: Path | None) -> None:
    """system.model → absolute file reference and model_sha256 (a recorded hash must match)."""
    from smojax.model.plants import resolve_ref

    if s["kind"] != "python":
        for k in ("model", "model_sha256"):
            if s[k] is not None:
                raise ConfigError(f"system.{k} is for system.kind = 'python' (a plant from a Python file); "
                                  f"system.kind is {s['kind']!r}")
        return
    if s["model"] is None:
        raise ConfigError("system.kind = 'python' needs system.model = \"path/to/plant.py:attr\" (relative to "
                          "the config file) or \"package.module:attr\"")
    ref, digest = resolve_ref(s["model"], base)
    if s["model_sha256"] is not None and digest is not None and s["model_sha256"] != digest:
        raise ConfigError(f"system.model = {s['model']!r}: the plant file has changed since this config was "
                          f"written (system.model_sha256 = {s['model_sha256'][:12]}…, the file now "
                          f"{digest[:12]}…), so it would not run the same plant; restore the file, or delete "
                          "system.model_sha256 to run the file as it is now")
    s["model"], s["model_sha256"] = ref, digest


def _check_cross(cfg: dict) -> None:
    s = cfg["system"]
    if s["kind"] == "custom":
        missing = [k for k in "ABCDE" if s[k] is None]
        if missing:
            raise ConfigError(f"system.kind = 'custom' needs system.{', system.'.join(missing)}")
    if (s["T"] is None) != (s["S"] is None):
        raise ConfigError("give both system.T and system.S, or neither")
    o = cfg["observer"]
    for i in (1, 2):  # a subsystem's L and F together, or neither (smojax design proposes them)
        if (o[f"L{i}"] is None) != (o[f"F{i}"] is None):
            given, missing = (f"L{i}", f"F{i}") if o[f"F{i}"] is None else (f"F{i}", f"L{i}")
            raise ConfigError(f"observer.{given} is given but observer.{missing} is not: give both, or leave "
                              f"both out and smojax synthesizes them (see `smojax design`)")
    for k, sec in (("x0", "plant"), ("xhat0", "observer")):
        if cfg[sec][k] is None:
            raise ConfigError(f"{sec}.{k} is required for system.kind = '{s['kind']}'")
    d = cfg["disturbance"]
    amp = np.asarray(d["amplitude"])
    for k in ("frequency", "phase"):
        if d[k] is None:
            d[k] = np.zeros_like(amp).tolist()
        if np.shape(d[k]) != amp.shape:
            raise ConfigError(f"disturbance.{k} must have the shape of disturbance.amplitude "
                              f"{amp.shape} (q rows of K sine components), got {np.shape(d[k])}")
    sol, met = cfg["solver"], cfg["metrics"]
    try:
        SCHEMES.registry()[sol["scheme"]].check_law(INJECTIONS.registry()[o["injection"]])
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    if sol["dt"] >= sol["t_final"]:
        raise ConfigError(f"solver.dt = {sol['dt']} must be smaller than solver.t_final = {sol['t_final']}")
    t_end = met["t_end"] if met["t_end"] is not None else sol["t_final"]
    if not met["t_eval"] < t_end <= sol["t_final"] + 1e-12:
        raise ConfigError(f"metrics window [t_eval, t_end] = [{met['t_eval']}, {t_end}] must be non-empty "
                          f"and inside [0, solver.t_final = {sol['t_final']}]")


def load(path: str | Path | None = None, overrides: list[str] | dict | None = None) -> Config:
    """Read a TOML experiment file, apply overrides ('key=value' strings or a dict), validate."""
    raw: dict = {}
    if path is not None:
        p = Path(path)
        if p.is_dir():
            inside = " (it holds config.toml: give that)" if (p / "config.toml").is_file() else ""
            raise ConfigError(f"config {str(p)!r} is a folder, not a TOML experiment file{inside}; give the "
                              "file, e.g. experiments/paper/ex61_fault1.toml")
        if not p.is_file():
            raise ConfigError(f"config file {str(p)!r} does not exist")
        try:
            raw = read_toml(p.read_text(encoding="utf-8"), p)
        except UnicodeDecodeError as exc:
            raise ConfigError(f"{p}: not a text file in UTF-8 ({exc.reason} at byte {exc.start}); give a TOML "
                              "experiment file") from None
        raw.setdefault("name", plain_name(p.stem))
    base = None if path is None else Path(path).parent
    items = list(overrides.items() if isinstance(overrides, dict) else (parse_override(o) for o in overrides or []))
    for key, value in items:  # the plugins first: the keys their laws declare may be set next
        if key in PLUGIN_KEYS:
            set_key(raw, key, value)
    _plugins.resolve(raw.get("plugins"), raw.get("plugins_sha256"), base)
    for key, value in items:
        if key not in PLUGIN_KEYS:
            set_key(raw, key, value)
    return validate(raw, base=base)


def for_folder(cfg: Mapping | Config, folder) -> dict:
    """`cfg` as written into `folder`/config.toml: plant and plugin file paths relative to that folder."""
    cfg = cfg.to_dict() if isinstance(cfg, Config) else cfg
    s = cfg.get("system") or {}
    if not s.get("model") and not cfg.get("plugins"):
        return cfg
    out = copy.deepcopy(cfg)
    if s.get("model"):
        from smojax.model.plants import relative_ref

        out["system"]["model"] = relative_ref(s["model"], Path(folder))
    if cfg.get("plugins"):
        out["plugins"] = _plugins.relative(cfg["plugins"], folder)
    return out


_ESCAPES = {'"': '\\"', "\\": "\\\\", "\b": "\\b", "\t": "\\t", "\n": "\\n", "\f": "\\f", "\r": "\\r"}


def _toml_str(s: str) -> str:
    """A TOML basic string: quotes, backslashes and every control character escaped."""
    return '"' + "".join(_ESCAPES.get(c) or (f"\\u{ord(c):04x}" if ord(c) < 0x20 or ord(c) == 0x7F else c)
                         for c in s) + '"'


def _toml_key(k) -> str:
    """A TOML key: bare when it can be, else a quoted string (a sweep's `"disturbance.phase[0,1]"`)."""
    k = str(k)
    return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else _toml_str(k)


def to_toml(cfg: Mapping | Config) -> str:
    """Write a resolved config back as TOML (None values are left out); `tomllib` reads it back as
    the same dict."""
    cfg = cfg.to_dict() if isinstance(cfg, Config) else cfg
    def fmt(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return _toml_str(v)
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(fmt(x) for x in v) + "]"
        if isinstance(v, float):
            return repr(v) if math.isfinite(v) else ("nan" if math.isnan(v) else ("inf" if v > 0 else "-inf"))
        if isinstance(v, dict):
            return "{ " + ", ".join(f"{_toml_key(k)} = {fmt(x)}" for k, x in v.items()) + " }"
        return str(v)

    lines = [f"{_toml_key(k)} = {fmt(v)}" for k, v in cfg.items() if not isinstance(v, dict) and v is not None]

    def table(path, d):
        nested = path[0] in FREE  # sweep dimensions, tune parameters become sub-tables
        lines.append(f"\n[{'.'.join(map(_toml_key, path))}]")
        lines.extend(f"{_toml_key(k)} = {fmt(v)}" for k, v in d.items()
                     if v is not None and not (nested and isinstance(v, dict)))
        for k, v in d.items():
            if nested and isinstance(v, dict):
                table((*path, k), v)

    for k, v in cfg.items():
        if isinstance(v, dict):
            table((k,), v)
    return "\n".join(lines) + "\n"
