"""Coordinate change of Section 3: z = Tx, v = Sy, removing d from subsystem (3.9).

Two constructions:
  * "paper": T of (3.7), T = [I −D₁D₂⁻¹; 0 I], which needs the last q rows D₂ of D invertible,
    and S whose rows annihilate one block of CT⁻¹ each;
  * "general": for any full-column-rank D with rank(CD) = rank(D):
    z₁ = N_x x with N_x D = 0,  z₂ = M C x with M = (CD)⁺ (so MCD = I),  v₁ = N y with N CD = 0,
    v₂ = M y; then T = [N_x; MC], S = [N; M], SCT⁻¹ = diag(C̄₁₁, I), TD = [0; I].
"auto" searches the family of all decouplings (below, `search`): the paper's form where it passes,
else the general construction, else the best-conditioned member that meets every structural
condition; where none can, it says which condition fails for every member and why, in the
plant's names. A user-given T, S is verified, never trusted.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import jax

import numpy as np
import scipy.linalg as sla

from smojax.model.synthesis import _fmt, zero_dynamics
from smojax.model.system import AssumptionError, Plant, is_observable, observability_matrix

TOL = 1e-9


@dataclass(frozen=True)
class Decoupled:
    """Blocks of the transformed system (3.8)–(3.10); n₁ = n − q states in z₁, p₁ = p − q outputs in v₁."""

    T: np.ndarray
    S: np.ndarray
    Tinv: np.ndarray
    A11: np.ndarray
    A12: np.ndarray
    A21: np.ndarray
    A22: np.ndarray
    B1: np.ndarray
    B2: np.ndarray
    E1: np.ndarray
    E2: np.ndarray
    D2: np.ndarray
    C11: np.ndarray
    C22: np.ndarray
    method: str

    @property
    def n1(self) -> int:
        return self.A11.shape[0]

    @property
    def q(self) -> int:
        return self.A22.shape[0]

    @property
    def p1(self) -> int:
        return self.C11.shape[0]

    def astype(self, dtype) -> "Decoupled":
        """The same blocks as jnp arrays of `dtype` (for the scanned step)."""
        return dataclasses.replace(self, **{k: jax.numpy.asarray(getattr(self, k), dtype) for k in BLOCKS})


BLOCKS = tuple(f.name for f in dataclasses.fields(Decoupled) if f.name != "method")
jax.tree_util.register_dataclass(Decoupled, data_fields=list(BLOCKS), meta_fields=["method"])


def _rref_rows(M, tol=TOL):
    """Reduced row echelon form of the rows of M (a readable basis of the same row space)."""
    M = np.array(M, dtype=float)
    r = 0
    rows, cols = M.shape
    for c in range(cols):
        if r == rows:
            break
        piv = r + np.argmax(np.abs(M[r:, c]))
        if abs(M[piv, c]) < tol:
            continue
        M[[r, piv]] = M[[piv, r]]
        M[r] /= M[r, c]
        for i in range(rows):
            if i != r:
                M[i] -= M[i, c] * M[r]
        r += 1
    M[np.abs(M) < tol] = 0.0
    return M[:r]


def left_null(M, tol=TOL):
    """Rows spanning {w : w M = 0}, in reduced row echelon form."""
    M = np.atleast_2d(M)
    Z = sla.null_space(M.T, rcond=tol)
    if Z.shape[1] == 0:
        return np.zeros((0, M.shape[0]))
    return _rref_rows(Z.T)


def check_assumption_2_1(D, C):
    """Assumption 2.1: D full column rank and rank(CD) = rank(D); also n > p > q of Section 2."""
    q = D.shape[1]
    rD = np.linalg.matrix_rank(D, tol=TOL)
    rCD = np.linalg.matrix_rank(C @ D, tol=TOL)
    if rD != q:
        raise AssumptionError(
            f"Assumption 2.1 fails: D is not of full column rank (rank(D) = {rD}, q = {q} columns). "
            "Factor D = D₁D₂ with D₁ of full column rank (Remark 2.2) and use D₁.")
    if rCD != rD:
        raise AssumptionError(
            f"Assumption 2.1 fails: rank(CD) = {rCD} but rank(D) = {rD}; the disturbance must be "
            "seen by the outputs (relative degree one from d to y).")


def _blocks(system_m, T, S, method) -> Decoupled:
    A, B, C, D, E = (system_m[k] for k in "ABCDE")
    n, q = A.shape[0], D.shape[1]
    n1 = n - q
    Tinv = np.linalg.inv(T)
    Ab, Bb, Db, Eb = T @ A @ Tinv, T @ B, T @ D, T @ E
    Cb = S @ C @ Tinv
    p1 = C.shape[0] - q
    return Decoupled(
        T=T, S=S, Tinv=Tinv,
        A11=Ab[:n1, :n1], A12=Ab[:n1, n1:], A21=Ab[n1:, :n1], A22=Ab[n1:, n1:],
        B1=Bb[:n1], B2=Bb[n1:], E1=Eb[:n1], E2=Eb[n1:], D2=Db[n1:],
        C11=Cb[:p1, :n1], C22=Cb[p1:, n1:], method=method)


def verify(system_m, T, S, tol=1e-8):
    """Check that (T, S) decouple: T, S invertible, TD = [0; D̄₂], SCT⁻¹ block diagonal, C̄₂₂ invertible."""
    A, C, D = system_m["A"], system_m["C"], system_m["D"]
    n, p, q = A.shape[0], C.shape[0], D.shape[1]
    n1, p1 = n - q, p - q
    T, S = np.asarray(T, float), np.asarray(S, float)
    if T.shape != (n, n) or S.shape != (p, p):
        raise ValueError(f"T must be {n}×{n} and S {p}×{p}; got {T.shape} and {S.shape}")
    for name, M in (("T", T), ("S", S)):
        if np.linalg.matrix_rank(M, tol=TOL) < M.shape[0]:
            raise AssumptionError(f"Section 3: {name} is singular; the coordinate change (3.1) needs it invertible")
    scale = max(1.0, np.abs(D).max())
    TD = T @ D
    if np.abs(TD[:n1]).max(initial=0.0) > tol * scale:
        raise AssumptionError(f"Section 3 (3.6): TD must be [0; D̄₂], but its first {n1} rows are "
                              f"{np.array2string(TD[:n1].ravel(), precision=4)}")
    if np.linalg.matrix_rank(TD[n1:], tol=TOL) < q:
        raise AssumptionError("Section 3 (3.6): D̄₂ (last q rows of TD) must be invertible")
    SCT = S @ C @ np.linalg.inv(T)
    off = max(np.abs(SCT[:p1, n1:]).max(initial=0.0), np.abs(SCT[p1:, :n1]).max(initial=0.0))
    if off > tol * max(1.0, np.abs(C).max()):
        raise AssumptionError(f"Section 3 (3.4): SCT⁻¹ is not block diagonal (largest off-block entry {off:.3g})")
    if np.linalg.matrix_rank(SCT[p1:, n1:], tol=TOL) < q:
        raise AssumptionError("Section 3 (3.4): C̄₂₂ must be invertible")


def _paper_form(m):
    """T of (3.7) and a matching S, or None where (3.7) does not apply (D₂ singular, no S)."""
    A, C, D = m["A"], m["C"], m["D"]
    n, p, q = A.shape[0], C.shape[0], D.shape[1]
    n1 = n - q
    D1, D2 = D[:n1], D[n1:]
    if np.linalg.matrix_rank(D2, tol=TOL) < q:
        return None
    T = np.block([[np.eye(n1), -D1 @ np.linalg.inv(D2)], [np.zeros((q, n1)), np.eye(q)]])
    G = C @ np.linalg.inv(T)
    G1, G2 = G[:, :n1], G[:, n1:]
    S1 = left_null(G2)           # rows of v₁ must not see z₂
    K = left_null(G1)            # rows of v₂ must not see z₁
    if S1.shape[0] != p - q or K.shape[0] < q:
        return None
    K = K[:q] if K.shape[0] == q else None
    if K is None or np.linalg.matrix_rank(K @ G2, tol=TOL) < q:
        return None
    S2 = np.linalg.solve(K @ G2, K)  # scaled so that C̄₂₂ = I
    return T, np.vstack([S1, S2])


def _general_form(m):
    C, D = m["C"], m["D"]
    CD = C @ D
    Nx = left_null(D)            # z₁ = N_x x does not see d
    M = np.linalg.pinv(CD)       # MCD = I
    N = left_null(CD)            # v₁ = N y does not see z₂
    return np.vstack([Nx, M @ C]), np.vstack([N, M])


def decouple(system: Plant, method: str = "auto", T=None, S=None, params=None, disturbance=None,
             family: "FamilySearch | None" = None) -> Decoupled:
    """Transform (2.1)–(2.2) into (3.9)–(3.10).

    Args:
      system: the plant; its nominal matrices are used unless `params` (its parameters) are given.
      method: "auto" (the family `search`: the paper's (3.7) where it passes, else the general
        construction, else the searched member), "paper", "general", or ignored when T and S are given.
      T, S: a user-given transformation, verified before use.
      disturbance: the disturbance's amplitudes (q × K), for Assumption 4.6 in the search.
      family: a `search` already made for these nominal matrices (reused by "auto").
    Raises:
      AssumptionError naming Assumption 2.1, Section 3 or Assumption 4.1 when the design cannot work;
      for "auto", a FamilyError whose message is the verdict on the whole family.
    """
    m = system.matrices(params)
    A, C, D = m["A"], m["C"], m["D"]
    n, p, q = A.shape[0], C.shape[0], D.shape[1]
    if not n > p > q:
        raise AssumptionError(f"Section 2 requires n > p > q; got n = {n}, p = {p}, q = {q}")
    check_assumption_2_1(D, C)
    if (T is None) != (S is None):
        raise ValueError("give both T and S, or neither")
    if T is not None:
        used = "given"
        T, S = np.asarray(T, float), np.asarray(S, float)
    elif method == "auto":
        fs = family or search(system, params, disturbance)
        if fs.member is None:
            raise _search_error(fs)
        mb = fs.member
        return _blocks(m, mb.T, mb.S, mb.label.split(" ")[0])
    else:
        if method not in ("paper", "general"):
            raise ValueError(f"unknown decoupling method {method!r}; use 'auto', 'paper' or 'general'")
        pair = _paper_form(m) if method == "paper" else _general_form(m)
        if pair is None:
            raise AssumptionError("the (3.7) form does not apply: D₂ (last q rows of D) is singular or "
                                  "no S makes SCT⁻¹ block diagonal; use method = 'general'")
        used = method
        T, S = pair
    verify(m, T, S)
    dec = _blocks(m, T, S, used)
    if np.linalg.norm(dec.E1) < TOL:
        raise AssumptionError("Section 3: Ē₁ = 0, the fault does not reach the disturbance-free "
                              "subsystem (3.9) and cannot be reconstructed from it")
    for i, (Aii, Cii) in enumerate(((dec.A11, dec.C11), (dec.A22, dec.C22)), start=1):
        if not is_observable(Aii, Cii):
            raise AssumptionError(f"Assumption 4.1 fails: (Ā{i}{i}, C̄{i}{i}) is not observable")
    return dec


# ----------------------------------------------------------------------------- the family of decouplings
#
# Every (T, S) of Section 3 is, up to a change of basis inside z₁, z₂, v₁, v₂ (which changes no
# structural property), a member of a family with q × (p − q) free numbers K:
#   z₁ = N_x x (TD = [0; D̄₂] forces the rows of T₁ into the left null space of D),
#   v₁ = N y   (v₁ must not see z₂: S₁CD = 0),
#   z₂ = G(M + KN) C x, v₂ = G(M + KN) y, M = (CD)⁺ (z₂ must be measured: S₂C = C̄₂₂T₂),
# i.e. z₂ = z₂⁰ + K v₁ with z₂⁰ the general construction's. Writing H = K C̄₁₁, the blocks are
#   Ā₁₁(K) = Ā₁₁⁰ − Ā₁₂⁰ H,  Ē₁(K) = Ē₁⁰,  C̄₁₁(K) = C̄₁₁⁰,  Ē₂(K) = Ē₂⁰ + K C̄₁₁Ē₁,  C̄₂₂ invertible,
# so subsystem 1 changes only by the output injection −Ā₁₂⁰K through v₁. Output injection moves
# neither observability nor invariant zeros, hence Ē₁ ≠ 0, C̄₁₁Ē₁ ≠ 0, (4.1) for (Ā₁₁, C̄₁₁) and the
# zeros of (Ā₁₁, Ē₁, C̄₁₁) are the same for every member: one member decides them for the family.
# Subsystem 2 has C̄₂₂ invertible, so it is observable and (Ā₂₂, Ē₂, C̄₂₂) has no invariant zeros for
# any member; Ē₂(K) is affine in K and, where C̄₁₁Ē₁ ≠ 0, takes every value in Rᵠ (and every
# multiple of a disturbance direction, so Assumption 4.6 can be met whenever the disturbance acts
# along one direction). Feasibility is therefore decided analytically and exactly, for the whole
# family at once, which no sampling of T could prove. The choice among the admissible members is
# closed form for one disturbance (`_searched`: an eigenvector) and a small Nelder–Mead over the
# numbers of K for several.

# the conditions a member must meet (Ē₂ ≠ 0 … Remark 4.5); FAMILY: decided for every member at once
E1_NONZERO = "Ē1 ≠ 0 (3.9)"
REL_DEGREE = "C̄11Ē1 full column rank (Remark 4.5)"
OBS_1 = "(Ā11, C̄11) observable (4.1)"
ZEROS_1 = "invariant zeros of (Ā11, Ē1, C̄11) stable (Remark 4.5)"
E2_NONZERO = "Ē2 ≠ 0, C̄22Ē2 full column rank (Remark 4.5)"
MATCHED = "disturbance matched to Ē2 (Assumption 4.6)"
OBS_2 = "(Ā22, C̄22) observable (4.1)"
ZEROS_2 = "invariant zeros of (Ā22, Ē2, C̄22) stable (Remark 4.5)"
FAMILY = (E1_NONZERO, REL_DEGREE, OBS_1, ZEROS_1)


@dataclass(frozen=True)
class Condition:
    """One structural condition of one member: name, whether it holds, the numbers, and what the
    family shares (`data`: for a failure of subsystem 1, the mode or zero and its direction in x)."""

    name: str
    holds: bool
    detail: str
    data: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Member:
    """One construction of the family and how it fares: `label` ("paper (3.7)", "general",
    "searched", "given"), T, S (None where the construction does not apply, `error` says why),
    its conditions and cond(T)."""

    label: str
    T: np.ndarray | None
    S: np.ndarray | None
    conditions: tuple = ()
    error: str = ""
    cond_T: float = math.inf

    @property
    def ok(self) -> bool:
        return not self.error and all(c.holds for c in self.conditions)

    @property
    def failed(self) -> list:
        return [c for c in self.conditions if not c.holds]


@dataclass(frozen=True)
class FamilySearch:
    """What `search` found: the members tried in order, the index of the chosen one (None: no member
    passes), the conditions that fail for every member (`family_failures`, proved by the argument
    above), why the chosen one was chosen, and the family's verdict in the plant's names."""

    members: tuple
    chosen: int | None
    family_failures: tuple
    why: str
    verdict: str
    free: int                      # q(p − q), the number of free parameters K

    @property
    def member(self) -> Member | None:
        return None if self.chosen is None else self.members[self.chosen]

    def as_dict(self) -> dict:
        return dict(free_parameters=self.free, chosen=None if self.chosen is None else self.members[self.chosen].label,
                    why=self.why, verdict=self.verdict,
                    family_failures=[c.name for c in self.family_failures],
                    members=[dict(label=m.label, T=m.T, S=m.S, cond_T=m.cond_T, ok=m.ok, error=m.error,
                                  conditions=[dict(name=c.name, holds=c.holds, detail=c.detail)
                                              for c in m.conditions]) for m in self.members])


class FamilyError(AssumptionError):
    """No member of the family of decouplings meets the structural conditions; `search` says why."""

    def __init__(self, message: str, search: FamilySearch):
        super().__init__(message)
        self.search = search


def combination(row, names, tol=1e-9) -> str:
    """`row`·(names) as text: 'i', 'θ_l − 2·ω_m'."""
    row = np.asarray(row, float).reshape(-1)
    big = max(np.abs(row).max(initial=0.0), 1e-300)
    terms = []
    for c, nm in zip(row, names):
        if abs(c) <= tol * big:
            continue
        mag = "" if abs(abs(c) - 1) < 1e-9 else f"{abs(c):.4g}·"
        terms.append(("−" if c < 0 else "+", mag + nm))
    if not terms:
        return "0"
    text = ("−" if terms[0][0] == "−" else "") + terms[0][1]
    return text + "".join(f" {s} {t}" for s, t in terms[1:])


def _mode_states(x, names, share: float = 0.3) -> list[str]:
    """The states carrying a mode: those with |xᵢ| ≥ share·max |x|."""
    x = np.abs(np.asarray(x).reshape(-1))
    return [nm for v, nm in zip(x, names) if v >= share * x.max()]


def member_conditions(dec: Decoupled, names=None, outputs=None, direction=None) -> tuple:
    """The structural conditions of one decoupled member (the names in the module's list);
    `direction`: the disturbance's direction in d-space where it acts along one (Assumption 4.6)."""
    n1 = dec.n1
    names = list(names or [f"x{i + 1}" for i in range(dec.T.shape[0])])
    outputs = list(outputs or [f"y{i + 1}" for i in range(dec.S.shape[0])])
    v1 = [combination(r, outputs) for r in dec.S[:dec.p1]]
    e1, e2 = dec.E1.reshape(-1), dec.E2.reshape(-1)
    scale = max(1.0, float(np.abs(dec.T).max()))
    out = []
    back = lambda xi: dec.Tinv[:, :n1] @ xi  # noqa: E731  (a z₁ direction with z₂ = 0, in x)
    if np.linalg.norm(e1) < TOL * scale:
        out.append(Condition(E1_NONZERO, False, "Ē1 = 0: the fault acts only along the disturbance's "
                                               "directions D, so no decoupling can tell them apart"))
        return tuple(out)
    out.append(Condition(E1_NONZERO, True, f"Ē1 = {_fmt(e1)}"))
    ce = dec.C11 @ e1
    if np.linalg.norm(ce) < TOL * scale:
        at = _mode_states(dec.Tinv @ np.r_[e1, e2], names)
        out.append(Condition(REL_DEGREE, False, f"C̄11Ē1 = 0: the fault enters at {', '.join(at)}, and the outputs "
                                                f"free of the disturbance (v1 = {', '.join(v1)}) see it only through "
                                                "integrators", dict(v1=v1, at=at)))
    else:
        out.append(Condition(REL_DEGREE, True, f"C̄11Ē1 = {_fmt(ce)}"))
    O = observability_matrix(dec.A11, dec.C11)
    if np.linalg.matrix_rank(O, tol=1e-9 * max(1.0, np.abs(O).max())) < n1:
        hidden = []  # PBH: rank [sI − Ā11; C̄11] < n1 at an unobservable mode s
        for lam in np.unique(np.round(np.linalg.eigvals(dec.A11), 9)):
            Z = sla.null_space(np.vstack([dec.A11 - lam * np.eye(n1), dec.C11]), rcond=1e-9)
            hidden += [(lam, Z[:, k]) for k in range(Z.shape[1])]
        modes = [dict(s=complex(lam), states=_mode_states(back(v), names)) for lam, v in hidden]
        txt = "; ".join(f"the mode s = {_cfmt(m['s'])} of {', '.join(m['states'])}" for m in modes)
        out.append(Condition(OBS_1, False, f"not observable from v1 = {', '.join(v1)}: {txt or 'a mode'}",
                             dict(modes=modes, v1=v1)))
    else:
        out.append(Condition(OBS_1, True, f"observable from v1 = {', '.join(v1)}"))
    if np.linalg.norm(ce) >= TOL * scale:
        lam, V = zero_dynamics(dec.A11, e1, dec.C11)
        bad = [(z, V[:, k]) for k, z in enumerate(lam) if z.real >= -1e-9]
        zeros = [dict(s=complex(z), states=_mode_states(back(v), names)) for z, v in bad]
        if bad:
            txt = "; ".join(f"s = {_cfmt(z['s'])} from {', '.join(z['states'])}" for z in zeros)
            out.append(Condition(ZEROS_1, False, f"zeros with Re s ≥ 0: {txt}; the first subsystem's outputs "
                                                 f"(v1 = {', '.join(v1)}) do not see them",
                                 dict(zeros=zeros, v1=v1, all=[complex(z) for z in lam])))
        else:
            out.append(Condition(ZEROS_1, True, f"zeros {_fmt(np.sort_complex(lam)) if lam.size else 'none'}",
                                 dict(all=[complex(z) for z in lam])))
    # subsystem 2: C̄22 invertible (verify), so observable and without invariant zeros
    out.append(Condition(OBS_2, True, "C̄22 is invertible"))
    out.append(Condition(ZEROS_2, True, "none: C̄22 is invertible"))
    if np.linalg.norm(e2) < TOL * scale:
        out.append(Condition(E2_NONZERO, False, "Ē2 = 0: the fault does not reach the disturbance subsystem, "
                                                "so (4.8) forces F2 = 0"))
    else:
        out.append(Condition(E2_NONZERO, True, f"Ē2 = {_fmt(e2)}"))
        if direction is not None:
            Da = dec.D2 @ np.asarray(direction, float).reshape(-1)
            res = np.linalg.norm(Da - e2 * (e2 @ Da) / (e2 @ e2)) / max(1e-300, np.linalg.norm(Da))
            out.append(Condition(MATCHED, bool(res < 1e-9), f"D̄2 d along Ē2 (relative residual {res:.2g})"))
    return tuple(out)


def _cfmt(s: complex) -> str:
    s = complex(s)
    if abs(s.imag) < 1e-9 * max(1.0, abs(s)):
        return f"{s.real:.4g}" if abs(s.real) > 1e-12 else "0"
    return f"{s.real:.4g}{'+' if s.imag >= 0 else '−'}{abs(s.imag):.4g}j"


def disturbance_direction(amplitude, q: int):
    """The one direction in d-space the disturbance acts along (q × K amplitude columns), or None
    where it acts along several (q > 1 with independent columns: Assumption 4.6 cannot hold for a
    scalar fault) or where none is given."""
    if amplitude is None:
        return None if q > 1 else np.ones(1)
    A = np.atleast_2d(np.asarray(amplitude, float))
    if q == 1 or not np.any(A):
        return np.ones(q) if not np.any(A) else A[:, np.argmax(np.abs(A).sum(0))]
    U, sv, _ = np.linalg.svd(A)
    return U[:, 0] if sv.size < 2 or sv[1] <= 1e-9 * sv[0] else None


def _bases(m):
    """N_x (z₁ = N_x x), N (v₁ = N y) and M = (CD)⁺ of the family (module notes)."""
    C, D = m["C"], m["D"]
    return left_null(D), left_null(C @ D), np.linalg.pinv(C @ D)


def _member_pair(m, K, bases=None):
    """T, S of the family member K (q × (p − q)), z₂ rows orthonormal (well-conditioned)."""
    Nx, N, M = bases or _bases(m)
    W = M + K @ N
    T2 = W @ m["C"]
    R = np.linalg.qr(T2.T)[1]
    G = np.linalg.inv(R.T * np.sign(np.diag(R)))  # G T₂ = Qᵀ (orthonormal rows), signs kept
    return np.vstack([Nx, G @ T2]), np.vstack([N, G @ W])


def _searched(m, direction):
    """The family member chosen by the search, or None where C̄11Ē1 = 0 (then Ē2 cannot be moved).

    One disturbance (q = 1): z₂ = r x for a unit row r in the row space of C (every such r with
    rD ≠ 0 is a member). With the rows of z₁ orthonormal, cond(T) falls as |r·D|/‖D‖ rises, and
    |Ē2| = |r·E|; the member maximising |(r·D)(r·E)| — the disturbance and the fault both clearly
    in z₂ — is the eigenvector of largest |λ| of P(DEᵀ + EDᵀ)P/2 (P the projector on the row space
    of C): closed form. Several disturbances: Ē2 is put along D̄2·direction (Assumption 4.6) and the
    remaining numbers of K maximise |Ē2|/‖E‖ ÷ cond(T) (Nelder–Mead, a few starts)."""
    C, D, E = m["C"], m["D"], m["E"].reshape(-1)
    q = D.shape[1]
    bases = _bases(m)
    Nx, N, M = bases
    c = N @ C @ E                      # = C̄11Ē1 in the general member's basis
    if np.linalg.norm(c) < TOL * max(1.0, np.linalg.norm(E)):
        return None
    if q == 1:
        Vc = sla.orth(C.T)             # orthonormal basis of the row space of C
        d, e = Vc.T @ D[:, 0], Vc.T @ E
        lam, V = np.linalg.eigh(0.5 * (np.outer(d, e) + np.outer(e, d)))
        r = Vc @ V[:, np.argmax(np.abs(lam))]
        r = r * np.sign(r @ D[:, 0])
        w = np.linalg.lstsq(C.T, r, rcond=None)[0]   # wC = r exactly (r is in the row space)
        return np.vstack([Nx, r]), np.vstack([N, w])
    from scipy.optimize import minimize

    Me = M @ C @ E
    Pc = sla.null_space(c[None, :])    # K⊥ c = 0 for K⊥ = X Pcᵀ
    free_u = direction is None
    nu = q if free_u else 1

    def K_of(x):
        u = x[:nu] if free_u else x[0] * np.asarray(direction, float) - Me
        return np.outer(u, c) / (c @ c) + x[nu:].reshape(q, Pc.shape[1]) @ Pc.T

    def cost(x):
        T, _ = _member_pair(m, K_of(x), bases)
        k = np.linalg.cond(T)
        return -np.linalg.norm(T[-q:] @ E) / np.linalg.norm(E) / k if np.isfinite(k) else 0.0

    dim = nu + q * Pc.shape[1]
    starts = [np.zeros(dim), np.ones(dim), -np.ones(dim)]
    best = min((minimize(cost, x0, method="Nelder-Mead", options=dict(xatol=1e-4, fatol=1e-6, maxiter=300))
                for x0 in starts), key=lambda r: r.fun)
    return _member_pair(m, K_of(best.x), bases)


def search(system: Plant, params=None, disturbance=None, given=None) -> FamilySearch:
    """Search the family of decouplings for one meeting every structural condition (module notes).

    Tried in order: the paper's (3.7) where it applies, the general construction, and the searched
    member (`_searched`); the first that passes is chosen, so that a plant the paper's form
    decouples keeps the paper's numbers, and the search's well-conditioned member is used
    otherwise. `given`: a user's (T, S), reported as a member too. `disturbance`: the config's
    amplitude (q × K), whose direction Assumption 4.6 asks Ē2 to follow. `params`: the plant's
    parameters (default its nominal ones)."""
    m = system.matrices(params)
    q, p = m["D"].shape[1], m["C"].shape[0]
    names = system.describe()["states"]
    outs = system.describe()["outputs"]
    direction = disturbance_direction(disturbance, q)
    tries = [("given", lambda: given)] if given is not None else []
    tries += [("paper (3.7)", lambda: _paper_form(m)), ("general", lambda: _general_form(m)),
              ("searched", lambda: _searched(m, direction))]
    members = []
    for label, build in tries:
        if label == "searched" and any(mb.ok for mb in members if mb.label != "given"):
            break  # an earlier construction passes: it is chosen, the optimisation is not needed
        try:
            pair = build()
            if pair is None:
                members.append(Member(label, None, None, error="does not apply to this plant"))
                continue
            T, S = (np.asarray(x, float) for x in pair)
            verify(m, T, S)
            dec = _blocks(m, T, S, label)
        except (AssumptionError, np.linalg.LinAlgError) as exc:
            members.append(Member(label, None, None, error=str(exc)))
            continue
        members.append(Member(label, T, S, member_conditions(dec, names, outs, direction), cond_T=float(np.linalg.cond(T))))
    chosen = next((i for i, mb in enumerate(members) if mb.ok and mb.label != "given"), None)
    ref = next((mb for mb in members if mb.conditions), None)
    fam = tuple(c for c in (ref.failed if ref else ()) if c.name in FAMILY)
    if direction is None and q > 1 and disturbance is not None:
        fam += (Condition(MATCHED, False, f"the disturbance acts along {np.linalg.matrix_rank(np.atleast_2d(disturbance))} "
                                          "directions, but Ē2 is one column (a scalar fault)"),)
    if chosen is not None:
        mb = members[chosen]
        why = {"paper (3.7)": "the paper's construction (3.7) meets every structural condition",
               "general": "the paper's (3.7) " + (_why_not(members[0]) if members[0].label == "paper (3.7)" else "")
                          + "; the general construction meets every structural condition",
               "searched": "neither the paper's (3.7) nor the general construction passes; the searched member "
                           + ("z2 = r·x, r the unit row of the row space of C maximising |(r·D)(r·E)| (the "
                              "disturbance and the fault both clearly in z2, T well conditioned) "
                              if q == 1 else "z2 = z2⁰ + K v1 with Ē2 along the disturbance, K maximising "
                              "|Ē2|/‖E‖ ÷ cond(T) ")
                           + f"(cond(T) = {mb.cond_T:.3g}, |Ē2|/‖E‖ = "
                           f"{np.linalg.norm(mb.T[-q:] @ m['E'].reshape(-1)) / np.linalg.norm(m['E']):.3g})"}[mb.label]
        if any(c.name == MATCHED for c in fam):
            why += "; no member matches the disturbance (Assumption 4.6, a sufficient condition): " + fam[-1].detail
        verdict = "admissible: " + why
    else:
        why = ""
        verdict = family_verdict(fam, members, names)
    return FamilySearch(members=tuple(members), chosen=chosen, family_failures=fam, why=why, verdict=verdict,
                        free=q * (p - q))


def _why_not(mb: Member) -> str:
    if mb.error:
        return f"does not apply ({mb.error})"
    return "fails " + ", ".join(c.name for c in mb.failed)


def family_verdict(fam, members, names) -> str:
    """The verdict on the whole family, in the plant's names, with advice that can work."""
    if not fam:
        bad = [f"{mb.label}: {_why_not(mb)}" for mb in members]
        return "no member passes (" + "; ".join(bad) + ")"
    parts = []
    for c in fam:
        if c.name == ZEROS_1:
            for z in c.data["zeros"]:
                s = complex(z["s"])
                where = ("at s = 0: the mode can sit at any constant value" if abs(s) < 1e-9 else
                         f"at s = {_cfmt(s)}: the mode " + ("oscillates undamped" if abs(s.real) < 1e-9 else "grows"))
                parts.append(f"every decoupling leaves an invariant zero of (Ā11, Ē1, C̄11) {where}; it comes from "
                             f"{', '.join(z['states'])}, which the first subsystem's outputs "
                             f"(v1 = {', '.join(c.data['v1'])}) do not see once the fault cancels what they would "
                             "show (Remark 4.5: no P1, F1 exist). Neither another T, nor design.alpha, nor "
                             "design.poles1 can move it: output injection leaves invariant zeros where they are")
        elif c.name == OBS_1:
            modes = "; ".join(f"s = {_cfmt(md['s'])} of {', '.join(md['states'])}" for md in c.data["modes"])
            parts.append(f"every decoupling leaves (Ā11, C̄11) unobservable (Assumption 4.1): the mode {modes} is not "
                         f"seen by the first subsystem's outputs (v1 = {', '.join(c.data['v1'])}); no T or L changes that")
        elif c.name == REL_DEGREE:
            parts.append(f"for every decoupling C̄11Ē1 = 0 (Remark 4.5): the fault enters at {', '.join(c.data['at'])}, "
                         f"which the outputs free of the disturbance (v1 = {', '.join(c.data['v1'])}) see only "
                         "through integrators; measure it (or a combination that contains it)")
        else:
            parts.append(f"{c.name} fails for every decoupling: {c.detail}")
    return ("no decoupling works — " + "; ".join(parts) +
            ". What can work is another set of outputs (the sensor advice below)")


def _search_error(fs: FamilySearch) -> FamilyError:
    """The error `decouple` raises when no member passes, led by the failing assumption's name."""
    fam = {c.name for c in fs.family_failures}
    head = ("Assumption 4.1 fails: (Ā11, C̄11) is not observable for any decoupling" if OBS_1 in fam else
            "Section 3: Ē1 = 0 for every decoupling" if E1_NONZERO in fam else
            "Remark 4.5 fails for every decoupling" if fam else "Section 3: no decoupling passes")
    return FamilyError(f"{head}; {fs.verdict}", fs)
