"""`smojax tune`: the observer's parameters by gradient descent through the simulation.

    [tune]
    objective = "rms_error"          # or "state_rms_error": the mean over the batch of a smooth metric
    chatter_weight = 0.0             # objective + weight × chatter_tv
    chatter_limit = 50.0             # or: objective subject to chatter_tv ≤ limit, by the penalty
                                     #   penalty × max(0, chatter_tv/limit − 1)² (penalty default 1)
    train = 32                       # samples 0 … train−1 of the [sweep.random] draws
    validate = 64                    # the next `validate` samples, held out
    steps = 40                       # optimiser steps in the scaled coordinates:
    optimiser = "adam"               #   Adam (optax), its rate decaying from `learning_rate` to 1/20
    learning_rate = 0.1              #   (cosine); or "lbfgs" (optax, zoom line search; no rate)
    map = 16                         # optional: validation objective on a map × map grid of the first
                                     #   two parameters over their bounds (the descent drawn on it)
    [tune.params."observer.delta3"]
    bounds = [1e-3, 1.0]
    scale = "log"                    # or "linear"
    start = [0.01, 0.3]              # one value per run (several runs: several starting points)

A parameter is any per-sample observer key (`observer.rho1 rho2 delta3 delta4`, and the laws' own:
`tau k1[i] k2[i]`, a plugin law's). It
is moved in a scaled coordinate u: x = lo + (hi − lo)·sigmoid(u) (of log x for scale = "log"), so
every step stays inside the bounds. The objective is differentiated through the whole scan:
rms_error and state_rms_error are smooth functions of the trajectory; chatter_tv (a sum of |Δe|)
is used as it is, its gradient exact wherever no Δe is exactly 0 (almost surely under noise).
The observer's poles are not offered: (4.7)–(4.8) tie L, P and F together, and a differentiable
placement of L alone would silently break (4.8) for the given F; the gains come from `smojax design`.
Memory: the scan is checkpointed (`make_simulator(checkpoint=True)`), so reverse mode stores the
carry of each step, O(steps × batch × |State|), not every intermediate of a step.

Results: tune.json (the best run's tuned parameters as dotted keys, every run's path and its
training and validation objective per step, the final validation metrics, the map's best point
and the costs), tune.parquet (one row per run and step), and the report (report.md/html).
"""
from __future__ import annotations

import dataclasses
import math
import shutil
import sys
import time
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from smojax.engine import programs, store as results
from smojax.numerics import float64
from smojax.config import Config
from smojax.config.experiment import Experiment
from smojax.study import memory, tune_state
from smojax.dynamics.metrics import FLOAT_METRICS
from smojax.config.study import Study, get_path, set_path
from smojax.config.tune_spec import HELD_OUT, OPTIMISERS, TuneSpec, parse_tune
from smojax.config.worst import WorstSpec

def set_tuned(params, u, p: dict) -> dict:
    """Traceable: the params `p` with each tuned parameter at its value for the scaled coordinates u."""
    for k, par in enumerate(params):
        x = par.to_x(u[k])
        if par.index is not None:
            x = jnp.asarray(get_path(p, par.path)).at[par.index].set(x)
        p = set_path(p, par.path, x)
    return p


class Objective:
    """The batch objective J(u) of the scaled parameters and its gradient, compiled once; with `key`
    (the resolved config, which determines them) its programs are kept across runs (`engine.programs`)."""

    def __init__(self, exp: Experiment, study: Study, spec: TuneSpec, key=None):
        self.spec, self.study, self.base = spec, study, exp.base_params()
        self.sim = exp.simulator(checkpoint=True, varied={d.path for d in study.dims})  # Ts or dt varied: flat scan
        self.key = key
        self.loss_and_grad = self.jit(jax.value_and_grad(self._loss), "loss_and_grad")
        self.metrics = self.jit(self._metrics, "metrics")

    def jit(self, fn, role: str):
        """jax.jit(fn), or kept across runs under (role, key) where the key is given."""
        return jax.jit(fn) if self.key is None else programs.jit(fn, key=dict(program=f"tune.{role}", cfg=self.key))

    def params_of(self, u, i):
        return set_tuned(self.spec.params, u, self.study.sample(i, self.base)[1])

    def _metrics(self, u, idx):
        return jax.vmap(lambda i: self.sim(self.params_of(u, i))[0])(idx)

    def value(self, m):
        """The objective from a batch of metrics (jnp or NumPy): mean objective metric, plus the
        chatter weight or limit penalty on the mean chatter_tv."""
        s = self.spec
        j = m[s.objective].mean() + s.chatter_weight * m["chatter_tv"].mean()
        if s.chatter_limit is not None:
            j = j + s.penalty * jnp.maximum(m["chatter_tv"].mean() / s.chatter_limit - 1.0, 0.0) ** 2
        return j

    def _loss(self, u, idx):
        return self.value(self._metrics(u, idx))


def _optimiser(spec: TuneSpec, obj: Objective, train):
    """(optax optimiser, jitted step (u, state) -> (u', state', J(u))) for `tune.optimiser`:
    Adam with its rate decaying (cosine) to 1/20, so that the last steps settle instead of
    oscillating; or L-BFGS with optax's zoom line search, for a deterministic objective (a fixed
    training batch) whose valleys Adam's per-coordinate steps cross slowly."""
    import optax

    f = lambda u: obj._loss(u, train)  # noqa: E731
    if spec.optimiser == "adam":
        opt = optax.adam(optax.cosine_decay_schedule(spec.learning_rate, spec.steps, alpha=0.05))
        vg = jax.value_and_grad(f)

        def update(u, state):
            j, g = vg(u)
            upd, state = opt.update(g, state, u)
            return optax.apply_updates(u, upd), state, j
    else:
        opt = optax.lbfgs()
        # The zoom line search calls f at several places of its loop: as one jitted function it is traced
        # once, not once per call site (the update's tracing and lowering 9.8 s -> 3.6 s of CPU for the
        # suite's 600-step tuning, its compile 14.5 -> 12.5 s; the step's numbers bit for bit the same).
        f = jax.jit(f)
        vg = optax.value_and_grad_from_state(f)

        def update(u, state):
            j, g = vg(u, state=state)
            upd, state = opt.update(g, state, u, value=j, grad=g, value_fn=f)
            return optax.apply_updates(u, upd), state, j
    return opt, obj.jit(update, f"update.{spec.optimiser}")


def tune(cfg: Config, out: Path | None, overwrite: bool = False, progress: bool = True, stream=None,
         finish: Callable[[Path], object] | None = None, warnings: list[str] | None = None, resume: bool = False,
         resume_command: str | None = None, on_step: Callable[[int, int], None] | None = None) -> dict:
    """Run every start of the [tune] table; write tune.json and tune.parquet to `out`, and what
    `finish(folder)` adds before the folder is final (the CLI: the report). `warnings`: the pre-run
    warnings (`checks.admissibility`), recorded in meta.json.

    The progress is kept in the folder after every optimiser step (`tune_state`): with `resume`, an
    interrupted tuning continues from its last completed step, to the same result as one never
    stopped. Ctrl-C (and SIGTERM, through the CLI) prints `resume_command` and re-raises. With
    `overwrite`, the new tuning is computed in a staging folder and replaces the old folder's files
    only when it is complete. `on_step(run, step)` is called after each step is saved, with the run
    and step to compute next (tests use it to interrupt a tuning)."""
    stream = sys.stderr if stream is None else stream
    exp = Experiment(cfg)
    exp.design  # bad input fails here, before anything is written
    cfg = exp.cfg  # with the gains the design synthesized
    base = exp.base_params()
    spec = parse_tune(cfg, base)
    carry = memory.carry_floats(exp)
    memory.check(spec.train * exp.n_steps * carry * 8, f"tune.train = {spec.train:,} samples × {exp.n_steps:,} steps × "
                 f"about {carry} carry floats × 8 bytes kept for the gradient", "use a smaller tune.train or a "
                 "shorter solver.t_final")
    study = spec.study
    train = jnp.arange(spec.train)
    val = jnp.arange(spec.train, spec.train + spec.validate)
    staging = work = None
    resumed = False
    if out is not None:  # the folder is checked and started before anything is computed
        resumed = tune_state.check_folder(out, cfg, resume, overwrite)
        work = staging = results.make_staging(out) if overwrite and out.is_dir() and any(out.iterdir()) else None
        work = work or out
        if not resumed:
            try:
                tune_state.start(work, cfg)
            except BaseException:
                _drop(staging)
                raise
    keeper = None

    def hint() -> str:
        if staging is not None:
            return f"the tuning in {out} is untouched (the new one was computed apart and is dropped)"
        at = keeper.pr if keeper is not None else tune_state.Progress()
        where = (f"before run {at.run + 1} of {spec.n_runs}, step {at.step} of {spec.steps}" if spec.worst is None
                 else f"before step {at.step} of {spec.steps * spec.worst_rounds} of the "
                      f"{'nominal' if at.run == 0 else 'robust'} descent")
        return (f"the tuning is saved in {out} {where}; resume with:\n  "
                f"{resume_command or f'smojax tune CONFIG --out {out} --resume'}")

    def keep(layout, template):
        """The Keeper of this tuning, from the folder's progress when it resumes."""
        nonlocal keeper
        pr = tune_state.load(work, [p.key for p in spec.params], layout, template) if resumed else None
        keeper = tune_state.Keeper(work, [p.key for p in spec.params], pr or tune_state.Progress(), clock, on_step)
        return keeper

    with float64(), results.CompileClock() as clock:
        try:
            if spec.worst is not None:
                res, rows = robust(exp, study, spec, train, val, keep, stream if progress else None)
            else:
                res, rows = _descend(exp, study, spec, train, val, keep, cfg, stream if progress else None)
        except KeyboardInterrupt:
            if work is not None:
                _drop(staging)
                print(f"\ninterrupted: {hint()}", file=stream)
            raise
        except OSError as exc:
            _drop(staging)
            if work is None or isinstance(exc, results.ResultsExistError):  # a refused progress file
                raise
            raise results.ResultsWriteError(f"writing {work} failed ({exc.strerror or exc}"
                                            + (f": {exc.filename}" if getattr(exc, "filename", None) else "")
                                            + f"); {hint()}\n(free some space or fix the folder's permissions "
                                            "first)") from exc
        except BaseException:
            _drop(staging)
            raise
    res["compile_seconds"] = keeper.compile_seconds()
    if out is not None:
        _write(out, cfg, res, pd.DataFrame(rows), finish, warnings, work=work, staging=staging)
    return res


def _descend(exp: Experiment, study: Study, spec: TuneSpec, train, val, keep, cfg, stream=None) -> tuple[dict, list]:
    """Every start's descent of the mean objective over the training samples, each step saved
    (`keep(layout, template)` → the `tune_state.Keeper`, resumed where the folder's progress is),
    validated at every step; then the map."""
    obj = Objective(exp, study, spec, key=cfg)
    loss = obj.jit(lambda u: obj._loss(u, train), "loss")
    opt, update = _optimiser(spec, obj, train)
    keeper = keep(tune_state.descent(spec.n_runs, spec.steps), opt.init(jnp.zeros(len(spec.params))))
    at = keeper.pr
    rows, runs = at.rows, at.runs
    for r in range(at.run, spec.n_runs):
        if r == at.run and at.step > 0:  # resumed inside this run
            k0, u, state = at.step, jnp.asarray(at.u), at.opt_state
        else:
            k0, u = 0, jnp.asarray([p.to_u(p.starts[r]) for p in spec.params])
            state = opt.init(u)
        for k in range(k0, spec.steps + 1):
            if k < spec.steps:
                u_next, state, j = update(u, state)  # j: the training objective at u
            else:
                j = loss(u)
            mv = {n: np.asarray(v) for n, v in obj.metrics(u, val).items()}
            jv = float(obj.value(mv))
            xs = {p.key: float(p.to_x(u[i])) for i, p in enumerate(spec.params)}
            rows.append({"run": r, "step": k, **xs, "train_objective": float(j), "validation_objective": jv,
                         "validation_rms_error": float(np.mean(mv["rms_error"])),
                         "validation_chatter_tv": float(np.mean(mv["chatter_tv"]))})
            if stream is not None and (k % 10 == 0 or k == spec.steps):
                print(f"run {r + 1}/{spec.n_runs} step {k}/{spec.steps}: train {float(j):.4g}, "
                      f"validation {jv:.4g}  " + " ".join(f"{kk} = {v:.4g}" for kk, v in xs.items()), file=stream)
            if k < spec.steps:
                u = u_next
                keeper.save(r, k + 1, u, state)
        runs.append({"start": {p.key: p.starts[r] for p in spec.params}, "tuned": xs, "validation": {
            n: float(np.mean(mv[n])) for n in FLOAT_METRICS} | {"objective": jv, "objective_sem": float(
                np.std(mv[spec.objective], ddof=1) / math.sqrt(spec.validate))}})
        keeper.save(r + 1, 0)
    tune_s = keeper.seconds()  # the map's seconds are its own
    grid = _map(obj, spec, val) if spec.map else None
    best = min(range(len(runs)), key=lambda i: runs[i]["validation"]["objective"])
    res = dict(tuned=runs[best]["tuned"], best_run=best, runs=runs, objective=spec.objective,
               chatter_weight=spec.chatter_weight, chatter_limit=spec.chatter_limit, penalty=spec.penalty,
               train=spec.train, validate=spec.validate, steps=spec.steps, learning_rate=spec.learning_rate,
               optimiser=OPTIMISERS[spec.optimiser], tune_seconds=tune_s, simulation_steps=exp.n_steps,
               params={p.key: dict(bounds=[p.lo, p.hi], scale="log" if p.log else "linear") for p in spec.params})
    if grid is not None:  # the summary, and the map itself for the report's figure
        res["map"] = grid["summary"] | {"axes": [a.tolist() for a in grid["axes"]], "objective": grid["J"].tolist()}
    return res, rows


def _drop(staging: Path | None) -> None:
    if staging is not None:
        shutil.rmtree(staging, ignore_errors=True)


def robust(exp: Experiment, study: Study, spec: TuneSpec, train, val, keep, stream=None) -> tuple[dict, list]:
    """objective = "worst": minimise over the tuned parameters the worst case over the [worst]
    uncertainty, by a growing set of worst cases. Each of `worst_rounds` rounds searches the worst
    case of the current design (smojax/study/falsify.py, seed + round) and adds it to the set, then
    takes `steps` Adam steps on the largest metric over the set (a subgradient of the max; the set is
    padded with copies of its first case, which leave the max unchanged, so it compiles once). The
    nominally tuned design (Adam on the mean metric over the `train` samples, the same steps in all)
    is the comparison. Both are validated on a held-out worst-case search with a fresh seed
    (seed + HELD_OUT) and on the `validate` samples (their typical case). Every step is saved
    (`keep`, as `_descend`): run 0 the nominal descent, run 1 the robust one, with the nominal
    design and the worst cases found so far."""
    import optax

    from smojax.study.falsify import SEARCHES, Problem

    w, base = spec.worst, exp.base_params()
    metric, total = w.metric, spec.steps * spec.worst_rounds
    say = (lambda text: print(text, file=stream)) if stream else (lambda text: None)
    prob = Problem(exp, w)
    prob.compile(gradient=w.method == "gradient")
    nominal = Objective(exp, study, dataclasses.replace(spec, objective=metric, worst=None))
    design = lambda u: jax.tree.map(np.asarray, set_tuned(spec.params, u, base))  # noqa: E731

    def search(u, seed):
        prob.base, prob.spec = design(u), dataclasses.replace(w, seed=seed)
        return SEARCHES[w.method](prob).best()

    def worst_over(u, s, keys):
        return jnp.max(jax.vmap(prob.one, in_axes=(0, 0, None))(s, keys, set_tuned(spec.params, u, base))[0])

    vg = jax.jit(jax.value_and_grad(worst_over))
    opt = optax.adam(optax.cosine_decay_schedule(spec.learning_rate, total, alpha=0.05))
    step = jax.jit(lambda u, state, g: (lambda upd, st: (optax.apply_updates(u, upd), st))(*opt.update(g, state, u)))
    xs = lambda u: {p.key: float(p.to_x(u[i])) for i, p in enumerate(spec.params)}  # noqa: E731
    u0 = jnp.asarray([p.to_u(p.starts[0]) for p in spec.params])
    keeper = keep(tune_state.robust_descent(total), opt.init(u0))
    at = keeper.pr
    resumed = lambda phase: (jnp.asarray(at.u), at.opt_state) if at.run == phase and at.step else (u0, opt.init(u0))  # noqa: E731
    # the nominal design: Adam on the mean metric over the training samples
    if at.run == 0:
        u, state = resumed(0)
        for i in range(at.step, total):
            j, g = nominal.loss_and_grad(u, train)
            u, state = step(u, state, g)
            keeper.save(0, i + 1, u, state)
        keeper.save(1, 0, u_nominal=np.asarray(u).tolist())
    r0 = at.step // spec.steps if at.run == 1 else 0  # the round it resumes in: its case may be found
    u_nominal, cases, found = _robust_record(keeper, w, len(spec.params), (r0, min(r0 + 1, spec.worst_rounds)))
    # the robust design: a growing set of worst cases
    rows = at.rows
    u, state = resumed(1)
    s = keys = None
    for i in range(at.step if at.run == 1 else 0, total):
        r, k = divmod(i, spec.steps)
        if k == 0 and len(cases) == r:
            best = search(u, w.seed + r)
            cases.append(best)
            found.append({"design": xs(u), "worst": best["objective"], "values": {b.key: best[b.key] for b in w.boxes}})
            say(f"robust round {r + 1}/{spec.worst_rounds}: worst {metric} {best['objective']:.4g} at "
                + " ".join(f"{kk} = {v:.4g}" for kk, v in xs(u).items()))
            keeper.save(1, i, *((u, state) if i else ()), cases=cases, found=found)
        if s is None or k == 0:
            pad = cases + [cases[0]] * (spec.worst_rounds - len(cases))
            s = jnp.asarray([[prob.spec.boxes[b].coordinate(c[box.key]) for b, box in enumerate(w.boxes)] for c in pad])
            keys = prob.keys([c["noise_seed"] for c in pad])
        j, g = vg(u, s, keys)
        rows.append({"run": 0, "step": i, **xs(u), "train_objective": float(j), "validation_objective": math.nan,
                     "validation_rms_error": math.nan, "validation_chatter_tv": math.nan})
        u, state = step(u, state, g)
        keeper.save(1, i + 1, u, state)
    tune_s = keeper.seconds()
    designs = {}
    for name, uu in (("robust", u), ("nominal", u_nominal)):
        held = search(uu, w.seed + HELD_OUT)
        mv = {n: np.asarray(v) for n, v in nominal.metrics(uu, val).items()}
        designs[name] = {"params": xs(uu), "typical": float(np.mean(mv[metric])),
                         "typical_sem": float(np.std(mv[metric], ddof=1) / math.sqrt(len(val))),
                         "worst": held["objective"], "worst_values": {b.key: held[b.key] for b in w.boxes},
                         "validation": {n: float(np.mean(mv[n])) for n in FLOAT_METRICS}}
        say(f"{name} design: typical {metric} {designs[name]['typical']:.4g}, held-out worst {held['objective']:.4g}")
    runs = [{"start": {p.key: p.starts[0] for p in spec.params}, "tuned": d["params"],
             "validation": d["validation"] | {"objective": d["typical"], "objective_sem": d["typical_sem"]}}
            for d in designs.values()]
    res = dict(tuned=designs["robust"]["params"], best_run=0, runs=runs, objective="worst", chatter_weight=0.0,
               chatter_limit=None, penalty=spec.penalty, train=spec.train, validate=spec.validate, steps=total,
               learning_rate=spec.learning_rate, optimiser=OPTIMISERS["adam"], tune_seconds=tune_s,
               simulation_steps=exp.n_steps,
               params={p.key: dict(bounds=[p.lo, p.hi], scale="log" if p.log else "linear") for p in spec.params},
               robust={"metric": metric, "rounds": found, "held_out_seed": w.seed + HELD_OUT, "designs": designs,
                       "budget": w.budget, "starts": w.starts, "method": w.method})
    return res, rows


def _robust_record(keeper, w: WorstSpec, n: int, found_so_far: tuple[int, int]) -> tuple:
    """(the nominal design's u, the worst cases found, their records) of a robust tuning's progress,
    checked against `n` parameters and between found_so_far[0] and [1] cases (a folder is untrusted:
    a damaged record is refused, not half used)."""
    x = keeper.pr.extra
    cases, found = x.get("cases", []), x.get("found", [])
    number = lambda v: isinstance(v, (int, float)) and not isinstance(v, bool)  # noqa: E731
    ok = isinstance(x.get("u_nominal"), list) and len(x["u_nominal"]) == n and all(map(number, x["u_nominal"]))
    ok = (ok and isinstance(cases, list) and isinstance(found, list) and len(found) == len(cases)
          and found_so_far[0] <= len(cases) <= found_so_far[1])
    ok = ok and all(isinstance(c, dict) and isinstance(c.get("noise_seed"), int) and number(c.get("objective"))
                    and all(number(c.get(b.key)) for b in w.boxes) for c in cases)
    if not ok:
        raise tune_state.damaged(keeper.folder, "its robust tuning's record (the nominal design, the worst cases) "
                                 "is not one this tuning writes")
    return jnp.asarray(x["u_nominal"], float), list(cases), list(found)


def _map(obj: Objective, spec: TuneSpec, val) -> dict:
    """The validation objective on a map × map grid of the first two parameters (the others at
    their best run's values are not needed: they stay at the grid's start values), and its best."""
    p1, p2 = spec.params[:2]
    n = spec.map
    axes = [np.geomspace(p.lo, p.hi, n) if p.log else np.linspace(p.lo, p.hi, n) for p in (p1, p2)]
    # grid values strictly inside the bounds (the scaled coordinate is open): nudge the ends inwards
    axes = [np.clip(a, p.lo * (1 + 1e-9) + 1e-300, p.hi * (1 - 1e-9)) for a, p in zip(axes, (p1, p2))]
    rest = [p.to_u(p.starts[0]) for p in spec.params[2:]]
    t0 = time.perf_counter()
    J = np.full((n, n), np.nan)
    rms = np.full((n, n), np.nan)
    for a, x1 in enumerate(axes[0]):
        for b, x2 in enumerate(axes[1]):
            u = jnp.asarray([p1.to_u(x1), p2.to_u(x2), *rest])
            m = {k: np.asarray(v) for k, v in obj.metrics(u, val).items()}
            J[a, b], rms[a, b] = float(obj.value(m)), float(np.mean(m["rms_error"]))
    map_s = time.perf_counter() - t0
    a, b = np.unravel_index(np.nanargmin(J), J.shape)
    return dict(axes=axes, J=J, rms=rms, summary={
        "size": n, p1.key: float(axes[0][a]), p2.key: float(axes[1][b]), "validation_objective": float(J[a, b]),
        "validation_rms_error": float(rms[a, b]), "seconds": map_s, "simulations": int(n * n * len(val))})


def _write(out: Path, cfg: Config, res: dict, path: pd.DataFrame, finish, warnings, work: Path,
           staging: Path | None) -> None:
    """The tune's files: into `work` (its staging folder, or `out` itself when the tuning was written
    there as it went), then `finish(folder)` and the staging folder moved into place."""
    try:
        # run_seconds: the descent and the map without their compilation (which JAX does on first calls)
        busy = res["tune_seconds"] + (res["map"]["seconds"] if "map" in res else 0.0)
        results.write_json(work / "meta.json", results.meta(
            cfg, dtype="float64", kind="tune", scheme=cfg.solver.scheme, steps=res["simulation_steps"],
            compile_seconds=res["compile_seconds"], run_seconds=max(busy - res["compile_seconds"], 0.0),
            warnings=list(warnings or [])))
        results.write_json(work / "tune.json", res)
        results.write_parquet(work / "tune.parquet", path)
        if staging is not None:
            results.publish(staging, out, "tune", finish)
        else:
            if finish is not None:
                finish(out)
            results.claim(out, "tune", [p.name for p in out.iterdir() if p.is_file()])
    except BaseException:  # the old folder stays as it was, and no half-written staging folder is left
        _drop(staging)
        raise
