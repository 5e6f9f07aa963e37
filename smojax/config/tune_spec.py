"""The [tune] table → `TuneSpec` (`parse_tune`): the parameters tuned, in their scaled coordinates,
the objective and the optimiser. The table's keys are documented in smojax/study/tune.py, which runs
it; what tune and worst share of it is in smojax/config/tune.py."""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from smojax.config.experiment import PARAM_PATHS
from smojax.config.spec import Config
from smojax.config.study import _ELEMENT, Study, get_path, parse_study
from smojax.config.tune import PARAM_KEYS, flat_params, no_gradient
from smojax.config.worst import WorstSpec, parse_worst
from smojax.registry import ConfigError, check_keys

OBJECTIVES = ("rms_error", "state_rms_error", "worst")
TUNE_KEYS = ("objective", "chatter_weight", "chatter_limit", "penalty", "train", "validate", "steps",
             "optimiser", "learning_rate", "map", "params", "worst_rounds")
HELD_OUT = 104729  # added to [worst] seed: the held-out search of a robust tuning draws afresh
OPTIMISERS = {"adam": "optax.adam, its rate decaying (cosine) to 1/20", "lbfgs": "optax.lbfgs, zoom line search"}


def tunable() -> tuple[str, ...]:
    """The per-sample observer keys, those the registered laws declare (a plugin's) included."""
    return tuple(k for k in PARAM_PATHS if k.startswith("observer.") and k != "observer.xhat0")


@dataclass(frozen=True)
class Param:
    key: str
    path: tuple
    index: tuple | None
    lo: float
    hi: float
    log: bool
    starts: tuple

    def to_x(self, u):
        """The parameter's value from its scaled coordinate u (inside the bounds for every u)."""
        a, b = (math.log(self.lo), math.log(self.hi)) if self.log else (self.lo, self.hi)
        y = a + (b - a) * jax.nn.sigmoid(u)
        return jnp.exp(y) if self.log else y

    def to_u(self, x: float) -> float:
        a, b = (math.log(self.lo), math.log(self.hi)) if self.log else (self.lo, self.hi)
        f = ((math.log(x) if self.log else x) - a) / (b - a)
        return math.log(f / (1.0 - f))


@dataclass(frozen=True)
class TuneSpec:
    params: tuple
    objective: str
    chatter_weight: float
    chatter_limit: float | None
    penalty: float
    train: int
    validate: int
    steps: int
    optimiser: str
    learning_rate: float
    map: int
    worst_rounds: int = 3
    worst: WorstSpec | None = None  # objective = "worst": the [worst] search
    study: Study | None = None  # the samples: train + validate draws of the [sweep.random] distributions

    @property
    def n_runs(self) -> int:
        return len(self.params[0].starts)


def _number(key, v, positive=False, integer=False):
    ok = not isinstance(v, bool) and isinstance(v, int if integer else (int, float)) and math.isfinite(v)
    if not ok or (positive and not v > 0) or (not positive and v < 0):
        what = "a positive integer" if integer else ("a number > 0" if positive else "a number ≥ 0")
        raise ConfigError(f"'tune.{key}' = {v!r} must be {what}")
    return v


def _choice(key, v, names):
    if v not in names:
        raise ConfigError(f"'tune.{key}' = {v!r} is not one of {', '.join(names)}")
    return v


def parse_tune(cfg: Config, base: dict) -> TuneSpec:
    """Validate the [tune] table against the experiment's params (`Experiment.base_params()`)."""
    t = cfg.tune
    if not t:
        raise ConfigError("no [tune] section: add [tune.params.\"observer.delta3\"] bounds = [lo, hi], scale, start "
                          "(see smojax/study/tune.py)")
    check_keys(t, TUNE_KEYS, "tune")
    objective = t.get("objective", "rms_error")
    if objective not in OBJECTIVES:
        raise ConfigError(f"'tune.objective' = {objective!r} is not one of {', '.join(OBJECTIVES)} (smooth metrics; "
                          "add chatter_tv through tune.chatter_weight or tune.chatter_limit)")
    why = no_gradient(cfg)
    if why:
        raise ConfigError(f"{why}; `smojax tune` needs one (e.g. solver.scheme = \"semi_implicit\", "
                          "observer.injection = \"smooth\")")
    raw = t.get("params") or {}
    if not isinstance(raw, dict) or not raw:
        raise ConfigError("[tune.params] is empty: name at least one parameter, e.g. [tune.params.\"observer.delta3\"]")
    params = []
    for key, spec in flat_params(raw).items():
        spec = spec if isinstance(spec, dict) else {}
        m = _ELEMENT.match(key)
        name, index = (m["base"], tuple(int(i) for i in m["idx"].split(","))) if m else (key, None)
        if name not in tunable():
            why = ("it is not an observer parameter" if name in PARAM_PATHS or "." in name else "it is not a config key")
            raise ConfigError(f"tune: '{key}' cannot be tuned ({why}); tunable keys: {', '.join(tunable())} "
                              "(k1, k2 by element, e.g. 'observer.k1[0]')")
        bad = [k for k in spec if k not in PARAM_KEYS]
        if bad:
            raise ConfigError(f"tune: '{key}': unknown option(s) {bad}; use {', '.join(PARAM_KEYS)}")
        b = spec.get("bounds")
        if not (isinstance(b, list) and len(b) == 2 and all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                                             and math.isfinite(v) for v in b) and b[0] < b[1]):
            raise ConfigError(f"tune: '{key}': bounds must be [low, high], two finite numbers with low < high, got {b!r}")
        scale = spec.get("scale", "log")
        if scale not in ("log", "linear"):
            raise ConfigError(f"tune: '{key}': scale = {scale!r} is not 'log' or 'linear'")
        if scale == "log" and b[0] <= 0:
            raise ConfigError(f"tune: '{key}': a log scale needs bounds > 0, got {b}")
        nominal = np.asarray(get_path(base, PARAM_PATHS[name]), float)
        if index is not None and (len(index) != nominal.ndim or any(i >= s for i, s in zip(index, nominal.shape))):
            raise ConfigError(f"tune: '{key}': index {list(index)} is outside '{name}' of shape {list(nominal.shape)}")
        if index is None and nominal.ndim:
            raise ConfigError(f"tune: '{key}' is an array; tune its elements, e.g. '{name}[0]'")
        start = spec.get("start", float(nominal if index is None else nominal[index]))
        starts = tuple(float(v) for v in (start if isinstance(start, list) else [start]))
        for s in starts:
            if not b[0] < s < b[1]:
                raise ConfigError(f"tune: '{key}': start {s:g} lies outside its bounds {b} (strictly inside: the "
                                  "scaled coordinate maps the open interval)")
        params.append(Param(key=key, path=PARAM_PATHS[name], index=index, lo=float(b[0]), hi=float(b[1]),
                            log=scale == "log", starts=starts))
    runs = {len(p.starts) for p in params}
    if len(runs - {1}) > 1:
        raise ConfigError("tune: every parameter's start must list the same number of runs (or one value)")
    n_runs = max(runs)
    params = [Param(**{**p.__dict__, "starts": p.starts * n_runs if len(p.starts) == 1 else p.starts}) for p in params]
    lim = t.get("chatter_limit")
    spec = TuneSpec(params=tuple(params), objective=objective,
                    chatter_weight=float(_number("chatter_weight", t.get("chatter_weight", 0.0))),
                    chatter_limit=None if lim is None else float(_number("chatter_limit", lim, positive=True)),
                    penalty=float(_number("penalty", t.get("penalty", 1.0), positive=True)),
                    train=_number("train", t.get("train", 32), positive=True, integer=True),
                    validate=_number("validate", t.get("validate", 64), positive=True, integer=True),
                    steps=_number("steps", t.get("steps", 40), positive=True, integer=True),
                    optimiser=_choice("optimiser", t.get("optimiser", "adam"), OPTIMISERS),
                    learning_rate=float(_number("learning_rate", t.get("learning_rate", 0.1), positive=True)),
                    map=_number("map", t.get("map", 0), integer=True),
                    worst_rounds=_number("worst_rounds", t.get("worst_rounds", 3), positive=True, integer=True))
    if objective == "worst":
        w = parse_worst(cfg, base)  # its refusals (a key both tuned and searched among them) first
        if not isinstance(w.metric, str):
            raise ConfigError("tune: objective = \"worst\" minimises one metric's worst case; give [worst] metric "
                              "as one name (rms_error, max_error, chatter_tv, state_rms_error)")
        if spec.map or spec.chatter_weight or spec.chatter_limit is not None:
            raise ConfigError("tune: objective = \"worst\" minimises the [worst] metric alone; leave out map, "
                              "chatter_weight and chatter_limit")
        spec = dataclasses.replace(spec, worst=w)
    if spec.map and len(params) < 2:
        raise ConfigError("'tune.map' draws the first two parameters: tune at least two")
    random, n = (cfg.sweep or {}).get("random", {}), spec.train + spec.validate
    study = parse_study(cfg, base, sweep={"random": random, "n_per_point": n}) if random else Study((), (), n, cfg.seed)
    return dataclasses.replace(spec, study=study)
