"""Coordinate change of Section 3: z = Tx, v = Sy, removing d from subsystem (3.9).

Two constructions:
  * "paper": T of (3.7), T = [I −D₁D₂⁻¹; 0 I], which needs the last q rows D₂ of D invertible,
    and S whose rows annihilate one block of CT⁻¹ each;
  * "general": for any full-column-rank D with rank(CD) = rank(D):
    z₁ = N_x x with N_x D = 0,  z₂ = M C x with M = (CD)⁺ (so MCD = I),  v₁ = N y with N CD = 0,
    v₂ = M y; then T = [N_x; MC], S = [N; M], SCT⁻¹ = diag(C̄₁₁, I), TD = [0; I].
"auto" tries the paper's form first. A user-given T, S is verified, never trusted.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import jax

import numpy as np
import scipy.linalg as sla

from smojax.model.system import AssumptionError, Plant, is_observable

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


def decouple(system: Plant, method: str = "auto", T=None, S=None, physical=None) -> Decoupled:
    """Transform (2.1)–(2.2) into (3.9)–(3.10).

    Args:
      system: the plant; its nominal matrices are used unless `physical` is given.
      method: "auto" (the paper's (3.7) where it applies, else general), "paper", "general",
        or ignored when T and S are given.
      T, S: a user-given transformation, verified before use.
    Raises:
      AssumptionError naming Assumption 2.1, Section 3 or Assumption 4.1 when the design cannot work.
    """
    m = system.matrices(physical)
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
    else:
        if method not in ("auto", "paper", "general"):
            raise ValueError(f"unknown decoupling method {method!r}; use 'auto', 'paper' or 'general'")
        pair = _paper_form(m) if method in ("auto", "paper") else None
        if pair is None and method == "paper":
            raise AssumptionError("the (3.7) form does not apply: D₂ (last q rows of D) is singular or "
                                  "no S makes SCT⁻¹ block diagonal; use method = 'general'")
        used = "paper" if pair is not None else "general"
        T, S = pair if pair is not None else _general_form(m)
    verify(m, T, S)
    dec = _blocks(m, T, S, used)
    if np.linalg.norm(dec.E1) < TOL:
        raise AssumptionError("Section 3: Ē₁ = 0, the fault does not reach the disturbance-free "
                              "subsystem (3.9) and cannot be reconstructed from it")
    for i, (Aii, Cii) in enumerate(((dec.A11, dec.C11), (dec.A22, dec.C22)), start=1):
        if not is_observable(Aii, Cii):
            raise AssumptionError(f"Assumption 4.1 fails: (Ā{i}{i}, C̄{i}{i}) is not observable")
    return dec
