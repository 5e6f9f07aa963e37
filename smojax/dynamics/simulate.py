"""One sample of plant + observer: a pure step over a named state, scanned, metrics in the carry.

    step(state, k, params, model) -> (state, outputs)

`params` is one sample's pytree (every leaf an array; `Experiment.base_params`):
  design                     : the observer's `Design` (gains, ρ₁ ρ₂ δ₃ δ₄), a pytree
  dt                         : the step
  x0, xhat0                  : (n,) initial plant state and estimate (original coordinates)
  fault                      : dict of FAULT_DEFAULTS scalars
  disturbance                : amplitude, frequency, phase, each (q, K)
  noise                      : amplitude, sample_period, bandwidth (scalars); key: a jax PRNG key (uint32[2])
  sensor                     : lsb, bias (p,), delay (`sensors`)
  sample_period              : the sampled observer's Ts (`sampled`; unused by the continuous one)
  physical                   : the plant's physical parameters (perturbed ⇒ model mismatch)
`model` (`Model`) holds the nominal observer model and the plant as this sample really is, plus
the static choices (scheme, kinds, metric window, step grid, the observer's implementation). `make_simulator` closes over what is static and
returns `simulate(params) -> (metrics, trace)`; it never knows it is batched: `jax.vmap(simulate)`
over a params pytree with a leading sample axis runs many (a study may batch and rewrite it for
speed from outside: `solver.batching`, `smojax.numerics.soa.BATCHINGS`).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Callable

import jax
import jax.numpy as jnp
from jax import lax

from smojax.dynamics import metrics as metric_acc
from smojax.dynamics import sensors
from smojax.dynamics import signals
from smojax.model.decoupling import Decoupled
from smojax.dynamics.metrics import MetricSpec
from smojax.dynamics.observer import observer_rhs, sigmas
from smojax.dynamics.sampled import DISCRETISATIONS, IMPLEMENTATIONS, Discretisation
from smojax.dynamics.schemes import SCHEMES, ButcherTableau, Scheme, sliding_gains
from smojax.numerics.smallmat import matvec as mv, reused
from smojax.model.system import Plant
from smojax.dynamics.timegrid import GRIDS, StepGrid


def _pytree(cls, meta=()):
    data = [f.name for f in dataclasses.fields(cls) if f.name not in meta]
    return jax.tree_util.register_dataclass(cls, data_fields=data, meta_fields=list(meta))


@dataclass
class Model:
    """What one sample's step needs besides its params: the nominal observer model (decoupled
    blocks, the nonlinearity's nominal coefficients), the plant as it really is (matrices and
    coefficients from the sample's physical parameters) and the static choices."""

    dec: Decoupled
    nominal: dict         # the plant's nominal params, the observer's model of f
    plant: dict           # A B C D E and params of this sample's plant
    disturbance: dict     # this sample's d(t) constants (`signals.disturbance_terms`)
    held: dict | None     # semi-implicit: the held injections' gain J and directions E (`held_injection_gain`)
    system: Plant
    scheme: Scheme
    fault_kind: str
    noise_kind: str
    metrics: MetricSpec
    t_final: float
    grid: StepGrid = GRIDS["uniform"]
    discretisation: Discretisation | None = None  # None: the continuous observer
    sampled_const: Any = ()  # what the discretisation computes once per run (`Discretisation.prepare`)
    quantised: bool = True  # whether any sample's sensor quantises (`sensors.measure`)

    @property
    def noise(self):
        return signals.NOISES[self.noise_kind]


_pytree(Model, meta=("system", "scheme", "fault_kind", "noise_kind", "metrics", "t_final", "grid", "discretisation",
                     "quantised"))


@dataclass
class State:
    """The scan carry: plant x, estimate ẑ (transformed coordinates), the two injection laws'
    internal states, the sensor noise of the current step (drawn once, by the previous step), the
    sensor's buffer of past samples (`sensors`), what a sampled observer holds between its samples
    (f̂_a, σ₁, σ₂; () for the continuous one) and the metric accumulators."""

    x: Any
    zhat: Any
    injection: tuple
    noise: Any
    sensor: Any
    held: Any
    acc: dict


_pytree(State)


@dataclass
class Stage:
    """What the plant gives the observer at one stage: v = Sy (measured), u, f_a and d."""

    v: Any
    u: Any
    fault: Any
    d: Any


_pytree(Stage)


def rk_step(tableau: ButcherTableau, rhs: Callable, t, y, dt):
    """One explicit Runge–Kutta step of y' = rhs(t, y, i)[0] (a pytree y; i the stage index).
    Returns (y₁, [aux of each stage]). Every later stage and the step's end read each stage's
    derivative and aux (`smallmat.reused`)."""
    ks, aux = [], []
    for i in range(tableau.stages):
        yi = y
        for a, kj in zip(tableau.a[i], ks):
            if a:
                yi = jax.tree.map(lambda u, v, a=a: u + (dt * a) * v, yi, kj)
        ki, ai = reused(rhs(t + tableau.c[i] * dt, yi, i))
        ks.append(ki)
        aux.append(ai)
    incr = jax.tree.map(lambda *k: sum(b * kk for b, kk in zip(tableau.b, k) if b), *ks)
    return jax.tree.map(lambda u, v: u + dt * v, y, incr), aux


def measured(model: Model, params, t, x, ny, buffer):
    """The measured y = Q(Cx + bias + noise), or a delayed sample (`sensors`), and u = u(t, y)."""
    y = sensors.measure(params["sensor"], sensors.live(model.plant, params["sensor"], x, ny), buffer, model.quantised)
    return y, model.system.input_law(t, y)


def plant_rhs(model: Model, params, t, x, ny, buffer):
    """(2.1)–(2.2) with the measured y (`measured`): ẋ, and the stage values the observer sees."""
    pl = model.plant
    y, u = measured(model, params, t, x, ny, buffer)
    fa = signals.fault(model.fault_kind, params["fault"], t, u)
    d = signals.disturbance(model.disturbance, t)
    dx = (mv(pl["A"], x) + model.system.nonlinearity(t, x, u, pl["params"]) + pl["E"] * fa + mv(pl["D"], d)
          + mv(pl["B"], u))
    return dx, Stage(v=mv(model.dec.S, y), u=u, fault=fa, d=d)


def _plant_step(model: Model, params, state: State, t, dt):
    """x over [t, t + dt] with the scheme's tableau, and the stage values the observer sees."""
    rhs = lambda ts, x, i: plant_rhs(model, params, ts, x, state.noise, state.sensor)  # noqa: E731
    return rk_step(model.scheme.tableau, rhs, t, state.x, dt)


def _fbar(model: Model, t, zh, u):
    """f̄ = T f(T⁻¹ẑ, u, t) with the nominal coefficients: the observer's copy of the nonlinearity."""
    return mv(model.dec.T, model.system.nonlinearity(t, mv(model.dec.Tinv, zh), u, model.nominal))


def _observer_step(model: Model, des, t, zh, q, stages, dt, w=None):
    """The observer over one step, fed the plant's stage values. w = None: each law evaluated at
    every stage (its state q integrated too); else the injections w = (w₁, w₂) held over the step."""
    law, dec = des.law, model.dec
    g1, g2 = des.injection_params(0), des.injection_params(1)

    def rhs(ts, y, i):
        z, (q1, q2) = y
        s1, s2 = sigmas(des, dec, z, stages[i].v)
        if w is None:
            w1, w2 = law.explicit(s1, g1, q1), law.explicit(s2, g2, q2)
            dq = (law.state_rhs(s1, g1, q1), law.state_rhs(s2, g2, q2))
        else:
            (w1, w2), dq = w, jax.tree.map(jnp.zeros_like, (q1, q2))
        dz = observer_rhs(des, dec, _fbar(model, ts, z, stages[i].u), z, stages[i].v, stages[i].u, w1, w2)
        return (dz, dq), (s1, s2)

    (zh1, q1), sig = rk_step(model.scheme.tableau, rhs, t, (zh, q), dt)
    return zh1, q1, sig[0]


def _advance(model: Model, params, state: State, k, t, dt, v_end):
    """x, ẑ and the law states over [t, t + dt], and the fault estimate of this step with what it
    is compared with. This is where f̂_a is defined:

    * explicit injection: f̂_a(t_k) is the law's reading (5.1) of its w₁ at t_k (w₁ itself, or w_σ₁
      of (5.6) for the discontinuous law), compared with the point value f_a(t_k);
    * held injection (semi-implicit): f̂_a is the law's reading of the held w₁, solved implicitly at
      the end of the step (w₁ itself for the paper's laws). It reconstructs the fault over the whole
      step, so it is compared with the fault's mean over [t_k, t_k + dt], the tableau's quadrature
      of its stage values.
    """
    des, dec, scheme = params["design"], model.dec, model.scheme
    law = des.law
    x1, stages = _plant_step(model, params, state, t, dt)
    q1, q2 = state.injection
    g1, g2 = des.injection_params(0), des.injection_params(1)
    if not scheme.implicit_for(law):
        zh1, q_next, (s1, s2) = _observer_step(model, des, t, state.zhat, state.injection, stages, dt)
        w1 = law.explicit(s1, g1, q1)
        return x1, zh1, q_next, dict(fault=stages[0].fault, fault_hat=law.reading(w1, s1, g1, q1, held=False),
                                     sigma1=s1, sigma2=s2, u=stages[0].u[0], d=stages[0].d[0])
    # ẑ⁺(w) = ẑ₀ + J w: ẑ₀ the step with both injections held at 0 and J = ∂ẑ⁺/∂w (w enters the
    # observer affinely). J is the tableau's polynomial in dt·(M + G) applied to dt·Ē, M the
    # observer's constant linear part and G = ∂f̄/∂ẑ along the step: the M part is computed once per
    # sample (`held_injection_gain`), and G enters through its leading term dt²·Σbᵢcᵢ·G(ẑ_k)·Ē; what
    # is left is O(dt³·|G|·(|M| + |G|) + dt³·|Ġ|), about 1e-6 of J at dt = 1e-3 in Example 6.1.
    # σᵢ⁺ = rᵢ + mᵢwᵢ with mᵢ the diagonal of ∂σ⁺/∂w is solved by the law's implicit form; the O(dt²)
    # cross-coupling of w₁ into σ₂ and of w₂ into σ₁ stays explicit.
    zero = jnp.zeros((), dt.dtype)
    zh0, _, (s1, s2) = _observer_step(model, des, t, state.zhat, state.injection, stages, dt, (zero, zero))
    held = model.held
    fbar = lambda z: _fbar(model, t, z, stages[0].u)  # noqa: E731
    GE = jax.vmap(lambda e: jax.jvp(fbar, (state.zhat,), (e,))[1])(held["E"])
    J = held["J"][model.grid.slot(k)] + (sum(b * c for b, c in zip(scheme.tableau.b, scheme.tableau.c)) * dt * dt) * GE
    m1, m2 = sliding_gains(des, dec, J)  # mᵢ = FᵢC̄ᵢᵢJᵢ ≈ dt·FᵢC̄ᵢᵢĒᵢ
    r1, r2 = sigmas(des, dec, zh0, v_end(x1))
    w1, q1 = law.implicit(r1, m1, g1, q1, dt)
    w2, q2 = law.implicit(r2, m2, g2, q2, dt)
    fa_mean = sum(b * st.fault for b, st in zip(scheme.quadrature, stages) if b)
    return x1, zh0 + w1 * J[0] + w2 * J[1], (q1, q2), dict(
        fault=fa_mean, fault_hat=law.reading(w1, s1, g1, q1, held=True), sigma1=s1, sigma2=s2,
        u=stages[0].u[0], d=stages[0].d[0])


def _imex_advance(model: Model, params, state: State, k, t, dt, v_end):
    """x and ẑ over [t, t + dt] by an implicit–explicit pair (`schemes.AdditiveTableau`): the plant
    and the observer's smooth part F (all of (4.2)–(4.3) but Ē₁w₁ + Ē₂w₂) by its explicit tableau,
    the injections by its implicit one. Implicit stage i is ẑᵢ = ẑᵢ* + dt·aᵢᵢ·(Ē₁wᵢ₁ + Ē₂wᵢ₂), ẑᵢ*
    from the earlier stages, so σⱼ = σⱼ(ẑᵢ*) + dt·aᵢᵢ·mⱼ·wᵢⱼ with mⱼ = FⱼC̄ⱼⱼĒⱼ exactly (w₁ moves
    only ẑ₁, w₂ only ẑ₂): the law's implicit form solves it. The last stage lies at t + dt and is the
    step's end; its σ is taken from the measurement held over the step.

    f̂_a is the law's reading of the step's mean injection Σᵢ bᵢwᵢ₁ (the implicit weights: ẑ moves
    by dt·Ē₁ times it), compared with the fault's mean over the step, the explicit weights'
    quadrature of its stage values (both third order)."""
    des, dec, ark = params["design"], model.dec, model.scheme.imex
    law = des.law
    g = des.injection_params(0), des.injection_params(1)
    x1, stages = _plant_step(model, params, state, t, dt)
    E, m = model.held["E"], model.held["m"]
    AE, AI = ark.a_explicit, ark.a_implicit
    Fs, ws = [], []  # the stages' smooth parts and injections (w₁, w₂)
    for i in range(ark.stages):
        zi = state.zhat
        for a, F in zip(AE[i], Fs):
            if a:
                zi = zi + (dt * a) * F
        for a, w in zip(AI[i][1:i], ws[1:]):  # the implicit first column is 0: G₀ is never needed
            if a:
                zi = zi + (dt * a) * (w[0] * E[0] + w[1] * E[1])
        last = i == ark.stages - 1
        w = None  # stage 0 is explicit in both parts
        if i:
            h = dt * AI[i][i]
            r = sigmas(des, dec, zi, v_end(x1) if last else stages[i].v)
            w = tuple(law.implicit(r[j], h * m[j], g[j], (), h)[0] for j in (0, 1))
            zi = zi + h * (w[0] * E[0] + w[1] * E[1])
        ws.append(w)
        if not last:
            st = stages[i]
            Fs.append(reused(observer_rhs(des, dec, _fbar(model, t + ark.c[i] * dt, zi, st.u), zi, st.v, st.u,
                                          0.0, 0.0)))
    s1, s2 = sigmas(des, dec, state.zhat, stages[0].v)
    w1 = sum(b * w[0] for b, w in zip(AI[-1][1:], ws[1:]) if b)
    fa_mean = sum(b * st.fault for b, st in zip(AE[-1], stages) if b)
    return x1, zi, state.injection, dict(fault=fa_mean, fault_hat=law.reading(w1, s1, g[0], (), held=True),
                                         sigma1=s1, sigma2=s2, u=stages[0].u[0], d=stages[0].d[0])


@dataclass
class Update:
    """A sampled observer's update at the start t_k of a sample (`sample_update`), held over its plant
    steps: ẑ⁺, the law states q⁺, the held f̂_a, σ₁, σ₂, and whether it is new at t_k."""

    zhat: Any
    injection: tuple
    held: dict
    now: Any


_pytree(Update)


def sample_update(model: Model, params, state: State, k, masked: bool) -> Update:
    """The sampled observer (`sampled`) at the start t_k of step k: its step of Ts from the sampled
    v(t_k) and u(t_k). masked (the flat scan, k any step): taken where t_k is a sample instant, the
    old estimate, law states and held values kept at the other steps; else t_k is one."""
    des, dec = params["design"], model.dec
    t, dt, _ = model.grid.at(k, params["dt"], params["noise"]["sample_period"])
    Ts = params["sample_period"]
    y, u = measured(model, params, t, state.x, state.noise, state.sensor)
    v, zh, q = mv(dec.S, y), state.zhat, state.injection
    zh1, q1, w, s, held = model.discretisation.update(des, dec, model.sampled_const, Ts, zh, q, v, u,
                                                      _fbar(model, t, zh, u))
    fa_hat = des.law.reading(w[0], s[0], des.injection_params(0), (q1 if held else q)[0], held=held)
    new = Update(zhat=zh1, injection=q1, held=dict(fault_hat=fa_hat, sigma1=s[0], sigma2=s[1]),
                 now=jnp.ones((), bool))
    if not masked:
        return new
    idx = lambda kk: jnp.floor(kk * dt / Ts + 1e-9)  # noqa: E731  (the sample a step lies in)
    now = (k == 0) | (idx(k) != idx(k - 1))
    old = Update(zhat=zh, injection=q, held=state.held, now=jnp.zeros((), bool))
    return jax.tree.map(lambda a, b: jnp.where(now, a, b), new, old)


def _sampled_advance(model: Model, params, state: State, t, dt, update: Update, first):
    """The plant over [t, t + dt] under a sampled observer, the update of its sample held; the
    estimate is renewed at the sample's first step."""
    x1, stages = _plant_step(model, params, state, t, dt)
    out = dict(update.held, fault=stages[0].fault, u=stages[0].u[0], d=stages[0].d[0])
    return x1, update.zhat, update.injection, update.held, out, update.now & first


def step(state: State, k, params, model: Model, update: Update | None = None, first=True,
         noise_next=None) -> tuple[State, dict]:
    """Step k → k + 1 of one sample; outputs are the values at t_k (the trace's row). A sampled
    observer's `update` of the sample that step k lies in (`sample_update`) is held over the step;
    `first`: whether step k is that sample's first. `noise_next`: the noise of the next sensor
    sample, drawn once for the observer's sample (where at most one sensor sample begins in it);
    None: drawn at this step."""
    nominal, Ts = params["dt"], params["noise"]["sample_period"]
    t, dt, j = model.grid.at(k, nominal, Ts)
    _, _, j1 = model.grid.at(k + 1, nominal, Ts)
    active = t < model.t_final - 0.5 * dt  # a sample with a larger dt than the compiled one stops early
    new_sample = j1 != j
    if noise_next is None:
        ny_next = model.noise.advance(state.noise, params["noise"], params["key"], j1, new_sample)
    else:
        ny_next = jnp.where(new_sample, noise_next, state.noise)
    sensor, pl = params["sensor"], model.plant
    live_end = lambda x1: sensors.live(pl, sensor, x1, ny_next)  # noqa: E731
    buffer_end = lambda x1: sensors.push(state.sensor, live_end(x1), new_sample)  # noqa: E731
    if model.discretisation is None:
        # σ at the end of the step from the measurement held over it (its left limit at t + dt): a
        # sample that begins at t + dt acts from the next step on, whose implicit solve then starts
        # from it, instead of being smeared back over this one
        v_end = lambda x1: model.dec.S @ sensors.measure(  # noqa: E731
            sensor, sensors.live(pl, sensor, x1, state.noise), state.sensor, model.quantised)
        advance = _advance if model.scheme.imex is None else _imex_advance
        x1, zh1, q1, out = advance(model, params, state, k, t, dt, v_end)
        held1, renewed = state.held, True
    else:
        x1, zh1, q1, held1, out, renewed = _sampled_advance(model, params, state, t, dt, update, first)
    keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(active, a, b), new, old)  # noqa: E731
    x, zh = state.x, state.zhat
    z_err = zh - mv(model.dec.T, x)
    ms = model.metrics
    ok = (jnp.all(jnp.isfinite(x)) & jnp.all(jnp.isfinite(zh))
          & (jnp.maximum(jnp.max(jnp.abs(x)), jnp.max(jnp.abs(zh))) <= ms.bound))
    acc = metric_acc.update(state.acc, t=t, dt=nominal, weight=dt / nominal, error=out["fault_hat"] - out["fault"],
                            fault=out["fault"], sigma1=out["sigma1"], state_err_sq=jnp.sum(z_err * z_err), ok=ok,
                            active=active, band=ms.band_rel * params["design"].delta3, t_eval=ms.t_eval,
                            t_end=model.t_final if ms.t_end is None else ms.t_end, renewed=renewed)
    new = State(x=keep(x1, x), zhat=keep(zh1, zh), injection=keep(q1, state.injection), noise=ny_next,
                sensor=buffer_end(x1), held=keep(held1, state.held), acc=acc)
    return new, dict(out, t=t, x=x, zhat=zh)


def held_injection_gain(dec: Decoupled, des, tableau: ButcherTableau, dt) -> dict:
    """The semi-implicit step's per-sample constants: J = ∂ẑ⁺/∂w of one step of the observer's
    linear part ż = M z + Ē w with w = (w₁, w₂) held (f̄, v and u at 0), i.e. the tableau from z = 0
    with w = e₁ and with w = e₂, so that J, (2, n), is the tableau's polynomial in dt·M applied to
    dt·Ē exactly; and E = Ēᵀ, (2, n), the directions in which w₁ and w₂ enter ż."""
    n, dtype = dec.T.shape[0], jnp.result_type(dt)
    v0, u0, f0, z0 = (jnp.zeros(k, dtype) for k in (dec.S.shape[0], dec.B1.shape[1], n, n))
    one, zero = jnp.ones((), dtype), jnp.zeros((), dtype)
    w = ((one, zero), (zero, one))

    def column(w1, w2):
        rhs = lambda ts, z, i: (observer_rhs(des, dec, f0, z, v0, u0, w1, w2), None)  # noqa: E731
        return rk_step(tableau, rhs, zero, z0, dt)[0]

    return dict(J=jnp.stack([column(*wi) for wi in w]), E=injection_directions(dec, dtype))


def injection_directions(dec: Decoupled, dtype=None):
    """Ē = (Ē₁; Ē₂), (2, n): the directions in which w₁ and w₂ enter ż (4.2)–(4.3)."""
    n, dtype = dec.T.shape[0], dtype or dec.T.dtype
    return jnp.zeros((2, n), dtype).at[0, :dec.n1].set(dec.E1).at[1, dec.n1:].set(dec.E2)


def make_model(system: Plant, dec: Decoupled, nominal: dict, params, *, scheme: str, fault_kind: str,
               noise_kind: str, metrics: MetricSpec, t_final: float, dtype, grid: StepGrid = GRIDS["uniform"],
               discretisation: str | None = None, quantised: bool = True) -> Model:
    """One sample's Model (traceable): `nominal` are the plant's nominal params (the observer's model of f).
    What the step needs of `params` that does not change over the run is computed here, once per
    sample, outside the time loop."""
    pl = system.build(params["physical"])  # the plant as it really is (perturbed or not)
    n = dec.T.shape[0]
    plant = {k: jnp.asarray(pl[k], dtype) for k in "ACE"}
    plant.update(B=jnp.asarray(pl["B"], dtype).reshape(n, -1), D=jnp.asarray(pl["D"], dtype).reshape(n, -1),
                 params=pl["params"])
    dec_t, sch, des = dec.astype(dtype), SCHEMES[scheme], params["design"]
    sch.check_law(des.law)
    held = None
    if sch.imex is not None:  # the directions Ē and the sliding gains m = FC̄Ē of the two injections
        E = injection_directions(dec_t)
        held = dict(E=E, m=sliding_gains(des, dec_t, E))
    elif sch.implicit_for(des.law):  # J for each distinct step length of the grid
        gains = [held_injection_gain(dec_t, des, sch.tableau, h) for h in grid.step_lengths(params["dt"])]
        held = dict(J=jnp.stack([g["J"] for g in gains]), E=gains[0]["E"])
    disc = None if discretisation is None else DISCRETISATIONS[discretisation]
    const = () if disc is None else disc.prepare(des, dec_t, params["sample_period"])
    return Model(dec=dec_t, nominal={k: jnp.asarray(v, dtype) for k, v in nominal.items()}, plant=plant,
                 disturbance=signals.disturbance_terms(params["disturbance"]), held=held, system=system,
                 scheme=sch, fault_kind=fault_kind, noise_kind=noise_kind, metrics=metrics, t_final=t_final,
                 grid=grid, discretisation=disc, sampled_const=const, quantised=quantised)


def initial_state(model: Model, params, dtype, max_delay: int = 0) -> State:
    law = params["design"].law
    x0 = jnp.asarray(params["x0"], dtype)
    ny0 = model.noise.first(params["noise"], params["key"], model.plant["C"].shape[0])
    z = jnp.zeros((), dtype)
    held = () if model.discretisation is None else dict(fault_hat=z, sigma1=z, sigma2=z)
    return State(x=x0, zhat=(model.dec.T @ params["xhat0"]).astype(dtype),
                 injection=(law.init(dtype), law.init(dtype)), noise=ny0,
                 sensor=sensors.init_buffer(sensors.live(model.plant, params["sensor"], x0, ny0), max_delay),
                 held=held, acc=metric_acc.init(dtype))


def make_simulator(system: Plant, dec: Decoupled, *, fault_kind: str, noise_kind: str, scheme: str,
                   n_steps: int, t_final: float, metrics: MetricSpec = MetricSpec(), record_every: int = 0,
                   dtype=jnp.float64, checkpoint: bool = False, grid: StepGrid = GRIDS["uniform"],
                   implementation: str = "continuous", discretisation: str = "implicit",
                   max_delay: int = 0, sample_steps: int = 0, held_noise: bool = False,
                   quantised: bool = True) -> Callable:
    """Build the pure single-sample simulation `params -> (metrics, trace)`. `record_every` > 0 also
    returns the outputs decimated to every `record_every`-th step; 0 returns metrics only (memory
    O(1) in the horizon). `checkpoint`: reverse-mode differentiation keeps only the carry of each
    step (`jax.checkpoint`) and recomputes the step's inside, so a gradient through the whole scan
    costs O(steps × |State|) memory instead of O(steps × every intermediate of a step).
    `grid`: where the steps lie (`timegrid`); `implementation`: "continuous", or "sampled" with its
    `discretisation` (`sampled`); `max_delay`: the largest sensor delay of any sample (`sensors`);
    `quantised`: whether any sample's sensor has lsb > 0 (False: no quantiser in the program).

    `sample_steps`: a sampled observer's plant steps per sample, Ts/dt, where it is the same for
    every sample this simulator runs. The scan is then nested: an outer step per sensor sample
    updates the observer once, an inner scan takes the plant over the sample's steps with the update
    held. 0 (Ts or dt differ between samples), or a count that does not divide `n_steps` or
    `record_every`: one flat scan over the plant steps that computes the update at every step and
    keeps it where a sample begins (the same numbers, at a higher cost). `held_noise`: at most one
    sensor sample begins within each observer sample (noise.sample_period ≥ Ts), so the nested scan
    draws the sensor noise once per observer sample, not at every plant step."""
    SCHEMES[scheme], signals.FAULTS[fault_kind], signals.NOISES[noise_kind]  # unknown names: errors
    IMPLEMENTATIONS[implementation]  # an unknown name: a ConfigError naming the registered ones
    disc = DISCRETISATIONS[discretisation].name if implementation == "sampled" else None
    nominal = system.matrices()["params"]
    nested = (disc is not None and sample_steps > 0 and n_steps % sample_steps == 0
              and record_every % sample_steps == 0)
    unit = sample_steps if nested else 1  # plant steps per step of the outer scan

    def simulate(params):
        params = dict(params, design=params["design"].astype(dtype), dt=jnp.asarray(params["dt"], dtype))
        model = make_model(system, dec, nominal, params, scheme=scheme, fault_kind=fault_kind, noise_kind=noise_kind,
                           metrics=metrics, t_final=t_final, dtype=dtype, grid=grid, discretisation=disc,
                           quantised=quantised)
        body = lambda s, k, *held: step(s, k, params, model, *held)  # noqa: E731
        if checkpoint:
            body = jax.checkpoint(body)

        def advance(c, k0, row: bool):
            """`unit` plant steps from step k0 (a sample's, where nested), and the row of step k0."""
            if disc is None:
                return body(c, k0)
            update = sample_update(model, params, c, k0, masked=not nested)
            if unit == 1:
                return body(c, k0, update)
            noise_next = None
            if held_noise:  # the sensor sample that begins in this one, if any, is that of step k0 + unit
                _, _, j_end = model.grid.at(k0 + unit, params["dt"], params["noise"]["sample_period"])
                noise_next = model.noise.advance(c.noise, params["noise"], params["key"], j_end, True)

            def inner(c, k):
                c, r = body(c, k, update, k == k0, noise_next)
                return c, r if row else None

            c, rows = lax.scan(inner, c, k0 + jnp.arange(unit))
            return c, jax.tree.map(lambda r: r[0], rows) if row else None

        if checkpoint and unit > 1:
            advance = jax.checkpoint(advance, static_argnums=(2,))
        carry = initial_state(model, params, dtype, max_delay)
        if record_every:
            def block(c, j):  # the block's steps in one scan, each with its row, the first kept: one copy
                # of the step in the program (a recorded first step apart from the rest doubled its compile)
                k0 = j * record_every

                def one(cr, k):
                    c, row = advance(cr[0], k, True)
                    return (c, jax.tree.map(lambda new, old: jnp.where(k == k0, new, old), row, cr[1])), None

                row0 = jax.tree.map(jnp.zeros_like, jax.eval_shape(lambda: advance(c, k0, True)[1]))
                (c, row), _ = lax.scan(one, (c, row0), k0 + unit * jnp.arange(record_every // unit))
                return c, row

            carry, trace = lax.scan(block, carry, jnp.arange(n_steps // record_every))
        else:
            carry, _ = lax.scan(lambda c, k: (advance(c, k, False)[0], None), carry, unit * jnp.arange(n_steps // unit))
            trace = None
        return metric_acc.finalise(carry.acc, params["dt"]), trace

    return simulate
