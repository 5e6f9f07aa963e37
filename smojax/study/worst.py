"""`smojax worst`: the worst case inside the uncertainty a study samples, and what it shows.

The `[worst]` table (smojax/config/worst.py) states the search over the support of the config's
`[sweep.random]` distributions. One invocation runs the search (gradient ascent through the
simulation, or CMA-ES where there is no gradient: smojax/study/falsify.py) and a random search of
the same budget, then simulates the worst case found as a run, with its convergence check at dt/2
and dt/4, and sets it against the paper's bounds: whether |f_a| exceeds ρ₁ on the worst trace, and
(4.12) ρ₁ > γ₂ and (4.13) ρ₂ > γ₁ + γ₂ with the worst case's fault and disturbance.

Results:
- `worst.json`: {"metric", "simulations", "worst": {"values": {key: number}, "metrics": {…}},
  "random_search": {"simulations", "worst": {…}}, the nominal case, the uncertainty boxes, every
  start's path (objective per step), the convergence check, the bounds, the costs};
- `worst.parquet`: every evaluated point of both searches (method, round, start, step, simulations
  spent so far, noise seed, the searched numbers, objective, metrics);
- `worst/`: the worst case as a run folder (config.toml, trace, metrics with "convergence", its
  report); `smojax run worst/config.toml` reproduces it.
A searched number is the drawn number: for a relative key the factor on the config's value.
"""
from __future__ import annotations

import math
import shutil
import sys
from collections.abc import Callable
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pandas as pd

from smojax.config import Config
from smojax.config.experiment import Experiment, fault_params
from smojax.config.study import _ELEMENT, get_path, set_values
from smojax.config.worst import SEARCHED_METRICS, WorstSpec, parse_worst
from smojax.engine import store as results
from smojax.numerics import float64
from smojax.study.falsify import SEARCHES, Problem, Search, random_search


def worst_config(cfg: Config, spec: WorstSpec, row: dict, base: dict) -> Config:
    """The config of one searched point as a plain run: every searched key's leaf written into its
    config key, `seed` = the point's noise seed, the [sweep], [worst] and [tune] tables removed."""
    dims = [b.dim for b in spec.boxes]
    p = set_values(dims, {b.key: row[b.key] for b in spec.boxes}, base)
    changes = {"sweep": None, "worst": None, "tune": None, "seed": int(row["noise_seed"])}
    for d in dims:
        m = _ELEMENT.match(d.key)
        name = m["base"] if m else d.key
        if name.startswith("system.physical."):  # the true plant's, the observer keeps the model
            name = "plant.physical." + name.split(".", 2)[2]
        value = np.asarray(get_path(p, d.path), float)
        old = cfg.value(name)
        changes[name] = int(round(float(value))) if isinstance(old, int) and not isinstance(old, bool) else (
            value.tolist() if value.ndim else float(value))
    return cfg.with_values(changes)


def _point(row: dict, spec: WorstSpec) -> dict:
    return {"values": {b.key: row[b.key] for b in spec.boxes}, "metrics": {k: row[k] for k in SEARCHED_METRICS},
            "objective": row["objective"], "diverged": math.isnan(row["objective"]), "noise_seed": row["noise_seed"],
            **{k: row[k] for k in ("round", "start", "step", "simulations")}}


def paths(search: Search) -> list[dict]:
    """Every start's path: its objective at each step and where it ended."""
    out: dict = {}
    for r in search.rows:
        if r["step"] < 0:  # a screening draw, not a start
            continue
        p = out.setdefault((r["round"], r["start"]), {"round": r["round"], "start": r["start"],
                                                       "noise_seed": r["noise_seed"], "objective": []})
        p["objective"].append(r["objective"])
    return list(out.values())


def bounds_at(cfg: Config, trace: pd.DataFrame | None = None) -> dict:
    """The paper's bounds at one case: Lemma 4.7's (4.12) ρ₁ > γ₂ and (4.13) ρ₂ > γ₁ + γ₂ as
    `smojax design` states them (γ₂ the fault's bound over the horizon, γ₁ the matched
    disturbance's, Assumption 4.6), and, from a trace, the largest |f_a| against ρ₁."""
    from smojax.dynamics.signals import FAULTS
    from smojax.study.checks import Bounds, disturbance_matching, switching_gain_checks

    exp = Experiment(cfg)
    fault, fp = cfg.fault, fault_params(cfg)
    g2, how = FAULTS[fault.kind].bound(fp, cfg.solver.t_final)
    match = disturbance_matching(exp.decoupled, cfg.disturbance.amplitude)
    b = Bounds(gamma1=match.gamma1, gamma2=float(g2), gamma3=math.nan, gamma4=math.nan, gamma2_how=how)
    out = {c.name: {"status": c.status, "detail": c.detail}
           for c in switching_gain_checks(exp.design, b, match, fault.kind, fp)}
    out.update(gamma1=match.gamma1, gamma2=float(g2), rho1=cfg.observer.rho1, rho2=cfg.observer.rho2)
    if trace is not None:
        fa = float(np.nanmax(np.abs(trace["fault"].to_numpy())))
        out["max_abs_fault"] = fa
        out["fault_exceeds_rho1"] = bool(fa >= cfg.observer.rho1)
    return out


def prepare(cfg: Config) -> tuple[Experiment, WorstSpec]:
    """The experiment and its [worst] search, validated: bad input fails here, before anything is
    simulated or written."""
    exp = Experiment(cfg)
    exp.design
    return exp, parse_worst(exp.cfg, exp.base_params())


def worst(cfg: Config, out: Path | None, overwrite: bool = False, progress: bool = True, stream=None,
          finish: Callable[[Path], object] | None = None) -> dict:
    """Search the worst case of the [worst] table, with its random-search baseline; write the results
    folder `out` (and what `finish(folder)` adds: the CLI's report) unless it is None."""
    stream = sys.stderr if stream is None else stream  # the stderr of the call, not of the import
    exp, spec = prepare(cfg)
    cfg, base = exp.cfg, exp.base_params()
    if out is not None:
        results.check_target(Path(out), overwrite=overwrite)
    say = (lambda text: print(text, file=stream)) if progress else None
    with float64(), results.CompileClock() as clock:
        prob = Problem(exp, spec)
        prob.compile(gradient=spec.method == "gradient")
        S = spec.starts
        J, m = prob.forward(jnp.tile(prob.nominal_s, (S, 1)), jnp.tile(jnp.asarray(base["key"]), (S, 1)))
        nominal = {"objective": float(J[0]), "metrics": {k: float(v[0]) for k, v in m.items()}}
        search = SEARCHES[spec.method](prob, say)
        rnd = random_search(prob)
    best, rbest = search.best(), rnd.best()
    res = dict(metric=spec.metric, method=spec.method, simulations=search.simulations, worst=_point(best, spec),
               random_search=dict(simulations=rnd.simulations, worst=_point(rbest, spec), seconds=rnd.seconds),
               nominal=nominal, budget=spec.budget, starts=spec.starts, restarts=spec.restarts, seed=spec.seed,
               learning_rate=spec.learning_rate, screen=spec.screen, gradient_cost=search.gradient_cost, search_seconds=search.seconds,
               compile_seconds=clock.seconds, uncertainty={b.key: b.describe() for b in spec.boxes},
               simulation_steps=exp.n_steps, paths=paths(search))
    if say:
        say(f"worst {_label(spec.metric)}: {best['objective']:.4g} by {spec.method} ({search.simulations:.0f} "
            f"simulations); random search {rbest['objective']:.4g} ({rnd.simulations:.0f}); nominal "
            f"{nominal['objective']:.4g}")
    if out is not None:
        _write(Path(out), cfg, res, pd.DataFrame(search.rows + rnd.rows), worst_config(cfg, spec, best, base),
               finish, stream)
    return res


def _label(metric) -> str:
    return metric if isinstance(metric, str) else " + ".join(f"{w:g}·{k}" for k, w in metric.items())


def _write(out: Path, cfg: Config, res: dict, rows: pd.DataFrame, cfg_w: Config, finish, stream) -> None:
    from smojax.study.run import run

    staging = results.make_staging(out)
    try:
        results.claim(staging, "worst")
        results.write_config(staging, cfg)
        results.write_parquet(staging / "worst.parquet", rows)
        case = run(cfg_w, staging / "worst", finish=finish, stream=stream, check_convergence=True)
        res["rerun"] = {k: case.metrics[k] for k in SEARCHED_METRICS}
        res["convergence"] = case.metrics["convergence"]
        res["bounds"] = {"worst": bounds_at(cfg_w, case.trace), "nominal": bounds_at(cfg)}
        results.write_json(staging / "meta.json", results.meta(
            cfg, dtype="float64", kind="worst", scheme=cfg.solver.scheme, steps=res["simulation_steps"],
            compile_seconds=res["compile_seconds"], run_seconds=res["search_seconds"] + res["random_search"]["seconds"]))
        results.write_json(staging / "worst.json", res)
        results.claim(staging, "worst", ["worst"])  # the nested run folder: --overwrite replaces it too
        results.publish(staging, out, "worst", finish)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
