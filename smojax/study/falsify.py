"""The search for the worst case inside an uncertainty box: by gradient, by CMA-ES, by random draws.

Every search moves the unit coordinates s ∈ [0, 1]^d of the `[worst]` boxes (smojax/config/worst.py)
and evaluates a whole batch of points at once (`Problem`: the simulation vmapped over the points).
The objective is Σ weight × metric of the simulated run; a diverged run counts as worse than any.

- **Gradient ascent** (`gradient_search`): Adam (optax) on the objective, differentiated through the
  whole checkpointed scan, every start of a round moving at once, each step projected back onto the
  box (`optax.projections.projection_box`). Each round first screens `screen` × its share of the
  budget in uniform draws (with their own noise sequences) and starts the ascent from the worst
  `starts` of them: at least as bad as a random search of that size, then improved by gradient. Projection rather than a sigmoid/tanh reparametrisation:
  worst cases sit on the bounds (the largest amplitude, the largest mismatch), where a sigmoid's
  gradient vanishes and the ascent could only approach them; the projected step reaches them
  exactly. Round 0 starts at the nominal point and at uniform draws; each restart is a fresh round
  of uniform draws. The budget is counted in forward simulations: a gradient batch costs
  starts × c, c the median ratio of a gradient batch's measured time to a forward batch's over
  three interleaved pairs (their simulations charged too), and a round takes as many steps as its
  share of the budget leaves room for beside its final forward evaluation, Adam's rate decaying
  (cosine) to 1/20 over them.
- **CMA-ES** (`cma_search`), the derivative-free fallback for a law or scheme without a usable
  gradient (a discontinuous injection, a quantised sensor) and for discrete keys (`choice`): the
  `cma` package, N. Hansen's reference implementation of the covariance-matrix-adaptation evolution
  strategy, maintained since 2008, with bound handling built in. It is chosen over a plain
  evolution strategy or dual annealing because it adapts the search's shape to the objective's
  (the coupled phases and amplitudes of a disturbance), needs no gradient, and asks for a whole
  population at once, which is one vectorised batch here. A discrete coordinate is rounded to its
  nearest value.
- **Random search** (`random_search`): uniform draws in the unit box, the falsification baseline
  (PSY-TaLiRo's "uniform random"), in batches of `starts`.

The noise sequence is a draw, not a coordinate: every start (every CMA-ES round) simulates its own
sequence, `noise_seed(tag, seed, i)`, so restarts search over sequences while its amplitude, a
key, is searched continuously. A point is reproduced by `smojax run` with `seed` = its noise seed.
"""
from __future__ import annotations

import math
import time
import zlib
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from smojax.config.experiment import Experiment, sample_key
from smojax.config.study import set_values
from smojax.config.worst import SEARCHED_METRICS, WorstSpec


CALIBRATION = 3  # forward/gradient pairs timed for the gradient's cost (charged to the search's budget)


def noise_seed(tag: str, seed: int, i: int) -> int:
    """The config seed whose sample 0 draws the noise sequence of point i of a search."""
    return zlib.crc32(f"{tag}:{seed}:{i}".encode()) & 0x7FFFFFFF


@dataclass
class Search:
    """One search's evaluated points (`rows`: method, round, start, step, simulations spent so far,
    noise_seed, the searched keys' numbers, objective, metrics), its cost in simulations and seconds,
    and (gradient) what a gradient evaluation was worth in forward simulations (median)."""
    method: str
    rows: list = field(default_factory=list)
    simulations: float = 0.0
    seconds: float = 0.0
    gradient_cost: float | None = None

    def best(self) -> dict:
        """The worst case found: the row of the largest objective (a diverged one before any)."""
        return max(self.rows, key=lambda r: math.inf if math.isnan(r["objective"]) else r["objective"])


def _rank(j: np.ndarray) -> np.ndarray:
    return np.where(np.isnan(j), np.inf, j)


class Problem:
    """The batch objective of the unit coordinates: `forward(s, keys)` → (J, metrics) and
    `gradient(s, keys)` → ((J, metrics), dJ/ds), each over a batch of points, compiled once. `base`,
    the params of the design searched, is an argument of the compiled programs: a robust tuning
    changes it without compiling again."""

    def __init__(self, exp: Experiment, spec: WorstSpec):
        self.spec, self.base = spec, exp.base_params()
        dims = [b.dim for b in spec.boxes]
        sim = exp.simulator(checkpoint=True, varied={d.path for d in dims})  # a varied Ts or dt: the flat scan

        def one(s, key, base):
            p = set_values(dims, {b.key: b.value(s[i]) for i, b in enumerate(spec.boxes)}, base)
            m = sim(dict(p, key=key))[0]
            return sum(w * m[k] for k, w in spec.weights), {k: m[k] for k in SEARCHED_METRICS}

        self._fns = {"forward": jax.vmap(one, in_axes=(0, 0, None)),
                     "gradient": jax.vmap(jax.value_and_grad(one, has_aux=True), in_axes=(0, 0, None))}
        self._compiled: dict = {}
        self.nominal_s = np.array([b.coordinate(b.nominal) for b in spec.boxes])
        self.one = one

    def _call(self, name, s, keys):
        """A batch of `starts` points through the function compiled ahead for that shape, so that no
        timed call includes its compilation."""
        if name not in self._compiled:
            self._compiled[name] = jax.jit(self._fns[name]).lower(s, keys, self.base).compile()
        return self._compiled[name](s, keys, self.base)

    def forward(self, s, keys):
        return self._call("forward", jnp.asarray(s, float), keys)

    def gradient(self, s, keys):
        return self._call("gradient", jnp.asarray(s, float), keys)

    def gradient_cost(self, s, keys) -> float:
        """What one gradient batch is worth in forward batches: the median ratio of their measured
        times over `CALIBRATION` interleaved pairs (interleaved, so that a machine's changing load
        falls on both), at least 1."""
        ratios = []
        for _ in range(CALIBRATION):
            t_f = _timed(self.forward, s, keys)[1]
            ratios.append(_timed(self.gradient, s, keys)[1] / t_f)
        return max(float(np.median(ratios)), 1.0)

    def compile(self, gradient: bool) -> None:
        S, d = self.spec.starts, len(self.spec.boxes)
        s, keys = jnp.zeros((S, d)), self.keys([0] * S)
        for name in ("forward", "gradient") if gradient else ("forward",):
            self._call(name, s, keys)

    def keys(self, seeds) -> jnp.ndarray:
        return jax.vmap(lambda n: sample_key(n, 0))(jnp.asarray(seeds))

    def values(self, s: np.ndarray) -> dict:
        """{key: (N,) numbers} at the unit coordinates s (N, d)."""
        return {b.key: np.asarray(b.value(jnp.asarray(s[:, i])), float) for i, b in enumerate(self.spec.boxes)}

    def record(self, search: Search, s, seeds, J, m, **where) -> None:
        vals, J = self.values(np.asarray(s)), np.asarray(J, float)
        m = {k: np.asarray(v, float) for k, v in m.items()}
        for j in range(len(J)):
            search.rows.append(dict(method=search.method, **{k: int(v[j] if np.ndim(v) else v) for k, v in where.items()},
                                    simulations=search.simulations, noise_seed=int(seeds[j]),
                                    **{k: float(v[j]) for k, v in vals.items()}, objective=float(J[j]),
                                    **{k: float(v[j]) for k, v in m.items()}))


def _timed(fn, *args):
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    return out, time.perf_counter() - t0


def gradient_search(prob: Problem, progress=None) -> Search:
    """Projected Adam ascent from `starts` points at once, `restarts` fresh rounds (see the module)."""
    import optax

    spec, S = prob.spec, prob.spec.starts
    d = len(spec.boxes)
    rng = np.random.default_rng([spec.seed, 0])
    mask = jnp.asarray([b.choices is None for b in spec.boxes], float)  # a discrete key is drawn, not moved

    def ascent(n):
        """Adam over n steps, its rate decaying (cosine) to 1/20 so that the last steps settle."""
        opt = optax.adam(optax.cosine_decay_schedule(spec.learning_rate, max(n, 1), alpha=0.05))

        @jax.jit
        def update(s, state, g):
            upd, state = opt.update(-jnp.nan_to_num(g) * mask, state, s)  # ascent; a diverged start stops
            return optax.projections.projection_box(optax.apply_updates(s, upd), 0.0, 1.0), state
        return opt, update

    search = Search("gradient")
    share = spec.budget / spec.rounds
    t0 = time.perf_counter()
    cost = None
    drawn = 0  # points drawn so far (each its own noise sequence)
    for r in range(spec.rounds):
        start = search.simulations
        s, seeds = [], []  # the round's pool: the screening draws (round 0: the nominal case first)
        for b in range(max(1, int(spec.screen * share) // S)):
            sb = rng.uniform(size=(S, d))
            if r == 0 and b == 0:
                sb[0] = prob.nominal_s
            sd = [noise_seed("gradient", spec.seed, drawn + j) for j in range(S)]
            drawn += S
            if spec.screen > 0:
                J, m = prob.forward(jnp.asarray(sb), prob.keys(sd))
                search.simulations += S
                prob.record(search, sb, sd, J, m, round=r, start=np.arange(b * S, (b + 1) * S), step=-1)
            s.append(sb)
            seeds += sd
        s = np.concatenate(s)
        if spec.screen > 0:  # the ascent starts from the pool's worst `starts` points
            pool = [x for x in search.rows if x["round"] == r and x["step"] == -1]
            top = np.argsort(-_rank(np.array([x["objective"] for x in pool])), kind="stable")[:S]
            s, seeds = s[top], [seeds[i] for i in top]
        s = jnp.asarray(s)
        keys = prob.keys(seeds)
        if cost is None:
            cost = prob.gradient_cost(s, keys)
            search.simulations += CALIBRATION * S * (1 + cost)
        n = max(0, math.floor((share - (search.simulations - start) - S) / (S * cost)))
        opt, update = ascent(n)
        state = opt.init(s)
        for step in range(n):
            (J, m), g = prob.gradient(s, keys)
            search.simulations += S * cost
            prob.record(search, s, seeds, J, m, round=r, start=np.arange(S), step=step)
            s, state = update(s, state, g)
        J, m = prob.forward(s, keys)
        search.simulations += S
        prob.record(search, s, seeds, J, m, round=r, start=np.arange(S), step=n)
        if progress:
            progress(f"gradient round {r + 1}/{spec.rounds}: {n} steps, worst objective so far "
                     f"{search.best()['objective']:.4g} ({search.simulations:.0f} simulations)")
    search.seconds = time.perf_counter() - t0
    search.gradient_cost = cost
    return search


def cma_search(prob: Problem, progress=None) -> Search:
    """CMA-ES (the `cma` package), population = starts, one noise sequence per round; round 0 starts
    at the nominal point, each restart at a uniform draw."""
    import cma

    spec, S = prob.spec, prob.spec.starts
    d = len(spec.boxes)
    rng = np.random.default_rng([spec.seed, 2])
    pad = max(0, 2 - d)  # cma needs two coordinates: a one-key search carries an unused one
    search = Search("cma")
    share = spec.budget / spec.rounds
    t0 = time.perf_counter()
    for r in range(spec.rounds):
        x0 = np.concatenate([prob.nominal_s if r == 0 else rng.uniform(size=d), np.full(pad, 0.5)])
        es = cma.CMAEvolutionStrategy(x0, 0.3, {"bounds": [0.0, 1.0], "popsize": S, "verbose": -9,
                                                "seed": int(noise_seed("cma-es", spec.seed, r)) or 1})
        seeds = [noise_seed("cma", spec.seed, r)] * S
        keys = prob.keys(seeds)
        start, step = search.simulations, 0
        while search.simulations - start + S <= share:
            X = np.clip(np.asarray(es.ask()), 0.0, 1.0)
            J, m = prob.forward(jnp.asarray(X[:, :d]), keys)
            search.simulations += S
            prob.record(search, X[:, :d], seeds, J, m, round=r, start=np.arange(S), step=step)
            J = np.asarray(J, float)
            es.tell(list(X), list(-np.where(np.isnan(J), 1e30, J)))  # cma minimises; diverged: the worst
            step += 1
        if progress:
            progress(f"cma round {r + 1}/{spec.rounds}: {step} generations, worst objective so far "
                     f"{search.best()['objective']:.4g}")
    search.seconds = time.perf_counter() - t0
    return search


def random_search(prob: Problem, budget: int | None = None) -> Search:
    """`budget` (default the spec's) uniform draws in the box, evaluated `starts` at a time."""
    spec, S = prob.spec, prob.spec.starts
    budget = spec.budget if budget is None else budget
    rng = np.random.default_rng([spec.seed, 1])
    search = Search("random")
    t0 = time.perf_counter()
    for b in range(-(-budget // S)):
        s = rng.uniform(size=(S, len(spec.boxes)))
        seeds = [noise_seed("random", spec.seed, b * S + j) for j in range(S)]
        J, m = prob.forward(jnp.asarray(s), prob.keys(seeds))
        n = min(S, budget - b * S)
        search.simulations += n
        prob.record(search, s[:n], seeds[:n], np.asarray(J)[:n], {k: np.asarray(v)[:n] for k, v in m.items()},
                    round=0, start=b * S + np.arange(n), step=0)
    search.seconds = time.perf_counter() - t0
    return search


SEARCHES = {"gradient": gradient_search, "cma": cma_search}
