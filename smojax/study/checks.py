"""`smojax design`: the paper's conditions on a given design, checked one by one.

One function per part of the paper returns its `Check`s, each "holds", "fails" or "not checked" with
its numbers; they take the objects of a design (`Plant`, `Decoupled`, `Design`) and plain numbers,
never a config:

  section_2_checks(system)                        Section 2: n > p > q, Assumptions 2.1, 2.3
  section_3_checks(dec, error)                    Section 3 decoupling (3.7)–(3.10), Assumption 4.1
  observer_gain_checks(design, dec)               (4.6): A01, A02 stable
  lipschitz_checks(lip)                           Assumption 4.2, (4.1): γ3, γ4
  lyapunov_checks(certs)                          Assumption 4.4, (4.7)–(4.8), per subsystem
  matching_checks(dec, match)                     Assumption 4.6: D̄2 d = Ē2 d̄, γ1
  lemma_4_7_checks(dec, certs, bounds)            Lemma 4.7, (4.11): μ1 > 0, μ2 > 0, √(μ1μ2) > μ3 + μ4
  switching_gain_checks(design, bounds, match, …) Lemma 4.7: (4.12) ρ1 > γ2, (4.13) ρ2 > γ1 + γ2
  reaching_checks(design, dec, bounds, margins)   Lemma 4.9: (4.22) with μ5 of (4.21), δ1 δ2 of (4.19)
  stability_checks(design, dec, scheme, dt)       the explicit schemes' step-size limit (`schemes`)

`check_design(cfg)` builds the objects from a config (`experiment.Experiment`), computes the bounds
γ1 … γ4 and the certificates once, and concatenates the sections into a `DesignReport`, which also
holds the decoupling, the gains, the certificates, the bounds and μ1 … μ5 as data. Its text is
`smojax.report.design`'s.

Which failures make a design inadmissible (`smojax run`/`sweep` refuse it without --force):
the structural conditions without which the observer (4.2)–(4.3) is not defined or cannot
converge whatever the signals: Section 2's n > p > q, Assumptions 2.1, 2.3, 4.1, Section 3's
decoupling, stable A₀₁, A₀₂ (4.6), and Assumption 4.4 (no P > 0 meets (4.7)–(4.8) for the given
L, F). Everything else only warns: Assumption 4.2's bounds, Lemma 4.7's μ conditions, (4.12),
(4.13), (4.22) and the matching of Assumption 4.6 are sufficient conditions on bounds of the
signals, which a robustness study exists to probe (small ρ₁, Example 6.1's diverging fault 3,
unmatched disturbances).
"""
from __future__ import annotations

import functools
import json
import math
import sys
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from smojax.model import synthesis
from smojax.model.decoupling import (E1_NONZERO, OBS_1, REL_DEGREE, ZEROS_1, Decoupled, FamilyError,
                                     check_assumption_2_1)
from smojax.model.sensor_sets import sensor_sets
from smojax.config import Config
from smojax.config.experiment import Experiment, fault_params
from smojax.dynamics.observer import Design
from smojax.engine.store import jsonable
from smojax.numerics import float64
from smojax.dynamics.schemes import SCHEMES, sliding_gains, stability_ratio
from smojax.dynamics.injection import INJECTIONS
from smojax.dynamics.signals import FAULTS
from smojax.model.system import AssumptionError, Plant, is_observable

HOLDS, FAILS, NOT_CHECKED = "holds", "fails", "not checked"


def mat(x, prec=4) -> str:
    """A matrix or vector on one line (the checks' details and the design report)."""
    x = np.asarray(x)
    if np.iscomplexobj(x) and np.allclose(x.imag, 0):
        x = x.real
    if x.size and not np.iscomplexobj(x):  # print rounding noise (and −0) as 0
        x = np.where(np.abs(x) < 1e-12 * max(1.0, np.abs(x).max()), 0.0, x.astype(float))
    if x.size == 1:
        v = x.ravel()[0]
        return _complex(v, prec) if np.iscomplexobj(x) else f"{v:.{prec}g}"
    fmt = dict(float_kind=lambda v: f"{v:.{prec}g}", complex_kind=lambda v: _complex(v, prec))
    return np.array2string(x, separator=", ", max_line_width=10_000, formatter=fmt).replace("\n", "")


def _complex(v, prec=4) -> str:
    return f"{v.real:.{prec}g}{'+' if v.imag >= 0 else '−'}{abs(v.imag):.{prec}g}j"


def num(x, prec=4) -> str:
    """A number, `prec` significant digits."""
    return f"{x:.{prec}g}"

@dataclass
class Check:
    """One condition of the paper. blocking: a failure makes the design inadmissible."""

    name: str
    status: str
    blocking: bool
    detail: str
    values: dict = field(default_factory=dict)


@dataclass
class DesignReport:
    """Everything `smojax design` prints, as data (`to_dict()` is what design.json holds)."""

    name: str
    system: str
    decoupling: dict
    gains: dict
    certificates: dict
    bounds: dict
    mu: dict
    stability: dict
    checks: list
    proposal: dict = field(default_factory=dict)  # the synthesized gains, where the config leaves them out
    search: dict = field(default_factory=dict)    # the search of the family of decouplings (`decoupling.search`)
    sensors: list = field(default_factory=list)   # output sets tried where no decoupling works (`sensor_sets`)
    super_twisting: dict = field(default_factory=dict)  # proposed k1, k2 where the config leaves them out
    step_warning: str | None = None  # the step-size / noise warning of the run (`Experiment.warning`)
    config: Config | None = None  # the checked Config with what the design filled in (synthesized gains, proposed k1, k2)

    @property
    def failures(self) -> list:
        """Blocking checks that fail: the reasons a design is inadmissible."""
        return [c for c in self.checks if c.status == FAILS and c.blocking]

    @property
    def warnings(self) -> list:
        return [c for c in self.checks if c.status == FAILS and not c.blocking]

    @property
    def admissible(self) -> bool:
        return not self.failures

    @property
    def prerun_warnings(self) -> list[str]:
        """What `smojax run`, `sweep`, `compare` and `tune` print before computing, and record in
        meta.json's `warnings`: each failed sufficient condition, then the step-size / noise warning."""
        out = [f"{c.name} fails (sufficient condition only, the run goes on): {c.detail}" for c in self.warnings
               if c.name != "explicit-scheme stability"]
        return out + ([self.step_warning] if self.step_warning else [])

    def check(self, name: str) -> Check:
        for c in self.checks:
            if c.name == name:
                return c
        raise KeyError(f"no check named {name!r}; known: {[c.name for c in self.checks]}")

    def to_dict(self) -> dict:
        d = {k: jsonable(v) for k, v in asdict(replace(self, config=None)).items() if k != "config"}
        d["admissible"] = self.admissible
        d["failures"] = [c.name for c in self.failures]
        d["warnings"] = [c.name for c in self.warnings]
        return d

    def to_json(self, path) -> Path:
        path = Path(path)
        path.write_text(json.dumps(self.to_dict(), indent=2, ensure_ascii=False) + "\n")
        return path


# The checks after Section 2, with whether each blocks: reported "not checked" when an earlier
# structural condition fails (the sections below name the same checks).
FAULT_REACHES_2 = "Ē2 ≠ 0: the fault reaches the disturbance subsystem"
RELATIVE_DEGREE_1 = "C̄11Ē1 ≠ 0: relative degree one"
SYNTHESIS = "gain synthesis (4.6)–(4.8)"

LATER_CHECKS = (
    ("Section 3: decoupling", True), ("Assumption 4.1", True), (FAULT_REACHES_2, True),
    (RELATIVE_DEGREE_1, True), (SYNTHESIS, True), ("(4.6) A01 stable", True),
    ("(4.6) A02 stable", True), ("Assumption 4.4, subsystem 1", True),
    ("Assumption 4.4, subsystem 2", True), ("Q1 > 0", False), ("Q2 > 0", False),
    ("Assumption 4.2 (Lipschitz γ3, γ4)", False), ("Assumption 4.6 (matching)", False),
    ("Lemma 4.7: μ1 > 0", False), ("Lemma 4.7: μ2 > 0", False),
    ("Lemma 4.7: √(μ1μ2) > μ3 + μ4", False), ("(4.12) ρ1 > γ2", False),
    ("(4.13) ρ2 > γ1 + γ2", False), ("(4.22) ρ1 ≥ (μ5 + η1)/(Ē1ᵀP1Ē1)", False),
    ("explicit-scheme stability", False))


def not_checked(names, why: str) -> list[Check]:
    """`Check`s left unchecked because a condition they need fails: (name, blocking) pairs."""
    return [Check(name, NOT_CHECKED, blocking, why) for name, blocking in names]


# ----------------------------------------------------------------------------- inputs of the checks


def _eigs(M) -> np.ndarray:
    """Eigenvalues sorted; real when the imaginary parts are rounding (a repeated pole such as
    Example 6.1's −5, −5 comes out as −5 ± 1e-8j)."""
    ev = np.linalg.eigvals(np.atleast_2d(M))
    ev = ev[np.lexsort((ev.imag, ev.real))]
    if np.all(np.abs(ev.imag) <= 1e-6 * max(1.0, np.abs(ev).max())):
        ev = ev.real.copy()
    return ev


def _norm(M) -> float:
    return float(np.linalg.norm(np.atleast_2d(M), 2))


def _2d(x) -> np.ndarray:
    return np.atleast_2d(np.asarray(x, float))


def observer_matrices(design: Design, dec: Decoupled) -> tuple[np.ndarray, np.ndarray]:
    """(4.6): A01 = Ā11 − L1C̄11 and A02 = Ā22 − L2C̄22."""
    return dec.A11 - _2d(design.L1) @ dec.C11, dec.A22 - _2d(design.L2) @ dec.C22


@dataclass(frozen=True)
class Matching:
    """Assumption 4.6 for d(t) = Σₖ aₖ sin(ωₖt + φₖ): whether every D̄2aₖ = Ē2cₖ, the relative
    residual, c = (cₖ), and γ1 = Σₖ|cₖ| (inf when unmatched)."""

    holds: bool
    residual: float
    gamma1: float
    c: np.ndarray


def disturbance_matching(dec: Decoupled, amplitude) -> Matching:
    """Assumption 4.6: D₂d(t) = Ē₂d̄(t). With d = Σₖ aₖ sin(ωₖt + φₖ) (aₖ the columns of
    `amplitude`, q × K), it holds for every t iff each D₂aₖ lies in span(Ē₂); then
    d̄ = Σₖ cₖ sin(…) and |d̄| ≤ γ₁ = Σₖ|cₖ|."""
    amp = np.atleast_2d(np.asarray(amplitude, float))
    e2 = dec.E2.reshape(-1)
    Da = dec.D2 @ amp  # (q, K)
    if np.linalg.norm(e2) < 1e-12:
        res = float(np.linalg.norm(Da))
        return Matching(holds=res < 1e-12, residual=res, gamma1=0.0 if res < 1e-12 else math.inf, c=np.zeros(0))
    c = e2 @ Da / (e2 @ e2)
    R = Da - np.outer(e2, c)
    res = float(np.linalg.norm(R) / max(1.0, np.linalg.norm(Da)))
    return Matching(holds=res < 1e-9, residual=res, gamma1=float(np.sum(np.abs(c))), c=c)


@functools.lru_cache(maxsize=None)
def _jacobian_fn(f, kept=None):
    """jit(vmap(jacfwd(f̄))) for one nonlinearity, compiled once per shape and reused: (∂f̄/∂z, f̄)
    at each point (the value rides along as jacfwd's aux, in the same program). `kept` (the
    nonlinearity's name, `_kept_name`): its program is also kept across runs (`engine.programs`)."""
    import jax

    def fbar(z, u, t, T, Tinv, params):
        y = T @ f(t, Tinv @ z, u, params)
        return y, y

    fn = jax.vmap(jax.jacfwd(fbar, has_aux=True), in_axes=(0, 0, 0, None, None, None))
    if kept is None:
        return jax.jit(fn)
    from smojax.engine import programs

    return programs.jit(fn, key=dict(program="lipschitz", f=kept))


def _kept_name(system: Plant):
    """'module:name' of the plant's f where it is a module-level function (the program key hashes the
    sources of smojax and of every loaded user file, so the name fixes the function); None for a
    lambda or a closure, whose captured values a name does not fix: traced on each run."""
    f = system.f
    if f is None or getattr(f, "__closure__", None) or "<" in getattr(f, "__qualname__", "<"):
        return None
    return f"{getattr(f, '__module__', '?')}:{f.__qualname__}"


def _fbar_jacobians(system: Plant, T, Tinv, params, Z, U, t):
    return _jacobian_fn(system.nonlinearity if system.f is None else system.f, _kept_name(system))(
        Z, U, t, T, Tinv, params)


def lipschitz_estimate(system, dec: Decoupled, box: float, samples: int = 4096, seed: int = 0,
                       t_final: float = 1.0) -> tuple[float, float]:
    """Estimates of γ₃, γ₄ of (4.1): the largest ‖∂f̄ᵢ/∂z‖₂ over random z ∈ [−box, box]ⁿ (and u, t).

    f̄(z, u, t) = T f(T⁻¹z, u, t); its Jacobian is sampled with jax.jacfwd under vmap. A sampled
    maximum is a lower bound of the true Lipschitz constant: an estimate, not a proof.
    """
    import jax.numpy as jnp

    m = system.matrices()
    n, nu = m["A"].shape[0], m["B"].shape[1]
    rng = np.random.default_rng(seed)  # design-time draws: NumPy, no extra JAX compilations
    Z = rng.uniform(-box, box, (samples, n))
    U = rng.uniform(-box, box, (samples, nu))
    t = rng.uniform(0.0, t_final, samples)
    params = {k: jnp.asarray(v) for k, v in m["params"].items()}

    def estimate():
        J, F = (np.asarray(a) for a in _fbar_jacobians(system, jnp.asarray(dec.T), jnp.asarray(dec.Tinv),
                                                       params, Z, U, t))  # (samples, n, n), (samples, n)
        Tinv = np.asarray(dec.Tinv)
        _refuse_non_finite(system, J, F @ Tinv.T, Z @ Tinv.T, U, t, box)  # f and x in the plant's coordinates
        n1 = dec.n1
        return (float(np.max(np.linalg.norm(J[:, :n1, :], ord=2, axis=(1, 2)))),
                float(np.max(np.linalg.norm(J[:, n1:, :], ord=2, axis=(1, 2)))))

    kept = _kept_name(system)
    if kept is None:
        return estimate()
    from smojax.engine import programs

    # Kept across runs: loading the Jacobian's program costs 0.25-0.35 s of a warm `design`, running it ~0.01 s.
    key = dict(program="lipschitz estimate", f=kept, T=np.asarray(dec.T), Tinv=np.asarray(dec.Tinv), n1=dec.n1,
               params={k: np.asarray(v) for k, v in m["params"].items()}, box=float(box), samples=samples,
               seed=seed, t_final=float(t_final), n=n, nu=nu)
    g3, g4 = programs.kept_value(key, estimate, size=2)
    return g3, g4


def _refuse_non_finite(system, J, F, X, U, t, box: float) -> None:
    """A plant whose f is not finite at any sampled point, or whose Jacobian is not finite at some,
    has no Lipschitz constant to estimate (Assumption 4.2): a PlantError naming f, what is not
    finite and the first such point (x = T⁻¹z, u, t), instead of NumPy's failure in the norm."""
    from smojax.model.system import PlantError, where

    bad_f = ~np.isfinite(F).all(axis=1)
    bad_j = ~np.isfinite(J).all(axis=(1, 2))
    if not (bad_f.all() or bad_j.any()):
        return
    what, bad = (("f is not finite", bad_f) if bad_f.any() else ("its Jacobian is not finite", bad_j))
    i = int(np.flatnonzero(bad)[0])
    fmt = lambda v: "[" + ", ".join(f"{x:.4g}" for x in np.atleast_1d(v)) + "]"  # noqa: E731
    src = f" ({system.source})" if system.source else ""
    raise PlantError(
        f"plant {system.name!r}{src}: f(t, x, u, params) [{where(system.f)}]: {what} at {int(bad.sum())} of "
        f"{len(bad)} points sampled for the Lipschitz estimate (Assumption 4.2), e.g. at t = {t[i]:.4g}, "
        f"x = {fmt(X[i])}, u = {fmt(U[i])}, where f = {fmt(F[i])}. Make f finite and differentiable "
        f"there (guard a division, a square root or a log with jnp.where; check the parameters), or sample "
        f"a smaller box than z ∈ [−{box:g}, {box:g}]ⁿ with [design] box = …") from None


@dataclass(frozen=True)
class LipschitzBox:
    """Where the Jacobian of f̄ is sampled for Assumption 4.2: z, u ∈ [−box, box], t ∈ [0, t_final]."""

    box: float = 10.0
    samples: int = 4096
    seed: int = 0
    t_final: float = 1.0


@dataclass(frozen=True)
class Lipschitz:
    """γ3, γ4 of (4.1): as given (None where not) and as sampled over `where`."""

    given3: float | None
    given4: float | None
    estimate3: float
    estimate4: float
    where: LipschitzBox

    @property
    def gamma3(self) -> float:
        return self.estimate3 if self.given3 is None else self.given3

    @property
    def gamma4(self) -> float:
        return self.estimate4 if self.given4 is None else self.given4

    @property
    def given(self) -> bool:
        return self.given3 is not None and self.given4 is not None

    @property
    def how(self) -> str:
        if self.given:
            return "given in [design]"
        b = self.where.box
        return (f"estimated: max ‖∂f̄/∂z‖₂ over {self.where.samples} samples of z ∈ [−{b:g}, {b:g}]ⁿ "
                "(an estimate, not a proof)")


def lipschitz_bounds(system: Plant, dec: Decoupled, gamma3: float | None = None,
                     gamma4: float | None = None, where: LipschitzBox = LipschitzBox()) -> Lipschitz:
    """γ3, γ4 for the conditions: the given ones, and the sampled estimates they are checked against."""
    w = where
    e3, e4 = lipschitz_estimate(system, dec, w.box, samples=w.samples, seed=w.seed, t_final=w.t_final)
    return Lipschitz(given3=gamma3, given4=gamma4, estimate3=e3, estimate4=e4, where=w)


@dataclass(frozen=True)
class Bounds:
    """γ1 … γ4 of Assumptions 4.6, 2.4 and 4.2 as the conditions use them, and how each was obtained
    (`as_dict()` is the report's `bounds`)."""

    gamma1: float
    gamma2: float
    gamma3: float
    gamma4: float
    gamma1_how: str = "Σ|cₖ| with D̄2 aₖ = Ē2 cₖ (Assumption 4.6)"
    gamma2_how: str = ""
    gamma34_how: str = ""
    box: float = 10.0

    def as_dict(self) -> dict:
        return dict(gamma1=self.gamma1, gamma1_how=self.gamma1_how, gamma2=self.gamma2,
                    gamma2_how=self.gamma2_how, gamma3=self.gamma3, gamma4=self.gamma4,
                    gamma34_how=self.gamma34_how, box=self.box)


@dataclass(frozen=True)
class ReachingMargins:
    """δ1, δ2 of (4.19) (bounds of ‖e1‖, ‖e2‖ after T_f) and η1 of (4.22) (the reaching rate of (4.27))."""

    delta1: float = 0.0
    delta2: float = 0.0
    eta1: float = 0.0


@dataclass(frozen=True)
class Certificate:
    """Assumption 4.4 for subsystem i: a Lyapunov pair of (4.7)–(4.8), or why there is none.

    stable: A0i of (4.6) is stable (else no pair is searched); pair: None where none was found;
    note: how it was searched or why it failed; extra: what the config's design.Qi gives, if set.
    """

    i: int
    stable: bool
    pair: synthesis.LyapunovPair | None
    note: str = ""
    extra: dict = field(default_factory=dict)


def _certificate(i: int, A0, C, E, F, Q_cfg, gamma: float) -> tuple[synthesis.LyapunovPair | None, str, dict]:
    """A certificate of (4.7)–(4.8) for subsystem i: lyap with the config's Q if it gives one
    for the config's F, else the LMI (which maximises μᵢ of (4.11)). Returns (pair, note, extra)."""
    extra: dict = {}
    note = ""
    if Q_cfg is not None:
        Q = _2d(Q_cfg)
        P = synthesis.lyap(A0, Q)
        F_ls, res_ls = synthesis.output_gain(P, C, E)
        pair = synthesis.certify(A0, C, E, P, F, method=f"lyap (4.7) with design.Q{i}")
        extra = dict(Q_config=Q, P_from_Q=P, F_least_squares=F_ls, residual_least_squares=res_ls,
                     residual_with_F=pair.residual, eig_Q_config=np.linalg.eigvalsh(0.5 * (Q + Q.T)))
        if pair.ok:
            return pair, note, extra
        note = (f"design.Q{i} = {mat(Q)} gives P{i} = {mat(P)} (eig {mat(pair.eig_P)}), whose (4.8) residual "
                f"with F{i} = {mat(F)} is {pair.residual:.2g} (least squares F{i} = {mat(F_ls)}, residual "
                f"{res_ls:.2g}); searched another P{i} by LMI")
    try:
        pair = synthesis.constrained_lyap(A0, C, E, F=F, gamma=gamma)
    except AssumptionError as exc:
        if gamma <= 0:
            return None, (note + "; " if note else "") + str(exc), extra
        try:  # Assumption 4.4 asks for a P only: the μ-maximising LMI can fail numerically where one exists
            pair = synthesis.constrained_lyap(A0, C, E, F=F, gamma=0.0)
        except AssumptionError:
            return None, (note + "; " if note else "") + str(exc), extra
        note = (note + "; " if note else "") + f"found without maximising μ{i} (the LMI with γ = {gamma:.4g} failed)"
    return pair, note, extra


def lyapunov_certificates(design: Design, dec: Decoupled, gamma3: float, gamma4: float,
                          Q1=None, Q2=None, known=(None, None)) -> tuple[Certificate, Certificate]:
    """Assumption 4.4, (4.7)–(4.8), per subsystem: P_i > 0 with A0iᵀP_i + P_iA0i = −Q_i < 0 and
    P_iĒ_i = C̄_iiᵀF_iᵀ for the design's L_i, F_i. With Q_i given, lyap(A0i, Q_i) is tried first;
    otherwise (or if that P_i misses (4.8)) an LMI finds P_i, maximising μ_i of (4.11) for γ3, γ4."""
    A01, A02 = observer_matrices(design, dec)
    out = []
    for i, A0, Cii, Eii, Fi, Qi, g in ((1, A01, dec.C11, dec.E1, design.F1, Q1, gamma3),
                                       (2, A02, dec.C22, dec.E2, design.F2, Q2, gamma4)):
        if not _eigs(A0).real.max() < 0:
            out.append(Certificate(i, stable=False, pair=None))
            continue
        pk = known[i - 1]
        if pk is not None and pk.ok:  # the synthesized gains' own certificate (already verified)
            out.append(Certificate(i, stable=True, pair=pk, note="the certificate the gains were synthesized with"))
            continue
        pair, note, extra = _certificate(i, A0, Cii, Eii, _2d(Fi), Qi, g)
        out.append(Certificate(i, stable=True, pair=pair, note=note, extra=extra))
    return tuple(out)


# ----------------------------------------------------------------------------- report data


def decoupling_table(dec: Decoupled) -> dict:
    """The blocks of (3.8)–(3.10), for the report."""
    return dict(method=dec.method, T=dec.T, S=dec.S, A11=dec.A11, A12=dec.A12, A21=dec.A21,
                A22=dec.A22, B1=dec.B1, B2=dec.B2, E1=dec.E1, E2=dec.E2, D2=dec.D2,
                C11=dec.C11, C22=dec.C22)


def gain_table(design: Design, dec: Decoupled, poles1=None, poles2=None) -> dict:
    """L1, L2, F1, F2 and the poles of A01, A02 (4.6); where target poles are given, the gain
    place() gives for them and how far the design's gain is from it."""
    L1, L2, F1, F2 = (_2d(x) for x in (design.L1, design.L2, design.F1, design.F2))
    A01, A02 = observer_matrices(design, dec)
    gains = dict(L1=L1, L2=L2, F1=F1, F2=F2, eig_A01=_eigs(A01), eig_A02=_eigs(A02))
    for i, poles, Aii, Cii, Lc in ((1, poles1, dec.A11, dec.C11, L1), (2, poles2, dec.A22, dec.C22, L2)):
        if poles is None:
            continue
        try:
            Lp = synthesis.place(Aii, Cii, poles)
            gains[f"L{i}_from_poles"] = Lp
            gains[f"L{i}_from_poles_diff"] = float(np.max(np.abs(Lp - Lc)))
        except (AssumptionError, ValueError) as exc:
            gains[f"L{i}_from_poles_error"] = str(exc)
        gains[f"poles{i}"] = np.asarray(poles, float)
    return gains


def certificate_table(certs) -> dict:
    """The certificates of Assumption 4.4 by subsystem ("1", "2"), for the report; none for an
    unstable A0i."""
    table = {}
    for c in certs:
        if not c.stable:
            continue
        if c.pair is None:
            table[str(c.i)] = dict(found=False, reason=c.note, **c.extra)
            continue
        p = c.pair
        table[str(c.i)] = dict(found=True, method=p.method, P=p.P, Q=p.Q, F=p.F, residual=p.residual,
                               eig_P=p.eig_P, eig_Q=p.eig_Q, note=c.note, **c.extra)
    return table


def lemma_4_7_values(dec: Decoupled, certs, bounds: Bounds) -> dict | None:
    """(4.11): μ1 = λmin(Q1) − 2γ3λmax(P1), μ2 = λmin(Q2) − 2γ4λmax(P2),
    μ3 = λmax(P1)(γ3 + ‖Ā12‖), μ4 = λmax(P2)(γ4 + ‖Ā21‖); None without both certificates."""
    if any(c.pair is None for c in certs):
        return None
    p1, p2 = certs[0].pair, certs[1].pair
    g3, g4 = bounds.gamma3, bounds.gamma4
    nA12, nA21 = _norm(dec.A12), _norm(dec.A21)
    lp1, lp2 = p1.eig_P[-1], p2.eig_P[-1]
    mu1 = p1.eig_Q[0] - 2 * g3 * lp1
    mu2 = p2.eig_Q[0] - 2 * g4 * lp2
    mu3 = lp1 * (g3 + nA12)
    mu4 = lp2 * (g4 + nA21)
    lhs = math.sqrt(mu1 * mu2) if mu1 > 0 and mu2 > 0 else float("nan")
    return dict(mu1=mu1, mu2=mu2, mu3=mu3, mu4=mu4, sqrt_mu1_mu2=lhs, norm_A12=nA12, norm_A21=nA21,
                lambda_min_Q1=p1.eig_Q[0], lambda_max_P1=lp1, lambda_min_Q2=p2.eig_Q[0], lambda_max_P2=lp2)


def reaching_values(design: Design, dec: Decoupled, bounds: Bounds, margins: ReachingMargins) -> dict:
    """(4.21): μ5 = ‖F1C̄11‖((‖A01‖ + γ3)δ1 + (‖Ā12‖ + γ3)δ2) + γ2·Ē1ᵀP1Ē1, with Ē1ᵀP1Ē1 = F1C̄11Ē1
    = m1 under (4.8); and the sliding gains m1, m2 (`schemes.sliding_gains`)."""
    A01, _ = observer_matrices(design, dec)
    m1, m2 = sliding_gains(design, dec)
    g3, d1, d2 = bounds.gamma3, margins.delta1, margins.delta2
    mu5 = _norm(_2d(design.F1) @ dec.C11) * ((_norm(A01) + g3) * d1 + (_norm(dec.A12) + g3) * d2) + bounds.gamma2 * m1
    return dict(mu5=mu5, m1=m1, m2=m2, delta1=d1, delta2=d2, eta1=margins.eta1)


def stability_table(design: Design, dec: Decoupled, scheme: str, dt: float) -> dict:
    """The boundary-layer rates |λ| = m·slope (ρ1m1/δ3, ρ2m2/δ4 for the paper's law) and, for each
    scheme that has a limit under the design's law, the largest stable dt (`schemes.stability_ratio`)."""
    lam1, lam2 = (float(r) for r in stability_ratio(design, dec, 1.0))
    limits = {}
    for name, s in SCHEMES.items():
        lim = s.stability_limit(design.law)
        if lim is None:
            continue
        v = dict(dt_max_sigma1=lim / lam1 if lam1 else math.inf, dt_max_sigma2=lim / lam2 if lam2 else math.inf,
                 limit=lim)
        v["dt_max"] = min(v["dt_max_sigma1"], v["dt_max_sigma2"])
        limits[name] = v
    return dict(scheme=scheme, dt=dt, lambda_sigma1=lam1, lambda_sigma2=lam2, limits=limits)


# ----------------------------------------------------------------------------- the checks, by section


def section_2_checks(system: Plant) -> list[Check]:
    """Section 2: n > p > q for (2.1)–(2.2); Assumption 2.1: D has full column rank q and
    rank(CD) = rank(D); Assumption 2.3: (A, C) is observable."""
    m = system.matrices()
    A, C, D = m["A"], m["C"], m["D"]
    n, p, q = A.shape[0], C.shape[0], D.shape[1]
    ok = n > p > q
    out = [Check("Section 2: n > p > q", HOLDS if ok else FAILS, True, f"n = {n}, p = {p}, q = {q}",
                 dict(n=n, p=p, q=q))]
    try:
        check_assumption_2_1(D, C)
        out.append(Check("Assumption 2.1", HOLDS, True,
                         f"rank(D) = {np.linalg.matrix_rank(D)} = q, rank(CD) = {np.linalg.matrix_rank(C @ D)} = rank(D)"))
    except AssumptionError as exc:
        out.append(Check("Assumption 2.1", FAILS, True, str(exc)))
    obs = is_observable(A, C)
    rank_o = int(np.linalg.matrix_rank(synthesis.obsv(A, C)))
    out.append(Check("Assumption 2.3", HOLDS if obs else FAILS, True,
                     f"(A, C) {'is' if obs else 'is not'} observable: rank obsv(A, C) = {rank_o}, n = {n}",
                     dict(rank_obsv=rank_o)))
    return out


def section_3_checks(dec: Decoupled | None = None, error: AssumptionError | None = None) -> list[Check]:
    """Section 3: T, S with TD = [0; D̄2] and SCT⁻¹ = diag(C̄11, C̄22) (3.7)–(3.10), Ē1 ≠ 0;
    Assumption 4.1: (Ā11, C̄11) and (Ā22, C̄22) observable. From what `decouple` gave: the
    decoupled system `dec`, or the AssumptionError it raised (`error`), which names the first failure."""
    if error is None:
        return [Check("Section 3: decoupling", HOLDS, True,
                      f"method {dec.method!r}: TD = [0; D̄2], SCT⁻¹ = diag(C̄11, C̄22), Ē1 = {mat(dec.E1)} ≠ 0"),
                Check("Assumption 4.1", HOLDS, True, "(Ā11, C̄11) and (Ā22, C̄22) are observable")]
    msg = str(error)
    if isinstance(error, FamilyError):  # no decoupling works: each failing condition under its own name
        fam = {c.name for c in error.search.family_failures}
        verdict = error.search.verdict
        out = [Check("Section 3: decoupling", FAILS if E1_NONZERO in fam else HOLDS, True,
                     msg if E1_NONZERO in fam else "T, S exist, but no member of the family meets every condition: "
                     + verdict),
               Check("Assumption 4.1", FAILS if OBS_1 in fam else HOLDS, True,
                     msg if OBS_1 in fam else "(Ā11, C̄11) observable for every decoupling; (Ā22, C̄22) too")]
        if REL_DEGREE in fam:
            out.append(Check(RELATIVE_DEGREE_1, FAILS, True, "the fault does not act directly on the measured outputs "
                             f"of the disturbance-free subsystem, for any decoupling: {verdict}"))
        if ZEROS_1 in fam:
            out.append(Check("Assumption 4.4, subsystem 1", FAILS, True, verdict))
        return out
    if msg.startswith("Assumption 4.1"):
        return [Check("Section 3: decoupling", HOLDS, True, "T, S found"), Check("Assumption 4.1", FAILS, True, msg)]
    return [Check("Section 3: decoupling", FAILS, True, msg)]


def _elsewhere(family) -> str:
    """Where this decoupling fails a condition that another member meets: which one, to use instead."""
    if family is None or family.member is None or family.member.label == "given":
        return ""
    mb = family.member
    return (f". Another decoupling passes: system.decoupling = \"auto\" (the default) chooses the {mb.label} "
            f"member T = {mat(mb.T)}, S = {mat(mb.S)}")


def fault_path_checks(dec: Decoupled, family=None) -> list[Check]:
    """What the scheme needs of the fault's path after the decoupling, in the plant's terms:

    * Ē2 ≠ 0: the fault must reach the disturbance subsystem (3.10). There the second observer
      (4.3) injects along Ē2 and the disturbance is matched to it (Assumption 4.6, D̄2d = Ē2d̄); with
      Ē2 = 0, (4.8) P2Ē2 = C̄22ᵀF2ᵀ forces F2 = 0 and the second observer has no injection at all.
    * C̄11Ē1 ≠ 0: the fault must act directly on the measured outputs v1 of the disturbance-free
      subsystem (relative degree one from f_a to v1); otherwise (4.8) has no solution
      (P1Ē1 = C̄11ᵀF1ᵀ gives Ē1ᵀP1Ē1 = F1C̄11Ē1 = 0 with P1 > 0 and Ē1 ≠ 0), and σ1 does not see f_a."""
    e2 = np.asarray(dec.E2, float).reshape(-1)
    ce = np.asarray(dec.C11 @ np.asarray(dec.E1, float).reshape(-1))
    tol = 1e-9 * max(1.0, float(np.abs(dec.T).max()))
    out = []
    if np.linalg.norm(e2) > tol:
        out.append(Check(FAULT_REACHES_2, HOLDS, True, f"Ē2 = {mat(e2)}"))
    else:
        out.append(Check(FAULT_REACHES_2, FAILS, True,
                         "the fault does not reach the disturbance subsystem: Ē2 = 0, i.e. the fault direction E "
                         "has no component along the measured disturbance channel CD (z2 = MCx, (3.10)); the "
                         "second observer (4.3) then has nothing to inject (F2 must be 0 by (4.8)) and the "
                         "disturbance cannot be matched to the fault (Assumption 4.6)" + (_elsewhere(family) or
                         ". The scheme needs a fault that also acts on the states the disturbance drives, as seen by "
                         "the outputs")))
    if np.linalg.norm(ce) > tol:
        out.append(Check(RELATIVE_DEGREE_1, HOLDS, True, f"C̄11Ē1 = {mat(ce)}"))
    else:
        out.append(Check(RELATIVE_DEGREE_1, FAILS, True,
                         f"the fault does not act directly on the measured outputs of the disturbance-free "
                         f"subsystem: C̄11Ē1 = 0 (Ē1 = {mat(dec.E1)}, C̄11 = {mat(dec.C11)}), so f_a reaches "
                         "v1 = C̄11z1 only through integrators (relative degree above one) and no F1 meets "
                         "(4.8). The scheme needs the fault to drive a measured state (or combination) "
                         "directly: measure the state the actuator acts on, or a combination of it"))
    return out


def observer_gain_checks(design: Design, dec: Decoupled) -> list[Check]:
    """(4.6): A01 = Ā11 − L1C̄11 and A02 = Ā22 − L2C̄22 are stable."""
    out = []
    for i, A0 in enumerate(observer_matrices(design, dec), 1):
        ev = _eigs(A0)
        ok = bool(ev.real.max() < 0)
        out.append(Check(f"(4.6) A0{i} stable", HOLDS if ok else FAILS, True,
                         f"eig(A0{i}) = eig(Ā{i}{i} − L{i}C̄{i}{i}) = {mat(ev)}", dict(eig=ev)))
    return out


def lipschitz_checks(lip: Lipschitz, rtol: float = 1e-9) -> list[Check]:
    """Assumption 4.2, (4.1): ‖f̄1(z) − f̄1(ẑ)‖ ≤ γ3‖z − ẑ‖ and ‖f̄2(z) − f̄2(ẑ)‖ ≤ γ4‖z − ẑ‖.

    A sampled ‖∂f̄ᵢ/∂z‖₂ is a lower bound of the Lipschitz constant over the box, so a given γ below
    it fails the assumption there; a given γ at or above every sample holds as far as sampling can
    tell; an estimated γ is not checked (it is the sample itself)."""
    g3, g4 = lip.gamma3, lip.gamma4
    b = lip.where.box
    head = f"γ3 = {num(g3)}, γ4 = {num(g4)}: {lip.how}"
    values = dict(gamma3=g3, gamma4=g4)
    name = "Assumption 4.2 (Lipschitz γ3, γ4)"
    if lip.given3 is None and lip.given4 is None:
        return [Check(name, NOT_CHECKED, False, head, values)]
    values.update(gamma3_estimate=lip.estimate3, gamma4_estimate=lip.estimate4)
    below = [(k, given, est) for k, given, est in ((3, lip.given3, lip.estimate3), (4, lip.given4, lip.estimate4))
             if given is not None and given < est * (1 - rtol)]
    if below:
        why = "; ".join(f"the given γ{k} = {num(g)} is below ‖∂f̄{k - 2}/∂z‖₂ = {num(e)}, sampled over z ∈ "
                        f"[−{b:g}, {b:g}]ⁿ" for k, g, e in below)
        return [Check(name, FAILS, False,
                      f"{head}; Assumption 4.2 fails: {why}, so (4.1) does not hold with it there "
                      "(a sampled ‖∂f̄/∂z‖₂ is a lower bound of the Lipschitz constant)", values)]
    if not lip.given:
        return [Check(name, NOT_CHECKED, False, head, values)]
    return [Check(name, HOLDS, False,
                  f"{head}, at or above the sampled max ‖∂f̄1/∂z‖₂ = {num(lip.estimate3)}, ‖∂f̄2/∂z‖₂ = "
                  f"{num(lip.estimate4)} over z ∈ [−{b:g}, {b:g}]ⁿ", values)]


def lyapunov_checks(certs) -> list[Check]:
    """Assumption 4.4: P_i > 0 with (4.7) A0iᵀP_i + P_iA0i = −Q_i and (4.8) P_iĒ_i = C̄_iiᵀF_iᵀ, per
    subsystem (blocking), and Q_i > 0 for the Q_i of the certificate or the one given (warning)."""
    out = []
    for c in certs:
        i, pair = c.i, c.pair
        name = f"Assumption 4.4, subsystem {i}"
        if not c.stable:
            out += [Check(name, FAILS, True, f"A0{i} is not stable (4.6), so no P{i} > 0 has A0{i}ᵀP{i} + P{i}A0{i} < 0"),
                    Check(f"Q{i} > 0", NOT_CHECKED, False, f"needs a stable A0{i}")]
            continue
        if pair is None:
            out += [Check(name, FAILS, True, c.note), Check(f"Q{i} > 0", NOT_CHECKED, False, f"no certificate P{i}")]
            continue
        out.append(Check(name, HOLDS, True,
                         f"P{i} = {mat(pair.P)} > 0 (eig {mat(pair.eig_P)}), P{i}Ē{i} = C̄{i}{i}ᵀF{i}ᵀ with "
                         f"F{i} = {mat(pair.F)}: residual {pair.residual:.2g} ({pair.method})"
                         + (f"; {c.note}" if c.note else ""),
                         dict(residual=pair.residual, min_eig_P=pair.eig_P[0])))
        if "Q_config" in c.extra and not pair.method.startswith("lyap"):
            eq = c.extra["eig_Q_config"]
            out.append(Check(f"Q{i} > 0", HOLDS if eq[0] > 0 else FAILS, False,
                             f"design.Q{i} has eigenvalues {mat(eq)} but is not the Q of a certificate "
                             f"for F{i}; the LMI's Q{i} = {mat(pair.Q)} has eigenvalues {mat(pair.eig_Q)}",
                             dict(min_eig=eq[0])))
        else:
            out.append(Check(f"Q{i} > 0", HOLDS if pair.eig_Q[0] > 0 else FAILS, False,
                             f"Q{i} = {mat(pair.Q)}, eigenvalues {mat(pair.eig_Q)}", dict(min_eig=pair.eig_Q[0])))
    return out


def matching_checks(dec: Decoupled, match: Matching) -> list[Check]:
    """Assumption 4.6: D̄2d(t) = Ē2d̄(t) with ‖d̄(t)‖ ≤ γ1 (`disturbance_matching`)."""
    if match.holds:
        detail = f"D̄2 d = Ē2 d̄ with d̄ = Σ cₖ sin(…), c = {mat(match.c)}, |d̄| ≤ γ1 = {num(match.gamma1)}"
    else:
        detail = (f"D̄2 d(t) is not along Ē2 = {mat(dec.E2)} (relative residual {match.residual:.2g}): the "
                  "disturbance is unmatched and (4.13) has no γ1")
    return [Check("Assumption 4.6 (matching)", HOLDS if match.holds else FAILS, False, detail,
                  dict(residual=match.residual, gamma1=match.gamma1))]


def lemma_4_7_checks(dec: Decoupled, certs, bounds: Bounds) -> list[Check]:
    """Lemma 4.7, with μ1 … μ4 of (4.11): μ1 > 0, μ2 > 0 and √(μ1μ2) > μ3 + μ4."""
    mu = lemma_4_7_values(dec, certs, bounds)
    names = ("Lemma 4.7: μ1 > 0", "Lemma 4.7: μ2 > 0", "Lemma 4.7: √(μ1μ2) > μ3 + μ4")
    if mu is None:
        return not_checked(((nm, False) for nm in names), "needs the certificates P1, P2 of Assumption 4.4")
    g3, g4 = bounds.gamma3, bounds.gamma4
    mu1, mu2, mu3, mu4, lhs = mu["mu1"], mu["mu2"], mu["mu3"], mu["mu4"], mu["sqrt_mu1_mu2"]
    out = [Check(names[0], HOLDS if mu1 > 0 else FAILS, False,
                 f"μ1 = λmin(Q1) − 2γ3λmax(P1) = {num(mu['lambda_min_Q1'])} − 2·{num(g3)}·{num(mu['lambda_max_P1'])} "
                 f"= {num(mu1)}", dict(mu1=mu1)),
           Check(names[1], HOLDS if mu2 > 0 else FAILS, False,
                 f"μ2 = λmin(Q2) − 2γ4λmax(P2) = {num(mu['lambda_min_Q2'])} − 2·{num(g4)}·{num(mu['lambda_max_P2'])} "
                 f"= {num(mu2)}", dict(mu2=mu2))]
    if mu1 > 0 and mu2 > 0:
        out.append(Check(names[2], HOLDS if lhs > mu3 + mu4 else FAILS, False,
                         f"√(μ1μ2) = {num(lhs)} vs μ3 + μ4 = {num(mu3)} + {num(mu4)} = {num(mu3 + mu4)} "
                         f"(μ3 = λmax(P1)(γ3 + ‖Ā12‖), μ4 = λmax(P2)(γ4 + ‖Ā21‖), ‖Ā12‖ = {num(mu['norm_A12'])}, "
                         f"‖Ā21‖ = {num(mu['norm_A21'])})", dict(lhs=lhs, rhs=mu3 + mu4)))
    else:
        out.append(Check(names[2], NOT_CHECKED, False, "needs μ1 > 0 and μ2 > 0"))
    return out


def switching_gain_checks(design: Design, bounds: Bounds, match: Matching, fault_kind: str = "",
                          fault_params: dict | None = None) -> list[Check]:
    """Lemma 4.7: (4.12) ρ1 > γ2 and (4.13) ρ2 > γ1 + γ2 (γ1 needs the matching of Assumption 4.6).
    For a growing exp_sin fault (`fault_params` as `signals.FAULTS` takes them) a failing (4.12)
    says from when the envelope exceeds ρ1."""
    rho1, rho2 = design.rho1, design.rho2
    g1, g2 = bounds.gamma1, bounds.gamma2
    det = f"ρ1 = {num(rho1)}, γ2 = {num(g2)} ({bounds.gamma2_how})"
    f = fault_params or {}
    if rho1 <= g2 and fault_kind == "exp_sin" and f.get("growth", 0.0) > 0:
        a = abs(f["amplitude"])
        t_out = math.log(rho1 / a) / f["growth"] if a > 0 else 0.0
        det += f"; the fault's envelope exceeds ρ1 from t ≈ {t_out:.3g} s"
    out = [Check("(4.12) ρ1 > γ2", HOLDS if rho1 > g2 else FAILS, False, det, dict(rho1=rho1, gamma2=g2))]
    if match.holds:
        out.append(Check("(4.13) ρ2 > γ1 + γ2", HOLDS if rho2 > g1 + g2 else FAILS, False,
                         f"ρ2 = {num(rho2)}, γ1 + γ2 = {num(g1)} + {num(g2)} = {num(g1 + g2)}",
                         dict(rho2=rho2, gamma1=g1, gamma2=g2)))
    else:
        out.append(Check("(4.13) ρ2 > γ1 + γ2", NOT_CHECKED, False, "needs the matching of Assumption 4.6 (no γ1)"))
    return out


def reaching_checks(design: Design, dec: Decoupled, bounds: Bounds, margins: ReachingMargins) -> list[Check]:
    """Lemma 4.9: given (4.19) ‖e1‖ ≤ δ1, ‖e2‖ ≤ δ2, σ1 of (4.20) reaches the sliding surface if
    (4.22) ρ1 ≥ (μ5 + η1)/(Ē1ᵀP1Ē1), μ5 of (4.21); strictly when η1 = 0 (η1 → 0⁺)."""
    v = reaching_values(design, dec, bounds, margins)
    mu5, m1, eta1 = v["mu5"], v["m1"], margins.eta1
    rho1 = design.rho1
    name = "(4.22) ρ1 ≥ (μ5 + η1)/(Ē1ᵀP1Ē1)"
    if m1 <= 0:
        return [Check(name, FAILS, False,
                      f"Ē1ᵀP1Ē1 = F1C̄11Ē1 = {num(m1)} ≤ 0: no ρ1 drives σ1 to the sliding surface", dict(m1=m1))]
    need = (mu5 + eta1) / m1
    ok = rho1 > need if eta1 == 0 else rho1 >= need
    return [Check(name, HOLDS if ok else FAILS, False,
                  f"ρ1 = {num(rho1)} vs (μ5 + η1)/(Ē1ᵀP1Ē1) = ({num(mu5)} + {num(eta1)})/{num(m1)} = {num(need)} "
                  f"with δ1 = {num(margins.delta1)}, δ2 = {num(margins.delta2)} (4.19)"
                  + (", η1 → 0⁺" if eta1 == 0 else ""), dict(rho1=rho1, required=need, mu5=mu5))]


@dataclass(frozen=True)
class TrackRates:
    """C₁ ≥ |ḟ_a| and C₂ ≥ |ḟ_a + d̄̇|: how fast what each injection must track moves (on the
    sliding surface w₁ → f_a and w₂ → f_a + d̄ under the matching of Assumption 4.6), and how."""

    c1: float
    c2: float
    how: str


RATE_MARGIN = 1.5  # on a rate estimated from one nominal run: what one run shows is a lower bound


def _fault_trace(exp: Experiment):
    """t, f_a(t) of a nominal run of the config, every step recorded. f_a does not depend on the
    observer, so the run uses the smooth law (4.4) and the gains synthesized for the config: it needs no
    super-twisting gains (which this trace serves to propose)."""
    import jax

    o = exp.cfg.observer
    gains = {k: np.asarray(v).tolist() for k, v in (exp.proposal.gains.items() if exp.proposal is not None else ())
             if getattr(o, k) is None}
    run = Experiment(exp.cfg.with_observer(injection="smooth", **gains))
    with float64():
        _, tr = jax.jit(run.simulator(record_every=1))(run.base_params())
    return np.asarray(tr["t"]), np.asarray(tr["fault"])


def track_rates(exp: Experiment, match: Matching, c1: float | None = None, c2: float | None = None,
                floors: tuple = (0.0, 0.0), margin: float = 1.0) -> TrackRates:
    """C₁, C₂ as given, else estimated: C₁ = margin × max |Δf_a|/dt over a nominal run of the
    config (every step recorded; the jump at the onset t₀ left out), C₂ = C₁ + Σₖ|cₖ|ωₖ from the
    matched disturbance d̄ = Σₖ cₖ sin(ωₖt + φₖ). An estimate is raised to `floors`. An estimate from
    one run, not a proof: a given design's gains are checked against it as it is (margin 1), and
    gains are proposed (`_propose_st`) for RATE_MARGIN times it, raised to the floors of
    `rate_floors` (a step has ḟ_a = 0 after its jump: gains for C = 0 would be k = 0)."""
    how = []
    if c1 is None:
        t, f = _fault_trace(exp)
        rate = np.abs(np.diff(f)) / np.diff(t)
        after = t[1:] > exp.cfg.fault.t0 + 2 * exp.cfg.solver.dt
        c1 = margin * (float(np.max(rate[after])) if after.any() else 0.0)
        how.append("C₁ = " + ("" if margin == 1 else f"{margin:g} × ") + "max |Δf_a/dt| of a nominal run (an estimate)")
        if c1 < floors[0]:
            c1 = floors[0]
            how.append("raised to γ₂·|Re λ| of the slowest pole of A01 (a jump tracked over the observer's time constant)")
    if c2 is None:
        freq = np.abs(np.atleast_2d(np.asarray(exp.cfg.disturbance.frequency, float)))
        c2 = c1 + (float(np.sum(np.abs(match.c) * freq[0])) if match.holds and match.c.size else math.inf)
        how.append("C₂ = C₁ + Σ|cₖ|ωₖ of the matched disturbance")
        if c2 < floors[1]:
            c2 = floors[1]
            how.append("raised to γ₂·|Re λ| of the slowest pole of A02")
    return TrackRates(c1=c1, c2=c2, how="; ".join(how) or "as given in [design]")


def rate_floors(gamma2: float, A01, A02) -> tuple[float, float]:
    """γ₂·|Re λ|ₘᵢₙ(A0ᵢ), i = 1, 2 (γ₂ = 1 in the fault's unit where there is no fault): the rate of
    a jump of the fault's size spread over the slowest time constant of observer i."""
    g = gamma2 if gamma2 > 0 else 1.0
    return tuple(g * float(np.min(np.abs(_eigs(A0).real))) for A0 in (A01, A02))


def propose_super_twisting(m: tuple, rates: TrackRates) -> dict:
    """k₁, k₂ ([for w₁, for w₂]) meeting Levant's condition for C₁, C₂ (`synthesis.levant_gains`)."""
    k = [synthesis.levant_gains(mi, ci) for mi, ci in zip(m, (rates.c1, rates.c2))]
    return dict(k1=[k[0][0], k[1][0]], k2=[k[0][1], k[1][1]], C1=rates.c1, C2=rates.c2, m=list(m), how=rates.how)


def _levant_text(m: float, c: float) -> str:
    if c <= 0:
        return "for C = 0 any k1, k2 > 0 meet it"
    k1, k2 = synthesis.levant_gains(m, c)
    return f"gains that meet it for this C: k1 = {num(k1)}, k2 = {num(k2)}"


def super_twisting_checks(design: Design, dec: Decoupled, rates: TrackRates) -> list[Check]:
    """Levant's sufficient condition for the super-twisting law (Levant, "Robust exact
    differentiation via sliding mode technique", Automatica 34(3), 1998, (5)): on the sliding
    variable scaled by mᵢ = FᵢC̄ᵢᵢĒᵢ, σ̇ᵢ/mᵢ = wᵢ − (what wᵢ tracks) + decaying terms, so with
    λ = k₁√mᵢ, α = k₂ and C ≥ |d/dt| of what wᵢ tracks, finite-time convergence needs α > C and
    λ² ≥ 4C(α + C)/(α − C). A choice that meets it, `synthesis.levant_gains`, is stated for the
    bound used (Levant's practical α = 1.1C, λ = 1.5√C does not meet it)."""
    out = []
    for i, (m, c) in enumerate(zip(sliding_gains(design, dec), (rates.c1, rates.c2))):
        k1, k2 = float(design.k1[i]), float(design.k2[i])
        name = f"super-twisting gains, w{i + 1} (Levant 1998)"
        if m <= 0 or not math.isfinite(c):
            out.append(Check(name, NOT_CHECKED, False, f"needs m{i + 1} > 0 and a finite C{i + 1} ({rates.how})"))
            continue
        need = 4 * c * (k2 + c) / (k2 - c) if k2 > c else math.inf
        ok = k2 > c and k1 * k1 * m >= need
        out.append(Check(name, HOLDS if ok else FAILS, False,
                         f"k2 = {num(k2)} vs C{i + 1} = {num(c)}; k1²m{i + 1} = {num(k1 * k1 * m)} vs "
                         f"4C(k2 + C)/(k2 − C) = {num(need)} ({rates.how}); "
                         + _levant_text(m, c),
                         dict(k1=k1, k2=k2, C=c, m=m, required_k1_sq_m=need)))
    return out


def stability_checks(design: Design, dec: Decoupled, scheme: str, dt: float) -> list[Check]:
    """The explicit schemes' limit: inside the boundary layer σ̇ ≈ −(m·slope)σ (ρm/δ for the
    paper's law), so an explicit step is stable only for dt·ρm/δ below the scheme's limit
    (`schemes.stability_ratio`, the module docstring of smojax/dynamics/schemes.py); a scheme that solves the
    injection implicitly has no such limit."""
    tab = stability_table(design, dec, scheme, dt)
    lam1, lam2 = tab["lambda_sigma1"], tab["lambda_sigma2"]
    limits_txt = ", ".join(f"{sch} dt < {num(v['dt_max'], 3)}" for sch, v in tab["limits"].items())
    rates = f"(|λ| = ρ1m1/δ3 = {num(lam1)}, ρ2m2/δ4 = {num(lam2)} s⁻¹)"
    lim = SCHEMES[scheme].stability_limit(design.law)
    name = "explicit-scheme stability"
    if lim is None:
        return [Check(name, HOLDS, False,
                      f"{scheme} solves the injection implicitly and has no such limit; the explicit schemes "
                      f"would need {limits_txt} {rates}", dict(dt=dt))]
    ok = max(float(r) for r in stability_ratio(design, dec, dt)) < lim
    return [Check(name, HOLDS if ok else FAILS, False, f"{scheme} at dt = {num(dt)}: needs {limits_txt} {rates}",
                  dict(dt=dt))]


# ----------------------------------------------------------------------------- from a config


def _propose_st(exp: Experiment, dec: Decoupled, dz) -> dict:
    """Super-twisting gains for a config that leaves k1 or k2 out (`propose_super_twisting`): m_i
    and the poles of A0i from the config's (or the synthesized) L_i, F_i, C_i from [design]
    track_rate1/2 or estimated (`track_rates`), never below the floors of `rate_floors`."""
    gains = exp.proposal.gains if exp.proposal is not None else {}
    L1, L2, F1, F2 = (_2d(getattr(exp.cfg.observer, k) if getattr(exp.cfg.observer, k) is not None else gains[k])
                      for k in ("L1", "L2", "F1", "F2"))
    m = (float((F1 @ dec.C11 @ dec.E1).squeeze()), float((F2 @ dec.C22 @ dec.E2).squeeze()))
    fault = exp.cfg.fault
    g2, _ = FAULTS[fault.kind].bound(fault_params(exp.cfg), exp.cfg.solver.t_final)
    floors = rate_floors(float(g2), dec.A11 - L1 @ dec.C11, dec.A22 - L2 @ dec.C22)
    match = disturbance_matching(dec, exp.cfg.disturbance.amplitude)
    rates = track_rates(exp, match, dz.track_rate1, dz.track_rate2, floors, RATE_MARGIN)
    return propose_super_twisting(m, rates)


def check_design(cfg: Config) -> DesignReport:
    """Check the design of a validated config against Sections 2–4 (see the module docstring).
    `report.config` is the config with what the design fills in (synthesized L, F; proposed k1, k2):
    the one to run."""
    exp = Experiment(cfg)
    system = exp.system
    dz = cfg.design
    checks: list[Check] = []
    report = DesignReport(name=cfg.name, system=system.name, decoupling={}, gains={},
                          certificates={}, bounds={}, mu={}, stability={}, checks=checks, config=cfg)

    checks += section_2_checks(system)
    if any(c.status == FAILS for c in checks if c.name in ("Section 2: n > p > q", "Assumption 2.1")):
        checks += not_checked(LATER_CHECKS, "needs Section 2 and Assumption 2.1")
        return report
    family = exp.family
    report.search = family.as_dict()
    if family.member is None:
        d = system.describe()
        report.sensors = [x.as_dict() for x in sensor_sets(system.matrices(), d["states"], d["outputs"],
                                                            dz.candidate_outputs, cfg.disturbance.amplitude)]
    try:
        dec = exp.decoupled
    except AssumptionError as exc:
        checks += section_3_checks(error=exc)
        why = ("no decoupling meets the structural conditions" if isinstance(exc, FamilyError) else
               "needs Assumption 4.1" if report.check("Section 3: decoupling").status == HOLDS
               else "needs the decoupling of Section 3")
        done = {c.name for c in checks}
        checks += not_checked([(nm, b) for nm, b in LATER_CHECKS if nm not in done], why)
        return report
    checks += section_3_checks(dec)
    report.decoupling = decoupling_table(dec)
    checks += fault_path_checks(dec, family)
    if exp.synthesizes:
        failed = [c.name for c in checks if c.status == FAILS and c.blocking]
        if failed:
            checks += not_checked([(nm, b) for nm, b in LATER_CHECKS if nm not in {c.name for c in checks}],
                                  f"the gains are synthesized, which needs {', '.join(failed)}")
            return report
        try:
            prop = exp.proposal
        except AssumptionError as exc:
            checks.append(Check(SYNTHESIS, FAILS, True, f"no gains could be synthesized: {exc}"))
            checks += not_checked([(nm, b) for nm, b in LATER_CHECKS if nm not in {c.name for c in checks}],
                                  "needs synthesized gains")
            return report
        checks.append(Check(SYNTHESIS, HOLDS, True, prop.how))
        report.proposal = dict(how=prop.how, gains=prop.gains, poles1=_eigs(np.diag(prop.poles[0])),
                               poles2=_eigs(np.diag(prop.poles[1])))
    else:
        rec = dz.synthesized
        checks.append(Check(SYNTHESIS, NOT_CHECKED, True,
                            f"the config gives L1, F1, L2, F2, synthesized by smojax earlier: {rec}" if rec
                            else "the config gives L1, F1, L2, F2"))

    law = INJECTIONS[cfg.observer.injection]
    if {"k1", "k2"} <= set(law.requires) and any(getattr(cfg.observer, k) is None for k in ("k1", "k2")):
        report.super_twisting = _propose_st(exp, dec, dz)
        exp.cfg = exp.cfg.with_observer(**{k: report.super_twisting[k] for k in ("k1", "k2")
                                           if getattr(cfg.observer, k) is None})  # before the design is built
    design = exp.design
    report.config = exp.cfg
    report.gains = gain_table(design, dec, dz.poles1, dz.poles2)
    checks += observer_gain_checks(design, dec)

    sol, fault = cfg.solver, cfg.fault
    fp = fault_params(cfg)
    g2, g2_how = FAULTS[fault.kind].bound(fp, sol.t_final)
    match = disturbance_matching(dec, cfg.disturbance.amplitude)
    lip = lipschitz_bounds(system, dec, dz.gamma3, dz.gamma4,
                           LipschitzBox(box=dz.box or 10.0, seed=cfg.seed, t_final=sol.t_final))
    bounds = Bounds(gamma1=match.gamma1, gamma2=float(g2), gamma3=lip.gamma3, gamma4=lip.gamma4,
                    gamma2_how=g2_how, gamma34_how=lip.how, box=lip.where.box)
    report.bounds = bounds.as_dict()
    checks += lipschitz_checks(lip)

    prop = exp.proposal
    certs = lyapunov_certificates(design, dec, bounds.gamma3, bounds.gamma4, dz.Q1, dz.Q2,
                                  known=prop.certificates if prop is not None else (None, None))
    report.certificates = certificate_table(certs)
    checks += lyapunov_checks(certs)
    checks += matching_checks(dec, match)

    report.mu = lemma_4_7_values(dec, certs, bounds) or {}
    checks += lemma_4_7_checks(dec, certs, bounds)
    checks += switching_gain_checks(design, bounds, match, fault.kind, fp)
    margins = ReachingMargins(delta1=dz.delta1 or 0.0, delta2=dz.delta2 or 0.0, eta1=dz.eta1 or 0.0)
    report.mu.update(reaching_values(design, dec, bounds, margins))
    checks += reaching_checks(design, dec, bounds, margins)

    if {"k1", "k2"} <= set(design.law.requires):
        st = report.super_twisting
        rates = (TrackRates(c1=st["C1"], c2=st["C2"], how=st["how"]) if st else
                 track_rates(exp, match, dz.track_rate1, dz.track_rate2))
        checks += super_twisting_checks(design, dec, rates)
    report.stability = stability_table(design, dec, sol.scheme, sol.dt)
    checks += stability_checks(design, dec, sol.scheme, sol.dt)
    report.step_warning = exp.warning()
    return report


def admissibility(cfg: Config, force: bool = False, stream=None) -> DesignReport:
    """Refuse an inadmissible design before `smojax run`/`sweep` (see the module docstring).

    Raises AssumptionError listing the failing checks, unless force: then it warns and returns.
    The pre-run warnings (`DesignReport.prerun_warnings`: failed sufficient conditions, the
    step-size / noise warning) are printed; the workflows record them in meta.json.
    """
    stream = sys.stderr if stream is None else stream  # the stderr of the call, not of the import
    report = check_design(cfg)
    if not report.admissible:
        why = "; ".join(f"{c.name}: {c.detail}" for c in report.failures)
        if not force:
            raise AssumptionError(f"inadmissible design ({why}). Fix the design (see `smojax design`), "
                                  "or pass --force to run it anyway.")
        print(f"warning: inadmissible design, running anyway (--force): {why}", file=stream)
    for w in report.prerun_warnings:
        print(f"warning: {w}", file=stream)
    return report
