"""Section 3: the transformed matrices of (6.6) and (6.14), the general construction, and the errors."""
import numpy as np
import pytest
from numpy.testing import assert_allclose

from smojax import AssumptionError, decouple, example_61, example_62, linear_system
from smojax.model.decoupling import verify


def test_example_61_matches_6_5_and_6_6():
    dec = decouple(example_61())
    assert dec.method == "paper"
    assert_allclose(dec.T, [[1, 0, 0], [0, 1, -1], [0, 0, 1]])
    assert_allclose(dec.S, [[1, -1], [0, 1]])
    assert_allclose(dec.A11, [[0, 1], [5, -2]], atol=1e-12)
    assert_allclose(dec.A12, [[0.1], [0]], atol=1e-12)
    assert_allclose(dec.A21, [[-0.1, 0]], atol=1e-12)
    assert_allclose(dec.A22, [[-1]], atol=1e-12)
    assert_allclose(dec.E1, [5, 15])
    assert_allclose(dec.E2, [-14])
    assert_allclose(dec.B1, [[1], [0]], atol=1e-12)
    assert_allclose(dec.B2, [[1]])
    assert_allclose(dec.D2, [[1]])
    assert_allclose(dec.C11, [[0, 1]], atol=1e-12)
    assert_allclose(dec.C22, [[1]])
    # the nonlinearity of (6.6): T f(T⁻¹z): [−0.2(z12 + z2), 0.2|z11 + z12 + z2|, 0.5 sin z2]
    s = example_61()
    z = np.array([0.3, -0.7, 1.1])
    fb = dec.T @ np.asarray(s.nonlinearity(0.0, dec.Tinv @ z, np.zeros(1), s.matrices()["params"]))
    assert_allclose(fb, [-0.2 * (z[1] + z[2]), 0.2 * abs(z.sum()), 0.5 * np.sin(z[2])], atol=1e-12)


def test_example_62_matches_6_13_and_6_14():
    dec = decouple(example_62())
    assert dec.method == "paper"
    assert_allclose(dec.T, [[1, 0, 0, 0], [0, 1, 0, -2], [0, 0, 1, 0], [0, 0, 0, 1]])
    assert_allclose(dec.S, np.eye(3))
    assert_allclose(dec.A11, [[0, 1, 0], [-5, -0.25, 5], [0, 0, 0]], atol=1e-12)
    assert_allclose(dec.A12, [[2], [1.5], [1]], atol=1e-12)
    assert_allclose(dec.A21, [[2, 0, -2]], atol=1e-12)
    assert_allclose(dec.A22, [[-1]], atol=1e-12)
    assert_allclose(dec.E1, [2.929, 1.814, 4], atol=1e-12)
    assert_allclose(dec.E2, [1])
    assert_allclose(dec.B1, [[0], [-2], [0]], atol=1e-12)
    assert_allclose(dec.B2, [[1]])
    assert_allclose(dec.D2, [[0.5]])
    assert_allclose(dec.C11, [[1, 0, 0], [0, 0, 1]], atol=1e-12)
    assert_allclose(dec.C22, [[1]])


def test_robot_built_from_physical_parameters():
    m = example_62().matrices()
    assert_allclose(m["A"], [[0, 1, 0, 0], [-1, -0.25, 1, 0], [0, 0, 0, 1], [2, 0, -2, -1]])
    assert_allclose(m["B"], [[0], [0], [0], [1]])
    assert_allclose(m["params"]["m"] * m["params"]["g"] * m["params"]["l"] / m["params"]["J_l"], 0.2205)
    stiffer = example_62(k=4.0, J_m=2.0).matrices()
    assert_allclose(stiffer["A"][1], [-2, -0.25, 2, 0])
    assert_allclose(stiffer["A"][3], [2, 0, -2, -0.5])
    assert_allclose(stiffer["B"][3], [0.5])
    with pytest.raises(ValueError, match="unknown parameter"):
        example_62(stiffness=3.0)


def _no_paper_form():
    # D₂ (last row of D) = 0: the (3.7) form cannot be built, the general construction can.
    A = [[-1, 1, 0], [0, -2, 1], [1, 0, -3]]
    B = [[1], [0], [0]]
    C = [[1, 0, 0], [0, 1, 0]]
    D = [[1], [0], [0]]
    E = [1, 1, 1]
    return linear_system(A, B, C, D, E)


def test_general_construction_decouples_where_3_7_cannot():
    s = _no_paper_form()
    with pytest.raises(AssumptionError, match="3.7"):
        decouple(s, method="paper")
    dec = decouple(s)
    assert dec.method == "general"
    m = s.matrices()
    TD = dec.T @ m["D"]
    assert_allclose(TD[:2], 0, atol=1e-12)
    assert abs(TD[2, 0]) > 0.5
    SCT = dec.S @ m["C"] @ dec.Tinv
    assert_allclose(SCT[:1, 2:], 0, atol=1e-12)
    assert_allclose(SCT[1:, :2], 0, atol=1e-12)
    # the disturbance-free subsystem really does not see d: z1 = N_x x
    assert_allclose(dec.T[:2] @ m["D"], 0, atol=1e-12)
    # and the blocks are those of TAT⁻¹, TB, TE in z = Tx (T invertible)
    assert_allclose(dec.Tinv @ dec.T, np.eye(3), atol=1e-12)
    Ab = dec.T @ np.asarray(m["A"]) @ np.linalg.inv(dec.T)
    for blk, want in ((dec.A11, Ab[:2, :2]), (dec.A12, Ab[:2, 2:]), (dec.A21, Ab[2:, :2]), (dec.A22, Ab[2:, 2:]),
                      (dec.B1, (dec.T @ m["B"])[:2]), (dec.B2, (dec.T @ m["B"])[2:]), (dec.D2, TD[2:]),
                      (dec.C11, SCT[:1, :2]), (dec.C22, SCT[1:, 2:])):
        assert_allclose(blk, want, atol=1e-12)
    assert_allclose(np.r_[dec.E1, dec.E2], dec.T @ np.asarray(m["E"]).ravel(), atol=1e-12)


def test_general_construction_on_the_paper_examples_also_decouples():
    for s in (example_61(), example_62()):
        dec = decouple(s, method="general")
        verify(s.matrices(), dec.T, dec.S)


def test_user_given_T_S_is_verified():
    s = example_61()
    dec = decouple(s, T=[[1, 0, 0], [0, 1, -1], [0, 0, 1]], S=[[1, -1], [0, 1]])
    assert dec.method == "given"
    assert_allclose(dec.E1, [5, 15])
    with pytest.raises(AssumptionError, match="TD must be"):
        decouple(s, T=np.eye(3), S=np.eye(2))
    with pytest.raises(AssumptionError, match="block diagonal"):
        decouple(s, T=[[1, 0, 0], [0, 1, -1], [0, 0, 1]], S=np.eye(2))


def test_assumption_2_1_full_column_rank():
    s = linear_system(np.diag([-1.0, -2, -3, -4]), np.ones((4, 1)), np.eye(4)[:3],
                      [[1, 2], [0, 0], [1, 2], [0, 0]], [1, 1, 1, 1])
    with pytest.raises(AssumptionError, match=r"Assumption 2.1 fails: D is not of full column rank"):
        decouple(s)


def test_assumption_2_1_rank_CD():
    s = linear_system(np.diag([-1.0, -2, -3]), np.ones((3, 1)), [[1, 0, 0], [0, 1, 0]],
                      [[0], [0], [1]], [1, 1, 1])
    with pytest.raises(AssumptionError, match=r"Assumption 2.1 fails: rank\(CD\) = 0 but rank\(D\) = 1"):
        decouple(s)


def test_assumption_4_1_unobservable_subsystem():
    # x1 never reaches the output of subsystem (3.9): (Ā11, C̄11) unobservable
    A = np.diag([-1.0, -2.0, -3.0])
    s = linear_system(A, np.ones((3, 1)), [[0, 1, 0], [0, 0, 1]], [[0], [0], [1]], [1, 1, 1])
    with pytest.raises(AssumptionError, match=r"Assumption 4.1 fails: \(Ā11, C̄11\) is not observable"):
        decouple(s)
