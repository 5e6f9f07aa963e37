"""What "the same run at dt/2" is (`refined`), and a study's `[sweep] convergence` table →
`ConvergenceSpec`: which samples are rerun at dt/2 and dt/4 (`smojax.study.convergence.subset`),
and the tolerance their changes are held to."""
from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

from smojax.config.spec import Config
from smojax.registry import ConfigError, check_keys

TOLERANCE = 0.1  # the relative change dt → dt/2 below which a metric counts as converged (10 %)
OPTIONS = ("fraction", "n", "tolerance", "floor", "seed")


@dataclass(frozen=True)
class ConvergenceSpec:
    """fraction or n: the share of each grid point's samples rerun, or their number; tolerance: the
    relative change dt → dt/2 below which a metric counts as converged; floor: an absolute change
    (in each metric's own unit: the fault's for rms_error and max_error, the fault's per second for
    chatter_tv, the state's for state_rms_error) below which it counts as converged whatever its
    relative size, so that a large relative change of a negligible error is not called
    integrator-limited (0: none)."""
    fraction: float | None
    tolerance: float
    seed: int
    n: int | None = None
    floor: float = 0.0

    def resolved(self) -> dict:
        """The table as the saved config holds it (every option filled in; floor where it is set)."""
        out = dict(fraction=self.fraction) if self.n is None else dict(n=self.n)
        out.update(tolerance=self.tolerance, seed=self.seed)
        if self.floor:
            out["floor"] = self.floor
        return out

    def per_point(self, n_per_point: int) -> int:
        """Samples rerun per grid point: n, or ceil(fraction × n_per_point); at least one, at most all."""
        k = self.n if self.n is not None else math.ceil(self.fraction * n_per_point - 1e-9)
        return max(1, min(n_per_point, k))


def _number(v) -> bool:
    return not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v)


def parse(sweep: Mapping | None, seed: int = 0) -> ConvergenceSpec | None:
    """The `convergence` table of a [sweep] table (a Config's: `cfg.sweep, cfg.seed`), validated (None
    when the study has none)."""
    raw = (sweep or {}).get("convergence")
    if raw is None:
        return None
    if not isinstance(raw, dict):
        raise ConfigError(f"'sweep.convergence' = {raw!r} must be a table, e.g. convergence = {{ fraction = 0.05 }} "
                          "(optional: tolerance = 0.1, seed = 1)")
    check_keys(raw, OPTIONS, "sweep.convergence")
    if ("fraction" in raw) == ("n" in raw):
        raise ConfigError("'sweep.convergence' needs fraction or n (not both): the share of each grid point's samples "
                          "rerun at dt/2 and dt/4, e.g. convergence = { fraction = 0.05 }, or their number, "
                          "convergence = { n = 5 }")
    f, n = raw.get("fraction"), raw.get("n")
    if f is not None and (not _number(f) or not 0 < f <= 1):
        raise ConfigError(f"'sweep.convergence.fraction' = {f!r} must be a number in (0, 1] (at least one sample "
                          "per grid point is rerun)")
    if n is not None and (isinstance(n, bool) or not isinstance(n, int) or n < 1):
        raise ConfigError(f"'sweep.convergence.n' = {n!r} must be an integer ≥ 1 (samples rerun per grid point)")
    floor = raw.get("floor", 0.0)
    if not _number(floor) or floor < 0:
        raise ConfigError(f"'sweep.convergence.floor' = {floor!r} must be a number ≥ 0 (an absolute change, in each "
                          "metric's own unit, below which it counts as converged)")
    tol = raw.get("tolerance", TOLERANCE)
    if not _number(tol) or not tol > 0:
        raise ConfigError(f"'sweep.convergence.tolerance' = {tol!r} must be a number > 0 (the relative change "
                          "from dt to dt/2 below which a metric counts as converged; 0.1 = 10 %)")
    seed = raw.get("seed", seed)
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise ConfigError(f"'sweep.convergence.seed' = {seed!r} must be an integer")
    return ConvergenceSpec(fraction=None if f is None else float(f), tolerance=float(tol), seed=seed, n=n, floor=float(floor))


def refined(cfg: Config, factor: int, rerun: bool = False) -> Config:
    """The same study with the integrator's steps `factor` times finer: the one place that says
    what "the same run at dt/2" means. solver.dt / factor on the uniform grid, and a `solver.dt`
    dimension of a [sweep] divided likewise (unless it is relative to solver.dt); on the graded grid
    the first step / factor and `factor` times as many steps per sensor sample (`timegrid`). A
    sampled observer keeps its Ts: only the plant's integration is refined. `rerun`: a study's rerun,
    without its own [sweep] convergence table (a rerun is not rerun again)."""
    sol = cfg.solver
    changes = {"solver.dt": sol.dt / factor}
    if sol.grid == "graded":
        changes["solver.graded_steps"] = sol.graded_steps * factor
    if cfg.sweep is not None:
        sweep = cfg.sweep
        for sec in ("grid", "random"):
            table = sweep.get(sec) or {}
            if "solver.dt" in table:
                table["solver.dt"] = _finer_spec(table["solver.dt"], factor)
            elif isinstance(table.get("solver"), dict) and "dt" in table["solver"]:
                table["solver"]["dt"] = _finer_spec(table["solver"]["dt"], factor)
        if rerun:
            sweep.pop("convergence", None)
        changes["sweep"] = sweep
    return cfg.with_values(changes)


def _finer_spec(spec, factor: int):
    """A [sweep] dimension of solver.dt with every step divided by `factor` (smojax/config/study.py's forms:
    a list, {values|choice = [...]}, {linspace|logspace = [lo, hi, n]}, {uniform|log_uniform|normal =
    [a, b]}); one relative to solver.dt is left as it is (solver.dt itself is refined)."""
    if isinstance(spec, list):
        return [v / factor for v in spec]
    if not isinstance(spec, dict) or spec.get("relative"):
        return spec
    out = dict(spec)
    for kind, args in spec.items():
        if kind in ("linspace", "logspace") and isinstance(args, list) and len(args) == 3:
            out[kind] = [args[0] / factor, args[1] / factor, args[2]]
        elif kind in ("values", "choice", "uniform", "log_uniform", "normal") and isinstance(args, list):
            out[kind] = [v / factor for v in args]
    return out
