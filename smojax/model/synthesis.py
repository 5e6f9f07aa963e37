"""Design-time synthesis of the observer gains of Section 4 (NumPy/SciPy/cvxpy, float64, run once).

  obsv(A, C)                         observability matrix [C; CA; …; CA^{n−1}]
  place(A, C, poles)                 L with eig(A − LC) = poles (4.6), repeated poles included
  lyap(A, Q)                         P with AᵀP + PA = −Q (4.7)
  output_gain(P, C, E)               F from PE = CᵀFᵀ (4.8) by least squares, and its residual
  constrained_lyap(A0, C, E, F)      P > 0 with A0ᵀP + PA0 < 0 and PE = CᵀFᵀ (4.7)–(4.8), an LMI
  synthesize(A, C, E)                L, P, F jointly (the same LMI in P and Y = PL)
  invariant_zeros(A, E, C)           zeros of (A, E, C) when rank(CE) = rank(E)
  necessary_conditions(A, C, E, ...) which necessary condition of (4.6)–(4.8) fails, in words

The fault is scalar throughout (E a vector), as in `Plant`. Every certificate returned here is
checked numerically (eigenvalues of P and Q, residual of (4.8)) before it is returned; a failed
check raises `AssumptionError` naming the condition.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla

from smojax.model.system import AssumptionError, is_observable, observability_matrix

TOL = 1e-9


def obsv(A, C) -> np.ndarray:
    """Observability matrix [C; CA; …; CA^{n−1}] (as python-control's `obsv`)."""
    return observability_matrix(A, C)


def _fmt(x, prec=4) -> str:
    return np.array2string(np.asarray(x), precision=prec, suppress_small=True, separator=" ")


def _check_poles(poles, n) -> np.ndarray:
    poles = np.atleast_1d(np.asarray(poles, dtype=complex))
    if poles.size != n:
        raise ValueError(f"place: {poles.size} poles given for a system of order {n}")
    # a real gain needs a conjugate-closed set
    if not np.allclose(np.sort_complex(poles), np.sort_complex(poles.conj()), atol=1e-12):
        raise ValueError(f"place: poles {_fmt(poles)} are not closed under complex conjugation")
    return poles


def _char_poly_error(M, poles) -> float:
    """Relative error of the characteristic polynomial of M against ∏(s − pᵢ).

    Compared by coefficients, not eigenvalues: a repeated pole of multiplicity k is only computed
    to ~ε^{1/k}, while the polynomial is well defined."""
    want = np.real(np.poly(poles))
    got = np.poly(M)
    return float(np.max(np.abs(got - want)) / max(1.0, np.max(np.abs(want))))


def _ackermann(A, c, poles) -> np.ndarray:
    """Single-output observer gain l (n,) with char(A − l c) = ∏(s − pᵢ): l = φ(A) O⁻¹ eₙ (Ackermann)."""
    n = A.shape[0]
    O = obsv(A, c)
    if np.linalg.matrix_rank(O, tol=TOL * max(1.0, np.abs(O).max())) < n:
        raise AssumptionError("place: (A, c) is not observable; the poles of A − LC cannot all be assigned")
    coeffs = np.real(np.poly(poles))  # s^n + a₁s^{n−1} + … + aₙ
    phi = np.zeros_like(A)
    for a in coeffs:  # Horner: φ(A) = (…(A + a₁I)A + …) + aₙI
        phi = phi @ A + a * np.eye(n)
    en = np.zeros(n)
    en[-1] = 1.0
    return phi @ np.linalg.solve(O, en)


def place(A, C, poles, seed: int = 0, tol: float = 1e-6) -> np.ndarray:
    """Observer gain L (n × p) with eig(A − LC) = poles, the design step of (4.6).

    * one output: Ackermann's formula, which takes repeated poles (Example 6.1 puts both poles of
      A₀₁ at −5: L₁ = [6 8]ᵀ);
    * several outputs, no pole repeated more than rank(C) times: scipy.signal.place_poles on the
      dual pair (Aᵀ, Cᵀ) (robust KNV/YT method);
    * several outputs with a pole repeated beyond rank(C), which place_poles refuses: reduce to one
      output c = kᵀC with a random k (after a random output injection L₀ if A is not cyclic, since a
      single output only observes a cyclic A), place by Ackermann and return L = L₀ + l kᵀ.
    The result is verified by the characteristic polynomial of A − LC.
    Raises AssumptionError when (A, C) is not observable.
    """
    A = np.atleast_2d(np.asarray(A, dtype=float))
    C = np.atleast_2d(np.asarray(C, dtype=float))
    n, p = A.shape[0], C.shape[0]
    poles = _check_poles(poles, n)
    if not is_observable(A, C):
        raise AssumptionError(f"place: (A, C) is not observable (rank obsv(A, C) = "
                              f"{np.linalg.matrix_rank(obsv(A, C))} < n = {n}); not all poles can be assigned")
    L = None
    if p == 1:
        L = _ackermann(A, C, poles)[:, None]
    else:
        _, counts = np.unique(np.round(poles, 8), return_counts=True)
        if counts.max() <= np.linalg.matrix_rank(C):
            import scipy.signal  # here: 0.5–2 s to import, for the multi-output case alone

            try:
                L = scipy.signal.place_poles(A.T, C.T, poles).gain_matrix.T
            except ValueError:
                L = None
        if L is None or _char_poly_error(A - L @ C, poles) > tol:
            rng = np.random.default_rng(seed)
            best = None  # (‖L‖, L) of the smallest accurate gain over a few random reductions
            for attempt in range(20):
                L0 = np.zeros((n, p)) if attempt == 0 else rng.standard_normal((n, p))
                k = rng.standard_normal(p)
                c = (k @ C)[None, :]
                A0 = A - L0 @ C
                cond = np.linalg.cond(obsv(A0, c))
                if not np.isfinite(cond) or cond > 1e10:
                    continue
                cand = L0 + np.outer(_ackermann(A0, c, poles), k)
                if _char_poly_error(A - cand @ C, poles) <= tol and (
                        best is None or np.linalg.norm(cand) < best[0]):
                    best = (np.linalg.norm(cand), cand)
            if best is None:
                raise AssumptionError("place: no single-output reduction of (A, C) is observable")
            L = best[1]
    err = _char_poly_error(A - L @ C, poles)
    if err > tol:
        raise AssumptionError(f"place: pole placement inaccurate (relative error of the characteristic "
                              f"polynomial {err:.2g}); the poles {_fmt(poles)} are badly conditioned here")
    return L


def lyap(A, Q) -> np.ndarray:
    """P solving the Lyapunov equation AᵀP + PA = −Q (4.7), symmetrised."""
    A = np.atleast_2d(np.asarray(A, dtype=float))
    Q = np.atleast_2d(np.asarray(Q, dtype=float))
    # solve_continuous_lyapunov solves aX + Xaᴴ = q
    P = sla.solve_continuous_lyapunov(A.T, -Q)
    return 0.5 * (P + P.T)


def residual_48(P, C, E, F) -> float:
    """‖PE − CᵀFᵀ‖ of (4.8), relative to max(1, ‖PE‖)."""
    P, C = np.atleast_2d(P), np.atleast_2d(C)
    E, F = np.asarray(E, float).reshape(-1), np.atleast_2d(F)
    lhs = P @ E
    return float(np.linalg.norm(lhs - C.T @ F.reshape(-1)) / max(1.0, np.linalg.norm(lhs)))


def output_gain(P, C, E):
    """F (1 × p) from (4.8) PE = CᵀFᵀ by least squares; returns (F, relative residual).

    A residual above ~1e-9 means no F matches this P: PE is not in the range of Cᵀ."""
    P, C = np.atleast_2d(P), np.atleast_2d(C)
    E = np.asarray(E, float).reshape(-1)
    f, *_ = np.linalg.lstsq(C.T, P @ E, rcond=None)
    F = f[None, :]
    return F, residual_48(P, C, E, F)


@dataclass(frozen=True)
class LyapunovPair:
    """A certificate of (4.7)–(4.8): P > 0, Q = −(A0ᵀP + PA0) > 0 and PE = CᵀFᵀ.

    residual: relative residual of (4.8); eig_P, eig_Q: eigenvalues, ascending; method: how P was found.
    """

    P: np.ndarray
    Q: np.ndarray
    F: np.ndarray
    residual: float
    eig_P: np.ndarray
    eig_Q: np.ndarray
    method: str

    @property
    def ok(self) -> bool:
        return bool(self.eig_P[0] > 0 and self.eig_Q[0] > 0 and self.residual < 1e-9)


def certify(A0, C, E, P, F, method: str) -> LyapunovPair:
    """Package P, F with Q = −(A0ᵀP + PA0) and the numbers that verify (4.7)–(4.8)."""
    A0, P = np.atleast_2d(A0), np.atleast_2d(P)
    P = 0.5 * (P + P.T)
    Q = -(A0.T @ P + P @ A0)
    Q = 0.5 * (Q + Q.T)
    F = np.atleast_2d(F)
    return LyapunovPair(P=P, Q=Q, F=F, residual=residual_48(P, C, E, F), eig_P=np.linalg.eigvalsh(P),
                        eig_Q=np.linalg.eigvalsh(Q), method=method)


def _project_48(P, E, g):
    """Nearest symmetric P' (Frobenius) with P'e = g: removes the solver's equality residual exactly."""
    e = np.asarray(E, float).reshape(-1)
    r = g - P @ e
    ee = e @ e
    if ee == 0.0:  # Ē = 0: (4.8) reads 0 = CᵀFᵀ, nothing to impose on P
        return P
    D = (np.outer(r, e) + np.outer(e, r)) / ee - (e @ r) * np.outer(e, e) / ee ** 2
    return P + D


def _solve(prob):
    import cvxpy as cp

    for solver in ("CLARABEL", "SCS"):
        if solver not in cp.installed_solvers():
            continue
        try:
            prob.solve(solver=solver)
        except cp.SolverError:
            continue
        if prob.status in ("optimal", "optimal_inaccurate"):
            return True
    return False


def constrained_lyap(A0, C, E, F=None, gamma: float = 0.0, pmax: float = 1e4) -> LyapunovPair:
    """P > 0 (and F) with A0ᵀP + PA0 = −Q < 0 (4.7) and PE = CᵀFᵀ (4.8): an LMI, solved by cvxpy.

    With F given (the config's gain), P is scaled by (4.8) itself; among the solutions the one
    maximising μ = λmin(Q) − 2γλmax(P) (the μ₁/μ₂ of (4.11), concave in P) is returned, with
    λmax(P) ≤ pmax to keep the problem bounded. With F = None the problem is homogeneous; it is
    normalised by λmax(P) ≤ 1 and F follows from (4.8).
    The equality is then imposed exactly (nearest symmetric P) and the certificate re-verified.
    Raises AssumptionError, naming the necessary condition that fails where one does.
    """
    import cvxpy as cp

    A0 = np.atleast_2d(np.asarray(A0, dtype=float))
    C = np.atleast_2d(np.asarray(C, dtype=float))
    e = np.asarray(E, float).reshape(-1)
    n, p = A0.shape[0], C.shape[0]
    P = cp.Variable((n, n), symmetric=True)
    Qx = -(A0.T @ P + P @ A0)
    Qx = 0.5 * (Qx + Qx.T)
    if F is None:
        Fv = cp.Variable(p)
        cons = [P @ e == C.T @ Fv, P << np.eye(n)]
    else:
        F = np.atleast_2d(np.asarray(F, dtype=float))
        Fv = None
        cons = [P @ e == C.T @ F.reshape(-1), P << pmax * np.eye(n)]
    t = cp.Variable()
    cons += [P >> t * np.eye(n), Qx >> t * np.eye(n)]
    # maximise the (4.11) margin, but never trade definiteness for it: t is the smaller of the two
    obj = cp.Maximize(t + cp.lambda_min(Qx) - 2.0 * gamma * cp.lambda_max(P))
    solved = _solve(cp.Problem(obj, cons + [t <= 1.0]))
    if solved and P.value is not None:
        Pv = np.asarray(P.value)
        Fval = np.asarray(Fv.value)[None, :] if Fv is not None else F
        if Fv is not None:  # F free: take F from P by (4.8), then project
            Fval, _ = output_gain(Pv, C, e)
        Pv = _project_48(0.5 * (Pv + Pv.T), e, C.T @ Fval.reshape(-1))
        cert = certify(A0, C, e, Pv, Fval, method="LMI (cvxpy)")
        if cert.ok:
            return cert
    raise AssumptionError(necessary_conditions_text(A0, C, e, F=F, A0_given=True))


def synthesize(A, C, E, alpha: float = 0.0, ymax: float = 1e4):
    """L, P, F jointly: P > 0, (A − LC)ᵀP + P(A − LC) < −2αP, PE = CᵀFᵀ, as the LMI in (P, Y = PL)

        AᵀP + PA − CᵀYᵀ − YC + 2αP < 0,   P ≥ I,   PE = CᵀFᵀ.

    α ≥ 0 asks for a decay rate. The smallest ‖Y‖ is taken (moderate gains). A solution exists iff
    rank(CE) = rank(E) and the invariant zeros of (A, E, C) lie left of −α (with (A, C) detectable).
    Returns (L, LyapunovPair). Raises AssumptionError naming the failing necessary condition.
    """
    import cvxpy as cp

    A = np.atleast_2d(np.asarray(A, dtype=float))
    C = np.atleast_2d(np.asarray(C, dtype=float))
    e = np.asarray(E, float).reshape(-1)
    n, p = A.shape[0], C.shape[0]
    P = cp.Variable((n, n), symmetric=True)
    Y = cp.Variable((n, p))
    Fv = cp.Variable(p)
    M = A.T @ P + P @ A - C.T @ Y.T - Y @ C + 2 * alpha * P
    cons = [P >> np.eye(n), 0.5 * (M + M.T) << -np.eye(n), P @ e == C.T @ Fv,
            cp.norm(Y, "fro") <= ymax]
    if _solve(cp.Problem(cp.Minimize(cp.norm(Y, "fro") + cp.lambda_max(P) * 1e-3), cons)) and P.value is not None:
        Pv = 0.5 * (P.value + P.value.T)
        L = np.linalg.solve(Pv, Y.value)
        Fval, _ = output_gain(Pv, C, e)
        Pv = _project_48(Pv, e, C.T @ Fval.reshape(-1))
        cert = certify(A - L @ C, C, e, Pv, Fval, method="joint LMI (cvxpy)")
        if cert.ok:
            return L, cert
    raise AssumptionError(necessary_conditions_text(A, C, e, alpha=alpha))


def invariant_zeros(A, E, C) -> np.ndarray:
    """Invariant zeros of (A, E, C) for rank(CE) = rank(E) (E one column), sorted (`zero_dynamics`)."""
    return np.sort_complex(zero_dynamics(A, E, C)[0])


def zero_dynamics(A, E, C) -> tuple[np.ndarray, np.ndarray]:
    """The invariant zeros of (A, E, C), rank(CE) = rank(E) (E one column), and their state
    directions (columns). With y ≡ 0 the input is fixed to u = −(CE)⁺CAx, so the zero dynamics are
    ẋ = A_z x, A_z = (I − E(CE)⁺C)A, on the unobservable subspace of (A_z, C); the zeros are its
    eigenvalues, the directions its eigenvectors."""
    A = np.atleast_2d(np.asarray(A, dtype=float))
    C = np.atleast_2d(np.asarray(C, dtype=float))
    e = np.asarray(E, float).reshape(-1, 1)
    CE = C @ e
    if np.linalg.matrix_rank(CE, tol=TOL) != np.linalg.matrix_rank(e, tol=TOL):
        raise ValueError("invariant_zeros needs rank(CE) = rank(E)")
    n = A.shape[0]
    Az = (np.eye(n) - e @ np.linalg.pinv(CE) @ C) @ A
    O = obsv(Az, C)
    N = sla.null_space(O, rcond=1e-10)
    if N.shape[1] == 0:
        return np.zeros(0, dtype=complex), np.zeros((n, 0))
    lam, V = np.linalg.eig(N.T @ Az @ N)
    return lam, N @ V


def necessary_conditions(A, C, E, F=None, A0_given: bool = False, alpha: float = 0.0) -> list[str]:
    """The necessary conditions of (4.6)–(4.8) that fail, each as a sentence (empty: none found).

    A is Ā₁₁ (or A₀ = Ā₁₁ − L₁C̄₁₁ when A0_given); C, E are C̄₁₁, Ē₁. Output injection A − LC does
    not move the invariant zeros, so they are tested on A either way.
    """
    A = np.atleast_2d(np.asarray(A, dtype=float))
    C = np.atleast_2d(np.asarray(C, dtype=float))
    e = np.asarray(E, float).reshape(-1)
    out = []
    rCE = np.linalg.matrix_rank((C @ e)[:, None], tol=TOL)
    rE = np.linalg.matrix_rank(e[:, None], tol=TOL)
    if rCE != rE:
        out.append(f"rank(C̄Ē) = {rCE} but rank(Ē) = {rE}: the fault does not reach the outputs of "
                   "this subsystem at relative degree one, so no P, F meet (4.8) (Remark 4.5)")
    else:
        z = invariant_zeros(A, e, C)
        bad = z[z.real >= -alpha - 1e-9]
        if bad.size:
            out.append(f"unstable invariant zeros of (Ā, Ē, C̄): {_fmt(bad)}; no L makes "
                       "F C̄(sI − A₀)⁻¹Ē strictly positive real (Remark 4.5)")
    if A0_given:
        ev = np.linalg.eigvals(A)
        if ev.real.max() >= 0:
            out.append(f"A₀ = Ā − LC̄ is not stable (4.6): eigenvalues {_fmt(ev)}")
        if F is not None:
            m = float((np.atleast_2d(F) @ C @ e).squeeze())
            if m <= 0:
                out.append(f"F C̄Ē = {m:.4g} ≤ 0, but (4.8) makes it ĒᵀPĒ > 0: the injection pushes σ "
                           "away from the sliding surface; flip the sign of F")
    elif not is_observable(A, C):
        # detectability would do for the LMI; the paper asks for observability (Assumption 4.1)
        ev = np.linalg.eigvals(A)
        out.append(f"(Ā, C̄) is not observable (Assumption 4.1); eigenvalues of Ā: {_fmt(ev)}")
    return out


def necessary_conditions_text(A, C, E, F=None, A0_given=False, alpha=0.0) -> str:
    why = necessary_conditions(A, C, E, F=F, A0_given=A0_given, alpha=alpha)
    head = "Assumption 4.4 fails: no P > 0 with AᵀP + PA < 0 (4.7) and PE = CᵀFᵀ (4.8)"
    if F is not None:
        head += f" for F = {_fmt(np.atleast_2d(F))}"
    if not why:
        why = ["the LMI is infeasible although rank(C̄Ē) = rank(Ē) and the invariant zeros are stable: "
               "this L, F pair makes F C̄(sI − A₀)⁻¹Ē not strictly positive real; choose another F or "
               "let smojax.model.synthesis.synthesize choose L, P, F jointly"]
    return head + ": " + "; ".join(why)


# ----------------------------------------------------------------------------- proposing a design


def levant_gains(m: float, C: float) -> tuple[float, float]:
    """Super-twisting gains (k₁, k₂) that meet Levant's condition α > C, λ² ≥ 4C(α + C)/(α − C) = 12C
    at α = 2C on the sliding variable scaled by m = FC̄Ē (λ = k₁√m, α = k₂), with a margin:
    α = 2C, λ = 4√C, i.e. k₁ = 4√(C/m), k₂ = 2C (Levant, Automatica 34(3), 1998, (5)). C > 0 and
    m > 0 are required."""
    if not (C > 0 and m > 0):
        raise ValueError(f"levant_gains needs C > 0 and m > 0, got C = {C}, m = {m}")
    return 4.0 * math.sqrt(C / m), 2.0 * C


DEFAULT_ALPHA = 1.0  # [1/s] decay rate asked of A0i = Āii − LiC̄ii when no poles are given


@dataclass(frozen=True)
class Proposal:
    """Observer gains proposed for a decoupled plant (`propose`): gains {L1, F1, L2, F2} (those the
    config gives are kept), the certificates (P_i, Q_i, F_i) they come with, the poles of A01, A02,
    and `how`, one sentence saying how each was obtained (what design.synthesized records)."""

    gains: dict
    certificates: tuple
    poles: tuple
    how: str


def _normalise(L, pair: LyapunovPair, A0, C, E, method) -> LyapunovPair:
    """Scale (P, F) so that ‖F‖ = 1: (4.7)–(4.8) are homogeneous in (P, F), so σ = F(v̂ − v) keeps
    the units of the outputs and δ₃, δ₄ are boundary layers in those units."""
    c = float(np.linalg.norm(pair.F))
    if not c > 0:
        return pair
    return certify(A0, C, E, pair.P / c, pair.F / c, method=method)


def propose_subsystem(i: int, A, C, E, poles=None, alpha: float | None = None):
    """L_i, and P_i, F_i of (4.7)–(4.8), for subsystem i (Āii, C̄ii, Ēi): L_i by place() for the
    given poles and (P_i, F_i) from the LMI with F free, or, without poles, all three from the joint
    LMI (`synthesize`) with decay rate α (default 1/s, lowered to half the slowest invariant zero
    where that is slower). Returns (L, pair, how). Raises AssumptionError naming the condition."""
    A = np.atleast_2d(np.asarray(A, float))
    C = np.atleast_2d(np.asarray(C, float))
    e = np.asarray(E, float).reshape(-1)
    if poles is not None:
        L = place(A, C, poles)
        pair = constrained_lyap(A - L @ C, C, e, F=None)
        how = (f"L{i} = place(Ā{i}{i}, C̄{i}{i}, design.poles{i} = {_fmt(np.asarray(poles))}), "
               f"P{i} and F{i} from the LMI (4.7)–(4.8)")
    else:
        a = DEFAULT_ALPHA if alpha is None else float(alpha)
        note = ""
        try:
            z = invariant_zeros(A, e, C)
        except ValueError:
            z = np.zeros(0)
        if z.size and np.all(z.real < 0) and -z.real.max() <= a:
            a, note = 0.5 * float(-z.real.max()), " (half the slowest invariant zero of (Ā, Ē, C̄))"
        try:
            L, pair = synthesize(A, C, e, alpha=a)
        except AssumptionError as exc:
            raise AssumptionError(f"subsystem {i}, decay rate α = {a:.4g} 1/s: {exc}; {_advice(z, a, i)}") from None
        how = f"L{i}, P{i}, F{i} from the joint LMI (4.7)–(4.8) with decay rate α = {a:.4g} 1/s{note}"
    pair = _normalise(L, pair, A - L @ C, C, e, pair.method)
    return L, pair, how + f", scaled to ‖F{i}‖ = 1"


def _advice(zeros, alpha: float, i: int) -> str:
    """What can help when the joint LMI fails: a lower α only where every invariant zero is stable
    (output injection does not move the zeros, so no α, poles or L help a zero with Re s ≥ 0)."""
    bad = zeros[zeros.real >= 0] if zeros.size else zeros
    if bad.size:
        return (f"the invariant zero(s) {_fmt(bad)} of (Ā{i}{i}, Ē{i}, C̄{i}{i}) are not stable, and no α, "
                f"design.poles{i} or L moves them (output injection leaves invariant zeros in place): only "
                "other outputs can (see the sensor advice of `smojax design`)")
    return f"lower design.alpha (below the slowest invariant zero's decay rate) or give design.poles{i}"


def propose(dec, poles1=None, poles2=None, alpha: float | None = None, keep: dict | None = None) -> Proposal:
    """Gains for both subsystems of a decoupled plant (Section 3): subsystem i is synthesized
    (`propose_subsystem`) where `keep` has no L_i, F_i; a kept pair is used as given."""
    keep = keep or {}
    gains, certs, poles, how = {}, [], [], []
    for i, Aii, Cii, Ei, pl in ((1, dec.A11, dec.C11, dec.E1, poles1), (2, dec.A22, dec.C22, dec.E2, poles2)):
        if keep.get(f"L{i}") is not None:
            L, F = np.atleast_2d(keep[f"L{i}"]), np.atleast_2d(keep[f"F{i}"])
            gains.update({f"L{i}": L, f"F{i}": F})
            certs.append(None)
            how.append(f"L{i}, F{i} as given")
        else:
            L, pair, h = propose_subsystem(i, Aii, Cii, Ei, pl, alpha)
            gains.update({f"L{i}": L, f"F{i}": pair.F})
            certs.append(pair)
            how.append(h)
        poles.append(np.linalg.eigvals(np.atleast_2d(Aii) - L @ np.atleast_2d(Cii)))
    return Proposal(gains=gains, certificates=tuple(certs), poles=tuple(poles), how="; ".join(how))
