"""The `[sweep]` keys that say how sure a study's numbers are, validated and parsed once.

    [sweep]
    confidence = 0.95                              # of every interval (default 0.95)
    limits = { rms_error = 0.01, chatter_tv = 50 } # P(metric > limit) per grid point, with intervals
    target_halfwidth = 0.05                        # the samples a P(…) interval of ±0.05 would need

    [sweep.sensitivity]                            # Sobol indices of the random dimensions
    n = 1024          # Saltelli base sample count N: each grid point runs N·(D + 2) samples
    seed = 0          # of the scrambled Sobol sequence (default: the study's seed)
    bootstrap = 1000  # resamples of the indices' bootstrap intervals

`parse(cfg)` → `Statistics` (with `sensitivity`, a `Sensitivity` or None): what the sweep, the
summary (`study.analysis.summarize`) and the report receive.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from collections.abc import Mapping

from smojax.config import ConfigError
from smojax.dynamics.metrics import FLOAT_METRICS
from smojax.registry import check_keys

KEYS = ("confidence", "limits", "target_halfwidth", "sensitivity")  # the [sweep] keys read here
SENSITIVITY_KEYS = ("n", "seed", "bootstrap")
DEFAULT_CONFIDENCE = 0.95


@dataclass(frozen=True)
class Sensitivity:
    n: int            # Saltelli's base sample count N (a power of 2 keeps the Sobol sequence balanced)
    seed: int         # of the scrambled Sobol sequence
    bootstrap: int    # resamples of the bootstrap intervals

    def resolved(self) -> dict:
        return dict(n=self.n, seed=self.seed, bootstrap=self.bootstrap)


@dataclass(frozen=True)
class Statistics:
    confidence: float = DEFAULT_CONFIDENCE
    limits: tuple[tuple[str, float], ...] = ()   # (metric, limit): P(metric > limit) per grid point
    target_halfwidth: float | None = None
    sensitivity: Sensitivity | None = None

    def resolved(self) -> dict:
        """The keys as the saved config holds them (confidence filled in)."""
        out = dict(confidence=self.confidence)
        if self.limits:
            out["limits"] = dict(self.limits)
        if self.target_halfwidth is not None:
            out["target_halfwidth"] = self.target_halfwidth
        if self.sensitivity is not None:
            out["sensitivity"] = self.sensitivity.resolved()
        return out


def _number(v) -> bool:
    return not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v)


def _int(v) -> bool:
    return not isinstance(v, bool) and isinstance(v, int)


def parse(sweep: Mapping | None, seed: int = 0) -> Statistics:
    """The confidence, limits, target_halfwidth and sensitivity of a [sweep] table (defaults where
    absent): a Config's (`cfg.sweep, cfg.seed`), or a results folder's saved one (the report's)."""
    sw = sweep or {}
    conf = sw.get("confidence", DEFAULT_CONFIDENCE)
    if not _number(conf) or not 0.5 <= conf < 1:
        raise ConfigError(f"'sweep.confidence' = {conf!r} must be a number in [0.5, 1), e.g. 0.95 (the probability "
                          "that each reported interval covers the true value)")
    raw = sw.get("limits", {})
    if not isinstance(raw, dict):
        raise ConfigError(f"'sweep.limits' = {raw!r} must be a table, e.g. limits = {{ rms_error = 0.01, "
                          "chatter_tv = 50 }}")
    check_keys(raw, FLOAT_METRICS, "sweep.limits")
    for k, v in raw.items():
        if not _number(v):
            raise ConfigError(f"'sweep.limits.{k}' = {v!r} must be a finite number (a sample fails where {k} "
                              "exceeds it)")
    half = sw.get("target_halfwidth")
    if half is not None and (not _number(half) or not 0 < half < 0.5):
        raise ConfigError(f"'sweep.target_halfwidth' = {half!r} must be a number in (0, 0.5): the half-width of "
                          "a failure probability's interval, e.g. 0.05 for ±5 percentage points")
    return Statistics(confidence=float(conf), limits=tuple((k, float(v)) for k, v in raw.items()),
                      target_halfwidth=None if half is None else float(half),
                      sensitivity=_sensitivity(sw.get("sensitivity"), seed))


def _sensitivity(raw, seed) -> Sensitivity | None:
    if raw is None:
        return None
    if not isinstance(raw, dict):
        raise ConfigError(f"'sweep.sensitivity' = {raw!r} must be a table, e.g. [sweep.sensitivity] n = 1024")
    check_keys(raw, SENSITIVITY_KEYS, "sweep.sensitivity")
    n = raw.get("n", 1024)
    if not _int(n) or n < 8:
        raise ConfigError(f"'sweep.sensitivity.n' = {n!r} must be an integer ≥ 8 (Saltelli's base sample count N; "
                          "a power of 2 such as 1024)")
    s = raw.get("seed", seed)
    if not _int(s) or s < 0:
        raise ConfigError(f"'sweep.sensitivity.seed' = {s!r} must be an integer ≥ 0")
    b = raw.get("bootstrap", 1000)
    if not _int(b) or b < 10:
        raise ConfigError(f"'sweep.sensitivity.bootstrap' = {b!r} must be an integer ≥ 10 (bootstrap resamples)")
    return Sensitivity(n=n, seed=s, bootstrap=b)
