"""Sensor advice: which sets of measured outputs make a plant admissible when its own do not.

A plant whose family of decouplings fails (`decoupling.search`) fails because of its outputs: the
conditions that fail for every member (C̄11Ē1 ≠ 0, (4.1) for (Ā11, C̄11), the zeros of
(Ā11, Ē1, C̄11)) depend on A, D, E and on C alone. So the advice tries other C: each output replaced
by a measured state, a measured state added, and the `[design] candidate_outputs` rows (combinations
a sensor could measure) added or put in place of an output; every set keeps n > p > q. A set is
admissible when Section 2 (n > p > q, Assumptions 2.1, 2.3) holds and the family's conditions hold
for its general member; then some member also has Ē2 ≠ 0 (decoupling module notes), which the search
finds. The test is analytic, so trying every set is cheap.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from smojax.model.decoupling import (FAMILY, MATCHED, TOL, _blocks, _general_form, combination, disturbance_direction,
                                     member_conditions)
from smojax.model.system import is_observable


@dataclass(frozen=True)
class SensorSet:
    """One output set tried: what changed (`label`), its outputs by name, C, and whether the plant is
    then admissible (`why`: the first condition that fails, or the zeros it leaves)."""

    label: str
    outputs: tuple
    C: np.ndarray
    ok: bool
    why: str

    def as_dict(self) -> dict:
        return dict(label=self.label, outputs=list(self.outputs), C=self.C, ok=self.ok, why=self.why)


def family_holds(m: dict, states, outputs, direction=None) -> tuple[bool, str]:
    """Whether some member of the family of decouplings of the matrices `m` meets every structural
    condition; the reason where none does (Section 2 first)."""
    A, C, D = m["A"], m["C"], m["D"]
    n, p, q = A.shape[0], C.shape[0], D.shape[1]
    if not n > p > q:
        return False, f"n > p > q fails (n = {n}, p = {p}, q = {q})"
    if np.linalg.matrix_rank(C @ D, tol=TOL) < q:
        return False, "Assumption 2.1 fails: rank(CD) < q (the disturbance is not seen at relative degree one)"
    if not is_observable(A, C):
        return False, "Assumption 2.3 fails: (A, C) is not observable"
    dec = _blocks(m, *_general_form(m), "general")
    conds = member_conditions(dec, states, outputs, direction)
    bad = [c for c in conds if not c.holds and (c.name in FAMILY or c.name == MATCHED)]
    if bad:
        return False, f"{bad[0].name}: {bad[0].detail}"
    z = next((c for c in conds if c.name.startswith("invariant zeros of (Ā11")), None)
    return True, f"the family's conditions hold ({z.detail})" if z else "the family's conditions hold"


def sensor_sets(m: dict, states, outputs, candidates=None, disturbance=None) -> list[SensorSet]:
    """Every output set tried (module docstring), in order: replacements, additions, candidates."""
    C = np.atleast_2d(m["C"])
    n, p, q = C.shape[1], C.shape[0], m["D"].shape[1]
    direction = disturbance_direction(disturbance, q)
    states, outputs = list(states), list(outputs)
    rows = [(np.eye(n)[i], states[i]) for i in range(n)]
    rows += [(np.asarray(r, float), combination(r, states)) for r in (candidates or [])]
    named = {id(r): "candidate " + nm for r, nm in rows[n:]}
    measured = lambda r: any(np.allclose(r / np.abs(r).max(), c / np.abs(c).max()) for c in C)  # noqa: E731
    tried = []
    for r, name in rows:
        if measured(r):
            continue
        for j in range(p):
            Cn = C.copy()
            Cn[j] = r
            outs = outputs[:j] + [name] + outputs[j + 1:]
            tried.append((f"replace {outputs[j]} by {named.get(id(r), name)}", outs, Cn))
        if p + 1 < n:
            tried.append((f"add {named.get(id(r), name)}", outputs + [name], np.vstack([C, r])))
    out = []
    for label, outs, Cn in tried:
        ok, why = family_holds(dict(m, C=Cn), states, outs, direction)
        out.append(SensorSet(label, tuple(outs), Cn, ok, why))
    return out
