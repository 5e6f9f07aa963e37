"""The `[worst]` table: the search for the worst case inside the uncertainty a study samples.

    [worst]
    metric = "max_error"        # rms_error | max_error | chatter_tv | state_rms_error,
                                #   or a weighted sum: { max_error = 1.0, rms_error = 2.0 }
    budget = 4096               # simulations; a gradient evaluation counts as the number of forward
                                #   simulations its measured time is worth
    starts = 64                 # starts searched at once (one vectorised batch)
    seed = 1                    # the starting points, the random-search draws and the noise sequences
    restarts = 1                # fresh rounds of starts after the first (the budget is split evenly)
    screen = 0.25               # the share of a round's budget spent on uniform draws whose worst
                                #   `starts` the ascent starts from (0: uniform starts, the nominal first)
    learning_rate = 0.05        # Adam's step in the unit box of the uncertainty
    method = "auto"             # "gradient" | "cma" (derivative-free); auto: gradient where the
                                #   injection law and the scheme are differentiable, else cma
    quantile = 0.99             # the central quantile box of an unbounded (normal) distribution
    keys = ["disturbance.phase[0,0]"]   # optional: the [sweep.random] keys searched (default all);
                                #   the others stay at their nominal value

The uncertainty set is the support of the config's `[sweep.random]` distributions: what one would
sample is what one searches. `uniform` and `log_uniform` give their bounds (log_uniform is searched
in log coordinates), `normal` its central `quantile` box mean ± z·std, `choice` its values (a
discrete coordinate: drawn per start by the gradient search, rounded by CMA-ES). A relative key is
searched as the factor on its nominal value, as the samples table of a study records it.
`[sweep.grid]` dimensions are not searched: the worst case is sought at the config's own values.

Refused here, before anything is simulated or written: a set that excludes the nominal value (the
nominal case must be one of the cases searched), a key that cannot vary per sample, a key that
`[tune.params]` tunes and the search would also move, a budget below one batch of starts, and noise
drawn anew every step (the worst case is checked at dt/2, where it would be another signal).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from statistics import NormalDist

import jax.numpy as jnp
import numpy as np

from smojax.config import Config, ConfigError
from smojax.config.experiment import PARAM_PATHS
from smojax.config.study import _ELEMENT, Dim, parse_study
from smojax.config.tune import flat_params, no_gradient
from smojax.registry import check_keys

WORST_KEYS = ("metric", "budget", "starts", "seed", "restarts", "learning_rate", "method", "quantile", "keys",
              "screen")
SEARCHED_METRICS = ("rms_error", "max_error", "chatter_tv", "state_rms_error")
METHODS = ("auto", "gradient", "cma")


@dataclass(frozen=True)
class Box:
    """One searched coordinate: the number drawn for `dim` (the factor of a relative key), moved in
    a unit coordinate s ∈ [0, 1] that maps onto [lo, hi] (logarithmically when `log`), or onto
    the list `choices` (rounded)."""

    dim: Dim
    lo: float
    hi: float
    nominal: float
    log: bool = False
    choices: tuple | None = None

    @property
    def key(self) -> str:
        return self.dim.key

    def value(self, s):
        """The number at unit coordinate s (traceable; NumPy arrays alike)."""
        if self.choices is not None:
            n = len(self.choices)
            return jnp.asarray(self.choices)[jnp.clip(jnp.rint(s * (n - 1)), 0, n - 1).astype(int)]
        if self.log:
            a, b = math.log(self.lo), math.log(self.hi)
            return jnp.exp(a + (b - a) * s)
        return self.lo + (self.hi - self.lo) * s

    def coordinate(self, x: float) -> float:
        """The unit coordinate of the number x (the inverse of `value`)."""
        if self.choices is not None:
            return float(np.argmin(np.abs(np.asarray(self.choices) - x)) / max(len(self.choices) - 1, 1))
        if self.log:
            return (math.log(x) - math.log(self.lo)) / (math.log(self.hi) - math.log(self.lo))
        return (x - self.lo) / (self.hi - self.lo)

    def describe(self) -> dict:
        return dict(low=self.lo, high=self.hi, nominal=self.nominal, distribution=self.dim.spec(),
                    scale="choice" if self.choices is not None else ("log" if self.log else "linear"))


@dataclass(frozen=True)
class WorstSpec:
    weights: tuple          # ((metric, weight), …): the searched objective is Σ weight × metric
    budget: int
    starts: int
    seed: int
    restarts: int
    learning_rate: float
    screen: float           # share of a gradient round's budget screened by uniform draws
    method: str             # "gradient" | "cma" (auto resolved)
    quantile: float
    boxes: tuple            # Box, one per searched key

    @property
    def metric(self):
        """The metric as the table names it: a name, or {name: weight} for a weighted sum."""
        return self.weights[0][0] if len(self.weights) == 1 and self.weights[0][1] == 1.0 else dict(self.weights)

    @property
    def rounds(self) -> int:
        return self.restarts + 1

    @property
    def keys(self) -> tuple:
        return tuple(b.key for b in self.boxes)


def _int(key, v, lo):
    if isinstance(v, bool) or not isinstance(v, int) or v < lo:
        raise ConfigError(f"'worst.{key}' = {v!r} must be an integer ≥ {lo}")
    return v


def _positive(key, v):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not v > 0:
        raise ConfigError(f"'worst.{key}' = {v!r} must be a number > 0")
    return float(v)


def _share(v) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 <= v < 1:
        raise ConfigError(f"'worst.screen' = {v!r} must be a number in [0, 1) (the share of each round's budget "
                          "screened by uniform draws before the ascent)")
    return float(v)


def _weights(m) -> tuple:
    if isinstance(m, str):
        m = {m: 1.0}
    if not isinstance(m, dict) or not m:
        raise ConfigError(f"'worst.metric' = {m!r} must be one of {', '.join(SEARCHED_METRICS)} or a weighted sum "
                          "such as { max_error = 1.0, rms_error = 2.0 }")
    for k, w in m.items():
        if k not in SEARCHED_METRICS:
            raise ConfigError(f"'worst.metric': '{k}' is not one of {', '.join(SEARCHED_METRICS)}")
        _positive(f"metric.{k}", w)
    return tuple((k, float(w)) for k, w in m.items())


def _target(key: str) -> tuple:
    """(params path, element index or None) of a dotted key."""
    m = _ELEMENT.match(key)
    name, index = (m["base"], tuple(int(i) for i in m["idx"].split(","))) if m else (key, None)
    return PARAM_PATHS.get(name, tuple(name.split("."))), index


def _overlaps(a: tuple, b: tuple) -> bool:
    return a[0] == b[0] and (a[1] is None or b[1] is None or a[1] == b[1])


def box_of(d: Dim, quantile: float) -> Box:
    """The support of one [sweep.random] distribution, in the number it draws."""
    if d.dist in ("uniform", "log_uniform"):
        lo, hi = d.args
    elif d.dist == "normal":
        z = NormalDist().inv_cdf(0.5 + quantile / 2)
        lo, hi = d.args[0] - z * d.args[1], d.args[0] + z * d.args[1]
    else:
        lo, hi = min(d.args), max(d.args)
    nominal = np.asarray(1.0 if d.relative else (d.nominal if d.index is None else d.nominal[d.index]), float)
    tol = 1e-12 * max(abs(lo), abs(hi), 1.0)
    if not (np.all(nominal >= lo - tol) and np.all(nominal <= hi + tol)):
        what = "the factor 1 (the config's own value)" if d.relative else f"the config's value {nominal.tolist()}"
        raise ConfigError(f"worst: '{d.key}' = {d.spec()} spans [{lo:g}, {hi:g}], which excludes {what}; the "
                          "uncertainty set must contain the nominal case: widen the bounds or change the config's value")
    choices = tuple(sorted(set(d.args))) if d.dist == "choice" else None
    return Box(dim=d, lo=float(lo), hi=float(hi), nominal=float(np.ravel(nominal)[0]), log=d.dist == "log_uniform",
               choices=choices)


def parse_worst(cfg: Config, base: dict) -> WorstSpec:
    """Validate the [worst] table and its uncertainty set ([sweep.random]) against the experiment's
    params (`Experiment.base_params()`)."""
    t = cfg.worst
    if not isinstance(t, dict) or not t:
        raise ConfigError("no [worst] section: add [worst] with metric, budget, starts, seed "
                          "(see smojax/config/worst.py), and the uncertainty as [sweep.random] distributions")
    check_keys(t, WORST_KEYS, "worst")
    random = ((cfg.sweep or {}).get("random")) or {}
    if not random:
        raise ConfigError("worst: the uncertainty set is the support of [sweep.random], which is empty; add e.g. "
                          "\"disturbance.phase[0,0]\" = { uniform = [0.0, 6.283185307179586] }")
    try:
        dims = parse_study(cfg, base, sweep={"random": random}).random
    except ConfigError as exc:
        raise ConfigError(f"worst: {exc}; the search moves only keys that vary per sample") from None
    quantile = t.get("quantile", 0.99)
    if isinstance(quantile, bool) or not isinstance(quantile, (int, float)) or not 0 < quantile < 1:
        raise ConfigError(f"'worst.quantile' = {quantile!r} must be a number in (0, 1) (the central quantile box of "
                          "a normal distribution)")
    keys = t.get("keys")
    if keys is not None:
        if not isinstance(keys, list) or not keys or not all(isinstance(k, str) for k in keys):
            raise ConfigError(f"'worst.keys' = {keys!r} must be a non-empty list of [sweep.random] keys")
        unknown = [k for k in keys if k not in {d.key for d in dims}]
        if unknown:
            raise ConfigError(f"'worst.keys': {unknown} are not [sweep.random] keys (those are: "
                              f"{', '.join(d.key for d in dims)})")
        dims = tuple(d for d in dims if d.key in keys)
    boxes = tuple(box_of(d, float(quantile)) for d in dims)
    tuned = flat_params(((cfg.tune or {}).get("params")) or {})
    for k in tuned:
        for b in boxes:
            if _overlaps(_target(k), (b.dim.path, b.dim.index)):
                raise ConfigError(f"worst: '{b.key}' is searched and '{k}' is tuned ([tune.params]): a key is either "
                                  "the designer's or the uncertainty's; remove it from one of them")
    if cfg.noise.kind != "none" and cfg.noise.sample_period <= 0:
        raise ConfigError("worst: the worst case is checked at dt/2, but noise.sample_period = 0 draws a new value "
                          "every step (another signal at dt/2); set noise.sample_period (the sensor's period)")
    starts = _int("starts", t.get("starts", 64), 1)
    restarts = _int("restarts", t.get("restarts", 1), 0)
    budget = t.get("budget", 4096)
    if isinstance(budget, bool) or not isinstance(budget, int) or budget < 1:
        raise ConfigError(f"'worst.budget' = {budget!r} must be a positive integer (simulations)")
    if budget < 2 * starts * (restarts + 1):
        raise ConfigError(f"'worst.budget' = {budget} is below 2 × starts × (restarts + 1) = "
                          f"{2 * starts * (restarts + 1)} simulations: not one step per round; raise the budget or "
                          "use fewer starts")
    method = t.get("method", "auto")
    if method not in METHODS:
        raise ConfigError(f"'worst.method' = {method!r} is not one of {', '.join(METHODS)}")
    smooth = no_gradient(cfg)
    if method == "gradient" and smooth is not None:
        raise ConfigError(f"'worst.method' = \"gradient\": {smooth}; use method = \"cma\" (derivative-free)")
    if method == "auto":
        method = "gradient" if smooth is None else "cma"
    seed = _int("seed", t.get("seed", cfg.seed), 0)
    return WorstSpec(weights=_weights(t.get("metric", "max_error")), budget=budget, starts=starts, seed=seed,
                     restarts=restarts, learning_rate=_positive("learning_rate", t.get("learning_rate", 0.05)),
                     screen=_share(t.get("screen", 0.25)),
                     method=method, quantile=float(quantile), boxes=boxes)
