"""The search of the family of decouplings (smojax.model.decoupling.search) and the sensor advice."""
import sys
from pathlib import Path

import numpy as np
import pytest

from smojax.model.decoupling import (REL_DEGREE, ZEROS_1, _bases, _blocks, _member_pair, decouple,
                                     member_conditions, search, verify)
from smojax.model.sensor_sets import sensor_sets
from smojax.model.synthesis import invariant_zeros
from smojax.model.system import AssumptionError, linear_system

PLANTS = Path(__file__).resolve().parents[1] / "experiments" / "plants"


def _two_mass():
    sys.path.insert(0, str(PLANTS))
    try:
        import two_mass
    finally:
        sys.path.remove(str(PLANTS))
    return two_mass


def _paper_form_plant(rng, n, p, q, cancel_general: bool):
    """A plant built in decoupled coordinates (3.9)–(3.10) with an admissible subsystem 1 (observable,
    zeros stable) and Ē2 ≠ 0, mapped back with a random T0, S0. With cancel_general, E is moved along
    D so that the general construction's Ē2 is 0 (subsystem 1 unchanged: T1 D = 0)."""
    n1, p1 = n - q, p - q
    while True:
        A11 = rng.standard_normal((n1, n1))
        C11 = rng.standard_normal((p1, n1))
        E1 = rng.standard_normal(n1)
        z = invariant_zeros(A11, E1, C11)
        if np.all(z.real < -0.1) and np.linalg.matrix_rank(np.vstack([C11 @ np.linalg.matrix_power(A11, k)
                                                                        for k in range(n1)])) == n1:
            break
    Ab = np.block([[A11, rng.standard_normal((n1, q))], [rng.standard_normal((q, n1)), rng.standard_normal((q, q))]])
    Eb = np.r_[E1, rng.standard_normal(q) + 1.0]
    Cb = np.block([[C11, np.zeros((p1, q))], [np.zeros((q, n1)), np.eye(q)]])
    Db = np.vstack([np.zeros((n1, q)), np.eye(q)])
    T0 = rng.standard_normal((n, n)) + 2 * np.eye(n)
    S0 = rng.standard_normal((p, p)) + 2 * np.eye(p)
    Ti = np.linalg.inv(T0)
    A, C, D, E = Ti @ Ab @ T0, np.linalg.solve(S0, Cb) @ T0, Ti @ Db, Ti @ Eb
    if cancel_general:
        E = E - D @ np.linalg.pinv(C @ D) @ C @ E
    return linear_system(A, np.ones((n, 1)), C, D, E), T0, S0


@pytest.mark.parametrize("seed", range(24))
def test_search_finds_an_admissible_member_of_a_plant_mapped_back_from_the_paper_form(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(3, 6))
    p = int(rng.integers(2, n))
    plant, T0, S0 = _paper_form_plant(rng, n, p, 1, cancel_general=seed % 2 == 1)
    m = plant.matrices()
    verify(m, T0, S0)                                     # the known admissible decoupling …
    known = member_conditions(_blocks(m, T0, S0, "given"))
    fs = search(plant)
    assert fs.member is not None, fs.verdict              # … so the search finds one
    assert fs.member.ok and all(c.holds for c in fs.member.conditions)
    verify(m, fs.member.T, fs.member.S)
    dec = decouple(plant)
    assert np.linalg.norm(dec.E2) > 1e-6 and np.linalg.norm(dec.C11 @ dec.E1) > 1e-6
    # subsystem 1 is the same for both (output injection): the same invariant zeros
    zk = next(c for c in known if c.name == ZEROS_1).data["all"]
    zf = next(c for c in fs.member.conditions if c.name == ZEROS_1).data["all"]
    np.testing.assert_allclose(np.sort_complex(np.array(zk)), np.sort_complex(np.array(zf)), atol=1e-6)
    if seed % 2:  # the paper's and the general construction give Ē2 = 0: the optimisation chose
        assert fs.member.label == "searched", [(mb.label, mb.ok) for mb in fs.members]
        assert fs.member.cond_T < 1e4


def test_no_member_verdict_is_proven_and_names_the_state():
    plant = _two_mass().torque_fault
    fs = search(plant)
    assert fs.member is None
    assert [c.name for c in fs.family_failures] == [ZEROS_1]
    assert "s = 0" in fs.verdict and "twist" in fs.verdict and "omega_m" in fs.verdict
    assert "alpha" in fs.verdict and "can move it" in fs.verdict and "lower" not in fs.verdict  # says α cannot help, never to lower it
    with pytest.raises(AssumptionError, match="Remark 4.5 fails for every decoupling"):
        decouple(plant)
    # the proof's claim, checked on members: every K (and z₁ basis) leaves the zero at s = 0
    m = plant.matrices()
    bases = _bases(m)
    rng = np.random.default_rng(1)
    for _ in range(20):
        T, S = _member_pair(m, rng.standard_normal((1, 1)) * 10, bases)
        R = np.eye(4)
        R[:3, :3] = rng.standard_normal((3, 3)) + 3 * np.eye(3)
        dec = _blocks(m, R @ T, np.diag([rng.uniform(0.5, 2), 1.0]) @ S, "given")
        z = invariant_zeros(dec.A11, dec.E1, dec.C11)
        assert np.min(np.abs(z)) < 1e-8


def test_sensor_advice_names_the_set_that_works():
    plant = _two_mass().torque_fault
    d = plant.describe()
    sets = sensor_sets(plant.matrices(), d["states"], d["outputs"], candidates=[[0, 1, 0, -1]])
    good = [s.label for s in sets if s.ok]
    assert good == ["add twist"]
    ok = next(s for s in sets if s.ok)
    fs = search(plant.replace(C=ok.C, outputs=ok.outputs))
    assert fs.member is not None and fs.member.ok
    assert any("Remark 4.5" in s.why and "twist" in s.why for s in sets if not s.ok)


def test_relative_degree_failure_is_a_family_verdict():
    # the fault reaches the disturbance-free outputs only through an integrator, for every T
    A = [[0, 1, 0], [0, 0, 1], [-1, -2, -3]]
    s = linear_system(A, [[0], [0], [1]], [[1, 0, 0], [0, 0, 1]], [[0], [0], [1]], [0, 1, 0])
    fs = search(s)
    assert fs.member is None and REL_DEGREE in [c.name for c in fs.family_failures]
    assert "enters at x2" in fs.verdict and "integrators" in fs.verdict


@pytest.mark.parametrize("seed", range(1))
def test_search_with_two_disturbances_matches_the_disturbance_direction(seed):
    rng = np.random.default_rng(100 + seed)
    plant, _, _ = _paper_form_plant(rng, 5, 4, 2, cancel_general=True)
    amp = np.array([[1.0, 0.5], [2.0, 1.0]])                # one direction: Assumption 4.6 can hold
    fs = search(plant, disturbance=amp)
    assert fs.member is not None and fs.member.ok, fs.verdict
    assert any(c.name.startswith("disturbance matched") and c.holds for c in fs.member.conditions)
    fs2 = search(plant, disturbance=np.eye(2))   # two directions, one fault: no member matches (a warning)
    assert fs2.member is not None and "disturbance matched" in fs2.family_failures[-1].name
