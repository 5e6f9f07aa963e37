"""The `[sweep]` table of a study file: grid and random dimensions over per-sample config keys.

    [sweep]
    n_per_point = 64            # random draws per grid point (default 1)
    chunk_size  = 512           # samples per compiled batch (optional; --chunk-size wins)
    dtype       = "float64"     # or "float32" (optional; --dtype wins)
    chatter_limit = 50.0        # [1/s] best-setting table of the report (default: the grid median)
    convergence = { fraction = 0.05 }   # rerun 5 % of each grid point's samples at dt/2 and dt/4
                                # (optional: tolerance = 0.1, seed); smojax/study/sweep_convergence.py

    [sweep.grid]                # the cartesian product; the first dimension varies slowest
    "observer.delta3" = { logspace = [1e-3, 0.3, 8] }   # 8 values from 1e-3 to 0.3, log-spaced
    "observer.rho1"   = { linspace = [2.0, 40.0, 8] }
    "noise.amplitude" = [0.0, 0.01, 0.02]               # a plain list (or { values = [...] })

    [sweep.random]              # drawn independently for every sample
    "disturbance.amplitude"      = { uniform = [0.5, 1.5], relative = true }  # scales the whole array
    "disturbance.phase[0,1]"     = { uniform = [0.0, 6.283185307179586] }     # one element
    "system.physical.c"          = { normal = [1.0, 0.05], relative = true }  # plant mismatch
    "observer.rho2"              = { log_uniform = [5.0, 20.0] }
    "fault.t0"                   = { choice = [1.0, 2.0, 3.0] }

Keys are the config's dotted paths (quote them in TOML, or write them as nested tables). A key
names a per-sample leaf of the simulation's params (`experiment.PARAM_PATHS`, plus
`system.physical.<name>`: the plant runs with it, the observer keeps the nominal model). An array
key (`disturbance.*`, `plant.x0`, `observer.xhat0`) without an index sets every element to the one
drawn number (or, with `relative = true`, scales the array by it); `key[i]` / `key[i,j]` sets one
element. `relative = true`: the value is nominal × drawn factor, and the factor is what the
samples table records. Keys that change the compiled program (kinds, scheme, gains, t_final,
metrics window) are static and rejected: run one study per value.

Reproducibility: sample i of a study is grid point i // n_per_point, draw i % n_per_point. The
draw of dimension K for sample i comes from fold_in(fold_in(sample_key(seed, i), DRAW_TAG),
crc32(K)): a function of (seed, i, K) only, never of chunking or devices, and adding a dimension
leaves the other dimensions' draws unchanged. The noise key of sample i is sample_key(seed, i).
With `scenarios = S` (set by a law comparison, smojax/study/compare.py) sample i takes the draws and the
noise of sample i mod S, so that grid points placed before the others see identical scenarios.
"""
from __future__ import annotations

import dataclasses
import difflib
import math
import re
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from smojax.config import SCHEMA, Config, ConfigError, rule_text
from smojax.config.convergence import ConvergenceSpec, parse as parse_convergence
from smojax.config.statistics import Statistics, parse as parse_statistics
from smojax.registry import check_keys
from smojax.config.experiment import PARAM_PATHS, sample_key

GRID_KINDS = ("values", "linspace", "logspace")
RANDOM_KINDS = ("uniform", "log_uniform", "normal", "choice")
SWEEP_KEYS = ("n_per_point", "chunk_size", "dtype", "chatter_limit", "scenarios", "grid", "random", "compare",
              "variant", "law", "reference", "convergence", "confidence", "limits", "target_halfwidth",
              "sensitivity")
# chatter_limit: read by the report; compare, variant (law), reference: smojax/study/compare.py;
# convergence: smojax/study/sweep_convergence.py; confidence, limits, target_halfwidth, sensitivity:
# smojax/config/statistics.py
DRAW_TAG = 0xFFFFFFFF  # fold_in tag of the draws; the noise uses fold_in(key, step) with step < 2³²−1
_ELEMENT = re.compile(r"^(?P<base>[A-Za-z0-9_.]+)\[(?P<idx>\s*\d+\s*(,\s*\d+\s*)*)\]$")


def grid_table(values: Mapping[str, Sequence[float]]) -> dict[str, np.ndarray]:
    """{key: value at each grid point} of the cartesian product of `values` ({key: grid values}, as
    meta.json's `grid` records them), grid points in order, first dimension slowest: the table
    `Study.grid_table()` gives."""
    vals = [np.asarray(v, np.float64) for v in values.values()]
    shape = tuple(len(v) for v in vals)
    idx = np.unravel_index(np.arange(int(np.prod(shape, dtype=int))), shape) if vals else ()
    return {k: v[i] for k, v, i in zip(values, vals, idx)}


@dataclass(frozen=True)
class Dim:
    """One study dimension. `path`: leaf in the params dict; `index`: element or None (whole leaf)."""

    key: str
    path: tuple
    index: tuple | None
    dist: str                 # values | linspace | logspace | uniform | log_uniform | normal | choice
    args: tuple
    relative: bool
    nominal: np.ndarray       # the leaf's nominal value (float64)

    @property
    def is_grid(self) -> bool:
        return self.dist in GRID_KINDS

    @property
    def grid_values(self) -> np.ndarray:
        """The grid dimension's values (np.linspace / np.geomspace: logspace takes the end values)."""
        if self.dist == "values":
            return np.asarray(self.args, float)
        lo, hi, num = self.args
        return (np.linspace if self.dist == "linspace" else np.geomspace)(lo, hi, int(num))

    @property
    def scale(self) -> str:
        return {"values": "list", "linspace": "linear", "logspace": "log"}.get(self.dist, "random")

    def spec(self) -> dict:
        """The dimension as written (for meta.json and the saved config)."""
        out = {self.dist: list(self.args)}
        if self.relative:
            out["relative"] = True
        return out

    def leaf_range(self) -> tuple[float, float]:
        """Smallest and largest value the leaf can take (±∞ for a normal)."""
        if self.dist == "normal":
            return -math.inf, math.inf
        if self.dist == "uniform" or self.dist == "log_uniform":
            vals = np.asarray(self.args[:2], float)
        elif self.dist == "choice":
            vals = np.asarray(self.args, float)
        else:
            vals = self.grid_values
        if self.relative:
            nom = self.nominal if self.index is None else self.nominal[self.index]
            vals = np.outer(vals, np.ravel(nom))
        return float(np.min(vals)), float(np.max(vals))


@dataclass(frozen=True)
class Study:
    grid: tuple[Dim, ...]
    random: tuple[Dim, ...]
    n_per_point: int
    seed: int
    scenarios: int | None = None  # sample i draws as sample i mod scenarios (None: its own draws)
    # A sensitivity study's design (`study.sensitivity.design`): row j of every grid point's
    # n_per_point samples takes the random dimensions' values from row j (columns in `random`'s order),
    # and the rows of one Saltelli block (`block` of them) share their noise key. None: drawn.
    design: np.ndarray | None = dataclasses.field(default=None, compare=False, repr=False)
    block: int = 1

    @property
    def dims(self) -> tuple[Dim, ...]:
        return self.grid + self.random

    @property
    def grid_shape(self) -> tuple[int, ...]:
        return tuple(len(d.grid_values) for d in self.grid)

    @property
    def n_grid_points(self) -> int:
        return int(np.prod(self.grid_shape, dtype=int))

    @property
    def n_samples(self) -> int:
        return self.n_grid_points * self.n_per_point

    def grid_point(self, samples: np.ndarray) -> np.ndarray:
        return np.asarray(samples, np.int64) // self.n_per_point

    def grid_table(self) -> dict[str, np.ndarray]:
        """{key: value at each grid point}, grid points in order (first dimension slowest)."""
        return grid_table({d.key: d.grid_values for d in self.grid})

    def sample(self, i, base: dict) -> tuple[dict, dict]:
        """Traceable: (drawn number of every dimension {key: scalar}, params) of global sample i.

        `base` is one sample's params (jnp leaves); the varied leaves are replaced, the noise key is
        sample_key(seed, i), or sample_key(seed, i mod scenarios) when samples share scenarios. Pure JAX, so it runs inside the compiled chunk (`vmap` over i).
        """
        cols = {}
        rem, idx = i // self.n_per_point, []
        for size in reversed(self.grid_shape):  # np.unravel_index, in integer arithmetic
            idx.append(rem % size)
            rem = rem // size
        for d, j in zip(self.grid, reversed(idx)):
            cols[d.key] = jnp.asarray(d.grid_values, _real())[j]
        if self.design is not None:
            row = i % self.n_per_point
            key = sample_key(self.seed, i - row % self.block)  # a Saltelli block's rows share one noise
            for j, d in enumerate(self.random):
                cols[d.key] = jnp.asarray(self.design[:, j], _real())[row]
        else:
            key = sample_key(self.seed, i if self.scenarios is None else i % self.scenarios)
            draw_key = jax.random.fold_in(key, DRAW_TAG)
            for d in self.random:
                cols[d.key] = _draw(d.dist, _as_args(d.args), jax.random.fold_in(draw_key, zlib.crc32(d.key.encode())))
        params = set_values(self.dims, cols, base)
        params["key"] = key
        return cols, params

    def table(self, samples: np.ndarray, base: dict, batch: int = 4096, select=None) -> tuple[dict, dict]:
        """`sample` for many indices on the host, in fixed-size batches (one compile):
        ({key: (S,) float64}, params with a leading sample axis), as NumPy. `select(params)`, if given,
        is the part of the params returned: the program then computes only that part (the study's
        bounds, five leaves: 0.1 s of CPU instead of 1.0 s for the demo study, most of it compiling)."""
        samples = np.asarray(samples, np.int64)
        batch = max(1, min(batch, len(samples)))
        pick = select or (lambda params: params)

        def one(i, b):
            cols, params = self.sample(i, b)
            return cols, pick(params)

        fn = jax.jit(jax.vmap(one, in_axes=(0, None)))
        parts = []
        for s in range(0, len(samples), batch):
            idx = samples[s:s + batch]
            n = len(idx)
            idx = np.concatenate([idx, np.repeat(idx[-1:], batch - n)])
            parts.append(jax.tree.map(lambda a, n=n: np.asarray(a)[:n], fn(idx, base)))
        return jax.tree.map(lambda *a: np.concatenate(a), *parts)

    def leaf_max(self, path: tuple, default: float) -> float:
        """The largest value a per-sample leaf takes in the study (its config value if not varied)."""
        his = [d.leaf_range()[1] for d in self.dims if d.path == path]
        return max(his) if his else default

    def min_dt(self, base_dt: float) -> float:
        """The smallest step any sample takes (it sets the compiled number of steps)."""
        for d in self.dims:
            if d.path == ("dt",):
                return d.leaf_range()[0]
        return base_dt


def set_values(dims: Sequence[Dim], cols: Mapping, base: dict) -> dict:
    """Traceable: a copy of the params `base` with each dimension's leaf set from its number in
    `cols` ({key: scalar}, as `Study.sample` draws them): the value, or nominal × factor when the
    dimension is relative; a whole-array key sets (or scales) every element."""
    params = dict(base)
    for d in dims:
        old = jnp.asarray(get_path(params, d.path))
        leaf, x = old.astype(_real()), cols[d.key]
        if d.index is None:
            new = leaf * x if d.relative else jnp.full_like(leaf, x)
        else:
            new = leaf.at[d.index].set(leaf[d.index] * x if d.relative else x)
        params = set_path(params, d.path, new.astype(old.dtype))
    return params


def _as_args(args):
    return tuple(float(a) for a in args)


def _real():
    """float64, or float32 where a float32 study is traced with x64 off (`engine.ChunkRunner`)."""
    return jax.dtypes.canonicalize_dtype(jnp.float64)


def _draw(dist, args, k):
    """One draw of a random dimension from its own key (in the traced precision)."""
    f = _real()
    if dist == "uniform":
        return args[0] + (args[1] - args[0]) * jax.random.uniform(k, (), f)
    if dist == "log_uniform":
        lo, hi = math.log(args[0]), math.log(args[1])
        return jnp.exp(lo + (hi - lo) * jax.random.uniform(k, (), f))
    if dist == "normal":
        return args[0] + args[1] * jax.random.normal(k, (), f)
    return jnp.asarray(args, f)[jax.random.randint(k, (), 0, len(args))]


def get_path(tree, path: tuple):
    """The leaf at `path` of a params pytree (dicts and dataclasses such as `Design`)."""
    for p in path:
        tree = getattr(tree, p) if dataclasses.is_dataclass(tree) else tree[p]
    return tree


def set_path(tree, path: tuple, value):
    """A copy of `tree` with the leaf at `path` replaced; the other leaves are shared, not copied."""
    if not path:
        return value
    head, rest = path[0], path[1:]
    if dataclasses.is_dataclass(tree):
        return dataclasses.replace(tree, **{head: set_path(getattr(tree, head), rest, value)})
    return {**tree, head: set_path(tree[head], rest, value)}


def _get(tree, path):
    return np.asarray(get_path(tree, path), np.float64)


def _is_param_key(key: str) -> bool:
    m = _ELEMENT.match(key)
    name = m["base"] if m else key
    return name in PARAM_PATHS or (name.startswith("system.physical.") and name.count(".") == 2)


def _flatten(table: dict, prefix: str = "") -> dict:
    """Nested TOML tables → {"dotted.key": spec}. A table is a spec when its path names a per-sample
    key or it holds a distribution option; otherwise it is a namespace (`observer.rho1 = [...]`)."""
    out = {}
    for k, v in table.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict) and not _is_param_key(key) and not (set(v) & set(GRID_KINDS + RANDOM_KINDS)):
            if not v:
                raise ConfigError(f"sweep: '{key}' has no distribution; e.g. {{ uniform = [lo, hi] }}")
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


def _static_reason(base: str) -> str | None:
    section, _, name = base.partition(".")
    if base == "seed":
        return "'seed' sets every draw of the study; it cannot vary per sample"
    if section in SCHEMA and section != "sweep" and name.split(".")[0] in SCHEMA[section]:
        return (f"'{base}' is static: it changes the compiled simulation (kinds, scheme, gains, horizon, "
                f"metrics window), so it cannot vary per sample; run one study per value "
                f"(e.g. --set {base}=...)")
    return None


def _resolve_key(key: str, cfg: Config, base: dict) -> tuple[tuple, tuple | None, np.ndarray]:
    """Dotted key (optionally with [i,j]) → (params path, element index, nominal leaf value)."""
    m = _ELEMENT.match(key)
    name, index = (m["base"], tuple(int(i) for i in m["idx"].split(","))) if m else (key, None)
    if not m and ("[" in key or "]" in key):
        raise ConfigError(f"sweep: '{key}': write an element as key[i] or key[i,j], e.g. "
                          "'disturbance.amplitude[0,1]'")
    if name.startswith("system.physical."):
        phys = name.split(".", 2)[2]
        known = sorted(base["physical"])
        if not known:
            raise ConfigError(f"sweep: '{key}': system.kind = '{cfg.system.kind}' has no physical "
                              "parameters to perturb")
        if phys not in base["physical"]:
            near = difflib.get_close_matches(phys, known, n=1)
            hint = f"; did you mean 'system.physical.{near[0]}'?" if near else ""
            raise ConfigError(f"sweep: unknown physical parameter '{name}' for {cfg.system.kind}"
                              f"{hint} (known: {', '.join(known)})")
        path = ("physical", phys)
    elif name in PARAM_PATHS:
        path = PARAM_PATHS[name]
    else:
        why = _static_reason(name)
        if why:
            raise ConfigError(f"sweep: {why}")
        cands = sorted(PARAM_PATHS) + [f"system.physical.{k}" for k in sorted(base["physical"])]
        near = difflib.get_close_matches(name, cands, n=1, cutoff=0.5)
        hint = f"; did you mean '{near[0]}'?" if near else ""
        raise ConfigError(f"sweep: unknown key '{name}'{hint} (keys that can vary per sample: "
                          f"{', '.join(cands)})")
    nominal = _get(base, path)
    if index is not None:
        if len(index) != nominal.ndim or any(i >= s for i, s in zip(index, nominal.shape)):
            raise ConfigError(f"sweep: '{key}': index {list(index)} is outside '{name}' of shape "
                              f"{list(nominal.shape)}")
    return path, index, nominal


def _number_list(key, what, v, n=None):
    if not isinstance(v, list) or not v or any(isinstance(x, bool) or not isinstance(x, (int, float)) for x in v):
        raise ConfigError(f"sweep: '{key}': {what} must be a non-empty list of numbers, got {v!r}")
    if n is not None and len(v) != n:
        raise ConfigError(f"sweep: '{key}': {what} takes {n} numbers, got {len(v)}")
    if not all(math.isfinite(x) for x in v):
        raise ConfigError(f"sweep: '{key}': {what} has non-finite numbers")
    return tuple(float(x) for x in v)


def _parse_dim(key: str, spec, section: str, cfg: Config, base: dict) -> Dim:
    path, index, nominal = _resolve_key(key, cfg, base)  # an unknown or static key is the first error
    if isinstance(spec, list):
        spec = {"values": spec}
    if not isinstance(spec, dict):
        raise ConfigError(f"sweep.{section}: '{key}' must be a list or a table such as "
                          f"{{ {'linspace = [lo, hi, n]' if section == 'grid' else 'uniform = [lo, hi]'} }}, "
                          f"got {spec!r}")
    allowed = GRID_KINDS if section == "grid" else RANDOM_KINDS
    other = RANDOM_KINDS if section == "grid" else GRID_KINDS
    kinds = [k for k in spec if k in allowed]
    misplaced = [k for k in spec if k in other]
    if misplaced:
        raise ConfigError(f"sweep: '{key}': {misplaced[0]} belongs in [sweep.{'random' if section == 'grid' else 'grid'}]"
                          f", not [sweep.{section}]")
    for k in spec:
        if k not in allowed and k != "relative":
            near = difflib.get_close_matches(k, list(allowed) + ["relative"], n=1)
            raise ConfigError(f"sweep.{section}: '{key}': unknown option '{k}'"
                              + (f"; did you mean '{near[0]}'?" if near else f"; use one of {', '.join(allowed)}"))
    if len(kinds) != 1:
        raise ConfigError(f"sweep.{section}: '{key}' needs exactly one of {', '.join(allowed)}")
    dist = kinds[0]
    relative = spec.get("relative", False)
    if not isinstance(relative, bool):
        raise ConfigError(f"sweep: '{key}': relative must be true or false")
    raw = spec[dist]
    if dist in ("linspace", "logspace"):
        args = _number_list(key, dist + " [start, stop, num]", raw, 3)
        if args[2] < 1 or args[2] != int(args[2]):
            raise ConfigError(f"sweep: '{key}': {dist} num = {raw[2]} must be a positive integer")
        if dist == "logspace" and (args[0] <= 0 or args[1] <= 0):
            raise ConfigError(f"sweep: '{key}': logspace takes the end values (not exponents), both > 0; "
                              f"got {raw[:2]}")
    elif dist in ("uniform", "log_uniform", "normal"):
        args = _number_list(key, f"{dist} [{'mean, std' if dist == 'normal' else 'low, high'}]", raw, 2)
        if dist == "normal" and args[1] <= 0:
            raise ConfigError(f"sweep: '{key}': normal std = {args[1]} must be > 0")
        if dist != "normal" and not args[0] < args[1]:
            raise ConfigError(f"sweep: '{key}': {dist} needs low < high, got {list(args)}")
        if dist == "log_uniform" and args[0] <= 0:
            raise ConfigError(f"sweep: '{key}': log_uniform needs low > 0, got {list(args)}")
    else:
        args = _number_list(key, dist, raw)
    dim = Dim(key=key, path=path, index=index, dist=dist, args=args, relative=relative, nominal=nominal)
    _check_range(dim, cfg)
    return dim


def _check_range(d: Dim, cfg: Config) -> None:
    """A dimension must keep its key inside the config's own rule (> 0, ≥ 0) for every sample."""
    name = _ELEMENT.match(d.key)["base"] if _ELEMENT.match(d.key) else d.key
    section, _, k = name.partition(".")
    rule = SCHEMA.get(section, {}).get(k, (None, None, None))[2]
    if not callable(rule):
        return
    lo, hi = d.leaf_range()
    if not (rule(lo) and rule(hi)):
        what = rule_text(rule)
        if d.dist == "normal":
            raise ConfigError(f"sweep: '{d.key}' must stay {what}, which a normal distribution cannot "
                              "promise; use uniform or log_uniform (relative = true for a ± percentage)")
        raise ConfigError(f"sweep: '{d.key}' = {d.spec()} reaches {lo:g}; '{name}' must be {what}")
    if name == "solver.dt" and hi >= cfg.solver.t_final:
        raise ConfigError(f"sweep: '{d.key}' reaches dt = {hi:g} ≥ solver.t_final = {cfg.solver.t_final}")
    if name.startswith("noise.") and cfg.noise.kind == "none":
        raise ConfigError(f"sweep: '{d.key}' varies the noise but noise.kind = 'none'; set noise.kind to "
                          "'uniform' or 'gaussian'")


def parse_study(cfg: Config, base: dict, sweep: Mapping | None = None) -> Study:
    """Validate the [sweep] table (`sweep`, default the config's) against the experiment's params
    (`base` = Experiment.base_params())."""
    sw = cfg.sweep if sweep is None else sweep
    if not sw:
        raise ConfigError("no [sweep] section: add [sweep.grid] and/or [sweep.random] dimensions "
                          "(see smojax/config/study.py), or use `smojax run` for a single scenario")
    check_keys(sw, SWEEP_KEYS, "sweep")
    lim = sw.get("chatter_limit")
    if lim is not None and (isinstance(lim, bool) or not isinstance(lim, (int, float)) or not lim > 0):
        raise ConfigError(f"'sweep.chatter_limit' = {lim!r} must be a positive number [1/s] (the report's "
                          "limit on median chatter_tv for the best-setting table)")
    n = sw.get("n_per_point", 1)
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ConfigError(f"'sweep.n_per_point' = {n!r} must be a positive integer")
    for sec in ("grid", "random"):
        if not isinstance(sw.get(sec, {}), dict):
            raise ConfigError(f"'sweep.{sec}' must be a table ([sweep.{sec}])")
    grid = tuple(_parse_dim(k, v, "grid", cfg, base) for k, v in _flatten(sw.get("grid", {})).items())
    rand = tuple(_parse_dim(k, v, "random", cfg, base) for k, v in _flatten(sw.get("random", {})).items())
    if not grid and not rand:
        raise ConfigError("[sweep] has no dimensions: add [sweep.grid] and/or [sweep.random]")
    if not rand and n > 1:
        raise ConfigError(f"sweep.n_per_point = {n} but [sweep.random] is empty: every draw would be the "
                          "same sample (the noise key differs, so give it a random dimension or set 1)")
    seen: dict[tuple, list[Dim]] = {}
    for d in grid + rand:
        seen.setdefault(d.path, []).append(d)
    for path, ds in seen.items():
        keys = [d.key for d in ds]
        if len(set(keys)) < len(keys):
            raise ConfigError(f"sweep: '{keys[0]}' is both a grid and a random dimension")
        if len(ds) > 1 and any(d.index is None for d in ds):
            raise ConfigError(f"sweep: {', '.join(repr(k) for k in keys)} set the same parameter twice; "
                              "vary the whole array or its elements, not both")
        idx = [d.index for d in ds]
        if len(set(idx)) < len(idx):
            raise ConfigError(f"sweep: {', '.join(repr(k) for k in keys)} set the same element twice")
    study = Study(grid=grid, random=rand, n_per_point=n, seed=cfg.seed, scenarios=sw.get("scenarios"))
    sc = study.scenarios
    if sc is not None and (isinstance(sc, bool) or not isinstance(sc, int) or sc < 1 or study.n_samples % sc):
        raise ConfigError(f"'sweep.scenarios' = {sc!r} must be a positive integer that divides the study's "
                          f"{study.n_samples} samples (samples i and i + scenarios share their random draws)")
    return study


DEFAULT_CHUNK = 512
DTYPES = ("float64", "float32")


@dataclass(frozen=True)
class Layout:
    """What [sweep] says besides its dimensions, as given (None: not given): samples per grid point,
    samples per compiled batch, dtype, the report's chatter limit, the table's keys (those a saved
    config records again), its statistics (confidence, limits, …) and its convergence reruns."""

    n_per_point: int | None
    chunk_size: int | None
    dtype: str | None
    chatter_limit: float | None
    keys: tuple
    statistics: Statistics
    convergence: ConvergenceSpec | None


def check_chunk(name: str, v):
    if isinstance(v, bool) or not isinstance(v, int) or v < 1:
        raise ConfigError(f"'{name}' = {v!r} must be a positive integer")
    return v


def check_dtype(name: str, v):
    if v not in DTYPES:
        raise ConfigError(f"'{name}' = {v!r} is not one of {', '.join(DTYPES)}")
    return v


def parse_layout(cfg: Config) -> Layout:
    """The [sweep] table's n_per_point, chunk_size, dtype and chatter_limit, each checked where given
    (`parse_study` checks n_per_point and chatter_limit with the dimensions), its statistics
    (`config.statistics`) and its convergence table (`config.convergence`)."""
    sw = cfg.sweep or {}
    stats = parse_statistics(sw, cfg.seed)
    cs, dt = sw.get("chunk_size"), sw.get("dtype")
    return Layout(n_per_point=sw.get("n_per_point"), chunk_size=None if cs is None else check_chunk("sweep.chunk_size", cs),
                  dtype=None if dt is None else check_dtype("sweep.dtype", dt), chatter_limit=sw.get("chatter_limit"),
                  keys=tuple(sw), statistics=stats, convergence=parse_convergence(sw, cfg.seed))

