"""The plan of a study: everything fixed before its first chunk (`plan` → `Plan`: the resolved
config, the experiment, the study, chunk size, dtype, compiled step count, the samples of each
chunk), and the bounds the study is checked against (`study_bounds`: m₁, the scheme's stability
limit, γ₂, the worst boundary-layer ratios)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from smojax.study import convergence, memory, sensitivity
from smojax.config import Config, ConfigError, statistics
from smojax.config.convergence import ConvergenceSpec
from smojax.config.experiment import Experiment
from smojax.dynamics.sampled import implicit_discretisation
from smojax.dynamics.schemes import implicit_alternative, sliding_gains, stability_ratio
from smojax.dynamics.signals import FAULTS
from smojax.config.study import DEFAULT_CHUNK, Study, check_chunk, check_dtype, get_path, parse_layout, parse_study

MAX_SAMPLES = 10**8  # the sample table of a study is held in memory once, when it is assembled


def check_size(study: Study) -> None:
    """Refuse a study whose sample table would not fit: the rows (sample, grid point, each varied
    key, each metric, 8 bytes a number) are built in memory about three times over (the drawn
    parameters, the rows, their assembly from the chunks)."""
    from smojax.dynamics.metrics import NAMES

    n = study.n_samples
    need = 3 * n * 8 * (2 + len(study.dims) + len(NAMES))
    have = memory.physical()
    if n > MAX_SAMPLES or (have is not None and need > have // 2):
        gib = lambda b: f"{b / 2**30:,.3g} GiB"  # noqa: E731
        raise ConfigError(
            f"the study has {n:,} samples ({study.n_grid_points:,} grid points × sweep.n_per_point = "
            f"{study.n_per_point:,}): its sample table would need about {gib(need)} of memory"
            + (f" (this machine has {gib(have)})" if have else "")
            + f"; the limit is {MAX_SAMPLES:,} samples and half the memory. Use fewer grid points or a smaller "
            "sweep.n_per_point, or split the study into several")


@dataclass
class Plan:
    """Everything fixed before the first chunk: experiment, study, layout, dtype, step count."""

    cfg: Config        # resolved config (what config.toml / study.json hold)
    exp: Experiment
    study: Study
    chunk_size: int
    dtype: str
    n_steps: int
    max_delay: int = 0  # the largest sensor.delay of any sample: the length of the compiled delay buffer
    quantised: bool = True  # whether any sample has sensor.lsb > 0: the compiled quantiser (`sensors`)
    convergence: ConvergenceSpec | None = None  # [sweep] convergence: the rerun at dt/2, dt/4
    statistics: statistics.Statistics = statistics.Statistics()  # [sweep] confidence, limits, …

    @property
    def n_samples(self) -> int:
        return self.study.n_samples

    @property
    def n_chunks(self) -> int:
        return -(-self.n_samples // self.chunk_size)

    def chunk_samples(self, c: int) -> np.ndarray:
        return np.arange(c * self.chunk_size, min((c + 1) * self.chunk_size, self.n_samples), dtype=np.int64)


def _choose(name, explicit, cfg_value, saved, default, check):
    for v in (explicit, cfg_value, saved, default):
        if v is not None:
            return check(name, v)
    return None


def plan(cfg: Config, chunk_size: int | None = None, dtype: str | None = None, saved: dict | None = None) -> Plan:
    """Validate the config and its [sweep] table; fix chunk size, dtype and the compiled step count.

    Precedence for chunk size and dtype: the argument (CLI) > [sweep] > the saved study (--resume) >
    defaults (512, float64).
    """
    exp = Experiment(cfg)
    exp.design  # system, decoupling, gains: bad input fails here, before anything is written
    cfg = exp.cfg  # with the gains the design synthesized
    lay = parse_layout(cfg)
    stats, conv = lay.statistics, lay.convergence
    study = sensitivity.design(parse_study(cfg, exp.base_params()), stats.sensitivity, lay.n_per_point)
    check_size(study)
    saved_sw = (saved or {}).get("sweep", {})  # the study.json of the folder resumed
    cs = _choose("sweep.chunk_size", chunk_size, lay.chunk_size, saved_sw.get("chunk_size"), DEFAULT_CHUNK, check_chunk)
    cs = min(cs, study.n_samples)
    dt = _choose("sweep.dtype", dtype, lay.dtype, saved_sw.get("dtype"), "float64", check_dtype)
    lim = lay.chatter_limit
    n_steps = exp.steps_for(study.min_dt(cfg.solver.dt))
    check_measurement_dims(cfg, study)
    if conv is not None:
        convergence.check_noise(cfg, study, exp.base_params(), convergence.subset(conv, study))
    sweep = {k: v for k, v in dict(
        n_per_point=study.n_per_point, chunk_size=cs, dtype=dt, chatter_limit=lim, scenarios=study.scenarios,
        grid={d.key: d.spec() for d in study.grid}, random={d.key: d.spec() for d in study.random},
        convergence=conv.resolved() if conv is not None else None).items()
        if v is not None}
    given = stats.resolved()  # only the keys the study gives: an older study's saved config stays the same
    sweep.update({k: v for k, v in given.items() if k in lay.keys})
    return Plan(cfg=cfg.with_values({"sweep": sweep}), exp=exp, study=study, chunk_size=cs, dtype=dt, n_steps=n_steps,
                max_delay=int(round(study.leaf_max(("sensor", "delay"), cfg.sensor.delay))),
                quantised=max(study.leaf_max(("sensor", "lsb"), 0.0), float(np.max(cfg.sensor.lsb))) > 0,
                convergence=conv, statistics=stats)


def check_measurement_dims(cfg: Config, study) -> None:
    """Per-sample keys that the step grid or the sampled observer cannot follow."""
    varied = {d.path for d in study.dims}
    if cfg.solver.grid == "graded":
        for path, key in ((("dt",), "solver.dt"), (("noise", "sample_period"), "noise.sample_period")):
            if path in varied:
                raise ConfigError(f"sweep: '{key}' cannot vary per sample on solver.grid = 'graded' (the grid "
                                  "inside each sensor sample is compiled once); run one study per value")
    if ("sample_period",) in varied:
        if cfg.observer.implementation != "sampled":
            raise ConfigError("sweep: 'observer.sample_period' varies, but observer.implementation = "
                              "'continuous' does not use it; set observer.implementation = 'sampled'")
        dt = cfg.solver.dt
        for d in study.dims:
            if d.path != ("sample_period",):
                continue
            vals = np.asarray(d.grid_values if d.is_grid else d.args if d.dist == "choice" else [], float)
            bad = [v for v in vals if v < dt * (1 - 1e-9) or abs(v / dt - round(v / dt)) > 1e-6 * v / dt]
            if bad or (not vals.size and d.leaf_range()[0] < dt):
                raise ConfigError(f"sweep: 'observer.sample_period' takes {bad[0] if bad else d.spec()}: every Ts must "
                                  f"be a whole multiple of solver.dt = {dt:g} (the plant steps between samples); "
                                  "list the values on a grid or as a choice")



def study_bounds(p: Plan) -> dict:
    """m₁, the scheme's stability limit, γ₂ (a bound of |f_a| over the study) and the worst
    boundary-layer ratios dt·ρm/δ over all samples (`schemes.stability_ratio`; docs/paper-to-code.md,
    "Stiffness", says why a number past the limit is an artefact)."""
    exp, cfg = p.exp, p.cfg
    path, factor, lim, scheme = exp.observer_stepping()
    used = [path, *(("design", k) for k in ("rho1", "delta3", "rho2", "delta4"))]
    _, params = p.study.table(np.arange(p.n_samples), exp.base_params(), batch=p.chunk_size, select=lambda prm: dict(
        fault=prm["fault"], leaves={q: get_path(prm, q) for q in used}))

    def get(*path):
        return np.broadcast_to(np.asarray(params["leaves"][path], np.float64), (p.n_samples,))

    kind = cfg.fault.kind
    gamma2 = None if kind == "none" else float(np.max(FAULTS[kind].bound(params["fault"], cfg.solver.t_final)[0]))
    step = get(*path) * factor
    r1, r2 = stability_ratio(exp.design, exp.decoupled, step, get("design", "rho1"), get("design", "delta3"),
                             get("design", "rho2"), get("design", "delta4"))
    r1, r2 = np.broadcast_to(r1, (p.n_samples,)), np.broadcast_to(r2, (p.n_samples,))
    warning = None
    if lim is not None:
        bad = (r1 > lim) | (r2 > lim)
        if bad.any():
            gps = np.unique(p.study.grid_point(np.flatnonzero(bad)))
            warning = (f"{scheme}: {int(bad.sum())} of {p.n_samples} samples ({len(gps)} of {p.study.n_grid_points} "
                       f"grid points) are past the stability limit |λ|dt < {lim} of the boundary-layer mode "
                       f"(max dt·ρ₁m₁/δ₃ = {r1.max():.3g}, dt·ρ₂m₂/δ₄ = {r2.max():.3g}); there the "
                       f"reconstruction is an artefact of the integrator. Use a smaller dt{_implicit_advice(cfg)}.")
    base = get_path(exp.base_params(), path)
    return dict(m1=float(sliding_gains(exp.design, exp.decoupled)[0]), stability_limit=lim, stability_scheme=scheme,
                observer_step=float(np.asarray(base)) * factor, gamma2=gamma2,
                max_ratio1=float(r1.max()), max_ratio2=float(r2.max()), warning=warning)


def _implicit_advice(cfg) -> str:
    """" or <key> = …": a registered way of stepping the observer that solves the injection implicitly
    (a scheme, `schemes.implicit_alternative`, or a sampled observer's discretisation without a
    stability limit); "" where none is registered."""
    obs = cfg.observer
    if obs.implementation == "sampled":
        key, alt = "observer.discretisation", implicit_discretisation(obs.discretisation)
    else:
        key, alt = "solver.scheme", implicit_alternative(cfg.solver.scheme, obs.injection)
    return "" if alt is None else f" or {key} = \"{alt}\""
