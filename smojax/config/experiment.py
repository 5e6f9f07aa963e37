"""From a validated config to the objects of a simulation: Plant, Decoupled, Design, params.

`Experiment` is the design-time half (NumPy, once); `simulator()` gives the run-time half (JAX).
`PARAM_PATHS` says which config keys are per-sample array leaves of the params dict, i.e. which
keys a study may vary per sample without recompiling: those written here, and the parameters the
registered injection laws declare (`observer.<name>` → params["design"].law_params[name]).
"""
from __future__ import annotations

from collections.abc import Mapping
import dataclasses
from dataclasses import dataclass
from functools import cached_property

import jax
import jax.numpy as jnp
import numpy as np

from smojax.config import Config, ConfigError
from smojax.model.decoupling import Decoupled, FamilySearch, decouple, search
from smojax.dynamics.injection import INJECTIONS, declared_params
from smojax.dynamics.observer import Design, check_shapes
from smojax.model.plants import PLANTS
from smojax.dynamics.signals import FAULT_DEFAULTS
from smojax.dynamics.metrics import MetricSpec
from smojax.dynamics.sampled import DISCRETISATIONS, implicit_discretisation
from smojax.dynamics.schemes import SCHEMES, stability_ratio, stability_warning
from smojax.dynamics.simulate import make_simulator
from smojax.dynamics.timegrid import GRIDS
from smojax.model import synthesis
from smojax.model.system import InputLaw, Plant

# config key -> path in the params dict (tuple). Vectors/matrices keep their shape per sample.
_PATHS = {
    "observer.rho1": ("design", "rho1"), "observer.rho2": ("design", "rho2"),
    "observer.delta3": ("design", "delta3"), "observer.delta4": ("design", "delta4"),
    "solver.dt": ("dt",),
    "plant.x0": ("x0",), "observer.xhat0": ("xhat0",),
    **{f"fault.{k}": ("fault", k) for k in FAULT_DEFAULTS},
    "disturbance.amplitude": ("disturbance", "amplitude"),
    "disturbance.frequency": ("disturbance", "frequency"),
    "disturbance.phase": ("disturbance", "phase"),
    "noise.amplitude": ("noise", "amplitude"),
    "noise.sample_period": ("noise", "sample_period"),
    "noise.bandwidth": ("noise", "bandwidth"),
    "observer.sample_period": ("sample_period",),
    "sensor.lsb": ("sensor", "lsb"), "sensor.bias": ("sensor", "bias"), "sensor.delay": ("sensor", "delay"),
}


class _ParamPaths(Mapping):
    """`_PATHS` and the registered laws' declared parameters, as they are when looked up (a law a
    plugin registers adds its own)."""

    def _all(self) -> dict:
        return {**_PATHS, **{f"observer.{k}": ("design", "law_params", k) for k, p in declared_params().items()
                             if p.per_sample}}

    def __getitem__(self, key):
        return self._all()[key]

    def __iter__(self):
        return iter(self._all())

    def __len__(self):
        return len(self._all())


PARAM_PATHS = _ParamPaths()


JUMP_RATIO = 0.5  # |λ|·dt above which a continuous observer smooths the measurement's jumps away


def fault_params(cfg: Config) -> dict:
    """The fault's numbers, every kind's (`signals.FAULT_DEFAULTS`), the config's where it gives them."""
    return {k: getattr(cfg.fault, k, v) for k, v in FAULT_DEFAULTS.items()}


def build_system(cfg: Config) -> Plant:
    """The config's plant (`plants.PLANTS[system.kind]`) with the `[input]` law as its u, unless the
    plant gives its own u(t, y, params)."""
    s, inp = cfg.system, cfg.input
    plant = PLANTS[s.kind].make(s)
    if plant.own_input:
        return plant
    law = InputLaw(amplitude=inp.amplitude, frequency=inp.frequency,
                   K=tuple(tuple(r) for r in inp.K) if inp.K is not None else ())
    m = plant.matrices()
    p, nb = m["C"].shape[0], m["B"].shape[1]
    if law.K and np.shape(law.K)[1] != p:
        raise ConfigError(f"input.K must have p = {p} columns (one per output), got {np.shape(law.K)}")
    if nb != 1:
        raise ConfigError(f"plant {plant.name!r} has {nb} inputs (B is {m['B'].shape}), but the [input] law "
                          "gives one; give the plant its own u(t, y, params)")
    return plant.replace(u=law)


def check_signals(cfg: Config, system: Plant) -> None:
    """Initial states and disturbance channels must fit the plant's n and q."""
    m = system.matrices()
    n, q = m["A"].shape[0], m["D"].shape[1]
    for key, given in (("plant.x0", cfg.plant.x0), ("observer.xhat0", cfg.observer.xhat0)):
        if len(given) != n:
            raise ConfigError(f"{key} must have n = {n} entries, got {len(given)}")
    if np.shape(cfg.disturbance.amplitude)[0] != q:
        raise ConfigError(f"disturbance.amplitude must have q = {q} row(s) (one per disturbance "
                          f"channel), got {np.shape(cfg.disturbance.amplitude)}")


def check_measurement(cfg: Config, system: Plant) -> None:
    """The sensor, the noise and a sampled observer's period must fit each other and the plant."""
    p = system.matrices()["C"].shape[0]
    noise, sensor, obs = cfg.noise, cfg.sensor, cfg.observer
    for k in ("lsb", "bias"):
        v = getattr(sensor, k)
        if np.ndim(v) == 1 and len(v) != p:
            raise ConfigError(f"sensor.{k} must be one number or p = {p} numbers (one per output), got {len(v)}")
    if sensor.delay > 0 and noise.sample_period <= 0:
        raise ConfigError(f"sensor.delay = {sensor.delay} counts sensor samples: set noise.sample_period > 0 "
                          "(the sensor's period)")
    if noise.kind == "coloured" and not (noise.sample_period > 0 and noise.bandwidth > 0):
        raise ConfigError("noise.kind = 'coloured' filters white noise drawn once per sensor sample: set "
                          "noise.sample_period > 0 and noise.bandwidth > 0 [Hz]")
    if obs.implementation == "sampled":
        Ts, dt = obs.sample_period, cfg.solver.dt
        ratio = Ts / dt
        if Ts <= 0 or ratio < 1 - 1e-9 or abs(ratio - round(ratio)) > 1e-6 * ratio:
            raise ConfigError(f"observer.implementation = 'sampled' needs observer.sample_period Ts, a whole "
                              f"multiple of solver.dt = {dt:g} (the plant is integrated with dt between the "
                              f"observer's samples), got Ts = {Ts:g}")
        DISCRETISATIONS[obs.discretisation].check(INJECTIONS[obs.injection])


def build_design(cfg: Config, gains: dict | None = None) -> Design:
    """The observer's Design from [observer]; `gains` (L1 L2 F1 F2) fill what the config leaves out."""
    o = dataclasses.asdict(cfg.observer)
    for k, v in (gains or {}).items():
        if o[k] is None:
            o[k] = v
    law = INJECTIONS[o["injection"]]
    missing = [k for k in law.requires if o[k] is None]
    if missing:
        per = " (one value per injection: [for w₁, for w₂])" if all(law.params[k].per_injection for k in missing) else ""
        raise ConfigError(f"observer.injection = '{law.name}' needs observer.{' and observer.'.join(missing)}"
                          f"{per}; `smojax design` states the conditions they must meet")
    own = {}
    for k, p in declared_params().items():  # every registered law's, so that a study may compare them
        v = np.asarray(p.fill() if o.get(k) is None else o[k], float)
        if p.per_injection and v.shape != (2,):
            raise ConfigError(f"observer.{k} = {o[k]} must be two numbers {p.rule}, one per injection [w₁, w₂]")
        own[k] = v
    return Design(L1=np.asarray(o["L1"]), L2=np.asarray(o["L2"]), F1=np.asarray(o["F1"]),
                  F2=np.asarray(o["F2"]), rho1=o["rho1"], rho2=o["rho2"], delta3=o["delta3"],
                  delta4=o["delta4"], injection=o["injection"], law_params=own)


@dataclass
class Experiment:
    """The objects of one experiment, built from its validated `Config` on first use. Where the
    design synthesizes gains, `cfg` becomes the config that records them (`design`)."""

    cfg: Config

    @cached_property
    def system(self) -> Plant:
        return build_system(self.cfg)

    @cached_property
    def family(self) -> FamilySearch:
        """The search of the family of decouplings (`decoupling.search`), the config's T, S among them."""
        s = self.cfg.system
        given = None if s.T is None else (s.T, s.S)
        return search(self.system, disturbance=self.cfg.disturbance.amplitude, given=given)

    @cached_property
    def decoupled(self) -> Decoupled:
        s = self.cfg.system
        return decouple(self.system, method=s.decoupling, T=s.T, S=s.S,
                        family=self.family if s.decoupling == "auto" and s.T is None else None)

    @property
    def synthesizes(self) -> bool:
        """Whether the config leaves L1, F1 or L2, F2 out, so that the design proposes them."""
        return any(getattr(self.cfg.observer, k) is None for k in ("L1", "F1", "L2", "F2"))

    @cached_property
    def proposal(self) -> synthesis.Proposal | None:
        """The gains smojax synthesizes where [observer] leaves them out (`synthesis.propose`):
        pole targets from [design] poles1/poles2 where given, P and F from the LMI (4.7)–(4.8)."""
        if not self.synthesizes:
            return None
        o, dz = self.cfg.observer, self.cfg.design
        return synthesis.propose(self.decoupled, poles1=dz.poles1, poles2=dz.poles2, alpha=dz.alpha,
                                 keep={k: getattr(o, k) for k in ("L1", "F1", "L2", "F2")})

    @cached_property
    def design(self) -> Design:
        """The observer's gains: the config's, or the proposal, which is then written into the
        resolved config (observer.L1 …, design.synthesized) so that config.toml records the design
        and a rerun of it uses the same gains."""
        prop = self.proposal
        d = build_design(self.cfg, None if prop is None else prop.gains)
        if prop is not None:
            self.cfg = self.cfg.with_values({**{f"observer.{k}": np.asarray(v).tolist() for k, v in prop.gains.items()
                                                if getattr(self.cfg.observer, k) is None},
                                             "design.synthesized": prop.how})
        check_shapes(d, self.decoupled)
        check_signals(self.cfg, self.system)
        check_measurement(self.cfg, self.system)
        self.plant_physical()
        self.grid  # a graded grid that cannot be built fails here
        return d

    @cached_property
    def grid(self):
        """The step grid (`timegrid`): uniform, or graded inside each sensor sample."""
        return GRIDS[self.cfg.solver.grid].build(self.cfg)

    def steps_for(self, dt: float) -> int:
        """The compiled number of steps for the smallest dt of a run or study."""
        return self.grid.n_steps(self.cfg.solver.t_final, dt)

    @property
    def n_steps(self) -> int:
        return self.steps_for(self.cfg.solver.dt)

    def record_every(self) -> int:
        rd = self.cfg.output.record_dt
        return max(1, int(round(rd / self.cfg.solver.dt))) if rd > 0 else 1

    def observer_stepping(self) -> tuple[tuple, float, float | None, str]:
        """How the observer steps: (params path of its step, factor to its largest step, the stability
        limit of |λ|·step of the boundary-layer mode (None: none), the name of what steps it). The
        plant's dt for the continuous observer (the largest step of its grid), Ts for a sampled one."""
        obs, sol = self.cfg.observer, self.cfg.solver
        if obs.implementation == "sampled":
            disc = DISCRETISATIONS[obs.discretisation]
            return ("sample_period",), 1.0, disc.stability_limit, f"sampled {disc.name}"
        law = INJECTIONS[obs.injection]
        return (("dt",), self.grid.largest_step(sol.dt) / sol.dt, SCHEMES[sol.scheme].stability_limit(law), sol.scheme)

    def warning(self) -> str | None:
        obs = self.cfg.observer
        if obs.implementation == "sampled":  # the observer's own step is Ts, explicit unless implicit
            if self.observer_stepping()[2] is None:
                return None
            w = stability_warning("euler", self.design, self.decoupled, obs.sample_period)
            if w is None:
                return None
            alt = implicit_discretisation(obs.discretisation)
            return (f"the sampled observer's '{obs.discretisation}' update at Ts = {obs.sample_period:g} is "
                    f"past the explicit limit |λ|Ts < {w.limit:.4g} ({w.ratios('Ts')}): it chatters at the sample "
                    "rate; use a shorter Ts" + (f" or observer.discretisation = \"{alt}\"" if alt else "") + ".")
        w = stability_warning(self.cfg.solver.scheme, self.design, self.decoupled,
                              self.grid.largest_step(self.cfg.solver.dt))
        return self.jump_warning() if w is None else w.text()

    def jump_warning(self) -> str | None:
        """A held or quantised measurement jumps, and every jump kicks the boundary-layer mode, whose
        time constant 1/|λ| a continuous observer's step must resolve where the jumps are (the first
        step of the graded grid, or dt) for its numbers to be the observer's."""
        noise, sensor = self.cfg.noise, self.cfg.sensor
        held = noise.kind != "none" and noise.amplitude > 0
        if not (held or sensor.delay > 0 or np.any(np.asarray(sensor.lsb) > 0)):
            return None
        dt = self.cfg.solver.dt
        ratio = max(stability_ratio(self.design, self.decoupled, dt))
        if ratio <= JUMP_RATIO:
            return None
        tau = dt / ratio
        return (f"the measurement jumps (held sensor samples, quantisation) and each jump kicks the boundary "
                f"layer, whose time constant {tau:.2g} s the step dt = {dt:g} does not resolve: these numbers "
                f"are those of this discrete implementation, not of the continuous observer. Use solver.grid = "
                f"\"graded\" with solver.dt ≈ {tau / 13:.2g} (graded_steps = 16), or observer.implementation = "
                f"\"sampled\" for a digital observer, and check with --check-convergence.")

    @property
    def metric_spec(self) -> MetricSpec:
        m = self.cfg.metrics
        return MetricSpec(t_eval=m.t_eval, t_end=m.t_end, band_rel=m.band_rel, bound=m.bound)

    def sample_steps(self, varied=()) -> int:
        """A sampled observer's plant steps per sample, Ts/dt, where every sample has the config's Ts
        and dt (neither is among `varied`, the params paths that a study varies per sample); 0 where
        they vary, and for the continuous observer (`make_simulator`)."""
        obs = self.cfg.observer
        if obs.implementation != "sampled" or {("sample_period",), ("dt",)} & set(varied):
            return 0
        return int(round(obs.sample_period / self.cfg.solver.dt))

    def held_noise(self, varied=()) -> bool:
        """Whether at most one sensor sample begins within each of a sampled observer's samples:
        noise.sample_period ≥ Ts for every sample (neither varied, `sample_steps`)."""
        Tn = self.cfg.noise.sample_period
        return (self.sample_steps(varied) > 0 and ("noise", "sample_period") not in set(varied)
                and Tn >= self.cfg.observer.sample_period * (1 - 1e-9))

    def quantised(self, varied=()) -> bool:
        """Whether a sample may quantise its measurement: sensor.lsb > 0 in the config, or varied."""
        return ("sensor", "lsb") in set(varied) or bool(np.any(np.asarray(self.cfg.sensor.lsb) > 0))

    def simulator(self, n_steps: int | None = None, record_every: int = 0, dtype=jnp.float64, checkpoint=False,
                  max_delay: int | None = None, varied=(), quantised: bool | None = None):
        """`max_delay`: the largest sensor.delay of any sample (a study's; default the config's);
        `varied`: the params paths that vary per sample (a study's; default none); `quantised`:
        whether any sample has sensor.lsb > 0 (a study's; default `self.quantised(varied)`)."""
        c = self.cfg
        return make_simulator(
            self.system, self.decoupled, fault_kind=c.fault.kind,
            noise_kind=c.noise.kind, scheme=c.solver.scheme,
            n_steps=self.n_steps if n_steps is None else n_steps, t_final=c.solver.t_final,
            metrics=self.metric_spec, record_every=record_every, dtype=dtype, checkpoint=checkpoint,
            grid=self.grid, implementation=c.observer.implementation,
            discretisation=c.observer.discretisation,
            max_delay=c.sensor.delay if max_delay is None else max_delay,
            sample_steps=self.sample_steps(varied), held_noise=self.held_noise(varied),
            quantised=self.quantised(varied) if quantised is None else quantised)

    def base_params(self, dtype=np.float64) -> dict:
        """One sample's params dict as NumPy arrays (the key from the config's seed, sample 0)."""
        c = self.cfg
        f = lambda v: np.asarray(v, dtype)  # noqa: E731
        return dict(
            design=self.design.astype(dtype, np),
            dt=f(c.solver.dt),
            x0=f(c.plant.x0), xhat0=f(c.observer.xhat0),
            fault={k: f(v) for k, v in fault_params(c).items()},
            disturbance={k: f(getattr(c.disturbance, k)) for k in ("amplitude", "frequency", "phase")},
            noise={k: f(getattr(c.noise, k)) for k in ("amplitude", "sample_period", "bandwidth")},
            sensor=dict(delay=f(c.sensor.delay), **{  # lsb, bias: one per output
                k: f(np.broadcast_to(getattr(c.sensor, k), self.system.matrices()["C"].shape[:1]))
                for k in ("lsb", "bias")}),
            sample_period=f(c.observer.sample_period),
            key=np.asarray(sample_key(c.seed, 0)),
            physical={k: f(v) for k, v in self.plant_physical().items()},
        )

    def plant_physical(self) -> dict:
        """The true plant's physical parameters: the model's (system.physical) with [plant] physical over
        them (model mismatch; the observer keeps the model). An unknown name is refused."""
        true = self.cfg.plant.physical or {}
        unknown = sorted(set(true) - set(self.system.params))
        if unknown:
            raise ConfigError(f"plant.physical: unknown parameter(s) {unknown} for plant {self.system.name!r}; "
                              f"known: {', '.join(sorted(self.system.params)) or 'none'}")
        return {**self.system.params, **{k: float(v) for k, v in true.items()}}


def sample_key(seed: int, index):
    """The PRNG key of sample `index` of a study: fold_in(PRNGKey(seed), index), independent of batching."""
    return jax.random.fold_in(jax.random.PRNGKey(seed), index)
